"""A Hugging Face causal LM used as LaMo's transformer: :class:`LanguageBackbone`.

Two entry points:

* :meth:`LanguageBackbone.forward_embeds` -- the RL path: token embeddings built by
  LaMo go through the (adapted) blocks with an attention mask; the LM's own
  learned position table is not used (LaMo adds a timestep embedding instead).
* :meth:`LanguageBackbone.language_loss` -- the auxiliary language path: token ids
  go through the LM's own token embedding, positions, the same adapted blocks and
  the LM head, and the next-token cross-entropy is computed in chunks
  (:mod:`torchrl_lamo.functional.chunked_ce`) so no full ``[tokens, vocab]`` fp32 logits
  tensor is ever kept for backward. Its attention dropout can be switched off
  (:attr:`BackboneConfig.language_attn_dropout`).

What trains is chosen by :meth:`LanguageBackbone.set_finetune_mode` (LoRA from :mod:`.lora`);
the frozen weights may be stored in bf16 once (:meth:`LanguageBackbone.cast_frozen_`,
:mod:`.storage`).
"""

from __future__ import annotations

import contextlib
import inspect

import torch
from torch import nn

from ...functional.chunked_ce import chunked_cross_entropy_sum
from .config import BackboneConfig
from .kernels import use_fused_tanh_gelu
from .lora import inject_lora
from .registry import FAMILIES
from .storage import cast_, castable_frozen_parameters, stored_dtype_autocast

__all__ = ["LanguageBackbone", "decoder_of"]


def decoder_of(lm: nn.Module) -> nn.Module:
    """The decoder stack inside a causal LM (``lm.transformer`` for GPT-2, ``lm.model`` for Llama)."""
    return lm.get_decoder() if hasattr(lm, "get_decoder") else lm.base_model


class _ZeroPositions:
    """Forward hook that turns an absolute position table's output into zeros while active."""

    def __init__(self):
        self.active = False

    def __call__(self, module, args, output):
        return torch.zeros_like(output) if self.active else output


class LanguageBackbone(nn.Module):
    """A Hugging Face causal LM used as LaMo's transformer.

    Build it with :func:`load_backbone`. ``self.lm`` is the real
    ``AutoModelForCausalLM`` (adapters are injected into it in place by
    :meth:`set_finetune_mode`).
    """

    def __init__(self, lm: nn.Module, config: BackboneConfig):
        super().__init__()
        self.lm = lm
        self.backbone_config = config
        self.family = lm.config.model_type
        decoder = decoder_of(lm)
        if decoder is None or not hasattr(decoder, "forward"):
            decoder = lm.base_model
        if "inputs_embeds" not in inspect.signature(decoder.forward).parameters:
            raise TypeError(
                f"Backbone {config.name!r} ({type(decoder).__name__}) does not accept `inputs_embeds`; "
                "LaMo feeds its own token embeddings, so it needs a decoder that does."
            )
        self._decoder_ref = [decoder]  # not a registered child: it already lives inside self.lm
        self.hidden_size = lm.config.hidden_size
        self.num_layers = lm.config.num_hidden_layers
        family = FAMILIES.get(self.family, {})
        self.qkv_modules: tuple[str, ...] = family.get("qkv", ())
        self.fused_qkv: bool = family.get("fused_qkv", False)
        self._zero_positions = _ZeroPositions()
        for pos_name in family.get("positions", ()):
            table = getattr(decoder, pos_name, None)
            if table is not None:
                table.register_forward_hook(self._zero_positions)
        use_fused_tanh_gelu(lm)
        self.finetune = "full"
        self._cast_params: list[nn.Parameter] = []  # the frozen weights cast_frozen_ stored in low precision

    @property
    def decoder(self) -> nn.Module:
        return self._decoder_ref[0]

    # ------------------------------------------------------------------ frozen weights in bf16
    def _castable_frozen_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """The frozen matmul weights :meth:`cast_frozen_` stores (see :func:`.storage.castable_frozen_parameters`)."""
        return castable_frozen_parameters(self.lm)

    @property
    def frozen_dtype(self) -> torch.dtype | None:
        """The dtype :meth:`cast_frozen_` stored the frozen matmul weights in (``None``: not cast)."""
        if not self._cast_params or self._cast_params[0].dtype == torch.float32:
            return None
        return self._cast_params[0].dtype

    @torch.no_grad()
    def cast_frozen_(self, dtype: torch.dtype | None = torch.bfloat16) -> int:
        """Store the backbone's frozen matmul weights in ``dtype`` once, in place.

        For bf16 autocast training with a frozen LM (``lora`` and ``frozen`` modes; why:
        :mod:`.storage`): the same bf16 tensors autocast would make at every call, made once, so
        the forward, the loss and the gradients are unchanged (tested). What stays fp32: every trainable
        parameter (LoRA A/B, the adapted biases -- the optimiser's master weights), the token
        embedding and the head tied to it, positions and norms (see
        :meth:`_castable_frozen_parameters`). In ``full`` mode nothing is frozen and nothing is
        cast (the LM's weights are master weights).

        ``dtype=None`` is a no-op (an fp32 run); ``torch.float32`` casts the weights back (they
        keep their bf16-rounded values). Afterwards :meth:`forward_embeds` and
        :meth:`language_loss` called outside autocast enter ``torch.autocast(dtype)``
        themselves (their results come back in the input's dtype), so a held-out evaluation in
        an fp32 context still runs. A checkpoint (trainable weights only) is unaffected.
        Returns the number of parameters cast.
        """
        if dtype is None:
            return 0
        if not dtype.is_floating_point:
            raise ValueError(f"cast_frozen_ needs a floating dtype, got {dtype}.")
        if self.finetune == "full":
            return 0
        params = self._cast_params or [p for _, p in self._castable_frozen_parameters()]
        cast_(params, dtype)
        self._cast_params = params
        return len(params)

    def _stored_dtype_autocast(self, ref: torch.Tensor) -> tuple[contextlib.AbstractContextManager, bool]:
        return stored_dtype_autocast(self.frozen_dtype, ref)

    # ------------------------------------------------------------------ finetuning
    def set_finetune_mode(
        self,
        mode: str,
        *,
        lora_rank: int = 16,
        lora_alpha: float = 32.0,
        lora_dropout: float = 0.1,
        target_modules: tuple[str, ...] | None = None,
        seed: int | None = None,
    ) -> None:
        """Choose what trains inside the backbone.

        * ``"lora"``: every pre-trained weight frozen; LoRA adapters (``peft``) on the
          Q, K and V projections, rank ``lora_rank`` *for each of* Q, K and V (on a fused
          QKV matrix this is a block-diagonal LoRA-B, so Q, K and V keep separate
          adapters as in the paper); the biases of the adapted projections train.
        * ``"full"``: everything trains.
        * ``"frozen"``: nothing inside the backbone trains.
        """
        if mode not in ("lora", "full", "frozen"):
            raise ValueError(f"Unknown finetune mode {mode!r}; choose one of 'lora', 'full', 'frozen'.")
        if self.frozen_dtype is not None and mode != self.finetune:
            raise ValueError(f"The frozen weights are stored in {self.frozen_dtype} (cast_frozen_); "
                             "build a new backbone to change the finetune mode.")
        if self.finetune == "lora" and mode != "lora":
            raise ValueError("LoRA adapters are already injected; build a new backbone to change mode.")
        if mode == "lora" and self.finetune != "lora":
            self._inject_lora(lora_rank, lora_alpha, lora_dropout, target_modules, seed)
        for name, param in self.lm.named_parameters():
            if mode == "full":
                param.requires_grad_(True)
            elif mode == "frozen":
                param.requires_grad_(False)
            else:
                param.requires_grad_(name in self._lora_trainable)
        self.finetune = mode

    def _inject_lora(self, rank, alpha, dropout, target_modules, seed):
        targets = tuple(target_modules) if target_modules else self.qkv_modules
        if not targets:
            raise ValueError(
                f"No known Q/K/V projection names for model type {self.family!r}; pass "
                "target_modules=(...) naming the attention projections to adapt."
            )
        self._lora_trainable = inject_lora(
            self.lm, targets, rank=rank, alpha=alpha, dropout=dropout, seed=seed,
            fused=self.fused_qkv and target_modules is None,
            fan_in_fan_out=self.family == "gpt2",  # GPT-2 stores its projections as Conv1D
        )

    _lora_trainable: frozenset[str] = frozenset()  # what peft made trainable (adapters, adapted biases)

    # ------------------------------------------------------------------ forward paths
    def forward_embeds(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor | None = None) -> torch.Tensor:
        """RL path: run embeddings ``[B, T, H]`` through the blocks, return ``[B, T, H]``.

        The absolute position table (GPT-2's ``wpe``) is switched off for this call:
        LaMo supplies its own timestep embedding.
        """
        ctx, entered = self._stored_dtype_autocast(inputs_embeds)
        self._zero_positions.active = True
        try:
            with ctx:
                out = self.decoder(inputs_embeds=inputs_embeds, attention_mask=attention_mask, use_cache=False)
        finally:
            self._zero_positions.active = False
        hidden = out.last_hidden_state
        return hidden.to(inputs_embeds.dtype) if entered else hidden

    @property
    def language_attn_dropout(self) -> bool:
        """Whether :meth:`language_loss` keeps attention dropout (see :class:`BackboneConfig`)."""
        return self.backbone_config.language_attn_dropout

    @language_attn_dropout.setter
    def language_attn_dropout(self, value: bool) -> None:
        self.backbone_config.language_attn_dropout = bool(value)

    def _attention_modules(self) -> list[nn.Module]:
        """The self-attention modules of the blocks (``GPT2Attention``, ``LlamaAttention``, ...)."""
        found = [m for m in self.decoder.modules() if type(m).__name__.endswith("Attention")]
        if not found:
            raise ValueError(
                f"No attention modules (class name ending in 'Attention') found in backbone "
                f"{self.backbone_config.name!r}; language_attn_dropout=False cannot be applied."
            )
        return found

    @contextlib.contextmanager
    def _attention_dropout_off(self):
        """Attention-probability dropout off, everything else as it is.

        Hugging Face attention modules apply that dropout only while their own
        ``training`` flag is set (``dropout=p if self.training else 0.0``; GPT-2's eager
        path also through its ``attn_dropout`` child). Those flags alone are cleared --
        not recursively, so the residual dropout and the LoRA dropout inside the same
        module keep their mode -- and restored afterwards.
        """
        saved = []
        for module in self._attention_modules():
            saved.append((module, module.training))
            for child_name in ("attn_dropout", "attention_dropout"):
                child = getattr(module, child_name, None)
                if isinstance(child, nn.Dropout):
                    saved.append((child, child.training))
        try:
            for module, _ in saved:
                module.training = False
            yield
        finally:
            for module, mode in saved:
                module.training = mode

    def language_loss(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        chunk_size: int = 1024,
        attn_dropout: bool | None = None,
    ) -> torch.Tensor:
        """Mean next-token cross-entropy of ``input_ids`` ``[B, T]`` under the LM.

        The same (adapted) blocks as the RL path, with the LM's own frozen token
        embedding, positions and head. Logits are made ``chunk_size`` tokens at a
        time inside activation checkpointing, so the ``[B*T, vocab]`` logits are never
        stored for backward (they are recomputed chunk by chunk).

        ``attn_dropout`` (default: :attr:`language_attn_dropout`) ``False`` runs this
        batch without attention dropout even in train mode; other dropouts follow the
        module's mode. In eval mode it changes nothing.
        """
        ctx, _ = self._stored_dtype_autocast(input_ids)
        with ctx:
            return self._language_loss(input_ids, attention_mask, chunk_size, attn_dropout)

    def _language_loss(self, input_ids, attention_mask, chunk_size, attn_dropout) -> torch.Tensor:
        keep = self.language_attn_dropout if attn_dropout is None else attn_dropout
        with contextlib.nullcontext() if keep else self._attention_dropout_off():
            out = self.decoder(input_ids=input_ids, attention_mask=attention_mask, use_cache=False)
        hidden = out.last_hidden_state
        hidden = hidden[:, :-1].reshape(-1, hidden.shape[-1])
        labels = input_ids[:, 1:].reshape(-1)
        if attention_mask is not None:
            labels = labels.masked_fill(attention_mask[:, 1:].reshape(-1) == 0, -100)
        n_valid = (labels != -100).sum().clamp_min(1)
        return chunked_cross_entropy_sum(hidden, self.lm.get_output_embeddings(), labels, chunk_size) / n_valid

    # ------------------------------------------------------------------ bookkeeping
    def parameter_counts(self) -> dict[str, int]:
        params = list(self.lm.parameters())
        return {
            "total": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad),
            "lora": sum(p.numel() for n, p in self.lm.named_parameters() if "lora_" in n),
        }

