"""What the value-based baselines (``examples/offline_{iql,cql,td3bc}.py``) share: the config
fields of a one-state policy trained on transitions with CORL's conventions, the networks'
MLP, and the evaluation policy (the actor's deterministic action as ``action_pred``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from .._utils.errors import UsageError
from .config import BaseConfig

__all__ = ["ValueBasedConfig", "mlp", "params_of", "evaluation_policy", "param_counts"]


@dataclass
class ValueBasedConfig(BaseConfig):
    hidden: int = field(default=256, metadata={"help": "MLP width (actor and critics)"})
    depth: int = field(default=2, metadata={"help": "hidden layers (actor and critics)"})
    context_len: int = field(default=1, metadata={"help": "kept at 1: the policy sees one state"})
    batch_size: int = field(default=256, metadata={"help": "transitions per step"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the critics"})
    actor_lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the actor"})
    weight_decay: float = field(default=0.0, metadata={"help": "unused (Adam without weight decay, as CORL)"})
    warmup_steps: int = field(default=0, metadata={"help": "unused (no warm-up, as CORL)"})
    grad_clip: float = field(default=0.0, metadata={"help": "global grad-norm clip (0: off, as CORL)"})
    precision: Literal["auto", "fp32", "bf16"] = field(default="fp32", metadata={
        "help": "autocast dtype of the forward passes (default fp32, as CORL)"})
    discount: float = field(default=0.99, metadata={"help": "gamma"})
    tau: float = field(default=0.005, metadata={"help": "Polyak rate of the target networks"})
    loss_function: str = field(default="l2", metadata={"help": "Q regression loss: l2 (CORL), l1 or smooth_l1"})

    def validate(self) -> None:
        super().validate()
        if self.context_len != 1:
            raise UsageError(f"--context-len {self.context_len}: this policy sees one state; use 1.")
        if not 0.0 < self.tau <= 1.0 or not 0.0 < self.discount <= 1.0:
            raise UsageError("--tau and --discount must be in (0, 1].")
        if self.actor_lr <= 0 or self.hidden < 1 or self.depth < 1:
            raise UsageError("--actor-lr must be > 0, --hidden and --depth >= 1.")
        if self.loss_function not in ("l2", "l1", "smooth_l1"):
            raise UsageError(f"--loss-function {self.loss_function}: choose l2, l1 or smooth_l1.")


def mlp(d_in: int, d_out: int, hidden: int, depth: int):
    """``depth`` hidden ReLU layers of ``hidden``; several inputs are concatenated (TorchRL's MLP)."""
    from torch import nn
    from torchrl.modules import MLP

    return MLP(in_features=d_in, out_features=d_out, num_cells=[hidden] * depth, activation_class=nn.ReLU)


def params_of(loss, prefix: str) -> list:
    """The loss module's parameters under ``prefix`` (e.g. ``actor_network_params``)."""
    return [p for name, p in loss.named_parameters() if name.split(".")[0] == prefix]


def param_counts(loss, actor: str, critics: tuple[str, ...]) -> dict[str, int]:
    """The results' ``params`` entry: every network trains; no backbone."""
    n = {k: sum(p.numel() for p in params_of(loss, f"{k}_network_params")) for k in (actor, *critics)}
    total = sum(n.values())
    return {"total": total, "trainable": total, "backbone_trainable": 0, "backbone_total": 0,
            "actor": n[actor], "critic": total - n[actor]}


def evaluation_policy(actor):
    """The actor with its action copied to ``action_pred``, which the evaluator reads (run in
    deterministic exploration mode, so a TanhNormal actor gives its mode)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torch import nn

    return TensorDictSequential(actor, TensorDictModule(nn.Identity(), in_keys=["action"], out_keys=["action_pred"]))
