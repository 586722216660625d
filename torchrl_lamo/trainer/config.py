"""The examples' configuration: one base dataclass of the fields every offline trainer shares,
parsed by ``transformers.HfArgumentParser`` (every field a ``--flag`` whose help is the
field's ``metadata["help"]``; ``Literal`` fields get ``choices``), with presets and saved
configs layered in one order:

    dataclass defaults < --preset < --config FILE.yaml < explicit flags

``--help`` shows the defaults that apply (the chosen or default preset's), and answers in about
a second: nothing here imports torch. ``--resume DIR`` takes the run's saved config and lets
only session options change. ``--print-config`` prints the checked config as one JSON object
and exits 0 before any work (the sweep compares it with a cell's record, ``sweep/records.py``).
:meth:`BaseConfig.validate` checks every range and combination before any data, model or env
is built; :func:`cli` turns a :class:`UsageError` into one line on stderr and exit code 2
(``--debug`` shows the traceback).

Long because the parsing order above (defaults < preset < ``--config`` < flags, ``--resume``,
``--print-config``) is one algorithm over one dataclass: :class:`BaseConfig` with its validation
(~160 lines) and :func:`parse_config` read together; the RAM/GPU fit checks and the YAML helpers
(~100 lines) could move to files of their own.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import re
import sys
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

from .._utils.cli_args import MAX_SEED, ArgumentParser, OneLineErrors
from .._utils.errors import UsageError, UserError, TrainingDiverged

__all__ = ["UsageError", "BaseConfig", "paper_backbone", "paper_task_row", "parse_config", "cli", "config_to_yaml", "load_config_file", "TrainingInterrupted",
           "SESSION_FIELDS", "PRINT_CONFIG"]

# Options of one invocation, not of the run: they may change on --resume and are never replayed.
SESSION_FIELDS = ("device", "threads", "stop_after", "progress", "logger", "debug", "eval_workers",
                  "compile", "compile_mode", "compile_backend", "fsdp")
_NOT_SAVED = ("resume", "overwrite", "stop_after", "config")
PRINT_CONFIG = "--print-config"  # parse_config prints the config as JSON and exits 0 (not a field)
_PRINT_DEST = "print_config"


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped a run; exit with ``exit_code`` (128 + the signal number).

    A ``KeyboardInterrupt``, so that library code catching ``Exception`` does not swallow it."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class BaseConfig:
    """Fields shared by every offline trainer of ``examples/``."""

    # task and data
    env: str = field(default="hopper", metadata={
        "help": "task: hopper, halfcheetah, walker2d (MuJoCo), reacher2d, kitchen-complete / -partial / -mixed, "
                "breakout, qbert, pong (Atari)"})
    dataset: str | None = field(default=None, metadata={"help": "dataset name, Minari id or path (default <env>-medium)"})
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
        hints = _field_types(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            try:
                value = _coerce(value, hints[f.name])
            except ValueError as err:
                raise UsageError(f"{_flag(f.name)} {_show(value)}: {err}.") from None
            if isinstance(value, float) and not math.isfinite(value):
                raise UsageError(f"{_flag(f.name)} {value}: must be a finite number.")
            setattr(self, f.name, value)
        for name in ("seed", "data_seed"):
            _check(0 <= getattr(self, name) <= MAX_SEED, name, getattr(self, name), f"must be in [0, {MAX_SEED}]")
        positive = ("steps", "batch_size", "context_len", "eval_every", "eval_episodes", "eval_max_steps",
                    "log_every")
        for name in positive:
            _check(getattr(self, name) >= 1, name, getattr(self, name), "must be >= 1")
        _check(self.generate_transitions is None or self.generate_transitions >= 0, "generate_transitions",
               self.generate_transitions, "must be >= 0 (0: never generate)")
        for name in ("checkpoint_every", "threads"):
            v = getattr(self, name)
            _check(v is None or v >= 1, name, v, "must be >= 1 (or omitted)")
        _check(self.stop_after is None or self.stop_after >= 0, "stop_after", self.stop_after, "must be >= 0")
        _check(0.0 < self.ratio <= 1.0, "ratio", self.ratio, "must be in (0, 1], e.g. 0.01")
        _check(math.isfinite(self.lr) and self.lr > 0, "lr", self.lr, "must be > 0, e.g. 1e-4")
        _check(self.eval_workers >= 0, "eval_workers", self.eval_workers, "must be >= 0")
        _check(self.heldout_episodes >= 0, "heldout_episodes", self.heldout_episodes, "must be >= 0 (0: off)")
        _check(self.heldout_segments >= 1, "heldout_segments", self.heldout_segments, "must be >= 1")
        _check(self.weight_decay >= 0, "weight_decay", self.weight_decay, "must be >= 0")
        if hasattr(self, "adam_eps"):
            _check(self.adam_eps > 0, "adam_eps", self.adam_eps, "must be > 0, e.g. 1e-8")
        _check(self.warmup_steps >= 0, "warmup_steps", self.warmup_steps, "must be >= 0")
        _check(self.grad_clip >= 0, "grad_clip", self.grad_clip, "must be >= 0 (0: no clipping)")
        if not str(self.targets).strip():
            raise UsageError("--targets '': give raw returns such as '3600,1800', or paper / paper-ends / paper-min.")
        from ..envs.tasks import get_task, parse_targets

        try:
            task = get_task(self.env)
        except ValueError as err:
            raise UsageError(f"--env {self.env}: {err}") from None
        try:
            parse_targets(self.targets, task)
        except ValueError as err:
            raise UsageError(str(err)) from None
        if self.compile:
            from .._utils.compile import check_compile_support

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
        obs, act = _obs_act_bytes(task)
        return 3 * self.context_len * (obs + act + 16)  # sampled, normalised, moved to the device

    def train_memory(self, task) -> list[tuple[str, int, float]]:
        """``(field, value, bytes per unit)`` of what one training step holds at once."""
        return [("batch_size", self.batch_size, self.segment_bytes(task))]

    def check_resources(self) -> None:
        """One training batch and one evaluation round must fit in the memory that is free now
        (RAM, or the GPU's for the training batch of a CUDA run): refused up front, naming the flag
        and a value that fits, instead of an allocator error minutes in. Estimates are lower bounds."""
        from ..envs.tasks import get_task, parse_targets

        task = get_task(self.env)
        world = max(1, _env_int("WORLD_SIZE", 1))
        local = max(1, min(world, _env_int("LOCAL_WORLD_SIZE", world)))
        on_gpu = self.device.startswith("cuda") or (self.device == "auto" and _cuda_present())
        for name, value, per_unit in self.train_memory(task):
            # each process holds its share; on a CPU every process of this machine shares the RAM
            share = math.ceil(value / world) * (1 if on_gpu else local)
            _fits(name, value, share * per_unit, per_unit * share / value, "GPU" if on_gpu else "RAM",
                  lambda: _free_gpu(self.device) if on_gpu else _free_ram(), "one training step")
        n_targets = len(parse_targets(self.targets, task))
        obs, act = _obs_act_bytes(task)
        # per episode: the env instance (>= 1 MiB for MuJoCo / ALE) and its rollout (obs, next obs, action);
        # Atari's evaluator trims the frames out of the stored rollout (evaluation/evaluator.py), so there
        # only the live frame stacks count, not one per step.
        stored_obs = 0 if task.is_atari else 2 * obs
        per_episode = n_targets * (_ENV_BYTES + 2 * obs + self.eval_max_steps * (stored_obs + 2 * act + 16))
        share = math.ceil(self.eval_episodes * local / world)
        _fits("eval_episodes", self.eval_episodes, share * per_episode, per_episode * share / self.eval_episodes,
              "RAM", _free_ram, f"one evaluation round ({n_targets} targets x {self.eval_episodes} episodes of up to "
              f"{self.eval_max_steps} steps)")


_ENV_BYTES = 1 << 20
_GIB = 1 << 30


def _obs_act_bytes(task) -> tuple[int, int]:
    """Bytes of one observation and one action as the trainers hold them (float32; Atari: stacked
    uint8 frames); unknown tasks count 4 bytes each (a lower bound)."""
    if task.is_atari:
        return 4 * 84 * 84, 4 * 18
    dims = {"Hopper-v5": (11, 3), "HalfCheetah-v5": (17, 6), "Walker2d-v5": (17, 6)}.get(task.env_id, (1, 1))
    return 4 * dims[0], 4 * dims[1]


def _env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(name, default))
    except ValueError:
        return default


def _cuda_present() -> bool:
    from .._utils.runtime import cuda_present

    return cuda_present()


def _fits(name: str, value: int, need: float, per_unit: float, where: str, free: Callable[[], int | None],
          what: str) -> None:
    if need < _GIB:  # anything fits: ask the system nothing
        return
    avail = free()
    if avail is None or need <= avail:
        return
    fit = int(0.8 * avail // per_unit) if per_unit > 0 else 0
    advice = f"use {_flag(name)} {fit} or less" if fit >= 1 else "not even a value of 1 fits; free memory first"
    raise UsageError(f"{_flag(name)} {value}: {what} needs at least {need / _GIB:.1f} GiB of {where} and "
                     f"{avail / _GIB:.1f} GiB are free; {advice}.")


def _free_ram() -> int | None:
    """Bytes of RAM this process may still take: MemAvailable, capped by a cgroup (v2) limit."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            avail = min(avail, max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return avail


def _free_gpu(device: str) -> int | None:
    """Free bytes of this process's GPU (``cuda:N``, else the torchrun local rank's); ``None`` when
    it cannot be asked (the check is then skipped, never guessed)."""
    try:
        import torch

        if not torch.cuda.is_available():
            return None
        index = int(device.split(":", 1)[1]) if ":" in device else _env_int("LOCAL_RANK", 0)
        return int(torch.cuda.mem_get_info(index)[0])
    except Exception:  # noqa: BLE001 - no driver, bad index: resolve_device reports it later
        return None


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _show(value) -> str:
    return repr(value) if isinstance(value, (str, list, dict)) or value is None else str(value)


def _yaml(value) -> str:
    return json.dumps(value) if isinstance(value, (bool, list, dict)) or value is None else _show(value)


def _field_types(config_cls) -> dict[str, Any]:
    """Field name -> resolved type hint (the dataclasses use ``from __future__ import annotations``)."""
    return typing.get_type_hints(config_cls)


def _coerce(value, hint):
    """``value`` as the type ``hint`` (str, int, float, bool, Optional[...], Literal[...]) requires;
    raises ``ValueError`` with the rule. Numbers written as strings are read (YAML 1.1 reads ``1e-4``
    as a string), bools are only bools, ``null`` only for optional fields."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _coerce(value, inner[0])
        return value
    if value is None:
        raise ValueError("must be set (null is allowed only for optional fields)")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"choose one of {', '.join(map(str, args))}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError("must be true or false")
        return value
    if hint is int:
        if isinstance(value, str) and re.fullmatch(r"\s*[+-]?\d[\d_]*\s*", value):
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError("must be an integer")
        return value
    if hint is float:
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise ValueError("must be a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError("must be a number")
        return float(value)
    if hint is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        if not isinstance(value, str):
            raise ValueError("must be a string")
        return value
    return value


def _checked_values(values: dict[str, Any], config_cls, where: str) -> dict[str, Any]:
    """``values`` (read from a file) as their fields' types, or one :class:`UsageError` naming the
    field, its flag and ``where`` they came from."""
    hints = _field_types(config_cls)
    out = {}
    for k, v in values.items():
        try:
            out[k] = _coerce(v, hints[k]) if k in hints else v
            if isinstance(out[k], float) and not math.isfinite(out[k]):
                raise ValueError("must be a finite number")
        except ValueError as err:
            raise UsageError(f"{where}: {k}: {_yaml(v)}: {err} (the {_flag(k)} flag).") from None
    return out


def _check(ok: bool, name: str, value, rule: str) -> None:
    if not ok:
        raise UsageError(f"{_flag(name)} {value}: {rule}.")


def paper_task_row(env: str, *names: str) -> dict[str, Any]:
    """The named values of the paper's task-table row for ``env`` (for a ``paper`` preset);
    an unknown env gives no values (validation reports it)."""
    from ..envs.tasks import get_task

    try:
        row = get_task(env).paper
    except ValueError:
        return {}
    return {n: getattr(row, n) for n in names}


def paper_backbone(env: str, ratio: float | None) -> str:
    """The paper's LM for ``env`` at ``ratio``: GPT-2 small, or GPT-2 medium in the cells where the
    paper used it (Kitchen complete 0.3, partial 1; :attr:`PaperHyperparameters.large_lm_ratios`)."""
    from ..envs.tasks import get_task

    try:
        return get_task(env).paper.backbone(ratio)
    except ValueError:
        return "gpt2"


# ---------------------------------------------------------------------- saved configs
def config_to_yaml(cfg: BaseConfig) -> str:
    """The run's config as YAML (what ``--config FILE`` reads back); session options left out."""
    import yaml

    values = {k: v for k, v in cfg.to_dict().items() if k not in _NOT_SAVED}
    return "# torchrl_lamo run config: rerun with --config this-file --out NEW_DIR\n" + \
        yaml.safe_dump(values, sort_keys=False)


def load_config_file(path: str | os.PathLike, config_cls) -> dict[str, Any]:
    """Read a YAML (or JSON) config; unknown fields are an error naming them."""
    import yaml

    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise UsageError(f"--config {path}: cannot read it ({err.strerror}).") from None
    except UnicodeDecodeError as err:
        raise UsageError(f"--config {path}: not a text file (byte {err.start} is not UTF-8); give a YAML "
                         "or JSON config such as a run's config.yaml.") from None
    except yaml.YAMLError as err:
        raise UsageError(f"--config {path}: not valid YAML ({str(err).splitlines()[0]}).") from None
    if not isinstance(values, dict):
        raise UsageError(f"--config {path}: expected a mapping of field: value.")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(map(str, values)) - fields)
    if unknown:
        raise UsageError(f"--config {path}: unknown fields {', '.join(unknown)} for this script.")
    return _checked_values({k: v for k, v in values.items() if k not in _NOT_SAVED}, config_cls, f"--config {path}")


def _saved_config(run_dir: str) -> dict[str, Any]:
    """The config a run folder holds: its ``results.json`` (rewritten with every checkpoint), else
    the ``config.yaml`` written at its start (a run killed between its first checkpoint and its
    first ``results.json`` still resumes)."""
    path = Path(run_dir) / "results.json"
    try:
        return json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        first_error = err
    try:
        import yaml

        saved = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())
        if isinstance(saved, dict):
            return saved
    except Exception:  # noqa: BLE001 - missing or damaged config.yaml: report the results.json error below
        pass
    raise UsageError(f"--resume {run_dir}: cannot read the run's config from {path} ({first_error}) nor from "
                     "its config.yaml; is this a run folder?") from None


# ---------------------------------------------------------------------- parsing
def parse_config(config_cls, presets: dict[str, dict], argv=None, *, description: str = "",
                 default_preset: str | None = None, ablations: dict[str, dict] | None = None):
    """Build ``config_cls`` from ``argv`` (see the module docstring); returns the config.

    ``presets`` maps a name to a dict of field values, or to a callable ``env -> dict`` for
    presets that depend on the task (``--preset paper`` reads the paper's per-task table), or
    ``(env, ratio) -> dict`` for one that also depends on ``--ratio`` (``None`` when not given).
    ``default_preset`` may be a callable returning the name (evaluated once).
    ``ablations`` maps ``--ablation NAME`` to field values layered on the preset (so an
    ablation is one flag away from the method at any budget): defaults < preset < ablation
    < --config < explicit flags. The config class must have an ``ablation`` field.
    The config is validated (:meth:`BaseConfig.validate`) before it is returned."""
    from transformers import HfArgumentParser

    argv = list(sys.argv[1:] if argv is None else argv)
    # Never abbreviations: "--rat 0.5" must not quietly mean --ratio (nor, on a resume, slip past
    # the guard below); every parse error is one line.
    pre = ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--config", default=None)
    pre.add_argument("--resume", default=None)
    pre.add_argument("--env", default=None)
    pre.add_argument("--ratio", type=float, default=None)
    pre.add_argument("--ablation", default=None)
    known, _ = pre.parse_known_args(argv)
    if known.ablation is not None and known.ablation not in (ablations or {}):
        raise UsageError(f"--ablation {known.ablation}: choose one of {', '.join(sorted(ablations or {})) or 'none'}.")
    if known.preset is not None and known.preset not in presets:
        raise UsageError(f"--preset {known.preset}: choose one of {', '.join(sorted(presets))}.")

    parser = _hf_parser(HfArgumentParser)(config_cls, description=description)
    # Not a field: an action of this invocation, never saved, allowed with --resume.
    parser.add_argument(PRINT_CONFIG, action="store_true", dest=_PRINT_DEST,
                        help="print the resolved config (defaults < preset < --config < flags, or the run's "
                             "saved one with --resume) as one JSON object on stdout and exit 0, before any work")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    values: dict[str, Any] = {}
    if known.resume:
        saved = _saved_config(known.resume)
        # --fsdp is how this invocation lays the model out over its processes (checkpoints hold
        # whole tensors either way), so a resume takes it from its own command line only.
        values.update(_checked_values({k: v for k, v in saved.items() if k in fields and k not in _NOT_SAVED
                                       and k != "fsdp"}, config_cls, f"--resume {known.resume} (its saved config)"))
    else:
        preset = known.preset or (default_preset() if callable(default_preset) else default_preset)
        if preset is not None:
            bundle = presets[preset]
            if callable(bundle):  # a preset that depends on the task (the paper's per-task table)
                env = known.env or next(f.default for f in dataclasses.fields(config_cls) if f.name == "env")
                # ... and, for one taking a second argument, on the ratio (the paper's LM size per cell)
                bundle = bundle(env, known.ratio) if _takes_two(bundle) else bundle(env)
            values.update(bundle)
            values["preset"] = preset
        if known.ablation is not None:
            values.update(ablations[known.ablation])
            values["ablation"] = known.ablation
        if known.config:
            values.update(load_config_file(known.config, config_cls))
    parser.set_defaults(**values)
    ns = parser.parse_args(argv)
    if known.resume:
        # The guard compares what this command line makes of the config with what the run holds,
        # field by field (whatever spelling set it: --x v, --x=v, --no-x), so only session options
        # can differ between the steps before and after the resume.
        held = parser.parse_args(["--resume", known.resume])
        bad = [k for k in sorted(fields) if k not in SESSION_FIELDS and k != "resume"
               and not _same(getattr(ns, k), getattr(held, k))]
        if bad:
            shown = ", ".join(f"{_flag(k)} {_show(getattr(ns, k))} (the run's: {_show(getattr(held, k))})" for k in bad)
            raise UsageError(
                f"--resume {known.resume} continues that run with its own saved config; drop {shown} "
                f"(only {', '.join(_flag(k) for k in SESSION_FIELDS)} may change).")
    cfg = config_cls(**{k: getattr(ns, k) for k in fields})
    cfg.validate()
    cfg.check_resources()
    if getattr(ns, _PRINT_DEST):
        print(json.dumps(cfg.to_dict(), default=str), flush=True)
        raise SystemExit(0)
    return cfg


def _takes_two(fn) -> bool:
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params) >= 2


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b or (isinstance(a, (int, float)) and isinstance(b, (int, float))
                                              and not isinstance(a, bool) and not isinstance(b, bool) and a == b)


def _hf_parser(base):
    """``HfArgumentParser`` without abbreviations and with one-line errors (a subclass made on
    first use: transformers is imported lazily)."""
    return type("OneLineHfArgumentParser", (OneLineErrors, base), {})


# ---------------------------------------------------------------------- entry point
def cli(main: Callable[[list[str] | None], Any], argv=None) -> None:
    """Run an example's ``main`` as a command: usage errors as one line and exit 2,
    a diverged run (:class:`~torchrl_lamo._utils.errors.TrainingDiverged`) one line and exit 3,
    an interrupted run exits 130 (SIGINT) / 143 (SIGTERM) after printing how to resume."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        main(argv)
    except TrainingInterrupted as err:
        if str(err):  # empty on ranks > 0 of a torchrun run: rank 0 says where the run stopped
            print(str(err), file=sys.stderr)
        sys.exit(err.exit_code)
    except KeyboardInterrupt as err:  # before training (GenerationInterrupted: SIGTERM while generating data)
        print("interrupted; a run that had saved a checkpoint continues with --resume <its --out>.",
              file=sys.stderr)
        sys.exit(getattr(err, "exit_code", 130))
    except TrainingDiverged as err:  # a result of the run, recorded in its results.json: exit 3
        if debug:
            raise
        if str(err):  # empty on ranks > 0 of a torchrun run
            print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)
    except UsageError as err:
        if debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except Exception as err:  # data errors of the datasets package are the user's to fix too
        if debug or not _is_user_error(err):
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def _is_user_error(err: Exception) -> bool:
    return isinstance(err, UserError)
