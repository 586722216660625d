"""Behaviour policies for the "medium" datasets: the committed actors, their cards, and
batched stochastic rollouts of them (what generation and the cards' evaluations use).

An actor is an MLP -> ``NormalParamExtractor`` acting as ``tanh(loc + scale * eps)``, exactly
as SAC trained it (:mod:`torchrl_lamo.data_making.sac`, the program that makes one). The files
are ``torchrl_lamo/data_making/policies/<task>-medium.{safetensors,json}``; an unreadable policy
or card raises :class:`~torchrl_lamo.datasets.errors.DatasetCorruptError` naming the file.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .._utils.io import atomic_safetensors, atomic_write_json
from .._utils.runtime import num_threads as _num_threads
from .._utils.runtime import versions
from .._utils.seeds import behaviour_seed
from ..datasets.errors import DatasetCorruptError, read_json, reason
from ..envs.tasks import Task, get_task

__all__ = [
    "POLICY_DIR",
    "make_actor_net",
    "load_policy",
    "load_policy_card",
    "policy_path",
    "BatchedPolicy",
    "evaluate_policy",
    "write_policy_card",
]

POLICY_DIR = Path(__file__).resolve().parent / "policies"
HIDDEN = (256, 256)


def policy_path(task: Task | str) -> tuple[Path, Path]:
    """Paths of the committed ``(safetensors, card json)`` for a task's medium policy."""
    task = get_task(task) if isinstance(task, str) else task
    stem = POLICY_DIR / f"{task.name}-medium"
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def make_actor_net(obs_dim: int, act_dim: int, hidden=HIDDEN) -> nn.Module:
    """The actor's parameter network: ``obs -> (loc, scale)`` of a TanhNormal."""
    from tensordict.nn import NormalParamExtractor
    from torchrl.modules import MLP

    return nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=list(hidden), activation_class=nn.ReLU),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )


class BatchedPolicy:
    """A loaded behaviour policy acting on numpy observation batches.

    ``act(obs[N, obs_dim], generator) -> actions[N, act_dim]`` samples
    ``tanh(loc + scale * eps)`` (the SAC TanhNormal policy, as during training)
    or ``tanh(loc)`` when ``deterministic=True``.
    """

    def __init__(self, net: nn.Module, deterministic: bool = False):
        self.net = net.eval()
        self.deterministic = deterministic

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        x = torch.as_tensor(obs, dtype=torch.float32)
        loc, scale = self.net(x)
        if self.deterministic:
            a = torch.tanh(loc)
        else:
            eps = torch.randn(loc.shape, generator=generator, dtype=loc.dtype)
            a = torch.tanh(loc + scale * eps)
        return a.numpy().astype(np.float64)


def _policy_fix(task: Task, path: Path) -> str:
    if path.resolve().parent == POLICY_DIR:
        return (f"restore the committed file (`git checkout -- {path.name}` in {POLICY_DIR}, or reinstall "
                f"torchrl_lamo) or retrain it with `python -m torchrl_lamo.datasets train-policy {task.name}`")
    return f"move it aside and pass another policy, or retrain with `python -m torchrl_lamo.datasets train-policy {task.name}`"


def load_policy(task: Task | str, path: str | os.PathLike | None = None, deterministic: bool = False) -> BatchedPolicy:
    """Load a committed (or given) actor checkpoint as a :class:`BatchedPolicy`.

    Raises:
        FileNotFoundError: no file at the path.
        DatasetCorruptError: the file is not a readable actor of this package (truncated,
            empty, random bytes, other tensors, non-finite weights).
    """
    from safetensors.torch import load_file

    task = get_task(task) if isinstance(task, str) else task
    st_path = Path(path) if path is not None else policy_path(task)[0]
    if not st_path.exists():
        raise FileNotFoundError(
            f"no behaviour policy for {task.name!r} at {st_path}; train one with "
            f"`python -m torchrl_lamo.datasets train-policy {task.name}`"
        )
    fix = _policy_fix(task, st_path)
    try:
        if st_path.stat().st_size == 0:
            raise EOFError("the file is empty")
        state = load_file(str(st_path))
    except Exception as err:  # corrupt file
        raise DatasetCorruptError(f"could not read the behaviour policy {st_path} ({reason(err)}); {fix}") from err
    try:
        w0 = state["0.0.weight"]
        wl = [k for k in state if k.endswith(".weight")]
        last = state[sorted(wl, key=lambda k: int(k.split(".")[1]))[-1]]
        net = make_actor_net(w0.shape[1], last.shape[0] // 2)
        net.load_state_dict(state)
    except Exception as err:
        raise DatasetCorruptError(f"the behaviour policy {st_path} is not an actor of this package "
                                  f"({reason(err)}); {fix}") from err
    if not all(bool(torch.isfinite(v).all()) for v in state.values()):
        raise DatasetCorruptError(f"the behaviour policy {st_path} holds non-finite weights; {fix}")
    return BatchedPolicy(net, deterministic=deterministic)


def load_policy_card(task: Task | str, path: str | os.PathLike | None = None) -> dict:
    """The JSON card of a committed (or given) behaviour policy; a clear error if unreadable."""
    task = get_task(task) if isinstance(task, str) else task
    card_path = Path(path) if path is not None else policy_path(task)[1]
    card = read_json(card_path, "behaviour policy card", _policy_fix(task, card_path))
    if not isinstance(card, dict):
        raise DatasetCorruptError(f"the behaviour policy card {card_path} is not a JSON object; "
                                  f"{_policy_fix(task, card_path)}")
    return card


def _make_gym_env(env_id: str):
    import gymnasium as gym

    return gym.make(env_id)


def evaluate_policy(
    policy: BatchedPolicy,
    env_id: str,
    num_episodes: int = 20,
    seed: int = 0,
    max_steps: int | None = None,
) -> np.ndarray:
    """Run ``num_episodes`` episodes, all envs stepped together with one batched
    policy call per step; returns the undiscounted episode returns (numpy).

    Episode ``i`` is reset with seed ``seed + i``; action noise uses a torch
    generator seeded with ``seed``.
    """
    with _num_threads(1):  # small batched forwards: avoid thread-pool stalls on busy cores
        return _evaluate(policy, env_id, num_episodes, seed, max_steps)


def _evaluate(policy, env_id, num_episodes, seed, max_steps):
    envs = [_make_gym_env(env_id) for _ in range(num_episodes)]
    gen = torch.Generator().manual_seed(seed)
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    returns = np.zeros(num_episodes)
    alive = np.ones(num_episodes, dtype=bool)
    steps = 0
    while alive.any():
        idx = np.flatnonzero(alive)
        act = policy.act(obs[idx], gen)
        for j, i in enumerate(idx):
            o, r, term, trunc, _ = envs[i].step(act[j])
            returns[i] += r
            obs[i] = o
            if term or trunc:
                alive[i] = False
        steps += 1
        if max_steps is not None and steps >= max_steps:
            break
    for e in envs:
        e.close()
    return returns


def write_policy_card(task, net, state, ev, seed, out_dir, rets, band, eval_seed=None, note="in band"):
    """Write the actor (safetensors) and its card (JSON: the training, the stopping evaluation
    ``rets``, a fresh and a deterministic evaluation, versions) to ``out_dir``; returns the card."""
    from tqdm.auto import tqdm

    eval_seed = behaviour_seed("policy_eval", seed) if eval_seed is None else eval_seed
    fresh_seed = behaviour_seed("fresh", seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    st = out_dir / f"{task.name}-medium.safetensors"
    card = out_dir / f"{task.name}-medium.json"
    atomic_safetensors(net.state_dict(), st, metadata={"task": task.name, "env_id": task.env_id})
    det = evaluate_policy(BatchedPolicy(net, deterministic=True), task.env_id, len(rets),
                          seed=behaviour_seed("policy_eval", seed))
    # the stopping evaluation is selected for landing in the band; report a fresh one too
    fresh = evaluate_policy(BatchedPolicy(net), task.env_id, len(rets), seed=fresh_seed)
    info = {
        "task": task.name,
        "env_id": task.env_id,
        "algorithm": "SAC (torchrl.objectives.SACLoss, SoftUpdate tau=0.005, gamma=0.99, auto temperature)",
        "actor": {"hidden": list(HIDDEN), "distribution": "TanhNormal", "scale_mapping": "biased_softplus_1.0"},
        "train_env_steps": state["frames"],
        "gradient_updates": state["updates"],
        "train_wall_time_s": round(state["wall_s"], 1),
        "seed": seed,
        "medium_band": list(band),
        "train_command": f"python -m torchrl_lamo.datasets train-policy {task.name} --seed {seed}",
        "eval": {
            "episodes": int(len(rets)),
            "policy": "stochastic (tanh(loc + scale * eps)), as used for dataset generation",
            "return_mean": float(rets.mean()),
            "return_std": float(rets.std()),
            "normalized_score": float(task.normalized_score(rets.mean())),
            "reset_seeds": f"{eval_seed}..{eval_seed + len(rets) - 1}",
        },
        "eval_independent": {
            "episodes": int(len(fresh)),
            "policy": "stochastic, fresh reset seeds (not used for the stopping decision)",
            "return_mean": float(fresh.mean()),
            "return_std": float(fresh.std()),
            "normalized_score": float(task.normalized_score(fresh.mean())),
            "reset_seeds": f"{fresh_seed}..{fresh_seed + len(fresh) - 1}",
        },
        "eval_deterministic": {"return_mean": float(det.mean()), "return_std": float(det.std())},
        "eval_history": state["evals"],
        "versions": versions(),
    }
    atomic_write_json(card, info)
    tqdm.write(f"[train-policy] {task.name}: {note} {tuple(band)} -> wrote {st} and {card}")
    return info
