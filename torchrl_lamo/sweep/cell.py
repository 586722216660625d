"""One cell of a sweep: its command line, the state of its run folder, and one attempt at it.

Every engine runs a cell the same way, through :func:`run_attempt`: the example script as a
subprocess (so it runs exactly as from a shell), a fresh run into its folder, or
``--resume`` when an earlier attempt left a checkpoint. Each attempt appends one line to
``<out>/<method>/<name>.attempts.jsonl`` (command, exit status, wall time, host, engine) and
its output to ``<name>.log`` beside the run folder, wherever it ran: the sweep's summary is
built from those files, not from what an engine says about them.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .._utils.parent_watch import FORWARDS_ENV
from .grid import Cell, Grid

# what an engine calls as cells start and end: on_event(cell, event, info)
Event = Callable[[Cell, str, dict], None]

__all__ = ["CellFailed", "attempt_records", "cell_command", "cell_state", "divergence_note", "lock_holder",
           "read_results", "run_attempt", "score_is_finite", "stop_live"]

GRACE_S = 30.0  # after SIGTERM (a timeout), how long a run may take to checkpoint before SIGKILL
DIVERGED_RC = 3  # a run whose loss or gradient went non-finite (trainer): failed, never retried
PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])  # the folder holding this torchrl_lamo
# The run folder's files, as trainer/run_dir.py names them (tests/test_sweep.py checks they agree):
# not imported from there, since that imports torch, seconds per trial for four names.
RESULTS, STATE, WEIGHTS, WEIGHTS_NEXT = ("results.json", "checkpoint_state.pt", "checkpoint.safetensors",
                                         "checkpoint.next.safetensors")
_LIVE: set[subprocess.Popen] = set()  # attempts running in this process (stop_live stops them)
_LIVE_LOCK = threading.Lock()


class CellFailed(RuntimeError):
    """An attempt ended without a finished run (the engines retry it)."""


# ---------------------------------------------------------------------- run folder
def read_results(run_dir: Path) -> dict | None:
    try:
        res = json.loads((Path(run_dir) / RESULTS).read_text())
    except (OSError, ValueError):
        return None
    return res if isinstance(res, dict) else None


def score_is_finite(res: dict | None) -> bool:
    """False for a results.json whose score is NaN or infinite (an old diverged run called
    finished); a missing score (no evaluation) is not a non-finite one."""
    score = (res or {}).get("score")
    return score is None or (isinstance(score, (int, float)) and not isinstance(score, bool) and math.isfinite(score))


def divergence_note(res: dict | None) -> str | None:
    """One line when ``res`` is a run that diverged (its results say so, or its score is not
    finite), else None. Such a run is failed and never retried: it would diverge again."""
    if res is None:
        return None
    if res.get("status") == "diverged":
        div = res.get("divergence") if isinstance(res.get("divergence"), dict) else {}
        where = f" at step {div['step']}" if "step" in div else ""
        what = f" ({div.get('what') or div.get('reason') or div.get('message')})" if any(
            div.get(k) for k in ("what", "reason", "message")) else ""
        return f"diverged{where}{what}"
    if res.get("finished") and not score_is_finite(res):
        return f"finished with a non-finite score ({res.get('score')})"
    return None


def lock_holder(run_dir: Path) -> int | None:
    """The pid of a live process holding ``run_dir``'s lock (``flock`` on ``.lock``), else None."""
    import fcntl

    path = Path(run_dir) / ".lock"
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        try:
            return int(path.read_text().strip() or 0) or -1
        except (OSError, ValueError):
            return -1
    finally:
        os.close(fd)  # drops the probe's own lock, if it got one
    return None


def cell_state(run_dir: Path) -> str:
    """``finished`` (its results.json says so), ``diverged`` (failed for good: its loss went
    non-finite, or an old run recorded a non-finite score), ``checkpoint`` (resumable),
    ``started`` (a folder without a checkpoint: started again with --overwrite) or ``new``."""
    run_dir = Path(run_dir)
    res = read_results(run_dir)
    if divergence_note(res) is not None:
        return "diverged"
    if res is not None and res.get("finished"):
        return "finished"
    # --resume reads the run's config from its results.json, or from the config.yaml written at
    # its start (a run cut right after its first checkpoint, before its first results.json).
    has_config = (res is not None and isinstance(res.get("config"), dict)) or (run_dir / "config.yaml").exists()
    if has_config and (run_dir / STATE).exists() and ((run_dir / WEIGHTS).exists() or (run_dir / WEIGHTS_NEXT).exists()):
        return "checkpoint"
    return "started" if run_dir.exists() else "new"


# ---------------------------------------------------------------------- command line
def cell_command(grid: Grid, cell: Cell, state: str = "new") -> list[str]:
    """The attempt's argv: ``--resume`` from a checkpoint, else a fresh run with every flag.

    A method with ``nproc > 1`` runs under ``torchrun --standalone --nproc_per_node N`` (as
    ``python -m torchrl_lamo.sweep._torchrun``, torchrun in the sweep's interpreter)."""
    m = grid.method(cell.method)
    run_dir = grid.run_dir(cell)
    launcher = [sys.executable]
    if m.resources.nproc > 1:  # torchrun, exiting 130 / 143 after a signal (sweep/_torchrun.py)
        launcher += ["-m", "torchrl_lamo.sweep._torchrun", "--standalone", "--nproc_per_node", str(m.resources.nproc)]
    if state == "checkpoint":
        return [*launcher, *m.target, "--resume", str(run_dir), *grid.session_args]
    cmd = [*launcher, *m.target, "--preset", m.preset or grid.preset, "--env", cell.task, "--ratio", f"{cell.ratio:g}",
           "--seed", str(cell.seed), "--out", str(run_dir), *grid.args, *m.args]
    if cell.task in grid.datasets:
        cmd += ["--dataset", grid.datasets[cell.task]]
    cmd += list(grid.session_args)
    if state == "started":
        cmd.append("--overwrite")  # an unfinished run without a checkpoint: start it again
    return cmd


def target_index(grid: Grid, cell: Cell, cmd: list[str]) -> int:
    """Where the method's script (or ``-m module``) starts in ``cmd``, after any launcher;
    -1 when it is not there (a command of another script)."""
    target = list(grid.method(cell.method).target)
    start = 3 if len(cmd) > 2 and cmd[1:3] == ["-m", "torchrl_lamo.sweep._torchrun"] else 1
    return next((i for i in range(start, len(cmd) - len(target) + 1) if cmd[i:i + len(target)] == target), -1)


def trial_env(grid: Grid, cell: Cell) -> dict[str, str]:
    """The attempt's environment: this one, the grid's ``env``, and this torchrl_lamo first on the path."""
    m = grid.method(cell.method)
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, int(m.resources.cpus))))  # as Ray sets it for its workers
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    env.setdefault("TQDM_DISABLE", "1")
    env["PYTHONUNBUFFERED"] = "1"
    env[FORWARDS_ENV] = "1"  # a scheduler's signal may reach a run twice: directly and from the sweep
    env.update(grid.env)
    rest = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join([PACKAGE_PARENT, *rest])
    return env


# ---------------------------------------------------------------------- attempts
def _files(grid: Grid, cell: Cell) -> tuple[Path, Path]:
    run_dir = grid.run_dir(cell)
    return run_dir.parent / f"{run_dir.name}.log", run_dir.parent / f"{run_dir.name}.attempts.jsonl"


def attempt_records(grid: Grid, cell: Cell, sweep_id: str | None = None) -> list[dict]:
    """The attempts recorded for ``cell`` (those of one sweep when ``sweep_id`` is given)."""
    _, path = _files(grid, cell)
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line cut by a crash of the writer
        if sweep_id is None or rec.get("sweep_id") == sweep_id:
            out.append(rec)
    return out


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the process that started it dies (Linux), so a
    killed engine worker never leaves its run going; the run checkpoints and exits 143."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_attempt(grid: Grid, cell: Cell, *, sweep_id: str, engine: str,
                stopping: threading.Event | None = None) -> dict[str, Any]:
    """Run one attempt at ``cell`` and wait for it; returns its record (``ok``: a finished run).

    Called in the process (thread) that waits for it: the child gets SIGTERM if that thread dies.
    ``stopping`` set (the sweep was interrupted) stops an attempt that started after
    :func:`stop_live` looked at the running ones, as that would have."""
    run_dir = grid.run_dir(cell)
    log, records = _files(grid, cell)
    attempt = len(attempt_records(grid, cell, sweep_id)) + 1
    state = cell_state(run_dir)
    rec: dict[str, Any] = {"sweep_id": sweep_id, "engine": engine, "attempt": attempt, "state_before": state,
                           "host": socket.gethostname(),
                           "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    if state == "finished":  # finished meanwhile (an engine retried a trial whose run had ended)
        return {**rec, "ok": True, "rc": None, "wall_s": 0.0, "command": None}
    if state == "diverged":  # never again: it would diverge again
        return {**rec, "ok": False, "rc": None, "wall_s": 0.0, "command": None, "final": True,
                "detail": divergence_note(read_results(run_dir))}
    cmd = cell_command(grid, cell, state)
    rec["command"] = " ".join(shlex.quote(c) for c in cmd)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"\n=== attempt {attempt} ({engine}, sweep {sweep_id}, {rec['started_utc']}, {rec['host']}): "
                f"{rec['command']}\n")
        f.flush()
        proc = subprocess.Popen(cmd, cwd=grid.root, env=trial_env(grid, cell), stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with_parent)
        rec["pid"] = proc.pid
        with _LIVE_LOCK:
            _LIVE.add(proc)
        try:
            # Set before stop_live() looks at _LIVE: either that call saw this attempt or this sees the flag.
            if stopping is not None and stopping.is_set():
                _stop(proc)
            rc: Any = proc.wait(timeout=grid.timeout_s)
        except subprocess.TimeoutExpired:
            rc = "timeout"
            _stop(proc)
        except BaseException:  # the engine is stopping (Ctrl-C, a cancelled trial): let the run checkpoint
            _stop(proc)
            raise
        finally:
            with _LIVE_LOCK:
                _LIVE.discard(proc)
    rec["rc"], rec["wall_s"] = rc, time.perf_counter() - t0
    res = read_results(run_dir)
    diverged = divergence_note(res)
    rec["ok"] = rc == 0 and res is not None and bool(res.get("finished")) and diverged is None
    holder = None if rec["ok"] else lock_holder(run_dir)
    if not rec["ok"]:
        try:
            tail = log.read_text()[-4000:].strip().splitlines()
        except OSError:
            tail = []
        rec["detail"] = next((ln for ln in reversed(tail) if ln.strip()), "")[-300:] if tail else ""
        if rc == 0:
            rec["detail"] = "exited 0 without a finished results.json"
        elif stopping is not None and stopping.is_set():
            rec["stopped_by_sweep"] = True  # the sweep's own SIGTERM: it checkpointed, not a failure
        if diverged is not None or rc == DIVERGED_RC:
            rec["diverged"], rec["final"] = True, True  # a retry would diverge again
            rec["detail"] = diverged or rec["detail"]
        elif holder is not None:
            # Another process (a run started by hand, another sweep) holds the folder: retrying
            # cannot help, and the cell is not this sweep's to call failed.
            rec["locked_by"], rec["final"] = holder, True
            rec["detail"] = f"run folder in use by pid {holder}"
    with open(records, "a") as f:  # one short line per attempt: O_APPEND keeps lines whole
        f.write(json.dumps(rec) + "\n")
    return rec


def stop_live(sig: int = signal.SIGTERM) -> None:
    """``sig`` to every attempt this process is running: SIGTERM, each checkpoints and exits 143;
    SIGKILL, each stops at once (losing the steps since its last checkpoint), workers included."""
    with _LIVE_LOCK:
        procs = list(_LIVE)
    for proc in procs:
        if proc.poll() is None:
            _signal_attempt(proc, sig)


def _descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (Linux ``/proc``; empty elsewhere)."""
    children: dict[int, list[int]] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for name in entries:
        if not name.isdigit():
            continue
        try:
            stat = Path(f"/proc/{name}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])  # after "(comm)", which may hold spaces
        children.setdefault(ppid, []).append(int(name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _signal_attempt(proc: subprocess.Popen, sig: int) -> None:
    """``sig`` to the attempt's process group (the script, or torchrun); SIGKILL also to every
    process below it: torchrun starts its workers in sessions of their own, so its group holds
    none of them, and a worker left running keeps training and keeps the run folder's lock.
    (SIGTERM goes to the group alone: torchrun forwards it, once, to each worker.)"""
    below = _descendants(proc.pid) if sig == signal.SIGKILL else []  # before their launcher dies
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass
    for pid in below:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the attempt (it checkpoints), SIGKILL to all of it after the grace period."""
    for sig, wait in ((signal.SIGTERM, GRACE_S), (signal.SIGKILL, 10.0)):
        if proc.poll() is not None:
            return
        _signal_attempt(proc, sig)
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue


def final_status(rec: dict) -> str | None:
    """The cell's status after an attempt that no retry can change, else None: a run that
    diverged, or a run folder another process holds (a run started by hand, another sweep)."""
    if not rec.get("final"):
        return None
    if rec.get("locked_by") is not None:
        return f"not run (run folder in use by pid {rec['locked_by']})"
    return "diverged"


def status_from_run(grid: Grid, cell: Cell, sweep_id: str, errored: bool) -> str:
    """What a cell's run folder and this sweep's attempt records say, whatever an engine
    reported: Ray Tune calls a trial it stopped at Ctrl-C terminated, not failed."""
    state = cell_state(grid.run_dir(cell))
    if state == "finished":
        return "finished"
    if state == "diverged":
        return "diverged"
    recs = attempt_records(grid, cell, sweep_id)
    if recs and (final := final_status(recs[-1])):
        return final
    return "failed" if errored or (recs and not recs[-1].get("ok")) else "interrupted"


def child_pythonpath() -> str:
    """PYTHONPATH for a cell's process on any node: this checkout first, then the caller's."""
    return os.pathsep.join([PACKAGE_PARENT, *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]])
