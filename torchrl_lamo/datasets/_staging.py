"""The one folder-level atomic write of the package: build a folder in a staging folder beside
its destination, then move it into place with one ``os.replace``.

Staging folders are named ``.tmp-<tag>-<pid>-<random>`` and hold an ``.owner`` file with the
host name, so a later run can tell a folder left by a killed process (same host, dead pid)
from one a live process is still writing: :func:`remove_stale_staging` removes only the first
kind. (Single files go through :mod:`torchrl_lamo._utils.io`.)

Two processes that build the same folder (two trainers generating one dataset, two loaders
caching it) serialise on :func:`target_lock`, an ``flock`` on a file under
``<parent>/.torchrl_lamo-locks/``: the second waits, then finds the first one's folder in place
and uses it. The kernel drops the lock when its holder dies, however it dies, so a lock is never
stale. :func:`write_problem` is the check a writer runs before any long work.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["staging_dir", "move_into_place", "remove_stale_staging", "staging_owner_pid", "target_lock",
           "write_problem", "LOCKS_DIR"]

_PREFIX = ".tmp-"
_OWNER = ".owner"
_KEEP = ".keep"  # a folder kept for the user (never removed as stale)
LOCKS_DIR = ".torchrl_lamo-locks"  # hidden: Minari's listing skips hidden folders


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


def write_problem(folder: str | os.PathLike) -> str | None:
    """Why files cannot be written in ``folder`` (created if missing), or ``None`` when they can.

    A real attempt (create the folder, create and remove a file in it), not ``os.access``: that
    one says yes to root on a read-only mount and knows nothing of quotas."""
    p = Path(folder)
    if p.exists() and not p.is_dir():
        return f"{p} is a file, not a folder"
    for above in p.parents:
        if above.exists():
            if not above.is_dir():
                return f"{p} cannot be created: {above} is a file, not a folder"
            break
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return f"{p} cannot be created ({err.strerror or err})"
    try:
        fd, probe = tempfile.mkstemp(prefix=f"{_PREFIX}probe-{os.getpid()}-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        return f"{p} is not writable ({err.strerror or err})"
    return None


def _lock_holder(path: Path) -> str:
    try:
        fields = path.read_text().split()
    except OSError:
        fields = []
    if not fields:
        return "another process"
    where = f" on {fields[1]}" if len(fields) > 1 and fields[1] != _host() else ""
    return f"pid {fields[0]}{where}"


@contextlib.contextmanager
def target_lock(parent: str | os.PathLike, name: str, on_wait=None) -> Iterator[Path]:
    """Hold an exclusive ``flock`` on ``<parent>/.torchrl_lamo-locks/<name>.lock`` for the block.

    When another process holds it, ``on_wait(holder)`` is called once (``holder``: "pid N") and
    the call blocks until that process releases it or dies. The lock file records the holder's
    pid and host. The holder removes the file (and the folder, once empty) on release; a waiter
    that then holds a removed file's lock tries again on the new one, so no two processes ever
    hold the lock of one name at once and nothing is left behind."""
    import fcntl

    folder = Path(parent) / LOCKS_DIR
    path = folder / (str(name).replace("/", "__").replace(os.sep, "__") + ".lock")
    waited = False
    while True:
        folder.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except FileNotFoundError:  # the folder was removed by a holder just now
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if on_wait is not None and not waited:
                    on_wait(_lock_holder(path))
                waited = True
                fcntl.flock(fd, fcntl.LOCK_EX)  # a signal's KeyboardInterrupt ends the wait
            try:
                same = os.fstat(fd).st_ino == os.stat(path).st_ino
            except FileNotFoundError:
                same = False
        except BaseException:
            os.close(fd)
            raise
        if same:
            break
        os.close(fd)  # the previous holder removed this file: lock the current one
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {_host()}\n".encode(), 0)
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()  # while still locked: a waiter on it sees it removed and retries
        os.close(fd)  # releases the lock
        with contextlib.suppress(OSError):
            folder.rmdir()  # only when empty (no other name is locked)
