"""Dataset name resolution.

A dataset name such as ``"hopper-medium"`` resolves, in order, to

1. a local Minari dataset: the official ``mujoco/hopper/medium-v0`` if it was
   downloaded, else the one generated here, ``torchrl_lamo/hopper/medium-v0``;
2. the Minari remote dataset ``mujoco/hopper/medium-v0`` (downloaded) when the
   network allows it (``allow_download=True``);
3. otherwise a :class:`DatasetNotFoundError` that gives the exact
   ``python -m torchrl_lamo.datasets generate ...`` command.

A Minari dataset id (``"mujoco/hopper/medium-v0"``) or the path of a Minari
dataset directory (the folder holding ``data/``) is accepted as well.
Local datasets live under ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..tasks import Task, get_task, known_datasets

__all__ = [
    "DatasetNotFoundError",
    "ResolvedDataset",
    "resolve_dataset",
    "minari_root",
    "generated_dataset_id",
    "remote_dataset_id",
]


class DatasetNotFoundError(FileNotFoundError):
    """Raised when a dataset name cannot be resolved locally or remotely."""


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


def generated_dataset_id(task: Task | str) -> str:
    task = get_task(task) if isinstance(task, str) else task
    return f"torchrl_lamo/{task.name}/medium-v0"


def remote_dataset_id(task: Task | str) -> str:
    task = get_task(task) if isinstance(task, str) else task
    return task.minari_remote_id


def _is_minari_dir(path: Path) -> bool:
    return (path / "data" / "metadata.json").exists() or (path / "data" / "main_data.hdf5").exists()


def _task_from_metadata(path: Path) -> Task | None:
    import json

    try:
        meta = json.loads((path / "data" / "metadata.json").read_text())
    except Exception:
        return None
    env_id = None
    spec = meta.get("env_spec")
    if isinstance(spec, str):
        try:
            env_id = json.loads(spec).get("id")
        except Exception:
            env_id = None
    for cand in (env_id, meta.get("dataset_id", "").split("/")[1] if meta.get("dataset_id", "").count("/") >= 2 else None):
        if cand:
            try:
                return get_task(cand.split("-v")[0] if cand.lower().endswith("-v5") else cand)
            except ValueError:
                continue
    return None


def resolve_dataset(name: str | os.PathLike, allow_download: bool = True) -> ResolvedDataset:
    """Resolve a dataset name, Minari id or path (see the module docstring)."""
    p = Path(name)
    if p.exists():
        if not _is_minari_dir(p):
            raise DatasetNotFoundError(
                f"{p} exists but is not a Minari dataset directory (expected {p}/data/metadata.json "
                "and data/main_data.hdf5)"
            )
        import json

        try:
            did = json.loads((p / "data" / "metadata.json").read_text()).get("dataset_id", p.name)
        except Exception:
            did = p.name
        return ResolvedDataset(p, did, _task_from_metadata(p), "path")
    name = str(name)
    root = minari_root()
    if "/" in name:  # a Minari dataset id
        local = root / name
        if _is_minari_dir(local):
            return ResolvedDataset(local, name, _task_from_metadata(local), "local")
        if allow_download and _try_download(name):
            return ResolvedDataset(root / name, name, _task_from_metadata(root / name), "remote")
        raise DatasetNotFoundError(f"Minari dataset {name!r} is not under {root} and could not be downloaded")
    try:
        task = get_task(name)
    except ValueError:
        raise ValueError(
            f"unknown dataset {name!r}; known datasets: {', '.join(known_datasets())} "
            "(or pass a Minari dataset id such as 'mujoco/hopper/medium-v0', or a dataset directory)"
        ) from None
    for did, source in ((remote_dataset_id(task), "local"), (generated_dataset_id(task), "generated")):
        if _is_minari_dir(root / did):
            return ResolvedDataset(root / did, did, task, source)
    if allow_download and _try_download(remote_dataset_id(task)):
        did = remote_dataset_id(task)
        return ResolvedDataset(root / did, did, task, "remote")
    raise DatasetNotFoundError(
        f"dataset {name!r} was not found under {root} (looked for {remote_dataset_id(task)} and "
        f"{generated_dataset_id(task)}) and the Minari remote is not reachable. Generate it here with:\n"
        f"    python -m torchrl_lamo.datasets generate {task.name}-medium\n"
        "(1M transitions from the committed SAC behaviour policy; add --transitions N for fewer)"
    )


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
