"""How long a cell is expected to take, from the cells of its method that already finished.

The local engine's ``--time-budget`` uses it so that a sweep near its end does not start a
cell it cannot finish: such a cell would be cut by the end of the session, and its checkpoint
would live only in the run folder, which a fresh machine does not have (it would run again
from step 0). The estimate is the longest ``script_wall_time_s`` among this method's finished
cells of the same task (any task when none), read from their run folders and the grid's
records. The longest, not the mean: the cells of one grid run alone or beside others, and a
cell cut at the end costs more than a cell left for the next sweep. No finished cell of the
method means no estimate (the cell is started while the budget lasts).
"""

from __future__ import annotations

from .cell import read_results
from .grid import Cell, Grid
from .records import raw_record

__all__ = ["expected_wall_s"]


def _wall_s(results: dict | None) -> float | None:
    if not isinstance(results, dict) or not results.get("finished"):
        return None
    wall = results.get("script_wall_time_s")
    return float(wall) if isinstance(wall, (int, float)) and wall > 0 else None


def expected_wall_s(grid: Grid, cell: Cell) -> float | None:
    """Seconds ``cell`` is expected to run (see the module docstring), or None when unknown."""
    same_task: list[float] = []
    any_task: list[float] = []
    for other in grid.cells():
        if other.method != cell.method or other.key == cell.key:
            continue
        # A record counts whether or not its flags still match the grid: how long a method takes
        # does not hinge on, say, a changed eval target.
        rec = raw_record(grid, other)
        for res in (read_results(grid.run_dir(other)), rec and rec["results"]):
            wall = _wall_s(res)
            if wall is not None:
                any_task.append(wall)
                if other.task == cell.task:
                    same_task.append(wall)
    walls = same_task or any_task
    return max(walls) if walls else None
