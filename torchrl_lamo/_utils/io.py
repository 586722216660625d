"""The one atomic-write helper: every file the package saves goes through a temporary file
in the same folder, is fsync'ed, gets the permissions a plain ``open(..., "w")`` would give,
and is moved into place with ``os.replace``. A reader never sees a half-written file.

A write that fails (disk full, read-only file system, file-size limit) raises ``OSError`` with
its ``errno`` and the final path as ``filename`` (not the temporary one), and leaves no
temporary file; the file it would have replaced is untouched. JSON is strict (no ``NaN`` or
``Infinity``, which ``json.loads`` of other languages rejects): see :func:`to_json`."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_json", "atomic_torch_save", "atomic_safetensors",
           "canonical_safetensors", "to_json", "strict_json_value", "umask_mode", "NON_FINITE_KEY"]


def umask_mode() -> int:
    """The permission bits a plain ``open(..., "w")`` would give (``mkstemp`` makes 0600 files)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    For writers that want a file name (``torch.save``, ``fig.savefig``, h5py); ``suffix``
    keeps the extension some of them look at."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.close(fd)
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except OSError as err:
        # Name the file the caller asked for: the temporary name means nothing to a user.
        raise OSError(err.errno, err.strerror or str(err), str(path)) from err
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _json_default(o: Any):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if type(o).__module__.startswith("torch") and hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


NON_FINITE_KEY = "non_finite"


def strict_json_value(obj: Any, path: str = "", found: list[str] | None = None) -> Any:
    """``obj`` with every non-finite float (NaN, +-inf; Python, NumPy or 0-d torch) replaced by
    ``None``; the replaced entries' paths (``evals[0].mean_return``) are appended to ``found``."""
    import math

    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        if found is not None:
            found.append(path or "<value>")
        return None
    if isinstance(obj, dict):
        return {k: strict_json_value(v, f"{path}.{k}" if path else str(k), found) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json_value(v, f"{path}[{i}]", found) for i, v in enumerate(obj)]
    try:
        converted = _json_default(obj)
    except TypeError:
        return obj  # json.dumps names the type
    return strict_json_value(converted, path, found)


def to_json(obj: Any) -> str:
    """Strict JSON (``allow_nan=False``): a non-finite float is written as ``null``, never as
    ``NaN``/``Infinity``, and never silently: a top-level mapping gets the key ``"non_finite"``
    listing the paths of the values it replaced."""
    found: list[str] = []
    clean = strict_json_value(obj, "", found)
    if found and isinstance(clean, dict):
        clean[NON_FINITE_KEY] = sorted(set(clean.get(NON_FINITE_KEY) or []) | set(found))
    return json.dumps(clean, indent=2, allow_nan=False, default=_json_default) + "\n"


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, to_json(obj).encode())


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    import torch

    with atomic_path(path, suffix=".pt") as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as err:
            raise _failed_write(tmp, err) from err


def _failed_write(tmp: Path, err: RuntimeError) -> BaseException:
    """torch's zip writer reports a failed write (disk full, file-size limit, I/O error) as
    ``unexpected pos A vs B`` or ``PytorchStreamWriter failed writing file``, without the
    ``errno``: write to the same file from Python to learn it. Any other error is returned as is."""
    text = str(err)
    if "unexpected pos" not in text and "failed writing" not in text:
        return err
    try:
        with open(tmp, "ab") as f:
            f.write(b"\0" * (1 << 20))
            f.flush()
            os.fsync(f.fileno())
    except OSError as probe:
        return OSError(probe.errno, probe.strerror, str(tmp))
    import errno

    return OSError(errno.EIO, f"the write failed ({text.splitlines()[0][:120]})", str(tmp))


def atomic_safetensors(tensors: dict, path: str | os.PathLike, metadata: dict[str, str] | None = None) -> None:
    """The same tensors and metadata give the same bytes (see :func:`canonical_safetensors`)."""
    from safetensors.torch import save

    # safetensors wants contiguous CPU tensors that do not share memory.
    clean = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    atomic_write_bytes(path, canonical_safetensors(save(clean, metadata=metadata)))


def canonical_safetensors(data: bytes) -> bytes:
    """``data`` (a safetensors file) with its header's keys in one fixed order: ``__metadata__``
    sorted by key first, then the tensors by their data offsets. safetensors keeps the metadata in
    a Rust ``HashMap``, whose order changes from one call to the next, so the same checkpoint
    would otherwise be written as different bytes (and hash differently) each time. The tensor
    data is not touched; the header keeps safetensors' compact JSON and 8-byte alignment."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", None)
    ordered = {} if meta is None else {"__metadata__": dict(sorted(meta.items()))}
    ordered.update(sorted(header.items(), key=lambda kv: (kv[1]["data_offsets"], kv[0])))
    text = json.dumps(ordered, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)  # the data starts 8-byte aligned, as safetensors writes it
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


def atomic_write_with(path: str | os.PathLike, writer: Callable[[Path], None], suffix: str = ".tmp") -> None:
    """``writer(tmp_path)`` writes the file; it then replaces ``path`` atomically."""
    with atomic_path(path, suffix=suffix) as tmp:
        writer(tmp)
