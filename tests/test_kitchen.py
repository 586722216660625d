"""Franka Kitchen on mujoco 4: the joint-type shim, the flat observation, the reward, TorchRL; the task
rows, the scripted controller and its data (layout, exact replay, loader), resolution, evaluation."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from torchrl_lamo.envs.kitchen import (KITCHEN_ENV_ID, KITCHEN_TASKS, apply_mujoco4_joint_shim,  # noqa: E402
                                       joint_shim_needed)


def test_without_the_shim_gymnasium_robotics_fails_at_reset_on_this_mujoco():
    if not joint_shim_needed():
        pytest.skip("this mujoco/gymnasium-robotics pair works without the shim (the shim stays off)")
    code = ("import gymnasium as gym, gymnasium_robotics; gym.register_envs(gymnasium_robotics); "
            "gym.make('FrankaKitchen-v1').reset(seed=0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "AssertionError" in proc.stderr


def test_shimmed_joint_readers_equal_the_model_slices():
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    apply_mujoco4_joint_shim()
    env = gym.make(KITCHEN_ENV_ID)
    env.reset(seed=0)
    for _ in range(3):
        env.step(env.action_space.sample())
    m, d = env.unwrapped.unwrapped.model, env.unwrapped.unwrapped.data
    nq = {int(mujoco.mjtJoint.mjJNT_FREE): (7, 6), int(mujoco.mjtJoint.mjJNT_BALL): (4, 3)}
    types = set()
    for j in range(m.njnt):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        npos, nvel = nq.get(int(m.jnt_type[j]), (1, 1))
        types.add(int(m.jnt_type[j]))
        np.testing.assert_array_equal(mujoco_utils.get_joint_qpos(m, d, name),
                                      d.qpos[m.jnt_qposadr[j]:m.jnt_qposadr[j] + npos])
        np.testing.assert_array_equal(mujoco_utils.get_joint_qvel(m, d, name),
                                      d.qvel[m.jnt_dofadr[j]:m.jnt_dofadr[j] + nvel])
    assert {int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_SLIDE),
            int(mujoco.mjtJoint.mjJNT_HINGE)} <= types  # the kettle is free; doors hinge; cabinets slide
    env.close()


def test_flat_observation_time_limit_and_completed_task_reward():
    env = gym.make(KITCHEN_ENV_ID)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (59,) and env.observation_space.shape == (59,) and env.action_space.shape == (9,)
    assert list(env.unwrapped.unwrapped.goal) == list(KITCHEN_TASKS)
    # Put the microwave door at its goal angle: the next step completes that task (reward 1, once).
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

    kitchen = env.unwrapped.unwrapped
    kitchen.data.qpos[OBS_ELEMENT_INDICES["microwave"]] = kitchen.goal["microwave"]
    _, r, terminated, truncated, info = env.step(np.zeros(9))
    assert r == 1.0 and info["step_task_completions"] == ["microwave"] and not terminated
    total, steps = r, 1
    while True:
        _, r, terminated, truncated, _ = env.step(np.zeros(9))
        total, steps = total + r, steps + 1
        if terminated or truncated:
            break
    assert truncated and steps == 280 and total == 1.0  # a completed task is not paid again
    env.close()


def test_through_torchrl_gymenv():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(KITCHEN_ENV_ID)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["observation"].shape == (5, 59) and td["next", "reward"].shape == (5, 1)
    env.close()


def test_a_dict_observation_dataset_loads_its_state_like_minari_reads_it(tmp_path, monkeypatch):
    """Minari's D4RL/kitchen ports store dict observations; our loader takes their 59-dim
    ``observation`` entry. Recorded here from the real env (random actions, 2 short episodes)."""
    import warnings

    import minari
    import torch
    from minari.data_collector import EpisodeBuffer

    from torchrl_lamo.datasets.loader import load_minari_tensordict
    from torchrl_lamo.envs.kitchen import make_kitchen_env

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    raw = make_kitchen_env().env  # the dict-observation env under the flattening wrapper
    raw.action_space.seed(0)

    def stack(frames):  # list of (nested) dict observations -> dict of stacked arrays
        if isinstance(frames[0], dict):
            return {k: stack([f[k] for f in frames]) for k in frames[0]}
        return np.stack(frames)

    buffers = []
    for ep in range(2):
        o, _ = raw.reset(seed=ep)
        obs, act, rew = [o], [], []
        for _ in range(12):
            a = raw.action_space.sample()
            o, r, *_ = raw.step(a)
            obs.append(o), act.append(a), rew.append(float(r))
        buffers.append(EpisodeBuffer(id=ep, seed=ep, observations=stack(obs), actions=np.stack(act), rewards=rew,
                                     terminations=[False] * 12, truncations=[False] * 11 + [True], infos={}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("test/kitchen-random-v0", buffers, algorithm_name="random",
                                           observation_space=raw.observation_space, action_space=raw.action_space)
    td = load_minari_tensordict(str(tmp_path / "minari" / "test" / "kitchen-random-v0"), cache=False)
    episodes = list(minari.load_dataset("test/kitchen-random-v0").iterate_episodes())
    want = np.concatenate([e.observations["observation"][:-1] for e in episodes])
    assert td["observation"].shape == (24, 59)
    np.testing.assert_array_equal(td["observation"].numpy(), want.astype(td["observation"].numpy().dtype))
    np.testing.assert_array_equal(td["action"].numpy(),
                                  np.concatenate([e.actions for e in episodes]).astype(td["action"].numpy().dtype))
    assert torch.equal(td["next", "reward"].flatten().double(),
                       torch.from_numpy(np.concatenate([e.rewards for e in episodes])).double())


# ---------------------------------------------------------------------- tasks, data, resolution
def test_task_rows_follow_the_paper():
    from torchrl_lamo.envs import get_task

    for kind in ("complete", "partial", "mixed"):
        t = get_task(f"kitchen-{kind}")
        assert t.env_id == KITCHEN_ENV_ID and t.max_ep_len == 280 and t.return_scale == 1.0 and t.sparse_reward
        assert t.minari_remote_id == f"D4RL/kitchen/{kind}-v2" and t.dataset_names == (f"kitchen-{kind}",)
        assert t.target_returns == (5.0, 4.0) and t.normalized_score(3.0) == 75.0
        p = t.paper
        assert (p.lr, p.weight_decay, p.context_len, p.steps, p.score_window) == (1e-4, 1e-5, 20, 100_000, 0.2)
        assert get_task(f"kitchen-{kind}-medium") is t  # the trainers' default --dataset <env>-medium


def test_scripted_controller_completes_the_four_subtasks():
    """Reset seeds 0 and 1: microwave, kettle, light switch and slide cabinet, all done in the real env."""
    from torchrl_lamo.data_making.kitchen_controller import SCRIPTED_SUBTASKS, evaluate_controller

    assert set(SCRIPTED_SUBTASKS) == set(KITCHEN_TASKS)
    ev = evaluate_controller(episodes=2, seed=0)
    assert ev["subtasks_per_episode"] == 4.0
    assert ev["success_rate"] == {s: 1.0 for s in SCRIPTED_SUBTASKS}


@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    """kitchen-partial's generator, 3 episodes (plans of 1, 3 and 4 subtasks), under a sized id."""
    from torchrl_lamo.data_making.generate import generate_dataset

    root = tmp_path_factory.mktemp("minari")
    return root, generate_dataset("kitchen-partial", transitions=600, seed=0, out=root, progress=False)


def test_generated_data_reads_back_and_replays_in_the_env(scripted, monkeypatch):
    import minari

    from torchrl_lamo.datasets.loader import load_minari_tensordict

    root, path = scripted
    assert path == root / "torchrl_lamo/kitchen/scripted-partial-600-seed0-v0"
    assert not [p for p in root.iterdir() if p.name.startswith(".tmp")]  # staged, then renamed
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    ds = minari.load_dataset("torchrl_lamo/kitchen/scripted-partial-600-seed0-v0")
    episodes = list(ds.iterate_episodes())
    assert len(episodes) == 3 and 560 < ds.total_steps < 840
    td = load_minari_tensordict(str(path), cache=False)
    np.testing.assert_array_equal(td["observation"].numpy(), np.concatenate(
        [e.observations["observation"][:-1] for e in episodes]).astype(np.float32))
    np.testing.assert_array_equal(td["action"].numpy(), np.concatenate([e.actions for e in episodes]))
    np.testing.assert_array_equal(td["next", "reward"].numpy().ravel(),
                                  np.concatenate([e.rewards for e in episodes]).astype(np.float32))
    from torchrl_lamo.data_making.kitchen_controller import episode_subtasks, make_recording_env

    env = make_recording_env()
    for ep in episodes:  # the D4RL layout, and a plain replay of the actions gives the same episode
        assert set(ep.observations) == {"observation", "achieved_goal", "desired_goal"}
        assert set(ep.observations["achieved_goal"]) == set(KITCHEN_TASKS)
        seed = int(next(iter(ds.storage.get_episode_metadata([ep.id])))["seed"])
        assert seed == ep.id  # seed * 10**6 + k with seed 0
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs["observation"], ep.observations["observation"][0])
        for t, a in enumerate(ep.actions):
            obs, r, te, tr, _ = env.step(a)
            np.testing.assert_array_equal(obs["observation"], ep.observations["observation"][t + 1])
            assert (r, te, tr) == (ep.rewards[t], ep.terminations[t], ep.truncations[t])
        plan = episode_subtasks(np.random.default_rng([0, ep.id]))  # the plan the generator drew
        assert sum(ep.rewards) == len(plan)  # every planned subtask done, paid once
        assert (ep.terminations[-1], ep.truncations[-1]) == ((True, False) if len(plan) == 4 else (False, True))
    assert [len(episode_subtasks(np.random.default_rng([0, k]))) for k in range(3)] == [1, 3, 4]
    env.close()


def test_resolution_order_and_the_one_line_error(scripted, monkeypatch):
    import shutil

    from torchrl_lamo.datasets import LaMoReplayBuffer
    from torchrl_lamo.data_making import ensure_dataset
    from torchrl_lamo.datasets.resolve import DatasetNotFoundError, resolve_dataset
    from torchrl_lamo.envs import get_task

    root, path = scripted
    local = root.parent / (root.name + "-resolve")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(local))
    with pytest.raises(DatasetNotFoundError) as err:  # nothing local, no network here
        resolve_dataset("kitchen-partial", allow_download=False)
    msg = str(err.value)
    assert "\n" not in msg and "D4RL/kitchen/partial-v2" in msg and "scripted-partial-v0" in msg
    assert "python -m torchrl_lamo.datasets generate kitchen-partial" in msg
    with pytest.raises(DatasetNotFoundError, match="generate kitchen-complete.*D4RL/kitchen/complete-v2"):
        resolve_dataset("kitchen-complete", allow_download=False)
    # a sized id is never taken for the name; the canonical scripted id is, and the D4RL port before it
    shutil.copytree(path.parent, local / "torchrl_lamo" / "kitchen")
    with pytest.raises(DatasetNotFoundError):
        resolve_dataset("kitchen-partial", allow_download=False)
    shutil.copytree(path, local / "torchrl_lamo/kitchen/scripted-partial-v0")
    r = resolve_dataset("kitchen-partial-medium", allow_download=False)
    assert (r.dataset_id, r.source, r.task.name) == ("torchrl_lamo/kitchen/scripted-partial-v0", "generated",
                                                     "kitchen-partial")
    shutil.copytree(path, local / "D4RL/kitchen/partial-v2")
    r = resolve_dataset("kitchen-partial", allow_download=False)
    assert (r.dataset_id, r.source) == ("D4RL/kitchen/partial-v2", "local")
    assert resolve_dataset("D4RL/kitchen/partial-v2").task is get_task("kitchen-partial")
    # the trainers' entry point: an existing sized dataset is reused, never regenerated
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    found, generated, secs = ensure_dataset("kitchen-partial-medium", task="kitchen-partial", generate_transitions=600)
    assert (found.dataset_id, generated, secs) == ("torchrl_lamo/kitchen/scripted-partial-600-seed0-v0", False, 0.0)
    rb = LaMoReplayBuffer(str(path), context_len=5, batch_size=4)
    assert rb.task is get_task("kitchen-partial") and rb.return_scale == 1.0 and rb.max_ep_len == 280
    assert rb.info()["return_mean"] == pytest.approx(8 / 3) and rb.sample()["observation"].shape == (4, 5, 59)


def test_generation_refuses_to_overwrite_and_complete_and_mixed_mixes(scripted):
    import minari

    from torchrl_lamo.data_making.generate import generate_dataset, using_minari_root
    from torchrl_lamo.data_making.kitchen_controller import FULL_PLAN_PROBABILITY, episode_subtasks

    root, path = scripted
    with pytest.raises(FileExistsError, match="left untouched"):
        generate_dataset("kitchen-partial", transitions=600, seed=0, out=root, progress=False)
    assert FULL_PLAN_PROBABILITY == {"kitchen-complete": 1.0, "kitchen-partial": 0.5, "kitchen-mixed": 0.0}
    rng = np.random.default_rng(0)
    assert all(len(episode_subtasks(rng, 1.0)) == 4 for _ in range(20))
    assert all(0 < len(episode_subtasks(rng, 0.0)) < 4 for _ in range(200))
    out = generate_dataset("kitchen-complete", transitions=1, seed=0, out=root, progress=False)  # 1 episode
    assert out == root / "torchrl_lamo/kitchen/scripted-complete-1-seed0-v0"
    with using_minari_root(root):
        (ep,) = minari.load_dataset("torchrl_lamo/kitchen/scripted-complete-1-seed0-v0").iterate_episodes()
    assert sum(ep.rewards) == 4.0 and ep.terminations[-1] and len(ep.rewards) < 280


def test_evaluator_returns_equal_a_plain_gymnasium_replay():
    import torch

    from torchrl_lamo import LaMoActor
    from torchrl_lamo.evaluation import Evaluator, episode_seeds

    torch.manual_seed(0)
    actor = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=59, act_dim=9, pretrained=False, seed=0)
    ev = Evaluator("kitchen-partial", targets=[4.0], episodes=2, context_len=5, obs_loc=torch.zeros(59),
                   obs_scale=torch.ones(59), max_episode_steps=15, seed=3)
    results, td = ev.evaluate(actor, round_index=0, return_rollout=True)
    ev.close()
    env = gym.make(KITCHEN_ENV_ID)
    for j, seed in enumerate(episode_seeds(3, 0, 2)):
        row = results[0]["episodes"][j]
        assert row["seed"] == seed and row["length"] == 15
        obs, _ = env.reset(seed=seed)
        total, seen = 0.0, [obs]
        for a in td["action"][j, :15].numpy():
            obs, r, *_ = env.step(a)
            total, seen = total + r, seen + [obs]
        assert row["return"] == pytest.approx(total)
        np.testing.assert_allclose(td["observation"][j, :15].numpy(), np.stack(seen[:15]), rtol=1e-5, atol=1e-5)
    env.close()


def test_lamo_smoke_run_on_the_local_kitchen_data(scripted, monkeypatch, tmp_path):
    """The issue's kitchen equivalent of the Reacher2d smoke command: the example runs on the
    scripted data by its task name, with the task's own dataset name and the Kitchen score."""
    import json

    from _tiny_minari import load_example

    root, _ = scripted
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    out = tmp_path / "run"
    res = load_example("offline_lamo").main(["--preset", "smoke", "--env", "kitchen-partial", "--generate-transitions",
                                             "600", "--threads", "1", "--no-progress", "--out", str(out)])
    on_disk = json.loads((out / "results.json").read_text())
    assert res["finished"] and on_disk["finished"] and (out / "curve.png").exists()
    assert on_disk["config"]["dataset"] == "kitchen-partial"  # not "kitchen-partial-medium"
    assert on_disk["dataset"]["resolved"].startswith("torchrl_lamo/kitchen/scripted-partial")
    assert on_disk["dataset"]["generated_this_run"] is False  # the fixture's data, found by name
    for e in on_disk["evals"]:
        assert e["normalized_score"] == pytest.approx(100 * e["mean_return"] / 4)


def test_paper_preset_takes_gpt2_medium_where_the_paper_did():
    """The paper ran GPT-2 medium on Kitchen complete at ratio 0.3 and partial at 1, small elsewhere."""
    from _tiny_minari import load_example

    from torchrl_lamo.trainer.config import parse_config

    lamo = load_example("offline_lamo")

    def backbone(*argv):
        return parse_config(lamo.Config, lamo.PRESETS, ["--preset", "paper", *argv], ablations=lamo.ABLATIONS).backbone

    assert backbone("--env", "kitchen-partial", "--ratio", "1") == "gpt2-medium"
    assert backbone("--env", "kitchen-complete", "--ratio", "0.3") == "gpt2-medium"
    assert backbone("--env", "kitchen-partial", "--ratio", "0.1") == backbone("--env", "kitchen-complete") == "gpt2"
    assert backbone("--env", "hopper", "--ratio", "1") == "gpt2"
    assert backbone("--env", "kitchen-partial", "--ratio", "1", "--backbone", "gpt2") == "gpt2"  # a flag wins


def test_cpu_preset_gives_kitchen_its_longer_budget():
    """At the MuJoCo cpu budget (400 steps) no method completed a subtask: LaMo, the paper's DT
    and BC get 2,000 steps evaluated every 250 on Kitchen; other tasks keep theirs."""
    from _tiny_minari import load_example

    from torchrl_lamo.trainer.config import parse_config

    for name in ("offline_lamo", "offline_bc"):
        mod = load_example(name)
        kw = {"ablations": mod.ABLATIONS} if hasattr(mod, "ABLATIONS") else {}

        def budget(*argv):
            cfg = parse_config(mod.Config, mod.PRESETS, ["--preset", "cpu", *argv], **kw)
            return cfg.steps, cfg.eval_every

        assert budget("--env", "kitchen-partial") == budget("--env", "kitchen-complete") == (2000, 250), name
        assert budget("--env", "hopper") == (400, 200), name
        assert budget("--env", "kitchen-partial", "--steps", "600") == (600, 250), name  # a flag wins
    lamo = load_example("offline_lamo")
    dt = parse_config(lamo.Config, lamo.PRESETS, ["--preset", "cpu", "--env", "kitchen-mixed", "--ablation",
                                                  "dt-paper"], ablations=lamo.ABLATIONS)
    assert (dt.steps, dt.eval_every, dt.backbone) == (2000, 250, "dt-paper")
