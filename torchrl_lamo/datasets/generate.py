"""Generate a D4RL-style "medium" Minari dataset from a committed behaviour policy.

``python -m torchrl_lamo.datasets generate hopper-medium [--transitions N] [--seed S] [--out DIR]``

Many gymnasium environments are stepped together and the SAC actor acts on the
whole batch of observations at once (one forward pass per step), sampling
``tanh(loc + scale * eps)`` exactly as during SAC training, like D4RL's medium
data. Whole episodes are collected until at least ``N`` transitions are stored
(episodes that are still running when the budget is reached are dropped, so
every episode ends with a real termination or the task's time limit: 1000 steps for the
MuJoCo ``-v5`` tasks, 100 for ``torchrl_lamo/Reacher2d-v0``).

The dataset is written with ``minari.create_dataset_from_buffers`` (HDF5,
D4RL reference scores, eval env spec) into a temporary Minari root next to the
destination and renamed into place at the end, so an interrupted run leaves
nothing half-made; an existing dataset is never overwritten or deleted. A staging
folder left by a killed run (its pid is recorded in the name) is removed by the next
generation into the same root. Seeds and the policy card are stored in the dataset metadata.

The dataset id is :func:`~torchrl_lamo.datasets.resolve.generated_dataset_id`: the canonical
``torchrl_lamo/<task>/medium-v0`` only for 1,000,000 transitions and seed 0, a sized id such
as ``torchrl_lamo/hopper/medium-50k-seed0-v0`` otherwise.
"""
from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from .._utils.runtime import num_threads
from ..envs.tasks import Task, get_task
from ._staging import move_into_place, remove_stale_staging, staging_dir
from .resolve import generated_dataset_id, minari_root

if TYPE_CHECKING:  # the SAC module is imported only when a policy is needed
    from .behavior import BatchedPolicy

__all__ = ["generate_dataset", "collect_episodes", "using_minari_root"]


@contextmanager
def using_minari_root(path: str | os.PathLike):
    """Point Minari at another datasets root (``MINARI_DATASETS_PATH``) for a block; restored after."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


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


def generate_dataset(
    name: str = "hopper-medium",
    transitions: int | None = None,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    policy_file: str | os.PathLike | None = None,
    num_envs: int = 32,
    dataset_id: str | None = None,
    progress: bool = True,
    workers: int = 0,
) -> Path:
    """Generate the dataset ``name`` and return its Minari dataset directory.

    Args:
        name: ``"hopper-medium"``, ``"halfcheetah-medium"``, ``"walker2d-medium"``, ``"reacher2d-medium"``,
            an Atari ``"<game>-medium"`` or ``"kitchen-complete"`` / ``"kitchen-partial"`` /
            ``"kitchen-mixed"`` (the scripted Kitchen controller, :mod:`torchrl_lamo.datasets.kitchen`).
        transitions: minimum number of transitions (whole episodes are kept); default the task's
            canonical size (1,000,000; Kitchen: the Minari port's, e.g. kitchen-partial 136,950).
        seed: seed of the episode resets and of the action noise.
        out: Minari datasets root to write into (default ``$MINARI_DATASETS_PATH``
            or ``~/.minari/datasets``).
        policy_file: a policy checkpoint instead of the committed one.
        dataset_id: Minari id (default :func:`generated_dataset_id` of ``transitions`` and
            ``seed``: ``torchrl_lamo/<task>/medium-v0`` only for 1M transitions and seed 0).
        workers: step the ``num_envs`` envs in worker processes (``AsyncVectorEnv``); the
            data are identical to ``workers=0``.

    Raises:
        FileExistsError: the dataset already exists (it is left untouched).
    """
    import minari

    from .resolve import has_generator

    task: Task = get_task(name)
    if not has_generator(task):
        raise ValueError(f"{name}: no local generator for {task.name}; download Minari's {task.minari_remote_id} "
                         "where the remote is reachable")
    transitions = task.canonical_transitions if transitions is None else int(transitions)
    if transitions < 1:
        raise ValueError(f"transitions must be >= 1, got {transitions}")
    root = Path(out) if out is not None else minari_root()
    dataset_id = dataset_id or generated_dataset_id(task, transitions, seed)
    final = root / dataset_id
    if final.exists():
        raise FileExistsError(
            f"{final} already exists; it was left untouched. Use it as is, pass --out DIR to write "
            "elsewhere, or remove that folder yourself to regenerate it."
        )
    if task.is_atari:  # a RAM controller, single-frame Minari data (torchrl_lamo/datasets/atari.py)
        return _generate_atari(task, transitions, seed, root, final, dataset_id, progress)
    if task.is_kitchen:  # a scripted controller, dict observations (torchrl_lamo/datasets/kitchen.py)
        return _generate_kitchen(task, transitions, seed, root, final, dataset_id, progress)
    from .behavior import load_policy, load_policy_card, policy_path

    policy = load_policy(task, policy_file)
    st_path, card_path = policy_path(task)
    card = load_policy_card(task) if policy_file is None and Path(card_path).exists() else {}
    t0 = time.time()
    episodes = collect_episodes(policy, task.env_id, transitions, seed=seed, num_envs=num_envs, progress=progress,
                                workers=workers)
    collect_s = time.time() - t0
    root.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(root)  # left by a killed generation (dead pid); a live run's folder is kept
    keep: list[Path] = []
    with staging_dir(root, "torchrl_lamo", keep) as tmp_root:
        with using_minari_root(tmp_root):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                ds = minari.create_dataset_from_buffers(
                    dataset_id=dataset_id,
                    buffer=episodes,
                    env=task.env_id,
                    eval_env=task.env_id,
                    algorithm_name="SAC (TorchRL SACLoss), stopped at D4RL-medium level",
                    author="torchrl-lamo",
                    author_email="n/a",
                    code_permalink="torchrl_lamo/datasets/generate.py",
                    ref_min_score=task.ref_min_score,
                    ref_max_score=task.ref_max_score,
                    description=(
                        f"D4RL-style {task.name}-medium data on {task.env_id}: stochastic rollouts of a SAC "
                        f"policy trained with TorchRL and stopped in the return band {task.medium_band}."
                    ),
                )
            returns = np.array([sum(e.rewards) for e in episodes])
            ds.storage.update_metadata(
                {
                    "torchrl_lamo": json.dumps(
                        {
                            "task": task.name,
                            "seed": seed,
                            "reset_seeds": f"{seed * 10**6}..",
                            "action_noise_seed": seed,
                            "num_envs": num_envs,
                            "requested_transitions": transitions,
                            "policy_file": str(policy_file or st_path.name),
                            "policy_card": card,
                            "return_mean": float(returns.mean()),
                            "return_std": float(returns.std()),
                            "normalized_score": float(task.normalized_score(returns.mean())),
                            "collect_wall_s": round(collect_s, 1),
                        }
                    )
                }
            )
            del ds
        # move into place: namespace metadata first, then one rename of the dataset folder
        ns = "/".join(dataset_id.split("/")[:-1])
        with using_minari_root(root):
            from minari.namespace import create_namespace, list_local_namespaces

            if ns and ns not in list_local_namespaces():
                create_namespace(ns)
        if final.exists():
            keep.append(tmp_root)  # do not throw the new data away: tell the user where it is
            raise FileExistsError(
                f"{final} appeared while generating (another process wrote it); it was left untouched. "
                f"The new dataset is kept at {tmp_root / dataset_id}; use it with "
                f"MINARI_DATASETS_PATH={tmp_root} or move it yourself."
            )
        move_into_place(tmp_root / dataset_id, final)
    return final


def _move_dataset(root: Path, tmp_root: Path, final: Path, dataset_id: str, keep: list) -> None:
    ns = "/".join(dataset_id.split("/")[:-1])
    with using_minari_root(root):
        from minari.namespace import create_namespace, list_local_namespaces

        if ns and ns not in list_local_namespaces():
            create_namespace(ns)
    if final.exists():
        keep.append(tmp_root)
        raise FileExistsError(
            f"{final} appeared while generating (another process wrote it); it was left untouched. "
            f"The new dataset is kept at {tmp_root / dataset_id}; use it with "
            f"MINARI_DATASETS_PATH={tmp_root} or move it yourself."
        )
    move_into_place(tmp_root / dataset_id, final)


def _generate_atari(task: Task, transitions: int, seed: int, root: Path, final: Path, dataset_id: str,
                    progress: bool) -> Path:
    from .atari import generate_atari_dataset

    root.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(root)
    keep: list[Path] = []
    with staging_dir(root, "torchrl_lamo", keep) as tmp_root:
        generate_atari_dataset(task, transitions, seed, final, dataset_id, progress, tmp_root)
        _move_dataset(root, tmp_root, final, dataset_id, keep)
    return final


def _generate_kitchen(task: Task, transitions: int, seed: int, root: Path, final: Path, dataset_id: str,
                      progress: bool) -> Path:
    from .kitchen import generate_kitchen_dataset

    root.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(root)
    keep: list[Path] = []
    with staging_dir(root, "torchrl_lamo", keep) as tmp_root:  # written aside, then one rename
        generate_kitchen_dataset(task, transitions, seed, dataset_id, tmp_root, progress=progress)
        _move_dataset(root, tmp_root, final, dataset_id, keep)
    return final
