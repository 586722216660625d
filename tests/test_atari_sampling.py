"""Each domain samples its data the way its reference code does (docs/atari.md, "Sampling").

``lamo-atari`` (LaMo's Atari buffer): the ratio keeps whole trajectories drawn with probability
proportional to their length, without replacement; segments are full K-step windows inside one
trajectory. ``lamo-mujoco`` (LaMo's D4RL code) keeps its uniform draw and left-padded tails.
Synthetic frame datasets, written here; no env, no Minari.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_lamo.datasets import FrameReplayBuffer, LaMoReplayBuffer, data_fingerprint
from torchrl_lamo.datasets.buffer import SAMPLING_SCHEMES, ContextTooLongError
from torchrl_lamo.datasets.episodes import keep_episodes, subsample_episodes
from torchrl_lamo.datasets.frame_buffer import FrameDataset
from torchrl_lamo.envs.tasks import get_task
from torchrl_lamo.trainer.config import UsageError

LENGTHS = [5, 40, 12, 90, 3, 60, 25, 7, 120, 33]  # three shorter than K = 8


def frame_dataset(lengths=LENGTHS, seed=0) -> FrameDataset:
    """Episodes of the given lengths; frame f holds the value f % 251 (so a stack can be traced)."""
    lengths = np.asarray(lengths)
    n_frames = int(lengths.sum() + lengths.size)
    frames = torch.from_numpy((np.arange(n_frames) % 251).astype(np.uint8)[:, None, None].repeat(84, 1).repeat(84, 2))
    first = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
    n = int(lengths.sum())
    rng = np.random.default_rng(seed)
    td = TensorDict({
        "frame_index": torch.from_numpy(np.concatenate([f + np.arange(L) for f, L in zip(first, lengths)])),
        "first_frame": torch.from_numpy(np.repeat(first, lengths)),
        "action": torch.from_numpy(rng.integers(0, 4, n)),
        "episode": torch.from_numpy(np.repeat(np.arange(lengths.size) + 100, lengths)),  # ids 100..
        "step": torch.from_numpy(np.concatenate([np.arange(L) for L in lengths])),
        "next": {"reward": torch.from_numpy(rng.integers(0, 3, (n, 1)).astype(np.float32))},
    }, batch_size=[n])
    return FrameDataset(frames, td, 4, "synthetic")


def test_each_task_names_its_reference_scheme_and_the_record_says_which_ran():
    assert {get_task(t).sampling for t in ("breakout", "pong", "qbert")} == {"lamo-atari"}
    assert {get_task(t).sampling for t in ("hopper", "walker2d", "reacher2d", "kitchen-partial")} == {"lamo-mujoco"}
    rb = FrameReplayBuffer(frame_dataset(), context_len=8, batch_size=4)
    info = rb.info()
    assert info["sampling"] == "lamo-atari" and info["sampling_detail"] == SAMPLING_SCHEMES["lamo-atari"]
    assert info["trajectories_shorter_than_context"] == 3
    mujoco = FrameReplayBuffer(frame_dataset(), context_len=8, batch_size=4, sampling="lamo-mujoco")
    assert mujoco.info()["sampling"] == "lamo-mujoco"
    with pytest.raises(UsageError, match="unknown sampling scheme 'uniform'.*lamo-mujoco, lamo-atari"):
        FrameReplayBuffer(frame_dataset(), sampling="uniform")


def test_ratio_draw_is_torch_multinomial_without_replacement_on_the_lengths():
    """The kept episodes are exactly the weighted draw without replacement of the same generator."""
    episode = torch.from_numpy(np.repeat(np.arange(len(LENGTHS)) + 100, LENGTHS))
    for seed in range(5):
        want = torch.multinomial(torch.tensor(LENGTHS, dtype=torch.float64), 4, replacement=False,
                                 generator=torch.Generator().manual_seed(seed)).sort().values
        kept = keep_episodes(episode, 0.4, seed, by_length=True)
        assert kept.ids == [100 + int(i) for i in want]
        assert kept.lengths.tolist() == [LENGTHS[int(i)] for i in want]
        rb = FrameReplayBuffer(frame_dataset(), ratio=0.4, seed=seed, context_len=8)
        assert rb.kept_episode_ids == kept.ids and rb.num_transitions == int(kept.lengths.sum())


def test_ratio_selection_probability_is_proportional_to_length():
    """One episode of four kept: its frequency over 4,000 seeds against length / total (chi-square,
    df 3, p = 0.001 threshold 16.27); a uniform draw on the same seeds is far from it."""
    lengths = torch.tensor([10.0, 20.0, 30.0, 40.0])
    seeds = range(4000)
    weighted = np.bincount([int(subsample_episodes(4, 0.25, s, weights=lengths)[0]) for s in seeds], minlength=4)
    uniform = np.bincount([int(subsample_episodes(4, 0.25, s)[0]) for s in seeds], minlength=4)
    expected = 4000 * lengths.numpy() / lengths.sum().item()
    chi2 = lambda counts: float(((counts - expected) ** 2 / expected).sum())  # noqa: E731
    assert chi2(weighted) < 16.27
    assert chi2(uniform) > 100


def test_ratio_draw_has_no_duplicates_and_keeps_the_ratio_count():
    episode = torch.from_numpy(np.repeat(np.arange(len(LENGTHS)), LENGTHS))
    for seed in range(50):
        for ratio in (0.1, 0.5, 0.9):
            kept = keep_episodes(episode, ratio, seed, by_length=True)
            assert len(set(kept.ids)) == len(kept.ids) == max(1, int(ratio * len(LENGTHS) + 1e-9))
            assert kept.ids == sorted(kept.ids)
    assert keep_episodes(episode, 1.0, 3, by_length=True).ids == list(range(len(LENGTHS)))


def test_every_window_is_a_full_k_step_window_inside_one_trajectory():
    K = 8
    fd = frame_dataset()
    rb = FrameReplayBuffer(fd, context_len=K, batch_size=512, seed=3)
    lengths = rb.episode_lengths
    starts_seen = {i: set() for i in range(len(LENGTHS))}
    for _ in range(20):
        batch, info = rb.sample(return_info=True)
        assert bool(batch["mask"].all())
        traj, start = info["trajectory"], info["start"]
        assert bool((lengths[traj] >= K).all())  # trajectories of 5, 3 and 7 steps are never drawn
        assert bool((start >= 0).all()) and bool((start + K <= lengths[traj]).all())
        # the storage rows are K consecutive steps of that trajectory
        step = rb.storage_data["timestep"]
        rows = torch.cumsum(lengths, 0)[traj] - lengths[traj] + start
        for b in range(0, 512, 7):
            want = torch.arange(int(rows[b]), int(rows[b]) + K)
            assert torch.equal(batch["timestep"][b], step[want])
            assert torch.equal(batch["timestep"][b], torch.arange(int(start[b]), int(start[b]) + K))
            # the newest frame of each stack is the step's own frame (value frame_index % 251)
            fi = rb.storage_data["frame_index"][want]
            assert torch.equal(batch["observation"][b, :, -1, 0, 0].long(), fi % 251)
        for t, s in zip(traj.tolist(), start.tolist()):
            starts_seen[t].add(s)
    for t, L in enumerate(LENGTHS):  # every full window is reachable, the last one included
        assert starts_seen[t] == (set(range(L - K + 1)) if L >= K else set())


def test_window_trajectory_is_length_weighted_among_those_holding_a_window():
    K = 8
    rb = FrameReplayBuffer(frame_dataset(), context_len=K, batch_size=4096, seed=0)
    traj = torch.cat([rb.sample(return_info=True)[1]["trajectory"] for _ in range(5)])
    counts = np.bincount(traj.numpy(), minlength=len(LENGTHS))
    L = np.asarray(LENGTHS, dtype=float)
    p = np.where(L >= K, L, 0) / L[L >= K].sum()
    ok = p > 0
    expected = counts.sum() * p[ok]
    assert counts[~ok].sum() == 0
    assert float(((counts[ok] - expected) ** 2 / expected).sum()) < 22.46  # df 6, p = 0.001


def test_sampling_is_seeded_and_reproducible():
    a = FrameReplayBuffer(frame_dataset(), ratio=0.5, seed=11, context_len=8, batch_size=32)
    b = FrameReplayBuffer(frame_dataset(), ratio=0.5, seed=11, context_len=8, batch_size=32)
    c = FrameReplayBuffer(frame_dataset(), ratio=0.5, seed=12, context_len=8, batch_size=32)
    assert a.kept_episode_ids == b.kept_episode_ids
    for _ in range(3):
        x, y = a.sample(), b.sample()
        assert all(torch.equal(x[k], y[k]) for k in ("observation", "action", "return_to_go", "timestep"))
    assert a.kept_episode_ids != c.kept_episode_ids or not torch.equal(a.sample()["timestep"], c.sample()["timestep"])
    state = a.state_dict()  # resume: the sampler continues from its generator state
    nxt = a.sample()["timestep"]
    a.load_state_dict(state)
    assert torch.equal(a.sample()["timestep"], nxt)


def test_context_longer_than_every_kept_trajectory_is_a_one_line_error():
    with pytest.raises(ContextTooLongError, match=r"context_len 200 is longer than every kept trajectory \(the "
                                                  r"longest has 120 steps\).*--context-len"):
        FrameReplayBuffer(frame_dataset(), context_len=200)
    assert issubclass(ContextTooLongError, UsageError)


def test_mujoco_scheme_is_unchanged_uniform_draw_and_padded_tails():
    lengths = [30, 4, 50, 9, 70, 15]
    n = sum(lengths)
    td = TensorDict({"observation": torch.randn(n, 3), "action": torch.rand(n, 2),
                     "episode": torch.from_numpy(np.repeat(np.arange(6), lengths)),
                     "step": torch.from_numpy(np.concatenate([np.arange(L) for L in lengths])),
                     "next": {"reward": torch.rand(n, 1)}}, batch_size=[n])
    rb = LaMoReplayBuffer(td, ratio=0.5, seed=4, context_len=20, batch_size=256)
    assert rb.sampling == "lamo-mujoco"
    want = torch.randperm(6, generator=torch.Generator().manual_seed(4))[:3].sort().values.tolist()
    assert rb.kept_episode_ids == want
    batch = rb.sample()
    assert not bool(batch["mask"].all())  # left-padded tails remain
    first_real = batch["mask"].int().argmax(1)
    assert bool((batch["mask"].int().cumsum(1)[torch.arange(256), first_real] == 1).all())
    # the fingerprint of a lamo-atari buffer differs from that of the same data sampled the MuJoCo way
    fd = frame_dataset()
    assert data_fingerprint(FrameReplayBuffer(fd, context_len=8)) != data_fingerprint(
        FrameReplayBuffer(fd, context_len=8, sampling="lamo-mujoco"))
