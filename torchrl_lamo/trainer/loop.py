"""The optimisation loop's bookkeeping: the script owns the loop body, :class:`OfflineTrainer`
owns everything around it.

    trainer = OfflineTrainer(...)
    for step in trainer.steps():          # resumes, evaluates, checkpoints, handles signals
        losses = loss_module(data.sample())
        trainer.update(losses)            # sum of loss_*, backward, clip, optimiser, schedule, log
    results = trainer.finish()

Exact resume from any interrupt: SIGINT/SIGTERM never stop a step half-way. The first signal
during a training step only sets a flag; the step finishes, a checkpoint of that step is
written, and :class:`TrainingInterrupted` is raised (exit 130 / 143 with the resume command).
Evaluations do not change the model, and the state before one is saved before it starts, so
a signal during an evaluation stops it at once and the resumed run redoes it. A second signal
stops at once without saving; the previous checkpoint stays valid. ``kill -9`` loses at most
the steps since the last checkpoint (``checkpoint_every``).

Long because :class:`OfflineTrainer` (~565 lines) owns checkpointing, signal handling, the
evaluation schedule and logging in one class, all sharing its step counter and run folder; those
four are the parts a split would take out into files of their own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch

from .._utils.distributed import DistInfo
from .._utils.errors import SaveError, TrainingDiverged
from .._utils.rng import rng_state, set_rng_state
from ..modules.sharding import full_tensors, like_parameters, shard_optimizer_state_like_parameters
from .._utils.loggers import trim_csv_scalars
from .config import TrainingInterrupted
from .run_dir import CURVE, RunDir
from .scoring import loss_explosion, paper_score, plot_curve

__all__ = ["OfflineTrainer", "TrainState", "GeneratorState"]


@dataclasses.dataclass
class TrainState:
    """What the loop carries across checkpoints."""

    step: int = 0
    wall_time_s: float = 0.0
    samples: int = 0
    eval_time_s: float = 0.0
    evals: list = dataclasses.field(default_factory=list)
    train_log: list = dataclasses.field(default_factory=list)
    extra_evals: list = dataclasses.field(default_factory=list)
    # Which steps ran on how many processes, up to ``step``: [{from_step, to_step, world_size}].
    world_segments: list = dataclasses.field(default_factory=list)


class GeneratorState:
    """``state_dict``/``load_state_dict`` for a ``torch.Generator`` (checkpointed with the run)."""

    def __init__(self, generator: torch.Generator):
        self.generator = generator

    def state_dict(self) -> dict:
        return {"state": self.generator.get_state()}

    def load_state_dict(self, sd: dict) -> None:
        self.generator.set_state(sd["state"])


class OfflineTrainer:
    """Bookkeeping of one offline training run (see the module docstring).

    Args:
        run: the locked :class:`RunDir` (``None`` on ranks > 0 of a distributed run, with
            ``run_path`` its folder's name for messages).
        model: the module that trains (``train()`` mode is set; its ``trainable_state``
            is checkpointed).
        optimizer, scheduler: the optimiser and its per-step LR schedule.
        evaluate: ``evaluate(round_index) -> list[dict]`` (the evaluator's per-target rows).
        trainable_state, load_trainable_state: what a checkpoint stores of the model
            (default: the parameters that require grad, and ``load_state_dict(strict=False)``).
        stateful: other objects with ``state_dict``/``load_state_dict`` to checkpoint
            (the segment sampler, a language-stream generator, ...).
        header: ``header() -> dict`` of the results' static part (config, data, params).
        steps, eval_every, batch_size, grad_clip, checkpoint_every, log_every: the schedule.
        score_window: fraction of the final steps the paper score averages.
        stop_after: stop with a checkpoint after that many steps in this invocation.
        dist: the :class:`~torchrl_lamo._utils.distributed.DistInfo` of a torchrun run (default: one
            process). Every rank runs the loop in step; signals are agreed on at each step, so all
            ranks stop at the same one; rank 0 alone writes, and its checkpoint holds every
            rank's ``stateful`` and RNG state (``run`` is ``None`` on the other ranks).
        extra_evaluate: ``extra_evaluate() -> {name: value}``, run after each evaluation round
            (e.g. the held-out language CE); kept in ``results["extra_evals"]``, logged as
            ``eval/<name>`` and plotted.
        logger: a torchrl ``Logger`` (or ``None``).
        autocast_dtype: dtype of ``torch.autocast`` around the loss (``None``: fp32).
        device: the device of the model.
        resume: continue from the checkpoint in ``run``.
        compile: ``torch.compile`` the model in place before the first step
            (:func:`torchrl_lamo._utils.compile.compile_policy`: a ``LaMoActor``'s ``predict``
            as one graph, else ``module.compile()``; state-dict keys unchanged, so checkpoints
            resume the same with and without it); ``compile_mode``, ``compile_backend``: its
            ``mode`` and ``backend``. ``results["train"]["compile"]`` records what ran and the
            first step's time of this invocation (the compile, when on).
    """

    def __init__(self, *, run: RunDir, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler,
                 evaluate: Callable[[int], list[dict]], header: Callable[[], dict],
                 steps: int, eval_every: int, batch_size: int, grad_clip: float | None = 0.25,
                 checkpoint_every: int | None = None, log_every: int = 10, score_window: float = 0.2,
                 stop_after: int | None = None, logger=None, autocast_dtype: torch.dtype | None = None,
                 device: torch.device = torch.device("cpu"), stateful: Mapping[str, Any] | None = None,
                 trainable_state: Callable[[], dict] | None = None,
                 load_trainable_state: Callable[[dict], None] | None = None,
                 resume: bool = False, progress: bool = True, name: str = "run", compile: bool = False,
                 compile_mode: str = "default", compile_backend: str = "inductor",
                 extra_evaluate: Callable[[], dict[str, float]] | None = None, dist: DistInfo | None = None,
                 run_path=None):
        self.dist = dist or DistInfo()
        self.run_path = run.path if run is not None else run_path  # the folder's name on every rank
        self.run, self.model, self.optimizer, self.scheduler = run, model, optimizer, scheduler
        self.extra_evaluate = extra_evaluate
        self.evaluate_fn, self.header = evaluate, header
        self.total_steps, self.eval_every, self.batch_size = int(steps), int(eval_every), int(batch_size)
        self.grad_clip, self.log_every, self.score_window = grad_clip, int(log_every), float(score_window)
        self.checkpoint_every = int(checkpoint_every or eval_every)
        self.stop_after, self.logger, self.device = stop_after, logger, torch.device(device)
        self.autocast_dtype, self.progress, self.name = autocast_dtype, progress, name
        self.stateful = dict(stateful or {})
        self._trainable_state = trainable_state or self._default_trainable_state
        self._load_trainable_state = load_trainable_state or (lambda sd: model.load_state_dict(sd, strict=False))
        self._params = [p for g in optimizer.param_groups for p in g["params"]]
        self.state = TrainState()
        self._signal: int | None = None
        self._phase = "setup"
        self._updated = False
        self._t_step = 0.0
        self._session_steps = 0
        self._unchecked: list = []  # (step, loss sum, grad norm, loss terms) not yet read (_check_finite)
        self._divergence: dict | None = None
        self._checkpoint_step: int | None = None  # of the last checkpoint on disk
        self._explosion_warned = False
        self._segment_start = 0  # the step this invocation started from (a resume's checkpoint step)
        self._bar = None
        self.last_score: float | None = None
        self.compile_info: dict = {"enabled": False}
        if compile:
            from .._utils.compile import compile_policy

            self.compile_info = compile_policy(model, mode=compile_mode, backend=compile_backend)
        self.first_step_s: float | None = None  # of this invocation: includes the compile when on
        self.first_eval_s: float | None = None
        if resume:
            self._load()

    # ------------------------------------------------------------------ public
    def autocast(self):
        """The autocast context of the forward pass (a no-op in fp32)."""
        if self.autocast_dtype is None:
            import contextlib

            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)

    def steps(self) -> Iterator[int]:
        """Yield the index of each step still to train; evaluate and checkpoint in between."""
        from tqdm.auto import tqdm

        st = self.state
        old = self._install_signal_handlers()
        self.model.train()
        self._bar = tqdm(total=self.total_steps, initial=st.step, desc=self.name, disable=not self.progress,
                         dynamic_ncols=True)
        self.last_score = max((e["normalized_score"] for e in st.evals if e["step"] == st.step), default=None)
        try:
            while True:
                self._raise_if_signalled()
                if self._eval_pending():
                    self._evaluate_and_save()
                if st.step >= self.total_steps:
                    break
                if self.stop_after is not None and self._session_steps >= self.stop_after:
                    self._save()
                    self._print(f"[{self.name}] stopped at step {st.step}/{self.total_steps} (--stop-after); "
                          f"continue with --resume {self.run_path}")
                    return
                self._phase, self._updated = "train", False
                self._t_step = time.perf_counter()
                yield st.step
                if not self._updated:
                    raise RuntimeError("call trainer.update(losses) once in every step of the loop.")
                self._phase = "between"
                if self._divergence is not None:  # found by update(): nothing more is trained or saved
                    self._fail_diverged()
                self._raise_if_signalled()
                if not self._is_eval_step(st.step) and st.step % self.checkpoint_every == 0:
                    self._save()
        finally:
            self._bar.close()
            self._restore_signal_handlers(old)
            self._phase = "done"

    def update(self, losses: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """One optimiser step on the sum of the ``loss_*`` entries; logs every ``log_every`` steps."""
        st = self.state
        terms = {k: v for k, v in losses.items() if k.startswith("loss_")}
        total = sum(terms.values())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.grad_clip:
            grad_norm = torch.nn.utils.clip_grad_norm_(self._params, self.grad_clip)
        else:  # not clipped, but an inf gradient must still stop the run (see _check_finite)
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in self._params if p.grad is not None])
        if hasattr(grad_norm, "full_tensor"):  # FSDP: a DTensor, the same on every rank
            grad_norm = grad_norm.full_tensor()
        # Kept on the device, not read: checked (one read for many steps) at the next logged
        # step or save, so a divergence costs no synchronisation per step.
        self._unchecked.append((st.step + 1, total.detach(), grad_norm.detach(),
                                {k: v.detach() for k, v in terms.items()}))
        self.optimizer.step()
        self.scheduler.step()
        st.step += 1
        st.samples += self.batch_size
        dt = time.perf_counter() - self._t_step
        st.wall_time_s += dt
        if self.first_step_s is None:
            self.first_step_s = dt
        self._session_steps += 1
        self._updated = True
        if st.step % self.log_every == 0 or st.step == self.total_steps:
            if self._check_finite():  # no row of a diverged step; steps() stops the run next
                self._bar.update(1)
                return total
            row = {"step": st.step, "lr": self.scheduler.get_last_lr()[0]}
            # The global batch's losses: the mean over the ranks of each rank's value (a masked
            # loss divides by the rank's share of the global valid count, so this is the global
            # batch's masked mean, with or without padding).
            row.update(self.dist.mean_floats({k: float(v.detach()) for k, v in losses.items()}))
            row["grad_norm"] = float(grad_norm)
            st.train_log.append(row)
            self._warn_if_exploded(row)
            self._log_scalars({k: v for k, v in row.items() if k != "step"}, st.step, prefix="train/")
            self._bar.set_postfix(loss=f"{row.get('loss_action', float(total.detach())):.4f}",
                                  score="-" if self.last_score is None else f"{self.last_score:.1f}")
        self._bar.update(1)
        return total

    def results(self, finished: bool) -> dict:
        st = self.state
        ps = paper_score(st.evals, self.total_steps, self.score_window)
        last = st.train_log[-1] if st.train_log else {}
        wall = st.wall_time_s
        return {
            **self.header(),
            "finished": finished,
            # finished | stopped (interrupted, --stop-after, or still running) | diverged (exit 3)
            "status": "diverged" if self._divergence else "finished" if finished else "stopped",
            "divergence": self._divergence,
            "loss_explosion": loss_explosion(st.train_log),
            "warnings": self._warnings(),
            "evals": st.evals,
            "score": ps["score"],
            "score_detail": ps,
            "train": {
                "steps": st.step, "total_steps": self.total_steps, "wall_time_s": wall,
                "segments": self._world_segments(),
                "samples_per_s": st.samples / wall if wall > 0 else None,
                "steps_per_s": st.step / wall if wall > 0 else None,
                "eval_time_s": st.eval_time_s,
                "final_loss_action": last.get("loss_action"),
                "final_loss_language": last.get("loss_language"),
                "autocast_dtype": None if self.autocast_dtype is None else str(self.autocast_dtype).split(".")[-1],
                "compile": {**self.compile_info, "first_step_s": self.first_step_s,
                            "first_eval_round_s": self.first_eval_s},
            },
            "train_log": st.train_log,
            "extra_evals": st.extra_evals,
        }

    def finish(self) -> dict:
        """Results of the run; when all steps are done, the finished ``results.json`` and figure."""
        finished = self.state.step >= self.total_steps
        res = self.results(finished=finished)
        if finished and self.dist.is_main:
            with self._writing():
                self.run.write_results(res)
                plot_curve(res, self.run.path / CURVE)
        if self.logger is not None:
            self.logger.close() if hasattr(self.logger, "close") else None
        return res

    # ------------------------------------------------------------------ evaluation
    def _is_eval_step(self, step: int) -> bool:
        return step > 0 and (step == self.total_steps or step % self.eval_every == 0)

    def _eval_pending(self) -> bool:
        st = self.state
        return self._is_eval_step(st.step) and not any(e["step"] == st.step for e in st.evals)

    def _evaluate_and_save(self) -> None:
        st = self.state
        self._save()  # a signal during the evaluation then resumes from exactly here
        self._phase = "eval"
        t0 = time.perf_counter()
        rows = self.evaluate_fn(st.step // self.eval_every)
        extra = self.extra_evaluate() if self.extra_evaluate is not None else None
        self._phase = "between"
        bad = next((r for r in rows if not all(math.isfinite(r[k]) for k in ("mean_return", "normalized_score"))),
                   None)
        if bad is not None:  # finite weights (checked by the save above) whose policy is not
            self._divergence = {"step": st.step, "what": f"non-finite evaluation return (target "
                                f"{bad['target_return']:g})", "value": str(bad["mean_return"])}
            self._fail_diverged()
        dt = time.perf_counter() - t0
        st.eval_time_s += dt
        if self.first_eval_s is None:
            self.first_eval_s = dt
        st.evals.extend({"step": st.step, **r} for r in rows)  # only once the whole round is done
        if extra is not None:
            st.extra_evals.append({"step": st.step, **{k: float(v) for k, v in extra.items()}})
            self._log_scalars(extra, st.step, prefix="eval/")
            for k, v in st.extra_evals[-1].items():
                if not math.isfinite(v):  # a diagnostic, not the score: flagged, and the run goes on
                    self._warn(f"{k} at step {st.step} is {v} (results.json: null, and in \"warnings\").")
        self.last_score = max(r["normalized_score"] for r in rows)
        for r in rows:
            self._log_scalars({f"target_{r['target_return']:g}": r["normalized_score"]}, st.step, prefix="eval/")
        held = rows[0].get("heldout_action_loss") if rows else None  # the same in every row of a round
        if held is not None:
            self._log_scalars({"heldout_action_loss": held}, st.step, prefix="eval/")
            if not math.isfinite(held):  # a diagnostic, not the score: flagged, and the run goes on
                self._warn(f"heldout_action_loss at step {st.step} is {held} (results.json: null, and in \"warnings\").")
        self._bar.set_postfix(score=f"{self.last_score:.1f}")
        self._save()
        if self.dist.is_main:
            with self._writing():
                plot_curve(self.results(False), self.run.path / CURVE)

    # ------------------------------------------------------------------ checkpoints
    def _default_trainable_state(self) -> dict:
        names = {n for n, p in self.model.named_parameters() if p.requires_grad}
        return {n: t for n, t in self.model.state_dict().items() if n in names}

    def _save(self) -> None:
        # No signal may cut a save in half (weights written, state not): they are only recorded.
        phase, self._phase = self._phase, "saving"
        try:
            self._write_checkpoint()
        finally:
            self._phase = phase

    def _write_checkpoint(self) -> None:
        st = self.state
        # Every rank's own streams (its segment sampler, language stream, dropout RNG) go to rank 0.
        if self._check_finite():  # the steps since the last check: never save a diverged model
            self._fail_diverged()
        streams = self.dist.all_gather_object(
            {"stateful": {k: v.state_dict() for k, v in self.stateful.items()}, "rng": rng_state()})
        # Whole tensors (FSDP shards are gathered, a collective on every rank): a sharded run's
        # checkpoint is the same file as a replicated one's, and resumes either way.
        weights, optimizer_state = full_tensors((self._trainable_state(), self.optimizer.state_dict()))
        # A finite loss and gradient can still leave non-finite weights (an infinite weight decay
        # or step size): checked here, once per save, on every rank (replicas agree; FSDP's are whole).
        bad = _first_non_finite({"weights": weights, "optimizer": optimizer_state})
        if self.dist.max_int(1 if bad else 0):
            where, value = bad or ("another process's copy", "nan")
            self._divergence = {"step": st.step, "what": f"non-finite weights after the optimiser step ({where})",
                                "value": value}
            self._fail_diverged()
        if not self.dist.is_main:
            return
        state = {
            "step": st.step,
            "optimizer": optimizer_state,
            "scheduler": self.scheduler.state_dict(),
            **streams[0],  # rank 0's, where a one-process run keeps its own
            "train_state_json": json.dumps({**dataclasses.asdict(st), "world_segments": self._world_segments()}),
            "world_size": self.dist.world_size,
        }
        if self.dist.enabled:
            state["rank_streams"] = streams[1:]
        if self.logger is not None and hasattr(self.logger, "state_dict"):
            try:
                state["logger_json"] = json.dumps(self.logger.state_dict(), default=str)
            except Exception:  # noqa: BLE001 - a logger without a JSON-able state resumes fresh
                pass
        with self._writing():
            self.run.save_checkpoint(weights, state, {"format": "torchrl_lamo trainable weights",
                                                      "name": self.name})
            self._checkpoint_step = st.step
            self.run.write_results(self.results(finished=False))

    def _load(self) -> None:
        # Rank 0 reads the files (the other ranks may not even see the folder), then shares them.
        weights, saved = self.dist.broadcast_object(self.run.load_checkpoint() if self.dist.is_main else None)
        self._load_trainable_state(like_parameters(self.model, weights))
        self.optimizer.load_state_dict(saved["optimizer"])
        shard_optimizer_state_like_parameters(self.optimizer)
        self.scheduler.load_state_dict(saved["scheduler"])
        streams = {"stateful": saved["stateful"], "rng": saved["rng"]}
        saved_world = int(saved.get("world_size", 1))
        if self.dist.rank > 0:
            ranks = saved.get("rank_streams") or []
            streams = ranks[self.dist.rank - 1] if self.dist.rank - 1 < len(ranks) else None
        if saved_world != self.dist.world_size:
            self._print(f"[{self.name}] resuming a {saved_world}-process checkpoint on {self.dist.world_size} "
                        f"process(es): the global batch is the same, but ranks without a saved stream start "
                        "theirs from their seed, so the run is not bit-identical to an unbroken one.")
        if streams is not None:
            for k, v in self.stateful.items():
                v.load_state_dict(streams["stateful"][k])
            set_rng_state(streams["rng"])
        self.state = TrainState(**json.loads(saved["train_state_json"]))
        self._checkpoint_step = self.state.step
        self._explosion_warned = loss_explosion(self.state.train_log) is not None
        self._segment_start = self.state.step
        if not self.state.world_segments and self.state.step > 0:
            # A checkpoint from before segments were kept records only its writer's world size.
            self.state.world_segments = [{"from_step": 0, "to_step": self.state.step, "world_size": saved_world,
                                          "assumed": True}]
        if self.dist.is_main and self.logger is not None:
            # The steps after this checkpoint are trained (and logged) again: cut their old rows.
            st = self.state
            trim_csv_scalars(self.logger, st.step, any(e["step"] == st.step for e in st.evals))

    def _world_segments(self) -> list[dict]:
        """The saved segments, then this invocation's steps on ``world_size`` processes (merged
        into the last segment when that ran on as many)."""
        st, world = self.state, self.dist.world_size
        segments = [dict(s) for s in st.world_segments]
        if st.step > self._segment_start:
            last = segments[-1] if segments else None
            if last and last["world_size"] == world and last["to_step"] == self._segment_start \
                    and not last.get("assumed"):
                last["to_step"] = st.step
            else:
                segments.append({"from_step": self._segment_start, "to_step": st.step, "world_size": world})
        return segments

    # ------------------------------------------------------------------ divergence
    def _check_finite(self) -> bool:
        """Read the loss sums and gradient norms of the steps since the last check (one read for
        all of them) and record the first non-finite one; ``True`` once the run diverged. Every
        rank calls it at the same steps (logged steps, saves); ranks agree on the earliest step."""
        if self._divergence is not None:
            return True
        pending, self._unchecked = self._unchecked, []
        local = None
        if pending:
            dev = pending[0][1].device
            vals = torch.stack([torch.stack([t.float().reshape(()).to(dev), g.float().reshape(()).to(dev)])
                                for _, t, g, _ in pending])
            finite = torch.isfinite(vals).all(dim=1).tolist()
            local = next((i for i, ok in enumerate(finite) if not ok), None)
        code = self.total_steps + 1 - pending[local][0] if local is not None else 0
        agreed = self.dist.max_int(code)
        if not agreed:
            return False
        step = self.total_steps + 1 - agreed
        if local is not None and pending[local][0] == step:
            _, total, gnorm, terms = pending[local]
            values = {k: float(v) for k, v in terms.items()}
            bad = [k for k, v in values.items() if not math.isfinite(v)]
            if bad:
                what, value = f"non-finite loss {', '.join(bad)}", values[bad[0]]
            elif not math.isfinite(float(total)):
                what, value = "non-finite loss (the sum of the loss_* terms)", float(total)
            else:
                what, value = "non-finite gradient norm", float(gnorm)
            self._divergence = {"step": step, "what": what, "value": str(value)}
        else:
            self._divergence = {"step": step, "what": "non-finite loss or gradient on another process",
                                "value": "nan"}
        return True

    def _fail_diverged(self) -> None:
        """Record the divergence in ``results.json`` (nothing else is written) and stop the run."""
        d, st = self._divergence, self.state
        if self.dist.is_main:
            with self._writing():
                self.run.write_results(self.results(finished=False))
        kept = (f"the last finite checkpoint (step {self._checkpoint_step}) is kept in {self.run_path}, nothing "
                "was saved after it" if self._checkpoint_step is not None
                else f"no checkpoint had been saved in {self.run_path} before it")
        advice = "lower --lr" if self.grad_clip else "lower --lr or clip the gradients (--grad-clip)"
        raise TrainingDiverged(
            f"[{self.name}] training diverged at step {d['step']} ({d['what']}: {d['value']}); {kept} "
            f"(results.json: \"status\": \"diverged\"); {advice}, then start again with --overwrite."
            if self.dist.is_main else "")

    def _warn_if_exploded(self, row: dict) -> None:
        """One warning line the first time a logged loss explodes while finite (the rule:
        :func:`~torchrl_lamo.trainer.scoring.loss_explosion`); it is kept in ``results.json``."""
        if self._explosion_warned:
            return
        from .scoring import EXPLOSION_REFERENCE_ROWS

        log = self.state.train_log
        hit = loss_explosion([*log[:min(len(log) - 1, EXPLOSION_REFERENCE_ROWS)], row])
        if hit is not None:
            self._explosion_warned = True
            self._warn(f"the loss exploded at step {hit['step']}: {hit['loss']:.3g}, {hit['ratio']:.3g} x the median "
                       f"of the first logged steps ({hit['reference']:.3g}); the run goes on, but check --lr "
                       "(results.json: \"loss_explosion\").")

    def _warnings(self) -> list[str]:
        st, out = self.state, []
        hit = loss_explosion(st.train_log)
        if hit is not None:
            out.append(f"loss exploded at step {hit['step']} ({hit['ratio']:.3g} x the first logged steps' median)")
        bad = sorted({e["step"] for e in st.evals if isinstance(e.get("heldout_action_loss"), float)
                      and not math.isfinite(e["heldout_action_loss"])})
        out += [f"heldout_action_loss at step {s} is not finite (written as null)" for s in bad]
        for row in st.extra_evals:
            out += [f"{k} at step {row['step']} is not finite (written as null)" for k, v in row.items()
                    if k != "step" and isinstance(v, float) and not math.isfinite(v)]
        return out

    def _warn(self, text: str) -> None:
        if self.dist.is_main:
            print(f"warning: [{self.name}] {text}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ writes
    @contextlib.contextmanager
    def _writing(self):
        """An OS error while writing the run's files (disk full, read-only file system, ...) as
        one line naming the file, what to do, and the checkpoint that is kept."""
        try:
            yield
        except OSError as err:
            raise SaveError(self._write_error_text(err)) from err

    def _write_error_text(self, err: OSError) -> str:
        folder = self.run_path
        elsewhere = "or pick another --out"
        reason, fix = {
            errno.ENOSPC: ("no space left on device", f"free space {elsewhere}"),
            errno.EDQUOT: ("disk quota exceeded", f"free space {elsewhere}"),
            errno.EROFS: ("read-only file system", f"make it writable again {elsewhere}"),
            errno.EACCES: ("permission denied", f"make {folder} writable {elsewhere}"),
            errno.EPERM: ("operation not permitted", f"make {folder} writable {elsewhere}"),
            errno.EFBIG: ("file too large for this process's file-size limit (ulimit -f)",
                          f"raise the limit {elsewhere}"),
        }.get(err.errno, (err.strerror or str(err), f"check the disk {elsewhere}"))
        kept = (f"the previous checkpoint (step {self._checkpoint_step}) is kept (continue with --resume {folder} "
                "once it can be written)" if self._checkpoint_step is not None
                else "no checkpoint had been saved yet")
        return f"cannot write {err.filename or folder}: {reason}; {fix}; {kept}."

    # ------------------------------------------------------------------ signals
    def _install_signal_handlers(self) -> dict:
        from .._utils.parent_watch import signals_are_forwarded

        # Under a launcher that forwards its signals (torchrun, a sweep), a signal sent to every
        # process (a batch scheduler, ``kill`` of each pid) arrives twice: directly and forwarded.
        self._forwarded = self.dist.enabled or signals_are_forwarded()
        self._signal_t: float | None = None
        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread: default behaviour
                pass
        return old

    def _is_copy(self, signum: int) -> bool:
        """A second copy of the signal being handled, not a new request (see :meth:`_on_signal`)."""
        from .._utils.parent_watch import REPEAT_WINDOW_S

        t = getattr(self, "_signal_t", None)
        return (getattr(self, "_forwarded", False) and signum == self._signal and t is not None
                and time.monotonic() - t < REPEAT_WINDOW_S)

    def _restore_signal_handlers(self, old: dict) -> None:
        for sig, handler in old.items():
            if self._signal == sig and getattr(self, "_forwarded", False):
                # The stop is under way; a copy of its signal may still be on its way and must not
                # kill the process by the old handler before it has said where it stopped.
                handler = self._late_copy_handler(handler)
            signal.signal(sig, handler)

    def _late_copy_handler(self, old):
        def handler(signum, frame):
            if self._is_copy(signum):
                return
            signal.signal(signum, old)
            if callable(old):
                old(signum, frame)
            elif old == signal.SIG_DFL:
                signal.raise_signal(signum)

        return handler

    def _on_signal(self, signum, frame) -> None:
        """The first SIGINT/SIGTERM stops at the end of this step with a checkpoint; a new one
        after it stops at once. Under a forwarding launcher the same signal again within
        ``REPEAT_WINDOW_S`` (2 s) is the first one's copy and changes nothing; a different
        signal, or the same one later, is the user's second request."""
        if self._is_copy(signum):
            return
        first = self._signal is None
        self._signal = signum
        if first:
            self._signal_t = time.monotonic()
        if self._phase == "saving" or (first and self._phase in ("train", "between")):
            if first:
                again = "send it again 2 s or more later" if getattr(self, "_forwarded", False) else "send it again"
                self._print(f"\n[{self.name}] {signal.Signals(signum).name}: finishing this step, then saving a "
                            f"checkpoint ({again} to stop at once without saving this step).")
            return
        # A second signal, or one during an evaluation (whose starting state is on disk).
        raise TrainingInterrupted(
            f"[{self.name}] {signal.Signals(signum).name}: stopped at once; the checkpoint on disk is the last "
            f"complete one. Continue with --resume {self.run_path}" if self.dist.is_main else "", 128 + signum)

    def _raise_if_signalled(self) -> None:
        if self.dist.enabled:
            # A signal seen by any rank stops all of them at this same step (and the checkpoint
            # below is a collective). Ranks that have not seen it yet stop with SIGTERM's code.
            signum = self.dist.max_int(self._signal or 0)
            if signum and self._signal is None:
                self._signal_t = time.monotonic()  # its copy may still reach this rank
            self._signal = signum or None
        if self._signal is None:
            return
        self._save()
        raise TrainingInterrupted(
            f"[{self.name}] {signal.Signals(self._signal).name}: stopped at step {self.state.step}/"
            f"{self.total_steps}, checkpoint saved. Continue with --resume {self.run_path}" if self.dist.is_main
            else "", 128 + self._signal)

    def _print(self, *args) -> None:
        if self.dist.is_main:
            print(*args, flush=True)

    def _log_scalars(self, values: dict, step: int, prefix: str) -> None:
        if self.logger is None:
            return
        with self._writing():
            for k, v in values.items():
                if v is not None:
                    self.logger.log_scalar(prefix + k, float(v), step=step)


def _first_non_finite(obj, where: str = "") -> tuple[str, str] | None:
    """``(name, value)`` of the first floating tensor in ``obj`` (nested dicts / lists) holding a
    NaN or an infinity, or ``None``: one read for all of them (the bad one is then looked up)."""
    found: list[tuple[str, torch.Tensor]] = []

    def walk(o, name):
        if isinstance(o, torch.Tensor):
            if o.is_floating_point() and o.numel():
                found.append((name, o))
        elif isinstance(o, dict):
            for k, v in o.items():
                walk(v, f"{name}.{k}" if name else str(k))
        elif isinstance(o, (list, tuple)):
            for i, v in enumerate(o):
                walk(v, f"{name}[{i}]")

    walk(obj, where)
    if not found:
        return None
    dev = found[0][1].device
    ok = torch.stack([torch.isfinite(t).all().to(dev) for _, t in found]).tolist()
    for (name, t), good in zip(found, ok):
        if not good:
            return name, str(t[~torch.isfinite(t)].flatten()[0].item())
    return None
