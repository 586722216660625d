"""How one optimiser step runs: its options (batch size, gradient clipping, precision,
``torch.compile``) and the backward pass with the clipped gradient norm."""

from __future__ import annotations

import contextlib
import dataclasses

import torch

__all__ = ["StepOptions", "backward_and_clip"]


@dataclasses.dataclass(frozen=True)
class StepOptions:
    """Args:
        batch_size: samples per step (the global batch; counted in the results' throughput).
        grad_clip: max gradient norm (``None`` / 0: not clipped; the norm is still watched).
        autocast_dtype: dtype of ``torch.autocast`` around the loss (``None``: fp32).
        device: the device of the model.
        compile: ``torch.compile`` the model in place before the first step
            (:func:`torchrl_lamo._utils.compile.compile_policy`: a ``LaMoActor``'s ``predict``
            as one graph, else ``module.compile()``; state-dict keys unchanged, so checkpoints
            resume the same with and without it); ``compile_mode``, ``compile_backend``: its
            ``mode`` and ``backend``.
    """

    batch_size: int
    grad_clip: float | None = 0.25
    autocast_dtype: torch.dtype | None = None
    device: torch.device = torch.device("cpu")
    compile: bool = False
    compile_mode: str = "default"
    compile_backend: str = "inductor"

    @classmethod
    def from_config(cls, cfg, *, autocast_dtype: torch.dtype | None, device: torch.device) -> StepOptions:
        """The options a :class:`~torchrl_lamo.trainer.config.BaseConfig` sets."""
        return cls(batch_size=cfg.batch_size, grad_clip=cfg.grad_clip, autocast_dtype=autocast_dtype,
                   device=device, compile=cfg.compile, compile_mode=cfg.compile_mode,
                   compile_backend=cfg.compile_backend)

    def autocast(self):
        """The autocast context of the forward pass (a no-op in fp32)."""
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(torch.device(self.device).type, dtype=self.autocast_dtype)


def backward_and_clip(total: torch.Tensor, optimizer: torch.optim.Optimizer, params: list,
                      grad_clip: float | None) -> torch.Tensor:
    """Zero the gradients, backpropagate ``total`` and clip: the total gradient norm before
    clipping (a tensor on the device, not read)."""
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if grad_clip:
        grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    else:  # not clipped, but an inf gradient must still stop the run (see DivergenceWatch.check)
        grad_norm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])
    if hasattr(grad_norm, "full_tensor"):  # FSDP: a DTensor, the same on every rank
        grad_norm = grad_norm.full_tensor()
    return grad_norm
