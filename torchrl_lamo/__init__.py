"""torchrl-lamo: LaMo (Language Models for Motion Control) as TorchRL-native parts.

Layout (each folder imports only the ones before it in this list; ``tests/test_layout.py``):
``_utils`` (IO, RNG, seeds, runtime, errors) < ``functional`` (the chunked LM cross-entropy) < ``envs``
(task registry) < ``modules``
(backbones, actor, inference wrapper) < ``objectives`` (LaMoLoss) < ``datasets`` (reading
data, corpus) < ``data_making`` (behaviour policies, controllers, generation) < ``evaluation``
< ``trainer`` (run folder, loop, config, logging) < ``sweep``.

The names below are imported on first use, so ``import torchrl_lamo.trainer.config`` (what
the examples' ``--help`` needs) does not pay for torch, transformers and peft.
"""

from __future__ import annotations

from ._utils.lazy import lazy_exports
# Registers torchrl_lamo/Reacher2d-v0 and torchrl_lamo/Kitchen-v1 with gymnasium (~0.1 s, no torch):
# gymnasium 1.x dropped the "gymnasium.envs" plugin entry point that would do this at its own import.
from . import envs as _envs  # noqa: E402,F401

__version__ = "0.1.0"

_EXPORTS = {
    "LaMoActor": "modules.actor",
    "LaMoConfig": "modules.actor",
    "MLPActionHead": "modules.actor",
    "LaMoNetwork": "modules.actor",
    "make_probabilistic_actor": "modules.actor",
    "find_lamo_network": "modules.actor",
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
    "make_torchrl_odt_actor": "modules.torchrl_odt",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
