"""The offline data of a run: the dataset resolved (or generated, only when asked and only under
its own name) and ratio-subsampled into a :class:`~torchrl_lamo.datasets.LaMoReplayBuffer`."""

from __future__ import annotations

from .._utils.errors import UsageError
from ..datasets import LaMoReplayBuffer
from ..datasets.frames import FrameReplayBuffer
from ..datasets.resolve import ensure_dataset
from ..envs.tasks import Task, get_task

__all__ = ["load_offline_data", "small_data_warning"]

# Below this many kept trajectories a ratio of a dataset smaller than the canonical one is a
# different regime from the paper's ratio of D4RL's 1M transitions: say so.
FEW_TRAJECTORIES = 5


def load_offline_data(dataset: str, task: Task, *, ratio: float, seed: int, context_len: int, batch_size: int,
                      generate_transitions: int | None = None, data_seed: int = 0, progress: bool = True):
    """Returns ``(buffer, {"generated_this_run": bool, "generation_time_s": float, "resolved": id})``."""
    try:
        dtask = get_task(dataset)
    except ValueError:
        dtask = None  # a path or Minari id: its task is checked after loading
    if dtask is not None and dtask.name != task.name:
        raise UsageError(f"--dataset {dataset} is a {dtask.name} dataset but --env is {task.name}; make them match.")
    name, generated, gen_time = ensure_dataset(dataset, task=task, generate_transitions=generate_transitions,
                                               data_seed=data_seed, progress=progress)
    # Atari: single frames stacked at sampling time (FrameReplayBuffer, torchrl_lamo/datasets/frames.py)
    buffer_cls = FrameReplayBuffer if task.is_atari else LaMoReplayBuffer
    rb = buffer_cls(name, ratio=ratio, seed=seed, context_len=context_len, batch_size=batch_size,
                    allow_download=generate_transitions is None)
    if rb.task is not None and rb.task.name != task.name:
        raise UsageError(f"--dataset {dataset} holds {rb.task.name} data but --env is {task.name}.")
    return rb, {"generated_this_run": generated, "generation_time_s": gen_time, "resolved": name}


def small_data_warning(rb, task: Task) -> str | None:
    """A one-line warning when ``--ratio`` of a dataset smaller than the task's canonical one
    (D4RL's size) keeps fewer than :data:`FEW_TRAJECTORIES` trajectories, else None.

    The paper's ratios are fractions of D4RL's datasets (1M transitions for MuJoCo): ratio 0.01
    keeps ~10K transitions there, but one trajectory of a 50K-transition dataset, a much harder
    regime. Scores of the two are not comparable, and a user who meant the paper's should know."""
    canonical = int(getattr(task, "canonical_transitions", 0) or 0)
    if rb.ratio >= 1.0 or rb.source_num_transitions >= canonical or rb.num_trajectories >= FEW_TRAJECTORIES:
        return None
    at_canonical = rb.ratio * canonical
    return (f"warning: --ratio {rb.ratio:g} of {rb.dataset_id} ({rb.source_num_transitions:,} transitions) keeps "
            f"{rb.num_trajectories} trajector{'y' if rb.num_trajectories == 1 else 'ies'} "
            f"({rb.num_transitions:,} transitions); the paper's ratio {rb.ratio:g} is of the {canonical:,}-transition "
            f"dataset (~{at_canonical:,.0f} transitions): for that regime add --generate-transitions {canonical} "
            f"(or `python -m torchrl_lamo.datasets generate {task.dataset_names[0]}` once).")
