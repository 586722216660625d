"""The sweep's grid (``GRID.yaml``) as typed dataclasses, checked before any work starts.

A grid is every ``(task, ratio, seed, method)`` cell; each cell is one run of an example
script into ``<out>/<method>/<task>-r<ratio>-s<seed>``. ``docs/sweeps.md`` documents
every field; :data:`METHODS` holds the built-in methods a grid may name without a spec.
Every error is a :class:`UsageError` whose one line names the field and the fix.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._utils.errors import UsageError
from ..envs.tasks import get_task, known_tasks
from ..trainer.config import SESSION_FIELDS

__all__ = ["METHODS", "Cell", "Grid", "Method", "Resources", "load_grid"]

# Built-in methods: name -> (script under the grid's root, its flags). A grid names them
# (``methods: [lamo, bc]``) or gives its own spec (``methods: {name: {script: ..., args: ...}}``).
METHODS: dict[str, dict[str, Any]] = {
    "lamo": dict(script="examples/offline_lamo.py", args=[]),
    "dt-paper": dict(script="examples/offline_lamo.py", args=["--ablation", "dt-paper"]),
    "lamo-no-pretrain": dict(script="examples/offline_lamo.py", args=["--ablation", "no-pretrain"]),
    "wiki-rl": dict(script="examples/offline_lamo.py", args=["--ablation", "wiki-rl"]),
    "torchrl-dt": dict(script="examples/offline_dt.py", args=[]),
    "bc": dict(script="examples/offline_bc.py", args=[]),
    "iql": dict(script="examples/offline_iql.py", args=[]),
    "cql": dict(script="examples/offline_cql.py", args=[]),
    "td3bc": dict(script="examples/offline_td3bc.py", args=[]),
}

GRID_FIELDS = ("name", "root", "out", "preset", "tasks", "ratios", "seeds", "methods", "args", "session_args",
               "datasets", "env", "retries", "timeout_s", "records")
METHOD_FIELDS = ("script", "args", "preset", "resources")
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
    name: str
    script: str  # path relative to the grid's root (or absolute)
    args: tuple[str, ...] = ()  # flags of a fresh run (never on --resume: the run keeps its saved config)
    preset: str | None = None  # None: the grid's preset
    resources: Resources = field(default_factory=Resources)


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
    root: Path  # scripts are relative to it; trials run with it as their working folder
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
        d["records"] = None if self.records is None else str(self.records)
        return d

    # ------------------------------------------------------------------ parsing
    @classmethod
    def from_dict(cls, values: Any, *, source: str = "GRID.yaml", base: Path | None = None) -> Grid:
        """Check ``values`` (a parsed GRID.yaml); relative ``root`` / ``out`` resolve against ``base``
        (default: the current folder)."""
        if not isinstance(values, dict):
            raise UsageError(f"{source}: expected a mapping of field: value (tasks, ratios, seeds, methods, ...).")
        unknown = sorted(set(values) - set(GRID_FIELDS))
        if unknown:
            raise UsageError(f"{source}: unknown field {unknown[0]!r}; the fields are {', '.join(GRID_FIELDS)}.")
        base = Path(base or os.getcwd())
        name = str(values.get("name") or Path(source).stem)
        root = (base / str(values.get("root") or ".")).resolve()
        if not root.is_dir():
            raise UsageError(f"{source}: root {root} is not a folder; set root: to the repository holding the scripts.")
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

        methods = _methods(values.get("methods"), source, root)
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
                   source=source)


def load_grid(path: str | os.PathLike, **overrides: Any) -> Grid:
    """Read and check a GRID.yaml; ``overrides`` replace its fields (the command line's ``--out`` ...).
    Relative paths in the file resolve against the current folder."""
    import yaml

    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text())
    except OSError as err:
        raise UsageError(f"{path}: cannot read it ({err.strerror or err}); pass the path of a GRID.yaml.") from None
    except yaml.YAMLError as err:
        raise UsageError(f"{path}: not valid YAML ({str(err).splitlines()[0]}).") from None
    if isinstance(values, dict):
        values = {**values, **{k: v for k, v in overrides.items() if v is not None}}
    return Grid.from_dict(values, source=str(path))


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


def _methods(v: Any, source: str, root: Path) -> tuple[Method, ...]:
    if v is None or v == [] or v == {}:
        raise UsageError(f"{source}: methods is missing; name built-in ones ({', '.join(METHODS)}), e.g. "
                         "methods: [lamo, bc], or give specs: methods: {name: {script: ..., args: [...]}}.")
    if isinstance(v, str):
        v = [v]
    if isinstance(v, (list, tuple)):
        specs: dict[str, Any] = {}
        for name in v:
            if not isinstance(name, str):
                raise UsageError(f"{source}: methods: {name!r} is not a method name; use one of {', '.join(METHODS)}.")
            if name in specs:
                raise UsageError(f"{source}: methods: {name} is listed twice; list each once.")
            specs[name] = None
    elif isinstance(v, dict):
        specs = dict(v)
    else:
        raise UsageError(f"{source}: methods must be a list of names or a mapping name: spec.")
    out = []
    for name, spec in specs.items():
        name = str(name)
        where = f"methods.{name}"
        if spec is None:
            if name not in METHODS:
                raise UsageError(f"{source}: {where} is not a built-in method ({', '.join(METHODS)}); "
                                 f"give it a spec: {name}: {{script: examples/....py, args: [...]}}.")
            spec = {}
        if not isinstance(spec, dict):
            raise UsageError(f"{source}: {where} must be a mapping (script, args, preset, resources).")
        unknown = sorted(set(spec) - set(METHOD_FIELDS))
        if unknown:
            raise UsageError(f"{source}: {where}: unknown field {unknown[0]!r}; the fields are "
                             f"{', '.join(METHOD_FIELDS)}.")
        base = METHODS.get(name, {})
        script = spec.get("script", base.get("script"))
        if not isinstance(script, str) or not script:
            raise UsageError(f"{source}: {where}.script is missing; give the example script, e.g. "
                             "script: examples/offline_lamo.py.")
        if not (root / script).is_file():
            raise UsageError(f"{source}: {where}.script: {script} is not a file under {root}; run from the "
                             "repository root or set root: to it.")
        # A built-in's own flags stay (lamo-no-pretrain keeps its --ablation); a spec's come after them.
        args = tuple(base.get("args", ())) + (_args(spec["args"], f"{where}.args", source) if "args" in spec else ())
        preset = spec.get("preset")
        if preset is not None and (not isinstance(preset, str) or not preset):
            raise UsageError(f"{source}: {where}.preset must be a preset name, got {preset!r}.")
        out.append(Method(name=name, script=script, args=args, preset=preset,
                          resources=_resources(spec.get("resources"), f"{where}.resources", source)))
    return tuple(out)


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
