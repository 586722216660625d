"""torchrl-lamo: LaMo (Language Models for Motion Control) as TorchRL-native parts.

Layout (each folder imports only the ones before it in this list; ``tests/test_layout.py``):
``_utils`` (IO, RNG, seeds, runtime, errors) < ``envs`` (task registry) < ``modules``
(backbones, actor, inference wrapper) < ``objectives`` (LaMoLoss) < ``datasets`` (data,
corpus, behaviour policies) < ``evaluation`` < ``trainer`` (run folder, loop, config, logging).

The names below are imported on first use, so ``import torchrl_lamo.trainer.config`` (what
the examples' ``--help`` needs) does not pay for torch, transformers and peft.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "LaMoActor": "modules.actor",
    "LaMoConfig": "modules.actor",
    "MLPActionHead": "modules.actor",
    "ResidualMLPEmbedding": "modules.actor",
    "LaMoInferenceWrapper": "modules.inference",
    "LanguageBackbone": "modules.backbones",
    "BackboneConfig": "modules.backbones",
    "load_backbone": "modules.backbones",
    "load_tokenizer": "modules.backbones",
    "smollm2_gguf_path": "modules.backbones",
    "OFFLINE_BACKBONES": "modules.backbones",
    "SMOLLM2_NAME": "modules.backbones",
    "LaMoLoss": "objectives.lamo_loss",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchrl_lamo' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
