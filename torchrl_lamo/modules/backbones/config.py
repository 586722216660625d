"""How to build a backbone: :class:`BackboneConfig`, the one value every loading step reads."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BackboneConfig"]


@dataclass
class BackboneConfig:
    """How to build a backbone.

    Attributes:
        name: a Hugging Face hub id (``"gpt2"``), a local model directory, a ``.gguf``
            file, or a built-in name (``"smollm2-135m"``, ``"gpt2-tiny"``,
            ``"llama-tiny"``, ``"dt-paper"``).
        pretrained: load the pre-trained weights (``True``) or the same architecture
            randomly initialised (``False``, the paper's "w/o pre-training" ablation).
        n_layers: keep only the first ``n_layers`` blocks (a cost knob; ``None`` keeps all).
        gguf_file: file name inside the ``name`` directory when loading a GGUF checkpoint.
        attn_implementation: attention kernel for transformers (``"sdpa"`` by default).
        seed: seed for the random initialisation when ``pretrained=False``.
        gguf_cache: for a pre-trained GGUF checkpoint, keep the dequantised kept blocks
            in a safetensors cache (built on first use, see the module docstring);
            ``False`` always loads from the GGUF file.
        language_attn_dropout: run :meth:`LanguageBackbone.language_loss` with the LM's
            attention-probability dropout as in training (``True``, the paper and the
            default). ``False`` switches off only the attention dropout of the language
            batch (the RL path is unchanged): on CPU this lets SDPA use its fused kernel
            instead of materialising ``[B, heads, T, T]`` probabilities. Residual, MLP,
            embedding and LoRA dropout still follow the module's train/eval mode.
            A no-op for LMs without attention dropout (Llama-family configs, SmolLM2).
    """

    name: str = "gpt2"
    pretrained: bool = True
    n_layers: int | None = None
    gguf_file: str | None = None
    attn_implementation: str = "sdpa"
    seed: int | None = None
    gguf_cache: bool = True
    language_attn_dropout: bool = True
