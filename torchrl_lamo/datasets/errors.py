"""The errors of :mod:`torchrl_lamo.datasets` and the safe readers every file read goes through.

* :class:`DatasetNotFoundError` (a ``FileNotFoundError``): a name that does not resolve; its
  message and :attr:`~DatasetNotFoundError.searched` list every place that was tried.
* :class:`UnknownDatasetError` (``DatasetNotFoundError`` and ``ValueError``): a name that is
  neither a known dataset, a Minari id nor an existing path (a typo).
* :class:`DatasetCorruptError` (``RuntimeError`` and ``ValueError``): a file that exists but
  cannot be read (truncated, random bytes, empty, wrong content); the one-line message names
  the file and what to do. Nothing is ever deleted or rewritten by the reader.
* :class:`InvalidDataError` (a ``DatasetCorruptError``): readable data with non-finite or
  absurd values (see :func:`torchrl_lamo.datasets.loader.check_values`).
* :class:`DataRootError` (a :class:`~torchrl_lamo._utils.errors.UsageError`): a datasets root that
  cannot be written (a file, read-only, no permission, too little free space, the disk filled up);
  raised before any collection starts where it can be known then.
* :class:`DatasetExistsError` (a ``FileExistsError``): a generation whose dataset folder exists
  (it is left untouched).
* :class:`GenerationInterrupted` (a ``KeyboardInterrupt``): SIGTERM stopped a generation; its
  :attr:`~GenerationInterrupted.exit_code` is 143.

Every ``torch.load`` of the package's data goes through :func:`safe_torch_load`
(``weights_only=True``); the messages never suggest loading with ``weights_only=False``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

from .._utils.errors import UsageError, UserError

__all__ = [
    "DatasetNotFoundError",
    "UnknownDatasetError",
    "DatasetCorruptError",
    "InvalidDataError",
    "safe_torch_load",
    "read_json",
    "reason",
    "DataRootError",
    "DatasetExistsError",
    "GenerationInterrupted",
]


class DatasetNotFoundError(FileNotFoundError, UserError):
    """A dataset name that cannot be resolved; :attr:`searched` lists what was tried."""

    def __init__(self, message: str, searched: Sequence[str] = ()):
        super().__init__(message)
        self.searched = list(searched)

    def __str__(self) -> str:  # FileNotFoundError(msg) would print as a tuple-less OSError anyway
        return self.args[0] if self.args else ""


class UnknownDatasetError(DatasetNotFoundError, ValueError):
    """A name that is neither a known dataset, a Minari id nor an existing path."""


class DatasetCorruptError(RuntimeError, ValueError, UserError):
    """A dataset, cache, policy or checkpoint file that exists but cannot be read."""


class InvalidDataError(DatasetCorruptError):
    """Readable data holding non-finite or absurd values."""


def reason(err: BaseException) -> str:
    """A short, one-line description of ``err`` (never advice to unpickle code)."""
    text = str(err)
    if "weights_only" in text or "Weights only" in text or "WeightsUnpickler" in text:
        return "it holds objects other than tensors and plain containers, which are never unpickled"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def safe_torch_load(path: str | os.PathLike, what: str, fix: str) -> Any:
    """``torch.load(path, weights_only=True, map_location="cpu")``; a read failure becomes a
    :class:`DatasetCorruptError` naming ``what`` (e.g. "corpus cache"), the file and ``fix``."""
    import torch

    path = Path(path)
    try:
        if path.stat().st_size == 0:
            raise EOFError("the file is empty")
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:
        raise DatasetCorruptError(f"could not read the {what} {path} ({reason(err)}); {fix}") from err


def read_json(path: str | os.PathLike, what: str, fix: str) -> Any:
    """Parse a JSON file; a failure becomes a :class:`DatasetCorruptError` naming the file and ``fix``."""
    import json

    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except Exception as err:
        raise DatasetCorruptError(f"could not read the {what} {path} ({reason(err)}); {fix}") from err


class DataRootError(UsageError):
    """A Minari datasets root (or another folder data are written to) that cannot take the data."""


class DatasetExistsError(FileExistsError, UserError):
    """A dataset folder that is in the way of a generation; it is left untouched."""

    def __str__(self) -> str:
        return self.args[0] if self.args else ""


class GenerationInterrupted(KeyboardInterrupt):
    """A signal stopped a generation; exit with :attr:`exit_code` (128 + the signal number).

    A ``KeyboardInterrupt``, so that code catching ``Exception`` does not swallow it."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code
