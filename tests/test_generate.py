"""Data generation through ``gymnasium.vector``: the same episodes as a plain per-env
gymnasium loop, in this process or in worker processes."""

import gymnasium as gym
import numpy as np
import torch

from torchrl_lamo.data_making.behaviour import load_policy
from torchrl_lamo.data_making.generate import collect_episodes


def _plain_loop(policy, env_id, transitions, seed, num_envs):
    """The reference: a list of gymnasium envs stepped one by one, each reset with the next
    seed of ``seed * 10**6 + k`` as soon as its episode ends."""
    gen = torch.Generator().manual_seed(seed)
    envs = [gym.make(env_id) for _ in range(num_envs)]
    nxt, cur, out, total = seed * 10**6, [None] * num_envs, [], 0

    def reset(i):
        nonlocal nxt
        o, _ = envs[i].reset(seed=nxt)
        cur[i] = (nxt, [o], [], [])
        nxt += 1
        return o

    obs = np.stack([reset(i) for i in range(num_envs)])
    while total < transitions:
        act = policy.act(obs, gen)
        for i in range(num_envs):
            o, r, term, trunc, _ = envs[i].step(act[i])
            cur[i][1].append(o)
            cur[i][2].append(act[i])
            cur[i][3].append(r)
            if term or trunc:
                out.append((cur[i][0], np.stack(cur[i][1]), np.stack(cur[i][2]), np.array(cur[i][3])))
                total += len(cur[i][3])
                if total >= transitions:
                    break
                o = reset(i)
            obs[i] = o
    return out


def _same(episodes, ref):
    assert len(episodes) == len(ref)
    for e, (s, o, a, r) in zip(episodes, ref):
        assert e.seed == s
        np.testing.assert_array_equal(np.asarray(e.observations), o)
        np.testing.assert_array_equal(np.asarray(e.actions), a.astype(np.float32))
        np.testing.assert_array_equal(np.asarray(e.rewards), r)


def test_vector_env_generation_equals_plain_loop():
    policy = load_policy("hopper")
    ref = _plain_loop(policy, "Hopper-v5", 400, seed=3, num_envs=4)
    _same(collect_episodes(policy, "Hopper-v5", 400, seed=3, num_envs=4, progress=False), ref)


def test_worker_processes_give_the_same_data():
    policy = load_policy("hopper")
    ref = collect_episodes(policy, "Hopper-v5", 150, seed=1, num_envs=3, progress=False)
    par = collect_episodes(policy, "Hopper-v5", 150, seed=1, num_envs=3, progress=False, workers=1)
    _same(par, [(e.seed, np.asarray(e.observations), np.asarray(e.actions), np.asarray(e.rewards)) for e in ref])
