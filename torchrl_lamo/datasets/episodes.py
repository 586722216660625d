"""Episode boundaries, kept-episode selection and return-to-go: the one implementation that
:class:`~torchrl_lamo.datasets.LaMoReplayBuffer`, :class:`~torchrl_lamo.datasets.FrameReplayBuffer`
and :class:`~torchrl_lamo.datasets.TransitionSampler` share.

The loader stores episodes contiguously, step 0 first, so an episode is a run of equal
``episode`` ids. :func:`keep_episodes` picks whole episodes (a seeded fraction, uniformly or
length-weighted, or given ids)
and returns the rows to gather; :func:`returns_to_go` sums each kept episode's rewards from
``t`` to its end.

Why not torchrl's ``Reward2GoTransform``: it is an inverse transform that runs when data are
written into a buffer, while these buffers are built once from loaded data; and its per-step
sums differ from the prefix-sum form here in the last bits of float64 (measured: up to 7e-11
on 15k rows of random rewards), so the stored float32 return-to-go could round differently and
change the sampled batches of a seed. The prefix sums also give the episode returns at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["KeptEpisodes", "episode_column", "heldout_episode_ids", "keep_episodes", "returns_to_go",
           "subsample_episodes"]


def episode_column(data) -> torch.Tensor:
    """The ``episode`` id column of a loader TensorDict as a flat tensor (memory-mapped or not)."""
    episode = data["episode"]
    return torch.as_tensor(episode.as_tensor() if hasattr(episode, "as_tensor") else episode).reshape(-1)


def subsample_episodes(num_episodes: int, ratio: float, seed: int,
                       weights: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (sorted) of a seeded random fraction ``ratio`` of ``num_episodes``
    whole trajectories: ``max(1, floor(ratio * num_episodes))`` of them.

    ``weights=None``: uniformly, without replacement (``randperm``; LaMo's MuJoCo script,
    ``random.sample``). ``weights`` [num_episodes] (the lengths, for LaMo's Atari buffer): drawn
    one after another with probability proportional to the weights of those not yet drawn, without
    replacement (``torch.multinomial(weights, n, replacement=False)``, the scheme of numpy's
    ``choice(p=..., replace=False)`` that the Atari reference calls)."""
    if not isinstance(ratio, (int, float)) or isinstance(ratio, bool) or not (0.0 < float(ratio) <= 1.0):
        raise ValueError(f"ratio must be a number in (0, 1], got {ratio!r}")
    if num_episodes < 1:
        raise ValueError("the dataset holds no episodes")
    n_keep = max(1, int(float(ratio) * num_episodes + 1e-9))
    if n_keep >= num_episodes:
        return torch.arange(num_episodes)
    g = torch.Generator().manual_seed(int(seed))
    if weights is None:
        return torch.randperm(num_episodes, generator=g)[:n_keep].sort().values
    weights = torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
    if weights.numel() != num_episodes or not bool((weights > 0).all()):
        raise ValueError(f"weights must be {num_episodes} positive numbers")
    return torch.multinomial(weights, n_keep, replacement=False, generator=g).sort().values


@dataclass(frozen=True)
class KeptEpisodes:
    """Whole episodes kept from a source of ``source_num_transitions`` rows.

    ``index`` [N]: the source rows of the kept episodes, concatenated in order; ``starts`` /
    ``lengths`` [E]: each kept episode's first row and length in that concatenation;
    ``episode_of`` [N]: the kept-episode position of each row; ``ids``: the kept episode ids.
    """

    index: torch.Tensor
    starts: torch.Tensor
    lengths: torch.Tensor
    episode_of: torch.Tensor
    ids: list[int]
    source_num_episodes: int
    source_num_transitions: int


def keep_episodes(episode: torch.Tensor, ratio: float = 1.0, seed: int = 0,
                  ids: list[int] | None = None, by_length: bool = False) -> KeptEpisodes:
    """The episodes of the id column ``episode`` kept by :func:`subsample_episodes` (``ratio``,
    ``seed``; uniformly, or with probability proportional to their lengths when ``by_length``),
    or exactly those with the given ``ids`` (in that order)."""
    n = episode.shape[0]
    change = torch.ones(n, dtype=torch.bool)
    change[1:] = episode[1:] != episode[:-1]
    all_starts = torch.nonzero(change).squeeze(1)
    all_lengths = torch.diff(torch.cat([all_starts, torch.tensor([n])]))
    all_ids = episode[all_starts]
    if ids is None:
        keep = subsample_episodes(all_starts.numel(), ratio, seed, weights=all_lengths if by_length else None)
    else:
        position = {int(e): i for i, e in enumerate(all_ids.tolist())}
        if len(position) != all_starts.numel():
            raise ValueError("the dataset's episodes are not stored contiguously (an episode id appears twice)")
        try:
            keep = torch.tensor([position[e] for e in ids], dtype=torch.long)
        except KeyError as err:
            raise ValueError(f"episode {err.args[0]} kept by the buffer is not in this dataset; pass the dataset "
                             "the buffer was built from") from None
    starts, lengths = all_starts[keep], all_lengths[keep]
    episode_of = torch.repeat_interleave(torch.arange(keep.numel()), lengths)
    new_starts = torch.cumsum(lengths, 0) - lengths
    index = starts[episode_of] + (torch.arange(episode_of.numel()) - new_starts[episode_of])
    return KeptEpisodes(index, new_starts, lengths, episode_of, [int(i) for i in all_ids[keep]],
                        int(all_starts.numel()), int(n))


def heldout_episode_ids(episode: torch.Tensor, kept_ids: list[int], count: int, seed: int) -> list[int]:
    """Ids (in storage order) of ``count`` whole episodes of the id column ``episode`` drawn,
    seeded by ``seed``, from those *not* in ``kept_ids``: all of them when fewer are left, none
    when every episode is kept (ratio 1). Disjoint from the kept episodes by construction."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    change = torch.ones(episode.shape[0], dtype=torch.bool)
    change[1:] = episode[1:] != episode[:-1]
    kept = set(int(i) for i in kept_ids)
    rest = [int(e) for e in episode[change].tolist() if int(e) not in kept]
    if count >= len(rest):
        return rest
    g = torch.Generator().manual_seed(int(seed))
    chosen = torch.randperm(len(rest), generator=g)[:count].sort().values
    return [rest[i] for i in chosen.tolist()]


def returns_to_go(reward: torch.Tensor, kept: KeptEpisodes) -> tuple[torch.Tensor, torch.Tensor]:
    """``(return_to_go [N], episode_returns [E])`` in float64 of the kept rows' rewards ``reward``
    [N] (undiscounted: the sum of rewards from ``t`` to the episode's end)."""
    rew = reward.reshape(-1).double()
    csum = torch.cumsum(rew, 0)
    ep_total_end = csum[kept.starts + kept.lengths - 1]
    rtg = ep_total_end[kept.episode_of] - csum + rew
    episode_returns = ep_total_end - torch.cat([torch.zeros(1, dtype=torch.float64), csum])[kept.starts]
    return rtg, episode_returns
