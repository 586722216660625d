"""Pre-trained language-model backbones for LaMo.

A backbone is a Hugging Face causal LM, loaded (never copied) through ``transformers``, plus the
few facts LaMo needs about it: its width, where its blocks and Q/K/V projections live, and whether
it has an absolute position table that the RL path must switch off. One job per module:

=======================  ===============================================================
``registry.py``          built-in names and configs, the offline SmolLM2 file, per-family Q/K/V
``config.py``            :class:`BackboneConfig`
``loading.py``           :func:`load_backbone`, :func:`load_tokenizer`, block truncation
``gguf_cache.py``        the cache of dequantised GGUF weights
``language_backbone.py`` :class:`LanguageBackbone`: the RL path and the language path
``lora.py``              LoRA adapters through ``peft``
``storage.py``           frozen matmul weights stored once in bf16
``kernels.py``           module swaps that compute the same function with fewer kernels
=======================  ===============================================================

The chunked next-token cross-entropy of the language path is
:mod:`torchrl_lamo.functional.chunked_ce`.
"""

from .config import BackboneConfig
from .language_backbone import LanguageBackbone
from .loading import _load_config, load_backbone, load_tokenizer  # noqa: F401 - _load_config: tests' reference
from .registry import OFFLINE_BACKBONES, SMOLLM2_NAME, smollm2_gguf_path

__all__ = [
    "BackboneConfig",
    "LanguageBackbone",
    "load_backbone",
    "load_tokenizer",
    "smollm2_gguf_path",
    "OFFLINE_BACKBONES",
    "SMOLLM2_NAME",
]
