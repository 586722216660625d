"""Tasks: the registry of the paper's tasks (env ids, reference returns, paper hyperparameters),
and the package's own environments (``torchrl_lamo/Reacher2d-v0``, registered with gymnasium
on import; the env module itself, and mujoco, load only at ``gym.make``)."""

from .tasks import TASKS, PaperHyperparameters, Task, get_task, known_datasets, known_tasks

__all__ = ["TASKS", "PaperHyperparameters", "Task", "get_task", "known_datasets", "known_tasks", "register_envs"]


def register_envs() -> None:
    """Register this package's gymnasium envs (idempotent)."""
    from gymnasium.envs.registration import register, registry

    if "torchrl_lamo/Reacher2d-v0" not in registry:
        register(id="torchrl_lamo/Reacher2d-v0", entry_point="torchrl_lamo.envs.reacher2d:Reacher2dEnv",
                 max_episode_steps=100)


register_envs()
