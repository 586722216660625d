"""The model side of LaMo: LM backbones (loading, LoRA), the actor, and its env-stepping wrapper;
TorchRL's own online DT as the online baseline (``torchrl_odt``)."""

from .actor import (
    LaMoActor,
    LaMoConfig,
    LaMoNetwork,
    MLPActionHead,
    ResidualMLPEmbedding,
    find_lamo_network,
    make_probabilistic_actor,
)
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
from .torchrl_odt import ODT_POSITIONS, make_torchrl_odt_actor, torchrl_odt_parameter_counts

__all__ = ["LaMoActor", "LaMoConfig", "LaMoNetwork", "make_probabilistic_actor", "find_lamo_network", "MLPActionHead",
           "ResidualMLPEmbedding", "OFFLINE_BACKBONES", "SMOLLM2_NAME",
           "BackboneConfig", "LanguageBackbone", "load_backbone", "load_tokenizer", "smollm2_gguf_path",
           "LaMoInferenceWrapper", "ODT_POSITIONS", "make_torchrl_odt_actor", "torchrl_odt_parameter_counts"]
