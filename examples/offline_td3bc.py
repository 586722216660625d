"""Baseline: TD3+BC (TorchRL's ``TD3BCLoss``) on the same data and evaluator as LaMo.

Transitions ``(s, a, r, s', terminated)`` are drawn uniformly over the ratio-subsampled
buffer's kept trajectories (:class:`~torchrl_lamo.datasets.TransitionSampler`, observations
normalised as the buffer normalises them). A deterministic actor ``a = tanh(MLP(s))`` and twin Q
networks (MLPs of two hidden layers of 256, ReLU) train as TD3 with target-policy smoothing
(noise 0.2 clipped at 0.5) plus a behaviour-cloning term, ``-alpha / mean|Q| * Q(s, pi(s)) +
(pi(s) - a)^2`` (alpha 2.5); the critics step every step, the actor and the Polyak (0.005)
targets of actor and critics every second step, with Adam (lr 3e-4), as CORL's
``algorithms/offline/td3_bc.py`` and ``configs/offline/td3_bc/*/medium_v2.yaml`` (table and
differences: ``docs/baselines.md``). The evaluator runs the actor with ``context_len=1``;
results use the same ``results.json`` schema.

    python examples/offline_td3bc.py --preset cpu
    python examples/offline_td3bc.py --preset paper --env hopper --ratio 0.01 --seed 0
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
    hidden: int = field(default=256, metadata={"help": "MLP width (actor and Q)"})
    depth: int = field(default=2, metadata={"help": "hidden layers (actor and Q)"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the Q networks"})
    actor_lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the actor"})
    tau: float = field(default=0.005, metadata={"help": "Polyak rate of the target actor and Q"})
    alpha: float = field(default=2.5, metadata={"help": "TD3+BC's alpha: weight of the normalised Q term"})
    policy_noise: float = field(default=0.2, metadata={"help": "std of the target-policy smoothing noise"})
    noise_clip: float = field(default=0.5, metadata={"help": "clip of the target-policy smoothing noise"})
    policy_freq: int = field(default=2, metadata={"help": "actor and target updates every N steps"})

    def validate(self) -> None:
        super().validate()
        if self.actor_lr <= 0 or min(self.alpha, self.policy_noise, self.noise_clip) < 0:
            raise UsageError("--actor-lr must be > 0; --alpha, --policy-noise and --noise-clip >= 0.")
        if self.policy_freq < 1 or self.hidden < 1 or self.depth < 1:
            raise UsageError("--policy-freq, --hidden and --depth must be >= 1.")


PRESETS = {
    # CORL's MuJoCo settings: 1M steps of 256 transitions, evaluated every 5000 steps (the
    # project's 20 episodes; one target: the policy ignores it).
    "paper": dict(steps=1_000_000, eval_every=5000, eval_episodes=20, targets="paper-min"),
    # Same data and evaluation budget as the other baselines' --preset cpu, more (cheap) steps.
    "cpu": dict(steps=5000, eval_every=2500, eval_episodes=5, targets="paper-min", generate_transitions=50_000,
                log_every=50),
    "smoke": dict(hidden=32, batch_size=16, steps=6, eval_every=3, eval_episodes=2, targets="paper-min",
                  eval_max_steps=30, log_every=1),
}


def build(cfg: Config, obs_dim: int, act_dim: int, device="cpu"):
    """``(loss, policy, optimizer, scheduler, target_updater)``: the evaluation ``policy`` writes
    ``action_pred`` from ``observation`` with the loss module's actor parameters."""
    import torch
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.data import Bounded
    from torchrl.modules import ValueOperator
    from torchrl.objectives import SoftUpdate, TD3BCLoss

    from torchrl_lamo.trainer.multi_optim import MultiOptimizer, MultiScheduler, constant_lr

    spec = Bounded(-1.0, 1.0, (act_dim,), device=device)
    actor = TensorDictModule(nn.Sequential(mlp(obs_dim, act_dim, cfg.hidden, cfg.depth), nn.Tanh()),
                             in_keys=["observation"], out_keys=["action"]).to(device)
    qvalue = ValueOperator(mlp(obs_dim + act_dim, 1, cfg.hidden, cfg.depth), in_keys=["observation", "action"])
    loss = TD3BCLoss(actor, qvalue.to(device), action_spec=spec, num_qvalue_nets=2, policy_noise=cfg.policy_noise,
                     noise_clip=cfg.noise_clip, alpha=cfg.alpha, loss_function=cfg.loss_function)
    loss.make_value_estimator(gamma=cfg.discount)
    updater = SoftUpdate(loss, tau=cfg.tau)
    optimizer = MultiOptimizer({
        "actor": torch.optim.Adam(params_of(loss, "actor_network_params"), lr=cfg.actor_lr),
        "qvalue": torch.optim.Adam(params_of(loss, "qvalue_network_params"), lr=cfg.lr),
    })
    scheduler = MultiScheduler({k: constant_lr(o) for k, o in optimizer.optimizers.items()})
    policy = evaluation_policy(actor)
    return loss, policy, optimizer, scheduler, updater


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu")
    from torchrl_lamo.datasets.transitions import TransitionSampler
    from torchrl_lamo.trainer.session import OfflineSession

    s = OfflineSession(cfg, "td3bc", "TD3+BC").start()
    data, device = s.data, s.device
    transitions = TransitionSampler(data, cfg.batch_size, cfg.seed, device=device)
    loss, policy, optimizer, scheduler, updater = build(cfg, data.obs_dim, data.act_dim, device)
    params = param_counts(loss, "actor", ("qvalue",))
    trainer = s.trainer(policy, optimizer, scheduler, params=params, evaluator=s.evaluator(context_len=1),
                        stateful={"transitions": transitions},
                        extra_header={"baseline": {"reward_scale": 1.0, "transitions": transitions.num_transitions}},
                        trainable_state=loss.state_dict, load_trainable_state=loss.load_state_dict)

    for step in trainer.steps():
        batch = transitions.sample()
        actor_step = (step + 1) % cfg.policy_freq == 0  # CORL: total_it % policy_freq == 0, total_it from 1
        with trainer.autocast():
            out = loss(batch)
        losses = {"loss_qvalue": out["loss_qvalue"]}
        if actor_step:  # the actor has no gradient otherwise: its Adam skips it
            losses.update(loss_actor=out["loss_actor"], bc_loss=out["bc_loss"], lmbd=out["lmbd"])
        trainer.update(losses)
        if actor_step:
            updater.step()  # target actor and critics with the delayed actor update (CORL)
    return s.report(trainer.finish())


if __name__ == "__main__":
    cli(main)
