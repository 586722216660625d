"""Where Minari writes: every generator writes into a staging root of its own, then moves the
dataset into place, and Minari reads the root from ``MINARI_DATASETS_PATH`` only."""
from __future__ import annotations

import os
from contextlib import contextmanager

__all__ = ["using_minari_root"]


@contextmanager
def using_minari_root(path: str | os.PathLike):
    """Point Minari at another datasets root (``MINARI_DATASETS_PATH``) for a block; restored after."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
