"""LoRA adapters on a causal LM's Q, K and V projections, through ``peft``.

Which parameters train is peft's own choice (``LoraConfig(bias="lora_only")``: the adapters and
the biases of the adapted projections), so no parameter-name matching is done here. It gives the
same trainable set as the name matching it replaced (checked on gpt2-tiny, llama-tiny and a
GPT-2-small-shaped model: the same names in the same order and the same counts).

:func:`merged_lora` folds the adapters into copies of the frozen weights for no-grad evaluation and
puts the training weights back, bit for bit, after.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

from ..._utils.rng import seeded
from .kernels import use_dense_block_diagonal_matmul, use_out_of_place_lora_add

__all__ = ["inject_lora", "merged_lora"]


def inject_lora(
    lm: nn.Module,
    targets: tuple[str, ...],
    *,
    rank: int,
    alpha: float,
    dropout: float,
    fused: bool,
    fan_in_fan_out: bool,
    seed: int | None = None,
) -> frozenset[str]:
    """Inject rank-``rank`` adapters into the ``targets`` projections of ``lm``, in place.

    ``fused``: each target holds Q, K and V side by side (GPT-2's ``c_attn``); each of the three
    then gets its own rank-``rank`` adapter through a block-diagonal LoRA-B, as in the paper.
    ``fan_in_fan_out``: the targets store their weight transposed (GPT-2's ``Conv1D``). ``seed``
    seeds the adapters' initialisation. Returns the names of the parameters of ``lm`` that train
    (peft freezes every other one).
    """
    from peft import LoraConfig, inject_adapter_in_model
    from peft.tuners.lora.config import BdLoraConfig

    if rank <= 0:
        raise ValueError(f"lora_rank must be a positive integer, got {rank}.")
    kwargs = dict(target_modules=list(targets), lora_dropout=dropout, bias="lora_only", fan_in_fan_out=fan_in_fan_out)
    if fused:
        # One adapter per Q, K, V on the fused matrix: A is [3r, in] (three stacked
        # rank-r A's), B is block-diagonal with 3 blocks [out/3, r]. peft scales
        # by alpha / rank, so alpha is tripled too to keep the paper's alpha / r.
        kwargs.update(
            r=3 * rank,
            lora_alpha=3 * alpha,
            use_bdlora=BdLoraConfig(target_modules_bd_b=list(targets), nblocks=3, match_strict=True),
        )
    else:
        kwargs.update(r=rank, lora_alpha=alpha)
    with seeded(seed):
        inject_adapter_in_model(LoraConfig(**kwargs), lm)
    if fused:
        use_dense_block_diagonal_matmul(lm)
        use_out_of_place_lora_add(lm)
    return frozenset(name for name, p in lm.named_parameters() if p.requires_grad)


def _mergeable_lora_layers(model: nn.Module) -> list | None:
    """peft's LoRA ``Linear`` layers of ``model`` (``[]``: none), or ``None`` when one of them cannot
    be merged exactly: not a plain fp32 weight (bf16-stored, FSDP-sharded), adapters of another
    dtype, already merged or disabled, or a LoRA bias (merging it would change a trained bias)."""
    from peft.tuners.lora.layer import Linear as LoraLinear
    from peft.tuners.lora.layer import LoraLayer

    layers = [m for m in model.modules() if isinstance(m, LoraLayer)]
    for layer in layers:
        weight = layer.get_base_layer().weight
        active = [a for a in layer.active_adapters if a in layer.lora_A]
        if (not isinstance(layer, LoraLinear) or type(weight.data) is not torch.Tensor
                or weight.dtype != torch.float32 or layer.merged or layer.disable_adapters
                or any(layer.lora_A[a].weight.dtype != torch.float32 or layer.lora_bias[a] for a in active)):
            return None
    return layers


@contextlib.contextmanager
def merged_lora(model: nn.Module) -> Iterator[bool]:
    """Within the block, every LoRA layer of ``model`` runs as one matmul on ``W + B A * scaling``.

    For evaluation only (no grad, eval mode: LoRA dropout off). The merge goes into a copy of each
    frozen weight and the original tensors are put back after, so the training weights come back
    bit for bit (an unmerge by subtraction would not: ``(W + d) - d != W`` in floating point).
    Yields whether it merged: ``False`` (nothing done) when ``model`` has no LoRA layer or one that
    cannot be merged exactly (see :func:`_mergeable_lora_layers`).
    """
    if torch.is_grad_enabled() or model.training:
        raise RuntimeError("merged_lora is for evaluation: call it under torch.no_grad() with the model in eval mode.")
    layers = _mergeable_lora_layers(model)
    if not layers:
        yield False
        return
    saved = []
    try:
        for layer in layers:
            weight = layer.get_base_layer().weight
            saved.append((layer, weight, weight.data))
            weight.data = weight.data.clone()
            layer.merge()
        yield True
    finally:
        for layer, weight, original in reversed(saved):
            layer.merged_adapters.clear()
            weight.data = original
