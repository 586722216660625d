"""Module swaps that compute the same function with fewer kernels (parameters untouched).

transformers' Python tanh-GELU becomes PyTorch's fused one; peft's block-diagonal LoRA-B
becomes one dense matmul (a class swap on a peft internal, done only on the exact class).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["use_dense_block_diagonal_matmul", "use_fused_tanh_gelu"]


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

