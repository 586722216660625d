"""Loading a causal LM as a LaMo backbone: :func:`load_backbone` and :func:`load_tokenizer`.

A name is a built-in (:mod:`.registry`), a hub id, a local model directory or a ``.gguf`` file;
the LM comes from ``transformers`` (never a copied model file), randomly initialised with a seed
for ``pretrained=False``, cut to its first ``n_layers`` blocks, and for a pre-trained GGUF file
read through the dequantised-weight cache (:mod:`.gguf_cache`).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from ..._utils.rng import seeded
from .config import BackboneConfig
from .gguf_cache import load_gguf_cached
from .language_backbone import LanguageBackbone, decoder_of
from .registry import KNOWN_CONFIGS, OFFLINE_BACKBONES, RANDOM_ONLY, SMOLLM2_NAME, smollm2_gguf_path

__all__ = ["load_backbone", "load_tokenizer"]


def load_backbone(
    name: str | BackboneConfig = "gpt2",
    *,
    pretrained: bool = True,
    n_layers: int | None = None,
    gguf_file: str | None = None,
    attn_implementation: str = "sdpa",
    seed: int | None = None,
    gguf_cache: bool = True,
    language_attn_dropout: bool = True,
) -> LanguageBackbone:
    """Load a causal LM as a LaMo backbone (see :class:`BackboneConfig`)."""
    cfg = name if isinstance(name, BackboneConfig) else BackboneConfig(
        name=name,
        pretrained=pretrained,
        n_layers=n_layers,
        gguf_file=gguf_file,
        attn_implementation=attn_implementation,
        seed=seed,
        gguf_cache=gguf_cache,
        language_attn_dropout=language_attn_dropout,
    )
    if not isinstance(cfg.name, str) or not cfg.name:
        raise ValueError("Backbone name must be a non-empty string.")
    if cfg.n_layers is not None and (not isinstance(cfg.n_layers, int) or cfg.n_layers < 1):
        raise ValueError(f"n_layers must be a positive integer or None, got {cfg.n_layers!r}.")
    if os.path.sep in cfg.name and not Path(cfg.name).expanduser().exists() and not cfg.name.endswith(".gguf"):
        # A path-like name that does not exist: say so rather than asking the hub.
        if Path(cfg.name).is_absolute() or cfg.name.startswith("."):
            raise FileNotFoundError(f"Backbone directory {cfg.name!r} does not exist.")
    gguf_path = _cached_gguf_source(cfg)
    lm = _load_truncated(cfg) if gguf_path is None else load_gguf_cached(cfg, gguf_path, _load_truncated)
    return LanguageBackbone(lm, cfg)



def _load_truncated(cfg: BackboneConfig) -> nn.Module:
    lm = _load_causal_lm(cfg)
    if cfg.n_layers is not None:
        _truncate_blocks(lm, cfg.n_layers, cfg.name)
    return lm


def _truncate_blocks(lm: nn.Module, n_layers: int, name: str) -> None:
    decoder = decoder_of(lm)
    total = lm.config.num_hidden_layers
    if n_layers > total:
        raise ValueError(f"n_layers={n_layers} but backbone {name!r} has only {total} blocks.")
    attr, blocks = _find_blocks(decoder, total)
    setattr(decoder, attr, nn.ModuleList(list(blocks)[:n_layers]))
    lm.config.num_hidden_layers = n_layers
    layer_types = getattr(lm.config, "layer_types", None)
    if layer_types is not None:
        lm.config.layer_types = list(layer_types)[:n_layers]


def _cached_gguf_source(cfg: BackboneConfig) -> Path | None:
    """The local GGUF file ``cfg`` loads pre-trained weights from, when the cache applies."""
    if not (cfg.pretrained and cfg.gguf_cache) or cfg.name in RANDOM_ONLY:
        return None
    source, gguf_file = _resolve_source(cfg)
    if gguf_file is None:
        return None
    path = Path(source).expanduser() / gguf_file
    return path if path.is_file() else None


def _resolve_source(cfg: BackboneConfig) -> tuple[str, str | None]:
    """Return ``(directory_or_hub_id, gguf_file)`` for ``from_pretrained``."""
    name = cfg.name
    if name == SMOLLM2_NAME:
        path = smollm2_gguf_path()
        return str(path.parent), path.name
    if name.endswith(".gguf"):
        path = Path(name).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"GGUF file {name!r} not found.")
        return str(path.parent), path.name
    if cfg.gguf_file is not None and not Path(name).is_dir():
        raise ValueError(
            f"gguf_file={cfg.gguf_file!r} needs `name` to be the directory holding it, got {name!r}."
        )
    return name, cfg.gguf_file


def _hub_error(name: str, err: Exception) -> Exception:
    return OSError(
        f"Could not load backbone {name!r}: it is neither a local directory nor reachable on the "
        f"Hugging Face hub ({type(err).__name__}: {str(err).splitlines()[0]}). Names that work offline: "
        f"{', '.join(OFFLINE_BACKBONES)}; or pass a local model directory or a .gguf file."
    )


def _load_config(cfg: BackboneConfig):
    from transformers import AutoConfig

    if cfg.name in RANDOM_ONLY:
        return RANDOM_ONLY[cfg.name]()
    if cfg.name in KNOWN_CONFIGS and not Path(cfg.name).exists():
        return KNOWN_CONFIGS[cfg.name]()
    source, gguf_file = _resolve_source(cfg)
    try:
        return AutoConfig.from_pretrained(source, gguf_file=gguf_file) if gguf_file else AutoConfig.from_pretrained(source)
    except OSError as err:
        raise _hub_error(cfg.name, err) from err


def _load_causal_lm(cfg: BackboneConfig) -> nn.Module:
    from transformers import AutoModelForCausalLM

    if cfg.name in RANDOM_ONLY and cfg.pretrained:
        raise ValueError(
            f"Backbone {cfg.name!r} is a random-only architecture with no pre-trained weights; "
            "pass pretrained=False, or pick a pre-trained backbone such as "
            f"{SMOLLM2_NAME!r} (offline) or 'gpt2' (hub)."
        )
    if not cfg.pretrained:
        config = _load_config(cfg)
        config._attn_implementation = cfg.attn_implementation
        try:
            with seeded(cfg.seed):
                return AutoModelForCausalLM.from_config(config, attn_implementation=cfg.attn_implementation)
        except ValueError as err:
            raise ValueError(f"Backbone {cfg.name!r} is not a causal language model: {err}") from err
    source, gguf_file = _resolve_source(cfg)
    kwargs = dict(attn_implementation=cfg.attn_implementation)
    if gguf_file:
        # transformers dequantises GGUF weights to full precision on load.
        kwargs.update(gguf_file=gguf_file, dtype=torch.float32)
    try:
        return AutoModelForCausalLM.from_pretrained(source, **kwargs)
    except OSError as err:
        raise _hub_error(cfg.name, err) from err
    except ValueError as err:
        if "Unrecognized configuration class" in str(err):
            raise ValueError(f"Backbone {cfg.name!r} is not a causal language model: {err}") from err
        raise


def load_tokenizer(name: str, gguf_file: str | None = None):
    """The tokenizer that belongs to backbone ``name`` (for the language corpus)."""
    from transformers import AutoTokenizer

    if name in RANDOM_ONLY:
        raise ValueError(f"{name!r} is a random test architecture without a tokenizer.")
    source, gguf = _resolve_source(BackboneConfig(name=name, gguf_file=gguf_file))
    try:
        return AutoTokenizer.from_pretrained(source, gguf_file=gguf) if gguf else AutoTokenizer.from_pretrained(source)
    except OSError as err:
        raise _hub_error(name, err) from err


def _find_blocks(decoder: nn.Module, n_config_layers: int) -> tuple[str, nn.ModuleList]:
    """The ModuleList that holds the decoder blocks (``h`` for GPT-2, ``layers`` for Llama)."""
    for name, module in decoder.named_children():
        if isinstance(module, nn.ModuleList) and len(module) == n_config_layers:
            return name, module
    raise ValueError(f"Could not find the list of {n_config_layers} blocks in {type(decoder).__name__}.")


