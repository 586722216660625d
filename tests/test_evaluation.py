"""The batched evaluator: returns equal a plain gymnasium loop, seeds, per-env targets, bad input."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_lamo import LaMoActor
from torchrl_lamo.evaluation import Evaluator, episode_seeds, parse_targets
from torchrl_lamo.tasks import get_task


@pytest.fixture(scope="module")
def actor():
    torch.manual_seed(0)
    a = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=11, act_dim=3, pretrained=False, seed=0)
    # Larger output weights: actions far from zero, different per env and per target.
    with torch.no_grad():
        a.action_head.fc2.weight.mul_(20.0)
    return a


def _gym_replay(seed, actions, max_steps):
    """Plain gymnasium loop: reset(seed), step the given actions, sum the rewards."""
    env = gym.make("Hopper-v5")
    obs0, _ = env.reset(seed=seed)
    total, obs_list, ended = 0.0, [obs0], None
    for t, a in enumerate(actions):
        obs, r, term, trunc, _ = env.step(np.asarray(a, dtype=np.float32))
        total += float(r)
        obs_list.append(obs)
        if term or trunc or t + 1 == max_steps:
            ended = t + 1
            break
    env.close()
    return total, ended, np.stack(obs_list)


def test_returns_match_plain_gymnasium_loop(actor):
    max_steps = 60
    ev = Evaluator("hopper", targets=[3600, 1800], episodes=3, context_len=5, obs_loc=torch.zeros(11),
                   obs_scale=torch.ones(11), max_episode_steps=max_steps, seed=7)
    results, td = ev.evaluate(actor, round_index=2, return_rollout=True)
    ev.close()
    seeds = episode_seeds(7, 2, 3)
    assert [e["seed"] for e in results[0]["episodes"]] == seeds
    actions = td["action"]
    assert actions.abs().max() > 0.1  # a policy that really acts
    lengths_seen = set()
    for i in range(6):
        row = results[i // 3]["episodes"][i % 3]
        n = row["length"]
        ret, ended, obs = _gym_replay(seeds[i % 3], actions[i, :n].numpy(), max_steps)
        assert ended == n
        assert row["return"] == pytest.approx(ret, rel=1e-5, abs=1e-4)
        # the observations the policy saw are the gymnasium ones (identity normalisation here)
        np.testing.assert_allclose(td["observation"][i, :n].numpy(), obs[:n], rtol=1e-5, atol=1e-5)
        lengths_seen.add(n)
    # mean/normalised summaries are consistent with the episodes
    task = get_task("hopper")
    for r in results:
        rets = np.array([e["return"] for e in r["episodes"]])
        assert r["mean_return"] == pytest.approx(rets.mean())
        assert r["normalized_score"] == pytest.approx(float(np.mean(task.normalized_score(rets))))


def test_per_env_targets_and_rtg_decrement(actor):
    ev = Evaluator("hopper", targets=[3600, 1800], episodes=2, context_len=4, obs_loc=torch.zeros(11),
                   obs_scale=torch.ones(11), max_episode_steps=8, seed=0)
    _, td = ev.evaluate(actor, return_rollout=True)
    ev.close()
    rtg = td["next", "lamo_context", "return_to_go"][..., -1, 0]  # the rtg the actor saw at each step
    rew = td["next", "reward"][..., 0]
    # first step: target / scale, per env
    torch.testing.assert_close(rtg[:, 0], torch.tensor([3.6, 3.6, 1.8, 1.8]))
    # then decremented by reward / 1000 every step
    torch.testing.assert_close(rtg[:, 1:4], rtg[:, 0:3] - rew[:, 0:3] / 1000.0, rtol=1e-5, atol=1e-5)
    t = td["next", "lamo_context", "timestep"][..., -1]
    assert t[:, :4].tolist() == [[0, 1, 2, 3]] * 4


def test_deterministic_and_round_seeds(actor):
    ev = Evaluator("hopper", targets=[1800], episodes=2, context_len=3, max_episode_steps=20, seed=1)
    a = ev.evaluate(actor, round_index=0)
    b = ev.evaluate(actor, round_index=0)
    c = ev.evaluate(actor, round_index=1)
    ev.close()
    assert a[0]["episodes"] == b[0]["episodes"]
    assert {e["seed"] for e in a[0]["episodes"]}.isdisjoint({e["seed"] for e in c[0]["episodes"]})
    assert a[0]["episodes"][0]["length"] <= 20


def test_parse_targets():
    hopper = get_task("hopper")
    assert parse_targets("3600, 1800", hopper) == [3600.0, 1800.0]
    assert parse_targets("paper", hopper) == [3600.0, 2600.0, 2200.0, 1800.0]
    assert parse_targets(None, hopper) == list(hopper.target_returns)
    walker = get_task("walker2d")
    assert parse_targets("paper-ends", hopper) == [3600.0, 1800.0]
    assert parse_targets("paper-ends", walker) == [5000.0, 2500.0]
    assert parse_targets("paper-min", walker) == [2500.0]
    for bad in ("36OO,1800", "3600,,1800", "nan", "1800,1800"):
        with pytest.raises(ValueError, match="targets"):
            parse_targets(bad, hopper)


def test_bad_evaluator_input():
    with pytest.raises(ValueError, match="known tasks"):
        Evaluator("pendulum", targets=[1.0])
    with pytest.raises(ValueError, match="episodes"):
        Evaluator("hopper", targets=[1800], episodes=0)
