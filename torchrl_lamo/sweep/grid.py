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
import importlib.util
import math
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._utils.errors import UsageError
from ..envs.tasks import get_task, known_tasks
from ..trainer.config import SESSION_FIELDS

__all__ = ["Cell", "Grid", "Method", "Resources", "load_grid", "load_method_table"]

GRID_FIELDS = ("name", "root", "out", "preset", "tasks", "ratios", "seeds", "methods", "method_table", "args",
               "session_args", "datasets", "env", "retries", "timeout_s", "records")
METHOD_FIELDS = ("script", "module", "args", "preset", "resources")
RESOURCE_FIELDS = ("cpus", "gpus", "nproc")


@dataclass(frozen=True)
class Resources:
    """What one trial of a method holds: CPUs, GPUs (a fraction for the small models) and,
    for ``nproc > 1``, a ``torchrun --standalone --nproc_per_node nproc`` trial on one node."""

    cpus: float = 1.0
    gpus: float = 0.0
    nproc: int = 1


@dataclass(frozen=True)
class Method:
    """What a method runs: ``script`` (an absolute path) or ``module`` (``python -m``), and its flags."""

    name: str
    script: str | None = None  # absolute path of the script, resolved from the file that named it
    args: tuple[str, ...] = ()  # flags of a fresh run (never on --resume: the run keeps its saved config)
    preset: str | None = None  # None: the grid's preset
    resources: Resources = field(default_factory=Resources)
    module: str | None = None  # an importable module run as ``python -m module`` (instead of a script)
    entry: tuple[str, ...] = ()  # how records name the target: the script relative to the grid's folder, or -m NAME

    @property
    def target(self) -> tuple[str, ...]:
        """The argv tokens after the interpreter (or torchrun's options) that start this method."""
        return ("-m", self.module) if self.module else (str(self.script),)

    @property
    def shown(self) -> str:
        return " ".join(self.entry or self.target)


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

        table_path = values.get("method_table")
        if table_path is not None and (not isinstance(table_path, str) or not table_path):
            raise UsageError(f"{source}: method_table must be the path of a methods YAML (relative to the grid's "
                             f"folder {folder}), e.g. method_table: methods.yaml, got {table_path!r}.")
        table_path = None if table_path is None else (folder / table_path).resolve()
        table = {} if table_path is None else load_method_table(table_path, grid=source)
        methods = _methods(values.get("methods"), source, folder, table, table_path)
        args = _args(values.get("args"), "args", source)
        session_args = _args(values.get("session_args"), "session_args", source)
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
    values = _read_yaml(path, "a GRID.yaml")
    if isinstance(values, dict):
        values = {**values, **{k: v for k, v in overrides.items() if v is not None}}
    return Grid.from_dict(values, source=str(path), folder=path.resolve().parent)


def load_method_table(path: str | os.PathLike, *, grid: str | None = None) -> dict[str, dict[str, Any]]:
    """A method table (``name: {script | module, args, preset, resources}``): the methods a grid
    may name without a spec. Each ``script`` is resolved against the table's own folder here;
    the result maps a name to its spec, ready for a grid's ``methods``. ``grid`` names the grid
    that reads it, for the messages."""
    path = Path(path).resolve()
    if grid is not None and not path.is_file():
        raise UsageError(f"{grid}: method_table: {path} is not a file; give the path of the methods YAML "
                         "relative to the grid's folder (benchmarks/grids/methods.yaml in a checkout).")
    values = _read_yaml(path, "a methods YAML")
    if not isinstance(values, dict) or not all(isinstance(v, dict) for v in values.values()):
        raise UsageError(f"{path}: a method table maps each name to a spec, e.g. "
                         "lamo: {script: ../train_lamo.py, args: [--lr, '1e-4']}.")
    out = {}
    for name, spec in values.items():
        spec = dict(spec)
        if isinstance(spec.get("script"), str) and spec["script"]:
            spec["script"] = str((path.parent / spec["script"]).resolve())
        out[str(name)] = spec
    return out


def _read_yaml(path: Path, what: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text())
    except OSError as err:
        raise UsageError(f"{path}: cannot read it ({err.strerror or err}); pass the path of {what}.") from None
    except yaml.YAMLError as err:
        raise UsageError(f"{path}: not valid YAML ({str(err).splitlines()[0]}).") from None


# ---------------------------------------------------------------------- helpers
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


def _args(v: Any, name: str, source: str) -> tuple[str, ...]:
    if v is None:
        return ()
    if isinstance(v, str):
        return tuple(shlex.split(v))
    if isinstance(v, (list, tuple)) and all(isinstance(a, (str, int, float)) and not isinstance(a, bool) for a in v):
        return tuple(str(a) for a in v)
    raise UsageError(f"{name} in {source} must be a list of flags or one string, e.g. {name}: [--threads, '1'].")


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


def _methods(v: Any, source: str, folder: Path, table: dict[str, dict[str, Any]],
             table_path: Path | None) -> tuple[Method, ...]:
    if v is None or v == [] or v == {}:
        raise UsageError(f"{source}: methods is missing; name some of the method table's ({', '.join(table) or 'none'}"
                         "), e.g. methods: [lamo, bc], or give specs: methods: {name: {script: ..., args: [...]}}.")
    if isinstance(v, str):
        v = [v]
    if isinstance(v, (list, tuple)):
        specs: dict[str, Any] = {}
        for name in v:
            if not isinstance(name, str):
                raise UsageError(f"{source}: methods: {name!r} is not a method name; use one of "
                                 f"{', '.join(table) or 'the method table (method_table:)'}.")
            if name in specs:
                raise UsageError(f"{source}: methods: {name} is listed twice; list each once.")
            specs[name] = None
    elif isinstance(v, dict):
        specs = dict(v)
    else:
        raise UsageError(f"{source}: methods must be a list of names or a mapping name: spec.")
    return tuple(_method(str(name), spec, source, folder, table, table_path) for name, spec in specs.items())


def _method(name: str, spec: Any, source: str, folder: Path, table: dict[str, dict[str, Any]],
            table_path: Path | None) -> Method:
    where = f"methods.{name}"
    if spec is None:
        if name not in table:
            known = (f"not in the method table {table_path} ({', '.join(table)})" if table_path is not None
                     else "not defined: the grid has no method_table")
            raise UsageError(f"{source}: {where} is {known}; give it a spec: {name}: {{script: PATH relative to "
                             f"{folder}, args: [...]}}, or set method_table: to a table that has it.")
        spec = {}
    if not isinstance(spec, dict):
        raise UsageError(f"{source}: {where} must be a mapping (script or module, args, preset, resources).")
    unknown = sorted(set(spec) - set(METHOD_FIELDS))
    if unknown:
        raise UsageError(f"{source}: {where}: unknown field {unknown[0]!r}; the fields are "
                         f"{', '.join(METHOD_FIELDS)}.")
    if "script" in spec and "module" in spec:
        raise UsageError(f"{source}: {where} gives both script and module; keep one.")
    # A spec's own script/module (relative to the grid's folder) replaces the table's; the table's
    # flags stay (dt-paper keeps its --ablation) and a spec's come after them.
    base = {} if ("script" in spec or "module" in spec) else {k: table.get(name, {}).get(k)
                                                               for k in ("script", "module")}
    base_args = table.get(name, {}).get("args")
    origin = table_path if base.get("script") or base.get("module") else source
    script, module = spec.get("script", base.get("script")), spec.get("module", base.get("module"))
    if module is not None:
        if not isinstance(module, str) or not module or script is not None:
            raise UsageError(f"{origin}: {where}.module must be an importable module name, e.g. module: mypkg.train.")
        try:
            found = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            found = None
        if found is None:
            raise UsageError(f"{origin}: {where}.module: {module} is not importable here; install the package "
                             "that holds it, or give script: PATH instead.")
        entry: tuple[str, ...] = ("-m", module)
    else:
        if not isinstance(script, str) or not script:
            raise UsageError(f"{source}: {where}.script is missing; give the script's path relative to the grid's "
                             f"folder {folder} (e.g. script: train.py) or module: NAME.")
        path = (folder / script).resolve()  # a table's scripts arrive absolute
        if not path.is_file():
            raise UsageError(f"{origin}: {where}.script: {script} is not a file (scripts are relative to the folder "
                             f"of the file that names them, {folder if origin == source else table_path.parent}); "
                             "fix the path, or give module: NAME for an installed one.")
        script = str(path)
        entry = (Path(os.path.relpath(path, folder)).as_posix(),)
    args = _args(base_args, f"{where}.args", str(origin)) + (
        _args(spec["args"], f"{where}.args", source) if "args" in spec else ())
    preset = spec.get("preset", table.get(name, {}).get("preset"))
    if preset is not None and (not isinstance(preset, str) or not preset):
        raise UsageError(f"{source}: {where}.preset must be a preset name, got {preset!r}.")
    resources = spec.get("resources", table.get(name, {}).get("resources"))
    return Method(name=name, script=None if module is not None else script, module=module, args=args, preset=preset,
                  resources=_resources(resources, f"{where}.resources", source), entry=entry)


def _resources(v: Any, where: str, source: str) -> Resources:
    if v is None:
        return Resources()
    if not isinstance(v, dict):
        raise UsageError(f"{source}: {where} must be a mapping, e.g. resources: {{cpus: 2, gpus: 0.25}}.")
    unknown = sorted(set(v) - set(RESOURCE_FIELDS))
    if unknown:
        raise UsageError(f"{source}: {where}: unknown field {unknown[0]!r}; the fields are "
                         f"{', '.join(RESOURCE_FIELDS)}.")
    nproc = v.get("nproc", 1)
    if isinstance(nproc, bool) or not isinstance(nproc, int) or nproc < 1:
        raise UsageError(f"{source}: {where}.nproc must be an integer >= 1 (processes of a torchrun trial), "
                         f"got {nproc!r}.")
    cpus = v.get("cpus", float(nproc))
    if isinstance(cpus, bool) or not isinstance(cpus, (int, float)) or not (math.isfinite(cpus) and cpus > 0):
        raise UsageError(f"{source}: {where}.cpus must be a number > 0, got {cpus!r}.")
    gpus = v.get("gpus", 0)
    if isinstance(gpus, bool) or not isinstance(gpus, (int, float)) or not (math.isfinite(gpus) and gpus >= 0):
        raise UsageError(f"{source}: {where}.gpus must be a number >= 0 (a fraction such as 0.25 shares a GPU), "
                         f"got {gpus!r}.")
    if gpus > 1 and gpus != int(gpus):
        raise UsageError(f"{source}: {where}.gpus: {gpus} is more than one GPU but not a whole number; use 2, 3, ... "
                         "or a fraction below 1.")
    if nproc > 1 and gpus not in (0, nproc):
        raise UsageError(f"{source}: {where}.gpus: a torchrun trial with nproc {nproc} takes one GPU per process; "
                         f"set gpus: {nproc} (or 0 for CPU processes).")
    if nproc > 1 and cpus < nproc:
        raise UsageError(f"{source}: {where}.cpus: a torchrun trial with nproc {nproc} needs at least {nproc} CPUs; "
                         f"set cpus: {nproc} or more.")
    return Resources(cpus=float(cpus), gpus=float(gpus), nproc=nproc)
