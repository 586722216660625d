"""The run's scalars in its torchrl logger (``train/*`` rows, ``eval/*`` scores): written,
trimmed on resume, and the logger's own state kept with the checkpoint."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable

from .._utils.loggers import trim_csv_scalars

__all__ = ["ScalarLog"]


class ScalarLog:
    """``logger`` is a torchrl ``Logger`` or ``None`` (ranks > 0, or no ``--logger``): then
    every call does nothing. ``writing()`` wraps each write (how OS errors are reported)."""

    def __init__(self, logger, writing: Callable[[], contextlib.AbstractContextManager]):
        self.logger, self._writing = logger, writing

    def log(self, values: dict, step: int, prefix: str) -> None:
        if self.logger is None:
            return
        with self._writing():
            for k, v in values.items():
                if v is not None:
                    self.logger.log_scalar(prefix + k, float(v), step=step)

    def resume_at(self, step: int, evaluated: bool) -> None:
        """The steps after the checkpoint of ``step`` are trained (and logged) again: cut their
        old rows (and the evaluation's, unless the checkpoint holds it)."""
        if self.logger is not None:
            trim_csv_scalars(self.logger, step, evaluated)

    def state_json(self) -> str | None:
        if self.logger is None or not hasattr(self.logger, "state_dict"):
            return None
        try:
            return json.dumps(self.logger.state_dict(), default=str)
        except Exception:  # noqa: BLE001 - a logger without a JSON-able state resumes fresh
            return None

    def close(self) -> None:
        if self.logger is not None and hasattr(self.logger, "close"):
            self.logger.close()
