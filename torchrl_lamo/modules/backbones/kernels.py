"""Module swaps that compute the same function with fewer kernels (parameters untouched).

transformers' Python tanh-GELU becomes PyTorch's fused one; peft's block-diagonal LoRA-B
becomes one dense matmul, and its LoRA add on the projection's output is done out of place (swaps on
peft internals, each done only on the exact class it replaces).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["use_dense_block_diagonal_matmul", "use_fused_tanh_gelu", "use_out_of_place_lora_add"]


def use_fused_tanh_gelu(model: nn.Module) -> None:
    """Swap GPT-2's Python tanh-GELU (``gelu_new``: ~8 elementwise kernels) for PyTorch's
    fused ``gelu(approximate="tanh")``: the same function (differences ~1e-7), one kernel."""
    from transformers.activations import ACT2FN, NewGELUActivation

    fused = ACT2FN["gelu_pytorch_tanh"]
    for module in model.modules():
        for name, child in module.named_children():
            if type(child) is NewGELUActivation:
                setattr(module, name, fused)


def use_dense_block_diagonal_matmul(model: nn.Module) -> None:
    """Make peft's block-diagonal LoRA-B run as one dense matmul.

    peft computes ``x @ blockdiag(B)`` with an einsum that permutes ``x`` and the
    output into and out of a batched matmul (two full copies of a ``[tokens, 3*hidden]``
    tensor per call, forward and backward). Materialising the tiny block-diagonal
    matrix (``[3*hidden, 3r]``) and calling one ``F.linear`` gives the same values and
    gradients with contiguous outputs. Parameters are untouched.
    """
    from peft.tuners.lora.variants import BlockDiagonalLinear

    dense_cls = _dense_block_diagonal_class()
    for module in model.modules():
        if type(module) is BlockDiagonalLinear:
            module.__class__ = dense_cls


def _dense_block_diagonal_class():
    from peft.tuners.lora.variants import BlockDiagonalLinear

    class DenseBlockDiagonalLinear(BlockDiagonalLinear):
        """peft's block-diagonal linear, computed as one dense ``F.linear``."""

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return F.linear(x, self.weight_as_blockdiagonal_matrix())

    return DenseBlockDiagonalLinear



def use_out_of_place_lora_add(model: nn.Module, out_of_place: bool = True) -> int:
    """Make peft's block-diagonal LoRA (``use_bdlora``) add its update out of place.

    peft's ``BdLoraLinearVariant.forward`` does ``result += lora_B(lora_A(x)) * scaling`` on the
    base layer's output. For GPT-2's ``Conv1D`` that output is a view of the ``addmm`` result, so
    autograd records a ``CopySlices`` node whose backward clones and zero-fills the whole
    ``[B, 3K, 3*hidden]`` gradient (about 10% of the fp32 GPT-2 step went to copies;
    ``benchmarks/results/profile_step_cpu.md``). ``result + ...`` computes the same values and
    gradients without it. ``out_of_place=False`` puts peft's own variant back (benchmarks' "before").
    Returns how many adapters were swapped.
    """
    from peft.tuners.lora.layer import LoraLayer
    from peft.tuners.lora.variants import BdLoraLinearVariant

    ours = _out_of_place_bdlora_class()
    old, new = (BdLoraLinearVariant, ours) if out_of_place else (ours, BdLoraLinearVariant)
    swapped = 0
    for module in model.modules():
        if not isinstance(module, LoraLayer):
            continue
        for name, variant in module.lora_variant.items():
            if type(variant) is old:
                module.lora_variant[name] = new()
                swapped += 1
    return swapped


@functools.cache
def _out_of_place_bdlora_class():
    from peft.tuners.lora.variants import BdLoraLinearVariant

    class OutOfPlaceBdLoraLinearVariant(BdLoraLinearVariant):
        """peft's block-diagonal LoRA variant, with ``result + delta`` instead of ``result += delta``
        (the same dropout, cast and scaling, in peft's order)."""

        @staticmethod
        def forward(module, active_adapter: str, x: torch.Tensor, result: torch.Tensor, **kwargs) -> torch.Tensor:
            lora_A, lora_B = module.lora_A[active_adapter], module.lora_B[active_adapter]
            x = module._cast_input_dtype(module.lora_dropout[active_adapter](x), lora_A.weight.dtype)
            return result + lora_B(lora_A(x)) * module.scaling[active_adapter]

    return OutOfPlaceBdLoraLinearVariant
