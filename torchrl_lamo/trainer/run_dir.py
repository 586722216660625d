"""The ``--out`` folder of one run: what may be written there, one run at a time, and checkpoints.

* A run folder is recognised by its marker file ``.torchrl_lamo_run`` (JSON: the algorithm and
  script that own it, and the data the run trains on), written when the run starts. Folders of
  earlier versions, without the marker, are recognised by a ``results.json`` naming its
  ``"algorithm"`` and ``config`` beside a ``config.yaml``, or by a ``config.yaml`` of ours beside a
  checkpoint or with nothing but a run's own files. Every check below runs before anything is written.
* ``--out`` a missing or empty folder starts there. A folder that is not a run folder (a user's
  own files) is refused unless ``overwrite``; with it, only this module's own file names are
  written or replaced (:attr:`RunDir.OWN_FILES`, the marker, ``.lock``, and ``logs/``, which must
  not exist there already): nothing else is ever deleted.
* A run of another script (another ``algorithm``) is refused for ``--resume``, and for ``--out``
  unless ``overwrite``.
* A finished run (``results.json`` with ``"finished": true``) is refused unless ``overwrite``;
  an unfinished one with a checkpoint is refused unless ``resume`` or ``overwrite``, so two
  runs never mix their files. A new run into a folder of ours (``overwrite``, or a run that
  died before its first checkpoint) first removes the old run's files, ``logs/`` included, so
  no curve mixes two runs.
* An advisory lock (``fcntl.flock`` on ``.lock``, holding the owner's pid) is held for the
  run's life: a second run into the same folder is refused with the holder's pid. The kernel
  drops the lock when its process dies, however it dies (``kill -9`` included), so a lock is
  never stale.
* Checkpoints: the trainable weights in safetensors and the optimiser / scheduler / RNG /
  sampler state through ``torch.save``, read back with ``weights_only=True``. Weights first,
  then the state naming their step; loading checks that the two agree. Every file is written
  atomically (temporary file, then rename).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .._utils.errors import UsageError
from .._utils.io import atomic_safetensors, atomic_torch_save, atomic_write_json, atomic_write_bytes

__all__ = ["RunDir", "RunExistsError", "RunLockedError", "CheckpointError", "RunOwner", "run_owner", "RESULTS",
           "CONFIG", "CURVE", "WEIGHTS", "STATE", "MARKER", "LOGS", "ALGORITHM_SCRIPTS"]

RESULTS = "results.json"
CONFIG = "config.yaml"
CURVE = "curve.png"
WEIGHTS = "checkpoint.safetensors"
WEIGHTS_NEXT = "checkpoint.next.safetensors"  # the weights of a save in progress (see save_checkpoint)
STATE = "checkpoint_state.pt"
LOCK = ".lock"
MARKER = ".torchrl_lamo_run"
LOGS = "logs"
_WRITE_TEST = ".write-test"
_CONFIG_HEADER = "# torchrl_lamo run config"  # the first line config_to_yaml writes

# The example script of each ``OfflineSession`` algorithm, by file name, for the messages: where
# it lives (a checkout's examples folder, a copy of the user's) is not the library's to know.
ALGORITHM_SCRIPTS = {"lamo": "offline_lamo.py", "torchrl-dt": "offline_dt.py", "bc": "offline_bc.py",
                     "cql": "offline_cql.py", "iql": "offline_iql.py", "td3bc": "offline_td3bc.py"}


class RunExistsError(UsageError, FileExistsError):
    """``--out`` already holds a run (or other files) that must not be overwritten silently."""


class RunLockedError(UsageError):
    """Another live process is running in this ``--out``."""


class CheckpointError(UsageError):
    """A checkpoint file cannot be read; the message names it and what to do."""


@dataclass(frozen=True)
class RunOwner:
    """Who owns a run folder: ``algorithm`` (``None``: not recorded) and how it was recognised."""

    algorithm: str | None
    how: str  # "marker" or "legacy"

    @property
    def script(self) -> str:
        return ALGORITHM_SCRIPTS.get(self.algorithm or "", f"the script of algorithm {self.algorithm!r}")


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def run_owner(path: str | os.PathLike) -> RunOwner | None:
    """The owner of the run folder ``path``, or ``None`` when it is not a run folder of this project."""
    path = Path(path)
    if (path / MARKER).is_file():
        marker = _read_json(path / MARKER)
        algorithm = marker.get("algorithm") if isinstance(marker, dict) else None
        return RunOwner(algorithm if isinstance(algorithm, str) else None, "marker")
    results = _read_json(path / RESULTS)
    if (isinstance(results, dict) and isinstance(results.get("algorithm"), str)
            and isinstance(results.get("config"), dict) and (path / CONFIG).is_file()):
        return RunOwner(results["algorithm"], "legacy")
    if _config_is_ours(path / CONFIG):
        # Cut after its first checkpoint, before its first results.json; or one that died before
        # its first checkpoint, if nothing but a run's own files is there.
        if (path / STATE).is_file() or all(_is_run_file(n) for n in os.listdir(path)):
            return RunOwner(None, "legacy")
    return None


def _is_run_file(name: str) -> bool:
    """A name a run writes in its folder (temporary files of an atomic write included)."""
    return (name in (*RunDir.OWN_FILES, LOCK, MARKER, LOGS, _WRITE_TEST)
            or any(name.startswith(f".{own}.") for own in (*RunDir.OWN_FILES, MARKER, _WRITE_TEST)))


def _config_is_ours(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(_CONFIG_HEADER)).decode("utf-8", "replace") == _CONFIG_HEADER
    except OSError:
        return False


def _listing(names: list[str], limit: int = 4) -> str:
    shown = ", ".join(sorted(names)[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


class RunDir:
    """The ``--out`` folder of one run (see the module docstring).

    ``RunDir(path, overwrite=False, resume=False, algorithm=None, logs=True)`` checks the folder
    (``algorithm``: the script's, compared with the folder's owner; ``logs``: this run writes
    ``logs/``), creates it and takes its lock (released by :meth:`close`, at exit, or when the
    process dies). A new run then clears the old run's own files and writes the marker.
    """

    OWN_FILES = (RESULTS, CONFIG, CURVE, WEIGHTS, STATE, WEIGHTS_NEXT)

    def __init__(self, path: str | os.PathLike, *, overwrite: bool = False, resume: bool = False,
                 algorithm: str | None = None, logs: bool = True):
        self.path = Path(path)
        self.algorithm = algorithm
        self._lock_fd: int | None = None
        flag = "--resume" if resume else "--out"
        self._check(flag, overwrite=overwrite, resume=resume, logs=logs)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            # Writability now, not at the first checkpoint thousands of steps later.
            atomic_write_bytes(self.path / _WRITE_TEST, b"")
            (self.path / _WRITE_TEST).unlink()
        except OSError as err:
            raise UsageError(f"{flag} {self.path} is not writable ({err.strerror or err}); "
                             f"pick a folder you can write to.") from None
        self._lock(flag)
        # Checked again under the lock: a run that started and finished between the first check
        # and the lock would otherwise be replaced.
        try:
            self._check(flag, overwrite=overwrite, resume=resume, logs=logs)
        except UsageError:
            self.close()
            raise
        if not resume:
            self._start_clean(overwrite)

    # ------------------------------------------------------------------ checks (nothing written)
    def _check(self, flag: str, *, overwrite: bool, resume: bool, logs: bool) -> None:
        p = self.path
        if p.is_symlink() and not p.exists():
            raise UsageError(f"{flag} {p} is a symbolic link to {os.readlink(p)}, which does not exist; "
                             f"pick another {flag} or create the folder it points to.")
        if p.exists() and not p.is_dir():
            raise UsageError(f"{flag} {p} is a file, not a folder; pick another {flag}.")
        owner = run_owner(p) if p.is_dir() else None
        if resume:
            if owner is None:
                raise UsageError(f"--resume {p} is not a run folder of torchrl_lamo (no {MARKER}, no {RESULTS} "
                                 f"naming its algorithm); nothing to resume: start a new run with --out.")
            self._check_algorithm(owner, flag, overwrite=False)
            # The first save may have been cut before its weights left WEIGHTS_NEXT.
            if not (p / STATE).exists() or not ((p / WEIGHTS).exists() or (p / WEIGHTS_NEXT).exists()):
                raise UsageError(f"--resume {p}: no checkpoint there ({STATE} and {WEIGHTS}); "
                                 "start a new run with --out.")
            if self.finished() and not overwrite:
                raise RunExistsError(f"--resume {p}: that run already finished; nothing to resume.")
            return
        if not p.is_dir():
            return  # created below
        others = [n for n in os.listdir(p) if n not in (LOCK, _WRITE_TEST)]
        if not others:
            return  # an empty folder (or one left empty by a refused start)
        if owner is None:
            if not overwrite:
                raise RunExistsError(
                    f"--out {p} is not empty and is not a torchrl_lamo run folder (it holds {_listing(others)}); "
                    "nothing was written: pick a new or empty folder, or pass --overwrite to write this run there "
                    f"(it replaces only files of the names a run writes: {CONFIG}, {RESULTS}, {CURVE}, the "
                    f"checkpoint files, {LOGS}/; nothing else is deleted).")
            if logs and os.path.lexists(p / LOGS):
                raise RunExistsError(
                    f"--out {p} is not a run folder and already holds a {LOGS}/ of its own: --overwrite never "
                    f"deletes what it did not write, and this run's logs would mix with it; move {p / LOGS} "
                    "aside, pick another --out, or pass --logger none.")
            return
        self._check_algorithm(owner, flag, overwrite=overwrite)
        if overwrite:
            return
        if self.finished():
            raise RunExistsError(
                f"--out {p} holds a finished run; pass --overwrite to replace it, or pick another --out.")
        if (p / STATE).exists():
            raise RunExistsError(
                f"--out {p} holds an unfinished run; continue it with --resume {p}, "
                "or pass --overwrite to start again.")

    def _check_algorithm(self, owner: RunOwner, flag: str, *, overwrite: bool) -> None:
        if self.algorithm is None or owner.algorithm is None or owner.algorithm == self.algorithm:
            return
        this = ALGORITHM_SCRIPTS.get(self.algorithm, self.algorithm)
        if flag == "--resume":
            raise RunExistsError(
                f"--resume {self.path} is a run of {owner.script} (algorithm {owner.algorithm}), not of {this} "
                f"({self.algorithm}); nothing was written: continue it with `python {owner.script} --resume "
                f"{self.path}`.")
        if not overwrite:
            raise RunExistsError(
                f"--out {self.path} holds a run of {owner.script} (algorithm {owner.algorithm}), not of {this}; "
                "nothing was written: pick another --out, or pass --overwrite to replace it.")

    def _start_clean(self, overwrite: bool) -> None:
        """A new run: remove an old run's files (``logs/`` too when the folder is ours), write the marker."""
        ours = run_owner(self.path) is not None
        if ours or overwrite:
            for name in (*self.OWN_FILES, MARKER):
                (self.path / name).unlink(missing_ok=True)
        logs = self.path / LOGS
        if ours and os.path.lexists(logs):
            if logs.is_dir() and not logs.is_symlink():
                shutil.rmtree(logs)
            else:  # a link (or file) in our folder: drop it, never what it points to
                logs.unlink()
        self._write_marker({"data": None})

    # ------------------------------------------------------------------ the marker
    def _marker(self) -> dict:
        marker = _read_json(self.path / MARKER)
        return marker if isinstance(marker, dict) else {}

    def _write_marker(self, update: dict) -> None:
        marker = {"torchrl_lamo_run": 1, "algorithm": self.algorithm,
                  "script": ALGORITHM_SCRIPTS.get(self.algorithm or ""),
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **self._marker(), **update}
        if self.algorithm is not None:
            marker["algorithm"] = marker.get("algorithm") or self.algorithm
        atomic_write_json(self.path / MARKER, marker)

    def pinned_data(self) -> dict | None:
        """The data the run started on: ``{"resolved_id", "fingerprint", ...}`` from the marker, or,
        for a folder of an earlier version, the id its ``results.json`` records (no fingerprint)."""
        data = self._marker().get("data")
        if isinstance(data, dict) and data.get("resolved_id"):
            return data
        results = _read_json(self.path / RESULTS)
        entry = results.get("dataset") if isinstance(results, dict) else None
        if isinstance(entry, dict) and isinstance(entry.get("dataset"), str):
            return {"resolved_id": entry["dataset"], "fingerprint": entry.get("fingerprint"), "pinned": "results.json"}
        return None

    def pin_data(self, data: dict) -> None:
        """Record the data the run trains on (at its start; on a folder without a pin, at its resume)."""
        self._write_marker({"data": data})

    # ------------------------------------------------------------------ lock
    def _lock(self, flag: str) -> None:
        import fcntl

        try:  # O_NOFOLLOW: a link planted as .lock never gets a pid written into its target
            fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError as err:
            raise UsageError(f"{flag} {self.path}: cannot open its lock file {self.path / LOCK} "
                             f"({err.strerror or err}); remove it if it is not a run's lock.") from None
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

        The new weights go to ``WEIGHTS_NEXT`` and replace ``WEIGHTS``
        only after the state is on disk. Writing ``WEIGHTS`` in place first left a window (the
        fsync'ed state write) in which ``kill -9`` made the pair inconsistent and the whole run
        unresumable; now a save cut anywhere leaves the previous (or the new) pair readable."""
        atomic_safetensors(weights, self.path / WEIGHTS_NEXT, {**metadata, "step": str(state["step"])})
        try:
            atomic_torch_save(state, self.path / STATE)
        except OSError:
            # The previous pair stays the checkpoint; these weights would only hold the space a
            # full disk lacks.
            (self.path / WEIGHTS_NEXT).unlink(missing_ok=True)
            raise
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
        # (See save_checkpoint.) A save cut after its state was written left the matching weights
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
