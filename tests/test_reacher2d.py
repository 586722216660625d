"""Reacher2d (the LaMo paper's sparse-reward task): the env follows its spec, is
registered lazily under ``torchrl_lamo/Reacher2d-v0``, works through TorchRL, has its
task entry, and its generated data replays exactly in the env."""

import subprocess
import sys

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch

import torchrl_lamo.envs.tasks  # noqa: F401  (registers the env)
from torchrl_lamo.envs import get_task, register_envs

ENV_ID = "torchrl_lamo/Reacher2d-v0"
L0, L1 = 0.55, 0.50  # link lengths of assets/reacher2d.xml
DT = 0.15  # 0.01 s timestep x frame_skip 15


def _tip(q0, q1):
    return np.array([L0 * np.cos(q0) + L1 * np.cos(q0 + q1), L0 * np.sin(q0) + L1 * np.sin(q0 + q1)])


def _make():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    return env


@pytest.mark.parametrize("offset,reward", [((0.03, -0.04), 1.0), ((0.0, 0.0), 1.0), ((-0.05, 0.049), 1.0),
                                           ((0.06, 0.05), 0.0),  # L2 0.078 < 0.1 but L1 0.11: outside
                                           ((0.0, -0.12), 0.0), ((0.3, 0.3), 0.0)])
def test_reward_is_one_inside_the_l1_radius(offset, reward):
    env = _make()
    u = env.unwrapped
    q = (0.7, -1.1)
    tip = _tip(*q)
    u.set_target(tip + np.asarray(offset))
    u.set_arm(q)  # at rest, no gravity: a zero action keeps the arm where it is
    obs, r, term, trunc, info = env.step(np.zeros(2))
    assert r == reward and not term and not trunc
    np.testing.assert_allclose(u.data.qpos, q, atol=1e-12)
    np.testing.assert_allclose(obs[6:8], tip, atol=1e-9)
    assert info["success"] is bool(reward)


def test_observation_blocks():
    env = _make()
    u = env.unwrapped
    q, qd = (-2.0, 0.4), (0.8, -1.5)
    target = np.array([-0.3, 0.6])
    u.set_target(target)
    u.set_arm(q, qd)
    obs = u._get_obs()
    assert obs.shape == (12,) and obs.dtype == np.float64 and env.observation_space.shape == (12,)
    np.testing.assert_allclose(obs[0:2], np.cos(q))
    np.testing.assert_allclose(obs[2:4], np.sin(q))
    np.testing.assert_allclose(obs[4:6], DT * np.asarray(qd))
    np.testing.assert_allclose(obs[6:8], _tip(*q), atol=1e-9)
    np.testing.assert_allclose(obs[8:10], target)
    np.testing.assert_allclose(obs[10:12], _tip(*q) - target, atol=1e-9)
    assert u.dt == pytest.approx(DT)


def test_reset_seed_determines_the_episode():
    a, b = gym.make(ENV_ID), gym.make(ENV_ID)
    oa, _ = a.reset(seed=7)
    b.reset(seed=123)
    ob, _ = b.reset(seed=7)  # whatever came before
    np.testing.assert_array_equal(oa, ob)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(20, 2))
    for act in actions:
        ra, rb = a.step(act), b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1]
    assert not np.array_equal(a.reset(seed=8)[0], oa)
    # targets at radius 0.5..1.0, arms anywhere, velocities 0
    for s in range(50):
        o, _ = a.reset(seed=s)
        assert 0.5 <= np.linalg.norm(o[8:10]) <= 1.0
        np.testing.assert_array_equal(o[4:6], 0.0)


def test_actions_are_clipped():
    a, b = gym.make(ENV_ID), gym.make(ENV_ID)
    a.reset(seed=3)
    b.reset(seed=3)
    assert a.action_space.shape == (2,)
    np.testing.assert_array_equal(a.action_space.low, -1) and np.testing.assert_array_equal(a.action_space.high, 1)
    for big, clipped in (([5.0, -7.0], [1.0, -1.0]), ([0.3, 40.0], [0.3, 1.0])):
        np.testing.assert_array_equal(a.step(np.array(big))[0], b.step(np.array(clipped))[0])
    np.testing.assert_array_equal(a.unwrapped.data.ctrl, [0.3, 1.0])


def test_episode_truncates_at_100_steps():
    env = gym.make(ENV_ID)
    assert gym.spec(ENV_ID).max_episode_steps == 100
    env.reset(seed=0)
    for t in range(1, 101):
        _, r, term, trunc, _ = env.step(env.action_space.sample())
        assert r in (0.0, 1.0) and not term
        assert trunc == (t == 100)


def test_registration_is_lazy_and_idempotent():
    register_envs()
    register_envs()  # no re-registration (no warning, same spec)
    assert gym.spec(ENV_ID).entry_point == "torchrl_lamo.envs.reacher2d:Reacher2dEnv"
    code = ("import sys, gymnasium as gym; import torchrl_lamo.envs.tasks; "
            "assert 'torchrl_lamo.envs.reacher2d' not in sys.modules; "
            "gym.make('torchrl_lamo/Reacher2d-v0'); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_torchrl_gymenv():
    from torchrl.envs import GymEnv

    env = GymEnv(ENV_ID)
    env.set_seed(0)
    assert env.observation_spec["observation"].shape == (12,) and env.action_spec.shape == (2,)
    td = env.rollout(150)  # stops at the time limit
    assert td.shape == (100,)
    assert bool(td["next", "truncated"][-1]) and not td["next", "terminated"].any()
    assert set(td["next", "reward"].unique().tolist()) <= {0.0, 1.0}


def test_task_entry():
    t = get_task("reacher2d")
    assert get_task("reacher2d-medium") is t and get_task(ENV_ID) is t and get_task("Reacher2d-v0") is t
    assert (t.env_id, t.ref_min_score, t.ref_max_score, t.return_scale, t.max_ep_len) == (ENV_ID, 0, 100, 10, 100)
    assert t.target_returns == (76, 40) and t.sparse_reward and t.minari_remote_id is None
    assert t.normalized_score(36.0) == pytest.approx(36.0) and t.normalized_score(0.0) == 0.0
    lo, hi = t.medium_band
    assert lo <= 36 <= hi
    p = t.paper
    assert (p.lr, p.weight_decay, p.context_len, p.steps) == (1e-4, 1e-4, 5, 37_500)
    assert p.steps * p.score_window == pytest.approx(12_500)


def test_missing_dataset_error_names_the_generate_command():
    """No Minari remote for a non-D4RL task: the error says how to generate the data."""
    from torchrl_lamo.datasets.resolve import DatasetNotFoundError, resolve_dataset

    with pytest.raises(DatasetNotFoundError, match="generate reacher2d-medium") as err:
        resolve_dataset("reacher2d-medium", allow_download=True)
    assert "not a D4RL task" in str(err.value)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """300+ transitions from the committed behaviour policy (or a random policy without one)."""
    from torchrl_lamo.data_making.behaviour import POLICY_DIR, make_actor_net
    from torchrl_lamo.data_making.generate import generate_dataset

    policy_file = None
    if not (POLICY_DIR / "reacher2d-medium.safetensors").exists():
        from safetensors.torch import save_file

        policy_file = tmp_path_factory.mktemp("pol") / "random.safetensors"
        save_file(make_actor_net(12, 2).state_dict(), str(policy_file))
    root = tmp_path_factory.mktemp("minari")
    path = generate_dataset("reacher2d-medium", transitions=300, seed=1, out=root, policy_file=policy_file,
                            num_envs=2, progress=False)
    return root, path


def test_generated_data_replays_exactly(tiny_dataset):
    root, path = tiny_dataset
    assert path == root / "torchrl_lamo/reacher2d/medium-300-seed1-v0"
    ds = minari.MinariDataset(str(path / "data"))
    assert ds.total_steps >= 300
    env = gym.make(ENV_ID)
    seeds = []
    for ep in ds.iterate_episodes():
        assert len(ep.rewards) == 100 and ep.truncations[-1] and not ep.terminations.any()
        seed = int(next(iter(ds.storage.get_episode_metadata([ep.id])))["seed"])  # the episode's reset seed
        seeds.append(seed)
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs, ep.observations[0])
        for t, act in enumerate(ep.actions):
            obs, r, term, trunc, _ = env.step(act)
            np.testing.assert_array_equal(obs, ep.observations[t + 1])
            assert r == ep.rewards[t] and term == ep.terminations[t] and trunc == ep.truncations[t]
    assert seeds == [10**6 + k for k in range(len(seeds))]


def test_generated_data_loads_into_the_replay_buffer(tiny_dataset):
    from torchrl_lamo.datasets import LaMoReplayBuffer

    _, path = tiny_dataset
    rb = LaMoReplayBuffer(str(path), context_len=5, batch_size=4)
    assert rb.task is get_task("reacher2d") and rb.return_scale == 10 and rb.max_ep_len == 100
    info = rb.info()
    assert info["num_trajectories"] == 3 and info["num_transitions"] == 300
    assert rb.obs_loc.shape == (12,) and info["task"] == "reacher2d"
    batch = rb.sample()
    assert batch["observation"].shape == (4, 5, 12) and batch["action"].shape == (4, 5, 2)
    assert int(batch["timestep"].max()) <= 99
    # returns-to-go are episode returns (0..100) over the scale 10
    assert float(batch["return_to_go"].max()) <= 10.0 + 1e-6 and float(batch["return_to_go"].min()) >= 0.0
    assert torch.isfinite(batch["observation"]).all()


def test_committed_medium_policy():
    """The committed behaviour policy: its card says medium (~36 of 100), and it reaches the
    target far more often than a random policy (return ~0.4)."""
    from torchrl_lamo.data_making.behaviour import evaluate_policy, load_policy, load_policy_card, policy_path

    st, card_path = policy_path("reacher2d")
    if not st.exists():
        pytest.skip("no committed reacher2d-medium policy")
    card = load_policy_card("reacher2d")
    assert card["env_id"] == ENV_ID and 25 <= card["eval"]["normalized_score"] <= 50
    pol = load_policy("reacher2d")
    assert pol.net[0][0].in_features == 12
    rets = evaluate_policy(pol, ENV_ID, num_episodes=20, seed=0)
    assert 10 < rets.mean() < 80 and rets.max() <= 100


def test_lamo_smoke_command_generates_its_data_and_scores(monkeypatch, tmp_path):
    """The issue's command, `offline_lamo.py --preset smoke --env reacher2d --generate-transitions
    2000 --out DIR`, in a fresh data root: it generates the sized dataset from the committed policy,
    trains, evaluates with Reacher2d's normalisation (score = return) and writes its run folder."""
    import json

    from _tiny_minari import load_example

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    res = load_example("offline_lamo").main(["--preset", "smoke", "--env", "reacher2d", "--generate-transitions",
                                             "2000", "--threads", "1", "--no-progress", "--out", str(out)])
    on_disk = json.loads((out / "results.json").read_text())
    assert res["finished"] and on_disk["finished"] and (out / "curve.png").exists()
    assert on_disk["dataset"]["resolved"] == "torchrl_lamo/reacher2d/medium-2k-seed0-v0"
    assert on_disk["dataset"]["generated_this_run"] is True
    assert on_disk["dataset"]["source_num_transitions"] == 2000 and on_disk["dataset"]["num_trajectories"] == 20
    assert {e["target_return"] for e in on_disk["evals"]} == {76.0, 40.0}  # paper-ends
    for e in on_disk["evals"]:
        assert e["normalized_score"] == pytest.approx(e["mean_return"])  # ref 0..100


def test_evaluator_returns_equal_a_plain_gymnasium_replay():
    """The batched evaluator on Reacher2d: each episode's return, length (the 100-step limit) and
    observations equal a plain gymnasium loop stepping the same actions from the same reset seed."""
    from torchrl_lamo import LaMoActor
    from torchrl_lamo.evaluation import Evaluator, episode_seeds

    torch.manual_seed(0)
    actor = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=12, act_dim=2, pretrained=False, seed=0)
    ev = Evaluator("reacher2d", targets=[76.0, 40.0], episodes=2, context_len=5, obs_loc=torch.zeros(12),
                   obs_scale=torch.ones(12), seed=4)
    results, td = ev.evaluate(actor, round_index=1, return_rollout=True)
    ev.close()
    env = gym.make(ENV_ID)
    for t, target in enumerate((76.0, 40.0)):
        assert results[t]["target_return"] == target
        for j, seed in enumerate(episode_seeds(4, 1, 2)):
            row, i = results[t]["episodes"][j], t * 2 + j  # target-major env order
            assert row["seed"] == seed and row["length"] == 100
            obs, _ = env.reset(seed=seed)
            total, seen = 0.0, [obs]
            for a in td["action"][i, :100].numpy():
                obs, r, term, trunc, _ = env.step(a)
                total, seen = total + r, seen + [obs]
            assert trunc and not term and row["return"] == pytest.approx(total)
            assert row["normalized_score"] == pytest.approx(total)  # ref 0..100
            np.testing.assert_allclose(td["observation"][i].numpy(), np.stack(seen[:100]), rtol=1e-5, atol=1e-5)
    env.close()
