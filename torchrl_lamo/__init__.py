"""torchrl-lamo: LaMo (Language Models for Motion Control) as TorchRL-native parts."""

from .actor import LaMoActor, LaMoConfig, MLPActionHead, ResidualMLPEmbedding
from .backbones import (
    OFFLINE_BACKBONES,
    SMOLLM2_NAME,
    BackboneConfig,
    LanguageBackbone,
    load_backbone,
    load_tokenizer,
    smollm2_gguf_path,
)
from .inference import LaMoInferenceWrapper
from .loss import LaMoLoss

__version__ = "0.1.0"

__all__ = [
    "LaMoActor",
    "LaMoConfig",
    "LaMoLoss",
    "LaMoInferenceWrapper",
    "LanguageBackbone",
    "BackboneConfig",
    "load_backbone",
    "load_tokenizer",
    "smollm2_gguf_path",
    "MLPActionHead",
    "ResidualMLPEmbedding",
    "OFFLINE_BACKBONES",
    "SMOLLM2_NAME",
]
