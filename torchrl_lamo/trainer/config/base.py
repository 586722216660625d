""":class:`BaseConfig`: the fields every offline trainer shares, each a ``--flag`` whose help is
its ``metadata["help"]``, and :meth:`BaseConfig.validate`, which checks every type, range and
combination before any data, model or env is built. A script's config subclasses it, adds its
own fields and checks (``super().validate()`` first) and, for the memory check, what one of its
training steps holds (:meth:`BaseConfig.train_memory`).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from ..._utils.cli_args import MAX_SEED
from ..._utils.errors import UsageError
from .memory import check_memory, obs_act_bytes
from .values import check, coerce, field_types, flag, show

__all__ = ["BaseConfig"]


@dataclass
class BaseConfig:
    """Fields shared by every offline trainer of ``examples/``."""

    # task and data
    env: str = field(default="hopper", metadata={
        "help": "task: hopper, halfcheetah, walker2d (MuJoCo), reacher2d, kitchen-complete / -partial / -mixed, "
                "breakout, qbert, pong (Atari)"})
    dataset: str | None = field(default=None, metadata={
        "help": "dataset name, Minari id or path (default <env>-medium); Atari DQN-replay files: "
                "dqn-replay:ROOT/<Game>/<run>[@checkpoints]"})
    ratio: float = field(default=1.0, metadata={"help": "fraction of whole trajectories kept, in (0, 1]"})
    seed: int = field(default=0, metadata={"help": "seed of subsampling, sampler, init, dropout and eval episodes"})
    generate_transitions: int | None = field(
        default=None, metadata={"help": "if <env>-medium is missing, generate that many transitions under its own id (0: never)"})
    data_seed: int = field(default=0, metadata={"help": "seed of the dataset generation (when generating)"})
    context_len: int = field(default=20, metadata={"help": "K, steps of context"})
    # optimisation
    steps: int = field(default=100_000, metadata={"help": "optimiser steps"})
    batch_size: int = field(default=64, metadata={
        "help": "segments per step (the global batch: under torchrun each of N processes samples batch_size / N)"})
    lr: float = field(default=1e-4, metadata={"help": "learning rate"})
    weight_decay: float = field(default=1e-5, metadata={"help": "weight decay"})
    warmup_steps: int = field(default=2500, metadata={"help": "linear warm-up steps, then constant"})
    grad_clip: float = field(default=0.25, metadata={"help": "global grad-norm clip (0: none)"})
    # evaluation
    eval_every: int = field(default=2500, metadata={"help": "evaluate every N steps (and at the end)"})
    eval_episodes: int = field(default=20, metadata={"help": "episodes per target return"})
    targets: str = field(default="paper", metadata={
        "help": "comma-separated raw target returns, or paper / paper-ends / paper-min (the task's paper targets)"})
    eval_max_steps: int = field(default=1000, metadata={"help": "maximum episode length in evaluation"})
    eval_workers: int = field(default=0, metadata={
        "help": "step the evaluation envs in N worker processes (ParallelEnv; identical results); 0: in-process"})
    heldout_episodes: int = field(default=10, metadata={
        "help": "hold out N of the trajectories not kept at --ratio (seeded, disjoint from the training data; all "
                "that are left when fewer, none at ratio 1) and report the action loss on them at each evaluation "
                "(0: off)"})
    heldout_segments: int = field(default=256, metadata={
        "help": "fixed K-step segments drawn once from the held-out trajectories (the training sampler's scheme)"})
    # run
    fsdp: bool = field(default=False, metadata={
        "help": "under torchrun: shard the LM blocks and the actor's trainable modules with FSDP2 (fully_shard) "
                "instead of replicating them with DDP, for backbones that do not fit one GPU (LoRA/frozen)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu, cuda or cuda:N"})
    precision: Literal["auto", "fp32", "bf16"] = field(default="auto", metadata={
        "help": "autocast dtype of the forward passes; auto: bf16 on CUDA and on CPUs with AMX/AVX512-BF16, else "
                "fp32 (weights, optimiser and losses stay fp32)"})
    threads: int | None = field(default=None, metadata={"help": "torch CPU threads"})
    compile: bool = field(default=False, metadata={
        "help": "torch.compile the policy: a LaMoActor's tensor forward (predict: embeddings, LM, head) as one "
                "graph, for training and evaluation, else the module's forward; checkpoints are the same either way"})
    compile_mode: Literal["default", "reduce-overhead", "max-autotune-no-cudagraphs"] = field(
        default="default", metadata={"help": "torch.compile mode with --compile (reduce-overhead: CUDA graphs, CUDA only)"})
    compile_backend: str = field(default="inductor", metadata={
        "help": "torch.compile backend with --compile (inductor; aot_eager to debug or to skip code generation)"})
    out: str | None = field(default=None, metadata={"help": "output folder (default runs/<algorithm>-<env>-r<ratio>-s<seed>)"})
    resume: str | None = field(default=None, metadata={"help": "continue the stopped run in this folder"})
    overwrite: bool = field(default=False, metadata={"help": "replace a run in --out"})
    checkpoint_every: int | None = field(default=None, metadata={"help": "checkpoint every N steps (default eval_every)"})
    log_every: int = field(default=10, metadata={"help": "log losses every N steps"})
    logger: Literal["none", "csv", "tensorboard", "wandb", "mlflow"] = field(default="csv", metadata={
        "help": "torchrl logger for every scalar, under <out>/logs (wandb and mlflow run offline)"})
    stop_after: int | None = field(default=None, metadata={"help": "stop with a checkpoint after N steps"})
    progress: bool = field(default=True, metadata={"help": "show the tqdm progress bar"})
    debug: bool = field(default=False, metadata={"help": "show tracebacks of usage errors"})
    preset: str | None = field(default=None, metadata={"help": "settings bundle; explicit flags override it"})
    config: str | None = field(default=None, metadata={"help": "a saved config.yaml; explicit flags override it"})

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Every type, range and combination, before any work; raises :class:`UsageError` naming the
        flag. Every ``float`` field (of any subclass too) must be finite."""
        hints = field_types(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            try:
                value = coerce(value, hints[f.name])
            except ValueError as err:
                raise UsageError(f"{flag(f.name)} {show(value)}: {err}.") from None
            if isinstance(value, float) and not math.isfinite(value):
                raise UsageError(f"{flag(f.name)} {value}: must be a finite number.")
            setattr(self, f.name, value)
        for name in ("seed", "data_seed"):
            check(0 <= getattr(self, name) <= MAX_SEED, name, getattr(self, name), f"must be in [0, {MAX_SEED}]")
        positive = ("steps", "batch_size", "context_len", "eval_every", "eval_episodes", "eval_max_steps",
                    "log_every")
        for name in positive:
            check(getattr(self, name) >= 1, name, getattr(self, name), "must be >= 1")
        check(self.generate_transitions is None or self.generate_transitions >= 0, "generate_transitions",
               self.generate_transitions, "must be >= 0 (0: never generate)")
        for name in ("checkpoint_every", "threads"):
            v = getattr(self, name)
            check(v is None or v >= 1, name, v, "must be >= 1 (or omitted)")
        check(self.stop_after is None or self.stop_after >= 0, "stop_after", self.stop_after, "must be >= 0")
        check(0.0 < self.ratio <= 1.0, "ratio", self.ratio, "must be in (0, 1], e.g. 0.01")
        check(math.isfinite(self.lr) and self.lr > 0, "lr", self.lr, "must be > 0, e.g. 1e-4")
        check(self.eval_workers >= 0, "eval_workers", self.eval_workers, "must be >= 0")
        check(self.heldout_episodes >= 0, "heldout_episodes", self.heldout_episodes, "must be >= 0 (0: off)")
        check(self.heldout_segments >= 1, "heldout_segments", self.heldout_segments, "must be >= 1")
        check(self.weight_decay >= 0, "weight_decay", self.weight_decay, "must be >= 0")
        if hasattr(self, "adam_eps"):
            check(self.adam_eps > 0, "adam_eps", self.adam_eps, "must be > 0, e.g. 1e-8")
        check(self.warmup_steps >= 0, "warmup_steps", self.warmup_steps, "must be >= 0")
        check(self.grad_clip >= 0, "grad_clip", self.grad_clip, "must be >= 0 (0: no clipping)")
        if not str(self.targets).strip():
            raise UsageError("--targets '': give raw returns such as '3600,1800', or paper / paper-ends / paper-min.")
        from ...envs.tasks import get_task, parse_targets

        try:
            task = get_task(self.env)
        except ValueError as err:
            raise UsageError(f"--env {self.env}: {err}") from None
        try:
            parse_targets(self.targets, task)
        except ValueError as err:
            raise UsageError(str(err)) from None
        if self.compile:
            from ..._utils.compile import check_compile_support

            try:  # with --device auto / cuda, OfflineSession checks again once the device is resolved
                check_compile_support("cpu" if self.device == "cpu" else "cuda", self.compile_mode,
                                      self.compile_backend, device_checks=self.device == "cpu")
            except ValueError as err:
                raise UsageError(str(err)) from None
        if self.device not in ("auto", "cpu") and not self.device.startswith("cuda"):
            raise UsageError(f"--device {self.device}: choose auto, cpu, cuda or cuda:N.")
        if self.logger in ("wandb", "mlflow", "tensorboard"):
            pkg = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}[self.logger]
            if importlib.util.find_spec(pkg) is None:
                raise UsageError(f"--logger {self.logger} needs the {pkg} package: pip install {pkg} "
                                 "(or use --logger csv).")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # ------------------------------------------------------------------ resources
    def segment_bytes(self, task) -> float:
        """Bytes one training segment needs at least (the sampled tensors; a model's activations are
        added by the scripts that know their model). A lower bound: a refusal is never a guess."""
        obs, act = obs_act_bytes(task)
        return 3 * self.context_len * (obs + act + 16)  # sampled, normalised, moved to the device

    def train_memory(self, task) -> list[tuple[str, int, float]]:
        """``(field, value, bytes per unit)`` of what one training step holds at once."""
        return [("batch_size", self.batch_size, self.segment_bytes(task))]

    def check_resources(self) -> None:
        """One training batch and one evaluation round must fit in the memory that is free now
        (:func:`~torchrl_lamo.trainer.config.memory.check_memory`); raises :class:`UsageError`
        naming the flag and a value that fits."""
        check_memory(self)
