"""LoRA adapters on a causal LM's Q, K and V projections, through ``peft``.

Which parameters train is peft's own choice (``LoraConfig(bias="lora_only")``: the adapters and
the biases of the adapted projections), so no parameter-name matching is done here. It gives the
same trainable set as the name matching it replaced (checked on gpt2-tiny, llama-tiny and a
GPT-2-small-shaped model: the same names in the same order and the same counts).
"""

from __future__ import annotations

from torch import nn

from ..._utils.rng import seeded
from .kernels import use_dense_block_diagonal_matmul

__all__ = ["inject_lora"]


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
    return frozenset(name for name, p in lm.named_parameters() if p.requires_grad)
