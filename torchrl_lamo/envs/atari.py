"""Atari environments for LaMo's Atari tasks (Breakout, Qbert, Pong), DQN-preprocessed.

One builder, :func:`make_atari_env`, used by the dataset generator, the evaluator and the
tests, so that data and evaluation see exactly the same frames:

* ``gymnasium.make("ALE/<Game>-v5", frameskip=1, repeat_action_probability=0.0,
  full_action_space=False)``: the emulator steps single frames; **no sticky actions** (as the
  Decision Transformer's and LaMo's Atari evaluation, which set ALE's
  ``repeat_action_probability`` to 0), the game's minimal action set (Breakout 4, Pong 6,
  Qbert 6 actions);
* ``gymnasium.wrappers.AtariPreprocessing(noop_max=30, frame_skip=4, screen_size=84,
  grayscale_obs=True, terminal_on_life_loss=False, scale_obs=False)``: the standard DQN
  preprocessing: up to 30 random no-ops at reset (drawn from the env's ``np_random``, so
  ``reset(seed=s)`` fixes them), each action repeated for 4 frames with a max-pool of the last
  two, grey 84 x 84 ``uint8`` frames; an episode **terminates on game over, not on a life
  loss**;
* a time limit of 108,000 emulator frames (ALE's ``max_num_frames_per_episode``, the ALE v5 and
  DT-Atari cap; the reset no-ops count), about :data:`MAX_EPISODE_STEPS` = 27,000 agent steps: an
  episode that reaches it is *truncated*. (ALE's own counter, not a gymnasium ``TimeLimit``, so the
  env spec a dataset records rebuilds the same env with ``minari``'s ``recover_environment``);
* ``gymnasium.wrappers.FrameStackObservation(stack_size=4, padding_type="reset")`` for the
  policy's observation ``[4, 84, 84]`` (oldest frame first; at the start of an episode the reset
  frame is repeated). Datasets store single frames (``frame_stack=1``) and stack them the same
  way at sampling time (:class:`~torchrl_lamo.datasets.FrameReplayBuffer`).

>>> env = make_atari_env("breakout")                  # doctest: +SKIP
>>> obs, info = env.reset(seed=0); obs.shape, obs.dtype   # doctest: +SKIP
((4, 84, 84), dtype('uint8'))
>>> tenv = make_atari_torchrl_env("pong")             # a TorchRL GymWrapper (one-hot actions)  # doctest: +SKIP

``ale-py`` (>= 0.9, which ships the ROMs) and ``opencv-python-headless`` (the resize of
``AtariPreprocessing``) are needed: ``pip install "torchrl-lamo[atari]"``.
"""
from __future__ import annotations

from typing import Any

__all__ = ["ATARI_SETTINGS", "MAX_EPISODE_STEPS", "FRAME_STACK", "is_atari_env_id", "make_atari_env",
           "make_atari_torchrl_env", "make_gym_env", "register_ale"]

MAX_EPISODE_STEPS = 27_000
"""Agent steps per episode at most (108,000 emulator frames at frame skip 4)."""

FRAME_STACK = 4

ATARI_SETTINGS: dict[str, Any] = {
    "frameskip_emulator": 1,
    "repeat_action_probability": 0.0,
    "full_action_space": False,
    "noop_max": 30,
    "frame_skip": 4,
    "screen_size": 84,
    "grayscale_obs": True,
    "terminal_on_life_loss": False,
    "max_episode_steps": MAX_EPISODE_STEPS,
    "frame_stack": FRAME_STACK,
    "frame_stack_padding": "reset",
}
"""The settings :func:`make_atari_env` applies (recorded in datasets and results)."""


def is_atari_env_id(env_id: str) -> bool:
    """``True`` for an ALE id (``"ALE/Breakout-v5"``)."""
    return isinstance(env_id, str) and env_id.startswith("ALE/")


def register_ale() -> None:
    """Register the ``ALE/*`` ids with gymnasium (needs ``ale-py``; a clear error without it)."""
    try:
        import ale_py
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("the Atari tasks need ale-py (which ships the ROMs) and opencv-python-headless: "
                          "pip install 'torchrl-lamo[atari]' (or pip install ale-py opencv-python-headless)") from err
    import gymnasium as gym

    gym.register_envs(ale_py)


def _env_id(task_or_id) -> str:
    if hasattr(task_or_id, "env_id"):
        return task_or_id.env_id
    if is_atari_env_id(task_or_id):
        return task_or_id
    from .tasks import get_task

    return get_task(task_or_id).env_id


def make_atari_env(task_or_id, *, frame_stack: int = FRAME_STACK, max_episode_steps: int = MAX_EPISODE_STEPS,
                   render_mode: str | None = None, noop_max: int = 30):
    """The preprocessed gymnasium env of an Atari task (settings in the module docstring).

    Args:
        task_or_id: a task (``"breakout"``, ``get_task("pong")``) or an ALE id (``"ALE/Qbert-v5"``).
        frame_stack: frames per observation (1: single ``[84, 84]`` frames, the dataset's layout).
        max_episode_steps: time limit in agent steps (ALE's frame cap is set to 4x this).
        render_mode: passed to ``gymnasium.make``.
        noop_max: random no-ops at reset (30, as DQN/DT; 0 for fully deterministic starts).
    """
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

    register_ale()
    env = gym.make(_env_id(task_or_id), frameskip=1, repeat_action_probability=0.0, full_action_space=False,
                   max_num_frames_per_episode=4 * int(max_episode_steps), render_mode=render_mode)
    env = AtariPreprocessing(env, noop_max=noop_max, frame_skip=4, screen_size=84, terminal_on_life_loss=False,
                             grayscale_obs=True, grayscale_newaxis=False, scale_obs=False)
    if frame_stack > 1:
        env = FrameStackObservation(env, stack_size=int(frame_stack), padding_type="reset")
    return env


def make_gym_env(env_id: str, **kwargs):
    """``gymnasium.make(env_id)``, or :func:`make_atari_env` for an ALE id (the evaluator's one entry)."""
    if is_atari_env_id(env_id):
        return make_atari_env(env_id, **kwargs)
    import gymnasium as gym

    return gym.make(env_id, **kwargs)


def make_atari_torchrl_env(task_or_id, *, device="cpu", categorical_action_encoding: bool = False, **kwargs):
    """The same env as a TorchRL env (``GymWrapper``; observation ``uint8 [4, 84, 84]``, one-hot
    actions unless ``categorical_action_encoding``)."""
    from torchrl.envs import GymWrapper

    return GymWrapper(make_atari_env(task_or_id, **kwargs), device=device,
                      categorical_action_encoding=categorical_action_encoding)
