"""Find a run's dataset, generating it first when the run asks for that.

This is the one place where reading meets making: :func:`~torchrl_lamo.datasets.resolve_dataset`
only finds data, and a trainer that may generate missing data calls :func:`ensure_dataset`,
which asks the generator (:mod:`torchrl_lamo.data_making.generate`) when nothing resolves.
"""
from __future__ import annotations

import time

from ..datasets.errors import DatasetNotFoundError, UnknownDatasetError
from ..datasets.resolve import (ResolvedDataset, generated_dataset_id, has_generator, is_minari_dir, minari_root,
                                parse_generated_dataset_id, resolve_dataset)
from ..envs.tasks import Task, get_task
from . import generate

__all__ = ["ensure_dataset"]


def ensure_dataset(name: str, *, task: Task | str, generate_transitions: int | None, data_seed: int = 0,
                   progress: bool = True) -> tuple[ResolvedDataset, bool, float]:
    """Resolve ``name`` for the trainers, generating it when asked and allowed.

    Returns ``(resolved, generated_now, generation_seconds)``: ``resolved`` is the
    :class:`~torchrl_lamo.datasets.ResolvedDataset` to load, the one value the rest of a run passes
    on (``LaMoReplayBuffer(resolved)``), so the name is never looked up a second time, where a
    dataset appearing in between could give another answer.

    Generates (from the committed behaviour policy) only when all of these hold:
    ``name`` is exactly the task's canonical name (``"<task>-medium"``) or one of that
    task's generated ids (:func:`generated_dataset_id`), nothing resolves locally, and
    ``generate_transitions`` is set (for a canonical name: the size to generate, written
    under its own sized id unless it is the canonical 1M / seed 0; for an id: the id's own
    size and seed are used). With ``generate_transitions=None`` the Minari remote is tried
    instead. Anything else that does not resolve raises :class:`DatasetNotFoundError`
    listing what was searched. A trainer that finds another process generating the same id waits
    for it and uses its dataset (``generated_now`` False).
    """
    task = get_task(task) if isinstance(task, str) else task
    name = str(name)
    canonical = name in (f"{task.name}-medium", *task.dataset_names)  # Kitchen: kitchen-partial(-medium)
    parsed = parse_generated_dataset_id(name)
    own_id = parsed is not None and parsed[0].name == task.name
    generatable = bool(generate_transitions) and (canonical or own_id) and has_generator(task)
    try:
        return resolve_dataset(name, allow_download=not generate_transitions), False, 0.0
    except UnknownDatasetError:
        raise
    except DatasetNotFoundError as err:
        if not generatable:
            raise
        searched = err.searched
    if canonical:
        n, seed = int(generate_transitions), int(data_seed)
        target = generated_dataset_id(task, n, seed)
    else:
        _, n, seed = parsed
        target = name
    root = minari_root()
    if is_minari_dir(root / target):
        return ResolvedDataset(root / target, target, task, "generated"), False, 0.0
    print(f"Dataset {name!r} not found (searched: {'; '.join(searched)}): generating {target} ({n} transitions, "
          f"seed {seed}) from the " + {"atari": "committed RAM controller", "kitchen": "scripted controller"}.get(
              task.suite, "committed behaviour policy") + "...")
    t0 = time.perf_counter()
    # exist_ok: another trainer may be generating the same id right now; it is waited for and used
    info: dict = {}
    generate.generate_dataset(task.dataset_names[0], transitions=n, seed=seed, dataset_id=target, progress=progress,
                              exist_ok=True, info=info)
    generated = info.get("generated", True)
    return ResolvedDataset(root / target, target, task, "generated"), generated, \
        (time.perf_counter() - t0) if generated else 0.0
