"""LaMo's optimiser: one AdamW group over the trainable parameters, linear warm-up then constant.

AdamW runs fused (one kernel over all parameters, ``torch.optim.AdamW(fused=True)``) where torch
supports it for the parameters: about 3x faster per ``optimizer.step()`` on CPU
(``benchmarks/results/profile_step_cpu.md``). It is the same update up to float rounding (about
1e-7 on the weights after a few steps, ``tests/test_speedups.py``), not bit for bit the for-each one.
:func:`optimizer_record` says which ran, for the run's record.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["fused_adamw_supported", "make_optimizer", "optimizer_record", "warmup_constant"]

# Where torch 2.x has a fused AdamW kernel.
_FUSED_DEVICES = ("cpu", "cuda")


def fused_adamw_supported(params: list[torch.nn.Parameter]) -> bool:
    """Whether ``AdamW(fused=True)`` supports ``params``: plain (not sharded) floating-point tensors,
    all of one dtype, on CPU or CUDA. A mixed-dtype or ``DTensor`` set falls back to the default."""
    return (bool(params) and all(type(p.data) is torch.Tensor and p.is_floating_point() for p in params)
            and len({p.dtype for p in params}) == 1 and {p.device.type for p in params} <= set(_FUSED_DEVICES))


def make_optimizer(params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float, eps: float = 1e-6,
                   fused: bool | None = None):
    """One AdamW group (the reference code meant two, but only one ever applied).

    ``fused``: ``None`` uses the fused kernel where :func:`fused_adamw_supported`, else torch's
    default; ``True`` insists on it (a ``ValueError`` where unsupported); ``False`` never uses it.
    """
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("No trainable parameters: check the finetune mode.")
    supported = fused_adamw_supported(params)
    if fused and not supported:
        raise ValueError("fused AdamW needs floating-point parameters of one dtype on CPU or CUDA (not sharded); "
                         "pass fused=None to fall back to the default AdamW.")
    use = supported if fused is None else bool(fused)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, eps=eps, **({"fused": True} if use else {}))


def optimizer_record(optimizer: torch.optim.Optimizer) -> dict:
    """What the run's record says of its optimiser: the class and which implementation stepped
    (per part for a :class:`~torchrl_lamo.trainer.multi_optim.MultiOptimizer`)."""
    if hasattr(optimizer, "optimizers"):
        return {name: optimizer_record(opt) for name, opt in optimizer.optimizers.items()}
    d = getattr(optimizer, "defaults", {})
    impl = "fused" if d.get("fused") else "foreach" if d.get("foreach") else "default"
    return {"class": type(optimizer).__name__, "implementation": impl}


class _WarmupConstant:
    """``min(1, (step + 1) / warmup)``: a picklable lambda for ``LambdaLR``."""

    def __init__(self, warmup: int):
        self.warmup = max(1, int(warmup))

    def __call__(self, step: int) -> float:
        return min(1.0, (step + 1) / self.warmup)


def warmup_constant(optimizer: torch.optim.Optimizer, warmup_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup_steps`` then a constant learning rate."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, _WarmupConstant(warmup_steps))
