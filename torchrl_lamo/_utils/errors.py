"""Errors that are the user's to fix: the command-line entry points print them as one line
(exit 2, no traceback unless ``--debug``). Anything else is a bug and keeps its traceback."""

from __future__ import annotations

__all__ = ["UsageError"]


class UsageError(ValueError):
    """A bad flag, file or combination; the message names it and says what to do."""
