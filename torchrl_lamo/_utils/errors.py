"""Errors that are the user's to fix: the command-line entry points print them as one line
(exit 2, no traceback unless ``--debug``). Anything else is a bug and keeps its traceback."""

from __future__ import annotations

__all__ = ["UserError", "UsageError", "SaveError", "TrainingDiverged", "EXIT_DIVERGED"]


class UserError(Exception):
    """The base of every error whose message tells the user what to fix (a flag, a file, a
    dataset): :func:`torchrl_lamo.trainer.config.cli` prints it as one line and exits 2."""


class UsageError(UserError, ValueError):
    """A bad flag, file or combination; the message names it and says what to do."""


class SaveError(UserError):
    """A file of a run could not be written (disk full, read-only file system, no permission,
    file-size limit); the message names the file, what to do, and the checkpoint that is kept."""


EXIT_DIVERGED = 3


class TrainingDiverged(RuntimeError):
    """A non-finite loss, gradient norm, weight or evaluation return stopped a run: nothing was
    saved after it, ``results.json`` says ``"status": "diverged"``, and :func:`cli` prints the
    message as one ``error:`` line and exits ``EXIT_DIVERGED`` (3). Not a :class:`UserError`: it is
    a result of the run (a sweep counts it as failed and does not retry it), not a bad input."""

    exit_code = EXIT_DIVERGED
