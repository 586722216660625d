"""The next-token cross-entropy of a causal LM's head, computed in chunks of tokens.

Why this loss lives here and not in ``objectives/``: the language path's public entry point is
:meth:`LanguageBackbone.language_loss <torchrl_lamo.modules.backbones.LanguageBackbone.language_loss>`
(the backbone alone knows its head, whether that head is frozen and which autocast its stored
weights need), and ``modules`` sit below ``objectives`` in the layering (``tests/test_layout.py``).
So the loss is a stateless function in a part below both, used by the backbone and re-exported
by :mod:`torchrl_lamo.objectives` beside the losses that build on it.

Neither path keeps a ``[tokens, vocab]`` fp32 logits tensor for backward:

* a frozen ``nn.Linear`` head (LoRA and frozen modes): :class:`FrozenHeadCrossEntropy` forms
  ``d CE / d hidden`` in the forward pass (two head matmuls per chunk, nothing recomputed);
* any other head: each chunk's logits are recomputed in backward (activation checkpointing).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

__all__ = ["FrozenHeadCrossEntropy", "chunked_cross_entropy_sum"]


class FrozenHeadCrossEntropy(torch.autograd.Function):
    """Summed next-token CE of ``hidden [n, d]`` under a frozen head ``weight [V, d]``.

    Chunk by chunk, the forward pass computes the logits, the loss and, because
    ``d CE / d logits = softmax - onehot`` is known right there, the gradient with respect
    to ``hidden``. Only that ``[n, d]`` gradient is kept for backward: no ``[n, V]`` logits
    are stored and none are recomputed. Labels ``-100`` are ignored.
    """

    @staticmethod
    def forward(ctx, hidden, weight, bias, labels, chunk_size: int):
        grad_hidden = torch.empty_like(hidden)
        total = torch.zeros((), dtype=torch.float32, device=hidden.device)
        # The head cast once per call, not twice per chunk: under autocast to its dtype (the same
        # bf16 values autocast's own per-call cast of this frozen weight gives), else to hidden's.
        dev = hidden.device.type
        dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else hidden.dtype
        weight = weight.to(dtype)
        bias = None if bias is None else bias.to(dtype)
        for start in range(0, hidden.shape[0], chunk_size):
            h, y = hidden[start : start + chunk_size], labels[start : start + chunk_size]
            logits = F.linear(h, weight, bias).float()
            valid = y != -100
            y0 = y.clamp_min(0)
            lse = torch.logsumexp(logits, dim=-1)
            total += ((lse - logits.gather(1, y0[:, None]).squeeze(1)) * valid).sum()
            probs = logits.sub_(lse[:, None]).exp_()  # softmax, in place of the logits
            probs.scatter_add_(1, y0[:, None], -torch.ones_like(probs[:, :1]))
            probs.mul_(valid[:, None])
            grad_hidden[start : start + chunk_size] = (probs.to(h.dtype) @ weight).to(hidden.dtype)
        ctx.save_for_backward(grad_hidden)
        return total

    @staticmethod
    def backward(ctx, grad_total):
        (grad_hidden,) = ctx.saved_tensors
        return grad_hidden * grad_total.to(grad_hidden.dtype), None, None, None, None


def _chunk_ce_sum(head: nn.Module, hidden: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    logits = head(hidden)
    return F.cross_entropy(logits.float(), labels, ignore_index=-100, reduction="sum")


def chunked_cross_entropy_sum(hidden: torch.Tensor, head: nn.Module, labels: torch.Tensor,
                              chunk_size: int = 1024) -> torch.Tensor:
    """Summed (fp32) cross-entropy of ``head(hidden)`` ``[n, V]`` against ``labels`` ``[n]``
    (``-100`` ignored), ``chunk_size`` tokens at a time; divide by the valid count for the mean."""
    head_frozen = isinstance(head, nn.Linear) and not any(p.requires_grad for p in head.parameters())
    if torch.is_grad_enabled() and hidden.requires_grad and head_frozen:
        return FrozenHeadCrossEntropy.apply(hidden, head.weight, head.bias, labels, chunk_size)
    total = hidden.new_zeros((), dtype=torch.float32)
    for start in range(0, hidden.shape[0], chunk_size):
        h, y = hidden[start : start + chunk_size], labels[start : start + chunk_size]
        if torch.is_grad_enabled() and h.requires_grad:
            total = total + checkpoint(_chunk_ce_sum, head, h, y, use_reentrant=False)
        else:
            total = total + _chunk_ce_sum(head, h, y)
    return total
