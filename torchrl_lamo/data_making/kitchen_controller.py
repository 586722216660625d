"""Local Franka Kitchen data: a scripted end-effector controller that performs the four kitchen
subtasks in the real ``FrankaKitchen-v1`` simulation, recorded in the layout of Minari's
``D4RL/kitchen/*`` ports (``python -m torchrl_lamo.datasets generate kitchen-partial``).

The controller (:class:`KitchenScriptedController`) is a scripted demonstrator, not a policy on
observations: it reads the simulator's state (site positions, joint angles, the arm Jacobian from
``mujoco.mj_jacSite``) and follows, per subtask, a short list of end-effector waypoints:

* every step it asks for the Cartesian velocity ``v = 6 (p* - p)`` (at most 0.9 m/s) and an
  angular velocity that holds the gripper's starting orientation (turned about the vertical by a
  waypoint's yaw), maps ``[v, w]`` to the 7 arm joint velocities by damped least squares
  (``dq = J^T (J J^T + 0.05^2 I)^-1 [v, w]``; joints at a limit that the solution pushes further
  are taken out and the solve repeated), adds a null-space pull towards a rest posture, and a
  gravity feed-forward ``qfrc_bias / kp / dt`` (the env turns a velocity into the position target
  ``q + v dt`` of stiff position servos, which otherwise sag several cm under gravity);
* the action is that joint velocity over the env's 2 rad/s action scale, the gripper command
  (+1 open, -1 close, both fingers), plus Gaussian noise (``noise``, default 0.05) on all 9;
* a waypoint is reached when the end effector is within its tolerance (or after 40 steps, so a
  missed subtask does not stall the rest); the waypoints that move an object are skipped as soon
  as the env's own completion test (distance to the goal < 0.3) holds for that subtask.

Subtasks, in D4RL's order (each ends at a back-off point clear of the object):

* ``microwave``: in front of the handle with the gripper open, onto it, close, then pull along
  the door's arc about its hinge (yawing the gripper with the door) towards -0.6 rad, let go;
* ``kettle``: above and behind the kettle, down behind its body, push it forward (+y) towards
  the top-left burner (done once it is within 0.3 of its goal pose; it is pushed, not lifted);
* ``light switch``: right of the switch lever at its height, push it left;
* ``slide cabinet``: left of the door's handle, push it right.

Waypoints are jittered per episode (uniform, +-``jitter`` m) so episodes differ beyond the
action noise. :func:`evaluate_controller` measures subtasks per episode (docs/kitchen.md).

Which subtasks an episode attempts (:func:`episode_subtasks`, :data:`FULL_PLAN_PROBABILITY`), by
dataset, after D4RL's three: ``kitchen-complete``, all four in every episode; ``kitchen-partial``,
all four with probability 1/2, else a random non-empty proper subset (each of the 14 equally
likely, in D4RL's order), so only part of the episodes solve the whole task; ``kitchen-mixed``,
always such a subset, never all four.
An episode that completes all four ends with a termination (the env's), the others at the
280-step limit. :func:`collect_kitchen_episodes` records them as Minari ``EpisodeBuffer`` s with
the env's dict observation (``observation`` 59, ``achieved_goal``/``desired_goal`` dicts per task);
:func:`generate_kitchen_dataset` writes them (the caller stages the folder and renames it into
place, :func:`torchrl_lamo.data_making.generate_dataset`).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["SCRIPTED_SUBTASKS", "FULL_PLAN_PROBABILITY", "KitchenScriptedController", "episode_subtasks",
           "make_recording_env", "collect_kitchen_episodes", "evaluate_controller", "generate_kitchen_dataset"]

SCRIPTED_SUBTASKS = ("microwave", "kettle", "light switch", "slide cabinet")
"""The subtasks the controller can perform, in the order it performs them (D4RL's)."""

FULL_PLAN_PROBABILITY = {"kitchen-complete": 1.0, "kitchen-partial": 0.5, "kitchen-mixed": 0.0}
"""Per dataset, the share of episodes that attempt all four subtasks (the others: a random subset)."""

_KP, _VMAX = 6.0, 0.9  # Cartesian gain (1/s) and speed cap (m/s)
_REST = np.array([0.0, -0.8, 0.0, -2.2, 0.0, 1.6, 0.8])  # null-space posture: away from joint 2's limit
_MICROWAVE_HINGE_XY = np.array([-1.128, 0.455])  # the microwave door's hinge axis (vertical), world frame


@dataclass
class _Waypoint:
    pos: np.ndarray
    grip: float  # +1 open, -1 close
    tol: float = 0.02  # m
    hold: int = 1  # steps inside tol before the next one
    yaw: float = 0.0  # gripper yaw about world z, relative to the start orientation (rad)
    timeout: int = 40
    task: str | None = None  # a waypoint of this subtask's motion: skipped once the subtask is done


class KitchenScriptedController:
    """Scripted end-effector waypoint controller on a ``KitchenEnv`` (the gymnasium-robotics env,
    ``env.unwrapped``). Call :meth:`reset` after each env reset, then ``controller()`` for the
    next 9-dim action (float64 in [-1, 1]).

    Args:
        env: the env (any wrapper of gymnasium-robotics' ``KitchenEnv``).
        subtasks: which of :data:`SCRIPTED_SUBTASKS` to perform (in the order given).
        noise: std of the Gaussian action noise (action units; the action scale is 2 rad/s).
        jitter: half-width of the uniform per-episode waypoint jitter (m).
        rng: a ``numpy.random.Generator`` (noise and jitter).
    """

    def __init__(self, env, subtasks=SCRIPTED_SUBTASKS, noise: float = 0.05, jitter: float = 0.005,
                 rng: np.random.Generator | None = None):
        import mujoco

        bad = [s for s in subtasks if s not in SCRIPTED_SUBTASKS]
        if bad:
            raise ValueError(f"subtasks {bad} are not scripted; choose from {list(SCRIPTED_SUBTASKS)}")
        self._mj = mujoco
        self.kitchen = env.unwrapped
        self.model, self.data = self.kitchen.model, self.kitchen.data
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self.subtasks, self.noise, self.jitter = tuple(subtasks), float(noise), float(jitter)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.dt = float(self.kitchen.robot_env.dt)
        self.gain = self.model.actuator_gainprm[:7, 0].copy()
        self.lo, self.hi = self.model.jnt_range[:7, 0] + 0.05, self.model.jnt_range[:7, 1] - 0.05
        self.reset()

    # ------------------------------------------------------------------ plan
    def reset(self) -> None:
        """Build this episode's waypoints from the current (just reset) simulation."""
        self.R0 = self.data.site_xmat[self.site].reshape(3, 3).copy()
        self.plan: list[_Waypoint] = []
        for name in self.subtasks:
            self.plan += getattr(self, "_plan_" + name.replace(" ", "_"))()
        self.index, self.inside, self.elapsed = 0, 0, 0

    def _site(self, name: str) -> np.ndarray:
        sid = self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_SITE, name)
        return self.data.site_xpos[sid].copy() + self.rng.uniform(-self.jitter, self.jitter, 3)

    def _plan_microwave(self) -> list[_Waypoint]:
        h = self._site("microhandle_site")
        hinge = np.array([*_MICROWAVE_HINGE_XY, h[2]])
        off = h - hinge
        r, a0 = np.hypot(off[0], off[1]), np.arctan2(off[1], off[0])
        arc = [_Waypoint(hinge + r * np.array([np.cos(a0 + th), np.sin(a0 + th), 0.0]), -1, tol=0.03, yaw=th,
                         task="microwave") for th in np.linspace(-0.15, -0.6, 4)]
        last = arc[-1].pos.copy()
        return [_Waypoint(h + [0, -0.15, 0], +1),  # in front of the handle, gripper open
                _Waypoint(h, +1, tol=0.01, hold=3),  # onto it
                _Waypoint(h, -1, tol=0.05, hold=8),  # close on it
                *arc,  # pull along the door's arc
                _Waypoint(last, +1, tol=0.05, hold=4, yaw=-0.6),  # let go
                _Waypoint(last + [0.15, -0.1, 0.1], +1, tol=0.04, yaw=-0.5)]  # back off, away from the door

    def _plan_kettle(self) -> list[_Waypoint]:
        k = self._site("kettle_site")  # the top of the handle; the body is a 0.24 m box below it
        return [_Waypoint(k + [0.0, -0.20, 0.02], +1, tol=0.03),  # above and behind the kettle
                _Waypoint(k + [0.0, -0.17, -0.19], +1, tol=0.02),  # down, behind its body
                *[_Waypoint(k + [0.01, y, -0.19], +1, tol=0.03, task="kettle") for y in (0.05, 0.20)],  # push it
                _Waypoint(k + [0.01, 0.0, 0.12], +1, tol=0.05)]  # back and up

    def _plan_light_switch(self) -> list[_Waypoint]:
        s = self._site("light_site")
        return [_Waypoint(s + [0.10, -0.10, 0.0], +1, tol=0.03),  # in front, right of the lever
                _Waypoint(s + [0.10, -0.03, 0.0], +1),
                _Waypoint(s + [-0.09, -0.03, 0.0], +1, tol=0.03, task="light switch"),  # push it left
                _Waypoint(s + [-0.09, -0.12, 0.0], +1, tol=0.05)]  # back off

    def _plan_slide_cabinet(self) -> list[_Waypoint]:
        s = self._site("slide_site")
        return [_Waypoint(s + [-0.10, -0.15, 0.0], +1, tol=0.03),  # in front, left of the handle
                _Waypoint(s + [-0.08, 0.0, 0.0], +1),
                _Waypoint(s + [0.20, 0.0, 0.0], +1, tol=0.03, task="slide cabinet"),  # push it right
                _Waypoint(s + [0.20, -0.15, 0.0], +1, tol=0.05)]

    # ------------------------------------------------------------------ control
    def _joint_velocity(self, target: np.ndarray, yaw: float) -> np.ndarray:
        mj, m, d = self._mj, self.model, self.data
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mj.mj_jacSite(m, d, jp, jr, self.site)
        J = np.vstack([jp[:, :7], jr[:, :7]])
        v = _KP * (target - d.site_xpos[self.site])
        speed = np.linalg.norm(v)
        if speed > _VMAX:
            v *= _VMAX / speed
        c, s = np.cos(yaw), np.sin(yaw)
        Rt = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ self.R0
        R = d.site_xmat[self.site].reshape(3, 3)
        w = 2.0 * 0.5 * sum(np.cross(R[:, i], Rt[:, i]) for i in range(3))  # small-angle orientation error
        x, q = np.concatenate([v, w]), d.qpos[:7]
        free = np.ones(7, dtype=bool)
        for _ in range(3):  # joints at a limit that the solution pushes further: drop them, solve again
            Jf = J[:, free]
            dq = np.zeros(7)
            dq[free] = Jf.T @ np.linalg.solve(Jf @ Jf.T + 0.05**2 * np.eye(6), x)
            null = np.eye(int(free.sum())) - np.linalg.pinv(Jf) @ Jf
            dq[free] += null @ (0.5 * (_REST - q)[free])
            stuck = ((q <= self.lo) & (dq < 0)) | ((q >= self.hi) & (dq > 0))
            if not stuck.any():
                break
            free &= ~stuck
            dq[~free] = 0.0
        # the env turns a velocity into a position target q + v dt for stiff position servos:
        # add the offset that holds the arm against gravity (qfrc_bias / kp), as a velocity
        return dq + d.qfrc_bias[:7] / self.gain / self.dt

    def __call__(self, observation=None) -> np.ndarray:
        wp = self.plan[self.index]
        action = np.empty(9)
        action[:7] = self._joint_velocity(wp.pos, wp.yaw) / 2.0  # FrankaRobot scales actions by 2 rad/s
        action[7:] = wp.grip
        action += self.rng.normal(0.0, self.noise, 9)
        self._advance(wp)
        return np.clip(action, -1.0, 1.0)

    def done(self, task: str) -> bool:
        """The env's own completion test for ``task`` on the simulator state (distance to its goal)."""
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import (BONUS_THRESH, OBS_ELEMENT_GOALS,
                                                                        OBS_ELEMENT_INDICES)

        return np.linalg.norm(self.data.qpos[OBS_ELEMENT_INDICES[task]] - OBS_ELEMENT_GOALS[task]) < BONUS_THRESH

    def _advance(self, wp: _Waypoint) -> None:
        err = np.linalg.norm(wp.pos - self.data.site_xpos[self.site])
        self.inside = self.inside + 1 if err < wp.tol else 0
        self.elapsed += 1
        if wp.task is not None and self.done(wp.task):  # done: skip the rest of its motion (to its back-off)
            while self.index < len(self.plan) - 1 and self.plan[self.index].task == wp.task:
                self.index += 1
            self.inside, self.elapsed = 0, 0
        elif (self.inside >= wp.hold or self.elapsed >= wp.timeout) and self.index < len(self.plan) - 1:
            self.index, self.inside, self.elapsed = self.index + 1, 0, 0


# ---------------------------------------------------------------------- recording
def make_recording_env():
    """The dict-observation env the D4RL ports record (``FrankaKitchen-v1`` with the four tasks,
    the mujoco-4 shim, the 280-step limit): ``torchrl_lamo/Kitchen-v1`` without its flattening."""
    import gymnasium as gym

    from ..envs.kitchen import make_kitchen_env

    return gym.wrappers.TimeLimit(make_kitchen_env().env, max_episode_steps=280)


def _stack(frames):
    """A list of (nested) dict observations -> the dict of stacked arrays Minari stores."""
    if isinstance(frames[0], dict):
        return {k: _stack([f[k] for f in frames]) for k in frames[0]}
    return np.stack(frames).astype(np.float64)


def episode_subtasks(rng: np.random.Generator, full: float = 0.5) -> tuple[str, ...]:
    """One episode's plan: all four subtasks with probability ``full``, else one of the 14 non-empty
    proper subsets (uniformly), in D4RL's order."""
    if rng.random() < full:
        return SCRIPTED_SUBTASKS
    mask = int(rng.integers(1, 2 ** len(SCRIPTED_SUBTASKS) - 1))  # 1..14: not empty, not all four
    return tuple(s for i, s in enumerate(SCRIPTED_SUBTASKS) if mask >> i & 1)


def _episode(env, seed: int, rng, subtasks, noise: float):
    """One recorded episode: (observations, actions, rewards, terminations, truncations, completed)."""
    obs, _ = env.reset(seed=seed)
    ctrl = KitchenScriptedController(env, subtasks, noise=noise, rng=rng)
    frames, act, rew, term, trunc, done = [obs], [], [], [], [], []
    while True:
        a = ctrl(obs).astype(np.float32)  # stepped as stored, so the data replay exactly
        obs, r, te, tr, info = env.step(a)
        frames.append(obs), act.append(a), rew.append(float(r))
        term.append(bool(te)), trunc.append(bool(tr))
        done += info["step_task_completions"]
        if te or tr:
            return frames, act, rew, term, trunc, done


def collect_kitchen_episodes(transitions: int, seed: int = 0, noise: float = 0.05, full: float = 0.5,
                             progress: bool = True):
    """Whole scripted episodes until at least ``transitions`` steps: Minari ``EpisodeBuffer`` s
    (episode ``k`` reset with seed ``seed * 10**6 + k``; its plan (:func:`episode_subtasks`), jitter
    and noise from ``numpy.random.default_rng([seed, k])``), and per episode its
    ``(planned, completed)`` subtasks."""
    from minari.data_collector import EpisodeBuffer
    from tqdm.auto import tqdm

    env = make_recording_env()
    episodes, completed, total = [], [], 0
    bar = tqdm(total=transitions, desc="generate kitchen (scripted)", unit="step", disable=not progress)
    try:
        while total < transitions:
            k = len(episodes)
            rng = np.random.default_rng([seed, k])
            plan = episode_subtasks(rng, full)
            frames, act, rew, term, trunc, done = _episode(env, seed * 10**6 + k, rng, plan, noise)
            episodes.append(EpisodeBuffer(id=k, seed=seed * 10**6 + k, observations=_stack(frames),
                                          actions=np.stack(act), rewards=rew, terminations=term,
                                          truncations=trunc, infos={}))
            completed.append((plan, done))
            total += len(rew)
            bar.update(len(rew))
    finally:
        bar.close()
        env.close()
    return episodes, completed


def evaluate_controller(episodes: int = 20, seed: int = 0, subtasks=SCRIPTED_SUBTASKS, noise: float = 0.05) -> dict:
    """Run the controller with ``subtasks`` (default all four) ``episodes`` times (reset seeds
    ``seed * 10**6 + k``, rng ``default_rng([seed, k])``): mean subtasks completed per episode and
    the success rate of each subtask."""
    env = make_recording_env()
    done = []
    try:
        for k in range(episodes):
            done.append(_episode(env, seed * 10**6 + k, np.random.default_rng([seed, k]), subtasks, noise)[-1])
    finally:
        env.close()
    counts = np.array([len(d) for d in done], dtype=float)
    return {"episodes": episodes, "seed": seed, "noise": noise, "subtasks_per_episode": float(counts.mean()),
            "subtasks_per_episode_std": float(counts.std()),
            "success_rate": {s: float(np.mean([s in d for d in done])) for s in subtasks}}


def generate_kitchen_dataset(task, transitions: int, seed: int, dataset_id: str, tmp_root: Path,
                             progress: bool = True, noise: float = 0.05) -> None:
    """Write the Minari dataset ``dataset_id`` of scripted episodes under ``tmp_root`` (the caller
    moves it into place)."""
    import warnings

    import minari

    from .minari_writing import using_minari_root

    full = FULL_PLAN_PROBABILITY[task.name]
    t0 = time.time()
    episodes, plans = collect_kitchen_episodes(transitions, seed=seed, noise=noise, full=full, progress=progress)
    collect_s = time.time() - t0
    env = make_recording_env()
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    returns = np.array([sum(e.rewards) for e in episodes])
    with using_minari_root(tmp_root), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ds = minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=episodes, env=task.env_id, eval_env=task.env_id,
            observation_space=obs_space, action_space=act_space,
            algorithm_name=f"scripted end-effector controller (damped least squares), action noise {noise}; "
                           f"all four subtasks in {full:.0%} of the episodes, a random subset else",
            author="torchrl-lamo", author_email="n/a", code_permalink="torchrl_lamo/data_making/kitchen_controller.py",
            ref_min_score=task.ref_min_score, ref_max_score=task.ref_max_score,
            description=(f"{task.name}-style data on FrankaKitchen-v1 (tasks microwave, kettle, light switch, "
                         "slide cabinet): a scripted end-effector controller opens the microwave, pushes the kettle "
                         "to the top-left burner, turns on the light and opens the slide cabinet; "
                         f"{full:.0%} of the episodes attempt all four, the others a random subset. Dict "
                         "observations as D4RL/kitchen/*; torchrl_lamo/data_making/kitchen_controller.py."),
        )
        ds.storage.update_metadata({"torchrl_lamo": json.dumps({
            "task": task.name, "seed": seed, "reset_seeds": f"{seed * 10**6}..",
            "controller_rng": "numpy.random.default_rng([seed, episode])", "action_noise": noise,
            "scripted_subtasks": list(SCRIPTED_SUBTASKS), "full_plan_probability": full,
            "requested_transitions": transitions, "episodes": len(episodes),
            "subtasks_planned_per_episode": float(np.mean([len(p) for p, _ in plans])),
            "subtasks_completed_per_episode": float(np.mean([len(c) for _, c in plans])),
            "planned_subtasks_completed": float(np.mean([set(p) <= set(c) for p, c in plans])),
            "return_mean": float(returns.mean()), "return_std": float(returns.std()),
            "normalized_score": float(task.normalized_score(returns.mean())), "collect_wall_s": round(collect_s, 1),
        })})
        del ds
