"""The optimisation loop's bookkeeping: the script owns the loop body, :class:`OfflineTrainer`
owns everything around it.

    trainer = OfflineTrainer(run=run, model=model, optimizer=opt, scheduler=sched, evaluate=evaluate,
                             header=header, schedule=TrainSchedule(steps=1000, eval_every=100),
                             options=StepOptions(batch_size=64))
    for step in trainer.steps():          # evaluates, checkpoints, handles signals
        losses = loss_module(data.sample())
        trainer.update(losses)            # sum of loss_*, backward, clip, optimiser, schedule, log
    results = trainer.finish()

``trainer.resume()`` before the loop continues the run from its checkpoint, exactly: SIGINT /
SIGTERM never stop a step half-way (:mod:`.signals`); evaluations do not change the model, and
the state before one is saved before it starts, so a signal during an evaluation stops it at
once and the resumed run redoes it. ``kill -9`` loses at most the steps since the last
checkpoint (``checkpoint_every``).

The trainer composes one part per job: :class:`~.schedule.TrainSchedule` (which steps
evaluate, checkpoint, log), :class:`~.step.StepOptions` (how a step runs),
:class:`~.checkpointing.Checkpointer` (the checkpoint files), :class:`~.signals.SignalGuard`,
:class:`~.divergence.DivergenceWatch`, :class:`~.scalars.ScalarLog` and
:func:`~.write_errors.reporting_write_errors`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping

import torch

from .._utils.distributed import DistInfo
from .checkpointing import CheckpointContents, Checkpointer, GeneratorState, TrainState, world_segments
from .divergence import DivergenceWatch, diverged_error, run_warnings
from .run_dir import CURVE, RunDir
from .scalars import ScalarLog
from .schedule import TrainSchedule
from .scoring import loss_explosion, paper_score, plot_curve
from .signals import SignalGuard
from .step import StepOptions, backward_and_clip
from .write_errors import reporting_write_errors

__all__ = ["OfflineTrainer", "TrainState", "GeneratorState", "TrainSchedule", "StepOptions", "CheckpointContents"]


class OfflineTrainer:
    """Bookkeeping of one offline training run (see the module docstring).

    Args:
        run: the locked :class:`RunDir` (``None`` on ranks > 0 of a distributed run, with
            ``run_path`` its folder's name for messages).
        model: the module that trains (``train()`` mode is set).
        optimizer, scheduler: the optimiser and its per-step LR schedule.
        evaluate: ``evaluate(round_index) -> list[dict]`` (the evaluator's per-target rows).
        header: ``header() -> dict`` of the results' static part (config, data, params).
        schedule: which steps evaluate, checkpoint and log (:class:`TrainSchedule`).
        options: how each step runs (:class:`StepOptions`: batch size, clipping, precision,
            compile). ``results["train"]["compile"]`` records what ran and the first step's time
            of this invocation (the compile, when on).
        checkpoint: what a checkpoint stores besides the optimiser and schedule
            (:class:`CheckpointContents`: the ``stateful`` objects, the model's trainable state).
        extra_evaluate: ``extra_evaluate() -> {name: value}``, run after each evaluation round
            (e.g. the held-out language CE); kept in ``results["extra_evals"]``, logged as
            ``eval/<name>`` and plotted.
        logger: a torchrl ``Logger`` (or ``None``).
        dist: the :class:`~torchrl_lamo._utils.distributed.DistInfo` of a torchrun run (default: one
            process). Every rank runs the loop in step; signals are agreed on at each step, so all
            ranks stop at the same one; rank 0 alone writes, and its checkpoint holds every
            rank's ``stateful`` and RNG state (``run`` is ``None`` on the other ranks).
        progress, name: the progress bar, and the run's name in messages.
    """

    def __init__(self, *, run: RunDir | None, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler,
                 evaluate: Callable[[int], list[dict]], header: Callable[[], dict], schedule: TrainSchedule,
                 options: StepOptions, checkpoint: CheckpointContents | None = None,
                 extra_evaluate: Callable[[], dict[str, float]] | None = None, logger=None,
                 dist: DistInfo | None = None, run_path=None, progress: bool = True, name: str = "run"):
        self.dist = dist or DistInfo()
        self.run_path = run.path if run is not None else run_path  # the folder's name on every rank
        self.run, self.model, self.optimizer, self.scheduler = run, model, optimizer, scheduler
        self.evaluate_fn, self.header, self.extra_evaluate = evaluate, header, extra_evaluate
        self.schedule, self.options, self.logger = schedule, options, logger
        self.progress, self.name = progress, name
        self.checkpoints = Checkpointer(run, self.dist, model, optimizer, scheduler,
                                        checkpoint or CheckpointContents(), name)
        self.signals = SignalGuard(self.dist, name, self.run_path)
        self.divergence = DivergenceWatch(self.dist, schedule.steps)
        self.scalars = ScalarLog(logger, self._writing)
        self._params = [p for g in optimizer.param_groups for p in g["params"]]
        self.state = TrainState()
        self._updated = False
        self._t_step = 0.0
        self._session_steps = 0
        self._segment_start = 0  # the step this invocation started from (a resume's checkpoint step)
        self._bar = None
        self.last_score: float | None = None
        self.compile_info: dict = {"enabled": False}
        if options.compile:
            from .._utils.compile import compile_policy

            self.compile_info = compile_policy(model, mode=options.compile_mode, backend=options.compile_backend)
        self.first_step_s: float | None = None  # of this invocation: includes the compile when on
        self.first_eval_s: float | None = None

    @property
    def total_steps(self) -> int:
        return self.schedule.steps

    # ------------------------------------------------------------------ public
    def autocast(self):
        """The autocast context of the forward pass (a no-op in fp32)."""
        return self.options.autocast()

    def resume(self) -> None:
        """Continue the run from the checkpoint in ``run``: weights, optimiser, schedule, the
        ``stateful`` objects, the RNG (global state: hence a call of its own), and the loop's state."""
        self.state = self.checkpoints.load()
        self.divergence.resumed(self.state.train_log)
        self._segment_start = self.state.step
        if self.dist.is_main:
            st = self.state
            self.scalars.resume_at(st.step, any(e["step"] == st.step for e in st.evals))

    def steps(self) -> Iterator[int]:
        """Yield the index of each step still to train; evaluate and checkpoint in between."""
        from tqdm.auto import tqdm

        st, schedule, signals = self.state, self.schedule, self.signals
        signals.install()
        self.model.train()
        self._bar = tqdm(total=schedule.steps, initial=st.step, desc=self.name, disable=not self.progress,
                         dynamic_ncols=True)
        self.last_score = max((e["normalized_score"] for e in st.evals if e["step"] == st.step), default=None)
        try:
            while True:
                self._raise_if_signalled()
                if self._eval_pending():
                    self._evaluate_and_save()
                if st.step >= schedule.steps:
                    break
                if schedule.stops_invocation(self._session_steps):
                    self._save()
                    self._print(f"[{self.name}] stopped at step {st.step}/{schedule.steps} (--stop-after); "
                                f"continue with --resume {self.run_path}")
                    return
                signals.phase, self._updated = "train", False
                self._t_step = time.perf_counter()
                yield st.step
                if not self._updated:
                    raise RuntimeError("call trainer.update(losses) once in every step of the loop.")
                signals.phase = "between"
                if self.divergence.found is not None:  # found by update(): nothing more is trained or saved
                    self._fail_diverged()
                self._raise_if_signalled()
                if schedule.is_checkpoint_step(st.step):
                    self._save()
        finally:
            self._bar.close()
            signals.restore()
            signals.phase = "done"

    def update(self, losses: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """One optimiser step on the sum of the ``loss_*`` entries; logs every ``log_every`` steps."""
        st = self.state
        terms = {k: v for k, v in losses.items() if k.startswith("loss_")}
        total = sum(terms.values())
        grad_norm = backward_and_clip(total, self.optimizer, self._params, self.options.grad_clip)
        self.divergence.record(st.step + 1, total, grad_norm, terms)
        self.optimizer.step()
        self.scheduler.step()
        st.step += 1
        st.samples += self.options.batch_size
        dt = time.perf_counter() - self._t_step
        st.wall_time_s += dt
        if self.first_step_s is None:
            self.first_step_s = dt
        self._session_steps += 1
        self._updated = True
        if self.schedule.is_log_step(st.step) and not self.divergence.check():  # no row of a diverged step
            self._log_row(losses, total, grad_norm)
        self._bar.update(1)
        return total

    def results(self, finished: bool) -> dict:
        st, diverged = self.state, self.divergence.found
        ps = paper_score(st.evals, self.schedule.steps, self.schedule.score_window)
        last = st.train_log[-1] if st.train_log else {}
        wall, dtype = st.wall_time_s, self.options.autocast_dtype
        return {
            **self.header(),
            "finished": finished,
            # finished | stopped (interrupted, --stop-after, or still running) | diverged (exit 3)
            "status": "diverged" if diverged else "finished" if finished else "stopped",
            "divergence": diverged,
            "loss_explosion": loss_explosion(st.train_log),
            "warnings": run_warnings(st.train_log, st.extra_evals, st.evals),
            "evals": st.evals,
            "score": ps["score"],
            "score_detail": ps,
            "train": {
                "steps": st.step, "total_steps": self.schedule.steps, "wall_time_s": wall,
                "segments": self._world_segments(),
                "samples_per_s": st.samples / wall if wall > 0 else None,
                "steps_per_s": st.step / wall if wall > 0 else None,
                "eval_time_s": st.eval_time_s,
                "final_loss_action": last.get("loss_action"),
                "final_loss_language": last.get("loss_language"),
                "autocast_dtype": None if dtype is None else str(dtype).split(".")[-1],
                "compile": {**self.compile_info, "first_step_s": self.first_step_s,
                            "first_eval_round_s": self.first_eval_s},
            },
            "train_log": st.train_log,
            "extra_evals": st.extra_evals,
        }

    def finish(self) -> dict:
        """Results of the run; when all steps are done, the finished ``results.json`` and figure."""
        finished = self.state.step >= self.schedule.steps
        res = self.results(finished=finished)
        if finished and self.dist.is_main:
            with self._writing():
                self.run.write_results(res)
                plot_curve(res, self.run.path / CURVE)
        self.scalars.close()
        return res

    # ------------------------------------------------------------------ logging
    def _log_row(self, losses: Mapping[str, torch.Tensor], total: torch.Tensor, grad_norm: torch.Tensor) -> None:
        st = self.state
        row = {"step": st.step, "lr": self.scheduler.get_last_lr()[0]}
        # The global batch's losses: the mean over the ranks of each rank's value (a masked
        # loss divides by the rank's share of the global valid count, so this is the global
        # batch's masked mean, with or without padding).
        row.update(self.dist.mean_floats({k: float(v.detach()) for k, v in losses.items()}))
        row["grad_norm"] = float(grad_norm)
        st.train_log.append(row)
        warning = self.divergence.explosion_warning(st.train_log, row)
        if warning is not None:
            self._warn(warning)
        self.scalars.log({k: v for k, v in row.items() if k != "step"}, st.step, prefix="train/")
        self._bar.set_postfix(loss=f"{row.get('loss_action', float(total.detach())):.4f}",
                              score="-" if self.last_score is None else f"{self.last_score:.1f}")

    def _print(self, *args) -> None:
        if self.dist.is_main:
            print(*args, flush=True)

    def _warn(self, text: str) -> None:
        if self.dist.is_main:
            print(f"warning: [{self.name}] {text}", file=sys.stderr, flush=True)

    def _writing(self):
        return reporting_write_errors(self.run_path, lambda: self.checkpoints.step)

    # ------------------------------------------------------------------ evaluation
    def _eval_pending(self) -> bool:
        st = self.state
        return self.schedule.is_eval_step(st.step) and not any(e["step"] == st.step for e in st.evals)

    def _evaluate_and_save(self) -> None:
        st = self.state
        self._save()  # a signal during the evaluation then resumes from exactly here
        # A signal recorded during that save stops here, not after an evaluation of minutes (or,
        # at the last step, never: the run would finish as if no one had asked it to stop).
        self._raise_if_signalled()
        self.signals.phase = "eval"
        t0 = time.perf_counter()
        rows = self.evaluate_fn(self.schedule.eval_round(st.step))
        extra = self.extra_evaluate() if self.extra_evaluate is not None else None
        self.signals.phase = "between"
        if self.divergence.check_evaluation(st.step, rows):
            self._fail_diverged()
        dt = time.perf_counter() - t0
        st.eval_time_s += dt
        if self.first_eval_s is None:
            self.first_eval_s = dt
        st.evals.extend({"step": st.step, **r} for r in rows)  # only once the whole round is done
        if extra is not None:
            st.extra_evals.append({"step": st.step, **{k: float(v) for k, v in extra.items()}})
            self.scalars.log(extra, st.step, prefix="eval/")
            for k, v in st.extra_evals[-1].items():
                if not math.isfinite(v):  # a diagnostic, not the score: flagged, and the run goes on
                    self._warn(f"{k} at step {st.step} is {v} (results.json: null, and in \"warnings\").")
        self.last_score = max(r["normalized_score"] for r in rows)
        for r in rows:
            self.scalars.log({f"target_{r['target_return']:g}": r["normalized_score"]}, st.step, prefix="eval/")
        held = rows[0].get("heldout_action_loss") if rows else None  # the same in every row of a round
        if held is not None:
            self.scalars.log({"heldout_action_loss": held}, st.step, prefix="eval/")
            if not math.isfinite(held):  # a diagnostic, not the score: flagged, and the run goes on
                self._warn(f"heldout_action_loss at step {st.step} is {held} (results.json: null, and in \"warnings\").")
        self._bar.set_postfix(score=f"{self.last_score:.1f}")
        self._save()
        if self.dist.is_main:
            with self._writing():
                plot_curve(self.results(False), self.run.path / CURVE)

    # ------------------------------------------------------------------ checkpoints, stops
    def _save(self) -> None:
        with self.signals.saving():
            self._write_checkpoint()

    def _write_checkpoint(self) -> None:
        st = self.state
        if self.divergence.check():  # the steps since the last check: never save a diverged model
            self._fail_diverged()
        streams, weights, optimizer_state = self.checkpoints.gather()
        if self.divergence.check_weights(st.step, {"weights": weights, "optimizer": optimizer_state}):
            self._fail_diverged()
        if not self.dist.is_main:
            return
        state_json = json.dumps({**dataclasses.asdict(st), "world_segments": self._world_segments()})
        with self._writing():
            self.checkpoints.write(st.step, state_json, streams, weights, optimizer_state, self.scalars.state_json())
            self.run.write_results(self.results(finished=False))

    def _world_segments(self) -> list[dict]:
        return world_segments(self.state.world_segments, self._segment_start, self.state.step, self.dist.world_size)

    def _fail_diverged(self) -> None:
        """Record the divergence in ``results.json`` (nothing else is written) and stop the run."""
        if self.dist.is_main:
            with self._writing():
                self.run.write_results(self.results(finished=False))
        raise diverged_error(self.divergence.found, name=self.name, run_path=self.run_path,
                             checkpoint_step=self.checkpoints.step, clipped=bool(self.options.grad_clip),
                             is_main=self.dist.is_main)

    def _raise_if_signalled(self) -> None:
        # A signal seen by any rank stops all of them at this same step (the checkpoint is a collective).
        if self.signals.agreed() is None:
            return
        self._save()
        raise self.signals.stopped_with_checkpoint(self.state.step, self.schedule.steps)
