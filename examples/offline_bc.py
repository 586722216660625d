"""Baseline: behaviour cloning (an MLP on states) on the same data, sampler and evaluator as LaMo.

The policy is ``a = tanh(MLP(s))`` (two hidden layers of 256, ReLU, as CORL's BC; on Atari the
DQN CNN torso and a linear layer of logits, trained with a masked cross-entropy) in a
``TensorDictModule`` (``observation -> action_pred``), trained with a masked MSE on the
dataset's actions. Segments come from the same ratio-subsampled buffer and sampler (with
``context_len=1`` each sample is one transition drawn uniformly over the kept data);
evaluation uses the same batched evaluator, which runs the module directly (BC ignores the
target return, so one target is enough). Results use the same ``results.json`` schema.

    python examples/offline_bc.py --preset cpu
    python examples/offline_bc.py --preset paper --env hopper --ratio 0.01 --seed 0
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning (see offline_lamo.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dataclasses import dataclass, field  # noqa: E402

from torchrl_lamo.utils import cuda_present  # noqa: E402
from torchrl_lamo.trainer.config import BaseConfig, UsageError, cli, parse_config  # noqa: E402


@dataclass
class Config(BaseConfig):
    hidden: int = field(default=256, metadata={"help": "MLP width"})
    depth: int = field(default=2, metadata={"help": "hidden layers"})
    context_len: int = field(default=1, metadata={"help": "segment length sampled (BC uses every valid step)"})
    batch_size: int = field(default=256, metadata={"help": "segments per step"})
    lr: float = field(default=3e-4, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=0.0, metadata={"help": "AdamW weight decay"})
    adam_eps: float = field(default=1e-8, metadata={"help": "AdamW eps"})
    warmup_steps: int = field(default=1, metadata={"help": "linear warm-up steps, then constant"})
    grad_clip: float = field(default=0.0, metadata={"help": "global grad-norm clip (0: off)"})

    def validate(self) -> None:
        super().validate()
        for name in ("hidden", "depth"):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name} {getattr(self, name)}: must be >= 1.")


BASE_PRESETS = {
    "paper": dict(steps=100_000, eval_every=2500, eval_episodes=20, targets="paper"),
    # Same data and evaluation budget as offline_lamo.py --preset cpu.
    "cpu": dict(precision="fp32", steps=400, eval_every=200, eval_episodes=5, targets="paper-min", generate_transitions=50_000),
    "smoke": dict(precision="fp32", hidden=32, batch_size=16, steps=6, eval_every=3, eval_episodes=2, targets="paper-min",
                  eval_max_steps=30, log_every=1),
}
# On Atari, the step and evaluation budget of offline_lamo.py's Atari presets (docs/atari.md), so BC
# trains as long as LaMo and plays the same capped games: full games (27,000 agent steps) for paper;
# 1,500 steps and one evaluation of 3 episodes capped at 2,500 agent steps for cpu.
ATARI = {"paper": dict(eval_max_steps=27_000),
         "cpu": dict(steps=1500, eval_every=1500, eval_episodes=3, eval_max_steps=2500),
         "smoke": {}}
# On Kitchen, offline_lamo.py's Kitchen cpu budget (2,000 steps, evaluated every 250).
KITCHEN = {"paper": {}, "cpu": dict(steps=2000, eval_every=250), "smoke": {}}


def _by_task(name: str):
    def preset(env: str) -> dict:
        from torchrl_lamo.envs.tasks import get_task

        try:
            task = get_task(env)
        except ValueError:
            return dict(BASE_PRESETS[name])  # validation reports the unknown env
        return {**BASE_PRESETS[name], **(ATARI[name] if task.is_atari else KITCHEN[name] if task.is_kitchen else {})}
    return preset


PRESETS = {name: _by_task(name) for name in BASE_PRESETS}  # parse_config calls each with --env


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu")
    from tensordict.nn import TensorDictModule
    from torch import nn

    from torchrl_lamo.trainer.optim import make_optimizer, warmup_constant
    from torchrl_lamo.trainer.session import OfflineSession

    s = OfflineSession(cfg, "bc", "BC").start()
    data, device = s.data, s.device

    # ---- model: tanh(MLP(s)) as a TensorDict module the evaluator runs directly
    layers, d = [], data.obs_dim
    for _ in range(cfg.depth):
        layers += [nn.Linear(d, cfg.hidden), nn.ReLU()]
        d = cfg.hidden
    discrete = data.num_actions is not None
    if discrete:  # Atari: the DQN CNN torso on the stacked frames, then logits over the actions
        net = _FramesNet(data.obs_shape, cfg.hidden, data.act_dim)
    else:
        net = nn.Sequential(*layers, nn.Linear(d, data.act_dim), nn.Tanh())
    policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action_pred"]).to(device)
    n_params = sum(p.numel() for p in policy.parameters())
    params = {"total": n_params, "trainable": n_params, "backbone_trainable": 0, "backbone_total": 0}

    optimizer = make_optimizer(policy.parameters(), cfg.lr, cfg.weight_decay, cfg.adam_eps)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)
    trainer = s.trainer(policy, optimizer, scheduler, params=params, evaluator=s.evaluator(context_len=1),
                        trainable_state=policy.state_dict, load_trainable_state=policy.load_state_dict)

    # ---- the loop: masked MSE on the dataset's actions (discrete: masked cross-entropy)
    for _ in trainer.steps():
        batch = data.sample().to(device)
        with trainer.autocast():
            pred = policy(batch.copy())["action_pred"].float()
        if discrete:
            err = nn.functional.cross_entropy(pred.flatten(0, -2), batch["action"].flatten(), reduction="none")
            err = err.view(batch["mask"].shape)
        else:
            err = (pred - batch["action"]).pow(2).mean(-1)
        mask = batch["mask"]
        trainer.update({"loss_action": (err * mask).sum() / mask.sum().clamp_min(1)})
    return s.report(trainer.finish())


def _FramesNet(obs_shape, hidden: int, num_actions: int):
    """Frames ``[*B, C, H, W]`` -> logits ``[*B, A]``: the DQN torso (torchrl_lamo.modules.tokens) + a linear head."""
    from torch import nn

    from torchrl_lamo.modules.tokens import make_state_encoder

    class FramesNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.torso = make_state_encoder("cnn", tuple(obs_shape), hidden)
            self.head = nn.Linear(hidden, num_actions)

        def forward(self, obs):
            lead = obs.shape[:-3]
            return self.head(self.torso(obs.reshape(-1, *obs.shape[-3:]))).reshape(*lead, num_actions)

    return FramesNet()


if __name__ == "__main__":
    cli(main)
