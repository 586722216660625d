"""Batched evaluation of a return-conditioned policy on TorchRL environments.

One evaluation round runs *every* episode of *every* target return at once: a
single :class:`~torchrl.envs.SerialEnv` holds ``len(targets) * episodes`` gymnasium
environments, the :class:`~torchrl_lamo.LaMoInferenceWrapper` keeps the rolling
K-step context of each of them and gets a per-env target return, and each env step
is one actor call on the whole batch. (The reference code runs the episodes one at
a time at batch 1.)

Seeding: sub-env ``i`` is wrapped so that its resets use a fixed seed, i.e. its
episode starts from ``gymnasium_env.reset(seed=seeds[i])``. The episodes of the
different targets share the same seeds (a paired comparison), and the seeds of
round ``r`` are ``episode_seeds(seed, r, episodes)``; every result records them. Discrete
actions (Atari) follow ``eval_action``: ``"sample"`` draws from the softmax of the logits (the
Decision Transformer's Atari evaluation), each episode from its own generator seeded by its seed
and target (64 x seed + target index), so an episode does not depend on the batch it runs in;
``"argmax"`` takes the largest logit (LaMo's released Atari code). Every result row records the
rule (``action_selection``). The envs are built by
:func:`torchrl_lamo.envs.atari.make_gym_env` (``docs/atari.md``).

Capped episodes: an episode that reaches ``max_episode_steps`` without terminating, where that
cap is shorter than the task's own horizon (``Task.max_ep_len``: 1,000 MuJoCo steps, 27,000
Atari agent steps), was cut by the evaluator, not finished: its return is not a game score.
Each episode records ``truncated`` (True for exactly these), each row the count and share
(``n_truncated``, ``truncated_share``), and :func:`capped_note` words it for a score line.

Returns: the return-to-go fed to the actor is ``(target - reward so far) / scale``
(done by the wrapper from TorchRL's ``RewardSum``); an episode's return is the
``episode_reward`` at its first ``done`` (finished envs stay frozen until all are
done, ``break_when_all_done=True``). Scores are D4RL-normalised, in percent.

>>> ev = Evaluator("hopper", targets=[3600, 1800], episodes=10, context_len=20,
...                obs_loc=buffer.obs_loc, obs_scale=buffer.obs_scale)    # doctest: +SKIP
>>> results = ev.evaluate(actor, round_index=0)                          # doctest: +SKIP
>>> results[0]["normalized_score"]                                       # doctest: +SKIP

Long because :class:`Evaluator` (~260 lines) keeps one round's env batch, its seeds, the per-target
contexts and the result rows together: the rows record the exact seeds, caps and action rule the
batch ran with, and splitting the class would pass all of that between files.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Sequence
from functools import partial

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.envs import DoubleToFloat, DTypeCastTransform, GymWrapper, ParallelEnv, SerialEnv, TransformedEnv

from ..modules.backbones.lora import merged_lora
from ..modules.inference import LaMoInferenceWrapper
from ..envs.atari import is_atari_env_id, make_gym_env
from ..envs.tasks import Task, get_task, parse_targets  # noqa: F401 - re-exported (torchrl_lamo.evaluation)

__all__ = ["EVAL_ACTIONS", "Evaluator", "SeededReset", "capped_note", "episode_seeds", "make_eval_env",
           "parse_targets"]

# How a discrete-action policy picks its action in evaluation (continuous actions: the prediction itself).
EVAL_ACTIONS = ("sample", "argmax")


class SeededReset(gym.Wrapper):
    """A gymnasium wrapper whose every ``reset()`` without an explicit seed uses
    ``seed_table[index]`` (a list shared with the evaluator, read at reset time).

    It pins the start state of the (single) episode an evaluation sub-env runs, whatever
    resets TorchRL issues, so the episode is reproducible by ``env.reset(seed=seed)``;
    the evaluator changes the table between rounds without rebuilding the envs.
    """

    def __init__(self, env: gym.Env, seed_table: list, index: int):
        super().__init__(env)
        self.seed_table = seed_table
        self.index = int(index)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed = int(self.seed_table[self.index])
        return self.env.reset(seed=seed, options=options)


def episode_seeds(seed: int, round_index: int, episodes: int) -> list[int]:
    """Seeds of the ``episodes`` evaluation episodes of round ``round_index``.

    Disjoint across rounds and across training seeds (up to 10^6 episodes per seed).
    """
    base = 1_000_000 * (int(seed) + 1) + int(round_index) * int(episodes)
    return [base + j for j in range(int(episodes))]


def _make_sub_env(env_id: str, seed_table: list, index: int) -> TransformedEnv:
    # DoubleToFloat inside each sub-env: SerialEnv's partial steps (some envs done)
    # write the sub-env outputs into float32 buffers.
    env = TransformedEnv(GymWrapper(SeededReset(make_gym_env(env_id), seed_table, index)), DoubleToFloat())
    if is_atari_env_id(env_id):  # uint8 frames -> float32 (exact) for the same reason; scaled by ObservationNorm
        env.append_transform(DTypeCastTransform(torch.uint8, torch.float32, in_keys=["observation"]))
    return env


def _make_serial_chunk(env_id: str, seeds: list) -> SerialEnv:
    return SerialEnv(len(seeds), [partial(_make_sub_env, env_id, seeds, i) for i in range(len(seeds))])


def make_eval_env(
    env_id: str,
    seed_table: list,
    policy: LaMoInferenceWrapper,
    *,
    obs_loc: torch.Tensor | None,
    obs_scale: torch.Tensor | None,
    max_steps: int | None = None,
    device: str | torch.device = "cpu",
    workers: int = 0,
) -> TransformedEnv:
    """``SerialEnv`` of one gymnasium env per entry of ``seed_table`` (env ``i`` resets
    with ``seed_table[i]``, read at reset time), with the policy's transforms.

    With ``workers > 0`` the envs are split into ``workers`` equal chunks, each a ``SerialEnv``
    stepped in its own process (a ``ParallelEnv`` of them, batch ``[workers, n / workers]``).
    The workers get a copy of ``seed_table``: build the env again when the seeds change."""
    n = len(seed_table)
    if workers:
        if n % workers:
            raise ValueError(f"{n} evaluation envs do not split into {workers} equal worker chunks.")
        chunk = n // workers
        table = list(seed_table)  # each worker process holds its own copy
        fns = [partial(_make_serial_chunk, env_id, table[w * chunk:(w + 1) * chunk]) for w in range(workers)]
        base = ParallelEnv(workers, fns, device=device, mp_start_method="spawn")
    else:
        fns = [partial(_make_sub_env, env_id, seed_table, i) for i in range(n)]
        base = SerialEnv(n, fns, device=device)
    env = TransformedEnv(
        base, policy.env_transforms(obs_loc=obs_loc, obs_scale=obs_scale, max_steps=max_steps, double_to_float=False)
    )
    if is_atari_env_id(env_id):  # frames: keep them and the context out of the stored rollout
        from .frames import TrimRollout

        env.append_transform(TrimRollout((policy.observation_key, policy.context_key)))
    return env


class Evaluator:
    """Evaluate a return-conditioned actor on all target returns at once.

    Args:
        task: a :class:`~torchrl_lamo.envs.Task` or its name (``"hopper"``).
        targets: raw target returns (the paper's when ``None``).
        episodes: episodes per target return.
        context_len: ``K`` of the rolling context.
        obs_loc, obs_scale: the training data's observation mean and std.
        return_scale: return-to-go scale (the task's by default).
        max_episode_steps: cap on the episode length (the task's ``max_ep_len`` by default).
        seed: base seed of the evaluation episodes (see :func:`episode_seeds`).
        device: device the actor lives on (the env batch is moved there).
        autocast_dtype: e.g. ``torch.bfloat16`` for CUDA autocast during the actor calls.
        workers: step the envs in this many worker processes (``ParallelEnv`` of equal
            ``SerialEnv`` chunks; the count is lowered to the largest divisor of the number
            of envs); 0 steps them all in this process. Results are identical either way;
            workers pay off where cores are free and episodes are long. The worker env is
            rebuilt each round (its processes hold a copy of the round's seeds).
        compile, compile_mode, compile_backend: ``torch.compile`` the actor in place before
            its first call (:func:`torchrl_lamo._utils.compile.compile_policy`: a ``LaMoActor``'s
            ``predict`` as one graph, else ``module.compile()``; idempotent, state-dict keys
            unchanged). The first round then includes the compile of the no-grad graph.
        merge_lora: run each round with the actor's LoRA adapters merged into copies of its frozen
            weights (:func:`torchrl_lamo.modules.backbones.lora.merged_lora`; the training weights
            are put back bit for bit after). The same actions up to float rounding; done only in
            fp32 without autocast or compile, else the round runs unmerged. Rows record
            ``lora_merged``.
        eval_action: discrete actions only: ``"sample"`` (from the softmax of the logits, one seeded
            stream per episode: DT's Atari protocol) or ``"argmax"`` (LaMo's Atari code).
        rank, world_size: a torchrun run splits each round's ``len(targets) * episodes``
            episodes across its ranks (rank ``r`` runs episodes ``r, r + N, ...`` of the
            target-major layout, with their usual seeds) and gathers the returns, so every rank
            gets the same rows as one process would, in ``1 / N`` of the time. Every rank must
            call :meth:`evaluate` (it is a collective).


    ``evaluate(actor)`` accepts any return-conditioned TensorDict policy that writes
    ``action_pred`` from a ``[B, K]`` context (see :class:`~torchrl_lamo.LaMoInferenceWrapper`):
    a :class:`~torchrl_lamo.LaMoActor`, TorchRL's DT actor, a BC ``TensorDictModule``.
    """

    def __init__(
        self,
        task: Task | str,
        *,
        targets: Sequence[float] | None = None,
        episodes: int = 20,
        context_len: int = 20,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        return_scale: float | None = None,
        max_episode_steps: int | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
        autocast_dtype: torch.dtype | None = None,
        workers: int = 0,
        compile: bool = False,
        compile_mode: str = "default",
        compile_backend: str = "inductor",
        merge_lora: bool = True,
        eval_action: str = "sample",
        rank: int = 0,
        world_size: int = 1,
    ):
        self.task = get_task(task) if isinstance(task, str) else task
        self.targets = parse_targets(targets, self.task)
        if int(episodes) < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}.")
        self.episodes = int(episodes)
        self.context_len = int(context_len)
        self.obs_loc = obs_loc
        self.obs_scale = obs_scale
        self.return_scale = float(return_scale if return_scale is not None else self.task.return_scale)
        self.max_episode_steps = int(max_episode_steps or self.task.max_ep_len)
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}.")
        self.seed = int(seed)
        if eval_action not in EVAL_ACTIONS:
            raise ValueError(f"eval_action must be one of {', '.join(EVAL_ACTIONS)}, got {eval_action!r}.")
        self.eval_action = eval_action
        self.device = torch.device(device)
        self.autocast_dtype = autocast_dtype
        self.compile, self.compile_mode, self.compile_backend = bool(compile), compile_mode, compile_backend
        self.merge_lora = bool(merge_lora)
        self._lora_merged = False
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"rank must be in [0, world_size), got rank {rank} of {world_size}.")
        self.rank, self.world_size = int(rank), int(world_size)
        # This rank's share of the target-major env layout (all of it on one process).
        self._local = list(range(self.rank, self.n_envs, self.world_size))
        n_local = len(self._local)
        self._seed_table: list[int] = [0] * n_local
        if int(workers) < 0:
            raise ValueError(f"workers must be >= 0, got {workers}.")
        self.workers = max((w for w in range(1, min(int(workers), n_local) + 1) if n_local % w == 0),
                           default=0) if workers else 0
        self._env = self._policy = None
        probe = make_gym_env(self.task.env_id)  # Atari: the DQN-preprocessed, frame-stacked env (envs/atari.py)
        space = probe.action_space
        self.obs_shape = tuple(probe.observation_space.shape)
        self.discrete = isinstance(space, gym.spaces.Discrete)
        if self.discrete:  # action indices; the policy sends one-hot actions, no bounds
            space = gym.spaces.Box(-np.inf, np.inf, (int(space.n),))
        self.obs_dim = math.prod(self.obs_shape)
        self.act_dim = int(space.shape[-1])
        probe.close()
        # What each row records as its action rule: continuous policies act with their prediction.
        self.action_selection = self.eval_action if self.discrete else "prediction"
        self.action_low = torch.as_tensor(space.low, dtype=torch.float32)
        self.action_high = torch.as_tensor(space.high, dtype=torch.float32)

    @property
    def n_envs(self) -> int:
        return len(self.targets) * self.episodes

    def evaluate(self, actor, round_index: int = 0, seeds: Sequence[int] | None = None,
                 return_rollout: bool = False):
        """Run one round; returns one dict per target return::

            {target_return, mean_return, std_return, normalized_score, normalized_std, mean_length,
             n_truncated, truncated_share, max_episode_steps, action_selection,
             episodes: [{seed, return, length, truncated, normalized_score}], wall_time_s}

        ``truncated``: the episode was cut by ``max_episode_steps`` before the task's own horizon
        (see the module docstring); its return is then not a full game's.

        With ``return_rollout=True`` also the rollout TensorDict ``[n_envs, T]``
        (env ``i`` ran target ``targets[i // episodes]`` with seed ``seeds[i % episodes]``).
        """
        seeds = list(seeds) if seeds is not None else episode_seeds(self.seed, round_index, self.episodes)
        if len(seeds) != self.episodes:
            raise ValueError(f"Expected {self.episodes} seeds, got {len(seeds)}.")
        # Target-major layout: env i runs target i // episodes with seed seeds[i % episodes].
        self._seed_table[:] = [int(seeds[i % self.episodes]) for i in self._local]
        if self.workers:
            self.close()  # worker processes hold their own copy of the seeds
        if self.compile:
            from .._utils.compile import compile_policy

            compile_policy(actor, mode=self.compile_mode, backend=self.compile_backend)
        start = time.perf_counter()
        if not self._local:  # more ranks than episodes: this one only gathers
            returns, lengths, cut, wall = self._gather(np.zeros(0), np.zeros(0, dtype=np.int64),
                                                       np.zeros(0, dtype=bool), time.perf_counter() - start)
            results = self._summarise(returns, lengths, cut, seeds, wall, env_steps=int(lengths.sum()))
            return (results, None) if return_rollout else results
        policy, env = self._policy_and_env(actor)
        if self.discrete and self.eval_action == "sample":  # DT's Atari protocol: one stream per episode and target
            policy.set_sample_seeds([self._seed_table[j] * 64 + i // self.episodes for j, i in enumerate(self._local)])
        elif self.discrete:  # LaMo's: the largest logit
            policy.set_sample_seeds(None)
        was_training = actor.training
        actor.eval()
        autocast = (
            torch.autocast(self.device.type, dtype=self.autocast_dtype)
            if self.autocast_dtype is not None
            else contextlib.nullcontext()
        )
        # Merged LoRA only where it is exact up to fp32 rounding and eager (a compiled actor would
        # recompile for the merged flag).
        merge = self.merge_lora and self.autocast_dtype is None and not self.compile
        try:
            # The protocol's action is the policy's mean/mode even when the caller explores (an online
            # trainer evaluates from inside its collector's RANDOM exploration).
            with torch.no_grad(), autocast, set_exploration_type(ExplorationType.DETERMINISTIC), \
                    merged_lora(actor) if merge else contextlib.nullcontext(False) as merged:
                self._lora_merged = bool(merged)
                td = env.rollout(
                    self.max_episode_steps,
                    policy,
                    break_when_any_done=False,
                    break_when_all_done=True,
                    auto_cast_to_device=True,
                )
        finally:
            policy.actor = None  # do not keep the caller's actor alive
            actor.train(was_training)
            if self.workers:
                self.close()
        if td.batch_dims > 2:  # [workers, chunk, T] -> [n_envs, T], env order kept
            td = td.reshape(-1, td.shape[-1])
        returns, lengths, terminated = episode_stats(td, with_terminated=True)
        cut = self.capped(lengths, terminated)
        returns, lengths, cut, wall = self._gather(returns, lengths, cut, time.perf_counter() - start)
        results = self._summarise(returns, lengths, cut, seeds, wall, env_steps=int(lengths.sum()))
        return (results, td) if return_rollout else results

    def capped(self, lengths: np.ndarray, terminated: np.ndarray | None) -> np.ndarray:
        """Which episodes the evaluator's step cap cut: they ran ``max_episode_steps`` steps without
        terminating, and the cap is shorter than the task's own horizon (an episode that ends at the
        task's time limit, as every surviving MuJoCo episode does at 1,000, finished its game)."""
        lengths = np.asarray(lengths)
        if self.max_episode_steps >= self.task.max_ep_len:
            return np.zeros(lengths.shape, dtype=bool)
        hit = lengths >= self.max_episode_steps
        return hit if terminated is None else hit & ~np.asarray(terminated, dtype=bool)

    def _gather(self, returns: np.ndarray, lengths: np.ndarray, cut: np.ndarray,
                wall: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """All ranks' episode returns, lengths and capped flags, in the one-process env order, and
        the round's wall time (its slowest rank's): one collective."""
        if self.world_size == 1:
            return returns, lengths, cut, wall
        import torch.distributed as dist

        parts: list = [None] * self.world_size
        dist.all_gather_object(parts, (self._local, returns.tolist(), lengths.tolist(), cut.tolist(), wall))
        all_returns, all_lengths = np.zeros(self.n_envs), np.zeros(self.n_envs, dtype=np.int64)
        all_cut = np.zeros(self.n_envs, dtype=bool)
        for ids, r, ln, c, _ in parts:
            all_returns[ids], all_lengths[ids], all_cut[ids] = r, ln, c
        return all_returns, all_lengths, all_cut, float(max(p[4] for p in parts))

    def _policy_and_env(self, actor):
        if self._env is None:
            target = torch.tensor(self.targets, dtype=torch.float32).repeat_interleave(self.episodes)[self._local]
            if self.workers:
                target = target.reshape(self.workers, -1)
            self._policy = LaMoInferenceWrapper(
                actor,
                context_len=self.context_len,
                target_return=target.to(self.device),
                return_scale=self.return_scale,
                action_low=self.action_low,
                action_high=self.action_high,
                obs_dim=self.obs_dim,
                act_dim=self.act_dim,
                obs_shape=self.obs_shape,
                discrete=self.discrete,
            )
            self._env = make_eval_env(
                self.task.env_id,
                self._seed_table,
                self._policy,
                obs_loc=self.obs_loc,
                obs_scale=self.obs_scale,
                max_steps=self.max_episode_steps,
                device=self.device,
                workers=self.workers,
            )
        self._policy.actor = actor
        return self._policy, self._env

    def close(self) -> None:
        """Close the cached evaluation envs."""
        if self._env is not None:
            self._env.close()
        self._env = self._policy = None

    def _summarise(self, returns: np.ndarray, lengths: np.ndarray, cut: np.ndarray, seeds, wall: float,
                   env_steps: int) -> list[dict]:
        out = []
        for i, tgt in enumerate(self.targets):
            sl = slice(i * self.episodes, (i + 1) * self.episodes)
            r, ln, c = returns[sl], lengths[sl], cut[sl]
            norm = self.task.normalized_score(r)
            out.append(
                {
                    "target_return": float(tgt),
                    "mean_return": float(r.mean()),
                    "std_return": float(r.std()),
                    "normalized_score": float(norm.mean()),
                    "normalized_std": float(norm.std()),
                    "mean_length": float(ln.mean()),
                    "n_truncated": int(c.sum()),
                    "truncated_share": float(c.mean()),
                    "max_episode_steps": self.max_episode_steps,
                    "action_selection": self.action_selection,
                    "lora_merged": self._lora_merged,
                    "episodes": [
                        {"seed": int(s), "return": float(x), "length": int(n), "truncated": bool(t),
                         "normalized_score": float(z)}
                        for s, x, n, t, z in zip(seeds, r, ln, c, norm)
                    ],
                    "wall_time_s": wall,
                    "env_steps_per_s": env_steps / max(wall, 1e-9),
                }
            )
        return out


def episode_stats(td, with_terminated: bool = False):
    """Per-env episode return and length from a ``break_when_all_done`` rollout ``[N, T]`` (and,
    with ``with_terminated``, whether the env itself terminated the episode at its first ``done``;
    ``None`` where the env reports no ``terminated``)."""
    done = td.get(("next", "done")).reshape(td.shape[0], td.shape[1])
    if not bool(done.any(-1).all()):
        raise RuntimeError("Some evaluation episodes did not finish; raise the rollout length.")
    first = done.float().argmax(-1)
    ep_reward = td.get(("next", "episode_reward")).reshape(td.shape[0], td.shape[1])
    idx = torch.arange(td.shape[0])
    returns = ep_reward[idx, first].double().cpu().numpy()
    if not with_terminated:
        return returns, (first + 1).cpu().numpy()
    term = td.get(("next", "terminated"), None)
    terminated = None if term is None else term.reshape(td.shape[0], td.shape[1])[idx, first].cpu().numpy()
    return returns, (first + 1).cpu().numpy(), terminated


def capped_note(rows) -> str:
    """``""``, or a few words for a score line when any of ``rows`` (evaluation result rows, e.g. a
    run's ``evals``) holds capped episodes: their returns are not full games."""
    n = sum(int(r.get("n_truncated") or 0) for r in rows)
    if not n:
        return ""
    total = sum(len(r.get("episodes") or ()) for r in rows)
    caps = sorted({int(r["max_episode_steps"]) for r in rows if r.get("n_truncated") and r.get("max_episode_steps")})
    cap = f" at {', '.join(f'{c:,}' for c in caps)} steps" if caps else ""
    return f"includes {n} of {total} episodes capped{cap} (not full games)"

