"""What a run does at which step: the schedule of evaluations, checkpoints and logged rows,
and where one invocation stops (``--stop-after``), as one value the trainer reads."""

from __future__ import annotations

import dataclasses

__all__ = ["TrainSchedule"]


@dataclasses.dataclass(frozen=True)
class TrainSchedule:
    """The step schedule of one run.

    Args:
        steps: optimiser steps of the whole run.
        eval_every: steps between evaluation rounds (the last step always evaluates).
        checkpoint_every: steps between checkpoints outside evaluations (default
            ``eval_every``; every evaluation saves before and after it).
        log_every: steps between logged rows (the last step always logs).
        stop_after: stop with a checkpoint after that many steps in this invocation.
        score_window: fraction of the final steps the paper score averages.
    """

    steps: int
    eval_every: int
    checkpoint_every: int | None = None
    log_every: int = 10
    stop_after: int | None = None
    score_window: float = 0.2

    def __post_init__(self):
        # Frozen, so normalised once, here (the config's values may be strings of a YAML file's numbers).
        for name, value in (("steps", int(self.steps)), ("eval_every", int(self.eval_every)),
                            ("checkpoint_every", int(self.checkpoint_every or self.eval_every)),
                            ("log_every", int(self.log_every)), ("score_window", float(self.score_window))):
            object.__setattr__(self, name, value)

    @classmethod
    def from_config(cls, cfg, **more) -> TrainSchedule:
        """The schedule a :class:`~torchrl_lamo.trainer.config.BaseConfig` sets (``more``: a
        subclass's own fields)."""
        return cls(steps=cfg.steps, eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every,
                   log_every=cfg.log_every, stop_after=cfg.stop_after, **more)

    def is_eval_step(self, step: int) -> bool:
        return step > 0 and (step == self.steps or step % self.eval_every == 0)

    def eval_round(self, step: int) -> int:
        """The ordinal of the evaluation at ``step`` (its episodes' seeds follow from it)."""
        return step // self.eval_every

    def is_checkpoint_step(self, step: int) -> bool:
        """A checkpoint after this step (an evaluation step saves around its evaluation instead)."""
        return not self.is_eval_step(step) and step % self.checkpoint_every == 0

    def is_log_step(self, step: int) -> bool:
        return step % self.log_every == 0 or step == self.steps

    def stops_invocation(self, steps_this_invocation: int) -> bool:
        return self.stop_after is not None and steps_this_invocation >= self.stop_after
