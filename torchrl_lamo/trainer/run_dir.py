"""The ``--out`` folder of one run: what may be written there, one run at a time, and checkpoints.

* A finished run (``results.json`` with ``"finished": true``) is refused unless ``overwrite``;
  an unfinished one with a checkpoint is refused unless ``resume`` or ``overwrite``, so two
  runs never mix their files.
* An advisory lock (``fcntl.flock`` on ``.lock``, holding the owner's pid) is held for the
  run's life: a second run into the same folder is refused with the holder's pid. The kernel
  drops the lock when its process dies, however it dies (``kill -9`` included), so a lock is
  never stale.
* Checkpoints: the trainable weights in safetensors and the optimiser / scheduler / RNG /
  sampler state through ``torch.save``, read back with ``weights_only=True``. Weights first,
  then the state naming their step; loading checks that the two agree.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

import torch

from .._utils.errors import UsageError
from .._utils.io import atomic_safetensors, atomic_torch_save, atomic_write_json, atomic_write_bytes

__all__ = ["RunDir", "RunExistsError", "RunLockedError", "CheckpointError", "RESULTS", "CONFIG", "CURVE",
           "WEIGHTS", "STATE"]

RESULTS = "results.json"
CONFIG = "config.yaml"
CURVE = "curve.png"
WEIGHTS = "checkpoint.safetensors"
WEIGHTS_NEXT = "checkpoint.next.safetensors"  # FIX: the weights of a save in progress (see save_checkpoint)
STATE = "checkpoint_state.pt"
LOCK = ".lock"


class RunExistsError(UsageError, FileExistsError):
    """``--out`` already holds a run that must not be overwritten silently."""


class RunLockedError(UsageError):
    """Another live process is running in this ``--out``."""


class CheckpointError(UsageError):
    """A checkpoint file cannot be read; the message names it and what to do."""


class RunDir:
    """The ``--out`` folder of one run (see the module docstring).

    ``RunDir(path, overwrite=False, resume=False)`` checks the folder, creates it and
    takes its lock (released by :meth:`close`, at exit, or when the process dies).
    ``overwrite`` removes only this module's own files, after the lock is held.
    """

    OWN_FILES = (RESULTS, CONFIG, CURVE, WEIGHTS, STATE, WEIGHTS_NEXT)  # FIX: WEIGHTS_NEXT added

    def __init__(self, path: str | os.PathLike, *, overwrite: bool = False, resume: bool = False):
        self.path = Path(path)
        self._lock_fd: int | None = None
        flag = "--resume" if resume else "--out"
        if resume:
            # FIX: the first save may have been cut before its weights left WEIGHTS_NEXT
            if not (self.path / STATE).exists() or not ((self.path / WEIGHTS).exists()
                                                       or (self.path / WEIGHTS_NEXT).exists()):
                raise UsageError(f"--resume {self.path}: no checkpoint there ({STATE} and {WEIGHTS}); "
                                 "start a new run with --out.")
            if self.finished() and not overwrite:
                raise RunExistsError(f"--resume {self.path}: that run already finished; nothing to resume.")
        elif self.path.exists() and not overwrite:
            if self.finished():
                raise RunExistsError(
                    f"--out {self.path} holds a finished run; pass --overwrite to replace it, or pick another --out.")
            if (self.path / STATE).exists():
                raise RunExistsError(
                    f"--out {self.path} holds an unfinished run; continue it with --resume {self.path}, "
                    "or pass --overwrite to start again.")
        if self.path.exists() and not self.path.is_dir():
            raise UsageError(f"{flag} {self.path} is a file, not a folder; pick another {flag}.")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            # Writability now, not at the first checkpoint thousands of steps later.
            atomic_write_bytes(self.path / ".write-test", b"")
            (self.path / ".write-test").unlink()
        except OSError as err:
            raise UsageError(f"{flag} {self.path} is not writable ({err.strerror or err}); "
                             f"pick a folder you can write to.") from None
        self._lock(flag)
        if overwrite and not resume:
            for name in self.OWN_FILES:
                (self.path / name).unlink(missing_ok=True)

    # ------------------------------------------------------------------ lock
    def _lock(self, flag: str) -> None:
        import fcntl

        fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            try:
                holder = (self.path / LOCK).read_text().strip() or "?"
            except OSError:
                holder = "?"
            raise RunLockedError(f"{flag} {self.path} is in use by another run (pid {holder}); wait for it to "
                                 "finish, or pick another --out.") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def close(self) -> None:
        """Release the lock (the lock file stays; it is harmless)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    # ------------------------------------------------------------------ files
    def finished(self) -> bool:
        try:
            return bool(json.loads((self.path / RESULTS).read_text()).get("finished"))
        except (OSError, ValueError, AttributeError):
            return False

    def write_results(self, results: dict) -> None:
        atomic_write_json(self.path / RESULTS, results)

    def write_config(self, text: str) -> None:
        atomic_write_bytes(self.path / CONFIG, text.encode())

    def save_checkpoint(self, weights: dict[str, torch.Tensor], state: dict[str, Any], metadata: dict[str, str]) -> None:
        """Weights first, then the state that names their step (checked by :meth:`load_checkpoint`).

        FIX (fault tests, kill -9): the new weights go to ``WEIGHTS_NEXT`` and replace ``WEIGHTS``
        only after the state is on disk. Writing ``WEIGHTS`` in place first left a window (the
        fsync'ed state write) in which ``kill -9`` made the pair inconsistent and the whole run
        unresumable; now a save cut anywhere leaves the previous (or the new) pair readable."""
        atomic_safetensors(weights, self.path / WEIGHTS_NEXT, {**metadata, "step": str(state["step"])})
        atomic_torch_save(state, self.path / STATE)
        self._promote_weights()

    def _promote_weights(self) -> None:
        os.replace(self.path / WEIGHTS_NEXT, self.path / WEIGHTS)

    def load_checkpoint(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        from safetensors import safe_open
        from safetensors.torch import load_file

        fix = ("move the folder aside and start again with --out (or --overwrite to restart in place)")
        state_path, weights_path = self.path / STATE, self.path / WEIGHTS
        try:
            state = torch.load(state_path, weights_only=True, map_location="cpu")
            if not isinstance(state, dict) or "step" not in state:
                raise ValueError("not a torchrl_lamo checkpoint state")
        except Exception as err:  # noqa: BLE001 - any failure means the same thing to the user
            raise CheckpointError(f"checkpoint {state_path} cannot be read ({_short(err)}); {fix}.") from None
        # FIX (see save_checkpoint): a save cut after its state was written left the matching weights
        # in WEIGHTS_NEXT; finish it. A WEIGHTS_NEXT of another step (cut before the state) is ignored.
        if (self.path / WEIGHTS_NEXT).exists() and _weights_step(self.path / WEIGHTS_NEXT) == str(state["step"]):
            self._promote_weights()
        try:
            with safe_open(str(weights_path), framework="pt") as f:
                wstep = (f.metadata() or {}).get("step")
            weights = load_file(str(weights_path))
        except Exception as err:  # noqa: BLE001
            raise CheckpointError(f"checkpoint {weights_path} cannot be read ({_short(err)}); {fix}.") from None
        if wstep != str(state["step"]):
            raise CheckpointError(
                f"checkpoint in {self.path} is inconsistent (weights at step {wstep}, state at step {state['step']}): "
                f"the last save was interrupted; {fix}.")
        return weights, state


def _weights_step(path: Path) -> str | None:
    """The ``step`` in a safetensors file's metadata (``None``: unreadable)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return (f.metadata() or {}).get("step")
    except Exception:  # noqa: BLE001 - an unreadable leftover is simply not used
        return None


def _short(err: BaseException) -> str:
    """The first line of an error, without torch's advice to unpickle with ``weights_only=False``."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    if "weights_only" in text or "Weights only load failed" in text:
        text = "not a valid checkpoint file"
    return text[:200]
