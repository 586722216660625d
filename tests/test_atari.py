"""Atari (issue 13): the preprocessed env, generated frame datasets read back through Minari,
frame stacking at sampling time, the CNN path's padding invariance, the evaluator against a
plain gymnasium loop, the smoke run of examples/offline_lamo.py on Breakout, and the Qbert RAM
controller (its decoding against the env, its score against random play, its generated data)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("ale_py")
pytest.importorskip("cv2")

sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import load_example  # noqa: E402

from torchrl_lamo.envs.atari import make_atari_env  # noqa: E402

DATASET_ID = "torchrl_lamo/breakout/medium-2k-seed0-v0"


@pytest.fixture(scope="module")
def atari_root(tmp_path_factory):
    """A generated 2,000-transition breakout-medium (2 episodes) as the module's data and cache roots."""
    from _tiny_minari import using_data_roots
    from torchrl_lamo.data_making.generate import generate_dataset

    root = tmp_path_factory.mktemp("minari_atari")
    with using_data_roots(root):
        generate_dataset("breakout-medium", transitions=2000, seed=0, progress=False)
        yield root


def test_env_settings():
    env = make_atari_env("breakout")
    assert env.observation_space.shape == (4, 84, 84) and env.observation_space.dtype == np.uint8
    assert env.action_space.n == 4
    ale = env.unwrapped.ale
    assert ale.getFloat("repeat_action_probability") == 0.0
    assert ale.getInt("max_num_frames_per_episode") == 108_000
    obs, _ = env.reset(seed=3)
    assert (obs[0] == obs[3]).all()  # the reset frame is repeated at the start
    lives, lost = env.unwrapped.ale.lives(), False
    env.action_space.seed(0)
    for _ in range(400):  # random play loses a life long before the game ends: no termination then
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        if env.unwrapped.ale.lives() < lives:
            assert not term
            lost = True
            break
    assert lost and lives == 5
    env.close()


def _episodes(did):
    import minari

    return list(minari.load_dataset(did).iterate_episodes())


def test_generated_dataset_reads_back_through_minari(atari_root):
    from torchrl_lamo.datasets.frame_buffer import load_frame_dataset

    eps = _episodes(DATASET_ID)
    assert sum(len(e.rewards) for e in eps) >= 2000
    fd = load_frame_dataset(DATASET_ID)
    tr = fd.transitions
    assert fd.frames.dtype == torch.uint8 and fd.num_actions == 4
    f = 0
    n = 0
    for e in eps:
        T = len(e.rewards)
        assert e.observations.shape == (T + 1, 84, 84) and e.observations.dtype == np.uint8
        np.testing.assert_array_equal(fd.frames[f:f + T + 1].numpy(), e.observations)  # lossless (no JPEG)
        np.testing.assert_array_equal(tr["action"][n:n + T].numpy(), e.actions)
        np.testing.assert_array_equal(tr["next", "reward"][n:n + T, 0].numpy(), np.asarray(e.rewards, np.float32))
        np.testing.assert_array_equal(tr["next", "terminated"][n:n + T, 0].numpy(), e.terminations)
        np.testing.assert_array_equal(tr["frame_index"][n:n + T].numpy(), np.arange(f, f + T))
        assert e.terminations[-1] or e.truncations[-1]
        f += T + 1
        n += T
    assert fd.frames.shape[0] == f and tr.shape[0] == n
    # the dataset records the env it was made with, and the controller's card
    meta = json.loads(__import__("minari").load_dataset(DATASET_ID).storage.metadata["torchrl_lamo"])
    assert meta["controller"]["game"] == "breakout" and meta["env_settings"]["noop_max"] == 30


def test_frame_stacks_at_sampling_equal_the_env_stacks(atari_root):
    """Replaying each episode from its seed and actions in the evaluation env (4 stacked frames)
    gives exactly the stacks the sampler builds, at every sampled step; padding is zero."""
    from torchrl_lamo.datasets.frame_buffer import FrameReplayBuffer

    rb = FrameReplayBuffer(DATASET_ID, context_len=30, batch_size=64, seed=1)
    batch, info = rb.sample(return_info=True)
    assert batch["observation"].shape == (64, 30, 4, 84, 84) and batch["observation"].dtype == torch.uint8
    eps = _episodes(DATASET_ID)
    env = make_atari_env("breakout")
    stacks = []
    for e in eps:  # the env's own stacks of the recorded episode
        obs, _ = env.reset(seed=int(e.id))  # data seed 0: episode k was reset with seed 0 * 10**6 + k
        ep = [obs]
        for a in e.actions[:-1]:
            obs, *_ = env.step(int(a))
            ep.append(obs)
        stacks.append(np.stack(ep))
    env.close()
    mask = batch["mask"]
    checked = 0
    for b in range(64):
        traj, start = int(info["trajectory"][b]), int(info["start"][b])
        steps = mask[b].nonzero().squeeze(1)
        for j, k in enumerate(steps.tolist()):
            np.testing.assert_array_equal(batch["observation"][b, k].numpy(), stacks[traj][start + j])
            assert int(batch["action"][b, k]) == int(eps[traj].actions[start + j])
            checked += 1
        assert (batch["observation"][b, ~mask[b]] == 0).all()
    assert checked > 500


def test_cnn_path_is_padding_invariant():
    from torchrl_lamo import LaMoActor

    actor = LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=4 * 84 * 84, act_dim=4, seed=0,
                                      obs_shape=(4, 84, 84), state_encoder="cnn", action_space="discrete").eval()
    K, pad = 6, 2
    frames = torch.randint(0, 256, (1, K, 4, 84, 84), dtype=torch.uint8)
    act, rtg, t = torch.randint(0, 4, (1, K)), torch.randn(1, K, 1), torch.arange(K).unsqueeze(0)
    short = actor.predict(rtg[:, pad:], frames[:, pad:], act[:, pad:], t[:, pad:] - pad)
    junk = torch.randint(0, 256, (1, pad, 4, 84, 84), dtype=torch.uint8)
    mask = torch.ones(1, K, dtype=torch.bool)
    mask[:, :pad] = False
    padded = actor.predict(rtg, torch.cat([junk, frames[:, pad:]], 1), act, torch.cat([t[:, :pad], t[:, pad:] - pad], 1),
                           mask)
    torch.testing.assert_close(padded[:, pad:], short, rtol=1e-4, atol=1e-5)


class _RandomLogits(torch.nn.Module):
    """A return-conditioned stand-in policy: seeded random logits (FIRE-heavy, so balls get played)."""

    def __init__(self, n):
        super().__init__()
        self.n, self.gen = n, torch.Generator().manual_seed(0)

    def forward(self, td):
        obs = td["observation"]
        logits = torch.rand(*obs.shape[:-3], self.n, generator=self.gen)
        logits[..., 1] += 0.2
        td["action_pred"] = logits
        return td


def test_evaluator_returns_equal_a_plain_gymnasium_loop():
    from torchrl_lamo.evaluation import Evaluator

    ev = Evaluator("breakout", targets=[90, 120], episodes=2, context_len=4, obs_loc=torch.tensor(0.0),
                   obs_scale=torch.tensor(255.0), max_episode_steps=250, seed=5)
    assert ev.discrete and ev.act_dim == 4 and ev.obs_shape == (4, 84, 84)
    res, td = ev.evaluate(_RandomLogits(4), return_rollout=True)
    actions = td["action"].argmax(-1)  # one-hot actions sent to the envs
    rewards_seen = 0.0
    for i in range(4):
        row = res[i // 2]["episodes"][i % 2]
        env = make_atari_env("breakout")
        env.reset(seed=row["seed"])
        ret, n = 0.0, 0
        for a in actions[i].tolist():
            _, r, term, trunc, _ = env.step(a)
            ret, n = ret + r, n + 1
            if term or trunc or n == 250:
                break
        env.close()
        assert (ret, n) == (row["return"], row["length"])
        rewards_seen += ret
    assert rewards_seen > 0  # the comparison covered rewarded steps


def test_smoke_command_on_breakout(atari_root, tmp_path):
    lamo = load_example("offline_lamo")
    out = tmp_path / "run"
    res = lamo.main(["--preset", "smoke", "--env", "breakout", "--generate-transitions", "2000", "--threads", "1",
                     "--no-progress", "--out", str(out)])
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["finished"] and on_disk["score"] == res["score"]
    assert on_disk["dataset"]["dataset"] == DATASET_ID and on_disk["dataset"]["frame_stack"] == 4
    assert on_disk["config"]["env_id"] == "ALE/Breakout-v5" and on_disk["config"]["return_scale"] == 1.0
    assert {e["step"] for e in on_disk["evals"]} == {3, 6}
    for e in on_disk["evals"]:
        assert set(e) >= {"step", "target_return", "mean_return", "normalized_score", "episodes"}
        assert len(e["episodes"]) == 2
    assert {e["target_return"] for e in on_disk["evals"]} == {90.0, 120.0}
    assert set(on_disk["train"]) >= {"steps", "wall_time_s", "final_loss_action"}


def test_minari_rgb_atari_frames_are_converted(tmp_path, monkeypatch):
    """Minari's own Atari datasets (atari/<game>/expert-v0) hold raw RGB frames: the frame loader
    turns them grey 84 x 84 with AtariPreprocessing's OpenCV calls; offline, the id is not found
    and the message says what to do."""
    import warnings

    import cv2
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    from torchrl_lamo.datasets.errors import DatasetNotFoundError
    from torchrl_lamo.datasets.frame_buffer import FrameReplayBuffer
    from torchrl_lamo.data_making.generate import using_minari_root
    from torchrl_lamo.envs.atari import register_ale

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    with pytest.raises(DatasetNotFoundError, match="atari/breakout/expert-v0.*generate breakout-medium"):
        FrameReplayBuffer("atari/breakout/expert-v0", allow_download=False)
    register_ale()
    env = gym.make("ALE/Breakout-v5")  # the v5 defaults Minari's Atari data were recorded with
    o, _ = env.reset(seed=0)
    obs, acts = [o], []
    for t in range(40):
        o, r, te, tr, _ = env.step(t % 4)
        obs.append(o)
        acts.append(t % 4)
    ep = EpisodeBuffer(id=0, seed=0, observations=np.stack(obs), actions=np.asarray(acts), rewards=[0.0] * 40,
                       terminations=[False] * 40, truncations=[False] * 39 + [True], infos={})
    with using_minari_root(tmp_path / "minari"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(dataset_id="atari/breakout/expert-v0", buffer=[ep], env="ALE/Breakout-v5",
                                           algorithm_name="test", jpeg_encoding=False)
    rb = FrameReplayBuffer("atari/breakout/expert-v0", context_len=4, batch_size=8, allow_download=False)
    assert rb.task.name == "breakout" and rb.num_transitions == 40 and rb.act_dim == 4
    want = np.stack([cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (84, 84), interpolation=cv2.INTER_AREA)
                     for f in obs])
    np.testing.assert_array_equal(rb.frames.numpy(), want)


class _FrameLogits(torch.nn.Module):
    """A deterministic stand-in policy: logits from the mean of a few frame rows (differs per env)."""

    def forward(self, td):
        obs = td["observation"]  # [*B, K, 4, 84, 84] in [0, 1]
        rows = obs[..., -1, 60:80, :].mean((-1, -2))  # [*B, K]
        td["action_pred"] = torch.stack([rows * k for k in (10.0, 20.0, 5.0, 15.0)], -1)
        return td


def test_sampled_atari_actions_do_not_depend_on_the_batch():
    """Each episode samples from its own seeded stream: run alone or beside another target, the
    same seed and target give the same episode."""
    from torchrl_lamo.evaluation import Evaluator

    kw = dict(episodes=2, context_len=3, obs_loc=torch.tensor(0.0), obs_scale=torch.tensor(255.0),
              max_episode_steps=120, seed=2)
    both = Evaluator("breakout", targets=[90, 120], **kw).evaluate(_FrameLogits())
    alone = Evaluator("breakout", targets=[90], **kw).evaluate(_FrameLogits())
    assert both[0]["episodes"] == alone[0]["episodes"]


# ---------------------------------------------------------------------- Qbert (RAM controller)
def _qbert_wait_until_standing(env, decode, limit=200):
    """NOOP until Q*bert has stood on one cube for 3 steps (the game counts a landing a step after
    the position reaches the cube); returns (cube, reward collected)."""
    ret, run, last = 0.0, 0, None
    for _ in range(limit):
        cube = decode(env.unwrapped.ale.getRAM())["cube"]
        run = run + 1 if cube is not None and cube == last else 0
        last = cube
        if run >= 3:
            return cube, ret
        ret += env.step(0)[1]
    raise AssertionError("Q*bert never landed")


def _qbert_jump(env, action, decode):
    """Hold ``action`` until Q*bert leaves his cube, then wait until he lands: (new cube, reward)."""
    start, ret = _qbert_wait_until_standing(env, decode)
    for _ in range(40):
        ret += env.step(action)[1]
        if decode(env.unwrapped.ale.getRAM())["cube"] != start:
            break
    cube, r = _qbert_wait_until_standing(env, decode)
    return cube, ret + r


def test_qbert_ram_decoding_follows_the_env():
    """From the top, down-right, down-left, down-left, up-right land on the expected cubes (the
    decoded position), and each first landing flips that cube's colour byte (+25)."""
    from torchrl_lamo.data_making.atari_controllers import qbert_decode

    env = make_atari_env("qbert", frame_stack=1, noop_max=0)
    env.reset(seed=0)
    assert env.unwrapped.get_action_meanings() == ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN"]
    for _ in range(40):  # the game starts after a short pause
        env.step(0)
    cube, _ = _qbert_wait_until_standing(env, qbert_decode)
    assert cube == (0, 0)
    start = qbert_decode(env.unwrapped.ale.getRAM())["colours"]
    assert len(set(start.values())) == 1  # a new round: every cube has the start colour
    for action, want in [(3, (1, 1)), (5, (2, 1)), (5, (3, 1)), (2, (2, 1))]:
        before = qbert_decode(env.unwrapped.ale.getRAM())["colours"]
        cube, ret = _qbert_jump(env, action, qbert_decode)
        assert cube == want, (action, cube, want)
        after = qbert_decode(env.unwrapped.ale.getRAM())["colours"]
        changed = {rc for rc in after if after[rc] != before[rc]}
        # any other change is Sam (green) jumping on a flipped cube: it turns back to the start colour;
        # landing on Sam catches him (+300, on this seed at (2, 1))
        assert all(after[rc] == start[rc] for rc in changed - {want})
        if before[want] == start[want]:  # a cube still to flip: its byte changes, +25
            assert want in changed and after[want] != start[want] and ret in (25.0, 325.0)
        else:  # (2, 1) again: already flipped, it stays, no reward
            assert want not in changed and ret in (0.0, 300.0)
    assert env.unwrapped.ale.lives() == 4  # no life lost on the way
    env.close()


def _qbert_return(policy, seed, steps):
    env = make_atari_env("qbert", frame_stack=1)
    env.reset(seed=seed)
    ret = 0.0
    for _ in range(steps):
        _, r, term, trunc, _ = env.step(policy(env.unwrapped.ale.getRAM()))
        ret += r
        if term or trunc:
            break
    env.close()
    return ret


def test_qbert_controller_beats_a_random_policy():
    """With epsilon 0 the controller clears the first round (21 cubes, +3,100 bonus) within 600
    steps; uniformly random actions mostly jump off the pyramid."""
    from torchrl_lamo.data_making.atari_controllers import get_controller

    ctrl_rets, rand_rets = [], []
    for seed in (0, 1):
        ctrl = get_controller("qbert", epsilon=0.0)
        rng = np.random.default_rng(seed)
        ctrl_rets.append(_qbert_return(lambda ram: ctrl.act(ram, rng, 6), seed, 600))
        rng2 = np.random.default_rng(seed)
        rand_rets.append(_qbert_return(lambda ram: int(rng2.integers(6)), seed, 600))
    assert min(ctrl_rets) >= 21 * 25 + 3100, ctrl_rets
    assert max(rand_rets) < 1000, rand_rets
    # the card holds the controller's settings as committed
    from torchrl_lamo.data_making.atari_controllers import CONTROLLERS, load_controller_card

    card = load_controller_card("qbert")
    assert card["controller"]["epsilon"] == CONTROLLERS["qbert"].epsilon
    assert card["controller"]["params"] == CONTROLLERS["qbert"].params
    assert card["eval"]["episodes"] == 20 and 2000 <= card["eval"]["return_mean"] <= 6000


def test_generated_qbert_dataset_reads_back_through_minari(tmp_path):
    """One generated qbert-medium episode: Minari returns the actions and rewards of a direct replay
    of the controller from the recorded seed and RNG stream, and lossless frames."""
    import minari

    from _tiny_minari import using_data_roots
    from torchrl_lamo.data_making.atari_controllers import episode_rng, get_controller, run_episode
    from torchrl_lamo.datasets.frame_buffer import load_frame_dataset
    from torchrl_lamo.data_making.generate import generate_dataset

    did = "torchrl_lamo/qbert/medium-1-seed0-v0"
    with using_data_roots(tmp_path):
        generate_dataset("qbert-medium", transitions=1, seed=0, progress=False)
        eps = list(minari.load_dataset(did).iterate_episodes())
        fd = load_frame_dataset(did)
    assert len(eps) == 1 and fd.num_actions == 6
    e = eps[0]
    env = make_atari_env("qbert", frame_stack=1)
    ref = run_episode(env, get_controller("qbert"), 0, episode_rng(0, 0))
    env.close()
    np.testing.assert_array_equal(e.actions, ref["actions"])
    np.testing.assert_array_equal(e.rewards, np.asarray(ref["rewards"]))
    np.testing.assert_array_equal(e.observations, ref["frames"])
    assert e.terminations[-1] and sum(e.rewards) > 0
    np.testing.assert_array_equal(fd.transitions["action"].numpy(), e.actions)
    np.testing.assert_array_equal(fd.transitions["next", "reward"][:, 0].numpy(), np.asarray(e.rewards, np.float32))


def test_bc_takes_lamos_atari_budget_and_keeps_its_mujoco_one():
    """BC on Atari trains and plays as long as LaMo's Atari cpu preset (the same capped games);
    on MuJoCo its presets are unchanged."""
    from _tiny_minari import load_example

    bc, lamo = load_example("offline_bc"), load_example("offline_lamo")
    atari_bc, atari_lamo = bc.PRESETS["cpu"]("breakout"), lamo.PRESETS["cpu"]("breakout")
    for key in ("steps", "eval_every", "eval_episodes", "eval_max_steps", "generate_transitions"):
        assert atari_bc[key] == atari_lamo[key], key
    assert bc.PRESETS["paper"]("pong")["eval_max_steps"] == lamo.PRESETS["paper"]("pong")["eval_max_steps"] == 27_000
    assert bc.PRESETS["cpu"]("hopper") == bc.BASE_PRESETS["cpu"] and "eval_max_steps" not in bc.PRESETS["cpu"]("hopper")
