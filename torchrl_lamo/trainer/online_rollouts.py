"""The online phase's collection step and its bookkeeping (ODT's rollouts, for
``examples/online_lamo.py``):

* :class:`OnlinePlan`: how the optimiser steps of a run map to rollouts and env steps (the
  offline steps first, then one rollout before each ``updates_per_rollout`` updates);
* :func:`online_return_target`: ODT's fixed optimistic return target of the exploring policy;
* :func:`make_online_env`: the exploration envs, a batched ``SerialEnv`` with the policy's transforms;
* :func:`collect_rollout` and :func:`split_rollout`: one rollout of the collector into the
  trajectory buffer, and a collector batch cut into trajectories;
* :class:`OnlineState`: the counters of the online phase, checkpointed with the run;
* :func:`online_phases`: results.json's ``offline`` and ``online`` sections.

Nothing crosses a rollout boundary but the weights, the buffer, these counters and the RNG
states: each rollout seeds and resets its envs, so a checkpoint between rollouts resumes exactly.
Torch loads on first use only: the config's validation checks the budget with :class:`OnlinePlan`
before any work.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from functools import partial
from typing import TYPE_CHECKING

from .config import UsageError

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDict

__all__ = ["OnlinePlan", "OnlineState", "online_return_target", "rollout_seed", "make_online_env", "collect_rollout",
           "split_rollout", "online_phases"]


@dataclasses.dataclass(frozen=True)
class OnlinePlan:
    """The online budget in optimiser steps: ``offline_steps`` first, then ``online_env_steps //
    frames_per_rollout`` rollouts, each followed by ``updates_per_rollout`` updates; evaluations
    every ``online_eval_every`` env steps (:meth:`check`: they fall between rollouts)."""

    offline_steps: int
    online_env_steps: int
    num_envs: int
    frames_per_rollout: int
    updates_per_rollout: int
    online_eval_every: int

    @classmethod
    def from_config(cls, cfg) -> OnlinePlan:
        return cls(*(int(getattr(cfg, f.name)) for f in dataclasses.fields(cls)))

    def check(self) -> None:
        """One-line :class:`UsageError` unless rollouts split over the envs, and the budget and the
        evaluation period are whole numbers of rollouts (each field already >= 1)."""
        f, n = self.frames_per_rollout, self.num_envs
        if f % n:
            raise UsageError(f"--frames-per-rollout {f} does not split over --num-envs {n}; use a multiple of {n}.")
        if self.online_env_steps % f:
            raise UsageError(f"--online-env-steps {self.online_env_steps}: a whole number of rollouts of "
                             f"--frames-per-rollout {f} is collected; use a multiple of {f}.")
        if self.online_eval_every % f:
            raise UsageError(f"--online-eval-every {self.online_eval_every}: evaluations fall between rollouts; "
                             f"use a multiple of --frames-per-rollout {f}.")

    @property
    def total_steps(self) -> int:
        """Optimiser steps of the run: the offline ones, then the updates after every rollout."""
        return self.offline_steps + self.rollouts_total * self.updates_per_rollout

    @property
    def rollouts_total(self) -> int:
        return self.online_env_steps // self.frames_per_rollout

    @property
    def online_eval_steps(self) -> int:
        """Optimiser steps between two online evaluations."""
        return self.online_eval_every // self.frames_per_rollout * self.updates_per_rollout

    def rollout_at(self, step: int) -> int | None:
        """The rollout collected before step ``step`` (0-based), or None: no rollout there."""
        off, u = self.offline_steps, self.updates_per_rollout
        return (step - off) // u if step >= off and (step - off) % u == 0 else None

    def env_steps_at(self, step: int) -> int:
        """Online env steps collected when step ``step`` is done (its rollout included)."""
        off, u = self.offline_steps, self.updates_per_rollout
        return min(max(0, math.ceil((step - off) / u)), self.rollouts_total) * self.frames_per_rollout


def online_return_target(eval_targets, override: float | None = None) -> float:
    """The return the exploration rollouts are conditioned on: ``override``, or ODT's 2 x the
    highest evaluation target (an optimistic, fixed target)."""
    return override if override is not None else 2.0 * max(eval_targets)


def rollout_seed(seed: int, rollout: int) -> int:
    """The envs' seed of rollout ``rollout`` of run seed ``seed``."""
    # Disjoint from the evaluation episodes' seeds (1e6 x (seed + 1) + ...): 5e8 + ...
    return 500_000_000 + 1_000_000 * int(seed) + 1000 * int(rollout)


def make_online_env(env_id: str, num_envs: int, policy, data, max_steps: int):
    """``num_envs`` envs of ``env_id`` in a ``SerialEnv``, with the transforms of ``policy`` (a
    :class:`~torchrl_lamo.modules.LaMoInferenceWrapper`): observations normalised with the
    offline data's statistics, episodes cut at ``max_steps``."""
    from torchrl.envs import SerialEnv, TransformedEnv

    base = SerialEnv(num_envs, [partial(_sub_env, env_id)] * num_envs)
    return TransformedEnv(base, policy.env_transforms(obs_loc=data.obs_loc, obs_scale=data.obs_scale,
                                                      max_steps=max_steps, double_to_float=False))


def _sub_env(env_id: str):
    from torchrl.envs import DoubleToFloat, GymWrapper, TransformedEnv

    from torchrl_lamo.envs.atari import make_gym_env

    return TransformedEnv(GymWrapper(make_gym_env(env_id)), DoubleToFloat())


class OnlineState:
    """Counters of the online phase, checkpointed with the run: rollouts and env steps done,
    the time spent collecting, the returns of the finished exploration episodes (in order) and
    one row per rollout."""

    def __init__(self):
        self.rollouts, self.env_steps, self.collect_time_s = 0, 0, 0.0
        self.episode_returns: list[float] = []
        self.rollout_log: list[dict] = []

    def state_dict(self) -> dict:
        return {"rollouts": self.rollouts, "env_steps": self.env_steps, "collect_time_s": self.collect_time_s,
                "episode_returns": list(self.episode_returns), "rollout_log_json": json.dumps(self.rollout_log)}

    def load_state_dict(self, sd: dict) -> None:
        self.rollouts, self.env_steps = int(sd["rollouts"]), int(sd["env_steps"])
        self.collect_time_s = float(sd["collect_time_s"])
        self.episode_returns = [float(x) for x in sd["episode_returns"]]
        self.rollout_log = json.loads(sd["rollout_log_json"])


def collect_rollout(collector, env, actor, buffer, state: OnlineState, *, seed: int, rollout: int) -> None:
    """Rollout ``rollout``: the envs seeded from (``seed``, ``rollout``) and reset (the collector
    resets at each batch), one batch of the exploring policy, every trajectory into ``buffer``
    (a :class:`~torchrl_lamo.trainer.online.TrajectoryReplayBuffer`), ``state`` counted on."""
    if state.rollouts != rollout:
        raise RuntimeError(f"rollout {rollout} expected, the online state has {state.rollouts}.")
    import torch

    t0 = time.perf_counter()
    env.set_seed(rollout_seed(seed, rollout))
    was_training = actor.training
    actor.eval()  # no dropout while acting (ODT acts in eval mode)
    try:
        with torch.no_grad():
            batch = next(collector.iterator())
    finally:
        actor.train(was_training)
    pieces = split_rollout(batch.cpu())
    finished = []
    for p in pieces:
        buffer.add_online(p["observation"], p["action"], p["reward"], p["timestep"])
        if p["done"]:
            finished.append(float(p["reward"].double().sum()))
    dt = time.perf_counter() - t0
    state.rollouts += 1
    state.env_steps += int(batch.numel())
    state.collect_time_s += dt
    state.episode_returns.extend(finished)
    state.rollout_log.append({"rollout": rollout, "env_steps": state.env_steps, "trajectories": len(pieces),
                              "finished_episodes": len(finished),
                              "mean_finished_return": sum(finished) / len(finished) if finished else None,
                              "wall_s": dt})


def split_rollout(batch: TensorDict, observation_key: str = "observation", timestep_key: str = "step_count"
                  ) -> list[dict[str, torch.Tensor]]:
    """A collector batch ``[N, T]`` (or ``[T]``) cut into its trajectories, env by env, at the
    ``("next", "done")`` flags: ``[{observation, action, reward, timestep, done}]``. The last piece
    of each env is kept even when its episode goes on past the batch (``done`` False: a
    collector that resets at each batch cuts it there, as a time limit would)."""
    if batch.batch_dims == 1:
        batch = batch.unsqueeze(0)
    batch = batch.reshape(-1, batch.shape[-1])
    done = batch.get(("next", "done")).reshape(batch.shape)
    out = []
    for i in range(batch.shape[0]):
        d = done[i].nonzero().reshape(-1).tolist()
        bounds, s = [], 0
        for e in d:
            bounds.append((s, e + 1, True))
            s = e + 1
        if s < batch.shape[1]:
            bounds.append((s, batch.shape[1], False))
        row = batch[i]
        for a, b, ended in bounds:
            out.append({"observation": row.get(observation_key)[a:b], "action": row.get("action")[a:b],
                        "reward": row.get(("next", "reward"))[a:b].reshape(-1),
                        "timestep": row.get(timestep_key)[a:b].reshape(-1), "done": ended})
    return out


def _summary(rows: list[dict]) -> dict:
    """One evaluation round (a row per target) as its best target's score."""
    best = max(rows, key=lambda r: r["normalized_score"])
    return {"score": best["normalized_score"], "best_target": best["target_return"],
            "mean_return": best["mean_return"],
            "per_target": {f"{r['target_return']:g}": r["normalized_score"] for r in rows}}


def online_phases(evals: list[dict], plan: OnlinePlan, state: OnlineState, buffer, *, target_return: float,
                  init_info: dict | None = None) -> dict:
    """results.json's ``offline`` and ``online`` sections from the trainer's evaluation rows
    (``evals``): the offline score (at step ``plan.offline_steps``; with ``init_info``, the run
    folder's steps and score beside it), the score curve over online env steps, the counters."""
    off = plan.offline_steps
    by_step: dict[int, list] = {}
    for e in evals:
        by_step.setdefault(e["step"], []).append(e)
    offline = {"steps": off, "source": "init-from" if init_info is not None else ("trained here" if off else "none"),
               "score": None}
    if off in by_step:
        offline.update(_summary(by_step[off]))
    if init_info is not None:  # the offline phase is the run folder's training
        offline.update(steps=init_info["run_steps"], run_score=init_info["run_score"])
    curve = [{"step": st, "online_env_steps": plan.env_steps_at(st), **_summary(rows)}
             for st, rows in sorted(by_step.items()) if st >= off]
    coll = state.collect_time_s
    done = curve and curve[-1]["online_env_steps"] == plan.online_env_steps
    return {
        "offline": offline,
        "online": {
            "env_steps": state.env_steps, "total_env_steps": plan.online_env_steps, "rollouts": state.rollouts,
            "total_rollouts": plan.rollouts_total, "num_envs": plan.num_envs,
            "frames_per_rollout": plan.frames_per_rollout, "updates_per_rollout": plan.updates_per_rollout,
            "target_return": target_return, "env_steps_per_s": state.env_steps / coll if coll > 0 else None,
            "collect_time_s": coll, "buffer_trajectories": len(buffer),
            "online_trajectories_added": buffer.online_added, "episode_returns": state.episode_returns,
            "scores": curve, "final_score": curve[-1]["score"] if done else None,
            "rollout_log": state.rollout_log,
        },
    }
