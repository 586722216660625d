"""A cache of dequantised GGUF weights, so a GGUF backbone loads in a fraction of a second.

GGUF checkpoints (the offline ``smollm2-135m``) are slow to load through ``transformers``: it
parses the whole file's metadata twice and dequantises every block, 15-30 s for SmolLM2-135M on
2 CPU cores even when only 2 of its 30 blocks are kept. The first load therefore stores the kept,
dequantised weights and the (truncated) config in one safetensors file under
``$TORCHRL_LAMO_CACHE/backbones`` (default ``~/.cache/torchrl_lamo``); later loads read that file
instead (see :func:`gguf_cache_path` for the key and :func:`_read_gguf_cache` for the checks).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from ..._utils.io import atomic_path
from ..._utils.paths import cache_root
from .config import BackboneConfig

__all__ = ["gguf_cache_path", "load_gguf_cached"]

_GGUF_CACHE_FORMAT = 1


class _CacheInvalid(Exception):
    """A cache file that cannot be used (the message says why); it is rebuilt."""


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "none"


def gguf_cache_path(gguf_path: Path, n_layers: int | None) -> tuple[Path, str]:
    """Where the dequantised weights of ``gguf_path`` (first ``n_layers`` blocks) are cached.

    The key is the SHA-256 of the GGUF file's whole content (~0.1 s per 100 MB, cheap next
    to dequantising it), ``n_layers``, the cache format and the ``transformers`` and
    ``gguf`` versions that did the dequantisation: a changed file, a different truncation
    or an upgrade gives a new cache file, never a stale one. Returns ``(path, key_json)``.
    """
    with open(gguf_path, "rb") as f:
        content = hashlib.file_digest(f, "sha256").hexdigest()
    key = json.dumps(
        {
            "format": _GGUF_CACHE_FORMAT,
            "gguf_sha256": content,
            "n_layers": n_layers,
            "dtype": "float32",
            "transformers": _version("transformers"),
            "gguf": _version("gguf"),
        },
        sort_keys=True,
    )
    tag = hashlib.sha256(key.encode()).hexdigest()[:16]
    layers = "all" if n_layers is None else str(n_layers)
    return cache_root() / "backbones" / f"{gguf_path.stem}-{layers}l-{tag}.safetensors", key


def load_gguf_cached(cfg: BackboneConfig, gguf_path: Path, build: Callable[[BackboneConfig], nn.Module]) -> nn.Module:
    """The model ``build(cfg)`` makes from ``gguf_path``, read from its cache file when that is
    valid, else built and then cached (a cache that cannot be written only warns)."""
    path, key = gguf_cache_path(gguf_path, cfg.n_layers)
    if path.exists():
        try:
            return _read_gguf_cache(path, key, cfg)
        except _CacheInvalid as err:
            warnings.warn(f"Backbone cache {path} is unusable ({err}); rebuilding it from {gguf_path}.", stacklevel=3)
    lm = build(cfg)
    try:
        _write_gguf_cache(lm, path, key, gguf_path.name)
    except OSError as err:
        warnings.warn(f"Could not write the backbone cache {path} ({err}); the GGUF file is read on every load.",
                      stacklevel=3)
    return lm


def _tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        h.update(json.dumps([name, str(t.dtype), list(t.shape)]).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


def _write_gguf_cache(lm: nn.Module, path: Path, key: str, source_name: str) -> None:
    """One safetensors file: the kept weights (a tied weight stored once), the config as
    JSON, the key and a SHA-256 of the tensors; written atomically (no extra copy of the
    weights is made beyond safetensors' own)."""
    from safetensors.torch import save_file

    tensors, aliases, seen, storages = {}, {}, {}, set()
    for name, t in lm.state_dict().items():
        t = t.detach().to("cpu")
        ident = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), t.stride())
        if ident in seen:
            aliases[name] = seen[ident]  # a tied weight (lm_head = embed_tokens)
            continue
        seen[ident] = name
        shares = t.untyped_storage().data_ptr() in storages
        storages.add(t.untyped_storage().data_ptr())
        tensors[name] = t.clone() if shares or not t.is_contiguous() else t
    metadata = {
        "key": key,
        "source": source_name,
        "config": lm.config.to_json_string(use_diff=False),
        "aliases": json.dumps(aliases, sort_keys=True),
        "tensors_sha256": _tensor_digest(tensors),
    }
    with atomic_path(path, suffix=".safetensors") as tmp:
        save_file(tensors, tmp, metadata=metadata)


def _read_gguf_cache(path: Path, key: str, cfg: BackboneConfig) -> nn.Module:
    """The model from a cache file; :class:`_CacheInvalid` if the file is damaged (bad
    header, truncated, any changed byte of the tensors) or is not the one asked for.
    Nothing is unpickled: safetensors data and JSON only."""
    from safetensors import SafetensorError, safe_open
    from transformers import AutoModelForCausalLM
    from transformers.models.auto.configuration_auto import CONFIG_MAPPING

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError, ValueError) as err:
        raise _CacheInvalid(f"unreadable: {type(err).__name__}: {err}") from None
    if meta.get("key") != key:
        raise _CacheInvalid("written for another GGUF file, n_layers or library version")
    if meta.get("tensors_sha256") != _tensor_digest(tensors):
        raise _CacheInvalid("checksum mismatch")
    try:
        config_dict = json.loads(meta["config"])
        aliases = json.loads(meta["aliases"])
        config = CONFIG_MAPPING[config_dict["model_type"]].from_dict(config_dict)
    except (KeyError, ValueError, TypeError) as err:
        raise _CacheInvalid(f"unreadable metadata: {type(err).__name__}: {err}") from None
    with _no_init_weights():  # every weight is overwritten below
        lm = AutoModelForCausalLM.from_config(config, attn_implementation=cfg.attn_implementation, dtype=torch.float32)
    missing, unexpected = lm.load_state_dict(tensors, strict=False)
    if unexpected or set(missing) - set(aliases):
        raise _CacheInvalid(f"does not match the model: missing {sorted(set(missing) - set(aliases))[:3]}, "
                            f"unexpected {sorted(unexpected)[:3]}")
    lm.tie_weights()  # skipped by _no_init_weights; ties lm_head to the loaded embedding
    state = lm.state_dict()
    untied = [a for a, src in aliases.items() if state[a].data_ptr() != state[src].data_ptr()]
    if untied:
        raise RuntimeError(f"{type(lm).__name__} from {path} did not tie {untied} as the GGUF-loaded model does.")
    return lm.eval()  # as from_pretrained returns it


@contextlib.contextmanager
def _no_init_weights():
    try:
        from transformers.initialization import no_init_weights
    except ImportError:  # older transformers: initialise, then overwrite
        yield
        return
    with no_init_weights():
        yield
