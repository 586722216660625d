"""Before any cell starts: every distinct command of the sweep, checked by its own script.

A grid's ``preset:`` and ``args:`` are the scripts' flags, which the grid loader cannot know:
``preset: smok`` or ``args: [--stepz, "5"]`` used to pass, start every cell, fail in each
(with its retries) and leave a run folder per cell. Here each distinct command a sweep is about
to run is run first with ``--print-config`` (``trainer/config/parsing.py``: it parses and checks every
flag, prints the config and exits 0 before any work, importing no torch), into a throwaway
``--out``. Cells that differ only in ``--seed`` share one check; a run resumed from its
checkpoint runs its saved config, so one ``--resume DIR SESSION_ARGS`` check stands for all of
them (it checks the grid's ``session_args``). The checks run in parallel, one per core.

The first failure is one :class:`UsageError` line naming the grid file, the cell, the script and
the script's own error, e.g.::

    error: grid.yaml: lamo hopper r=1 s=0: ../../examples/offline_lamo.py: --preset smok: choose one of cpu, paper, smoke. No cell was started.

A method's script must therefore accept ``--print-config`` (every script built on
``trainer.config.parse_config`` does).
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .._utils.errors import UsageError
from .cell import cell_command, target_index, trial_env
from .grid import Cell, Grid

__all__ = ["PREFLIGHT_TIMEOUT_S", "preflight"]

PREFLIGHT_TIMEOUT_S = 300.0
PRINT_CONFIG = "--print-config"


def _script_argv(grid: Grid, cell: Cell, cmd: list[str]) -> list[str]:
    """``cmd`` as ``python SCRIPT ARGS``: a torchrun cell's launcher dropped (parsing is per process)."""
    return [cmd[0], *cmd[target_index(grid, cell, cmd):]]


def _signature(argv: list[str]) -> tuple[str, ...]:
    out, skip = [], False
    for i, a in enumerate(argv):
        if skip:
            skip = False
            continue
        if a in ("--seed", "--out") and i + 1 < len(argv):
            out.append(a)
            skip = True
            continue
        out.append(a)
    return tuple(out)


def _checks(grid: Grid, cells: list[Cell], states: dict[str, str], scratch: Path) -> list[tuple[Cell, list[str]]]:
    fresh: dict[tuple, tuple[Cell, list[str]]] = {}
    resume: tuple[Cell, list[str]] | None = None
    for c in cells:
        state = states.get(c.key, "new")
        if state == "checkpoint":
            if resume is None:
                resume = (c, _script_argv(grid, c, cell_command(grid, c, "checkpoint")))
            continue
        argv = _script_argv(grid, c, cell_command(grid, c, "new"))
        sig = _signature(argv)
        if sig in fresh:
            continue
        k = argv.index("--out")
        argv[k + 1] = str(scratch / f"check{len(fresh)}")
        fresh[sig] = (c, argv)
    return list(fresh.values()) + ([resume] if resume else [])


def _error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln.strip() for ln in (proc.stderr or "").splitlines() if ln.strip()]
    err = [ln for ln in lines if ln.startswith("error:") or ": error:" in ln]
    line = err[-1] if err else (lines[-1] if lines else f"exited {proc.returncode}")
    return line.split("error:", 1)[1].strip() if "error:" in line else line


def _run(grid: Grid, cell: Cell, argv: list[str]) -> str | None:
    env = trial_env(grid, cell)
    env["OMP_NUM_THREADS"] = "1"
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        env.pop(var, None)
    try:
        proc = subprocess.run([*argv, PRINT_CONFIG], cwd=grid.root, env=env, capture_output=True, text=True,
                              stdin=subprocess.DEVNULL, timeout=PREFLIGHT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return f"did not stop at {PRINT_CONFIG} within {PREFLIGHT_TIMEOUT_S:g} s (does it use parse_config?)"
    except OSError as err:
        return f"cannot run it ({err.strerror or err})"
    return None if proc.returncode == 0 else _error_line(proc)


def preflight(grid: Grid, cells: list[Cell], states: dict[str, str]) -> None:
    """Check every distinct command of ``cells`` (see the module docstring); raises
    :class:`UsageError` with one line on the first that its script refuses."""
    if not cells:
        return
    with tempfile.TemporaryDirectory(prefix="sweep-preflight-") as scratch:
        checks = _checks(grid, cells, states, Path(scratch))
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cores = os.cpu_count() or 1
        with ThreadPoolExecutor(max_workers=max(1, min(len(checks), cores))) as pool:
            errors = list(pool.map(lambda job: _run(grid, *job), checks))
    for (cell, argv), err in zip(checks, errors):
        if err is not None:
            script = grid.method(cell.method).shown
            raise UsageError(f"{grid.source}: {cell.label()}: {script}: {err.rstrip('.')}. No cell was started; "
                             f"fix the grid's preset/args (or the method's) and run it again.")
