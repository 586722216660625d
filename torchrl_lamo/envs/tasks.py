"""Task registry for the tasks of the LaMo paper.

Each task is a frozen :class:`Task` dataclass with its gymnasium id, the D4RL
reference returns used for normalised scores, the return-to-go scale, the
maximum episode length, the paper's evaluation target returns and the paper's
per-task hyperparameters (:class:`PaperHyperparameters`, the paper's task table),
which ``--preset paper`` of the examples reads.

>>> from torchrl_lamo.envs import get_task
>>> task = get_task("hopper-medium")  # dataset names map to their task
>>> task.env_id, round(task.normalized_score(1500.0), 1)
('Hopper-v5', 46.7)
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["PaperHyperparameters", "Task", "TASKS", "default_dataset", "get_task", "parse_targets", "known_tasks", "known_datasets"]


@dataclass(frozen=True)
class PaperHyperparameters:
    """One row of the paper's task table (LaMo, ICLR 2024, appendix).

    Attributes:
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        context_len: ``K``.
        steps: optimiser steps.
        score_window: fraction of the steps, at the end, whose evaluations the score averages
            (last 20K of 100K -> 0.2).
        batch_size: segments per step.
        lora_rank: LoRA rank of each of Q, K, V.
        large_lm_ratios: the ratios at which the paper used GPT-2 medium instead of GPT-2 small
            (Kitchen complete 0.3 and partial 1).
    """

    lr: float = 1e-4
    weight_decay: float = 1e-5
    context_len: int = 20
    steps: int = 100_000
    score_window: float = 0.2
    batch_size: int = 64
    lora_rank: int = 16
    large_lm_ratios: tuple[float, ...] = ()

    def backbone(self, ratio: float | None) -> str:
        """The paper's LM for this task at ``ratio``: ``gpt2-medium`` where it used the larger one."""
        return "gpt2-medium" if ratio is not None and any(abs(ratio - r) < 1e-9 for r in self.large_lm_ratios) \
            else "gpt2"


@dataclass(frozen=True)
class Task:
    """Static description of one offline-RL task.

    Attributes:
        name: short task name (``"hopper"``).
        env_id: gymnasium environment id (``"Hopper-v5"``).
        ref_min_score: D4RL "random" reference return.
        ref_max_score: D4RL "expert" reference return.
        return_scale: divisor applied to returns-to-go (1000 for MuJoCo).
        max_ep_len: maximum episode length (time limit).
        target_returns: the paper's evaluation target returns (raw, unscaled).
        medium_band: return band of a D4RL-"medium" behaviour policy (low, high).
        paper: the paper's hyperparameters for this task.
        suite: ``"d4rl"`` (a D4RL MuJoCo task, with a Minari remote "medium" dataset),
            ``"lamo"`` (a task of the LaMo paper outside D4RL: no remote dataset), ``"atari"``
            (an Atari game on pixels with discrete actions, :mod:`torchrl_lamo.envs.atari`;
            its medium data are generated here, Minari's Atari datasets are expert-level) or
            ``"kitchen"`` (one of D4RL's Franka Kitchen datasets, :mod:`torchrl_lamo.envs.kitchen`:
            the task is the dataset, each with its own Minari remote id).
        sparse_reward: the reward is a 0/1 success signal (Reacher2d) or a count of completed
            subtasks (Kitchen).
        dataset_name: the task's dataset name when it is not ``<name>-medium`` (Kitchen: the
            task name itself, ``kitchen-partial``).
        remote_id: the Minari remote dataset id when it is not the MuJoCo rule's
            (``D4RL/kitchen/partial-v2``).
        generated_id_root: Minari id root of the data generated here when it is not
            ``torchrl_lamo/<name>/medium`` (``torchrl_lamo/kitchen/scripted-partial``).
        canonical_transitions: size of the canonical generated dataset (the D4RL dataset's size).
    """

    name: str
    env_id: str
    ref_min_score: float
    ref_max_score: float
    return_scale: float = 1000.0
    max_ep_len: int = 1000
    target_returns: tuple[float, ...] = ()
    medium_band: tuple[float, float] = (0.0, 0.0)
    paper: PaperHyperparameters = PaperHyperparameters()
    suite: str = "d4rl"
    sparse_reward: bool = False
    dataset_name: str | None = None
    remote_id: str | None = None
    generated_id_root: str | None = None
    canonical_transitions: int = 1_000_000

    def normalized_score(self, ret):
        """D4RL normalised score in percent: ``100 * (R - random) / (expert - random)``.

        Works on Python floats, numpy arrays and torch tensors alike.
        """
        return 100.0 * (ret - self.ref_min_score) / (self.ref_max_score - self.ref_min_score)

    @property
    def dataset_names(self) -> tuple[str, ...]:
        return (self.dataset_name or f"{self.name}-medium",)

    @property
    def minari_remote_id(self) -> str | None:
        """Id of the Minari remote "medium" dataset (``mujoco/hopper/medium-v0``); ``None`` for a
        task outside D4RL (its data are generated here); a Kitchen task's own (``D4RL/kitchen/partial-v2``)."""
        if self.remote_id is not None:
            return self.remote_id
        return f"mujoco/{self.name}/medium-v0" if self.suite == "d4rl" else None

    @property
    def is_kitchen(self) -> bool:
        """A Franka Kitchen dataset task (``torchrl_lamo/Kitchen-v1``, docs/kitchen.md)."""
        return self.suite == "kitchen"

    @property
    def is_atari(self) -> bool:
        """An Atari task: stacked grey frames ``[4, 84, 84]`` and discrete actions."""
        return self.suite == "atari"

    @property
    def sampling(self) -> str:
        """The data-sampling scheme of this task's reference code (``torchrl_lamo.datasets.SAMPLING_SCHEMES``):
        ``"lamo-atari"`` for Atari (LaMo's Atari buffer), ``"lamo-mujoco"`` otherwise (LaMo's D4RL
        code, the Decision Transformer's gym sampler; Kitchen and Reacher2d run that code too)."""
        return "lamo-atari" if self.is_atari else "lamo-mujoco"

    @property
    def minari_atari_id(self) -> str | None:
        """Minari's own dataset of this Atari game (``atari/breakout/expert-v0``: an expert PPO agent,
        raw RGB frames). Not a "medium" dataset, so ``<game>-medium`` never resolves to it; pass the
        id itself to train on it (the frame loader converts it to grey 84 x 84)."""
        return f"atari/{self.name}/expert-v0" if self.is_atari else None


TASKS: dict[str, Task] = {
    "hopper": Task(
        name="hopper",
        env_id="Hopper-v5",
        ref_min_score=-20.272305,
        ref_max_score=3234.3,
        target_returns=(3600.0, 2600.0, 2200.0, 1800.0),
        medium_band=(1400.0, 1600.0),
    ),
    "halfcheetah": Task(
        name="halfcheetah",
        env_id="HalfCheetah-v5",
        ref_min_score=-280.178953,
        ref_max_score=12135.0,
        target_returns=(12000.0, 8000.0, 6000.0, 4500.0),
        medium_band=(4500.0, 5000.0),
    ),
    "walker2d": Task(
        name="walker2d",
        env_id="Walker2d-v5",
        ref_min_score=1.629008,
        ref_max_score=4592.3,
        target_returns=(5000.0, 4000.0, 3000.0, 2500.0),
        medium_band=(3000.0, 3500.0),
        # The paper's task table: Walker2d is the MuJoCo task with weight decay 1e-4.
        paper=PaperHyperparameters(weight_decay=1e-4),
    ),
    # The LaMo paper's own sparse-reward task (not in D4RL): torchrl_lamo.envs.reacher2d.
    # Return = steps with the fingertip within 0.1 (L1) of the target, 0..100; normalised
    # with random 0 and expert 100 as in the paper. "medium" ~ a normalised score of 36.
    "reacher2d": Task(
        name="reacher2d",
        env_id="torchrl_lamo/Reacher2d-v0",
        ref_min_score=0.0,
        ref_max_score=100.0,
        return_scale=10.0,
        max_ep_len=100,
        target_returns=(76.0, 40.0),
        medium_band=(30.0, 42.0),
        # the paper reports the mean over the last 12.5K of its 37.5K steps
        paper=PaperHyperparameters(lr=1e-4, weight_decay=1e-4, context_len=5, steps=37_500, score_window=1 / 3),
        suite="lamo",
        sparse_reward=True,
    ),
    # The paper's Atari tasks (pixels, discrete actions; torchrl_lamo.envs.atari): d4rl-atari
    # normalisation (random / expert), returns-to-go unscaled, 27,000 agent steps per episode at
    # most (108K frames), LoRA rank 32 and batch 128 (the paper's task-agnostic Atari settings).
    "breakout": Task(
        name="breakout",
        env_id="ALE/Breakout-v5",
        ref_min_score=1.7,
        ref_max_score=31.8,
        return_scale=1.0,
        max_ep_len=27_000,
        target_returns=(120.0, 90.0),
        medium_band=(60.0, 120.0),
        # 50K steps, the score is the mean over the last 10K
        paper=PaperHyperparameters(lr=1e-3, weight_decay=1e-2, context_len=30, steps=50_000, score_window=0.2,
                                   batch_size=128, lora_rank=32),
        suite="atari",
    ),
    "qbert": Task(
        name="qbert",
        env_id="ALE/Qbert-v5",
        ref_min_score=163.9,
        ref_max_score=13455.0,
        return_scale=1.0,
        max_ep_len=27_000,
        target_returns=(14000.0,),
        medium_band=(2000.0, 6000.0),
        paper=PaperHyperparameters(lr=1e-3, weight_decay=1e-5, context_len=30, steps=100_000, score_window=0.2,
                                   batch_size=128, lora_rank=32),
        suite="atari",
    ),
    "pong": Task(
        name="pong",
        env_id="ALE/Pong-v5",
        ref_min_score=-20.7,
        ref_max_score=9.3,
        return_scale=1.0,
        max_ep_len=27_000,
        target_returns=(20.0, 10.0),
        medium_band=(-5.0, 5.0),
        paper=PaperHyperparameters(lr=3e-4, weight_decay=1e-1, context_len=30, steps=100_000, score_window=0.2,
                                   batch_size=128, lora_rank=32),
        suite="atari",
    ),
}

# D4RL's Franka Kitchen (torchrl_lamo.envs.kitchen; docs/kitchen.md): one task per dataset, all on
# torchrl_lamo/Kitchen-v1 (microwave, kettle, light switch, slide cabinet). Return = subtasks completed
# (0..4), normalised 100 * R / 4; return-to-go unscaled (scale 1, the reference code's); 280-step
# episodes; the paper's row: K=20, lr 1e-4, weight decay 1e-5, 100K steps, the score the mean of the
# evaluations in the last 20K; targets 5 and 4 (raw subtasks). Local data: a scripted controller
# (torchrl_lamo/data_making/kitchen_controller.py) under torchrl_lamo/kitchen/scripted-<kind>; canonical sizes: Minari's ports'.
_KITCHEN_LARGE_LM = {"complete": (0.3,), "partial": (1.0,)}  # the paper's GPT-2 medium cells
_KITCHEN_SIZES = {"complete": 4_209, "partial": 136_950, "mixed": 136_950}  # transitions of Minari's ports
for _kind, _size in _KITCHEN_SIZES.items():
    TASKS[f"kitchen-{_kind}"] = Task(
        name=f"kitchen-{_kind}",
        env_id="torchrl_lamo/Kitchen-v1",
        ref_min_score=0.0,
        ref_max_score=4.0,
        return_scale=1.0,
        max_ep_len=280,
        target_returns=(5.0, 4.0),
        paper=PaperHyperparameters(lr=1e-4, weight_decay=1e-5, context_len=20, steps=100_000, score_window=0.2,
                                   large_lm_ratios=_KITCHEN_LARGE_LM.get(_kind, ())),
        suite="kitchen",
        sparse_reward=True,
        dataset_name=f"kitchen-{_kind}",
        remote_id=f"D4RL/kitchen/{_kind}-v2",
        generated_id_root=f"torchrl_lamo/kitchen/scripted-{_kind}",
        canonical_transitions=_size,
    )
del _kind, _size


def default_dataset(env: str) -> str:
    """The dataset a run of ``--env env`` reads when ``--dataset`` is not given: the task's own
    (``hopper-medium``; a Kitchen task is its dataset, ``kitchen-partial``); ``<env>-medium``
    for a name that is not a task (validation reports it)."""
    try:
        return get_task(env).dataset_names[0]
    except ValueError:
        return f"{env}-medium"


def parse_targets(text: str | Sequence[float] | None, task: Task) -> list[float]:
    """Parse ``--targets`` (torch-free: config validation calls it before any heavy import): raw returns (``"3600,1800"``), or one of the task's paper
    target sets: ``"paper"`` (all; also ``None``/``""``), ``"paper-ends"`` (its highest
    and lowest, what the short presets evaluate) or ``"paper-min"`` (its lowest)."""
    key = "paper" if text is None else text.strip().lower() if isinstance(text, str) else None
    if key in ("", "paper", "paper-ends", "paper-min"):
        if not task.target_returns:
            raise ValueError(f"Task {task.name!r} has no paper target returns; pass --targets, e.g. '3600,1800'.")
        paper = sorted((float(t) for t in task.target_returns), reverse=True)
        return {"paper-ends": [paper[0], paper[-1]], "paper-min": [paper[-1]]}.get(key, paper) if len(paper) > 1 \
            else paper
    if isinstance(text, str):
        parts = [p.strip() for p in text.split(",")]
        try:
            values = [float(p) for p in parts]
        except ValueError as err:
            raise ValueError(
                f"Malformed --targets {text!r}: expected comma-separated numbers (raw returns), e.g. '3600,1800'."
            ) from err
    else:
        values = [float(v) for v in text]
    if not values or any(not math.isfinite(v) for v in values):
        raise ValueError(f"Malformed --targets {text!r}: expected finite numbers, e.g. '3600,1800'.")
    if len(set(values)) != len(values):
        raise ValueError(f"--targets {text!r} has duplicates.")
    return values


def known_tasks() -> list[str]:
    return sorted(TASKS)


def known_datasets() -> list[str]:
    return sorted(n for t in TASKS.values() for n in t.dataset_names)


def get_task(name: str) -> Task:
    """Return the :class:`Task` for a task name, a dataset name or a gymnasium id.

    Accepts ``"hopper"``, ``"hopper-medium"``, ``"Hopper-v5"`` (case-insensitive); a namespaced
    id also without its namespace (``"torchrl_lamo/Reacher2d-v0"`` or ``"Reacher2d-v0"``). A Kitchen
    task also answers to ``"kitchen-partial-medium"`` (what the trainers' default ``--dataset
    <env>-medium`` gives); its env id ``torchrl_lamo/Kitchen-v1`` maps to the first Kitchen row.

    Raises:
        ValueError: for an unknown name; the message lists the known names.
    """
    if not isinstance(name, str):
        raise ValueError(f"task name must be a string, got {type(name).__name__}")
    key = name.strip().lower()
    if key in TASKS:
        return TASKS[key]
    for task in TASKS.values():
        env_id = task.env_id.lower()
        if key in task.dataset_names or key in (env_id, env_id.rsplit("/", 1)[-1], f"{task.name}-medium"):
            return task
    raise ValueError(
        f"unknown task or dataset {name!r}; known tasks: {', '.join(known_tasks())}; "
        f"known datasets: {', '.join(known_datasets())}"
    )

