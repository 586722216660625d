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
file's size and modification time, and written atomically (staging folder,
then rename, :mod:`torchrl_lamo.datasets._staging`; two processes building one cache take turns).
A cache that cannot be written (read-only or full file system, a file in the way) is skipped with
one printed note: the data are then loaded into memory, the same values.

Every load (fresh or from the cache) is checked once, vectorised, by :func:`check_values`:
observations, actions and rewards must be finite and within :data:`VALUE_LIMITS`
(``|observation| <= 1e6``, ``|action| <= 1e6``, ``|reward| <= 1e6``). Real MuJoCo ``-v5``
data is orders of magnitude inside these limits (Hopper/Walker2d velocities are clipped to
±10, HalfCheetah's stay below ~50, actions lie in [-1, 1], rewards per step below ~15; Reacher2d's
observations stay within ~2.1 and its rewards are 0 or 1); a
value beyond them is a damaged or wrongly written file, and the
:class:`~torchrl_lamo.datasets.errors.InvalidDataError` names the dataset, the episode and
the field. Unreadable files raise :class:`DatasetCorruptError` naming the file and the fix;
nothing is ever deleted.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from .._utils.paths import cache_root
from .._utils.io import atomic_write_json
from ._staging import move_into_place, remove_stale_staging, staging_dir, target_lock, write_problem
from .errors import DatasetCorruptError, InvalidDataError, read_json, reason
from .resolve import ResolvedDataset, resolve_dataset

__all__ = ["load_minari_tensordict", "open_minari", "cache_root", "check_values", "VALUE_LIMITS",
           "DatasetCorruptError", "InvalidDataError"]

_LOADER_VERSION = 2  # 2: complete.json records every file's size

VALUE_LIMITS = {"observation": 1e6, "action": 1e6, "reward": 1e6}
"""Largest magnitude accepted per field (see the module docstring)."""


def _regenerate_hint(resolved: ResolvedDataset) -> str:
    name = resolved.task.name + "-medium" if resolved.task else "<name>"
    return (f"nothing was changed: move the folder {resolved.path} aside and regenerate it "
            f"(`python -m torchrl_lamo.datasets generate {name}`) or download it again")


def open_minari(resolved: ResolvedDataset):
    """Open a resolved dataset with Minari; a clear error if its files are unreadable."""
    import minari

    data = resolved.path / "data"
    if not (data / "metadata.json").exists() or not any(data.glob("main_data.*")):
        raise DatasetCorruptError(
            f"Minari dataset at {resolved.path} is incomplete (missing data/metadata.json or "
            f"data/main_data.*); {_regenerate_hint(resolved)}"
        )
    read_json(data / "metadata.json", "Minari metadata file", _regenerate_hint(resolved))
    for f in data.glob("main_data.*"):
        if f.is_file() and f.stat().st_size == 0:
            raise DatasetCorruptError(f"could not open the Minari dataset file {f} (it is empty); "
                                      f"{_regenerate_hint(resolved)}")
    try:
        return minari.MinariDataset(str(data))
    except Exception as err:
        raise DatasetCorruptError(
            f"could not open the Minari dataset at {resolved.path} ({reason(err)}); {_regenerate_hint(resolved)}"
        ) from err


def _fingerprint(resolved: ResolvedDataset, version: str = f"v{_LOADER_VERSION}") -> str:
    """Cache key of a dataset folder: its data files' names, sizes and mtimes, and the format
    ``version`` of the cache built from it (so a changed file or reader invalidates the cache)."""
    h = hashlib.sha1()
    for f in sorted((resolved.path / "data").iterdir()):
        if f.is_file():
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    h.update(version.encode())
    return h.hexdigest()[:16]


def _flatten(x) -> np.ndarray:
    if isinstance(x, dict):
        # Goal-conditioned ports (Minari's D4RL/kitchen/*: observation / achieved_goal /
        # desired_goal): the state is the "observation" entry, what the paper's D4RL data held.
        if "observation" not in x:
            raise NotImplementedError(f"dict observations without an 'observation' entry (keys: {sorted(x)}) "
                                      "are not supported by this loader")
        x = x["observation"]
    arr = np.asarray(x)
    return arr.reshape(arr.shape[0], -1)


def _build(ds, resolved: ResolvedDataset | None = None) -> TensorDict:
    where = f"the Minari dataset at {resolved.path}" if resolved is not None else "the Minari dataset"
    fix = _regenerate_hint(resolved) if resolved is not None else "regenerate it"
    obs, nobs, act, rew, term, trunc, epi, step = [], [], [], [], [], [], [], []
    try:
        for ep in ds.iterate_episodes():
            o = _flatten(ep.observations)
            T = len(ep.rewards)
            if o.shape[0] != T + 1 or len(ep.actions) != T or len(ep.terminations) != T \
                    or len(ep.truncations) != T:
                raise DatasetCorruptError(
                    f"{where}: episode {ep.id} has {o.shape[0]} observations, {len(ep.actions)} actions, "
                    f"{len(ep.terminations)}/{len(ep.truncations)} terminations/truncations for {T} rewards "
                    f"(expected {T + 1} observations, {T} of each other); {fix}"
                )
            obs.append(o[:-1])
            nobs.append(o[1:])
            act.append(_flatten(ep.actions))
            rew.append(np.asarray(ep.rewards, dtype=np.float64))
            term.append(np.asarray(ep.terminations, dtype=bool))
            trunc.append(np.asarray(ep.truncations, dtype=bool))
            epi.append(np.full(T, ep.id, dtype=np.int64))
            step.append(np.arange(T, dtype=np.int64))
    except (DatasetCorruptError, NotImplementedError):
        raise
    except Exception as err:
        raise DatasetCorruptError(f"could not read the episodes of {where} ({reason(err)}); {fix}") from err
    if not obs:
        raise DatasetCorruptError(f"{where} holds no episodes; {fix}")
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


def _first_bad_row(x: torch.Tensor, limit: float) -> tuple[int, str] | None:
    """The first row of ``x`` [N, ...] holding a non-finite or ``|x| > limit`` value, and which."""
    x = x.reshape(x.shape[0], -1)
    bad_nf = ~torch.isfinite(x).all(1)
    bad_big = (x.abs() > limit).any(1) & ~bad_nf
    rows_nf = torch.nonzero(bad_nf)
    rows_big = torch.nonzero(bad_big)
    first_nf = int(rows_nf[0]) if rows_nf.numel() else None
    first_big = int(rows_big[0]) if rows_big.numel() else None
    if first_nf is None and first_big is None:
        return None
    if first_big is None or (first_nf is not None and first_nf <= first_big):
        return first_nf, "a non-finite value (nan or inf)"
    return first_big, f"a value of magnitude {float(x[first_big].abs().max()):.3g} > {limit:g}"


def check_values(td: TensorDict, name: str = "<tensordict>", fix: str = "") -> None:
    """Reject non-finite or absurd observations, actions and rewards (one vectorised pass).

    Raises :class:`InvalidDataError` naming the dataset ``name``, the episode (Minari id),
    its step and the field. Keys absent from ``td`` are skipped."""
    fields = (("observation", "observation", VALUE_LIMITS["observation"]),
              (("next", "observation"), "next observation", VALUE_LIMITS["observation"]),
              ("action", "action", VALUE_LIMITS["action"]),
              (("next", "reward"), "reward", VALUE_LIMITS["reward"]))
    keys = set(td.keys(include_nested=True))
    for key, label, limit in fields:
        if key not in keys:
            continue
        x = td.get(key)
        x = x.as_tensor() if hasattr(x, "as_tensor") else torch.as_tensor(x)
        if not x.is_floating_point():
            continue
        found = _first_bad_row(x, limit)
        if found is None:
            continue
        row, what = found
        ep = int(td.get("episode")[row]) if "episode" in keys else None
        st = int(td.get("step")[row]) if "step" in keys else None
        at = f"episode {ep}, step {st}" if ep is not None else f"row {row}"
        raise InvalidDataError(
            f"dataset {name}: {at} has {what} in field {label!r} (limits: finite, |x| <= {limit:g}); "
            f"the data is damaged or was written wrongly{'; ' + fix if fix else ''}"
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
    name = f"{resolved.dataset_id} ({resolved.path})"
    if not cache:
        td = _build(open_minari(resolved), resolved)
        check_values(td, name, _regenerate_hint(resolved))
        return td
    target = cache_root() / "minari" / resolved.dataset_id.replace("/", "__") / _fingerprint(resolved)
    if (target / "complete.json").exists():
        return _load_cache(target, name, resolved)
    td = _build(open_minari(resolved), resolved)
    check_values(td, name, _regenerate_hint(resolved))  # bad data never reaches the cache
    problem = _cache_write_problem(target.parent, td)
    if problem is None:
        try:
            # Two processes caching one dataset take turns; the second finds the first one's cache.
            with target_lock(target.parent, target.name):
                if not (target / "complete.json").exists():
                    _write_cache(td, target, resolved)
        except OSError as err:  # read-only, no permission, disk full, a file in the way
            problem = reason(err)
    if problem is not None:
        # The cache only saves time: the data are the same without it.
        _note_once(f"note: the loader cache under {cache_root()} cannot be written ({problem}); {resolved.dataset_id} "
                   "is loaded into memory instead (same data, built again on each load). Set TORCHRL_LAMO_CACHE "
                   "to a writable folder to cache it.")
        return td
    return _load_cache(target, name, resolved)


def _cache_write_problem(parent: Path, td: TensorDict) -> str | None:
    """Why the cache of ``td`` cannot be written under ``parent`` (checked before writing: a memory
    map written on a full disk kills the process with SIGBUS instead of raising)."""
    import shutil

    problem = write_problem(parent)
    if problem is not None:
        return problem
    need = sum(int(t.numel()) * t.element_size() for t in td.values(include_nested=True, leaves_only=True))
    need += 1 << 20
    free = shutil.disk_usage(parent).free
    if free < need:
        return f"{free / 2**20:,.1f} MiB free, {need / 2**20:,.1f} MiB needed"
    return None


def _write_cache(td: TensorDict, target: Path, resolved: ResolvedDataset) -> None:
    remove_stale_staging(target.parent)  # left by a killed build (dead pid)
    with staging_dir(target.parent, "cache") as tmp:
        td.memmap(tmp / "td")
        files = {str(f.relative_to(tmp)): f.stat().st_size for f in sorted((tmp / "td").rglob("*")) if f.is_file()}
        atomic_write_json(tmp / "complete.json", {"dataset_id": resolved.dataset_id, "path": str(resolved.path),
                                                  "transitions": int(td.shape[0]), "files": files})
        move_into_place(tmp, target, replace=True)  # an incomplete cache folder of ours is replaced


_NOTES: set[str] = set()


def _note_once(msg: str) -> None:
    import sys

    if msg not in _NOTES:
        _NOTES.add(msg)
        print(msg, file=sys.stderr, flush=True)


_REQUIRED = ("observation", "action", "episode", "step", ("next", "observation"), ("next", "reward"),
             ("next", "terminated"), ("next", "truncated"), ("next", "done"))


def _load_cache(target: Path, name: str, resolved: ResolvedDataset) -> TensorDict:
    fix = f"delete the cache folder {target} (it is rebuilt from the dataset on the next load)"
    meta = read_json(target / "complete.json", "loader cache file", fix)
    try:
        files = meta.get("files") if isinstance(meta, dict) else None
        if not isinstance(files, dict) or not files:
            raise ValueError("complete.json lists no files")
        for rel, size in files.items():  # before mapping: a short file would be zero-extended
            f = target / rel
            if not f.is_file() or f.stat().st_size != size:
                raise ValueError(f"{f} is missing or has {f.stat().st_size if f.is_file() else 0} bytes, not {size}")
        td = TensorDict.load_memmap(target / "td")
        keys = set(td.keys(include_nested=True))
        missing = [k for k in _REQUIRED if k not in keys]
        if missing:
            raise ValueError(f"missing entries {missing}")
        n = meta.get("transitions") if isinstance(meta, dict) else None
        if td.batch_dims != 1 or (n is not None and td.shape[0] != n):
            raise ValueError(f"it holds {tuple(td.shape)} transitions, expected {n}")
    except Exception as err:
        raise DatasetCorruptError(f"could not read the loader cache {target / 'td'} ({reason(err)}); {fix}") from err
    check_values(td, name, f"if the dataset itself is fine, {fix}; else {_regenerate_hint(resolved)}")
    return td
