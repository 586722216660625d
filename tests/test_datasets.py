"""Loader, resolution, subsampling and generation tests on tiny real Minari datasets."""
import dataclasses
import json

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch
from _tiny_minari import DATASET_ID, rollout_episodes, write_dataset

from torchrl_lamo.datasets import (
    DatasetCorruptError,
    DatasetNotFoundError,
    LaMoReplayBuffer,
    generate_dataset,
    load_minari_tensordict,
    resolve_dataset,
    subsample_episodes,
)
from torchrl_lamo.data_making.behaviour import make_actor_net


@pytest.fixture
def roots(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    return root


@pytest.fixture
def tiny(roots):
    eps = rollout_episodes()
    path = write_dataset(roots, eps)
    return path, eps


def test_round_trip_every_field(tiny):
    path, _ = tiny
    td = load_minari_tensordict("hopper-medium", allow_download=False)
    ref = minari.load_dataset(DATASET_ID)
    assert td.shape[0] == ref.total_steps
    row = 0
    for ep in ref.iterate_episodes():
        T = len(ep.rewards)
        sl = slice(row, row + T)
        np.testing.assert_array_equal(td["observation"][sl].numpy(), ep.observations[:-1].astype(np.float32))
        np.testing.assert_array_equal(td["next", "observation"][sl].numpy(), ep.observations[1:].astype(np.float32))
        np.testing.assert_array_equal(td["action"][sl].numpy(), ep.actions.astype(np.float32))
        np.testing.assert_array_equal(td["next", "reward"][sl, 0].numpy(), ep.rewards.astype(np.float32))
        np.testing.assert_array_equal(td["next", "terminated"][sl, 0].numpy(), ep.terminations)
        np.testing.assert_array_equal(td["next", "truncated"][sl, 0].numpy(), ep.truncations)
        np.testing.assert_array_equal(td["next", "done"][sl, 0].numpy(), ep.terminations | ep.truncations)
        assert (td["episode"][sl] == ep.id).all()
        np.testing.assert_array_equal(td["step"][sl].numpy(), np.arange(T))
        assert not td["done"][sl].any() and not td["terminated"][sl].any() and not td["truncated"][sl].any()
        row += T
    assert row == td.shape[0]
    for k in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert td[k].dtype == torch.float32
    assert type(td["observation"]).__name__ == "MemoryMappedTensor"


def test_episode_end_alignment(tiny):
    _, eps = tiny
    td = load_minari_tensordict("hopper-medium", allow_download=False)
    kinds = set()
    row = 0
    for ep in eps:
        T = len(ep.rewards)
        last = row + T - 1
        assert bool(td["next", "done"][last])
        assert not td["next", "done"][row:last].any()  # no early episode end
        np.testing.assert_allclose(td["next", "observation"][last].numpy(), ep.observations[-1].astype(np.float32))
        np.testing.assert_allclose(td["observation"][row].numpy(), ep.observations[0].astype(np.float32))  # no shift
        kinds.add("truncated" if ep.truncations[-1] else "terminated")
        assert bool(td["next", "truncated"][last]) == ep.truncations[-1]
        assert bool(td["next", "terminated"][last]) == ep.terminations[-1]
        row += T
    assert kinds == {"truncated", "terminated"}  # both kinds of ending are covered


def test_cache_is_reused_and_atomic(tiny, tmp_path):
    a = load_minari_tensordict("hopper-medium", allow_download=False)
    b = load_minari_tensordict("hopper-medium", allow_download=False)
    assert (a["observation"] == b["observation"]).all()
    cache = tmp_path / "cache" / "minari"
    leftovers = [p for p in cache.rglob("*") if p.name.startswith(".tmp-")]
    assert not leftovers and len(list(cache.rglob("complete.json"))) == 1


def test_subsampling_determinism_and_stats(tiny):
    _, eps = tiny
    r1 = LaMoReplayBuffer("hopper-medium", ratio=0.5, seed=3, allow_download=False)
    r2 = LaMoReplayBuffer("hopper-medium", ratio=0.5, seed=3, allow_download=False)
    assert r1.kept_episode_ids == r2.kept_episode_ids and r1.num_trajectories == 4
    others = {tuple(LaMoReplayBuffer("hopper-medium", ratio=0.5, seed=s, allow_download=False).kept_episode_ids)
              for s in range(6)}
    assert len(others) > 1  # the seed matters
    kept = [eps[i] for i in r1.kept_episode_ids]
    obs = np.concatenate([e.observations[:-1] for e in kept]).astype(np.float32)
    np.testing.assert_allclose(r1.obs_loc.numpy(), obs.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(r1.obs_scale.numpy(), obs.std(0) + 1e-6, rtol=1e-4, atol=1e-6)
    assert r1.num_transitions == sum(len(e.rewards) for e in kept)
    rets = np.array([sum(e.rewards) for e in kept])
    assert r1.return_mean == pytest.approx(rets.mean())
    assert r1.normalized_score == pytest.approx(100 * (rets.mean() + 20.272305) / (3234.3 + 20.272305))
    # return-to-go at each episode start is the episode return / scale
    sd = r1.storage_data
    starts = torch.nonzero(sd["timestep"] == 0).squeeze(1)
    np.testing.assert_allclose(sd["return_to_go"][starts, 0].numpy(), rets / 1000.0, rtol=1e-5)
    assert LaMoReplayBuffer("hopper-medium", ratio=0.001, seed=0, allow_download=False).num_trajectories == 1
    assert LaMoReplayBuffer("hopper-medium", ratio=1, seed=0, allow_download=False).kept_episode_ids == list(range(8))


def test_small_ratio_of_a_small_dataset_warns(tiny):
    """A ratio of a dataset smaller than D4RL's keeps far less than the paper's ratio: say so."""
    from torchrl_lamo.envs.tasks import get_task
    from torchrl_lamo.trainer.data import small_data_warning

    task = get_task("hopper")
    few = LaMoReplayBuffer("hopper-medium", ratio=0.25, seed=0, allow_download=False)
    assert (few.source_num_episodes, few.num_trajectories) == (8, 2)
    assert few.info()["source_num_transitions"] == few.source_num_transitions > few.num_transitions
    note = small_data_warning(few, task)
    assert note.startswith("warning: --ratio 0.25 of ") and "keeps 2 trajectories" in note
    assert "--generate-transitions 1000000" in note and "\n" not in note
    assert small_data_warning(LaMoReplayBuffer("hopper-medium", ratio=1, seed=0, allow_download=False), task) is None
    # enough trajectories kept, or a dataset of the canonical size: no warning
    assert small_data_warning(LaMoReplayBuffer("hopper-medium", ratio=0.75, seed=0, allow_download=False), task) is None
    big = dataclasses.replace(task, canonical_transitions=few.source_num_transitions)
    assert small_data_warning(few, big) is None


@pytest.mark.parametrize("ratio", [0, -0.1, 1.5, "0.5", True, float("nan")])
def test_ratio_out_of_range(ratio):
    with pytest.raises(ValueError, match=r"ratio must be a number in \(0, 1\]"):
        subsample_episodes(10, ratio, 0)
    with pytest.raises(ValueError, match="ratio"):
        LaMoReplayBuffer("hopper-medium", ratio=ratio, allow_download=False)


def test_unknown_and_missing_names(roots):
    from torchrl_lamo.envs import known_datasets

    assert {"hopper-medium", "walker2d-medium", "reacher2d-medium", "breakout-medium"} <= set(known_datasets())
    with pytest.raises(ValueError, match="known datasets: " + ", ".join(sorted(known_datasets()))):
        resolve_dataset("ant-medium", allow_download=False)
    with pytest.raises(DatasetNotFoundError, match="python -m torchrl_lamo.datasets generate walker2d-medium"):
        LaMoReplayBuffer("walker2d-medium", allow_download=False)


def test_corrupt_files_clear_error_nothing_deleted(tiny, tmp_path):
    path, _ = tiny
    h5 = path / "data" / "main_data.hdf5"
    h5.write_bytes(b"this is not an HDF5 file")
    before = sorted(p.name for p in (path / "data").iterdir())
    with pytest.raises(DatasetCorruptError, match="could not"):
        load_minari_tensordict("hopper-medium", allow_download=False)
    assert sorted(p.name for p in (path / "data").iterdir()) == before and h5.read_bytes().startswith(b"this is")
    (path / "data" / "metadata.json").unlink()
    with pytest.raises((DatasetCorruptError, DatasetNotFoundError)):
        load_minari_tensordict(path, allow_download=False)
    assert h5.exists()
    not_minari = tmp_path / "plain"
    not_minari.mkdir()
    with pytest.raises(DatasetNotFoundError, match="not a Minari dataset"):
        resolve_dataset(not_minari)


@pytest.fixture
def random_policy(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    net = make_actor_net(11, 3)
    p = tmp_path / "policy.safetensors"
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(p))
    return p


def test_generate_writes_minari_dataset(roots, random_policy):
    path = generate_dataset("hopper-medium", transitions=150, seed=7, policy_file=random_policy, num_envs=4,
                            progress=False, dataset_id=DATASET_ID)  # an explicit id is honoured
    assert path == roots / DATASET_ID
    ds = minari.load_dataset(DATASET_ID)
    assert ds.total_steps >= 150
    assert ds.storage.metadata["ref_min_score"] == pytest.approx(-20.272305)
    assert ds.storage.metadata["ref_max_score"] == pytest.approx(3234.3)
    assert json.loads(ds.storage.metadata["eval_env_spec"])["id"] == "Hopper-v5"
    assert ds.recover_environment(eval_env=True).spec.id == "Hopper-v5"
    meta = json.loads(ds.storage.metadata["torchrl_lamo"])
    assert meta["seed"] == 7 and meta["requested_transitions"] == 150
    assert not [p for p in roots.iterdir() if p.name.startswith(".tmp")]
    rb = LaMoReplayBuffer("hopper-medium", allow_download=False)
    assert rb.num_transitions == ds.total_steps
    # same seed, same data
    path2 = generate_dataset("hopper-medium", transitions=150, seed=7, policy_file=random_policy, num_envs=4,
                             progress=False, out=roots.parent / "other")
    assert path2 == roots.parent / "other" / "torchrl_lamo/hopper/medium-150-seed7-v0"  # default: a sized id
    a = load_minari_tensordict(path, cache=False)
    b = load_minari_tensordict(path2, cache=False)
    assert (a["observation"] == b["observation"]).all() and (a["action"] == b["action"]).all()
    # never overwrites an existing dataset
    stamp = (path / "data" / "main_data.hdf5").stat().st_mtime_ns
    with pytest.raises(FileExistsError, match="left untouched"):
        generate_dataset("hopper-medium", transitions=50, policy_file=random_policy, progress=False,
                         dataset_id=DATASET_ID)
    assert (path / "data" / "main_data.hdf5").stat().st_mtime_ns == stamp


@pytest.mark.parametrize("name", ["hopper-medium", "halfcheetah-medium", "walker2d-medium"])
def test_generate_from_committed_policy_loads_through_buffer(roots, name):
    """Each medium dataset can be made from its committed policy and read by the buffer;
    even one or two episodes score far above a random policy (D4RL-normalised ~0)."""
    path = generate_dataset(name, transitions=1000, seed=3, num_envs=1, progress=False)
    assert path.name == "medium-1k-seed3-v0"  # a small dataset never takes the canonical name
    rb = LaMoReplayBuffer(path, allow_download=False, batch_size=4)
    assert rb.num_transitions >= 1000 and rb.normalized_score > 15
    batch = rb.sample()
    assert batch["observation"].shape[:2] == (4, rb.context_len) and batch["mask"].any()


def test_interrupted_generation_leaves_nothing(roots, random_policy, monkeypatch):
    real = minari.create_dataset_from_buffers

    def write_then_interrupt(*args, **kwargs):
        real(*args, **kwargs)  # the HDF5 file is fully written in the temporary root ...
        raise KeyboardInterrupt  # ... and the run is stopped before the rename

    monkeypatch.setattr(minari, "create_dataset_from_buffers", write_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset("hopper-medium", transitions=50, policy_file=random_policy, num_envs=2, progress=False)
    assert not (roots / DATASET_ID).exists()
    assert not [p for p in roots.iterdir() if p.name.startswith(".tmp")]


def test_committed_policies_load_and_act_like_trained_policies():
    """All three medium policies are committed, with cards, and they walk/run: over the
    first 100 steps each earns > 100 reward (a random policy earns < 60 and falls)."""
    from torchrl_lamo.data_making.behaviour import evaluate_policy, load_policy, policy_path
    from torchrl_lamo.envs import TASKS

    for name, task in TASKS.items():
        if task.suite != "d4rl":  # reacher2d (returns 0..100): tests/test_reacher2d.py
            continue
        st, card_path = policy_path(name)
        assert st.exists() and card_path.exists(), f"missing committed policy for {name}"
        card = json.loads(card_path.read_text())
        # "medium": a D4RL-normalised score of roughly a third to two thirds of expert
        assert card["env_id"] == task.env_id and 30 <= card["eval"]["normalized_score"] <= 75
        pol = load_policy(name)
        assert pol.net[0][0].in_features == gym.make(task.env_id).observation_space.shape[0]
        rets = evaluate_policy(pol, task.env_id, num_episodes=2, seed=0, max_steps=100)
        assert rets.min() > 100, (name, rets)


def test_sac_behaviour_training_resumes_and_writes_card(tmp_path):
    """The TorchRL SAC trainer: a checkpointed chunk, a resumed chunk, then the card."""
    from torchrl_lamo.data_making.behaviour import load_policy
    from torchrl_lamo.data_making.sac import train_policy

    kw = dict(init_random_frames=200, frames_per_batch=50, eval_every=100, eval_every_near=100, eval_episodes=2,
              confirm_episodes=2, workdir=tmp_path / "work", out_dir=tmp_path / "out", save_every=50, batch_size=64)
    r = train_policy("hopper", steps=250, band=(1e8, 1e9), **kw)  # unreachable band: runs out of steps
    assert r["done"] is False and r["frames"] == 250
    assert (tmp_path / "work" / "checkpoint.pt").exists() and (tmp_path / "work" / "log.csv").exists()
    torch.load(tmp_path / "work" / "checkpoint.pt", weights_only=True)  # no pickled code, RNG states as tensors
    r = train_policy("hopper", steps=400, band=(-1e9, 1e9), **kw)  # resumes, then any eval is in band
    assert r["train_env_steps"] == 300 and r["eval"]["episodes"] == 2
    card = json.loads((tmp_path / "out" / "hopper-medium.json").read_text())
    assert card["env_id"] == "Hopper-v5" and card["seed"] == 0 and "torchrl" in card["versions"]
    assert {"eval", "eval_independent", "eval_deterministic", "eval_history"} <= set(card)
    load_policy("hopper", tmp_path / "out" / "hopper-medium.safetensors")
    # every evaluation's scalars also went to the torchrl CSV logger, under <workdir>/logs
    evals = next((tmp_path / "work" / "logs").rglob("return_mean.csv")).read_text().splitlines()
    assert [int(float(r.split(",")[0])) for r in evals] == [e["frames"] for e in card["eval_history"]]


def test_sac_interrupt_saves_then_stops_with_the_signals_code(tmp_path, monkeypatch):
    """SIGINT during behaviour-policy training: the checkpoint is written and train_policy raises
    (exit 130 from the command line), never returns as if it had finished; the same call resumes."""
    import os
    import signal

    from torchrl_lamo.data_making import sac
    from torchrl_lamo.datasets.errors import GenerationInterrupted

    kw = dict(init_random_frames=50, frames_per_batch=50, eval_every=1000, eval_every_near=1000, eval_episodes=2,
              confirm_episodes=2, workdir=tmp_path / "work", out_dir=tmp_path / "out", save_every=1000, batch_size=32)
    update = sac._SACRun.update

    def update_then_signal(self, n):
        out = update(self, n)
        if self.state["frames"] == 100:
            os.kill(os.getpid(), signal.SIGINT)  # the handler sets the stop flag; the loop saves and stops
        return out

    monkeypatch.setattr(sac._SACRun, "update", update_then_signal)
    with pytest.raises(GenerationInterrupted, match="stopped by SIGINT at 100 env steps, checkpoint saved") as err:
        sac.train_policy("hopper", steps=300, band=(1e8, 1e9), **kw)
    assert err.value.exit_code == 130
    state = torch.load(tmp_path / "work" / "checkpoint.pt", weights_only=True)
    assert state["state"]["frames"] == 100
    monkeypatch.undo()
    r = sac.train_policy("hopper", steps=200, band=(1e8, 1e9), **kw)  # resumes from 100
    assert r["done"] is False and r["frames"] == 200


def test_sac_corrupt_checkpoint_clear_error_nothing_deleted(tmp_path):
    from torchrl_lamo.data_making.sac import train_policy

    work = tmp_path / "work"
    work.mkdir()
    (work / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RuntimeError, match="move its folder aside"):
        train_policy("hopper", steps=100, workdir=work, out_dir=tmp_path / "out")
    assert (work / "checkpoint.pt").read_bytes() == b"not a checkpoint"
