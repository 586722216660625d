"""Generate a D4RL-style "medium" Minari dataset from a committed behaviour policy.

``python -m torchrl_lamo.datasets generate hopper-medium [--transitions N] [--seed S] [--out DIR]``

Many gymnasium environments are stepped together and the SAC actor acts on the
whole batch of observations at once (one forward pass per step), sampling
``tanh(loc + scale * eps)`` exactly as during SAC training, like D4RL's medium
data. Whole episodes are collected until at least ``N`` transitions are stored
(episodes that are still running when the budget is reached are dropped, so
every episode ends with a real termination or the task's time limit: 1000 steps for the
MuJoCo ``-v5`` tasks, 100 for ``torchrl_lamo/Reacher2d-v0``).

The dataset is written with ``minari.create_dataset_from_buffers`` (HDF5,
D4RL reference scores, eval env spec) into a temporary Minari root next to the
destination and renamed into place at the end, so an interrupted run leaves
nothing half-made; an existing dataset is never overwritten or deleted. A staging
folder left by a killed run (its pid is recorded in the name) is removed by the next
generation into the same root. Seeds and the policy card are stored in the dataset metadata.

The dataset id is :func:`~torchrl_lamo.datasets.resolve.generated_dataset_id`: the canonical
``torchrl_lamo/<task>/medium-v0`` only for 1,000,000 transitions and seed 0, a sized id such
as ``torchrl_lamo/hopper/medium-50k-seed0-v0`` otherwise.
"""
from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from ..envs.tasks import Task, get_task
from ..datasets._staging import move_into_place, remove_stale_staging, staging_dir
from ..datasets.errors import DataRootError
from ..datasets.resolve import generated_dataset_id, minari_root
from .minari_writing import using_minari_root
from .mujoco_rollouts import collect_episodes

__all__ = ["generate_dataset", "collect_episodes", "using_minari_root", "check_data_root", "MAX_NUM_ENVS"]


MAX_NUM_ENVS = 4096
"""Most environments stepped together (each MuJoCo env holds a model and data: thousands exhaust memory)."""

_NOTE = "generate"


def _say(msg: str) -> None:
    import sys

    print(msg, file=sys.stderr, flush=True)


def _root_fix(root: Path, out_given: bool) -> str:
    flag = "--out" if out_given else "MINARI_DATASETS_PATH (or `generate --out`)"
    return f"point {flag} at a writable folder with room for the data"


def check_data_root(root: str | os.PathLike, out_given: bool = False) -> None:
    """Raise :class:`DataRootError` (one line naming the root and the fix) if datasets cannot be
    written under ``root``: a file, under a file, read-only, no permission. Creates ``root``."""
    from ..datasets._staging import write_problem

    root = Path(root)
    problem = write_problem(root)
    if problem is not None:
        raise DataRootError(f"the Minari datasets root {root} cannot take a new dataset: {problem}; "
                            f"nothing was generated. To fix: {_root_fix(root, out_given)}.")


def _bytes_per_transition(task: Task, policy) -> int | None:
    """A generous size of one stored transition (HDF5, float64 observations), or None if unknown."""
    if task.is_atari:
        return 84 * 84 + 64  # one uint8 frame per step
    if policy is None:
        return None
    obs_dim = int(next(policy.net.parameters()).shape[1])
    with torch.no_grad():
        act_dim = int(policy.net(torch.zeros(1, obs_dim))[0].shape[-1])
    return int(1.5 * (8 * obs_dim + 4 * act_dim + 10)) + 1  # measured ~150 B for Hopper (11, 3)


def _check_free_space(root: Path, task: Task, transitions: int, policy, out_given: bool) -> None:
    import shutil

    per = _bytes_per_transition(task, policy)
    if per is None:
        return
    need = transitions * per + (8 << 20)
    free = shutil.disk_usage(root).free
    if free < need:
        raise DataRootError(
            f"the Minari datasets root {root} has {free / 2**20:,.0f} MiB free; {transitions:,} {task.name} "
            f"transitions need about {need / 2**20:,.0f} MiB; nothing was generated. Free space there, "
            f"or {_root_fix(root, out_given)}.")


def _is_out_of_space(err: BaseException, root: Path) -> bool:
    import errno
    import shutil

    for e in (err, err.__cause__, err.__context__):
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if e is not None and ("No space left" in str(e) or "Disk quota" in str(e)):
            return True
    try:  # h5py reports a full disk as a generic write error
        return shutil.disk_usage(root).free < (16 << 20)
    except OSError:
        return False


@contextmanager
def _signals_raise(what: str):
    """SIGTERM (and SIGINT, already a ``KeyboardInterrupt``) unwind the generation, so that its
    staging folder and env workers are cleaned up, as :class:`GenerationInterrupted` (143).

    Only where the default action would kill the process at once: a handler someone else
    installed (a trainer, torchrun) is left as it is."""
    import signal
    import threading

    from ..datasets.errors import GenerationInterrupted

    def on_term(signum, frame):
        raise GenerationInterrupted(f"{signal.Signals(signum).name} while {what}", 128 + signum)

    installed = threading.current_thread() is threading.main_thread() and \
        signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    if installed:
        signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        if installed:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _request(task: Task, seed: int, transitions: int, policy_file, num_envs: int) -> dict:
    """What a generation's data depend on, as its ``torchrl_lamo`` metadata records it."""
    if task.is_atari or task.is_kitchen:  # fixed controllers: the id (size, seed) says it all
        return {}
    from .behaviour import policy_path

    return {"seed": seed, "requested_transitions": transitions,
            "policy_file": str(policy_file or policy_path(task)[0].name), "num_envs": num_envs}


def _differs(final: Path, request: dict) -> str | None:
    """How the dataset at ``final`` differs from ``request`` (None: the same generation)."""
    if not request:
        return None
    try:
        meta = json.loads((final / "data" / "metadata.json").read_text(encoding="utf-8"))
        ours = json.loads(meta["torchrl_lamo"])
    except Exception:  # noqa: BLE001 - unreadable or not ours: not known to be the same
        return "its metadata records no generation of this package"
    diff = [f"{k} {ours.get(k)!r} (asked: {v!r})" for k, v in request.items() if ours.get(k) != v]
    return "; ".join(diff) or None


def generate_dataset(
    name: str = "hopper-medium",
    transitions: int | None = None,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    policy_file: str | os.PathLike | None = None,
    num_envs: int = 32,
    dataset_id: str | None = None,
    progress: bool = True,
    workers: int = 0,
    exist_ok: bool = False,
    info: dict | None = None,
) -> Path:
    """Generate the dataset ``name`` and return its Minari dataset directory.

    Args:
        name: ``"hopper-medium"``, ``"halfcheetah-medium"``, ``"walker2d-medium"``, ``"reacher2d-medium"``,
            an Atari ``"<game>-medium"`` or ``"kitchen-complete"`` / ``"kitchen-partial"`` /
            ``"kitchen-mixed"`` (the scripted Kitchen controller, :mod:`torchrl_lamo.data_making.kitchen_controller`).
        transitions: minimum number of transitions (whole episodes are kept); default the task's
            canonical size (1,000,000; Kitchen: the Minari port's, e.g. kitchen-partial 136,950).
        seed: seed of the episode resets and of the action noise.
        out: Minari datasets root to write into (default ``$MINARI_DATASETS_PATH``
            or ``~/.minari/datasets``).
        policy_file: a policy checkpoint instead of the committed one.
        dataset_id: Minari id (default :func:`generated_dataset_id` of ``transitions`` and
            ``seed``: ``torchrl_lamo/<task>/medium-v0`` only for 1M transitions and seed 0).
        workers: step the ``num_envs`` envs in worker processes (``AsyncVectorEnv``); the
            data are identical to ``workers=0``.
        exist_ok: return an existing dataset of the same generation instead of raising.
        info: if given, ``info["generated"]`` is set: False when an existing dataset (or one another
            process wrote while this one waited) was returned.

    Two processes generating the same id into one root take turns (an ``flock``): the second
    waits, then returns the first one's dataset if it is the same generation (same size, seed,
    policy and ``num_envs``), else raises ``FileExistsError``. The root is checked (writable,
    enough free space for the estimated size) before anything is collected.

    Raises:
        FileExistsError: the dataset already exists (it is left untouched).
        DataRootError: the root cannot take the dataset (nothing was collected).
        GenerationInterrupted: SIGTERM (``KeyboardInterrupt``: SIGINT); nothing was written
            under ``out`` but the (removed) staging folder.
    """
    path, generated = _generate(name, transitions, seed, out, policy_file, num_envs, dataset_id, progress, workers,
                                exist_ok)
    if info is not None:
        info["generated"] = generated
    return path


def _generate(name, transitions, seed, out, policy_file, num_envs, dataset_id, progress, workers,
              exist_ok: bool = False) -> tuple[Path, bool]:
    """``generate_dataset``; returns ``(path, generated_now)``. ``exist_ok``: an existing dataset of
    the same generation is returned instead of raising ``FileExistsError``."""
    from ..datasets.errors import DatasetExistsError, reason
    from ..datasets.resolve import has_generator

    task: Task = get_task(name)
    if not has_generator(task):
        raise ValueError(f"{name}: no local generator for {task.name}; download Minari's {task.minari_remote_id} "
                         "where the remote is reachable")
    transitions = task.canonical_transitions if transitions is None else int(transitions)
    if transitions < 1:
        raise ValueError(f"transitions must be >= 1, got {transitions}")
    if not 1 <= int(num_envs) <= MAX_NUM_ENVS:
        raise ValueError(f"num_envs must be in 1..{MAX_NUM_ENVS}, got {num_envs}")
    if int(workers) < 0:
        raise ValueError(f"workers must be >= 0 (0: step the envs in this process), got {workers}")
    root = Path(out) if out is not None else minari_root()
    dataset_id = dataset_id or generated_dataset_id(task, transitions, seed)
    final = root / dataset_id
    request = _request(task, seed, transitions, policy_file, num_envs)
    existing = _existing(final, request, exist_ok, appeared=False)
    if existing is not None:
        return existing, False
    policy = card = st_path = None
    if not (task.is_atari or task.is_kitchen):
        from .behaviour import load_policy, load_policy_card, policy_path

        policy = load_policy(task, policy_file)
        st_path, card_path = policy_path(task)
        card = load_policy_card(task) if policy_file is None and Path(card_path).exists() else {}
    check_data_root(root, out_given=out is not None)
    _check_free_space(root, task, transitions, policy, out_given=out is not None)
    from ..datasets._staging import target_lock

    def waiting(holder):
        _say(f"{_NOTE}: {holder} is generating {dataset_id} into {root}; waiting for it (Ctrl-C to stop)...")

    with _signals_raise(f"generating {dataset_id}"), target_lock(root, dataset_id, on_wait=waiting):
        existing = _existing(final, request, exist_ok=True, appeared=True)
        if existing is not None:
            return existing, False
        remove_stale_staging(root)  # left by a killed generation (dead pid); a live run's folder is kept
        try:
            if task.is_atari:  # a RAM controller, single-frame Minari data (torchrl_lamo/data_making/atari_controllers.py)
                _generate_atari(task, transitions, seed, root, final, dataset_id, progress, request)
            elif task.is_kitchen:  # a scripted controller, dict observations (torchrl_lamo/data_making/kitchen_controller.py)
                _generate_kitchen(task, transitions, seed, root, final, dataset_id, progress, request)
            else:
                _generate_mujoco(task, transitions, seed, root, final, dataset_id, progress, request, policy,
                                 policy_file, st_path, card, num_envs, workers)
        except Exception as err:  # h5py reports a full disk as OSError or RuntimeError
            if isinstance(err, (DatasetExistsError, DataRootError)) or not _is_out_of_space(err, root):
                raise
            raise DataRootError(f"the disk holding {root} filled up while writing {dataset_id} ({reason(err)}); "
                                "nothing was left there (the staging folder was removed). Free space, or "
                                f"{_root_fix(root, out is not None)}.") from err
    return final, True


def _existing(final: Path, request: dict, exist_ok: bool, appeared: bool) -> Path | None:
    """``final`` if it exists and may be used; raises ``FileExistsError`` if it exists and may not."""
    from ..datasets.errors import DatasetExistsError

    if not final.exists():
        return None
    differs = _differs(final, request)
    if appeared and differs is None:
        _say(f"{_NOTE}: {final} was written by another process meanwhile (the same generation); using it.")
        return final
    if exist_ok and differs is None:
        return final
    if appeared:
        raise DatasetExistsError(
            f"{final} was written by another process meanwhile, by another generation ({differs}); it was left "
            "untouched. Pass --out DIR to write elsewhere, or remove that folder yourself to regenerate it.")
    raise DatasetExistsError(
        f"{final} already exists; it was left untouched. Use it as is, pass --out DIR to write "
        "elsewhere, or remove that folder yourself to regenerate it."
    )


def _generate_mujoco(task, transitions, seed, root, final, dataset_id, progress, request, policy, policy_file,
                     st_path, card, num_envs, workers) -> None:
    import minari

    keep: list[Path] = []
    with staging_dir(root, "torchrl_lamo", keep) as tmp_root:
        t0 = time.time()
        episodes = collect_episodes(policy, task.env_id, transitions, seed=seed, num_envs=num_envs,
                                    progress=progress, workers=workers)
        collect_s = time.time() - t0
        with using_minari_root(tmp_root):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                ds = minari.create_dataset_from_buffers(
                    dataset_id=dataset_id,
                    buffer=episodes,
                    env=task.env_id,
                    eval_env=task.env_id,
                    algorithm_name="SAC (TorchRL SACLoss), stopped at D4RL-medium level",
                    author="torchrl-lamo",
                    author_email="n/a",
                    code_permalink="torchrl_lamo/data_making/generate.py",
                    ref_min_score=task.ref_min_score,
                    ref_max_score=task.ref_max_score,
                    description=(
                        f"D4RL-style {task.name}-medium data on {task.env_id}: stochastic rollouts of a SAC "
                        f"policy trained with TorchRL and stopped in the return band {task.medium_band}."
                    ),
                )
            returns = np.array([sum(e.rewards) for e in episodes])
            ds.storage.update_metadata(
                {
                    "torchrl_lamo": json.dumps(
                        {
                            "task": task.name,
                            "seed": seed,
                            "reset_seeds": f"{seed * 10**6}..",
                            "action_noise_seed": seed,
                            "num_envs": num_envs,
                            "requested_transitions": transitions,
                            "policy_file": str(policy_file or st_path.name),
                            "policy_card": card,
                            "return_mean": float(returns.mean()),
                            "return_std": float(returns.std()),
                            "normalized_score": float(task.normalized_score(returns.mean())),
                            "collect_wall_s": round(collect_s, 1),
                        }
                    )
                }
            )
            del ds
        _move_dataset(root, tmp_root, final, dataset_id, keep, request)


def _move_dataset(root: Path, tmp_root: Path, final: Path, dataset_id: str, keep: list, request: dict) -> None:
    """Namespace metadata first, then one rename of the dataset folder."""
    ns = "/".join(dataset_id.split("/")[:-1])
    with using_minari_root(root):
        from minari.namespace import create_namespace, list_local_namespaces

        if ns and ns not in list_local_namespaces():
            create_namespace(ns)
    if final.exists():  # a writer that does not take the lock (an older version, another tool)
        from ..datasets.errors import DatasetExistsError

        differs = _differs(final, request)
        if differs is None:
            _say(f"{_NOTE}: {final} was written by another process meanwhile (the same generation); using it.")
            return  # the staging copy is removed with its folder
        keep.append(tmp_root)  # another generation: do not throw the new data away, say where it is
        raise DatasetExistsError(
            f"{final} appeared while generating (another process wrote it, {differs}); it was left untouched. "
            f"The new dataset is kept at {tmp_root / dataset_id}; use it with "
            f"MINARI_DATASETS_PATH={tmp_root} or move it yourself."
        )
    move_into_place(tmp_root / dataset_id, final)


def _generate_atari(task: Task, transitions: int, seed: int, root: Path, final: Path, dataset_id: str,
                    progress: bool, request: dict) -> None:
    from .atari_controllers import generate_atari_dataset

    keep: list[Path] = []
    with staging_dir(root, "torchrl_lamo", keep) as tmp_root:
        generate_atari_dataset(task, transitions, seed, final, dataset_id, progress, tmp_root)
        _move_dataset(root, tmp_root, final, dataset_id, keep, request)


def _generate_kitchen(task: Task, transitions: int, seed: int, root: Path, final: Path, dataset_id: str,
                      progress: bool, request: dict) -> None:
    from .kitchen_controller import generate_kitchen_dataset

    keep: list[Path] = []
    with staging_dir(root, "torchrl_lamo", keep) as tmp_root:  # written aside, then one rename
        generate_kitchen_dataset(task, transitions, seed, dataset_id, tmp_root, progress=progress)
        _move_dataset(root, tmp_root, final, dataset_id, keep, request)
