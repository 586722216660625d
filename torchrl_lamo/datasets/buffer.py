"""Ratio-subsampled offline data with the Decision-Transformer segment sampler.

:class:`LaMoReplayBuffer` is the data entry point of the library::

    from torchrl_lamo.datasets import LaMoReplayBuffer
    rb = LaMoReplayBuffer("hopper-medium", ratio=0.1, seed=0, context_len=20, batch_size=64)
    batch = rb.sample()   # TensorDict, batch_size=[64, 20]

It is built from ``torchrl.data`` parts: the kept transitions live in a
:class:`~torchrl.data.TensorStorage` (in memory, preprocessed: normalised
observations, scaled return-to-go; the full dataset stays memory-mapped in the loader cache), segments
are drawn by :class:`SegmentSampler` (a :class:`torchrl.data.replay_buffers.Sampler`)
and a :class:`~torchrl.data.ReplayBuffer` ties them together.

A sampled batch (``batch_size=[B, K]``) holds:

* ``"observation"``  float32 [B, K, obs_dim], normalised with :attr:`obs_loc` / :attr:`obs_scale`;
* ``"action"``       float32 [B, K, act_dim];
* ``"return_to_go"`` float32 [B, K, 1], undiscounted return-to-go / ``return_scale``;
* ``"timestep"``     int64   [B, K], step index in the episode, clamped to ``max_ep_len - 1``;
* ``"mask"``         bool    [B, K], True on real steps, False on left padding (padding values are 0).
"""
from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer

from .._utils.seeds import heldout_seed
from ..envs.tasks import Task
from .episodes import episode_column, heldout_episode_ids, keep_episodes, returns_to_go, subsample_episodes
from .holdout import HeldOutSet
from .loader import check_values, load_minari_tensordict
from .resolve import ResolvedDataset, resolve_dataset

__all__ = ["LaMoReplayBuffer", "SegmentSampler", "FullWindowSampler", "SegmentStorage", "SAMPLING_SCHEMES",
           "subsample_episodes"]

SAMPLE_KEYS = ("observation", "action", "return_to_go", "timestep")

from .samplers import (  # noqa: F401  (re-exported: the buffer's public names)
    SAMPLING_SCHEMES, ContextTooLongError, FullWindowSampler, SegmentSampler, SegmentStorage, check_sampling,
)


class LaMoReplayBuffer:
    """Offline data for LaMo: ratio subsampling + K-step segment sampling.

    How trajectories are kept and segments drawn is the ``sampling`` scheme
    (:data:`SAMPLING_SCHEMES`), by default the task's (``Task.sampling``: ``lamo-mujoco`` for the
    vector tasks, uniform whole trajectories and left-padded tails), recorded by :meth:`info`.

    Args:
        dataset: a dataset name (``"hopper-medium"``), a Minari id, a Minari dataset
            directory, or a TensorDict in the :mod:`~torchrl_lamo.datasets.loader` layout.
        ratio: fraction of whole trajectories kept, in (0, 1] (at least one is kept).
        seed: seeds the trajectory subsampling and the sampler's generator.
        context_len: ``K``, steps per segment.
        batch_size: ``B``, segments per :meth:`sample`.
        return_scale: return-to-go divisor (default: the task's, 1000 for MuJoCo).
        max_ep_len: timesteps are clamped to ``max_ep_len - 1`` (default: the task's).
        task: a :class:`~torchrl_lamo.envs.Task` when it cannot be inferred.
        allow_download: let name resolution try the Minari remote.
        sampling: a name of :data:`SAMPLING_SCHEMES` (default: the task's, else ``lamo-mujoco``).
        heldout_episodes: hold out this many of the trajectories *not* kept at ``ratio`` (seeded
            by their own stream; all that are left when fewer, none at ratio 1; never taken from
            the kept ones), for :meth:`heldout_batches` (:mod:`torchrl_lamo.datasets.holdout`).
        heldout_segments: the number of fixed K-step segments drawn once from them.

    Attributes:
        obs_loc, obs_scale: float32 [obs_dim] mean and std (+1e-6) of the kept observations.
        kept_episode_ids: the Minari episode ids kept (sorted list of ints).
        num_trajectories, num_transitions, obs_dim, act_dim.
        source_num_episodes, source_num_transitions: the size of the whole dataset before subsampling.
        episode_returns: float64 [num_trajectories] returns of the kept episodes.
        obs_shape: the shape of one observation (``(obs_dim,)`` here); num_actions: the number of
        discrete actions (``None``: continuous actions of ``act_dim`` dimensions); max_timestep:
        the largest (clamped) timestep of the kept data.
        return_mean, return_std, normalized_score (percent, D4RL reference).
        replay_buffer: the underlying :class:`torchrl.data.ReplayBuffer`.
        heldout: the :class:`~torchrl_lamo.datasets.holdout.HeldOutSet` (empty unless asked for).
        storage_data: the kept, preprocessed transitions (TensorDict [num_transitions]).
        resolved: the :class:`~torchrl_lamo.datasets.ResolvedDataset` the data were read from
            (``None`` for a buffer built from a TensorDict).
    """

    def __init__(
        self,
        dataset: str | os.PathLike | ResolvedDataset | TensorDict,
        ratio: float = 1.0,
        seed: int = 0,
        context_len: int = 20,
        batch_size: int = 64,
        return_scale: float | None = None,
        max_ep_len: int | None = None,
        task: Task | None = None,
        allow_download: bool = True,
        sampling: str | None = None,
        heldout_episodes: int = 0,
        heldout_segments: int = 256,
    ):
        if not isinstance(ratio, (int, float)) or isinstance(ratio, bool) or not (0.0 < float(ratio) <= 1.0):
            raise ValueError(f"ratio must be a number in (0, 1], got {ratio!r}")
        check_sampling(sampling)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if isinstance(dataset, TensorDict):
            data, self.dataset_id, self.source, self.resolved = dataset, "<tensordict>", "tensordict", None
            check_values(data, "<tensordict>")  # a dataset loaded by name was checked by the loader
        else:
            resolved: ResolvedDataset = resolve_dataset(dataset, allow_download=allow_download)
            data = load_minari_tensordict(resolved)
            self.resolved = resolved  # where the data were read: a TransitionSampler reads the same files
            self.dataset_id, self.source = resolved.dataset_id, resolved.source
            task = task or resolved.task
        self.task = task
        if return_scale is None:
            return_scale = task.return_scale if task is not None else 1000.0
        if max_ep_len is None:
            max_ep_len = task.max_ep_len if task is not None else 1000
        self.return_scale = float(return_scale)
        self.max_ep_len = int(max_ep_len)
        self.ratio, self.seed, self.context_len, self.batch_size = float(ratio), int(seed), int(context_len), int(batch_size)
        self.sampling = sampling or (task.sampling if task is not None else self.default_sampling)

        episode = episode_column(data)
        kept = self._keep(episode)
        self.kept_episode_ids = kept.ids
        self.source_num_episodes, self.source_num_transitions = kept.source_num_episodes, kept.source_num_transitions
        obs = torch.as_tensor(data["observation"][kept.index], dtype=torch.float32)
        self.obs_loc = obs.double().mean(0).float()
        self.obs_scale = (obs.double().std(0, unbiased=False) + 1e-6).float()
        self.storage_data, self.episode_returns = self._rows(data, kept, obs)
        self._sample_segments_of(kept)
        self.obs_dim = int(obs.shape[-1])
        self.act_dim = int(self.storage_data["action"].shape[-1])
        self.obs_shape = (self.obs_dim,)
        self._hold_out(data, episode, heldout_episodes, heldout_segments)

    num_actions: int | None = None  # continuous actions
    default_sampling = "lamo-mujoco"  # without a task

    def _keep(self, episode: torch.Tensor):
        """The kept episodes of the episode-id column ``episode``: the ratio draw of :attr:`sampling`."""
        return keep_episodes(episode, self.ratio, self.seed, by_length=self.sampling == "lamo-atari")

    def _rows(self, data, episodes, obs: torch.Tensor | None = None) -> tuple[TensorDict, torch.Tensor]:
        """``(rows, episode_returns)``: the preprocessed rows of ``episodes`` (a
        :class:`~torchrl_lamo.datasets.episodes.KeptEpisodes`) of the loader data, normalised with
        this buffer's statistics; ``obs``: their raw observations when already read."""
        idx = episodes.index
        if obs is None:
            obs = torch.as_tensor(data["observation"][idx], dtype=torch.float32)
        rtg, episode_returns = returns_to_go(torch.as_tensor(data["next", "reward"][idx]), episodes)
        rows = TensorDict({
            "observation": (obs - self.obs_loc) / self.obs_scale,
            "action": torch.as_tensor(data["action"][idx], dtype=torch.float32),
            "return_to_go": (rtg / self.return_scale).float().unsqueeze(-1),
            "timestep": torch.as_tensor(data["step"][idx]).long().clamp(max=self.max_ep_len - 1),
        }, batch_size=[idx.numel()])
        return rows, episode_returns

    def _hold_out(self, data, episode: torch.Tensor, count: int, segments: int) -> None:
        """:attr:`heldout`: ``count`` trajectories not kept, and their fixed segments
        (:mod:`torchrl_lamo.datasets.holdout`). Uses its own generators only: the kept data and
        the training sampler's stream are those of a buffer without it."""
        if count < 0 or segments < 1:
            raise ValueError(f"heldout_episodes must be >= 0 and heldout_segments >= 1, got {count}, {segments}")
        seed = heldout_seed(self.seed)
        ids = heldout_episode_ids(episode, self.kept_episode_ids, count, seed) if count else []
        left = self.source_num_episodes - self.num_trajectories
        note = (None if count == 0 or len(ids) == count else
                f"ratio {self.ratio:g} keeps {self.num_trajectories} of {self.source_num_episodes} trajectories: "
                + (f"only {left} left over, all held out" if ids else "none left over, nothing held out"))
        if not ids:
            self.heldout = HeldOutSet.empty(count, seed, self.context_len, note)
            return
        h = keep_episodes(episode, ids=ids)
        rows, _ = self._rows(data, h)
        sampler = SegmentSampler(h.starts, h.lengths, self.context_len, torch.Generator().manual_seed(seed))
        index, info = sampler.sample(None, segments)
        self.heldout = HeldOutSet(count, ids, seed, rows, index, info["mask"], note)

    def heldout_batches(self, batch_size: int | None = None):
        """The fixed held-out segments (:attr:`heldout`) in ``[b, K]`` TensorDicts of at most
        ``batch_size`` segments (default: the buffer's), keys as :meth:`sample`'s; none when the
        set is empty. Deterministic: the same batches at every call."""
        h = self.heldout
        if h.storage is None:
            return
        store, bs = SegmentStorage(h.storage), int(batch_size or self.batch_size)
        for i in range(0, h.num_segments, bs):
            yield self._segments(store.get(h.index[i:i + bs]), h.mask[i:i + bs].clone())

    def _sample_segments_of(self, kept) -> None:
        """The seeded segment sampler of :attr:`sampling` over the kept episodes of :attr:`storage_data`,
        in a ReplayBuffer."""
        self.generator = torch.Generator().manual_seed(self.seed)
        sampler_cls = FullWindowSampler if self.sampling == "lamo-atari" else SegmentSampler
        self.sampler = sampler_cls(kept.starts, kept.lengths, self.context_len, self.generator)
        self.replay_buffer = ReplayBuffer(storage=SegmentStorage(self.storage_data), sampler=self.sampler,
                                          batch_size=self.batch_size, collate_fn=lambda x: x)
        self.episode_lengths = kept.lengths

    @property
    def max_timestep(self) -> int:
        return int(self.storage_data["timestep"].max())

    # ------------------------------------------------------------------ sampling
    def sample(self, batch_size: int | None = None, return_info: bool = False):
        """A ``[B, K]`` TensorDict of segments (keys in the module docstring).

        With ``return_info=True`` also returns the sampler's info dict
        (``index`` [B, K] into :attr:`storage_data`, ``mask``, ``trajectory``
        (position among the kept trajectories) and ``start`` [B]).
        """
        data, info = self.replay_buffer.sample(batch_size or self.batch_size, return_info=True)
        td = self._segments(data, info["mask"])
        return (td, info) if return_info else td

    def _segments(self, data: TensorDict, mask: torch.Tensor) -> TensorDict:
        """The batch of gathered rows ``data`` [B, K] with ``mask``: padding zeroed (in place)."""
        out = {}
        pad = ~mask
        for key in SAMPLE_KEYS:
            v = data.get(key)
            out[key] = v.masked_fill_(pad.view(mask.shape + (1,) * (v.ndim - 2)), 0)
        out["mask"] = mask
        return TensorDict(out, batch_size=mask.shape)

    def __iter__(self):
        while True:
            yield self.sample()

    def state_dict(self) -> dict[str, Any]:
        """The sampler's RNG state (restore it to resume a run reproducibly)."""
        return {"generator": self.generator.get_state(), "seed": self.seed, "ratio": self.ratio}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generator.set_state(state_dict["generator"])

    # ------------------------------------------------------------------ info
    @property
    def num_trajectories(self) -> int:
        return len(self.kept_episode_ids)

    @property
    def num_transitions(self) -> int:
        return int(self.storage_data.shape[0])

    def __len__(self) -> int:
        return self.num_transitions

    @property
    def return_mean(self) -> float:
        return float(self.episode_returns.mean())

    @property
    def return_std(self) -> float:
        return float(self.episode_returns.std(unbiased=False))

    @property
    def normalized_score(self) -> float | None:
        """D4RL-normalised mean return (percent) of the kept episodes."""
        return float(self.task.normalized_score(self.return_mean)) if self.task is not None else None

    def info(self) -> dict:
        """A JSON-ready summary for results files."""
        return {
            "dataset": self.dataset_id,
            "source": self.source,
            "task": self.task.name if self.task is not None else None,
            "ratio": self.ratio,
            "seed": self.seed,
            "num_trajectories": self.num_trajectories,
            "num_transitions": self.num_transitions,
            "source_num_episodes": self.source_num_episodes,
            "source_num_transitions": self.source_num_transitions,
            "return_mean": self.return_mean,
            "return_std": self.return_std,
            "normalized_score": self.normalized_score,
            "return_scale": self.return_scale,
            "context_len": self.context_len,
            "sampling": self.sampling,
            "sampling_detail": SAMPLING_SCHEMES[self.sampling],
            "trajectories_shorter_than_context": int((self.episode_lengths < self.context_len).sum()),
            "kept_episode_ids": self.kept_episode_ids,
            "heldout": self.heldout.info(),
        }

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(dataset={self.dataset_id!r}, ratio={self.ratio}, seed={self.seed}, "
                f"trajectories={self.num_trajectories}, transitions={self.num_transitions}, "
                f"K={self.context_len}, B={self.batch_size})")
