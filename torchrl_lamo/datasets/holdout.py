"""A fixed, seeded held-out set of whole trajectories beside a ratio-subsampled buffer.

At ratio 0.01, 99% of a dataset's trajectories are never trained on. :class:`HeldOutSet` holds
``count`` of them, drawn with their own seed stream
(:func:`~torchrl_lamo._utils.seeds.heldout_seed`) from the trajectories *not* kept at the ratio,
so they are disjoint from the training data by construction and holding them out never changes
what a seed trains on (the kept set, its sampler stream and the data fingerprint are those of a
buffer without them). At ratio 1 nothing is left over: the set is empty and says so (``note``);
trajectories are never taken out of the training data to make one.

The held-out rows are preprocessed as the kept ones (observations normalised with the *kept*
data's statistics, return-to-go scaled, timesteps clamped: what the model sees in training).
Their segments are a fixed sample drawn once, with the same seed stream, by the training
sampler's scheme (trajectory length-weighted, start uniform, left-padded to ``K``,
:class:`~torchrl_lamo.datasets.SegmentSampler`): every evaluation scores the same segments, so
the held-out loss estimates the training objective on unseen trajectories, and its changes
between evaluations are the model's, not the sample's.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

__all__ = ["HeldOutSet", "SEGMENT_SCHEME"]

SEGMENT_SCHEME = ("a fixed sample drawn once from the seed: trajectory length-weighted, start uniform, "
                  "left-padded to K (the training sampler's scheme); the same segments at every evaluation")


@dataclass(frozen=True)
class HeldOutSet:
    """Held-out trajectories of a buffer and their fixed segments.

    ``requested``: how many were asked for; ``episode_ids``: the Minari ids held out (storage
    order; fewer than requested when fewer are left over, none at ratio 1); ``seed``: the seed of
    their choice and of the segments; ``storage``: their preprocessed rows (TensorDict [N], or
    ``None`` when empty); ``index`` / ``mask`` [S, K]: the fixed segments (rows of ``storage``,
    True on real steps); ``note``: why the set is smaller than requested, else ``None``.
    """

    requested: int
    episode_ids: list[int]
    seed: int
    storage: TensorDict | None
    index: torch.Tensor
    mask: torch.Tensor
    note: str | None = None

    @classmethod
    def empty(cls, requested: int, seed: int, context_len: int, note: str | None) -> "HeldOutSet":
        z = torch.zeros(0, context_len, dtype=torch.long)
        return cls(int(requested), [], int(seed), None, z, z.bool(), note)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ids)

    @property
    def num_segments(self) -> int:
        return int(self.index.shape[0])

    @property
    def positions(self) -> int:
        """Valid (unpadded) steps over all segments: the count the held-out loss averages over."""
        return int(self.mask.sum())

    def info(self) -> dict:
        """A JSON-ready record (``results.json``'s ``dataset.heldout``)."""
        return {
            "requested_episodes": self.requested,
            "episodes": self.num_episodes,
            "episode_ids": list(self.episode_ids),
            "num_transitions": int(self.storage.shape[0]) if self.storage is not None else 0,
            "drawn_from": "the trajectories not kept at this ratio (disjoint from kept_episode_ids)",
            "seed": self.seed,
            "seed_rule": "seed + 23456 (torchrl_lamo.utils.heldout_seed)",
            "segments": self.num_segments,
            "segment_scheme": SEGMENT_SCHEME,
            "positions": self.positions,
            "note": self.note,
        }
