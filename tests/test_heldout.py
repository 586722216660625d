"""The held-out action loss: a seeded set of trajectories not kept at the ratio, its fixed
segments, the loss of any action-predicting TensorDict policy on them, and what a run records.

References: the raw Minari episodes (``minari.load_dataset``) for the held-out rows, and plain
Python loops over the elements for the loss.
"""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import DATASET_ID, load_example  # noqa: E402

from torchrl_lamo.datasets import LaMoReplayBuffer  # noqa: E402
from torchrl_lamo.datasets.fingerprint import data_fingerprint  # noqa: E402
from torchrl_lamo.datasets.frame_buffer import FrameDataset, FrameReplayBuffer  # noqa: E402
from torchrl_lamo.evaluation import heldout_action_loss  # noqa: E402
from torchrl_lamo.utils import heldout_seed  # noqa: E402

SMOKE = ["--preset", "smoke", "--threads", "1", "--no-progress"]


def _buffer(ratio=0.5, seed=1, **kw):
    return LaMoReplayBuffer(DATASET_ID, ratio=ratio, seed=seed, context_len=5, batch_size=4, allow_download=False,
                            **kw)


# ---------------------------------------------------------------------- the held-out set
def test_heldout_is_disjoint_seeded_and_leaves_training_unchanged(data_root):
    rb = _buffer(heldout_episodes=2, heldout_segments=16)
    h = rb.heldout
    assert h.num_episodes == 2 and not set(h.episode_ids) & set(rb.kept_episode_ids)
    assert set(h.episode_ids) <= set(range(rb.source_num_episodes)) and h.seed == heldout_seed(1)
    again = _buffer(heldout_episodes=2, heldout_segments=16)
    assert again.heldout.episode_ids == h.episode_ids
    assert torch.equal(again.heldout.index, h.index) and torch.equal(again.heldout.mask, h.mask)
    # Same batches at every call (deterministic), and none of the training stream is drawn.
    first, second = list(rb.heldout_batches(5)), list(rb.heldout_batches(5))
    assert len(first) == 4 and all((a == b).all() for a, b in zip(first, second))
    plain = _buffer(heldout_episodes=0)
    assert plain.heldout.num_episodes == 0 and list(plain.heldout_batches()) == []
    assert data_fingerprint(plain) == data_fingerprint(rb) and plain.kept_episode_ids == rb.kept_episode_ids
    assert (plain.sample() == rb.sample()).all()
    # Other seeds draw other held-out sets (6 episodes: not all of them can agree with seed 1's).
    assert any(_buffer(seed=s, heldout_episodes=2).heldout.episode_ids != h.episode_ids for s in range(2, 6))


def test_heldout_smaller_than_asked_or_empty_says_so(data_root):
    rb = _buffer(heldout_episodes=10)
    assert sorted(rb.heldout.episode_ids + rb.kept_episode_ids) == list(range(6))  # every one left over
    assert "only 3 left over" in rb.heldout.note and rb.info()["heldout"]["requested_episodes"] == 10
    full = _buffer(ratio=1.0, heldout_episodes=10)
    info = full.info()["heldout"]
    assert info["episodes"] == 0 and info["positions"] == 0 and "nothing held out" in info["note"]
    with pytest.raises(ValueError, match="heldout"):
        _buffer(heldout_episodes=-1)


def test_heldout_rows_are_the_datasets_episodes(data_root):
    import minari

    rb = _buffer(heldout_episodes=2, heldout_segments=64)
    ds = minari.load_dataset(DATASET_ID)
    episodes = {ep.id: ep for ep in ds.iterate_episodes()}
    obs = np.concatenate([episodes[i].observations[:-1] for i in rb.heldout.episode_ids])
    act = np.concatenate([episodes[i].actions for i in rb.heldout.episode_ids])
    store = rb.heldout.storage
    expect = (torch.as_tensor(obs, dtype=torch.float32) - rb.obs_loc) / rb.obs_scale  # the kept data's statistics
    torch.testing.assert_close(store["observation"], expect)
    torch.testing.assert_close(store["action"], torch.as_tensor(act, dtype=torch.float32))
    # Segments: left-padded (padding first), contiguous steps of one episode, zeros on padding.
    K = rb.context_len
    for b in rb.heldout_batches(64):
        for m, t in zip(b["mask"], b["timestep"]):
            n = int(m.sum())
            assert m.tolist() == [False] * (K - n) + [True] * n
            assert (torch.diff(t[K - n:]) == 1).all() and (t[:K - n] == 0).all()
        assert (b["action"][~b["mask"]] == 0).all()
    assert rb.heldout.positions == int(rb.heldout.mask.sum()) > 0


def test_frame_buffer_holds_out_stacked_frames():
    """FrameReplayBuffer: the held-out batches stack the held-out episodes' own frames."""
    g = torch.Generator().manual_seed(0)
    lengths = [7, 5, 9, 6]
    frames = torch.randint(0, 256, (sum(lengths) + len(lengths), 84, 84), dtype=torch.uint8, generator=g)
    fi, first, ep, step, f = [], [], [], [], 0
    for e, T in enumerate(lengths):
        fi += range(f, f + T)
        first += [f] * T
        ep += [e] * T
        step += range(T)
        f += T + 1
    n = len(fi)
    td = TensorDict({"frame_index": torch.tensor(fi), "first_frame": torch.tensor(first),
                     "action": torch.randint(0, 4, (n,), generator=g), "episode": torch.tensor(ep),
                     "step": torch.tensor(step), "next": {"reward": torch.ones(n, 1)}}, batch_size=[n])
    rb = FrameReplayBuffer(FrameDataset(frames, td, 4, "frames"), ratio=0.5, seed=0, context_len=3, batch_size=4,
                           frame_stack=2, heldout_episodes=1, heldout_segments=8)
    (held,) = rb.heldout.episode_ids
    assert held not in rb.kept_episode_ids
    start = sum(lengths[:held]) + held  # the episode's first frame
    for b in rb.heldout_batches(8):
        for obs, t, a, m in zip(b["observation"], b["timestep"], b["action"], b["mask"]):
            for k in range(3):
                if m[k]:
                    s = int(t[k])
                    expect = torch.stack([frames[start + max(s - 1, 0)], frames[start + s]])
                    assert torch.equal(obs[k], expect)
                    assert int(a[k]) == int(td["action"][sum(lengths[:held]) + s])


# ---------------------------------------------------------------------- the loss
def _batch(B=3, K=4, obs_dim=2, act_dim=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K, dtype=torch.bool)
    mask[0, :2] = False  # left padding
    mask[-1, :3] = False
    action = torch.rand(B, K, act_dim, generator=g) * 2 - 1
    action[~mask] = 1e6  # padding that must never count
    return TensorDict({"observation": torch.randn(B, K, obs_dim, generator=g), "action": action, "mask": mask},
                      batch_size=[B, K])


def _hand_mse(policy, batches):
    total, n = 0.0, 0
    for b in batches:
        with torch.no_grad():
            pred = policy.module(b["observation"])
        for i in range(b.shape[0]):
            for k in range(b.shape[1]):
                if b["mask"][i, k]:
                    d = pred[i, k] - b["action"][i, k]
                    total += sum(float(x) ** 2 for x in d) / d.numel()
                    n += 1
    return total / n, n


def test_mse_equals_a_hand_computation_over_valid_steps_only():
    torch.manual_seed(0)
    policy = TensorDictModule(nn.Linear(2, 3), in_keys=["observation"], out_keys=["action_pred"])
    batches = [_batch(seed=0), _batch(B=2, seed=1)]
    out = heldout_action_loss(policy, batches)
    ref, n = _hand_mse(policy, batches)
    assert out["heldout_positions"] == n == (12 - 5) + (8 - 5)
    assert out["heldout_action_loss"] == pytest.approx(ref, rel=1e-6)
    # one mean over all valid steps, not a mean of the batches' means
    means = [heldout_action_loss(policy, [b])["heldout_action_loss"] for b in batches]
    assert out["heldout_action_loss"] != pytest.approx(sum(means) / 2, rel=1e-6)
    assert heldout_action_loss(policy, []) == {"heldout_action_loss": None, "heldout_positions": 0}


def test_eval_mode_no_grad_no_random_draw_and_mode_restored():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(2, 16), nn.Dropout(0.5), nn.Linear(16, 3))
    policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action_pred"]).train()
    batch = _batch()
    rng = torch.get_rng_state()
    a = heldout_action_loss(policy, [batch])
    b = heldout_action_loss(policy, [batch])
    assert torch.equal(torch.get_rng_state(), rng)  # dropout off: nothing drawn from the training stream
    assert a == b and policy.training and net[1].training  # train mode restored
    policy.eval()
    assert a["heldout_action_loss"] == pytest.approx(_hand_mse(policy, [batch])[0], rel=1e-6)
    assert all(p.grad is None for p in policy.parameters())


def test_discrete_cross_entropy_equals_a_hand_computation():
    torch.manual_seed(0)
    B, K, A = 3, 4, 5
    policy = TensorDictModule(nn.Linear(2, A), in_keys=["observation"], out_keys=["action_pred"])
    batch = _batch(B, K)
    g = torch.Generator().manual_seed(3)
    batch["action"] = torch.randint(0, A, (B, K), generator=g)
    out = heldout_action_loss(policy, [batch], discrete=True)
    with torch.no_grad():
        logits = policy.module(batch["observation"])
    total, n = 0.0, 0
    for i in range(B):
        for k in range(K):
            if batch["mask"][i, k]:
                z = [float(x) for x in logits[i, k]]
                total += math.log(sum(math.exp(x) for x in z)) - z[int(batch["action"][i, k])]
                n += 1
    assert out["heldout_positions"] == n
    assert out["heldout_action_loss"] == pytest.approx(total / n, rel=1e-6)
    onehot = batch.clone()
    onehot["action"] = nn.functional.one_hot(batch["action"], A).float()
    assert heldout_action_loss(policy, [onehot], discrete=True) == out
    column = batch.clone()
    column["action"] = batch["action"].unsqueeze(-1)  # [B, K, 1] indices
    assert heldout_action_loss(policy, [column], discrete=True) == out


# ---------------------------------------------------------------------- what a run records
@pytest.mark.slow
def test_lamo_smoke_records_the_heldout_loss_in_every_eval_row(data_root, tmp_path):
    import json

    lamo = load_example("offline_lamo")
    res = lamo.main(SMOKE + ["--ratio", "0.5", "--heldout-episodes", "2", "--out", str(tmp_path / "run")])
    on_disk = json.loads((tmp_path / "run" / "results.json").read_text())
    held = on_disk["dataset"]["heldout"]
    assert held["episodes"] == 2 and len(held["episode_ids"]) == 2 and held["seed"] == heldout_seed(0)
    assert not set(held["episode_ids"]) & set(on_disk["dataset"]["kept_episode_ids"])
    assert held["positions"] > 0 and held["segments"] == 256
    assert len(on_disk["evals"]) == 4  # 2 rounds x 2 targets
    for e in on_disk["evals"]:
        assert isinstance(e["heldout_action_loss"], float) and math.isfinite(e["heldout_action_loss"])
        assert e["heldout_positions"] == held["positions"]
    per_round = {e["step"]: e["heldout_action_loss"] for e in on_disk["evals"]}
    assert len({e["heldout_action_loss"] for e in on_disk["evals"]}) == len(per_round) == 2
    # Holding out changes nothing of the training: the same losses without it, and null rows.
    off = lamo.main(SMOKE + ["--ratio", "0.5", "--heldout-episodes", "0", "--out", str(tmp_path / "off")])
    assert off["train_log"] == res["train_log"]
    assert [e["episodes"] for e in off["evals"]] == [e["episodes"] for e in res["evals"]]
    assert all(e["heldout_action_loss"] is None and e["heldout_positions"] == 0 for e in off["evals"])
    assert off["dataset"]["heldout"]["episodes"] == 0


@pytest.mark.slow
def test_resumed_run_has_the_unbroken_runs_heldout_losses(data_root, tmp_path):
    lamo = load_example("offline_lamo")
    args = SMOKE + ["--ratio", "0.5", "--seed", "1"]
    full = lamo.main(args + ["--out", str(tmp_path / "full")])
    lamo.main(args + ["--out", str(tmp_path / "part"), "--stop-after", "4"])
    resumed = lamo.main(["--resume", str(tmp_path / "part"), "--threads", "1", "--no-progress"])
    pick = lambda r: [(e["step"], e["target_return"], e["heldout_action_loss"], e["heldout_positions"])  # noqa: E731
                      for e in r["evals"]]
    assert pick(resumed) == pick(full) and resumed["train_log"] == full["train_log"]
    assert resumed["dataset"]["heldout"] == full["dataset"]["heldout"]


def test_non_finite_heldout_action_loss_is_flagged_not_hidden(tmp_path, capsys):
    import json

    from torchrl_lamo.trainer.loop import OfflineTrainer
    from torchrl_lamo.trainer.run_dir import RunDir
    from torchrl_lamo.trainer.schedule import TrainSchedule
    from torchrl_lamo.trainer.step import StepOptions

    model = nn.Linear(3, 1)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    row = {"target_return": 3600.0, "mean_return": 1.0, "std_return": 0.0, "normalized_score": 1.0,
           "normalized_std": 0.0, "mean_length": 1.0, "episodes": [], "heldout_action_loss": float("nan"),
           "heldout_positions": 7}
    run = RunDir(tmp_path / "run")
    trainer = OfflineTrainer(run=run, model=model, optimizer=opt,
                             scheduler=torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0),
                             evaluate=lambda i: [dict(row)], header=lambda: {"config": {"name": "t"}},
                             schedule=TrainSchedule(steps=2, eval_every=2, log_every=1),
                             options=StepOptions(batch_size=4), progress=False, name="t")
    for _ in trainer.steps():
        trainer.update({"loss_action": model(torch.ones(4, 3)).pow(2).mean()})
    assert trainer.finish()["finished"]
    saved = json.loads((run.path / "results.json").read_text())
    assert saved["evals"][0]["heldout_action_loss"] is None and saved["evals"][0]["heldout_positions"] == 7
    assert "evals[0].heldout_action_loss" in saved["non_finite"]
    assert any("heldout_action_loss at step 2" in w for w in saved["warnings"])
    assert "warning: [t] heldout_action_loss at step 2 is nan" in capsys.readouterr().err
