"""Dataset name resolution.

A dataset name such as ``"hopper-medium"`` resolves, in order, to

1. a local Minari dataset: the official ``mujoco/hopper/medium-v0`` if it was
   downloaded, else the one generated here, ``torchrl_lamo/hopper/medium-v0``;
2. the Minari remote dataset ``mujoco/hopper/medium-v0`` (downloaded) when the
   network allows it (``allow_download=True``);
3. otherwise a :class:`DatasetNotFoundError` that lists every place searched and gives
   the exact ``python -m torchrl_lamo.datasets generate ...`` command.

A Minari dataset id (``"mujoco/hopper/medium-v0"``) or the path of a Minari
dataset directory (the folder holding ``data/``) is accepted as well.
Local datasets live under ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``).

Generated datasets are named by :func:`generated_dataset_id`: the canonical
``torchrl_lamo/<task>/medium-v0`` only for the D4RL size (1,000,000 transitions) and data
seed 0, a sized id (``torchrl_lamo/<task>/medium-50k-seed0-v0``) for anything else, so a
small or differently seeded dataset never takes the name later runs expect. The name
``"hopper-medium"`` resolves to the official or the canonical generated dataset only, never
to a sized one (pass the sized id to use it). Resolution only finds data: it
never generates. The trainers' entry point that may generate missing data is
:func:`torchrl_lamo.data_making.ensure_dataset`, in the making part above this one.

Franka Kitchen (docs/kitchen.md) resolves per dataset name in the same order: ``"kitchen-partial"``
(also ``"kitchen-partial-medium"``) -> the local ``D4RL/kitchen/partial-v2``, then the local scripted
data ``torchrl_lamo/kitchen/scripted-partial-v0`` (the canonical one: the port's 136,950 transitions,
seed 0; sized ids such as ``torchrl_lamo/kitchen/scripted-partial-2k-seed0-v0`` otherwise), then
the Minari remote ``D4RL/kitchen/partial-v2``; the same for ``kitchen-complete`` and ``kitchen-mixed``.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from ..envs.tasks import Task, get_task, known_datasets
from .errors import DatasetNotFoundError, UnknownDatasetError

__all__ = [
    "CANONICAL_TRANSITIONS",
    "DatasetNotFoundError",
    "UnknownDatasetError",
    "ResolvedDataset",
    "resolve_dataset",
    "is_minari_dir",
    "minari_root",
    "generated_dataset_id",
    "has_generator",
    "parse_generated_dataset_id",
    "remote_dataset_id",
]

CANONICAL_TRANSITIONS = 1_000_000
"""Size of the canonical generated dataset (D4RL's medium datasets hold 1M transitions)."""


@dataclass(frozen=True)
class ResolvedDataset:
    """Where a dataset was found: its ``path`` (Minari dataset dir), ``dataset_id``,
    ``task`` (or ``None`` for an unknown task) and ``source``
    (``"local"``, ``"generated"``, ``"remote"`` or ``"path"``)."""

    path: Path
    dataset_id: str
    task: Task | None
    source: str


def minari_root() -> Path:
    """Root folder of local Minari datasets (respects ``MINARI_DATASETS_PATH``)."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def _task(task: Task | str) -> Task:
    return get_task(task) if isinstance(task, str) else task


def has_generator(task: Task | str) -> bool:
    """Whether this package can generate the task's data (every task here; a Kitchen row without a
    ``generated_id_root`` would not)."""
    task = _task(task)
    return not task.is_kitchen or task.generated_id_root is not None


def _id_root(task: Task) -> str:
    return task.generated_id_root or f"torchrl_lamo/{task.name}/medium"


def generated_dataset_id(task: Task | str, transitions: int | None = None, seed: int = 0) -> str:
    """The Minari id a generated dataset of ``transitions`` transitions and data ``seed`` gets.

    ``torchrl_lamo/<task>/medium-v0`` for the canonical (the task's ``canonical_transitions``, 1M for
    MuJoCo, and seed 0) dataset; ``torchrl_lamo/<task>/medium-<N//1000>k-seed<S>-v0`` when ``N`` is
    a multiple of 1000, else ``torchrl_lamo/<task>/medium-<N>-seed<S>-v0``. Kitchen-partial's root is
    ``torchrl_lamo/kitchen/scripted-partial``."""
    task = _task(task)
    if not has_generator(task):
        raise ValueError(f"{task.name} has no local generator; use Minari's {task.minari_remote_id}")
    n = task.canonical_transitions if transitions is None else int(transitions)
    s = int(seed)
    if n < 1 or s < 0:
        raise ValueError(f"transitions must be >= 1 and seed >= 0, got {transitions}, {seed}")
    if n == task.canonical_transitions and s == 0:
        return f"{_id_root(task)}-v0"
    size = f"{n // 1000}k" if n % 1000 == 0 else str(n)
    return f"{_id_root(task)}-{size}-seed{s}-v0"


_SIZED = re.compile(r"^torchrl_lamo/(?P<task>[a-z0-9_]+)/medium(?:-(?P<n>\d+)(?P<k>k?)-seed(?P<seed>\d+))?-v0$")
_SIZE = r"(?:-(?P<n>\d+)(?P<k>k?)-seed(?P<seed>\d+))?-v0$"


def _own_root_task(dataset_id: str) -> tuple[Task, re.Match] | None:
    """A generated id under a task's own root (Kitchen: ``torchrl_lamo/kitchen/scripted-partial...``)."""
    from ..envs.tasks import TASKS

    for task in TASKS.values():
        if task.generated_id_root is not None:
            m = re.match("^" + re.escape(task.generated_id_root) + _SIZE, str(dataset_id))
            if m:
                return task, m
    return None


def parse_generated_dataset_id(dataset_id: str) -> tuple[Task, int, int] | None:
    """``(task, transitions, seed)`` of an id made by :func:`generated_dataset_id`, else ``None``."""
    own = _own_root_task(dataset_id)
    if own is not None:
        task, m = own
    else:
        m = _SIZED.match(str(dataset_id))
        if not m:
            return None
        try:
            task = get_task(m["task"])
        except ValueError:
            return None
    if m["n"] is None:
        return task, task.canonical_transitions, 0
    n = int(m["n"]) * (1000 if m["k"] else 1)
    return task, n, int(m["seed"])


def _task_of_own_id(dataset_id: str) -> Task | None:
    """The Kitchen task of its D4RL port id or of its generated id (the env id, shared by the three
    Kitchen tasks, cannot tell them apart)."""
    from ..envs.tasks import TASKS

    for task in TASKS.values():
        if task.remote_id is not None and str(dataset_id) == task.remote_id:
            return task
    own = _own_root_task(dataset_id)
    return own[0] if own is not None else None


def _task_of_minari_id(dataset_id: str) -> Task | None:
    """The task of a Minari id such as ``atari/breakout/expert-v0`` or ``mujoco/hopper/medium-v0``."""
    own = _task_of_own_id(dataset_id)
    if own is not None:
        return own
    parts = str(dataset_id).split("/")
    try:
        return get_task(parts[1]) if len(parts) >= 3 else None
    except ValueError:
        return None


def remote_dataset_id(task: Task | str) -> str | None:
    return _task(task).minari_remote_id


def is_minari_dir(path: Path) -> bool:
    return (path / "data" / "metadata.json").exists() or (path / "data" / "main_data.hdf5").exists()


def _task_from_metadata(path: Path) -> Task | None:
    import json

    try:
        meta = json.loads((path / "data" / "metadata.json").read_text())
    except Exception:
        return None
    if not isinstance(meta, dict):
        return None
    env_id = None
    spec = meta.get("env_spec")
    if isinstance(spec, str):
        try:
            env_id = json.loads(spec).get("id")
        except Exception:
            env_id = None
    did = meta.get("dataset_id", "")
    did = did if isinstance(did, str) else ""
    own = _task_of_own_id(did)
    if own is not None:
        return own
    for cand in (env_id, did.split("/")[1] if did.count("/") >= 2 else None):
        if cand and isinstance(cand, str):
            try:
                return get_task(cand)  # a task name or a gymnasium id, namespaced ids included
            except ValueError:
                continue
    return None


def _generate_hint(task: Task | None) -> str:
    name = task.dataset_names[0] if task is not None else "hopper-medium"
    if task is not None and task.is_kitchen:
        if not has_generator(task):
            return (f"download {task.minari_remote_id} where the Minari remote is reachable (`minari download "
                    f"{task.minari_remote_id}`; {task.name} has no local generator)")
        return (f"generate it with `python -m torchrl_lamo.datasets generate {name}` ({task.canonical_transitions:,} "
                "transitions from the scripted controller, docs/kitchen.md; add --transitions N for a smaller, "
                "separately named one), or download "
                f"{task.minari_remote_id} where the Minari remote is reachable")
    if task is not None and task.is_atari:
        return (f"generate it with `python -m torchrl_lamo.datasets generate {name}` (1M transitions from the "
                "committed RAM controller; add --transitions N for a smaller, separately named one), or pass "
                f"Minari's expert dataset --dataset {task.minari_atari_id} where the Minari remote is reachable")
    return (f"generate it with `python -m torchrl_lamo.datasets generate {name}` (1M transitions from the "
            "committed SAC behaviour policy; add --transitions N for a smaller, separately named one)")


def _not_found(name: str, searched: list[str], task: Task | None, extra: str = "") -> DatasetNotFoundError:
    return DatasetNotFoundError(
        f"dataset {name!r} was not found; searched: {'; '.join(searched)}.{(' ' + extra) if extra else ''} "
        f"To fix: check the name, set MINARI_DATASETS_PATH to the folder holding it, or {_generate_hint(task)}",
        searched,
    )


def resolve_dataset(name: str | os.PathLike | ResolvedDataset, allow_download: bool = True) -> ResolvedDataset:
    """Resolve a dataset name, Minari id or path (see the module docstring); a
    :class:`ResolvedDataset` is returned as it is (so every buffer accepts one).

    Raises:
        DatasetNotFoundError: nothing matched; the message lists every path and id tried.
        UnknownDatasetError: (also a ``ValueError``) a name that is not a known dataset, a
            Minari id or an existing path.
    """
    if isinstance(name, ResolvedDataset):
        return name
    p = Path(name)
    if p.exists():
        if not is_minari_dir(p):
            raise DatasetNotFoundError(
                f"{p} exists but is not a Minari dataset directory (expected {p}/data/metadata.json "
                "and data/main_data.hdf5); pass the folder that holds data/",
                [str(p / "data" / "metadata.json"), str(p / "data" / "main_data.hdf5")],
            )
        import json

        try:
            did = json.loads((p / "data" / "metadata.json").read_text()).get("dataset_id", p.name)
        except Exception:
            did = p.name
        return ResolvedDataset(p, str(did), _task_from_metadata(p), "path")
    name = str(name)
    root = minari_root()
    if "/" in name or os.sep in name:  # a Minari dataset id, or the path of a missing folder
        searched = [f"path {p.resolve()} (does not exist)"]
        parsed = parse_generated_dataset_id(name)
        if not p.is_absolute() and not name.startswith("."):
            local = root / name
            if is_minari_dir(local):
                return ResolvedDataset(local, name, _task_from_metadata(local), "local")
            searched.append(f"Minari id {name} under {root}")
            if allow_download and parsed is None:
                if _try_download(name):
                    return ResolvedDataset(root / name, name, _task_from_metadata(root / name), "remote")
                searched.append(f"Minari remote {name} (not reachable or no such dataset)")
        raise _not_found(name, searched, parsed[0] if parsed else _task_of_minari_id(name))
    try:
        task = get_task(name)
    except ValueError:
        raise UnknownDatasetError(
            f"unknown dataset {name!r}; known datasets: {', '.join(known_datasets())} "
            "(or pass a Minari dataset id such as 'mujoco/hopper/medium-v0', or a dataset directory); "
            f"searched: known dataset names, path {p.resolve()} (does not exist)",
            ["known dataset names", str(p.resolve())],
        ) from None
    searched = []
    remote = remote_dataset_id(task)  # None for a task outside D4RL (Reacher2d): no remote dataset
    generated = generated_dataset_id(task) if has_generator(task) else None  # a task without a generator: none
    for did, source in ((remote, "local"), (generated, "generated")):
        if did is None:
            continue
        if is_minari_dir(root / did):
            return ResolvedDataset(root / did, did, task, source)
        searched.append(str(root / did))
    if remote is None and task.is_atari:
        searched.append(f"Minari remote (no medium dataset: Minari's {task.name} data, {task.minari_atari_id}, "
                        "are expert-level; the d4rl-atari medium data are not on Minari)")
    elif remote is None:
        searched.append(f"Minari remote (none: {task.name} is not a D4RL task, its data are generated here)")
    elif allow_download:
        if _try_download(remote_dataset_id(task)):
            did = remote_dataset_id(task)
            return ResolvedDataset(root / did, did, task, "remote")
        searched.append(f"Minari remote {remote_dataset_id(task)} (not reachable)")
    else:
        searched.append("Minari remote (not tried: downloads disabled)")
    raise _not_found(name, searched, task)


def _try_download(dataset_id: str) -> bool:
    """Download a remote Minari dataset; False when the remote is unreachable."""
    import socket

    try:  # fail fast when there is no network at all
        socket.create_connection(("storage.googleapis.com", 443), timeout=3).close()
    except OSError:
        return False
    try:
        import minari

        minari.download_dataset(dataset_id)
        return True
    except Exception:
        return False
