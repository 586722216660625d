"""Cell records: a finished cell's results kept outside its run folder, so a grid can be run
in pieces on machines that do not keep their files.

Run folders hold checkpoints and logs (hundreds of MB for a grid) and are not meant for git; a
grid with ``records: DIR`` also copies each finished cell's ``results.json`` (less its per-step
``train_log``, which stays in the run folder) to ``DIR/<method>/<task>-r<ratio>-s<seed>.json``,
small enough to commit. A cell whose run folder is gone but whose record matches the grid
counts as finished: the sweep skips it and its table reads the record. A record *matches* when
the flags it was run with (its ``command``: the script and its fresh-run flags, without the
run folder or the session flags) equal the flags the grid gives that cell now; a grid whose
flags changed runs the cell again and replaces the record when the new run finishes.
"""

from __future__ import annotations

import datetime as _dt
import json
import shlex
from pathlib import Path
from typing import Any

from .._utils.io import atomic_write_json
from .grid import Cell, Grid

__all__ = ["FORMAT", "cell_signature", "read_record", "record_path", "sync_record"]

FORMAT = 1
DROPPED = ("train_log",)  # per-step losses: in the run folder's results.json and log.csv


def record_path(grid: Grid, cell: Cell) -> Path | None:
    if grid.records is None:
        return None
    return grid.records / cell.method / f"{cell.task}-r{cell.ratio:g}-s{cell.seed}.json"


def _portable(grid: Grid, argv: list[str]) -> list[str] | None:
    """``argv`` of a fresh run as [script relative to the grid's root, flags...], without the
    launcher, ``--out DIR``, ``--overwrite`` or the grid's session flags; None if it is not one."""
    i = next((k for k, a in enumerate(argv) if a.endswith(".py")), None)
    if i is None or "--resume" in argv:
        return None
    script = Path(argv[i])
    try:
        script = script.resolve().relative_to(grid.root)
    except ValueError:
        pass
    rest = list(argv[i + 1:])
    if "--out" in rest:
        k = rest.index("--out")
        del rest[k:k + 2]
    rest = [a for a in rest if a != "--overwrite"]
    tail = list(grid.session_args)
    if tail and rest[-len(tail):] == tail:
        rest = rest[:-len(tail)]
    return [script.as_posix(), *rest]


def cell_signature(grid: Grid, cell: Cell) -> list[str]:
    """The flags the grid gives ``cell`` now, in the portable form a record stores."""
    from .cell import cell_command

    sig = _portable(grid, cell_command(grid, cell, "new"))
    assert sig is not None
    return sig


def _ran_with(grid: Grid, cell: Cell) -> list[str]:
    """The flags the cell's run was started with: its first fresh attempt's command when the
    attempt log has it (a run made by hand has none: then the grid's flags now)."""
    from .cell import attempt_records

    for rec in attempt_records(grid, cell):
        cmd = rec.get("command")
        if cmd and rec.get("state_before") in ("new", "started"):
            sig = _portable(grid, shlex.split(cmd))
            if sig is not None:
                return sig
    return cell_signature(grid, cell)


def read_record(grid: Grid, cell: Cell) -> dict[str, Any] | None:
    """The cell's record if it exists, parses and matches the grid's flags; else None."""
    path = record_path(grid, cell)
    if path is None:
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("format") != FORMAT or not isinstance(rec.get("results"), dict):
        return None
    if rec.get("command") != cell_signature(grid, cell) or not rec["results"].get("finished"):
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
