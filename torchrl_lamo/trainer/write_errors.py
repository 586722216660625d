"""An OS error while writing a run's files (disk full, read-only file system, ...) as one line
naming the file, what to do, and the checkpoint that is kept."""

from __future__ import annotations

import contextlib
import errno
from collections.abc import Callable

from .._utils.errors import SaveError

__all__ = ["reporting_write_errors", "write_error_text"]


@contextlib.contextmanager
def reporting_write_errors(folder, kept_step: Callable[[], int | None]):
    """Turn an ``OSError`` in the block into a :class:`SaveError`. ``kept_step()`` is read when
    the error happens: the step of the checkpoint on disk at that moment."""
    try:
        yield
    except OSError as err:
        raise SaveError(write_error_text(err, folder, kept_step())) from err


def write_error_text(err: OSError, folder, kept_step: int | None) -> str:
    elsewhere = "or pick another --out"
    reason, fix = {
        errno.ENOSPC: ("no space left on device", f"free space {elsewhere}"),
        errno.EDQUOT: ("disk quota exceeded", f"free space {elsewhere}"),
        errno.EROFS: ("read-only file system", f"make it writable again {elsewhere}"),
        errno.EACCES: ("permission denied", f"make {folder} writable {elsewhere}"),
        errno.EPERM: ("operation not permitted", f"make {folder} writable {elsewhere}"),
        errno.EFBIG: ("file too large for this process's file-size limit (ulimit -f)",
                      f"raise the limit {elsewhere}"),
    }.get(err.errno, (err.strerror or str(err), f"check the disk {elsewhere}"))
    kept = (f"the previous checkpoint (step {kept_step}) is kept (continue with --resume {folder} "
            "once it can be written)" if kept_step is not None
            else "no checkpoint had been saved yet")
    return f"cannot write {err.filename or folder}: {reason}; {fix}; {kept}."
