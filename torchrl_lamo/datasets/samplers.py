"""The segment samplers of the offline buffers, one per data-sampling scheme.

:class:`SegmentSampler` (LaMo's D4RL / the Decision Transformer's gym sampler: a trajectory in
proportion to its length, a start uniform in it, the tail left-padded) and
:class:`FullWindowSampler` (LaMo's Atari buffer: full K-step windows only) are
:class:`torchrl.data.replay_buffers.Sampler` s over a :class:`SegmentStorage`; ``SAMPLING_SCHEMES``
names them as the buffers' records do.
"""
from __future__ import annotations

import os
from typing import Any

import torch
from torchrl.data import TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from .._utils.errors import UsageError
from .._utils.io import atomic_torch_save
from .errors import DatasetCorruptError, safe_torch_load

__all__ = ["SAMPLING_SCHEMES", "ContextTooLongError", "SegmentSampler", "FullWindowSampler", "SegmentStorage",
           "check_sampling"]

SAMPLING_SCHEMES = {
    "lamo-mujoco": "ratio: whole trajectories drawn uniformly without replacement; segments: a trajectory "
                   "with probability proportional to its length, a start uniform in it, the tail left-padded "
                   "(LaMo's D4RL code, the Decision Transformer's gym sampler)",
    "lamo-atari": "ratio: whole trajectories drawn with probability proportional to their length, without "
                  "replacement; segments: a trajectory of at least K steps with probability proportional to its "
                  "length, then one of its full K-step windows uniformly; shorter trajectories are kept but "
                  "never sampled (LaMo's Atari buffer)",
}
"""The data-sampling schemes, by the name a buffer's :meth:`~LaMoReplayBuffer.info` records
(``Task.sampling`` names each task's: its reference code's)."""


class ContextTooLongError(UsageError):
    """``lamo-atari`` sampling: no kept trajectory holds a full ``K``-step window."""


class SegmentSampler(Sampler):
    """Draws ``K``-step segments the way LaMo's MuJoCo (D4RL) code and the DT gym code do
    (the ``lamo-mujoco`` scheme; LaMo's Atari code draws full windows: :class:`FullWindowSampler`).

    A trajectory is chosen with probability proportional to its length and a start
    step ``s`` uniformly in it; the segment is steps ``s .. min(s + K, len) - 1``,
    left-padded to ``K``. Both draws come from one uniform draw over all stored
    transitions (its trajectory is length-weighted, its offset uniform within it),
    fully vectorised. :meth:`sample` returns a ``[B, K]`` index (padding positions
    point at the trajectory's first step) and ``info["mask"]``.

    Args:
        episode_starts: LongTensor [E], first storage index of each trajectory.
        episode_lengths: LongTensor [E].
        context_len: ``K``.
        generator: the torch generator used for every draw.
    """

    requires_shared_state = False

    def __init__(self, episode_starts: torch.Tensor, episode_lengths: torch.Tensor, context_len: int,
                 generator: torch.Generator):
        if context_len < 1:
            raise ValueError(f"context_len must be >= 1, got {context_len}")
        self.starts = episode_starts.long()
        self.lengths = episode_lengths.long()
        self.ends = torch.cumsum(self.lengths, 0)  # exclusive end in the concatenated order
        self.offsets = self.ends - self.lengths
        self.total = int(self.ends[-1])
        self.K = int(context_len)
        self.generator = generator
        self._arange = torch.arange(self.K)

    def sample(self, storage, batch_size: int):
        u = torch.randint(self.total, (batch_size,), generator=self.generator)
        traj = torch.searchsorted(self.ends, u, right=True)
        si = u - self.offsets[traj]
        tlen = torch.clamp(self.lengths[traj] - si, max=self.K)
        pos = self._arange.unsqueeze(0) - (self.K - tlen).unsqueeze(1)  # [B, K], < 0 on padding
        mask = pos >= 0
        index = (self.starts[traj] + si).unsqueeze(1) + pos.clamp(min=0)
        return index, {"mask": mask, "trajectory": traj, "start": si}

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generator.set_state(state_dict["generator"])

    def _empty(self):
        pass

    def dumps(self, path):
        atomic_torch_save(self.state_dict(), os.path.join(path, "segment_sampler.pt"))

    def loads(self, path):
        f = os.path.join(path, "segment_sampler.pt")
        fix = "delete it (or its folder) to start the sampler from its seed"
        state = safe_torch_load(f, "segment sampler state", fix)
        try:
            self.load_state_dict(state)
        except Exception as err:
            raise DatasetCorruptError(f"could not restore the segment sampler state {f} (it holds no valid "
                                      f"generator state); {fix}") from err


class FullWindowSampler(SegmentSampler):
    """Full ``K``-step windows, as LaMo's Atari buffer draws them (the ``lamo-atari`` scheme).

    A trajectory of at least ``K`` steps is chosen with probability proportional to its length
    (one uniform draw over their transitions), then a start ``s`` uniformly in ``0 .. len - K``:
    the segment is steps ``s .. s + K - 1`` of that trajectory, never padded (``mask`` all True).
    Trajectories shorter than ``K`` are never drawn (the reference right-pads them instead; here a
    batch never holds padding). The reference's start is ``floor(u * (len - K))``, which never
    draws the last window (``s = len - K``) and so never trains on a trajectory's last step; this
    sampler includes it. Same arguments as :class:`SegmentSampler`.
    """

    def __init__(self, episode_starts: torch.Tensor, episode_lengths: torch.Tensor, context_len: int,
                 generator: torch.Generator):
        super().__init__(episode_starts, episode_lengths, context_len, generator)
        self.eligible = torch.nonzero(self.lengths >= self.K).squeeze(1)
        if self.eligible.numel() == 0:
            raise ContextTooLongError(
                f"context_len {self.K} is longer than every kept trajectory (the longest has "
                f"{int(self.lengths.max())} steps), so the lamo-atari sampling has no full window to draw; "
                "lower --context-len or keep more trajectories (--ratio)")
        self.num_short = int(self.lengths.numel() - self.eligible.numel())
        self.eligible_ends = torch.cumsum(self.lengths[self.eligible], 0)
        self.eligible_total = int(self.eligible_ends[-1])

    def sample(self, storage, batch_size: int):
        u = torch.randint(self.eligible_total, (batch_size,), generator=self.generator)
        traj = self.eligible[torch.searchsorted(self.eligible_ends, u, right=True)]
        windows = self.lengths[traj] - self.K + 1
        si = (torch.rand(batch_size, generator=self.generator, dtype=torch.float64) * windows).long()
        index = (self.starts[traj] + si).unsqueeze(1) + self._arange
        mask = torch.ones(batch_size, self.K, dtype=torch.bool)
        return index, {"mask": mask, "trajectory": traj, "start": si}


class SegmentStorage(TensorStorage):
    """A :class:`~torchrl.data.TensorStorage` whose ``get`` gathers with ``index_select``.

    Advanced indexing of a large ``[N, d]`` tensor by a ``[B, K]`` index is slow on a
    multi-threaded CPU build when cores are busy (measured: ~8 ms vs 0.01 ms for
    ``index_select`` on 1M x 11 with 2 threads); this gathers every leaf with one
    ``index_select`` on the flattened index and reshapes to ``[B, K, ...]``.
    """

    def get(self, index):
        if isinstance(index, torch.Tensor) and index.ndim >= 1 and index.dtype == torch.long:
            flat = index.reshape(-1)
            shape = index.shape
            return self._storage.apply(
                lambda t: t.index_select(0, flat).view(*shape, *t.shape[1:]), batch_size=shape
            )
        return super().get(index)


def check_sampling(sampling: str | None) -> None:
    if sampling is not None and sampling not in SAMPLING_SCHEMES:
        raise UsageError(f"unknown sampling scheme {sampling!r}; use one of {', '.join(SAMPLING_SCHEMES)} "
                         "(or leave it out for the task's own)")
