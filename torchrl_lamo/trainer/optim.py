"""LaMo's optimiser: one AdamW group over the trainable parameters, linear warm-up then constant."""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["make_optimizer", "warmup_constant"]


def make_optimizer(params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float, eps: float = 1e-6):
    """One AdamW group (the reference code meant two, but only one ever applied)."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("No trainable parameters: check the finetune mode.")
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, eps=eps)


class _WarmupConstant:
    """``min(1, (step + 1) / warmup)``: a picklable lambda for ``LambdaLR``."""

    def __init__(self, warmup: int):
        self.warmup = max(1, int(warmup))

    def __call__(self, step: int) -> float:
        return min(1.0, (step + 1) / self.warmup)


def warmup_constant(optimizer: torch.optim.Optimizer, warmup_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup_steps`` then a constant learning rate."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, _WarmupConstant(warmup_steps))
