"""Cell records: a finished cell's results kept outside its run folder, so a grid can be run
in pieces on machines that do not keep their files.

Run folders hold checkpoints and logs (hundreds of MB for a grid) and are not meant for git; a
grid with ``records: DIR`` also copies each finished cell's ``results.json`` (less its per-step
``train_log``, which stays in the run folder) to ``DIR/<method>/<task>-r<ratio>-s<seed>.json``,
small enough to commit. A cell whose run folder is gone but whose record matches the grid
counts as finished: the sweep skips it and its table reads the record. A record *matches* when
both

* the flags it was run with (its ``command``: the script and its fresh-run flags, without the
  run folder or the session flags) equal the flags the grid gives that cell now, and
* the config those flags resolve to now (the script run with ``--print-config``: defaults <
  preset < flags, so a changed preset counts) equals the record's ``results.config`` over the
  fields that define the experiment (:func:`config_diff`: not the session options, the run
  folder or ``--config``/``--resume``/``--overwrite``; a field the record lacks matches when
  it holds its default now; what only the record has, versions, hardware, is ignored), and
* what the code does now that no flag sets agrees with the record (:func:`behaviour_diff`: the
  task's data sampling scheme).

A record that does not match is stale: the sweep says so in one line, runs the cell again and
replaces the record when the new run finishes; ``--collect`` does not read it. The configs are
resolved once per grid (one :class:`Grid` object, i.e. one sweep invocation) for every cell
with a record, by one ``python -m torchrl_lamo.sweep._resolve`` subprocess (each script is
imported once; parsing imports no torch: ~2 s for 80 cells); a script that cannot resolve (a usage error) leaves its records unmatched.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Any

from .._utils.io import atomic_write_json
from ..envs.tasks import default_dataset
from ..trainer.config import NOT_SAVED, SESSION_FIELDS
from .grid import Cell, Grid

__all__ = ["FORMAT", "NOT_COMPARED", "cell_signature", "config_diff", "raw_record", "read_record", "record_path",
           "resolve_configs", "stale_run_note", "sync_record"]

FORMAT = 1
DROPPED = ("train_log",)  # per-step losses: in the run folder's results.json and log.csv
# Config fields that do not define a cell's experiment: this invocation's options (they may
# change on --resume), the run folder, and the flags about where a config comes from.
NOT_COMPARED = frozenset(SESSION_FIELDS) | frozenset(NOT_SAVED) | {"out", "overwrite", "resume", "config",
                                                                    "progress"}
RESOLVE_TIMEOUT_S = 600.0


def record_path(grid: Grid, cell: Cell) -> Path | None:
    if grid.records is None:
        return None
    return grid.records / cell.method / f"{cell.task}-r{cell.ratio:g}-s{cell.seed}.json"


def _portable(grid: Grid, cell: Cell, argv: list[str]) -> list[str] | None:
    """``argv`` of a fresh run as [the method's entry (its script relative to the grid's folder, or
    ``-m MODULE``), flags...], without the launcher, ``--out DIR``, ``--overwrite`` or the grid's
    session flags; None if it is not one."""
    from .cell import target_index

    if "--resume" in argv:
        return None
    m = grid.method(cell.method)
    i = target_index(grid, cell, argv)
    if i >= 0:
        entry, rest = list(m.entry), list(argv[i + len(m.target):])
    else:  # a command of another script (the method's changed since): that script, as the grid would name it
        i = next((k for k, a in enumerate(argv) if a.endswith(".py") and k > 0), None)
        if i is None:
            return None
        entry = [Path(os.path.relpath(Path(argv[i]).resolve(), grid.folder or grid.root)).as_posix()]
        rest = list(argv[i + 1:])
    if "--out" in rest:
        k = rest.index("--out")
        del rest[k:k + 2]
    rest = [a for a in rest if a != "--overwrite"]
    tail = list(grid.session_args)
    if tail and rest[-len(tail):] == tail:
        rest = rest[:-len(tail)]
    return [*entry, *rest]


def cell_signature(grid: Grid, cell: Cell) -> list[str]:
    """The flags the grid gives ``cell`` now, in the portable form a record stores."""
    from .cell import cell_command

    sig = _portable(grid, cell, cell_command(grid, cell, "new"))
    assert sig is not None
    return sig


def _ran_with(grid: Grid, cell: Cell) -> list[str]:
    """The flags the cell's run was started with: its first fresh attempt's command when the
    attempt log has it (a run made by hand has none: then the grid's flags now)."""
    from .cell import attempt_records

    for rec in attempt_records(grid, cell):
        cmd = rec.get("command")
        if cmd and rec.get("state_before") in ("new", "started"):
            sig = _portable(grid, cell, shlex.split(cmd))
            if sig is not None:
                return sig
    return cell_signature(grid, cell)


def _json(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def _as_run(config: dict[str, Any]) -> dict[str, Any]:
    """A printed config as the run records it: the session fills a missing ``dataset`` with the
    task's own (:func:`~torchrl_lamo.envs.tasks.default_dataset`)."""
    if config.get("dataset") is None and isinstance(config.get("env"), str):
        config = {**config, "dataset": default_dataset(config["env"])}
    return config


def config_diff(new: dict[str, Any], old: dict[str, Any], defaults: dict[str, Any] | None = None
                ) -> list[tuple[str, Any, Any]]:
    """``(field, recorded, now)`` for every experiment field (not :data:`NOT_COMPARED`) of the
    config a cell resolves to now (``new``) that differs from its record's (``old``), after a
    JSON round-trip; a field the record lacks differs only when ``new`` holds a value other
    than its default (``defaults``; a field without a known default always differs). Fields
    only the record has are ignored. Empty: the record matches."""
    defaults = defaults or {}
    new, old = _json(_as_run(new)), _json(old)
    out = []
    for key, value in new.items():
        if key in NOT_COMPARED:
            continue
        if key in old:
            if old[key] != value:
                out.append((key, old[key], value))
        elif key not in defaults or _json(defaults[key]) != value:
            out.append((key, _ABSENT, value))
    return out


class _Absent:
    def __repr__(self) -> str:
        return "(absent)"


_ABSENT = _Absent()


def _show(value: Any) -> str:
    return repr(value) if value is _ABSENT else (value if isinstance(value, str) else json.dumps(value))


def _diff_text(diff: list[tuple[str, Any, Any]]) -> str:
    """``steps 400 -> 1500, lr ... (+2 more)``: the first three differing fields of a stale config."""
    shown = ", ".join(f"{k} {_show(a)} -> {_show(b)}" for k, a, b in diff[:3])
    return shown + (f" (+{len(diff) - 3} more)" if len(diff) > 3 else "")


class _Resolved:
    """The configs the cells of one grid resolve to now, computed once (per Grid object)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.configs: dict[str, dict[str, Any]] = {}  # cell key -> {"config", "defaults"} or {"error"}
        self.said: set[str] = set()  # cells whose stale / unresolved line was printed


_RESOLVED: dict[int, tuple[weakref.ref, _Resolved]] = {}
_RESOLVED_LOCK = threading.Lock()


def _resolved_for(grid: Grid) -> _Resolved:
    with _RESOLVED_LOCK:
        for k in [k for k, (ref, _) in _RESOLVED.items() if ref() is None]:
            del _RESOLVED[k]
        hit = _RESOLVED.get(id(grid))
        if hit is not None and hit[0]() is grid:
            return hit[1]
        state = _Resolved()
        _RESOLVED[id(grid)] = (weakref.ref(grid), state)
        return state


def _request(grid: Grid, cell: Cell, scratch: Path) -> dict[str, Any]:
    """The cell's fresh-run command as a request of ``_resolve``: its script and flags, with a
    throwaway ``--out`` (a script that ignores ``--print-config`` cannot touch the run folder)."""
    from .cell import cell_command, target_index

    m = grid.method(cell.method)
    cmd = cell_command(grid, cell, "new")
    argv = cmd[target_index(grid, cell, cmd) + len(m.target):]
    k = argv.index("--out")
    argv[k + 1] = str(scratch / cell.method / Path(argv[k + 1]).name)
    return {"module": m.module, "argv": argv} if m.module else {"script": m.script, "argv": argv}


def resolve_configs(grid: Grid, cells: list[Cell]) -> dict[str, dict[str, Any]]:
    """``cell key -> {"config": printed config, "defaults": field defaults}`` (or ``{"error": line}``)
    for ``cells``, by one ``python -m torchrl_lamo.sweep._resolve`` subprocess in the grid's root,
    with the trials' environment."""
    from .cell import trial_env

    if not cells:
        return {}
    env = trial_env(grid, cells[0])
    env["OMP_NUM_THREADS"] = "1"
    with tempfile.TemporaryDirectory(prefix="sweep-resolve-") as scratch:
        requests = [_request(grid, c, Path(scratch)) for c in cells]
        try:
            proc = subprocess.run([sys.executable, "-m", "torchrl_lamo.sweep._resolve"], input=json.dumps(requests),
                                  capture_output=True, text=True, cwd=grid.root, env=env, timeout=RESOLVE_TIMEOUT_S)
            lines, failure = proc.stdout.splitlines(), None
            if proc.returncode != 0:
                tail = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
                failure = f"the config resolver exited {proc.returncode}" + (f": {tail[-1][-200:]}" if tail else "")
        except (OSError, subprocess.TimeoutExpired) as err:
            lines, failure = [], f"the config resolver failed: {str(err).splitlines()[0]}"
    out: dict[str, dict[str, Any]] = {}
    for line in lines:
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # something a script wrote to the real stdout
        if isinstance(rec, dict) and isinstance(rec.get("i"), int) and 0 <= rec["i"] < len(cells):
            out[cells[rec["i"]].key] = rec
    for c in cells:
        out.setdefault(c.key, {"error": failure or "the config resolver gave no answer for this cell"})
    return out


def raw_record(grid: Grid, cell: Cell) -> dict[str, Any] | None:
    """The cell's record file as it is (format checked, not matched to the grid), or None when
    it is missing, corrupt or of another format."""
    path = record_path(grid, cell)
    if path is None:
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("format") != FORMAT or not isinstance(rec.get("results"), dict):
        return None
    return rec


def _load_record(grid: Grid, cell: Cell) -> dict[str, Any] | None:
    """The cell's record if it exists, parses, is finished and was run with the grid's flags."""
    rec = raw_record(grid, cell)
    if rec is None:
        return None
    if rec.get("command") != cell_signature(grid, cell) or not rec["results"].get("finished"):
        return None
    return rec


def _config_now(grid: Grid, cell: Cell) -> dict[str, Any]:
    """The config ``cell`` resolves to now; on the first call for a grid, every cell of it with a
    record or a finished run folder is resolved at once (one subprocess), later misses one by one."""
    state = _resolved_for(grid)
    with state.lock:
        if cell.key not in state.configs:
            todo = [c for c in grid.cells() if c.key not in state.configs and (
                _load_record(grid, c) is not None or _finished_run(grid, c) is not None)]
            if cell not in todo:
                todo.append(cell)
            state.configs.update(resolve_configs(grid, todo))
        return state.configs[cell.key]


def _finished_run(grid: Grid, cell: Cell) -> dict[str, Any] | None:
    from .cell import read_results

    res = read_results(grid.run_dir(cell))
    return res if res is not None and res.get("finished") else None


def stale_run_note(grid: Grid, cell: Cell) -> str | None:
    """One line when the cell's finished run folder ran with another config than the grid gives
    it now (flags or preset changed since), else None. The sweep still counts it as finished:
    a run folder is the user's, never deleted or overwritten; the line says how to rerun it."""
    res = _finished_run(grid, cell)
    if res is None or not isinstance(res.get("config"), dict):
        return None
    now = _config_now(grid, cell)
    if "error" in now:
        return None  # the cell's record (if any) reports it; a run folder is not judged on an error
    diff = config_diff(now["config"], res["config"], now.get("defaults")) + behaviour_diff(res, cell)
    if not diff:
        return None
    return (f"[sweep] run folder of {cell.label()} finished with another config than the grid gives now ({_diff_text(diff)});"
            f" kept and counted as finished: move {grid.run_dir(cell)} aside (or set another out) to run it again")


# Before the buffers recorded their sampling scheme, every task was sampled by this one.
_SAMPLING_BEFORE_IT_WAS_RECORDED = "lamo-mujoco"


def behaviour_diff(results: dict[str, Any], cell: Cell) -> list[tuple[str, Any, Any]]:
    """What the code does now that no flag shows and a record cannot match by its config: the data
    sampling scheme is the task's (``Task.sampling``, e.g. ``lamo-atari`` for Breakout since the
    Atari scheme came), so a record made under another (or before schemes were recorded: then
    ``lamo-mujoco``) is another experiment; ``(field, recorded, now)`` as :func:`config_diff`."""
    from ..envs.tasks import get_task

    data = results.get("dataset")
    if not isinstance(data, dict):
        return []  # a results.json without a dataset section: nothing to compare
    try:
        now = get_task(cell.task).sampling
    except ValueError:
        return []
    was = data.get("sampling", _SAMPLING_BEFORE_IT_WAS_RECORDED)
    return [] if was == now else [("sampling", was, now)]


def _say_once(grid: Grid, cell: Cell, line: str) -> None:
    state = _resolved_for(grid)
    with state.lock:
        if cell.key in state.said:
            return
        state.said.add(cell.key)
    print(line, flush=True)


def read_record(grid: Grid, cell: Cell) -> dict[str, Any] | None:
    """The cell's record if it exists, parses, matches the grid's flags and the config they
    resolve to now; else None (a stale record: with one line saying why)."""
    rec = _load_record(grid, cell)
    if rec is None:
        return None
    now = _config_now(grid, cell)
    if "error" in now:
        _say_once(grid, cell, f"[sweep] record of {cell.label()} cannot be checked ({grid.method(cell.method).shown} "
                              f"--print-config: {now['error']}); the cell runs again")
        return None
    recorded = rec["results"].get("config")
    diff = config_diff(now["config"], recorded if isinstance(recorded, dict) else {}, now.get("defaults"))
    diff += behaviour_diff(rec["results"], cell)
    if diff:
        _say_once(grid, cell, f"[sweep] record of {cell.label()} is stale: {_diff_text(diff)}; the cell runs again")
        return None
    return rec


def sync_record(grid: Grid, cell: Cell, results: dict[str, Any]) -> bool:
    """Write (atomically) the record of a finished cell whose run folder holds ``results``,
    unless an equal one is there; True when a file was written."""
    path = record_path(grid, cell)
    if path is None or not results.get("finished"):
        return False
    body = {k: v for k, v in results.items() if k not in DROPPED}
    rec = {"format": FORMAT, "grid": grid.name, "cell": cell.key, "method": cell.method, "task": cell.task,
           "ratio": cell.ratio, "seed": cell.seed, "command": _ran_with(grid, cell), "results": body}
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        old = None
    if isinstance(old, dict) and {k: v for k, v in old.items() if k != "recorded_utc"} == json.loads(
            json.dumps(rec)):
        return False  # unchanged: keep the file (and its git history) as it is
    rec["recorded_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    atomic_write_json(path, rec)
    return True
