"""DQN-replay files (the "Atari DQN replay" dataset, Agarwal et al. 2020) read through TorchRL's
:class:`~torchrl.data.datasets.AtariDQNExperienceReplay`, laid out as a frame dataset.

Two layouts are accepted under ``root``, for a ``dataset_id`` such as ``"Breakout/1"``
(``<Game>/<run>``, one of ``AtariDQNExperienceReplay.available_datasets``):

* the DQN-replay files as the bucket holds them, anywhere below ``<root>/<Game>/<run>/`` (the
  bucket's ``replay_logs/`` folder included): per checkpoint ``N`` the gzip'd numpy arrays
  ``$store$_observation_ckpt.N.gz`` (uint8 [n, 84, 84]), ``$store$_action_ckpt.N.gz``,
  ``$store$_reward_ckpt.N.gz``, ``$store$_terminal_ckpt.N.gz`` ([n] each), and optionally
  ``add_count_ckpt.N.gz`` / ``invalid_range_ckpt.N.gz``. They are converted once, in a staging
  folder of the cache, by TorchRL's own per-checkpoint conversion (the step its download runs
  after ``gsutil cp``), then read with ``download=False``; the converted copy is removed after;
* TorchRL's converted folder (``<root>/<Game>/<run>/<N>/`` memory-mapped TensorDicts, what
  ``AtariDQNExperienceReplay(..., root=root)`` leaves after a download): read as it is.

The replay buffer that wrote these files (Dopamine's) is circular and pads each episode's start
with ``stack - 1`` zero transitions (an all-zero frame, action 0, reward 0, not terminal). So, per
checkpoint: the rows are put in the order they were written (from ``add_count % n`` on when the
buffer wrapped; rows never written are left out), split into episodes after each terminal row, and
an episode is kept only if it begins with padding (else it began before the rows this checkpoint
holds) and ends with a terminal row (else it goes on in a later checkpoint); the padding rows are
dropped. The returned ``meta`` counts the ``rows`` read, the ``padding_rows`` and the
``incomplete_rows`` (not padding, in an episode dropped). Checkpoints are never joined: an
episode cut by a checkpoint boundary is dropped, however the checkpoints were chosen.
"""
from __future__ import annotations

import gzip
import hashlib
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._utils.errors import UsageError
from .errors import DatasetCorruptError, reason

__all__ = ["DQNReplayError", "DQNReplaySource", "DQNReplayName", "parse_dqn_replay_name", "frame_dataset_id",
           "find_dqn_replay",
           "build_dqn_replay", "REQUIRED_ARRAYS", "DQN_REPLAY_PREFIX"]

REQUIRED_ARRAYS = ("observation", "action", "reward", "terminal")
# What a run records of these rewards (its dataset info): Dopamine clipped them before storing,
# so returns-to-go are in clipped units while the evaluator subtracts the game's raw rewards.
REWARD_UNITS = "clipped to [-1, 1] (as Dopamine stored them); evaluation subtracts raw game rewards"
_FILE = re.compile(r"^(?P<name>.+)_ckpt\.(?P<ckpt>\d+)\.gz$")
_CHUNK = 20_000  # rows read at a time (~140 MB of frames)


class DQNReplayError(UsageError):
    """A DQN-replay root that is missing, or holds neither layout (the message says which files)."""


DQN_REPLAY_PREFIX = "dqn-replay:"


@dataclass(frozen=True)
class DQNReplayName:
    """``--dataset dqn-replay:ROOT/<Game>/<run>[@C1,C2,...]`` read: the ``dataset_id``
    (``"Breakout/1"``), its ``root`` and the ``checkpoints`` to read (``None``: all)."""

    dataset_id: str
    root: Path
    checkpoints: tuple[int, ...] | None


def frame_dataset_id(dataset_id: str) -> str:
    """The id of the frame dataset made of DQN-replay run ``dataset_id`` (``"Breakout/1"`` ->
    ``"dqn-replay/Breakout/1"``): what buffers, results and the resume check name it."""
    return f"dqn-replay/{dataset_id}"


def parse_dqn_replay_name(name) -> DQNReplayName | None:
    """The DQN-replay dataset a ``--dataset`` value names, ``None`` for any other value.

    ``dqn-replay:/data/dqn/Breakout/1`` reads every checkpoint of run 1 of Breakout under
    ``/data/dqn``; ``dqn-replay:/data/dqn/Breakout/1@49,50`` reads checkpoints 49 and 50 only.
    Raises :class:`DQNReplayError` for a malformed value (the message shows the form)."""
    text = str(name)
    if not text.startswith(DQN_REPLAY_PREFIX):
        return None
    form = "dqn-replay:ROOT/<Game>/<run>[@C1,C2], e.g. dqn-replay:/data/dqn/Breakout/1@49"
    path, at, ckpts = text[len(DQN_REPLAY_PREFIX):].partition("@")
    if at and not ckpts.strip():
        raise DQNReplayError(f"--dataset {text}: name the checkpoints after @ (or drop the @ for all), {form}")
    folder = Path(path).expanduser()
    if len(folder.parts) < 3 or not folder.name.isdigit():
        raise DQNReplayError(f"--dataset {text}: name the run folder, {form}")
    checkpoints = None
    if ckpts:
        try:
            checkpoints = tuple(sorted({int(c) for c in ckpts.split(",")}))
        except ValueError:
            raise DQNReplayError(f"--dataset {text}: the checkpoints after @ must be integers, {form}") from None
        if any(c < 0 for c in checkpoints):
            raise DQNReplayError(f"--dataset {text}: checkpoints are >= 0, {form}")
    return DQNReplayName(f"{folder.parent.name}/{folder.name}", folder.parent.parent, checkpoints)


@dataclass(frozen=True)
class DQNReplaySource:
    """Where a DQN-replay dataset was found: ``layout`` ``"files"`` (the .gz arrays) or
    ``"torchrl"`` (TorchRL's converted folders), the ``checkpoints`` chosen and ``files``
    (every file below ``folder``, for the cache key)."""

    dataset_id: str
    root: Path
    folder: Path
    layout: str
    checkpoints: tuple[int, ...]
    gz_files: dict

    def key(self, version: str) -> str:
        h = hashlib.sha256(f"{version};{self.dataset_id};{self.layout};{self.checkpoints}".encode())
        for p in sorted(self.folder.rglob("*")):
            if p.is_file():
                st = p.stat()
                h.update(f"{p.relative_to(self.folder)}:{st.st_size}:{st.st_mtime_ns};".encode())
        return h.hexdigest()[:16]


def _what(root: Path, dataset_id: str) -> str:
    return (f"pass the folder that holds {dataset_id}/: the DQN-replay files ($store$_observation_ckpt.N.gz, "
            "$store$_action_ckpt.N.gz, $store$_reward_ckpt.N.gz, $store$_terminal_ckpt.N.gz per checkpoint N) "
            "or TorchRL's converted AtariDQNExperienceReplay folders (<N>/meta.json)")


def _check_header(path: Path, ckpt: int) -> tuple[tuple, np.dtype]:
    """Shape and dtype from the .npy header at the start of a gzip'd array (no full read)."""
    try:
        with gzip.open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
    except Exception as err:
        raise DatasetCorruptError(f"could not read {path} ({reason(err)}): it is not a gzip'd numpy array of the "
                                  f"DQN-replay layout; download checkpoint {ckpt} again") from err
    return tuple(shape), np.dtype(dtype)


def _check_checkpoint(ckpt: int, files: dict[str, Path]) -> None:
    missing = [f"$store$_{a}_ckpt.{ckpt}.gz" for a in REQUIRED_ARRAYS if f"$store$_{a}" not in files]
    if missing:
        folder = next(iter(files.values())).parent
        raise DQNReplayError(f"DQN-replay checkpoint {ckpt} in {folder} lacks {', '.join(missing)}; copy the "
                             "missing files next to the others, or leave the checkpoint out (checkpoints=...)")
    shapes = {a: _check_header(files[f"$store$_{a}"], ckpt) for a in REQUIRED_ARRAYS}
    n = shapes["observation"][0][0] if shapes["observation"][0] else -1
    if shapes["observation"][0][1:] != (84, 84) or shapes["observation"][1] != np.uint8:
        raise DatasetCorruptError(f"{files['$store$_observation']} holds {shapes['observation'][1]} frames of shape "
                                  f"{shapes['observation'][0][1:]}, not uint8 84x84; it is not a DQN-replay file")
    for a in REQUIRED_ARRAYS[1:]:
        if shapes[a][0] != (n,):
            raise DatasetCorruptError(f"{files['$store$_' + a]} holds shape {shapes[a][0]} for {n} frames; the "
                                      f"files of checkpoint {ckpt} do not belong together: download them again")


def find_dqn_replay(dataset_id: str, root, checkpoints=None) -> DQNReplaySource:
    """Check ``root`` before any work; :class:`DQNReplayError` / :class:`DatasetCorruptError` name
    the path and the fix."""
    from torchrl.data.datasets import AtariDQNExperienceReplay

    if dataset_id not in AtariDQNExperienceReplay.available_datasets:
        raise DQNReplayError(f"unknown DQN-replay dataset {dataset_id!r}; name it <Game>/<run> with run 1..5, "
                             "e.g. 'Breakout/1' (AtariDQNExperienceReplay.available_datasets lists them)")
    root = Path(root).expanduser()
    folder = root / dataset_id
    if not folder.is_dir():
        where = f"{root} does not exist" if not root.exists() else f"{folder} is not a folder"
        raise DQNReplayError(f"DQN-replay root: {where}; {_what(root, dataset_id)}")
    gz: dict[int, dict[str, Path]] = {}
    for p in sorted(folder.rglob("*.gz")):
        m = _FILE.match(p.name)
        if m:
            gz.setdefault(int(m["ckpt"]), {})[m["name"]] = p
    converted = sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and (p / "meta.json").is_file())
    if gz and converted:
        raise DQNReplayError(f"{folder} holds both DQN-replay .gz files and TorchRL's converted folders; keep one "
                             "of the two there (the other elsewhere), so it is clear which is read")
    found = sorted(gz) if gz else converted
    if not found:
        raise DQNReplayError(f"{folder} holds no DQN-replay checkpoint; {_what(root, dataset_id)}")
    chosen = tuple(found) if checkpoints is None else tuple(sorted({int(c) for c in checkpoints}))
    absent = [c for c in chosen if c not in found]
    if absent or not chosen:
        raise DQNReplayError(f"checkpoints {absent or list(chosen)} are not in {folder} (it holds "
                             f"{', '.join(map(str, found))}); pass some of those")
    if gz:
        for c in chosen:
            _check_checkpoint(c, gz[c])
    return DQNReplaySource(dataset_id, root, folder, "files" if gz else "torchrl", chosen,
                           {c: sorted(map(str, gz[c].values())) for c in chosen} if gz else {})


def _open_torchrl(source: DQNReplaySource, staging: Path):
    """TorchRL's dataset over the chosen checkpoints, the ``i``-th of them as TorchRL's split ``i``.

    Its storage indexes its list of splits by the split's folder name, so the folders must be named
    ``0 .. n-1``: the .gz layout is converted into ``staging`` under those names, TorchRL's converted
    folders are linked there under them."""
    from torchrl.data.datasets import AtariDQNExperienceReplay

    root = staging / "torchrl"
    (root / source.dataset_id).mkdir(parents=True)
    for i, c in enumerate(source.checkpoints):
        dest = root / source.dataset_id / str(i)
        if source.layout == "torchrl":
            dest.symlink_to((source.folder / str(c)).resolve(), target_is_directory=True)
            continue
        try:  # TorchRL's conversion of one checkpoint's .gz files (what its download runs after gsutil)
            AtariDQNExperienceReplay._preproc_run(dest, source.gz_files, c)
        except Exception as err:
            raise DatasetCorruptError(f"could not convert DQN-replay checkpoint {c} of {source.folder} "
                                      f"({reason(err)}); download its files again") from err
    with warnings.catch_warnings():  # "This dataset is no longer available": its download only
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            return AtariDQNExperienceReplay(source.dataset_id, root=root, download=False)
        except Exception as err:
            raise DatasetCorruptError(f"TorchRL could not read the DQN-replay data of {source.folder} "
                                      f"({reason(err)}); convert or download it again") from err


def _split_ranges(ds) -> dict[int, tuple[int, int]]:
    """Each split's rows ``[a, b)`` in TorchRL's concatenation."""
    fps = getattr(ds.storage, "frames_per_split", None)
    if fps is None:
        raise RuntimeError("this torchrl's AtariDQNExperienceReplay storage has no frames_per_split; the DQN-replay "
                           "bridge was written for torchrl 0.15")
    return {int(fps[i, 0]): (int(fps[i - 1, 1]), int(fps[i, 1])) for i in range(1, fps.shape[0])}


def written_order(a: int, b: int, add_count: int) -> np.ndarray:
    """The rows of a checkpoint (rows ``a .. b-1`` of a circular buffer) in the order they were
    written: from the write cursor ``add_count % (b - a)`` on when it wrapped; the rows never
    written are left out."""
    cap = b - a
    if add_count <= cap:
        return np.arange(a, a + max(add_count, 0))
    cursor = add_count % cap
    return np.concatenate([np.arange(a + cursor, b), np.arange(a, a + cursor)])


def complete_episodes(terminal: np.ndarray, padding: np.ndarray) -> tuple[list[tuple[int, int]], int]:
    """``([(start, end)), ...], dropped_rows)``: the episodes of one written-order range (the rule in the
    module docstring), without their padding rows; indices are positions in the arrays given."""
    ends = np.flatnonzero(terminal)
    episodes, start, kept_rows = [], 0, 0
    for end in ends.tolist():
        s = start
        while s <= end and padding[s]:
            s += 1
        if s > start and s <= end and not padding[s:end + 1].any():
            episodes.append((s, end + 1))
            kept_rows += end + 1 - s
        start = end + 1
    return episodes, int(terminal.shape[0]) - kept_rows


def _read(ds, rows: np.ndarray, keys) -> dict:
    td = ds[torch.from_numpy(rows)]
    return {k: td.get(k).reshape(rows.shape[0], *td.get(k).shape[1:]).numpy() for k in keys}


def build_dqn_replay(source: DQNReplaySource, folder: Path, num_actions: int | None = None) -> tuple[dict, dict]:
    """Write ``folder/frames.npy`` (uint8 [F, 84, 84]; ``T + 1`` frames per episode, the last one
    zeros: the files hold no frame after a terminal) and return ``(columns, meta)``: the transition
    columns of :mod:`~torchrl_lamo.datasets.frame_buffer`'s layout and what was kept and dropped."""
    ds = _open_torchrl(source, folder)
    try:
        return _build(ds, source, folder, num_actions)
    finally:
        import shutil

        shutil.rmtree(folder / "torchrl", ignore_errors=True)  # the converted copy: not part of the cache


def _checkpoint_episodes(ds, a: int, b: int, meta: dict) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(rows, actions, rewards)`` of each complete episode of the checkpoint at rows ``[a, b)``;
    ``meta``'s counts are updated."""
    keys = ("action", ("next", "reward"), ("next", "terminated"))
    add_count = int(torch.as_tensor(ds[a]["metadata"].get("add_count", b - a)))
    rows = written_order(a, b, add_count)
    small, zero = {k: [] for k in keys}, []
    for i in range(0, rows.size, _CHUNK):
        part = _read(ds, rows[i:i + _CHUNK], keys + ("observation",))
        for k in keys:
            small[k].append(part[k].reshape(-1))
        zero.append(part["observation"].reshape(part["observation"].shape[0], -1).max(1) == 0)
    col = {k: np.concatenate(v) for k, v in small.items()}
    action, reward, term = col["action"], col[("next", "reward")], col[("next", "terminated")].astype(bool)
    pad = np.concatenate(zero) & (action == 0) & (reward == 0) & ~term
    eps, dropped = complete_episodes(term, pad)
    meta["rows"] += int(rows.size)
    meta["padding_rows"] += int(pad.sum())
    meta["incomplete_rows"] += dropped - int(pad.sum())
    return [(rows[s:e], action[s:e], reward[s:e]) for s, e in eps]


def _build(ds, source: DQNReplaySource, folder: Path, num_actions: int | None) -> tuple[dict, dict]:
    ranges = _split_ranges(ds)
    meta = {"checkpoints": list(source.checkpoints), "rows": 0, "incomplete_rows": 0, "padding_rows": 0}
    episodes = [ep for i in range(len(source.checkpoints)) for ep in _checkpoint_episodes(ds, *ranges[i], meta)]
    if not episodes:
        raise DatasetCorruptError(
            f"{source.folder} (checkpoints {list(source.checkpoints)}) holds no complete episode: none begins with "
            "the replay buffer's zero-transition padding and ends with a terminal row; pass more checkpoints, or "
            "files written by Dopamine's replay buffer")
    n_frames = sum(r.size + 1 for r, _, _ in episodes)
    frames = np.lib.format.open_memmap(folder / "frames.npy", mode="w+", dtype=np.uint8, shape=(n_frames, 84, 84))
    cols = {k: [] for k in ("frame_index", "first_frame", "action", "episode", "step", "reward", "term", "trunc")}
    f = 0
    for e, (rows, action, reward) in enumerate(episodes):
        T = rows.size
        for i in range(0, T, _CHUNK):
            frames[f + i:f + min(i + _CHUNK, T)] = _read(ds, rows[i:i + _CHUNK], ("observation",))["observation"]
        frames[f + T] = 0
        cols["frame_index"].append(np.arange(f, f + T))
        cols["first_frame"].append(np.full(T, f))
        cols["action"].append(action.astype(np.int64))
        cols["episode"].append(np.full(T, e))
        cols["step"].append(np.arange(T))
        cols["reward"].append(reward.astype(np.float64))
        cols["term"].append(np.arange(T) == T - 1)  # game over, or Dopamine's step cap: the files cannot tell
        cols["trunc"].append(np.zeros(T, dtype=bool))
        f += T + 1
    frames.flush()
    del frames
    c = {k: np.concatenate(v) for k, v in cols.items()}
    n_act = int(num_actions) if num_actions is not None else int(c["action"].max()) + 1
    if c["action"].min() < 0 or c["action"].max() >= n_act:
        raise DatasetCorruptError(f"{source.folder}: actions outside 0..{n_act - 1}; pass the game's num_actions")
    meta.update(episodes=len(episodes), transitions=int(c["action"].size))
    return c, {**meta, "num_actions": n_act}
