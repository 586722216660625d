"""Rollouts of a behaviour policy on many gymnasium envs stepped together, as Minari episode
buffers: the data of a generated MuJoCo (or Reacher2d) dataset."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from .._utils.runtime import num_threads

if TYPE_CHECKING:  # the policy module is imported only when a policy is needed
    from .behaviour import BatchedPolicy

__all__ = ["collect_episodes"]


def collect_episodes(
    policy: "BatchedPolicy",
    env_id: str,
    transitions: int,
    seed: int = 0,
    num_envs: int = 32,
    progress: bool = True,
    workers: int = 0,
):
    """Roll out ``policy`` on ``num_envs`` envs stepped together (a ``gymnasium.vector`` env:
    in this process, or ``AsyncVectorEnv`` worker processes with ``workers > 0``) until at
    least ``transitions`` steps of completed episodes are collected.

    Returns a list of :class:`minari.data_collector.EpisodeBuffer` (ids in order
    of completion, each with its reset seed ``seed * 10**6 + k``). Autoreset is off: a
    finished env is reset with the next seed of that sequence, so the data do not depend on
    ``workers``.
    """
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    from tqdm.auto import tqdm

    gen = torch.Generator().manual_seed(seed)
    # small batched forward passes: one thread avoids thread-pool stalls on busy cores
    # (measured 5 ms vs 0.05 ms per call with 2 threads while the other core was loaded)
    with num_threads(1):
        return _collect(policy, env_id, transitions, seed, num_envs, progress, gen, gym, EpisodeBuffer, tqdm,
                        workers)


def _collect(policy, env_id, transitions, seed, num_envs, progress, gen, gym, EpisodeBuffer, tqdm, workers):
    from gymnasium.vector import AutoresetMode

    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="async" if workers else "sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.DISABLED})
    next_seed = seed * 10**6
    cur: list[dict] = [{} for _ in range(num_envs)]

    def start(indices, observations):
        for k, i in enumerate(indices):
            cur[i] = {"seed": next_seed + k, "obs": [observations[i]], "act": [], "rew": [], "term": [], "trunc": []}
        return next_seed + len(indices)

    obs, _ = envs.reset(seed=[next_seed + i for i in range(num_envs)])
    next_seed = start(range(num_envs), obs)
    done_eps, total = [], 0
    bar = tqdm(total=transitions, desc=f"generate {env_id}", unit="step", disable=not progress, smoothing=0.05)
    try:
        while total < transitions:
            act = policy.act(obs, gen)
            new_obs, rew, term, trunc, _ = envs.step(act)
            finished = []
            for i in range(num_envs):  # in env order: episode ids and seeds follow it
                c = cur[i]
                c["act"].append(act[i])
                c["rew"].append(float(rew[i]))
                c["term"].append(bool(term[i]))
                c["trunc"].append(bool(trunc[i]))
                c["obs"].append(new_obs[i])
                if term[i] or trunc[i]:
                    T = len(c["rew"])
                    done_eps.append(EpisodeBuffer(
                        id=len(done_eps), seed=c["seed"], observations=np.stack(c["obs"]).astype(np.float64),
                        actions=np.stack(c["act"]).astype(np.float32), rewards=list(c["rew"]),
                        terminations=list(c["term"]), truncations=list(c["trunc"]), infos={}))
                    total += T
                    bar.update(min(T, max(0, transitions - (total - T))))
                    if total >= transitions:
                        break
                    finished.append(i)
            if total >= transitions:
                break
            obs = new_obs
            if finished:
                mask = np.zeros(num_envs, dtype=bool)
                mask[finished] = True
                seeds = [None] * num_envs
                for k, i in enumerate(finished):
                    seeds[i] = next_seed + k
                reset_obs, _ = envs.reset(seed=seeds, options={"reset_mask": mask})
                obs = np.where(mask[:, None], reset_obs, new_obs)
                next_seed = start(finished, obs)
    finally:
        bar.close()
        envs.close()
    return done_eps
