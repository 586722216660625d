"""Reacher2d: the LaMo paper's sparse-reward reaching task, as a gymnasium MuJoCo env.

A two-link planar arm (links 0.55 and 0.50, hinge joints with damping, torque motors
with ``ctrlrange`` [-1, 1]; the model is ``assets/reacher2d.xml``) must bring its
fingertip to a random target.

* action: 2 joint torques, clipped to [-1, 1]^2 before they are applied;
* one env step = 15 MuJoCo steps of 0.01 s (``frame_skip=15``, ``dt=0.15``);
* reward: 1 on a step whose resulting fingertip lies within L1 distance 0.1 of the
  target (``|dx| + |dy| <= 0.1``), else 0; no termination, 100-step episodes
  (``max_episode_steps=100`` of the registration), so a return lies in 0..100;
* observation (12, float64): ``cos(q0), cos(q1), sin(q0), sin(q1), dt * qvel0, dt * qvel1,
  fingertip x, y, target x, y, fingertip - target (x, y)``;
* reset: the target at a uniform angle and a radius uniform in [0.5, 1.0], both joint
  angles uniform in [-pi, pi], joint velocities 0; everything is drawn from the env's
  ``np_random``, so ``reset(seed=s)`` fully determines the episode.

Registered (lazily: this module, and mujoco, are imported only by ``gym.make``) as
``torchrl_lamo/Reacher2d-v0`` when :mod:`torchrl_lamo.envs` is imported.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

__all__ = ["Reacher2dEnv", "ASSET", "ENV_ID", "register"]

ASSET = Path(__file__).resolve().parent / "assets" / "reacher2d.xml"
ENV_ID = "torchrl_lamo/Reacher2d-v0"


def register() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent; :func:`torchrl_lamo.envs.register_envs`)."""
    from . import register_envs

    register_envs()


class Reacher2dEnv(MujocoEnv, utils.EzPickle):
    """The Reacher2d task (see the module docstring)."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"]}

    def __init__(
        self,
        frame_skip: int = 15,
        reach_radius: float = 0.1,
        target_radius: tuple[float, float] = (0.5, 1.0),
        render_mode: str | None = None,
        **kwargs,
    ):
        utils.EzPickle.__init__(self, frame_skip, reach_radius, target_radius, render_mode, **kwargs)
        self.reach_radius = float(reach_radius)
        self.target_radius = (float(target_radius[0]), float(target_radius[1]))
        obs_space = spaces.Box(low=-np.inf, high=np.inf, shape=(12,), dtype=np.float64)
        MujocoEnv.__init__(self, str(ASSET), frame_skip, observation_space=obs_space, render_mode=render_mode,
                           default_camera_config={"distance": 3.0, "elevation": -90.0, "azimuth": 90.0,
                                                  "lookat": np.zeros(3)}, **kwargs)
        self.metadata = {**self.metadata, "render_fps": int(np.round(1.0 / self.dt))}
        self._tip = self.model.site("fingertip").id
        self._target_mocap = int(self.model.body("target").mocapid[0])

    # ------------------------------------------------------------------ helpers
    @property
    def fingertip(self) -> np.ndarray:
        return self.data.site_xpos[self._tip][:2].copy()

    @property
    def target(self) -> np.ndarray:
        return self.data.mocap_pos[self._target_mocap][:2].copy()

    def set_target(self, xy) -> None:
        """Place the target (x, y) and update the kinematics."""
        import mujoco

        self.data.mocap_pos[self._target_mocap][:2] = np.asarray(xy, dtype=np.float64)
        mujoco.mj_forward(self.model, self.data)

    def set_arm(self, qpos, qvel=(0.0, 0.0)) -> None:
        """Place the arm at joint angles ``qpos`` (velocities ``qvel``), keeping the target."""
        target = self.target
        self.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))
        self.set_target(target)

    def _reward(self) -> float:
        return float(np.abs(self.fingertip - self.target).sum() <= self.reach_radius)

    def _get_obs(self) -> np.ndarray:
        q, qd = self.data.qpos.flat[:2], self.data.qvel.flat[:2]
        tip, tgt = self.fingertip, self.target
        return np.concatenate([np.cos(q), np.sin(q), self.dt * qd, tip, tgt, tip - tgt]).astype(np.float64)

    # ------------------------------------------------------------------ gymnasium API
    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.do_simulation(action, self.frame_skip)
        obs = self._get_obs()
        reward = self._reward()
        if self.render_mode == "human":
            self.render()
        dist = np.abs(self.fingertip - self.target).sum()
        return obs, reward, False, False, {"l1_distance": float(dist), "success": bool(reward > 0)}

    def reset_model(self):
        rng = self.np_random
        lo, hi = self.target_radius
        radius = rng.uniform(lo, hi)
        angle = rng.uniform(-np.pi, np.pi)
        qpos = rng.uniform(-np.pi, np.pi, size=self.model.nq)
        self.set_state(qpos, np.zeros(self.model.nv))
        self.set_target([radius * np.cos(angle), radius * np.sin(angle)])
        return self._get_obs()
