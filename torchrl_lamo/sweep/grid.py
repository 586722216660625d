"""The sweep's grid (``GRID.yaml``) as typed dataclasses, checked before any work starts.

A grid is every ``(task, ratio, seed, method)`` cell; each cell is one run of a method's
script into ``<out>/<method>/<task>-r<ratio>-s<seed>``. ``docs/sweeps.md`` documents
every field. A method names what it runs: ``script:`` (a path relative to the file that names
it: the grid, or the method table it reads with ``method_table:``) or ``module:`` (run as
``python -m``), so a grid works from any folder and with an installed package; the library
holds no checkout paths. Every error is a :class:`UsageError` whose one line names the file,
the field and the fix.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._utils.errors import UsageError
from ..envs.tasks import get_task, known_tasks
from ..trainer.config import SESSION_FIELDS
from .methods import Method, Resources, flag_list, load_method_table, method_table, methods_of, read_yaml

__all__ = ["Cell", "Grid", "Method", "Resources", "load_grid", "load_method_table"]

GRID_FIELDS = ("name", "root", "out", "preset", "tasks", "ratios", "seeds", "methods", "method_table", "args",
               "session_args", "datasets", "env", "retries", "timeout_s", "records")


@dataclass(frozen=True)
class Cell:
    """One ``(task, ratio, seed, method)`` run; plain data, so an engine can ship it anywhere."""

    method: str
    task: str
    ratio: float
    seed: int

    @property
    def key(self) -> str:
        return f"{self.method}/{self.task}-r{self.ratio:g}-s{self.seed}"

    def label(self) -> str:
        return f"{self.method} {self.task} r={self.ratio:g} s={self.seed}"


@dataclass(frozen=True)
class Grid:
    """A checked grid; build it with :func:`load_grid` (a file) or :meth:`Grid.from_dict`."""

    name: str
    root: Path  # trials run with it as their working folder
    out: Path  # run folders: <out>/<method>/<task>-r<ratio>-s<seed>
    preset: str
    tasks: tuple[str, ...]
    ratios: tuple[float, ...]
    seeds: tuple[int, ...]
    methods: tuple[Method, ...]
    args: tuple[str, ...] = ()  # fresh-run flags of every method (before the method's own)
    session_args: tuple[str, ...] = ()  # flags of every attempt, --resume included (session fields only)
    datasets: dict[str, str] = field(default_factory=dict)  # task -> --dataset
    env: dict[str, str] = field(default_factory=dict)  # extra environment variables of every trial
    retries: int = 1  # a failed cell is tried again this many times (resumed when it left a checkpoint)
    timeout_s: float | None = None  # one attempt is killed after this long
    records: Path | None = None  # finished cells' results, kept apart from the run folders (sweep/records.py)
    source: str = "GRID.yaml"
    folder: Path | None = None  # the grid file's folder: method scripts (and method_table) are relative to it
    method_table: Path | None = None  # the method table the grid's names come from (load_method_table)

    # ------------------------------------------------------------------ cells
    def cells(self) -> list[Cell]:
        """Seed-major (every method at seed 0 first), so a sweep cut short is still balanced."""
        return [Cell(m.name, t, r, s) for s in self.seeds for t in self.tasks for r in self.ratios
                for m in self.methods]

    def method(self, name: str) -> Method:
        return next(m for m in self.methods if m.name == name)

    def run_dir(self, cell: Cell) -> Path:
        return self.out / cell.method / f"{cell.task}-r{cell.ratio:g}-s{cell.seed}"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["root"], d["out"] = str(self.root), str(self.out)
        for key in ("records", "folder", "method_table"):
            d[key] = None if d[key] is None else str(d[key])
        return d

    # ------------------------------------------------------------------ parsing
    @classmethod
    def from_dict(cls, values: Any, *, source: str = "GRID.yaml", base: Path | None = None,
                  folder: Path | None = None) -> Grid:
        """Check ``values`` (a parsed GRID.yaml); relative ``root`` / ``out`` / ``records`` resolve
        against ``base`` (default: the current folder), method scripts and ``method_table`` against
        ``folder``, the grid file's folder (default: ``base``)."""
        if not isinstance(values, dict):
            raise UsageError(f"{source}: expected a mapping of field: value (tasks, ratios, seeds, methods, ...).")
        unknown = sorted(set(values) - set(GRID_FIELDS))
        if unknown:
            raise UsageError(f"{source}: unknown field {unknown[0]!r}; the fields are {', '.join(GRID_FIELDS)}.")
        base = Path(base or os.getcwd())
        folder = Path(folder or base).resolve()
        name = str(values.get("name") or Path(source).stem)
        root = (base / str(values.get("root") or ".")).resolve()
        if not root.is_dir():
            raise UsageError(f"{source}: root {root} is not a folder; set root: to the folder the runs should start in.")
        out = (base / str(values.get("out") or Path("runs") / "sweeps" / name)).resolve()
        records = values.get("records")
        if records is not None and (not isinstance(records, str) or not records):
            raise UsageError(f"{source}: records must be a folder path (e.g. records: benchmarks/results/cells/"
                             f"{name}) or omitted, got {records!r}.")
        records = None if records is None else (base / records).resolve()
        if records is not None and records == out:
            raise UsageError(f"{source}: records is the run folders' root ({out}); give it a folder of its own.")
        preset = values.get("preset", "smoke")
        if not isinstance(preset, str) or not preset:
            raise UsageError(f"{source}: preset must be a preset name (smoke, cpu or paper), got {preset!r}.")

        tasks = _list(values, "tasks", source)
        for t in tasks:
            try:
                get_task(str(t))
            except ValueError:
                raise UsageError(f"{source}: tasks: {t!r} is not a known task; use some of "
                                 f"{', '.join(known_tasks())}.") from None
        ratios = []
        for r in _list(values, "ratios", source):
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not (0.0 < float(r) <= 1.0):
                raise UsageError(f"{source}: ratios: {r!r} is not a fraction in (0, 1]; e.g. ratios: [0.01, 1].")
            ratios.append(float(r))
        seeds = []
        for s in _list(values, "seeds", source):
            if isinstance(s, bool) or not isinstance(s, int) or s < 0:
                raise UsageError(f"{source}: seeds: {s!r} is not a non-negative integer; e.g. seeds: [0, 1, 2].")
            seeds.append(s)
        for fname, items in (("tasks", tasks), ("ratios", ratios), ("seeds", seeds)):
            if len(set(items)) != len(items):
                raise UsageError(f"{source}: {fname} lists a value twice; list each once.")

        table_path, table = method_table(values.get("method_table"), source, folder)
        methods = methods_of(values.get("methods"), source, folder, table, table_path)
        args = flag_list(values.get("args"), "args", source)
        session_args = flag_list(values.get("session_args"), "session_args", source)
        _check_session_args(session_args, source)
        datasets = values.get("datasets") or {}
        if not isinstance(datasets, dict) or not all(isinstance(v, str) for v in datasets.values()):
            raise UsageError(f"{source}: datasets must map a task to a dataset name or path, "
                             "e.g. datasets: {hopper: hopper-medium}.")
        extra = sorted(set(datasets) - set(tasks))
        if extra:
            raise UsageError(f"{source}: datasets: {extra[0]!r} is not in tasks; drop it or add it to tasks.")
        env = values.get("env") or {}
        if not isinstance(env, dict):
            raise UsageError(f"{source}: env must map variable names to values, e.g. env: {{HF_HUB_OFFLINE: '1'}}.")
        retries = values.get("retries", 1)
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise UsageError(f"{source}: retries must be an integer >= 0 (0: never retry), got {retries!r}.")
        timeout = values.get("timeout_s")
        if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, (int, float))
                                    or not timeout > 0):
            raise UsageError(f"{source}: timeout_s must be seconds > 0 (or omitted), got {timeout!r}.")
        return cls(name=name, root=root, out=out, preset=preset, tasks=tuple(str(t) for t in tasks),
                   ratios=tuple(ratios), seeds=tuple(seeds), methods=methods, args=args, session_args=session_args,
                   datasets={str(k): v for k, v in datasets.items()}, env={str(k): str(v) for k, v in env.items()},
                   retries=retries, timeout_s=None if timeout is None else float(timeout), records=records,
                   source=source, folder=folder, method_table=table_path)


def load_grid(path: str | os.PathLike, **overrides: Any) -> Grid:
    """Read and check a GRID.yaml; ``overrides`` replace its fields (the command line's ``--out`` ...).
    Its ``out``, ``root`` and ``records`` resolve against the current folder; method scripts and
    ``method_table`` against the file's own folder."""
    path = Path(path)
    values = read_yaml(path, "a GRID.yaml")
    if isinstance(values, dict):
        values = {**values, **{k: v for k, v in overrides.items() if v is not None}}
    return Grid.from_dict(values, source=str(path), folder=path.resolve().parent)


def _list(values: dict, name: str, source: str) -> list:
    v = values.get(name)
    if v is None:
        raise UsageError(f"{source}: {name} is missing; give a list, e.g. {name}: {_EXAMPLE[name]}.")
    if not isinstance(v, (list, tuple)):
        v = [v]
    if not v:
        raise UsageError(f"{source}: {name} is empty; give at least one, e.g. {name}: {_EXAMPLE[name]}.")
    return list(v)


_EXAMPLE = {"tasks": "[hopper]", "ratios": "[1]", "seeds": "[0, 1, 2]", "methods": "[lamo, bc]"}


def _check_session_args(args: tuple[str, ...], source: str) -> None:
    """Only the options of one invocation may follow a run through --resume."""
    allowed = set(SESSION_FIELDS)
    for tok in args:
        if not tok.startswith("--"):
            continue
        name = tok[2:].split("=", 1)[0].replace("-", "_")
        if name.startswith("no_") and name[3:] in allowed:
            continue
        if name not in allowed:
            raise UsageError(f"{source}: session_args: {tok} is a run setting, not a session one; move it to args "
                             f"(session_args may hold only {', '.join(_flag(f) for f in SESSION_FIELDS)}).")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


