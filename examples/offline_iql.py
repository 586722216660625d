"""Baseline: IQL (implicit Q-learning, TorchRL's ``IQLLoss``) on the same data and evaluator as LaMo.

Transitions ``(s, a, r, s', terminated)`` are drawn uniformly over the ratio-subsampled
buffer's kept trajectories (:class:`~torchrl_lamo.datasets.TransitionSampler`, observations
normalised as the buffer normalises them). Twin Q networks, a state-value network and a
TanhNormal actor (MLPs of two hidden layers of 256, ReLU) train with an expectile value loss
(tau 0.7), a TD(0) Q loss on V(s') and advantage-weighted regression (beta 3.0), one Adam per
network, the actor's learning rate cosine-annealed over the run, and a soft-updated target Q
(Polyak tau), as CORL's ``algorithms/offline/iql.py`` and ``configs/offline/iql/*/medium_v2.yaml``
(table and differences: ``docs/baselines.md``). The evaluator runs the actor's mode
(``tanh(loc)``) with ``context_len=1``; results use the same ``results.json`` schema.

    python examples/offline_iql.py --preset cpu
    python examples/offline_iql.py --preset paper --env hopper --ratio 0.01 --seed 0
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning (see offline_lamo.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dataclasses import dataclass, field  # noqa: E402

from torchrl_lamo.utils import cuda_present  # noqa: E402
from torchrl_lamo.trainer.config import UsageError, cli, parse_config  # noqa: E402
from torchrl_lamo.trainer.value_based import ValueBasedConfig, evaluation_policy, mlp, param_counts, params_of  # noqa: E402


@dataclass
class Config(ValueBasedConfig):
    hidden: int = field(default=256, metadata={"help": "MLP width (actor, Q and V)"})
    depth: int = field(default=2, metadata={"help": "hidden layers (actor, Q and V)"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the Q and V networks"})
    actor_lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the actor (cosine-annealed)"})
    actor_cosine: bool = field(default=True, metadata={"help": "cosine-anneal the actor's lr over --steps (CORL)"})
    tau: float = field(default=0.005, metadata={"help": "Polyak rate of the target Q (hopper: 0.001)"})
    expectile: float = field(default=0.7, metadata={"help": "IQL's tau: expectile of the value loss"})
    beta: float = field(default=3.0, metadata={"help": "inverse temperature of the advantage weights"})
    normalize_reward: bool = field(default=False, metadata={
        "help": "scale rewards by 1000 / (max - min kept episode return), CORL's normalize_reward (hopper: on)"})

    def validate(self) -> None:
        super().validate()
        if not 0.0 < self.expectile < 1.0:
            raise UsageError(f"--expectile {self.expectile}: must be in (0, 1), e.g. 0.7.")
        if self.actor_lr <= 0 or self.beta < 0 or self.hidden < 1 or self.depth < 1:
            raise UsageError("--actor-lr, --hidden and --depth must be > 0, --beta >= 0.")


def _corl(env: str) -> dict:
    """CORL's configs/offline/iql/<env>/medium_v2.yaml (hopper: tau 0.001 and reward normalisation)."""
    if env == "hopper":
        return dict(tau=0.001, normalize_reward=True)
    return dict(tau=0.005, normalize_reward=False)


PRESETS = {
    # CORL's MuJoCo settings: 1M steps of 256 transitions, evaluated every 5000 steps (the
    # project's 20 episodes; one target: the policy ignores it).
    "paper": lambda env: dict(steps=1_000_000, eval_every=5000, eval_episodes=20, targets="paper-min", **_corl(env)),
    # Same data and evaluation budget as the other baselines' --preset cpu, more (cheap) steps.
    "cpu": lambda env: dict(steps=5000, eval_every=2500, eval_episodes=5, targets="paper-min",
                            generate_transitions=50_000, log_every=50, **_corl(env)),
    "smoke": dict(hidden=32, batch_size=16, steps=6, eval_every=3, eval_episodes=2, targets="paper-min",
                  eval_max_steps=30, log_every=1),
}

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_value")


def build(cfg: Config, obs_dim: int, act_dim: int, device="cpu"):
    """``(loss, policy, optimizer, scheduler, target_updater)``: the evaluation ``policy`` writes
    ``action_pred`` from ``observation`` with the loss module's actor parameters."""
    import torch
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import IQLLoss, SoftUpdate

    from torchrl_lamo.trainer.multi_optim import MultiOptimizer, MultiScheduler, constant_lr

    actor = ProbabilisticActor(
        TensorDictModule(nn.Sequential(mlp(obs_dim, 2 * act_dim, cfg.hidden, cfg.depth), NormalParamExtractor()),
                         in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0})
    qvalue = ValueOperator(mlp(obs_dim + act_dim, 1, cfg.hidden, cfg.depth), in_keys=["observation", "action"])
    value = ValueOperator(mlp(obs_dim, 1, cfg.hidden, cfg.depth), in_keys=["observation"])
    actor, qvalue, value = actor.to(device), qvalue.to(device), value.to(device)
    loss = IQLLoss(actor, qvalue, value, num_qvalue_nets=2, loss_function=cfg.loss_function,
                   temperature=cfg.beta, expectile=cfg.expectile)
    loss.make_value_estimator(gamma=cfg.discount)
    updater = SoftUpdate(loss, tau=cfg.tau)
    optimizer = MultiOptimizer({
        "actor": torch.optim.Adam(params_of(loss, "actor_network_params"), lr=cfg.actor_lr),
        "qvalue": torch.optim.Adam(params_of(loss, "qvalue_network_params"), lr=cfg.lr),
        "value": torch.optim.Adam(params_of(loss, "value_network_params"), lr=cfg.lr),
    })
    actor_sched = (torch.optim.lr_scheduler.CosineAnnealingLR(optimizer["actor"], cfg.steps) if cfg.actor_cosine
                   else constant_lr(optimizer["actor"]))
    scheduler = MultiScheduler({"actor": actor_sched, "qvalue": constant_lr(optimizer["qvalue"]),
                                "value": constant_lr(optimizer["value"])})
    policy = evaluation_policy(actor)
    return loss, policy, optimizer, scheduler, updater


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu")
    from torchrl_lamo.datasets.transitions import TransitionSampler, return_range_reward_scale
    from torchrl_lamo.trainer.session import OfflineSession

    s = OfflineSession(cfg, "iql", "IQL").start()
    data, device = s.data, s.device
    scale = return_range_reward_scale(data) if cfg.normalize_reward else 1.0
    transitions = TransitionSampler(data, cfg.batch_size, cfg.seed, reward_scale=scale, device=device)
    loss, policy, optimizer, scheduler, updater = build(cfg, data.obs_dim, data.act_dim, device)
    params = param_counts(loss, "actor", ("qvalue", "value"))
    trainer = s.trainer(policy, optimizer, scheduler, params=params, evaluator=s.evaluator(context_len=1),
                        stateful={"transitions": transitions},
                        extra_header={"baseline": {"reward_scale": scale, "transitions": transitions.num_transitions}},
                        trainable_state=loss.state_dict, load_trainable_state=loss.load_state_dict)

    for _ in trainer.steps():
        batch = transitions.sample()
        with trainer.autocast():
            out = loss(batch)
        trainer.update({**{k: out[k] for k in LOSS_KEYS}, "entropy": out["entropy"]})
        updater.step()  # target Q after the Q step, every step (CORL)
    return s.report(trainer.finish())


if __name__ == "__main__":
    cli(main)
