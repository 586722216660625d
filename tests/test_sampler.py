"""Segment sampler: interface, padding/mask, length weighting, RTG, reproducibility, speed."""

import numpy as np
import pytest
import torch
from _tiny_minari import rollout_episodes, write_dataset
from tensordict import TensorDict

from torchrl_lamo.datasets import LaMoReplayBuffer, load_minari_tensordict


def synthetic_loader_td(lengths, obs_dim=3, act_dim=2, seed=0):
    """A TensorDict in the loader's layout (used where a big dataset is needed quickly)."""
    g = torch.Generator().manual_seed(seed)
    n = int(sum(lengths))
    ep = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    starts = torch.cumsum(torch.tensor(lengths), 0) - torch.tensor(lengths)
    step = torch.arange(n) - starts[ep]
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim, generator=g),
            "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
            "episode": ep,
            "step": step,
            "next": {"reward": torch.rand(n, 1, generator=g)},
        },
        batch_size=[n],
    )


@pytest.fixture
def tiny_rb(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    write_dataset(tmp_path / "minari", rollout_episodes())
    return LaMoReplayBuffer("hopper-medium", ratio=1.0, seed=0, context_len=20, batch_size=64, allow_download=False)


def test_interface(tiny_rb):
    b = tiny_rb.sample()
    assert b.batch_size == torch.Size([64, 20])
    assert set(b.keys()) == {"observation", "action", "return_to_go", "timestep", "mask"}
    assert b["observation"].shape == (64, 20, 11) and b["observation"].dtype == torch.float32
    assert b["action"].shape == (64, 20, 3) and b["action"].dtype == torch.float32
    assert b["return_to_go"].shape == (64, 20, 1) and b["return_to_go"].dtype == torch.float32
    assert b["timestep"].dtype == torch.int64 and b["mask"].dtype == torch.bool
    assert tiny_rb.obs_dim == 11 and tiny_rb.act_dim == 3
    assert tiny_rb.obs_loc.shape == (11,) and tiny_rb.obs_scale.shape == (11,)


def test_padding_mask_and_values_match_data(tiny_rb):
    raw = load_minari_tensordict("hopper-medium", allow_download=False)
    data, info = tiny_rb.replay_buffer.sample(256, return_info=True)
    b = tiny_rb.sample(256)
    m = b["mask"]
    # left padding only: once a step is real, all later ones are
    assert (m[:, 1:].int() >= m[:, :-1].int()).all() and m[:, -1].all()
    assert (b["observation"][~m] == 0).all() and (b["action"][~m] == 0).all()
    assert (b["return_to_go"][~m] == 0).all() and (b["timestep"][~m] == 0).all()
    assert (~m).any()  # short episodes force padding
    # valid steps are consecutive and equal the raw data, normalised
    t = b["timestep"]
    assert ((t[:, 1:] - t[:, :-1])[m[:, :-1]] == 1).all()
    idx = info["index"]
    mm = info["mask"]
    obs = raw["observation"][idx[mm]]
    np.testing.assert_allclose(data["observation"][mm].numpy(),
                               ((obs - tiny_rb.obs_loc) / tiny_rb.obs_scale).numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(data["action"][mm].numpy(), raw["action"][idx[mm]].numpy())


def test_length_weighting_uniform_start_and_rtg():
    lengths = [5, 20, 50, 125]
    rb = LaMoReplayBuffer(synthetic_loader_td(lengths), ratio=1.0, seed=1, context_len=8, batch_size=4000)
    counts = torch.zeros(len(lengths))
    start_hist = torch.zeros(125)
    for _ in range(10):
        _, info = rb.replay_buffer.sample(4000, return_info=True)
        counts += torch.bincount(info["trajectory"], minlength=len(lengths))
        last = info["trajectory"] == 3
        start_hist += torch.bincount(info["start"][last], minlength=125).float()
    p = torch.tensor(lengths, dtype=torch.float) / sum(lengths)
    freq = counts / counts.sum()
    assert torch.allclose(freq, p, atol=0.01)
    # start within a trajectory is uniform: each of 125 bins near its mean
    mean = start_hist.mean()
    assert (start_hist - mean).abs().max() < 5 * mean.sqrt()
    # RTG at an episode start equals the episode return / scale
    rew = synthetic_loader_td(lengths)["next", "reward"][:, 0].double()
    rets = torch.stack([s.sum() for s in torch.split(rew, lengths)])
    b, info = rb.sample(return_info=True)
    first = b["mask"].int().argmax(1)  # first real step of each row
    at_start = b["timestep"][torch.arange(4000), first] == 0
    assert at_start.sum() > 20
    got = b["return_to_go"][torch.arange(4000), first, 0][at_start]
    want = (rets / 1000.0)[info["trajectory"][at_start]].float()
    torch.testing.assert_close(got, want)
    # and every return-to-go is the sum of the remaining rewards of its episode
    row = int(torch.nonzero(at_start)[0])
    t = info["trajectory"][row]
    seg = b["return_to_go"][row, :, 0][b["mask"][row]]
    ep_rew = torch.split(rew, lengths)[t]
    ref = torch.flip(torch.cumsum(torch.flip(ep_rew, [0]), 0), [0])[: seg.numel()] / 1000.0
    torch.testing.assert_close(seg, ref.float())


def test_timestep_clamped():
    rb = LaMoReplayBuffer(synthetic_loader_td([30, 40]), ratio=1.0, context_len=10, batch_size=512, max_ep_len=12)
    b = rb.sample()
    assert b["timestep"].max() == 11
    assert rb.return_scale == 1000.0


def test_reproducible_and_resumable(tiny_rb):
    td = load_minari_tensordict("hopper-medium", allow_download=False)
    a = LaMoReplayBuffer(td, ratio=1.0, seed=5)
    b = LaMoReplayBuffer(td, ratio=1.0, seed=5)
    for _ in range(3):
        x, y = a.sample(), b.sample()
        assert all((x[k] == y[k]).all() for k in x.keys())
    state = a.state_dict()
    nxt = a.sample()
    c = LaMoReplayBuffer(td, ratio=1.0, seed=123)
    c.load_state_dict(state)
    z = c.sample()
    assert all((nxt[k] == z[k]).all() for k in nxt.keys())
    d = LaMoReplayBuffer(td, ratio=1.0, seed=6)
    assert not (d.sample()["timestep"] == a.sample()["timestep"]).all()


def test_1m_steps_segments_stay_inside_their_episode():
    """At D4RL scale (1M steps) every sampled segment is a window of one episode: timesteps
    consecutive where valid, padding only on the left. (Speed: benchmarks/sampler_speed.py.)"""
    rb = LaMoReplayBuffer(synthetic_loader_td([1000] * 1000, obs_dim=11, act_dim=3), ratio=1.0, seed=0,
                          context_len=20, batch_size=64)
    assert rb.num_transitions == 1_000_000
    for _ in range(5):
        b = rb.sample()
        t, m = b["timestep"], b["mask"].bool()
        assert (t[m] >= 0).all() and (t[m] < 1000).all()
        # valid steps are consecutive, and a valid step is never followed by padding
        both = m[:, 1:] & m[:, :-1]
        assert ((t[:, 1:] - t[:, :-1])[both] == 1).all()
        assert not (m[:, :-1] & ~m[:, 1:]).any()
