"""The offline data of a run: the dataset resolved (or generated, only when asked and only under
its own name), checked against the task, and ratio-subsampled into a
:class:`~torchrl_lamo.datasets.LaMoReplayBuffer`.

Checked before any training:

* the env the dataset was recorded on (Minari metadata ``env_spec``, else the task its id names)
  is ``--env``'s: walker2d data never trains and evaluates on HalfCheetah, whose dimensions agree;
* its observation and action dimensions are those of ``--env``'s spaces (a dataset without an env
  id is accepted on its dimensions, with a note printed and kept in ``results.json``);
* on ``--resume``, the dataset is the one the run started on: the name resolves to the same id
  (checked before loading) and the kept data have the same content fingerprint
  (:func:`~torchrl_lamo.datasets.fingerprint.data_fingerprint`), else :class:`DataChangedError`.
"""

from __future__ import annotations

import functools
import json

from .._utils.errors import UsageError
from ..datasets import LaMoReplayBuffer
from ..datasets.dqn_replay import frame_dataset_id, parse_dqn_replay_name
from ..datasets.fingerprint import data_fingerprint
from ..datasets.frame_buffer import FrameReplayBuffer, load_dqn_replay
from ..datasets.resolve import ResolvedDataset
from ..data_making.ensure import ensure_dataset
from ..envs.tasks import Task, get_task

__all__ = ["load_offline_data", "small_data_warning", "env_dims", "DataChangedError", "DataMismatchError"]

# Below this many kept trajectories a ratio of a dataset smaller than the canonical one is a
# different regime from the paper's ratio of D4RL's 1M transitions: say so.
FEW_TRAJECTORIES = 5


class DataMismatchError(UsageError):
    """The dataset was recorded on another env, or its dimensions are not the task's."""


class DataChangedError(UsageError):
    """``--resume``: the dataset is not the one the run started on."""


def load_offline_data(dataset: str, task: Task, *, ratio: float, seed: int, context_len: int, batch_size: int,
                      generate_transitions: int | None = None, data_seed: int = 0, progress: bool = True,
                      pinned: dict | None = None, run_path=None, heldout_episodes: int = 0,
                      heldout_segments: int = 256):
    """Returns ``(buffer, info)``; ``info`` holds ``generated_this_run``, ``generation_time_s``,
    ``resolved`` (the Minari id that was loaded), ``fingerprint``, ``env_check`` and, for a dataset
    that records no env id, ``note``.

    ``pinned`` (on ``--resume``: what :meth:`RunDir.pinned_data` read from the run folder ``run_path``)
    makes a dataset that resolves to another id, or holds other data, a :class:`DataChangedError`.
    ``heldout_episodes`` / ``heldout_segments``: the buffer's held-out set (``buffer.heldout``)."""
    try:
        dtask = get_task(dataset)
    except ValueError:
        dtask = None  # a path or Minari id: its task is checked after loading
    if dtask is not None and dtask.name != task.name:
        raise UsageError(f"--dataset {dataset} is a {dtask.name} dataset but --env is {task.name}; make them match.")
    dqn = parse_dqn_replay_name(dataset)
    if dqn is not None:
        resolved, generated, gen_time = _dqn_replay_resolved(dqn, dataset, task), False, 0.0
    else:
        resolved, generated, gen_time = ensure_dataset(dataset, task=task, generate_transitions=generate_transitions,
                                                       data_seed=data_seed, progress=progress)
    if pinned:  # the id is compared before any data is read (or, for DQN-replay files, converted)
        _check_same_id(pinned, resolved, dataset, run_path)
    if dqn is not None:
        source = load_dqn_replay(dqn.dataset_id, dqn.root, dqn.checkpoints, num_actions=env_dims(task.env_id)[1])
        env_check = {"recorded_env_id": None, "task_env_id": task.env_id, "matches": True,
                     "by": f"the DQN-replay game name ({dqn.dataset_id})"}
    else:
        source, env_check = resolved, _check_recorded_env(resolved, dataset, task)
    # Atari: single frames stacked at sampling time (FrameReplayBuffer, torchrl_lamo/datasets/frame_buffer.py)
    buffer_cls = FrameReplayBuffer if task.is_atari else LaMoReplayBuffer
    rb = buffer_cls(source, ratio=ratio, seed=seed, context_len=context_len, batch_size=batch_size,
                    allow_download=generate_transitions is None, heldout_episodes=heldout_episodes,
                    heldout_segments=heldout_segments)
    if rb.task is not None and rb.task.name != task.name:
        raise DataMismatchError(f"--dataset {dataset} ({rb.dataset_id}) holds {rb.task.name} data but --env is "
                                f"{task.name}; pass a {task.name} dataset or --env {rb.task.name}.")
    _check_dims(rb, dataset, task, env_check)
    fingerprint = data_fingerprint(rb)
    if pinned:
        _check_same_content(pinned, rb, fingerprint, dataset, run_path)
    info = {"generated_this_run": generated, "generation_time_s": gen_time, "resolved": resolved.dataset_id,
            "fingerprint": fingerprint, "env_check": env_check}
    if not env_check["matches"] and rb.task is None:
        recorded = env_check["recorded_env_id"]
        what = f"records env {recorded}, not {task.env_id}" if recorded else "records no env id"
        info["note"] = (f"note: --dataset {dataset} ({rb.dataset_id}) {what}; it was accepted for --env {task.name} "
                        f"on its dimensions alone (observation {rb.obs_dim}, action {rb.act_dim}): make sure it "
                        f"was recorded on {task.env_id}.")
        env_check["note"] = info["note"]
    return rb, info


def _dqn_replay_resolved(dqn, dataset: str, task: Task) -> ResolvedDataset:
    """``--dataset dqn-replay:ROOT/<Game>/<run>[@C,...]``: where its files are and the id the frame
    dataset of them gets (:func:`~torchrl_lamo.datasets.load_dqn_replay`, read through TorchRL's
    ``AtariDQNExperienceReplay``, never the network), once the files' game is ``--env``'s."""
    game = dqn.dataset_id.split("/")[0].lower()
    if not task.is_atari or game != task.name:
        raise DataMismatchError(f"--dataset {dataset} holds {dqn.dataset_id.split('/')[0]} data but --env is "
                                f"{task.name}; pass --env {game} or that game's DQN-replay run folder.")
    return ResolvedDataset(dqn.root / dqn.dataset_id, frame_dataset_id(dqn.dataset_id), task, "dqn-replay")


# ---------------------------------------------------------------------- env and dimensions
@functools.lru_cache(maxsize=None)
def env_dims(env_id: str) -> tuple[int, int]:
    """``(obs_dim, act_dim)`` of the env the evaluator runs (``act_dim``: the number of actions of a
    discrete space), read from one probe instance."""
    import math

    import gymnasium as gym

    from ..envs.atari import make_gym_env

    env = make_gym_env(env_id)
    try:
        obs, act = env.observation_space, env.action_space
        act_dim = int(act.n) if isinstance(act, gym.spaces.Discrete) else int(act.shape[-1])
        return int(math.prod(obs.shape)), act_dim
    finally:
        env.close()


def _recorded_env_id(resolved) -> str | None:
    """The env id a Minari dataset records (``env_spec`` of its metadata), or ``None``."""
    try:
        meta = json.loads((resolved.path / "data" / "metadata.json").read_text())
        spec = meta.get("env_spec") if isinstance(meta, dict) else None
        spec = json.loads(spec) if isinstance(spec, str) else spec
        env_id = spec.get("id") if isinstance(spec, dict) else None
    except Exception:  # noqa: BLE001 - unreadable metadata is reported by the loader
        return None
    return env_id if isinstance(env_id, str) and env_id.strip() else None


def _check_recorded_env(resolved, dataset: str, task: Task) -> dict:
    """The dataset's env id against ``task``'s; returns what was compared (kept in ``results.json``)."""
    env_id = _recorded_env_id(resolved)
    out = {"recorded_env_id": env_id, "task_env_id": task.env_id, "matches": False}
    if env_id is None:
        return out
    try:
        recorded = get_task(env_id)
    except ValueError:
        recorded = None  # an env this package does not know: the dimensions decide, with a note below
    # Tasks sharing one env (the three Kitchen datasets) are told apart by their dataset ids.
    if recorded is not None and recorded.env_id != task.env_id:
        raise DataMismatchError(
            f"--dataset {dataset} ({resolved.dataset_id}) was recorded on {env_id} ({recorded.name}) but --env "
            f"{task.name} runs {task.env_id}; pass a {task.name} dataset or --env {recorded.name}.")
    out["matches"] = recorded is not None
    return out


def _check_dims(rb, dataset: str, task: Task, env_check: dict) -> None:
    try:
        obs_dim, act_dim = env_dims(task.env_id)
    except Exception as err:  # noqa: BLE001 - an env that cannot be built fails at the evaluator, before training
        env_check["env_dims"] = f"unavailable ({type(err).__name__})"
        return
    env_check.update(env_obs_dim=obs_dim, env_act_dim=act_dim, data_obs_dim=rb.obs_dim, data_act_dim=rb.act_dim)
    if (rb.obs_dim, rb.act_dim) != (obs_dim, act_dim):
        recorded = env_check.get("recorded_env_id") or "no env id"
        raise DataMismatchError(
            f"--dataset {dataset} ({rb.dataset_id}, recorded on {recorded}) has observation {rb.obs_dim} / action "
            f"{rb.act_dim} dimensions but --env {task.name} ({task.env_id}) has {obs_dim} / {act_dim}; pass a "
            f"{task.name} dataset, or the --env it was recorded on.")


# ---------------------------------------------------------------------- resume: the same data
def _check_same_id(pinned: dict, resolved, dataset: str, run_path) -> None:
    was = pinned.get("resolved_id")
    if was and was != resolved.dataset_id:
        fp = f" (fingerprint {pinned['fingerprint'][:12]})" if pinned.get("fingerprint") else ""
        raise DataChangedError(
            f"--resume {run_path}: the run trained on {was}{fp}, but --dataset {dataset} now resolves to "
            f"{resolved.dataset_id} ({resolved.path}); resuming would mix two datasets: move {resolved.path} aside "
            "while this run finishes, or start a new run with --out.")


def _check_same_content(pinned: dict, rb, fingerprint: str, dataset: str, run_path) -> None:
    was = pinned.get("fingerprint")
    if was and was != fingerprint:
        raise DataChangedError(
            f"--resume {run_path}: the data of {rb.dataset_id} changed since the run started (fingerprint "
            f"{was[:12]} then, {fingerprint[:12]} now: other data under the same id, another ratio/seed, or another sampling scheme); "
            "resuming would mix two datasets: restore the run's dataset, or start a new run with --out.")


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
