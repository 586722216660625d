"""Frozen matmul weights stored once in bf16: which ones, and the autocast their use needs.

For bf16 autocast training with a frozen LM (``lora`` and ``frozen`` modes): autocast casts every
fp32 weight of a ``linear``/``addmm`` to bf16 at every call and caches only the casts of weights
that require grad, so the ~85M frozen GPT-2 weights were re-cast in every forward (~16% of a bf16
step on an AMX CPU). Casting them once gives the same bf16 tensors autocast would have made
(round to nearest even), so the forward, the loss and the gradients are unchanged (tested in
``tests/test_precision.py``). :meth:`LanguageBackbone.cast_frozen_` is the entry point.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

__all__ = ["cast_", "castable_frozen_parameters", "stored_dtype_autocast"]


def castable_frozen_parameters(lm: nn.Module) -> list[tuple[str, nn.Parameter]]:
    """The frozen parameters of ``lm`` autocast would cast to its lower precision at every call.

    Those of matmul layers only -- ``nn.Linear``, GPT-2's ``Conv1D`` (``addmm``) and
    ``nn.Conv1d/2d/3d``, peft's wrapped base layers included -- whose every owner is such a
    layer: the LM head (tied to the token embedding, whose lookup autocast leaves in fp32),
    embeddings and norms (LayerNorm / RMSNorm run in fp32 on fp32 weights under autocast;
    CPU's ``layer_norm`` refuses a bf16 weight with an fp32 input) keep their dtype.
    """
    from transformers.pytorch_utils import Conv1D

    matmul_types = (nn.Linear, Conv1D, nn.Conv1d, nn.Conv2d, nn.Conv3d)
    head = lm.get_output_embeddings() if hasattr(lm, "get_output_embeddings") else None
    owners: dict[int, list[nn.Module]] = {}
    named: dict[int, tuple[str, nn.Parameter]] = {}
    for mod_name, module in lm.named_modules(remove_duplicate=False):
        for p_name, param in module.named_parameters(recurse=False):
            owners.setdefault(id(param), []).append(module)
            named.setdefault(id(param), (f"{mod_name}.{p_name}" if mod_name else p_name, param))
    out = []
    for key, (name, param) in named.items():
        mods = owners[key]
        if param.requires_grad or not param.is_floating_point():
            continue
        if all(isinstance(m, matmul_types) and m is not head for m in mods):
            out.append((name, param))
    return out


@torch.no_grad()
def cast_(params: list[nn.Parameter], dtype: torch.dtype) -> None:
    """Store ``params`` in ``dtype``, in place (the same Parameter objects, new data)."""
    for p in params:
        p.data = p.data.to(dtype)


def stored_dtype_autocast(dtype: torch.dtype | None, ref: torch.Tensor) -> tuple[contextlib.AbstractContextManager, bool]:
    """``(context, entered)``: autocast to ``dtype`` (the frozen weights' stored dtype) when the
    weights are stored in it and the caller is not already under autocast on ``ref``'s device."""
    if dtype is None or torch.is_autocast_enabled(ref.device.type):
        return contextlib.nullcontext(), False
    return torch.autocast(ref.device.type, dtype=dtype), True
