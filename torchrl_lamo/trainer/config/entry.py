"""A script's ``main`` run as a command: what each way of ending means for the exit code and
the one line on stderr. Every error whose message tells the user what to fix derives from
:class:`~torchrl_lamo._utils.errors.UserError` (a bad flag, file or dataset); anything else is
a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from ..._utils.errors import TrainingDiverged, UserError

__all__ = ["cli", "TrainingInterrupted"]


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped a run; exit with ``exit_code`` (128 + the signal number).

    A ``KeyboardInterrupt``, so that library code catching ``Exception`` does not swallow it."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def cli(main: Callable[[list[str] | None], Any], argv=None) -> None:
    """Run an example's ``main`` as a command: usage errors as one line and exit 2,
    a diverged run (:class:`~torchrl_lamo._utils.errors.TrainingDiverged`) one line and exit 3,
    an interrupted run exits 130 (SIGINT) / 143 (SIGTERM) after printing how to resume.
    ``--debug`` shows the traceback of a usage error or a diverged run instead."""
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
    except UserError as err:  # usage errors, and the datasets package's data errors: the user's to fix
        if debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
