"""Shared machinery of the offline training scripts (``examples/offline_*.py``).

The scripts build their data, model and loss; this module holds what they share:

* :class:`RunDir`: the ``--out`` folder (refuses to overwrite a finished run), atomic
  writes, and checkpoints: trainable weights in safetensors, optimiser / scheduler /
  RNG / sampler state through ``torch.save``, read back with ``weights_only=True``;
* :func:`make_optimizer` (one AdamW group) and :func:`warmup_constant` (linear warm-up
  then constant, as LaMo);
* :func:`train`: the loop (grad-norm clipping, optional CUDA bf16 autocast, periodic
  evaluation and checkpoints, Ctrl-C saves a checkpoint, tqdm bar, exact resume);
* :func:`paper_score` (mean normalised score over the evaluations in the last 20% of
  steps, best target) and :func:`plot_curve`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import random
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "RunDir",
    "RunExistsError",
    "TrainState",
    "make_optimizer",
    "warmup_constant",
    "train",
    "paper_score",
    "plot_curve",
    "versions",
    "rng_state",
    "set_rng_state",
    "resolve_device",
    "atomic_write_bytes",
    "atomic_write_json",
]

RESULTS = "results.json"


def _umask_mode() -> int:
    """The permission bits a plain ``open(..., "w")`` would give (mkstemp makes 0600 files)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask
CURVE = "curve.png"
WEIGHTS = "checkpoint.safetensors"
STATE = "checkpoint_state.pt"


class RunExistsError(FileExistsError):
    """``--out`` already holds a run that must not be overwritten silently."""


# --------------------------------------------------------------------------- files
def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=_json_default) + "\n").encode())


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _atomic_torch_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _atomic_safetensors(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    from safetensors.torch import save

    # safetensors wants contiguous tensors that do not share memory.
    clean = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    atomic_write_bytes(path, save(clean, metadata=metadata))


# --------------------------------------------------------------------------- environment
def versions() -> dict[str, str]:
    """Versions of the libraries a result depends on."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("torch", "torchrl", "tensordict", "transformers", "peft", "gymnasium", "mujoco", "minari"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    try:
        out["torchrl_lamo"] = md.version("torchrl_lamo")
    except md.PackageNotFoundError:
        out["torchrl_lamo"] = None
    return out


def hardware() -> dict[str, Any]:
    info = {"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def resolve_device(name: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; a clear error for an absent CUDA."""
    if name in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine; use --device cpu (or auto).")
    return dev


def rng_state() -> dict[str, Any]:
    """Global RNG states (torch CPU/CUDA, numpy, python), as tensors/ints for ``weights_only`` loading."""
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": _py_state_to_tensor(random.getstate()),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    random.setstate(_py_state_from_tensor(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _py_state_to_tensor(st) -> dict:
    version, internal, gauss = st
    return {"version": int(version), "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss": None if gauss is None else float(gauss)}


def _py_state_from_tensor(d) -> tuple:
    return (d["version"], tuple(int(x) for x in d["internal"].tolist()), d["gauss"])


# --------------------------------------------------------------------------- optimisation
def make_optimizer(params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float, eps: float = 1e-6):
    """One AdamW group over the trainable parameters (LaMo's optimiser)."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("No trainable parameters: check the finetune mode.")
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, eps=eps)


class _WarmupConstant:
    """``min(1, (step + 1) / warmup)``: a picklable lambda for ``LambdaLR``."""

    def __init__(self, warmup: int):
        self.warmup = max(1, int(warmup))

    def __call__(self, step: int) -> float:
        return min(1.0, (step + 1) / self.warmup)


def warmup_constant(optimizer: torch.optim.Optimizer, warmup_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over ``warmup_steps`` then a constant learning rate."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, _WarmupConstant(warmup_steps))


# --------------------------------------------------------------------------- scoring
def paper_score(evals: list[dict], total_steps: int, window: float = 0.2) -> dict[str, Any]:
    """The paper's score: per target, the mean normalised score over the evaluations in the
    last ``window`` fraction of training (``step > (1 - window) * total_steps``; the last
    evaluation alone if none falls there); ``score`` is the best target's value."""
    if not evals:
        return {"score": None, "best_target": None, "per_target": {}, "window_start_step": None}
    start = (1.0 - window) * total_steps
    per_target: dict[str, float] = {}
    for tgt in sorted({e["target_return"] for e in evals}):
        rows = [e for e in evals if e["target_return"] == tgt]
        inside = [e for e in rows if e["step"] > start] or [max(rows, key=lambda e: e["step"])]
        per_target[_tkey(tgt)] = float(np.mean([e["normalized_score"] for e in inside]))
    best = max(per_target, key=per_target.get)
    return {"score": per_target[best], "best_target": float(best), "per_target": per_target,
            "window_start_step": start}


def _tkey(t: float) -> str:
    return f"{float(t):g}"


def plot_curve(results: dict, path: str | os.PathLike) -> None:
    """``curve.png``: normalised score vs step per target, and the training losses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    evals = results.get("evals", [])
    for tgt in sorted({e["target_return"] for e in evals}):
        rows = sorted((e for e in evals if e["target_return"] == tgt), key=lambda e: e["step"])
        steps = [e["step"] for e in rows]
        mean = np.array([e["normalized_score"] for e in rows])
        std = np.array([e.get("normalized_std", 0.0) for e in rows])
        ax1.plot(steps, mean, marker="o", label=f"target {tgt:g}")
        ax1.fill_between(steps, mean - std, mean + std, alpha=0.15)
    ax1.set_xlabel("training step")
    ax1.set_ylabel("D4RL normalised score (%)")
    title = results.get("config", {}).get("name", "run")
    score = results.get("score")
    ax1.set_title(f"{title}: score {score:.1f}" if isinstance(score, (int, float)) else title)
    if evals:
        ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    log = results.get("train_log", [])
    if log:
        steps = [r["step"] for r in log]
        for key in ("loss_action", "loss_language"):
            vals = [r.get(key) for r in log]
            if any(v for v in vals):
                ax2.plot(steps, vals, label=key)
        ax2.set_yscale("log")
        ax2.legend(fontsize=8)
    ax2.set_xlabel("training step")
    ax2.set_ylabel("loss")
    ax2.set_title("training losses")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.remove(tmp)


# --------------------------------------------------------------------------- run folder
class RunDir:
    """The ``--out`` folder of one run.

    ``RunDir(path, overwrite=False, resume=False)`` checks what is there: a finished run
    (``results.json`` with ``"finished": true``) is refused unless ``overwrite``; an
    unfinished run with a checkpoint is refused unless ``resume`` or ``overwrite`` (so
    two runs never mix their files). ``overwrite`` removes only this module's own files.
    """

    OWN_FILES = (RESULTS, CURVE, WEIGHTS, STATE)

    def __init__(self, path: str | os.PathLike, *, overwrite: bool = False, resume: bool = False):
        self.path = Path(path)
        if resume:
            if not (self.path / STATE).exists() or not (self.path / WEIGHTS).exists():
                raise FileNotFoundError(
                    f"--resume {self.path}: no checkpoint there ({STATE} and {WEIGHTS}); start a new run with --out."
                )
            if self.finished() and not overwrite:
                raise RunExistsError(f"--resume {self.path}: that run already finished; nothing to resume.")
            return
        if self.path.exists() and not overwrite:
            if self.finished():
                raise RunExistsError(
                    f"--out {self.path} holds a finished run; pass --overwrite to replace it, or pick another --out."
                )
            if (self.path / STATE).exists():
                raise RunExistsError(
                    f"--out {self.path} holds an unfinished run; continue it with --resume {self.path}, "
                    "or pass --overwrite to start again."
                )
        if overwrite:
            for name in self.OWN_FILES:
                (self.path / name).unlink(missing_ok=True)
        self.path.mkdir(parents=True, exist_ok=True)

    def finished(self) -> bool:
        try:
            return bool(json.loads((self.path / RESULTS).read_text()).get("finished"))
        except (OSError, ValueError):
            return False

    def write_results(self, results: dict) -> None:
        atomic_write_json(self.path / RESULTS, results)

    def save_checkpoint(self, weights: dict[str, torch.Tensor], state: dict[str, Any], metadata: dict[str, str]) -> None:
        """Weights first, then the state that names their step: a crash in between leaves
        the previous state pointing at a consistent (older) step only if both are
        written; the state records the weights' step and :meth:`load_checkpoint` checks it."""
        step = str(state["step"])
        _atomic_safetensors(weights, self.path / WEIGHTS, {**metadata, "step": step})
        _atomic_torch_save(state, self.path / STATE)

    def load_checkpoint(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        from safetensors import safe_open
        from safetensors.torch import load_file

        state = torch.load(self.path / STATE, weights_only=True, map_location="cpu")
        with safe_open(str(self.path / WEIGHTS), framework="pt") as f:
            wstep = (f.metadata() or {}).get("step")
        if wstep != str(state["step"]):
            raise RuntimeError(
                f"Checkpoint in {self.path} is inconsistent (weights at step {wstep}, state at step {state['step']}); "
                "the last save was interrupted. Start again with --overwrite."
            )
        return load_file(str(self.path / WEIGHTS)), state


# --------------------------------------------------------------------------- the loop
@dataclasses.dataclass
class TrainState:
    """What :func:`train` carries across checkpoints."""

    step: int = 0
    wall_time_s: float = 0.0
    samples: int = 0
    eval_time_s: float = 0.0
    evals: list = dataclasses.field(default_factory=list)
    train_log: list = dataclasses.field(default_factory=list)


def train(
    *,
    run: RunDir,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler,
    loss_fn: Callable[[int], dict[str, torch.Tensor]],
    evaluate_fn: Callable[[int, int], list[dict]],
    trainable_state: Callable[[], dict[str, torch.Tensor]],
    load_trainable_state: Callable[[dict[str, torch.Tensor]], None],
    extra_state: Callable[[], dict[str, Any]],
    load_extra_state: Callable[[dict[str, Any]], None],
    results_header: Callable[[], dict[str, Any]],
    steps: int,
    eval_every: int,
    batch_size: int,
    grad_clip: float | None = 0.25,
    checkpoint_every: int | None = None,
    log_every: int = 10,
    resume: bool = False,
    stop_after: int | None = None,
    device: torch.device = torch.device("cpu"),
    progress: bool = True,
    name: str = "run",
) -> dict:
    """Train ``steps`` optimiser steps and evaluate; returns the results dict.

    ``loss_fn(step)`` samples its own batch (from the seeded sampler) and returns a dict
    whose ``loss_*`` entries are summed into the total (other entries are logged).
    ``evaluate_fn(step, round_index)`` returns the evaluator's per-target dicts.
    ``extra_state``/``load_extra_state`` carry sampler and language-stream RNG states.
    ``stop_after``: stop (with a checkpoint, as on Ctrl-C) after that many steps in
    this invocation (for tests and time-boxed sessions).
    """
    from tqdm.auto import tqdm

    st = TrainState()
    if resume:
        weights, saved = run.load_checkpoint()
        load_trainable_state(weights)
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        load_extra_state(saved["extra"])
        set_rng_state(saved["rng"])
        st = TrainState(**json.loads(saved["train_state_json"]))
    checkpoint_every = checkpoint_every or eval_every
    autocast = device.type == "cuda" and torch.cuda.is_bf16_supported()

    def results(finished: bool) -> dict:
        header = results_header()
        ps = paper_score(st.evals, steps)
        last = st.train_log[-1] if st.train_log else {}
        wall = st.wall_time_s
        return {
            **header,
            "finished": finished,
            "evals": st.evals,
            "score": ps["score"],
            "score_detail": ps,
            "train": {
                "steps": st.step,
                "total_steps": steps,
                "wall_time_s": wall,
                "samples_per_s": st.samples / wall if wall > 0 else None,
                "steps_per_s": st.step / wall if wall > 0 else None,
                "eval_time_s": st.eval_time_s,
                "final_loss_action": last.get("loss_action"),
                "final_loss_language": last.get("loss_language"),
                "bf16_autocast": autocast,
            },
            "train_log": st.train_log,
        }

    def save():
        state = {
            "step": st.step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "extra": extra_state(),
            "rng": rng_state(),
            "train_state_json": json.dumps(dataclasses.asdict(st)),
        }
        run.save_checkpoint(trainable_state(), state, {"format": "torchrl_lamo trainable weights", "name": name})
        run.write_results(results(finished=False))

    def do_eval():
        round_index = st.step // eval_every if eval_every else len({e["step"] for e in st.evals})
        rows = evaluate_fn(st.step, round_index)
        for r in rows:
            st.evals.append({"step": st.step, **r})
        return max(r["normalized_score"] for r in rows)

    # SIGTERM (e.g. `timeout`, a scheduler) is handled like Ctrl-C: checkpoint, then stop.
    import signal

    def _on_sigterm(signum, frame):
        raise KeyboardInterrupt

    try:
        old_sigterm = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not in the main thread
        old_sigterm = None
    model.train()
    bar = tqdm(total=steps, initial=st.step, desc=name, disable=not progress, dynamic_ncols=True)
    last_score = max((e["normalized_score"] for e in st.evals if e["step"] == st.step), default=None)
    session_steps = 0
    interrupted = False
    t_rate, s_rate = time.perf_counter(), st.step

    def is_eval_step(step: int) -> bool:
        return step > 0 and (step == steps or bool(eval_every and step % eval_every == 0))

    def eval_pending() -> bool:
        return is_eval_step(st.step) and not any(e["step"] == st.step for e in st.evals)

    def evaluate_and_save():
        nonlocal last_score
        t_eval = time.perf_counter()
        last_score = do_eval()  # rows are appended only once the whole round is done
        st.eval_time_s += time.perf_counter() - t_eval
        bar.set_postfix(loss=f"{st.train_log[-1]['loss_action']:.4f}" if st.train_log else "-",
                        score=f"{last_score:.1f}")
        save()
        plot_curve(results(False), run.path / CURVE)

    try:
        while True:
            # An evaluation interrupted (Ctrl-C) or not yet run at this step happens first.
            if eval_pending():
                evaluate_and_save()
            if st.step >= steps:
                break
            if stop_after is not None and session_steps >= stop_after:
                interrupted = True
                break
            t0 = time.perf_counter()
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=autocast):
                out = loss_fn(st.step)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], grad_clip)
            optimizer.step()
            scheduler.step()
            st.step += 1
            st.samples += batch_size
            st.wall_time_s += time.perf_counter() - t0
            session_steps += 1
            if st.step % log_every == 0 or st.step == steps:
                row = {"step": st.step, "lr": scheduler.get_last_lr()[0]}
                row.update({k: float(v.detach()) for k, v in out.items()})
                st.train_log.append(row)
                now = time.perf_counter()
                rate = (st.step - s_rate) / max(now - t_rate, 1e-9)
                t_rate, s_rate = now, st.step
                bar.set_postfix(
                    loss=f"{row.get('loss_action', float(total.detach())):.4f}",
                    it_s=f"{rate:.2f}",
                    score="-" if last_score is None else f"{last_score:.1f}",
                )
            bar.update(1)
            if not is_eval_step(st.step) and st.step % checkpoint_every == 0:
                save()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        if old_sigterm is not None:
            signal.signal(signal.SIGTERM, old_sigterm)
    if interrupted:
        save()
        print(f"[{name}] stopped at step {st.step}/{steps}; checkpoint saved. Continue with --resume {run.path}")
        return results(finished=False)
    # The last step is always an evaluation step (saved above), so the checkpoint is current.
    res = results(finished=True)
    run.write_results(res)
    plot_curve(res, run.path / CURVE)
    return res


# --------------------------------------------------------------------------- configs and data
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def parse_config(config_cls, presets: dict[str, dict], argv=None, *, description: str = "",
                 default_preset: str | None = None,
                 resume_overridable: tuple[str, ...] = ("device", "threads", "stop_after", "progress")):
    """Build ``config_cls`` from ``argv``: dataclass defaults < ``--preset`` < explicit flags.

    Every field gets a ``--kebab-case`` flag (booleans that default to ``True``:
    ``--field``/``--no-field``; those that default to ``False``: ``--field``). With ``--resume DIR`` the run's saved
    config is used and only ``resume_overridable`` fields may be passed.
    Returns ``(config, preset_name, explicit_field_names)``.
    """
    import argparse

    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    p = argparse.ArgumentParser(description=description)
    for name, f in fields.items():
        if name in ("preset",):
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        helptext = (f.metadata or {}).get("help", "")
        if f.type in (bool, "bool"):
            if default:  # --name / --no-name (e.g. --no-pretrained, --no-mlp-embedding)
                p.add_argument(_flag(name), dest=name, action=argparse.BooleanOptionalAction, default=None,
                               help=f"{helptext} (default on)")
            else:
                p.add_argument(_flag(name), dest=name, action="store_const", const=True, default=None,
                               help=helptext)
            continue
        p.add_argument(_flag(name), dest=name, type=_converter(f.type), default=None,
                       help=f"{helptext} (default {default!r})")
    p.add_argument("--preset", choices=sorted(presets), default=None,
                   help=f"settings bundle (default: {default_preset or 'none'}); explicit flags override it")
    args = p.parse_args(argv)
    explicit = {k: v for k, v in vars(args).items() if v is not None and k != "preset"}
    resume = explicit.get("resume")
    if resume:
        bad = sorted(k for k in explicit if k not in resume_overridable + ("resume",))
        if bad or args.preset is not None:
            raise SystemExit(
                f"error: --resume {resume} continues that run with its own saved config; drop "
                f"{', '.join(_flag(b) for b in bad) or '--preset'} (only {', '.join(_flag(k) for k in resume_overridable)} "
                "may be changed)."
            )
        saved = load_saved_config(resume)
        # Session options of the original invocation do not carry over.
        values = {k: v for k, v in saved.items() if k in fields and k not in ("overwrite", "stop_after", "resume")}
        values.update(explicit)
        return config_cls(**values), saved.get("preset"), set(explicit)
    preset = args.preset or default_preset
    values = {}
    if preset is not None:
        values.update(presets[preset])
    values.update(explicit)
    values["preset"] = preset
    return config_cls(**values), preset, set(explicit)


def _converter(typ):
    t = str(typ)
    if "int" in t and "None" in t:
        return lambda s: None if s.lower() == "none" else int(s)
    if "float" in t and "None" in t:
        return lambda s: None if s.lower() == "none" else float(s)
    if t.startswith("int"):
        return int
    if t.startswith("float"):
        return float
    return str


def load_saved_config(run_dir: str | os.PathLike) -> dict:
    path = Path(run_dir) / RESULTS
    try:
        return json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError) as err:
        raise FileNotFoundError(f"--resume {run_dir}: cannot read the run's config from {path} ({err}).") from err


def load_offline_data(dataset: str, env: str, *, ratio: float, seed: int, context_len: int, batch_size: int,
                      generate_transitions: int | None = None, data_seed: int = 0, progress: bool = True):
    """The ratio-subsampled :class:`~torchrl_lamo.datasets.LaMoReplayBuffer` of ``dataset``.

    When the dataset cannot be found and ``generate_transitions`` is set, it is generated
    first from the committed behaviour policy (``python -m torchrl_lamo.datasets generate``).
    Returns ``(buffer, task, generated: bool, generation_time_s)``.
    """
    from .datasets import DatasetNotFoundError, LaMoReplayBuffer, generate_dataset
    from .tasks import get_task

    task = get_task(env)
    try:
        dtask = get_task(dataset)
    except ValueError:
        dtask = None  # a path or Minari id: checked after loading
    if dtask is not None and dtask.name != task.name:
        raise ValueError(f"--dataset {dataset} is a {dtask.name} dataset but --env is {task.name}; make them match.")
    generated, gen_time = False, 0.0
    try:
        rb = LaMoReplayBuffer(dataset, ratio=ratio, seed=seed, context_len=context_len, batch_size=batch_size,
                              allow_download=generate_transitions is None)
    except DatasetNotFoundError:
        if not generate_transitions:
            raise
        # A generated dataset of a non-default size gets its own Minari id, so it never takes
        # the canonical name (``torchrl_lamo/<task>/medium-v0``, 1M transitions, as D4RL) that
        # `python -m torchrl_lamo.datasets generate <task>-medium` writes and later runs expect.
        from .datasets import minari_root

        n = int(generate_transitions)
        sized_id = f"torchrl_lamo/{task.name}/medium-{n // 1000}k-seed{int(data_seed)}-v0" if n % 1000 == 0 \
            else f"torchrl_lamo/{task.name}/medium-{n}-seed{int(data_seed)}-v0"
        if not (minari_root() / sized_id / "data" / "metadata.json").exists():
            print(f"Dataset {dataset!r} not found: generating {sized_id} ({n} transitions, seed {data_seed}) "
                  "from the committed behaviour policy...")
            t0 = time.perf_counter()
            generate_dataset(f"{task.name}-medium", transitions=n, seed=int(data_seed), dataset_id=sized_id,
                             progress=progress)
            gen_time = time.perf_counter() - t0
            generated = True
        rb = LaMoReplayBuffer(sized_id, ratio=ratio, seed=seed, context_len=context_len, batch_size=batch_size,
                              allow_download=False)
    if rb.task is not None and rb.task.name != task.name:
        raise ValueError(f"--dataset {dataset} holds {rb.task.name} data but --env is {task.name}.")
    return rb, task, generated, gen_time
