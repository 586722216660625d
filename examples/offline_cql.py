"""Baseline: CQL (conservative Q-learning, TorchRL's ``CQLLoss``) on the same data and evaluator as LaMo.

Transitions ``(s, a, r, s', terminated)`` are drawn uniformly over the ratio-subsampled
buffer's kept trajectories (:class:`~torchrl_lamo.datasets.TransitionSampler`, observations
normalised as the buffer normalises them). A TanhNormal actor and twin Q networks (MLPs of three
hidden layers of 256, ReLU; the Q networks orthogonally initialised) train SAC-style with the
CQL(H) regulariser (importance-sampled log-sum-exp over 10 random, 10 current-policy and 10
next-policy actions, weight 10, temperature 1), automatic entropy tuning (target entropy
``-act_dim``), no entropy in the backup, Adam with lr 3e-5 (actor, alpha) and 3e-4 (critics)
and a soft-updated target Q (Polyak 0.005, every step), as CORL's ``algorithms/offline/cql.py``
and ``configs/offline/cql/*/medium_v2.yaml`` (table and differences: ``docs/baselines.md``).
The evaluator runs the actor's mode (``tanh(loc)``) with ``context_len=1``; results use the
same ``results.json`` schema.

    python examples/offline_cql.py --preset cpu
    python examples/offline_cql.py --preset paper --env hopper --ratio 0.01 --seed 0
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
    depth: int = field(default=3, metadata={"help": "hidden layers (actor and Q; CORL: 3)"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the Q networks (CORL qf_lr)"})
    actor_lr: float = field(default=3e-5, metadata={"help": "Adam learning rate of the actor (CORL policy_lr)"})
    alpha_lr: float = field(default=3e-5, metadata={"help": "Adam learning rate of log alpha (CORL: policy_lr)"})
    tau: float = field(default=0.005, metadata={"help": "Polyak rate of the target Q (CORL soft_target_update_rate)"})
    cql_alpha: float = field(default=10.0, metadata={"help": "weight of the CQL regulariser (TorchRL min_q_weight)"})
    cql_temp: float = field(default=1.0, metadata={"help": "temperature of the CQL log-sum-exp"})
    cql_n_actions: int = field(default=10, metadata={"help": "sampled actions per state in the CQL term"})
    alpha_init: float = field(default=1.0, metadata={"help": "initial entropy coefficient (CORL: log alpha 0)"})
    orthogonal_init: bool = field(default=True, metadata={"help": "orthogonal init of the Q networks (CORL)"})
    normalize_reward: bool = field(default=False, metadata={
        "help": "scale rewards by 1000 / (max - min kept episode return), CORL's normalize_reward (hopper: on)"})

    def validate(self) -> None:
        super().validate()
        if min(self.actor_lr, self.alpha_lr, self.cql_temp, self.alpha_init) <= 0 or self.cql_alpha < 0:
            raise UsageError("--actor-lr, --alpha-lr, --cql-temp and --alpha-init must be > 0, --cql-alpha >= 0.")
        if self.cql_n_actions < 1 or self.hidden < 1 or self.depth < 1:
            raise UsageError("--cql-n-actions, --hidden and --depth must be >= 1.")


def _corl(env: str) -> dict:
    """CORL's configs/offline/cql/<env>/medium_v2.yaml: hopper normalises rewards."""
    return dict(normalize_reward=env == "hopper")


PRESETS = {
    # CORL's MuJoCo settings: 1M steps of 256 transitions, evaluated every 5000 steps (the
    # project's 20 episodes; one target: the policy ignores it).
    "paper": lambda env: dict(steps=1_000_000, eval_every=5000, eval_episodes=20, targets="paper-min", **_corl(env)),
    # Same data and evaluation budget as the other baselines' --preset cpu; CQL's step (30 sampled
    # actions per state through both critics) costs ~10x IQL's on a CPU, hence fewer steps.
    "cpu": lambda env: dict(steps=1000, eval_every=500, eval_episodes=5, targets="paper-min",
                            generate_transitions=50_000, log_every=50, **_corl(env)),
    "smoke": dict(hidden=32, depth=2, batch_size=16, cql_n_actions=4, steps=6, eval_every=3, eval_episodes=2,
                  targets="paper-min", eval_max_steps=30, log_every=1),
}

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_cql", "loss_alpha")


def orthogonal_init_(net) -> None:
    """CORL's ``init_module_weights(..., orthogonal_init=True)``: hidden layers orthogonal (gain
    sqrt 2), the output layer orthogonal with gain 1e-2, biases 0."""
    import math

    from torch import nn

    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    for i, m in enumerate(linears):
        nn.init.orthogonal_(m.weight, gain=1e-2 if i == len(linears) - 1 else math.sqrt(2))
        nn.init.zeros_(m.bias)


def build(cfg: Config, obs_dim: int, act_dim: int, device="cpu"):
    """``(loss, policy, optimizer, scheduler, target_updater)``: the evaluation ``policy`` writes
    ``action_pred`` from ``observation`` with the loss module's actor parameters."""
    import torch
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.data import Bounded
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import CQLLoss, SoftUpdate

    from torchrl_lamo.trainer.multi_optim import MultiOptimizer, MultiScheduler, constant_lr

    spec = Bounded(-1.0, 1.0, (act_dim,), device=device)
    actor_net = mlp(obs_dim, 2 * act_dim, cfg.hidden, cfg.depth)
    last = [m for m in actor_net.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.xavier_uniform_(last.weight, gain=1e-2)  # CORL's policy head init
    nn.init.zeros_(last.bias)
    actor = ProbabilisticActor(
        TensorDictModule(nn.Sequential(actor_net, NormalParamExtractor()), in_keys=["observation"],
                         out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], out_keys=["action"], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0})
    q_net = mlp(obs_dim + act_dim, 1, cfg.hidden, cfg.depth)
    if cfg.orthogonal_init:
        orthogonal_init_(q_net)
    qvalue = ValueOperator(q_net, in_keys=["observation", "action"])
    actor, qvalue = actor.to(device), qvalue.to(device)
    loss = CQLLoss(actor, qvalue, loss_function=cfg.loss_function, alpha_init=cfg.alpha_init, action_spec=spec,
                   target_entropy="auto", temperature=cfg.cql_temp, min_q_weight=cfg.cql_alpha,
                   max_q_backup=False, deterministic_backup=True, num_random=cfg.cql_n_actions, with_lagrange=False)
    loss.make_value_estimator(gamma=cfg.discount)
    updater = SoftUpdate(loss, tau=cfg.tau)
    optimizer = MultiOptimizer({
        "actor": torch.optim.Adam(params_of(loss, "actor_network_params"), lr=cfg.actor_lr),
        "qvalue": torch.optim.Adam(params_of(loss, "qvalue_network_params"), lr=cfg.lr),
        "alpha": torch.optim.Adam([loss.log_alpha], lr=cfg.alpha_lr),
    })
    scheduler = MultiScheduler({k: constant_lr(o) for k, o in optimizer.optimizers.items()})
    policy = evaluation_policy(actor)
    return loss, policy, optimizer, scheduler, updater


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu")
    from torchrl_lamo.datasets.transitions import TransitionSampler, return_range_reward_scale
    from torchrl_lamo.trainer.session import OfflineSession

    s = OfflineSession(cfg, "cql", "CQL").start()
    data, device = s.data, s.device
    scale = return_range_reward_scale(data) if cfg.normalize_reward else 1.0
    transitions = TransitionSampler(data, cfg.batch_size, cfg.seed, reward_scale=scale, device=device)
    loss, policy, optimizer, scheduler, updater = build(cfg, data.obs_dim, data.act_dim, device)
    params = param_counts(loss, "actor", ("qvalue",))
    trainer = s.trainer(policy, optimizer, scheduler, params=params, evaluator=s.evaluator(context_len=1),
                        stateful={"transitions": transitions},
                        extra_header={"baseline": {"reward_scale": scale, "transitions": transitions.num_transitions}},
                        trainable_state=loss.state_dict, load_trainable_state=loss.load_state_dict)

    for _ in trainer.steps():
        batch = transitions.sample()
        with trainer.autocast():
            out = loss(batch)
        trainer.update({**{k: out[k] for k in LOSS_KEYS}, "alpha": out["alpha"], "entropy": out["entropy"]})
        updater.step()  # target Q every step (CORL target_update_period 1)
    return s.report(trainer.finish())


if __name__ == "__main__":
    cli(main)
