"""The batched evaluator: returns equal a plain gymnasium loop, seeds, per-env targets, bad input."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_lamo import LaMoActor
from torchrl_lamo.evaluation import Evaluator, episode_seeds, parse_targets
from torchrl_lamo.envs import get_task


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
    # The cap binds (a random hopper falls within 20 steps only sometimes): every length is in
    # [1, 20] and the rollout never ran past the cap.
    lengths = [e["length"] for r in (a, c) for e in r[0]["episodes"]]
    assert all(1 <= n <= 20 for n in lengths)
    short = Evaluator("hopper", targets=[1800], episodes=2, context_len=3, max_episode_steps=3, seed=1)
    capped = short.evaluate(actor, round_index=0)
    short.close()
    assert [e["length"] for e in capped[0]["episodes"]] == [3, 3]  # truncated exactly at the cap


def test_any_tensordict_policy_runs_without_adapter():
    """The evaluator runs TorchRL's DT actor and a BC TensorDictModule directly; the BC run
    equals a plain gymnasium loop applying the same network."""
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded
    from torchrl.modules import DTActor, ProbabilisticActor, TanhDelta

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(11, 3), torch.nn.Tanh())
    bc = TensorDictModule(net, in_keys=["observation"], out_keys=["action_pred"])
    ev = Evaluator("hopper", targets=[1800], episodes=2, context_len=1, max_episode_steps=15, seed=3)
    res = ev.evaluate(bc)
    ev.close()
    for row in res[0]["episodes"]:
        env = gym.make("Hopper-v5")
        obs, _ = env.reset(seed=row["seed"])
        total = 0.0
        for t in range(15):
            with torch.no_grad():
                act = net(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            obs, r, term, trunc, _ = env.step(act)
            total += float(r)
            if term or trunc:
                break
        env.close()
        assert row["return"] == pytest.approx(total, rel=1e-5, abs=1e-4) and row["length"] == t + 1

    dt_net = DTActor(state_dim=11, action_dim=3, transformer_config=dict(
        n_embd=16, n_layer=1, n_head=1, n_inner=32, activation="relu", n_positions=64, resid_pdrop=0.0,
        attn_pdrop=0.0))
    spec = Bounded(low=-torch.ones(3), high=torch.ones(3), shape=(3,))
    dt = ProbabilisticActor(TensorDictModule(dt_net, in_keys=["observation", "action", "return_to_go"],
                                             out_keys=["param"]), in_keys=["param"], out_keys=["action_pred"],
                            spec=spec, distribution_class=TanhDelta,
                            distribution_kwargs={"low": spec.space.low, "high": spec.space.high})
    ev = Evaluator("hopper", targets=[3600, 1800], episodes=1, context_len=4, max_episode_steps=10, seed=3)
    a, b = ev.evaluate(dt), ev.evaluate(dt)
    ev.close()
    assert a == [dict(r, wall_time_s=a[i]["wall_time_s"], env_steps_per_s=a[i]["env_steps_per_s"])
                 for i, r in enumerate(b)]  # deterministic mode: the same episodes twice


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


def test_worker_processes_give_identical_results(actor):
    """ParallelEnv workers (2 processes, each a SerialEnv chunk) reproduce the in-process run."""
    kw = dict(targets=[3600, 1800], episodes=2, context_len=4, obs_loc=torch.zeros(11), obs_scale=torch.ones(11),
              max_episode_steps=15, seed=5)
    serial = Evaluator("hopper", **kw)
    ref = [serial.evaluate(actor, round_index=r) for r in (0, 1)]
    serial.close()
    par = Evaluator("hopper", workers=3, **kw)
    assert par.workers == 2  # lowered to a divisor of the 4 envs
    got = [par.evaluate(actor, round_index=r) for r in (0, 1)]
    par.close()
    for a, b in zip(ref, got):
        assert [r["episodes"] for r in a] == [r["episodes"] for r in b]
