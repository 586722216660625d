"""What a grid's method runs: a script (a path relative to the file that names it) or an
installed module (``python -m``), with its flags, preset and resources; and the method table,
a YAML of named methods that grids read with ``method_table:`` (``benchmarks/grids/methods.yaml``
in a checkout). The library itself names no script: a grid, or its table, does.
"""

from __future__ import annotations

import importlib.util
import math
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._utils.errors import UsageError

__all__ = ["METHOD_FIELDS", "RESOURCE_FIELDS", "Method", "Resources", "flag_list", "load_method_table",
           "method_table", "methods_of", "read_yaml"]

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


def _known_fields(mapping: dict, fields, source: str, where: str) -> None:
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise UsageError(f"{source}: {where}: unknown field {unknown[0]!r}; the fields are {', '.join(fields)}.")


def method_table(v: Any, source: str, folder: Path) -> tuple[Path | None, dict[str, dict[str, Any]]]:
    """A grid's ``method_table:`` (a path relative to the grid's folder) and the table it names."""
    if v is None:
        return None, {}
    if not isinstance(v, str) or not v:
        raise UsageError(f"{source}: method_table must be the path of a methods YAML (relative to the grid's "
                         f"folder {folder}), e.g. method_table: methods.yaml, got {v!r}.")
    path = (folder / v).resolve()
    return path, load_method_table(path, grid=source)


def load_method_table(path: str | os.PathLike, *, grid: str | None = None) -> dict[str, dict[str, Any]]:
    """A method table (``name: {script | module, args, preset, resources}``): the methods a grid
    may name without a spec. Each ``script`` is resolved against the table's own folder here;
    the result maps a name to its spec, ready for a grid's ``methods``. ``grid`` names the grid
    that reads it, for the messages."""
    path = Path(path).resolve()
    if grid is not None and not path.is_file():
        raise UsageError(f"{grid}: method_table: {path} is not a file; give the path of the methods YAML "
                         "relative to the grid's folder (benchmarks/grids/methods.yaml in a checkout).")
    values = read_yaml(path, "a methods YAML")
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


def read_yaml(path: Path, what: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text())
    except OSError as err:
        raise UsageError(f"{path}: cannot read it ({err.strerror or err}); pass the path of {what}.") from None
    except yaml.YAMLError as err:
        raise UsageError(f"{path}: not valid YAML ({str(err).splitlines()[0]}).") from None


# ---------------------------------------------------------------------- helpers
def flag_list(v: Any, name: str, source: str) -> tuple[str, ...]:
    if v is None:
        return ()
    if isinstance(v, str):
        return tuple(shlex.split(v))
    if isinstance(v, (list, tuple)) and all(isinstance(a, (str, int, float)) and not isinstance(a, bool) for a in v):
        return tuple(str(a) for a in v)
    raise UsageError(f"{name} in {source} must be a list of flags or one string, e.g. {name}: [--threads, '1'].")



def methods_of(v: Any, source: str, folder: Path, table: dict[str, dict[str, Any]],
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
    _known_fields(spec, METHOD_FIELDS, source, where)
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
    args = flag_list(base_args, f"{where}.args", str(origin)) + (
        flag_list(spec["args"], f"{where}.args", source) if "args" in spec else ())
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
    _known_fields(v, RESOURCE_FIELDS, source, where)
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
