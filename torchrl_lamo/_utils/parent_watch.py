"""A launcher's worker dies with its launcher, and knows when a signal may reach it twice.

``torchrun`` starts every worker in a session of its own (``start_new_session``), so neither a
``kill -9`` of ``torchrun`` nor a signal to its process group reaches the workers: they kept
training, kept their run folder's lock, and a retry of the run failed on that lock. Every
worker of a multi-process run calls :func:`die_with_launcher` (from
:func:`~torchrl_lamo._utils.distributed.init_distributed`):

* on Linux, ``prctl(PR_SET_PDEATHSIG, SIGTERM)``: the kernel sends this process SIGTERM the
  moment its parent (the launcher) dies, however it dies;
* everywhere, a daemon thread polls :func:`os.getppid` (it changes to 1, or to a subreaper, when
  the parent dies); without ``prctl`` it sends that SIGTERM itself.

That SIGTERM is an ordinary stop: the trainer finishes its step, every rank (all of them lost
the same launcher) saves the checkpoint together, and the process exits 143, releasing its lock.
A worker that is still alive :data:`ORPHAN_GRACE_S` seconds after its launcher died (a rank stuck
in a collective with a dead peer, a checkpoint that never ends) exits at once with
``os._exit(143)``: checkpoints are written to a temporary file and renamed, so the previous one
stays valid, and the lock goes with the process.

:func:`signals_are_forwarded` says whether this process's launcher passes its own signals on
(``torchrun`` does; so does a sweep, which sets :data:`FORWARDS_ENV` for its cells). Such a
process receives one request twice when a batch scheduler (or ``kill`` of every pid) signals
every process: once directly, once forwarded. The trainer takes a second copy of the same
signal within :data:`REPEAT_WINDOW_S` seconds as the same request (``trainer/loop.py``).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

__all__ = ["FORWARDS_ENV", "ORPHAN_GRACE_S", "REPEAT_WINDOW_S", "die_with_launcher", "signals_are_forwarded"]

FORWARDS_ENV = "TORCHRL_LAMO_SIGNALS_FORWARDED"  # "1": the parent forwards its signals to this process
GRACE_ENV = "TORCHRL_LAMO_ORPHAN_GRACE_S"
ORPHAN_GRACE_S = 20.0  # after the launcher died: time to checkpoint before a hard exit
REPEAT_WINDOW_S = 2.0  # a second copy of one signal this soon is the same request
POLL_S = 0.25

_started: list[int] = []  # the parent pid watched (one watcher per process)


def signals_are_forwarded() -> bool:
    """True under a launcher that forwards its signals to this process (torchrun, a sweep)."""
    return os.environ.get(FORWARDS_ENV) == "1" or "TORCHELASTIC_RUN_ID" in os.environ


def _set_pdeathsig(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(1, int(sig), 0, 0, 0) == 0  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return False


def _say(line: str) -> None:
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # the launcher held the other end of stderr
        pass


def die_with_launcher(grace_s: float | None = None) -> None:
    """Make this process stop when its parent dies (see the module docstring). Idempotent."""
    if _started:
        return
    parent = os.getppid()
    if grace_s is None:
        try:
            grace_s = float(os.environ.get(GRACE_ENV, ORPHAN_GRACE_S))
        except ValueError:
            grace_s = ORPHAN_GRACE_S
    kernel = _set_pdeathsig(signal.SIGTERM)
    _started.append(parent)
    threading.Thread(target=_watch, args=(parent, float(grace_s), kernel), name="torchrl-lamo-parent-watch",
                     daemon=True).start()


def _watch(parent: int, grace_s: float, kernel: bool) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    rank = os.environ.get("RANK", "?")
    if rank in ("0", "?"):
        _say(f"[torchrl_lamo] the launcher (pid {parent}) is gone: stopping (checkpoint, exit 143; "
             f"at once after {grace_s:g} s)")
    if not kernel:
        os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace_s)
    _say(f"[torchrl_lamo] rank {rank}: still running {grace_s:g} s after its launcher died; exiting now "
         "(the last complete checkpoint stays valid)")
    os._exit(128 + signal.SIGTERM)
