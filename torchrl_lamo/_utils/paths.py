"""Where the package caches what it derives from user files (datasets as memmaps, token ids,
dequantised backbones): ``$TORCHRL_LAMO_CACHE``, default ``~/.cache/torchrl_lamo``."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_root"]


def cache_root() -> Path:
    root = os.environ.get("TORCHRL_LAMO_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "torchrl_lamo"
