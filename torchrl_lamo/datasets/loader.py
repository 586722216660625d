"""A verified Minari -> TensorDict loader.

TorchRL 0.15's ``MinariExperienceReplay`` returns all-zero tensors when it reads a
local dataset, so this module reads the episodes through Minari itself
(``MinariDataset.iterate_episodes``) and lays them out as one flat, float32,
memory-mapped :class:`~tensordict.TensorDict` of transitions in TorchRL's
layout (``batch_size=[N]``)::

    observation            float32 [N, obs_dim]   s_t
    action                 float32 [N, act_dim]   a_t
    episode                int64   [N]            Minari episode id
    step                   int64   [N]            t, index inside the episode
    done/terminated/truncated  bool [N, 1]        all False (state at s_t)
    next/observation       float32 [N, obs_dim]   s_{t+1} (the final observation at an episode end,
                                                  time-limit ends included)
    next/reward            float32 [N, 1]         r_t
    next/terminated        bool    [N, 1]         Minari ``terminations[t]``
    next/truncated         bool    [N, 1]         Minari ``truncations[t]``
    next/done              bool    [N, 1]         terminated | truncated

Every step of every episode is kept (no step is dropped at a time-limit end and
no episode is shifted). The result is cached once, memory-mapped, under
``$TORCHRL_LAMO_CACHE`` (default ``~/.cache/torchrl_lamo``), keyed by the HDF5
file's size and modification time, and written atomically (temporary folder,
then rename).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from .resolve import ResolvedDataset, resolve_dataset

__all__ = ["load_minari_tensordict", "open_minari", "cache_root", "DatasetCorruptError"]

_LOADER_VERSION = 1


class DatasetCorruptError(RuntimeError):
    """Raised when a Minari dataset's files cannot be read."""


def cache_root() -> Path:
    root = os.environ.get("TORCHRL_LAMO_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "torchrl_lamo"


def open_minari(resolved: ResolvedDataset):
    """Open a resolved dataset with Minari; a clear error if its files are unreadable."""
    import minari

    data = resolved.path / "data"
    if not (data / "metadata.json").exists() or not any(data.glob("main_data.*")):
        raise DatasetCorruptError(
            f"Minari dataset at {resolved.path} is incomplete (missing data/metadata.json or "
            "data/main_data.*); nothing was changed. Remove it yourself and regenerate it with "
            f"`python -m torchrl_lamo.datasets generate {resolved.task.name + '-medium' if resolved.task else '<name>'}`"
        )
    try:
        return minari.MinariDataset(str(data))
    except Exception as err:
        raise DatasetCorruptError(
            f"could not open the Minari dataset at {resolved.path}: {type(err).__name__}: {err}. "
            "The files were left untouched; remove the folder and regenerate it."
        ) from err


def _fingerprint(resolved: ResolvedDataset) -> str:
    h = hashlib.sha1()
    for f in sorted((resolved.path / "data").iterdir()):
        if f.is_file():
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    h.update(f"v{_LOADER_VERSION}".encode())
    return h.hexdigest()[:16]


def _flatten(x) -> np.ndarray:
    if isinstance(x, dict):
        raise NotImplementedError("dict observation spaces are not supported by this loader")
    arr = np.asarray(x)
    return arr.reshape(arr.shape[0], -1)


def _build(ds) -> TensorDict:
    obs, nobs, act, rew, term, trunc, epi, step = [], [], [], [], [], [], [], []
    try:
        for ep in ds.iterate_episodes():
            o = _flatten(ep.observations)
            T = len(ep.rewards)
            if o.shape[0] != T + 1:
                raise DatasetCorruptError(
                    f"episode {ep.id} has {o.shape[0]} observations for {T} steps (expected {T + 1})"
                )
            obs.append(o[:-1])
            nobs.append(o[1:])
            act.append(_flatten(ep.actions))
            rew.append(np.asarray(ep.rewards, dtype=np.float64))
            term.append(np.asarray(ep.terminations, dtype=bool))
            trunc.append(np.asarray(ep.truncations, dtype=bool))
            epi.append(np.full(T, ep.id, dtype=np.int64))
            step.append(np.arange(T, dtype=np.int64))
    except DatasetCorruptError:
        raise
    except Exception as err:
        raise DatasetCorruptError(f"could not read the episodes: {type(err).__name__}: {err}") from err
    if not obs:
        raise DatasetCorruptError("the dataset holds no episodes")
    f32 = lambda xs: torch.from_numpy(np.concatenate(xs).astype(np.float32))  # noqa: E731
    b = lambda xs: torch.from_numpy(np.concatenate(xs)).unsqueeze(-1)  # noqa: E731
    n = sum(len(x) for x in rew)
    terminated, truncated = b(term), b(trunc)
    false = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": f32(obs),
            "action": f32(act),
            "episode": torch.from_numpy(np.concatenate(epi)),
            "step": torch.from_numpy(np.concatenate(step)),
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
            "next": {
                "observation": f32(nobs),
                "reward": f32(rew).unsqueeze(-1),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
        },
        batch_size=[n],
    )


def load_minari_tensordict(
    name_or_path: str | os.PathLike | ResolvedDataset,
    cache: bool = True,
    allow_download: bool = True,
) -> TensorDict:
    """Load a Minari dataset as a flat TensorDict of transitions (layout in the module doc).

    Args:
        name_or_path: a dataset name (``"hopper-medium"``), a Minari id, a dataset
            directory, or a :class:`ResolvedDataset`.
        cache: memory-map the result under :func:`cache_root` (built once).
        allow_download: let name resolution try the Minari remote.

    Returns:
        A locked, memory-mapped TensorDict (``cache=True``) or an in-memory one.
    """
    resolved = name_or_path if isinstance(name_or_path, ResolvedDataset) else resolve_dataset(
        name_or_path, allow_download=allow_download
    )
    ds = None
    if not cache:
        return _build(open_minari(resolved))
    target = cache_root() / "minari" / resolved.dataset_id.replace("/", "__") / _fingerprint(resolved)
    if (target / "complete.json").exists():
        try:
            return TensorDict.load_memmap(target / "td")
        except Exception:
            pass  # a stale or damaged cache: rebuild it below (it is ours, not the user's data)
    ds = open_minari(resolved)
    td = _build(ds)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=target.parent))
    try:
        td.memmap(tmp / "td")
        (tmp / "complete.json").write_text(
            json.dumps({"dataset_id": resolved.dataset_id, "path": str(resolved.path), "transitions": td.shape[0]})
        )
        if target.exists():
            shutil.rmtree(target)  # an incomplete cache folder of ours
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return TensorDict.load_memmap(target / "td")
