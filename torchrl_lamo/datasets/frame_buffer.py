"""Frame datasets (Atari): single uint8 frames, memory-mapped, stacked at sampling time.

:func:`load_frame_dataset` reads a Minari dataset of frames (the ones generated here: grey
``uint8 [84, 84]``; or Minari's own Atari datasets, raw RGB ``[210, 160, 3]``, converted to
grey 84 x 84 with the same OpenCV calls as gymnasium's ``AtariPreprocessing``) into a cache under
``$TORCHRL_LAMO_CACHE`` (default ``~/.cache/torchrl_lamo``), built once, written atomically:

    frames.u8              uint8 [F, 84, 84]  every observation of every episode (T + 1 per
                                              episode), in episode order; memory-mapped
    transitions/           TensorDict [N]     frame_index (of s_t; s_{t+1} is frame_index + 1),
                                              first_frame (the episode's first frame), action
                                              (int64), episode, step, next/{reward, terminated,
                                              truncated, done}

A 1M-transition dataset is ~7.1 GB of frames (HDF5) plus ~7.1 GB of cache; the stack is never
stored. :class:`FrameReplayBuffer` is :class:`~torchrl_lamo.datasets.LaMoReplayBuffer` for these
data, with LaMo's Atari sampling by default (``sampling="lamo-atari"``: whole trajectories kept
with probability proportional to their length, without replacement, and full ``K``-step windows,
:class:`~torchrl_lamo.datasets.buffer.FullWindowSampler`), and a batch
whose ``observation`` is ``uint8 [B, K, S, 84, 84]``: for step ``t`` the frames
``t-S+1 .. t`` of its episode, oldest first, the episode's first frame repeated before its start
(gymnasium's ``FrameStackObservation(padding_type="reset")``, what the evaluation env does).
The gather is one ``index_select`` over the memory-mapped frames.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from .._utils.io import atomic_write_json
from .._utils.paths import cache_root
from ..envs.tasks import TASKS, Task, get_task
from ._staging import move_into_place, remove_stale_staging, staging_dir
from .buffer import LaMoReplayBuffer, check_sampling
from .dqn_replay import REWARD_UNITS, build_dqn_replay, find_dqn_replay, frame_dataset_id
from .episodes import episode_column, returns_to_go
from .errors import DatasetCorruptError, InvalidDataError, read_json, reason
from .loader import _fingerprint, _regenerate_hint, open_minari
from .resolve import ResolvedDataset, resolve_dataset

__all__ = ["FrameDataset", "load_frame_dataset", "load_dqn_replay", "FrameReplayBuffer", "to_grey84",
           "is_frame_dataset", "make_replay_buffer"]

_VERSION = 1
FRAME_SHAPE = (84, 84)


def to_grey84(frames: np.ndarray) -> np.ndarray:
    """``[T, 84, 84]`` uint8 frames: already grey 84 x 84 frames pass through; RGB ``[T, H, W, 3]``
    frames are turned grey and resized as ``AtariPreprocessing`` does (``cv2.cvtColor`` RGB2GRAY,
    ``cv2.resize(..., INTER_AREA)``; without its max-pool over two emulator frames)."""
    frames = np.asarray(frames)
    if frames.shape[1:] == FRAME_SHAPE:
        return frames.astype(np.uint8, copy=False)
    if frames.ndim == 4 and frames.shape[-1] == 3:
        import cv2

        return np.stack([cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), FRAME_SHAPE, interpolation=cv2.INTER_AREA)
                         for f in frames]).astype(np.uint8)
    raise NotImplementedError(f"frames of shape {frames.shape[1:]} are not supported (grey 84x84 or RGB HxWx3)")


def is_frame_dataset(resolved: ResolvedDataset) -> bool:
    """A dataset of an Atari task (its frames go through this module, not the vector loader)."""
    return resolved.task is not None and resolved.task.is_atari


class FrameDataset:
    """``frames`` (uint8 [F, 84, 84], memory-mapped), ``transitions`` (TensorDict [N]) and
    ``num_actions`` of a frame dataset; ``source`` says where it came from (``info()["source"]``),
    ``task`` its task when known, ``meta`` what a DQN-replay load read and dropped (else ``None``)."""

    def __init__(self, frames: torch.Tensor, transitions: TensorDict, num_actions: int, dataset_id: str,
                 source: str = "frames", task: Task | None = None, meta: dict | None = None):
        self.frames, self.transitions, self.num_actions, self.dataset_id = frames, transitions, num_actions, dataset_id
        self.source, self.task, self.meta = source, task, meta


def _build(ds, resolved: ResolvedDataset, folder: Path) -> dict:
    where, fix = f"the Minari dataset at {resolved.path}", _regenerate_hint(resolved)
    n_frames = int(ds.total_steps) + int(ds.total_episodes)
    frames = np.lib.format.open_memmap(folder / "frames.npy", mode="w+", dtype=np.uint8, shape=(n_frames, *FRAME_SHAPE))
    cols = {k: [] for k in ("frame_index", "first_frame", "action", "episode", "step", "reward", "term", "trunc")}
    f = 0
    try:
        for ep in ds.iterate_episodes():
            T = len(ep.rewards)
            obs = to_grey84(ep.observations)
            if obs.shape[0] != T + 1 or len(ep.actions) != T:
                raise DatasetCorruptError(f"{where}: episode {ep.id} has {obs.shape[0]} observations and "
                                          f"{len(ep.actions)} actions for {T} rewards; {fix}")
            if f + T + 1 > n_frames:
                raise DatasetCorruptError(f"{where}: more steps than its metadata's total_steps; {fix}")
            frames[f:f + T + 1] = obs
            cols["frame_index"].append(np.arange(f, f + T))
            cols["first_frame"].append(np.full(T, f))
            cols["action"].append(np.asarray(ep.actions).reshape(T))
            cols["episode"].append(np.full(T, ep.id))
            cols["step"].append(np.arange(T))
            cols["reward"].append(np.asarray(ep.rewards, dtype=np.float64))
            cols["term"].append(np.asarray(ep.terminations, dtype=bool))
            cols["trunc"].append(np.asarray(ep.truncations, dtype=bool))
            f += T + 1
    except (DatasetCorruptError, NotImplementedError):
        raise
    except Exception as err:
        raise DatasetCorruptError(f"could not read the episodes of {where} ({reason(err)}); {fix}") from err
    if f == 0:
        raise DatasetCorruptError(f"{where} holds no episodes; {fix}")
    frames.flush()
    del frames
    c = {k: np.concatenate(v) for k, v in cols.items()}
    n_act = int(getattr(ds.action_space, "n", int(c["action"].max()) + 1))
    if c["action"].min() < 0 or c["action"].max() >= n_act:
        raise InvalidDataError(f"dataset {resolved.dataset_id}: actions outside 0..{n_act - 1}; {fix}")
    _write_transitions(c, folder, resolved.dataset_id, fix)
    return {"frames": n_frames, "transitions": int(c["action"].size), "num_actions": n_act}


def _write_transitions(c: dict, folder: Path, dataset_id: str, fix: str) -> None:
    """The transitions TensorDict (module docstring) of the concatenated columns ``c``, memory-mapped
    under ``folder/transitions``; rewards checked first."""
    reward = c["reward"]
    if not np.isfinite(reward).all() or np.abs(reward).max() > 1e6:
        row = int(np.nonzero(~np.isfinite(reward) | (np.abs(reward) > 1e6))[0][0])
        raise InvalidDataError(f"dataset {dataset_id}: episode {int(c['episode'][row])}, step "
                               f"{int(c['step'][row])} has an invalid reward {reward[row]}; the data is damaged; {fix}")
    b = lambda x: torch.from_numpy(x).unsqueeze(-1)  # noqa: E731
    term, trunc = b(c["term"]), b(c["trunc"])
    td = TensorDict({
        "frame_index": torch.from_numpy(c["frame_index"]).long(), "first_frame": torch.from_numpy(c["first_frame"]).long(),
        "action": torch.from_numpy(c["action"]).long(), "episode": torch.from_numpy(c["episode"]).long(),
        "step": torch.from_numpy(c["step"]).long(),
        "next": {"reward": torch.from_numpy(reward.astype(np.float32)).unsqueeze(-1), "terminated": term,
                 "truncated": trunc, "done": term | trunc},
    }, batch_size=[len(reward)])
    td.memmap(folder / "transitions")


def _cached(target: Path, build, record: dict) -> dict:
    """Build the cache folder ``target`` once (``build(staging) -> meta``, in a staging folder moved
    into place, ``complete.json`` last) and read it back: ``(frames, transitions, meta)``."""
    if not (target / "complete.json").exists():
        remove_stale_staging(target.parent)
        with staging_dir(target.parent, "cache") as tmp:
            meta = build(tmp)
            files = {str(p.relative_to(tmp)): p.stat().st_size for p in sorted(tmp.rglob("*"))
                     if p.is_file() and p.name != ".owner"}
            atomic_write_json(tmp / "complete.json", {**record, **meta, "files": files})
            move_into_place(tmp, target, replace=True)
    fix = f"delete the cache folder {target} (it is rebuilt from the dataset on the next load)"
    meta = read_json(target / "complete.json", "frame cache file", fix)
    try:
        for rel, size in meta["files"].items():
            p = target / rel
            if not p.is_file() or p.stat().st_size != size:
                raise ValueError(f"{p} is missing or has the wrong size")
        with warnings.catch_warnings():  # read-only map: torch warns that it is not writable
            warnings.simplefilter("ignore", UserWarning)
            frames = torch.from_numpy(np.load(target / "frames.npy", mmap_mode="r"))
        transitions = TensorDict.load_memmap(target / "transitions")
        if frames.shape[0] != meta["frames"] or transitions.shape[0] != meta["transitions"]:
            raise ValueError("sizes differ from complete.json")
    except Exception as err:
        raise DatasetCorruptError(f"could not read the frame cache {target} ({reason(err)}); {fix}") from err
    return frames, transitions, meta


def load_frame_dataset(name_or_path, allow_download: bool = True) -> FrameDataset:
    """The frames and transitions of a frame dataset, from the cache (built on first use)."""
    resolved = resolve_dataset(name_or_path, allow_download=allow_download)
    key = _fingerprint(resolved, f"frames-v{_VERSION}")
    target = cache_root() / "frames" / resolved.dataset_id.replace("/", "__") / key
    frames, transitions, meta = _cached(target, lambda tmp: _build(open_minari(resolved), resolved, tmp),
                                        {"dataset_id": resolved.dataset_id, "path": str(resolved.path)})
    return FrameDataset(frames, transitions, int(meta["num_actions"]), resolved.dataset_id, resolved.source,
                        resolved.task)


def load_dqn_replay(dataset_id: str, root, checkpoints=None, num_actions: int | None = None) -> FrameDataset:
    """A frame dataset of DQN-replay files under ``root`` (``dataset_id`` ``"<Game>/<run>"``), read
    with TorchRL's ``AtariDQNExperienceReplay(download=False)`` (never the network) and cached like
    the Minari frame datasets (:mod:`~torchrl_lamo.datasets.dqn_replay`: the layouts, which episodes
    are kept). ``checkpoints``: the checkpoint numbers to read (default all under ``root``);
    ``num_actions``: the game's action count (default: the largest action in the data + 1)."""
    source = find_dqn_replay(dataset_id, root, checkpoints)
    game = dataset_id.split("/")[0].lower()
    task = get_task(game) if game in TASKS else None
    name = frame_dataset_id(dataset_id)
    target = cache_root() / "frames" / name.replace("/", "__") / source.key(f"frames-v{_VERSION}-dqn{num_actions}")

    def build(tmp: Path) -> dict:
        cols, meta = build_dqn_replay(source, tmp, num_actions)
        _write_transitions(cols, tmp, name, f"check the DQN-replay files under {source.folder}")
        return {**meta, "frames": int(np.load(tmp / "frames.npy", mmap_mode="r").shape[0])}

    frames, transitions, meta = _cached(target, build, {"dataset_id": name, "path": str(source.folder),
                                                        "layout": source.layout})
    kept = {k: meta[k] for k in ("layout", "checkpoints", "rows", "incomplete_rows", "padding_rows", "episodes")}
    kept["reward_units"] = REWARD_UNITS
    return FrameDataset(frames, transitions, int(meta["num_actions"]), name, "dqn-replay", task, kept)


class FrameReplayBuffer(LaMoReplayBuffer):
    """:class:`~torchrl_lamo.datasets.LaMoReplayBuffer` for frame datasets (Atari).

    ``dataset``: a name, Minari id or path, a :class:`~torchrl_lamo.datasets.ResolvedDataset`, or a
    :class:`FrameDataset` (:func:`~torchrl_lamo.datasets.dqn_replay.load_dqn_replay` returns one;
    :meth:`from_dqn_replay` does both steps). Sampling follows LaMo's Atari code by default
    (``sampling="lamo-atari"``, module docstring); ``sampling="lamo-mujoco"`` gives the MuJoCo scheme.
    Same arguments plus ``frame_stack`` (``S``, 4); same attributes, and a sampled ``[B, K]``
    batch holds ``observation`` uint8 ``[B, K, S, 84, 84]`` (stacked here, see the module
    docstring), ``action`` int64 ``[B, K]`` (the action index), ``return_to_go`` (scale 1 for
    Atari), ``timestep``, ``mask``; padding steps are all zeros. ``obs_loc`` = 0 and
    ``obs_scale`` = 255 (the evaluator scales the env's frames to [0, 1] with them; the CNN
    divides uint8 frames by 255 itself). ``obs_shape`` = ``(S, 84, 84)``, ``frame_shape`` =
    ``(84, 84)``, ``act_dim`` = ``num_actions`` = the number of discrete actions,
    :attr:`max_timestep` = the kept data's largest timestep and :attr:`timestep_table` = it + 1
    (the reference Atari code's timestep-embedding size; later evaluation steps use its last row).
    Facts about the data only: the caller decides what model they call for.
    """

    frame_shape = FRAME_SHAPE
    default_sampling = "lamo-atari"  # without a task: frames are Atari's

    def __init__(self, dataset, ratio: float = 1.0, seed: int = 0, context_len: int = 30, batch_size: int = 128,
                 return_scale: float | None = None, max_ep_len: int | None = None, task: Task | None = None,
                 allow_download: bool = True, frame_stack: int = 4, sampling: str | None = None,
                 heldout_episodes: int = 0, heldout_segments: int = 256):
        if not isinstance(ratio, (int, float)) or isinstance(ratio, bool) or not (0.0 < float(ratio) <= 1.0):
            raise ValueError(f"ratio must be a number in (0, 1], got {ratio!r}")
        check_sampling(sampling)
        if batch_size < 1 or frame_stack < 1:
            raise ValueError(f"batch_size and frame_stack must be >= 1, got {batch_size}, {frame_stack}")
        if isinstance(dataset, FrameDataset):
            fd, self.source, self.dqn_replay = dataset, dataset.source, dataset.meta
            task = task or dataset.task
        else:
            resolved = resolve_dataset(dataset, allow_download=allow_download)
            fd, self.source = load_frame_dataset(resolved), resolved.source
            task = task or resolved.task
        self.dataset_id = fd.dataset_id
        self.task = task
        self.return_scale = float(return_scale if return_scale is not None else (task.return_scale if task else 1.0))
        self.max_ep_len = int(max_ep_len if max_ep_len is not None else (task.max_ep_len if task else 27_000))
        self.ratio, self.seed, self.context_len, self.batch_size = float(ratio), int(seed), int(context_len), int(batch_size)
        self.sampling = sampling or (task.sampling if task is not None else self.default_sampling)
        self.frame_stack = int(frame_stack)
        self.frames = fd.frames
        self._frames_np = fd.frames.numpy() if isinstance(fd.frames, torch.Tensor) else np.asarray(fd.frames)
        data = fd.transitions
        episode = episode_column(data)
        kept = self._keep(episode)
        self.kept_episode_ids = kept.ids
        self.source_num_episodes, self.source_num_transitions = kept.source_num_episodes, kept.source_num_transitions
        self.storage_data, self.episode_returns = self._rows(data, kept)
        self._sample_segments_of(kept)
        self.obs_shape = (self.frame_stack, *FRAME_SHAPE)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.act_dim = int(fd.num_actions)
        self.num_actions = self.act_dim
        self.obs_loc = torch.tensor(0.0)
        self.obs_scale = torch.tensor(255.0)
        self._offsets = torch.arange(-(self.frame_stack - 1), 1)  # oldest first
        self._hold_out(data, episode, heldout_episodes, heldout_segments)  # rows index the same frames

    def _rows(self, data, episodes, obs=None) -> tuple[TensorDict, torch.Tensor]:
        """The rows of ``episodes`` of the transitions: frame indices (the frames stay memory-mapped)."""
        idx = episodes.index
        rtg, episode_returns = returns_to_go(torch.as_tensor(data["next", "reward"][idx]), episodes)
        return TensorDict({
            "frame_index": torch.as_tensor(data["frame_index"][idx]).long(),
            "first_frame": torch.as_tensor(data["first_frame"][idx]).long(),
            "action": torch.as_tensor(data["action"][idx]).long(),
            "return_to_go": (rtg / self.return_scale).float().unsqueeze(-1),
            "timestep": torch.as_tensor(data["step"][idx]).long().clamp(max=self.max_ep_len - 1),
        }, batch_size=[idx.numel()]), episode_returns

    @classmethod
    def from_dqn_replay(cls, dataset_id: str, root, *, checkpoints=None, num_actions: int | None = None,
                        **kwargs) -> "FrameReplayBuffer":
        """The buffer of DQN-replay files under ``root`` (:func:`load_dqn_replay`); ``kwargs`` as the
        constructor's (the task is the game's when it is one of this package's tasks)."""
        return cls(load_dqn_replay(dataset_id, root, checkpoints=checkpoints, num_actions=num_actions), **kwargs)

    @property
    def timestep_table(self) -> int:
        """DT-Atari / LaMo's Atari code size the timestep table by the data: max timestep + 1."""
        return self.max_timestep + 1

    def stack_index(self, frame_index: torch.Tensor, first_frame: torch.Tensor) -> torch.Tensor:
        """Frame indices ``[..., S]`` of the stacks ending at ``frame_index`` (first frame repeated)."""
        return torch.maximum(frame_index.unsqueeze(-1) + self._offsets, first_frame.unsqueeze(-1))

    def _segments(self, data: TensorDict, mask: torch.Tensor) -> TensorDict:
        """Gathered rows [B, K] -> the batch: frames stacked, padding zeroed."""
        pad = ~mask
        fidx = self.stack_index(data.get("frame_index"), data.get("first_frame"))  # [B, K, S]
        # numpy's row gather from the memory map (a memcpy per frame) is ~3x faster than index_select here
        obs = torch.from_numpy(self._frames_np[fidx.reshape(-1).numpy()]).view(*fidx.shape, *FRAME_SHAPE)
        pad_rows = torch.nonzero(pad.reshape(-1)).squeeze(1)
        if pad_rows.numel():  # zero only the padded steps (a full masked_fill would touch every byte)
            obs.view(pad.numel(), -1).index_fill_(0, pad_rows, 0)
        out = {"observation": obs}
        for key in ("action", "return_to_go", "timestep"):
            v = data.get(key)
            out[key] = v.masked_fill_(pad.view(mask.shape + (1,) * (v.ndim - 2)), 0)
        out["mask"] = mask
        return TensorDict(out, batch_size=mask.shape)

    dqn_replay: dict | None = None  # what a DQN-replay load read and dropped

    def info(self) -> dict:
        out = {**super().info(), "frame_stack": self.frame_stack, "num_actions": self.act_dim,
               "frames_stored": int(self.frames.shape[0])}
        if self.dqn_replay is not None:
            out["dqn_replay"] = self.dqn_replay
        return out


def make_replay_buffer(dataset, **kwargs) -> LaMoReplayBuffer:
    """:class:`FrameReplayBuffer` for a frame (Atari) dataset, else :class:`LaMoReplayBuffer`."""
    allow = kwargs.get("allow_download", True)
    task = kwargs.get("task")
    if task is None and not isinstance(dataset, (TensorDict, FrameDataset)):
        task = resolve_dataset(dataset, allow_download=allow).task
    if isinstance(dataset, FrameDataset) or (task is not None and task.is_atari):
        return FrameReplayBuffer(dataset, **kwargs)
    return LaMoReplayBuffer(dataset, **kwargs)
