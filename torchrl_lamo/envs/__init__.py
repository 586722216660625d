"""Tasks: the registry of the paper's tasks (env ids, reference returns, paper hyperparameters)."""

from .tasks import TASKS, PaperHyperparameters, Task, get_task, known_datasets, known_tasks

__all__ = ["TASKS", "PaperHyperparameters", "Task", "get_task", "known_datasets", "known_tasks"]
