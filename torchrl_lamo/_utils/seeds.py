"""The seed plan: every random stream of the package derives its seed here, from the run's
``seed`` (and, for episodes, an index), so that no two streams share a seed.

| stream | seed | used by |
|---|---|---|
| training | ``seed`` | ratio subsampling, segment sampler, model init, dropout |
| language | ``seed + 12345`` | the order of language-corpus blocks |
| held-out | ``seed + 23456`` | which trajectories not kept at the ratio are held out, and their fixed segments |
| eval episodes | ``1e6 * (seed + 1) + round * episodes + j`` | reset seed of evaluation episode ``j`` of round ``round`` |
| behaviour: policy eval | ``10_000 + seed + i`` | the in-training evaluation of the SAC behaviour policy |
| behaviour: fresh | ``20_000 + seed + i`` | the card's fresh-seed check (never used to decide) |
| behaviour: final | ``30_000 + seed + i`` | the card's evaluation of a screened snapshot |
| behaviour: screening | ``50_000 + seed + i`` | screening of snapshots |
| behaviour: confirmation | ``10**12 + 10**7 * seed + frames + i`` | confirming an in-band evaluation at ``frames`` |
| data generation | ``seed`` of ``generate`` | reset seeds and action noise of the generated dataset |

Episode ``i`` of a behaviour stream uses base + ``i`` (``i < 10_000``, ``seed < 10_000``): the
bands ``[10k, 20k)``, ``[20k, 30k)``, ``[30k, 40k)``, ``[50k, 60k)`` never meet; evaluation
episodes start at 10^6; confirmation seeds start at 10^12 (before, ``40_000 + seed + frames``
ran into the screening band once ``frames >= 10_000``).
"""

from __future__ import annotations

__all__ = ["language_seed", "heldout_seed", "eval_episode_seed", "behaviour_seed", "BEHAVIOUR_STREAMS"]

LANGUAGE_OFFSET = 12_345
HELDOUT_OFFSET = 23_456  # above the language band [12_345, 22_345) for seeds < 10_000
BEHAVIOUR_STREAMS = {"policy_eval": 10_000, "fresh": 20_000, "final": 30_000, "screening": 50_000}
_CONFIRM_BASE = 10**12


def language_seed(seed: int) -> int:
    return int(seed) + LANGUAGE_OFFSET


def heldout_seed(seed: int) -> int:
    """Seed of the held-out trajectories' choice and of their fixed segments (its own stream:
    holding out never changes the training batches of a seed)."""
    return int(seed) + HELDOUT_OFFSET


def eval_episode_seed(seed: int, round_index: int, episodes: int, j: int = 0) -> int:
    """Reset seed of evaluation episode ``j`` of round ``round_index`` (``episodes`` per round);
    disjoint across rounds and training seeds (up to 10^6 episodes per seed)."""
    return 1_000_000 * (int(seed) + 1) + int(round_index) * int(episodes) + int(j)


def behaviour_seed(stream: str, seed: int, frames: int = 0) -> int:
    """First reset seed of a behaviour-policy evaluation stream (episode ``i`` adds ``i``)."""
    if stream == "confirmation":
        return _CONFIRM_BASE + 10**7 * int(seed) + int(frames)
    try:
        return BEHAVIOUR_STREAMS[stream] + int(seed)
    except KeyError:
        raise ValueError(f"unknown seed stream {stream!r}; known: {sorted(BEHAVIOUR_STREAMS) + ['confirmation']}") \
            from None
