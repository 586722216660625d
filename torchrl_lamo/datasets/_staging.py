"""The one folder-level atomic write of the package: build a folder in a staging folder beside
its destination, then move it into place with one ``os.replace``.

Staging folders are named ``.tmp-<tag>-<pid>-<random>`` and hold an ``.owner`` file with the
host name, so a later run can tell a folder left by a killed process (same host, dead pid)
from one a live process is still writing: :func:`remove_stale_staging` removes only the first
kind. (Single files go through :mod:`torchrl_lamo._utils.io`.)
"""
from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["staging_dir", "move_into_place", "remove_stale_staging", "staging_owner_pid"]

_PREFIX = ".tmp-"
_OWNER = ".owner"
_KEEP = ".keep"  # a folder kept for the user (never removed as stale)


def _host() -> str:
    return socket.gethostname()


@contextlib.contextmanager
def staging_dir(parent: str | os.PathLike, tag: str = "torchrl_lamo", keep: list | None = None) -> Iterator[Path]:
    """A fresh staging folder under ``parent``, removed on exit unless it was appended to ``keep``."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{_PREFIX}{tag}-{os.getpid()}-", dir=parent))
    (tmp / _OWNER).write_text(f"{os.getpid()} {_host()}\n")
    try:
        yield tmp
    finally:
        if keep and tmp in keep:
            (tmp / _KEEP).write_text("kept on purpose: see the error message of the run that wrote it\n")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def move_into_place(src: str | os.PathLike, final: str | os.PathLike, *, replace: bool = False) -> Path:
    """Rename the folder ``src`` to ``final`` (same file system).

    ``replace=False``: a ``final`` that exists raises ``FileExistsError`` (it is left untouched).
    ``replace=True``: an existing ``final`` (a folder of ours, e.g. a cache) is moved aside,
    ``src`` renamed into place, then the old one removed."""
    src, final = Path(src), Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    (src / _OWNER).unlink(missing_ok=True)  # the staging record does not travel with the folder
    if final.exists():
        if not replace:
            raise FileExistsError(f"{final} already exists; it was left untouched")
        old = Path(tempfile.mkdtemp(prefix=f"{_PREFIX}old-{os.getpid()}-", dir=final.parent))
        (old / _OWNER).write_text(f"{os.getpid()} {_host()}\n")
        os.replace(final, old / "x")
        os.replace(src, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, final)
    return final


def staging_owner_pid(path: str | os.PathLike) -> int | None:
    """The pid recorded in a staging folder's name (``None``: not one of ours, or no pid)."""
    name = Path(path).name
    if not name.startswith(_PREFIX):
        return None
    parts = name[len(_PREFIX):].split("-")
    for part in parts[1:-1] if len(parts) >= 3 else ():
        if part.isdigit():
            return int(part)
    return None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return True  # never treat an odd value as dead
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's) or cannot tell: keep
    return True


def remove_stale_staging(parent: str | os.PathLike) -> list[Path]:
    """Remove the staging folders under ``parent`` whose recorded process is dead on this host.

    A folder of a live process, of another host, one kept for the user (``.keep``), or one
    without a recorded pid (older versions) is left alone. Returns the removed folders."""
    parent = Path(parent)
    removed: list[Path] = []
    if not parent.is_dir():
        return removed
    for p in parent.iterdir():
        if not p.is_dir() or not p.name.startswith(_PREFIX):
            continue
        pid = staging_owner_pid(p)
        if pid is None or pid == os.getpid() or (p / _KEEP).exists():
            continue
        owner = p / _OWNER
        try:
            host = owner.read_text().split()[1] if owner.exists() else _host()
        except (OSError, IndexError):
            continue
        if host != _host() or _pid_alive(pid):
            continue
        shutil.rmtree(p, ignore_errors=True)
        if not p.exists():
            removed.append(p)
    return removed
