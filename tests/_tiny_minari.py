"""Tiny real Minari datasets for the data tests: a few short Hopper-v5 episodes,
some ending by termination and some by a time limit, written with minari."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np

DATASET_ID = "torchrl_lamo/hopper/medium-v0"


def rollout_episodes(limits=(6, 40, 9, 25, 3, 60, 12, 18), seed=0, scale=0.3):
    """Episodes of Hopper-v5 with random actions; episode i has time limit limits[i]."""
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    eps = []
    for i, limit in enumerate(limits):
        env = gym.make("Hopper-v5", max_episode_steps=limit)
        o, _ = env.reset(seed=seed * 100 + i)
        obs, act, rew, term, trunc = [o], [], [], [], []
        while True:
            a = (rng.uniform(-1, 1, size=3) * scale).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            obs.append(o)
            act.append(a)
            rew.append(float(r))
            term.append(bool(te))
            trunc.append(bool(tr))
            if te or tr:
                break
        env.close()
        eps.append(EpisodeBuffer(id=i, seed=seed * 100 + i, observations=np.stack(obs), actions=np.stack(act),
                                 rewards=rew, terminations=term, truncations=trunc, infos={}))
    return eps


def write_dataset(root, episodes, dataset_id=DATASET_ID):
    import minari

    from torchrl_lamo.data_making.generate import using_minari_root

    with using_minari_root(root):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            minari.create_dataset_from_buffers(
                dataset_id=dataset_id, buffer=episodes, env="Hopper-v5", eval_env="Hopper-v5",
                algorithm_name="random", author="tests", author_email="n/a", code_permalink="tests",
                ref_min_score=-20.272305, ref_max_score=3234.3,
            )
    return root / dataset_id


def load_example(name: str):
    """Import ``examples/<name>.py`` as a module (its ``main(argv)`` is the command line's path)."""
    import importlib.util
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(f"example_{name}", root / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the file executes
    spec.loader.exec_module(mod)
    return mod


def using_data_roots(root):
    """Context manager: the package's data and cache roots (``MINARI_DATASETS_PATH``,
    ``TORCHRL_LAMO_CACHE``) point into ``root`` inside the block, as they were after it."""
    import contextlib
    import os

    @contextlib.contextmanager
    def _roots():
        old = {k: os.environ.get(k) for k in ("MINARI_DATASETS_PATH", "TORCHRL_LAMO_CACHE")}
        os.environ["MINARI_DATASETS_PATH"] = str(root)
        os.environ["TORCHRL_LAMO_CACHE"] = str(root / "cache")
        try:
            yield root
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    return _roots()
