"""Sweeps over (task, ratio, seed, method) grids: every cell one run of a method's script,
on this machine (``local``), on Ray (``ray``) or through submitit (``submitit``), with finished
cells skipped, failed ones retried (resumed from their checkpoint) and every ``results.json``
collected into one score table. ``python -m torchrl_lamo.sweep GRID.yaml``; ``docs/sweeps.md``.

The top part of the package: it may import ``trainer`` and everything below, nothing imports it.
"""

from .cli import main, run_sweep
from .grid import Cell, Grid, Method, Resources, load_grid, load_method_table
from .table import collect, format_markdown, table_rows

__all__ = ["Cell", "Grid", "Method", "Resources", "collect", "format_markdown", "load_grid", "load_method_table",
           "main", "run_sweep", "table_rows"]
