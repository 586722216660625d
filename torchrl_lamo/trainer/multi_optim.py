"""Several optimisers (actor, critic, value, alpha) as the one optimiser and one scheduler
:class:`~torchrl_lamo.trainer.loop.OfflineTrainer` drives.

The trainer does ``zero_grad``, one ``backward`` of the sum of the ``loss_*`` terms, an optional
global grad-norm clip over ``param_groups``, ``step`` and ``scheduler.step``. That equals
separate per-network updates computed from the same parameters when each loss term reaches only
its own network's parameters, which holds for TorchRL's ``IQLLoss``, ``CQLLoss`` and
``TD3BCLoss`` (they read the other networks through detached or target parameters;
``tests/test_value_baselines.py`` checks it).
A parameter left without a gradient in a step (TD3+BC's actor between delayed updates) is
skipped by its optimiser, as if that optimiser had not stepped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

__all__ = ["MultiOptimizer", "MultiScheduler", "constant_lr"]


class MultiOptimizer:
    """Named optimisers behind one optimiser's interface (``param_groups`` in name order)."""

    def __init__(self, optimizers: Mapping[str, torch.optim.Optimizer]):
        if not optimizers:
            raise ValueError("MultiOptimizer needs at least one optimizer")
        self.optimizers = dict(optimizers)
        seen: set[int] = set()
        for name, opt in self.optimizers.items():
            for g in opt.param_groups:
                for p in g["params"]:
                    if id(p) in seen:
                        raise ValueError(f"a parameter of optimizer {name!r} is also in another one")
                    seen.add(id(p))

    @property
    def param_groups(self) -> list[dict]:
        return [g for opt in self.optimizers.values() for g in opt.param_groups]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        for opt in self.optimizers.values():
            opt.step()

    def state_dict(self) -> dict[str, Any]:
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        missing = set(self.optimizers) - set(state_dict)
        if missing:
            raise KeyError(f"the saved optimizer state has no {', '.join(sorted(missing))}")
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state_dict[name])

    def __getitem__(self, name: str) -> torch.optim.Optimizer:
        return self.optimizers[name]


class MultiScheduler:
    """Named per-optimiser LR schedulers stepped together; ``get_last_lr`` lists every group's
    learning rate in the :class:`MultiOptimizer`'s order (the trainer logs the first as ``lr``)."""

    def __init__(self, schedulers: Mapping[str, Any]):
        self.schedulers = dict(schedulers)

    def step(self) -> None:
        for s in self.schedulers.values():
            s.step()

    def get_last_lr(self) -> list[float]:
        return [lr for s in self.schedulers.values() for lr in s.get_last_lr()]

    def state_dict(self) -> dict[str, Any]:
        return {name: s.state_dict() for name, s in self.schedulers.items()}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        for name, s in self.schedulers.items():
            s.load_state_dict(state_dict[name])


def constant_lr(optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LambdaLR:
    """A constant learning rate (a picklable, checkpointable schedule)."""
    from .optim import warmup_constant

    return warmup_constant(optimizer, 1)
