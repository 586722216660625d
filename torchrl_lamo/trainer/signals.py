"""SIGINT/SIGTERM during a run: what a signal means at each phase of the loop.

The first signal during a training step only sets a flag: the step finishes, a checkpoint of
it is written, and :class:`TrainingInterrupted` is raised (exit 130 / 143 with the resume
command). During an evaluation (whose starting state is on disk) it stops at once. A second
signal stops at once without saving; the previous checkpoint stays valid. Under a launcher that
forwards its signals (torchrun, a sweep) a signal sent to every process arrives twice, directly
and forwarded: the same signal again within ``REPEAT_WINDOW_S`` is the first one's copy.
Ranks of a distributed run agree on a signal at each step (:meth:`SignalGuard.agreed`), so all
stop at the same one.
"""

from __future__ import annotations

import contextlib
import signal
import time

from .._utils.distributed import DistInfo
from .config.entry import TrainingInterrupted

__all__ = ["SignalGuard"]

# The loop's phases: "setup" (before the loop), "train" (the script's step body), "between"
# (the loop's bookkeeping), "eval", "saving" (no signal may cut a save in half), "done".
_FINISH_THE_STEP = ("train", "between")


class SignalGuard:
    """The run's SIGINT/SIGTERM handlers and what a signal decided.

    ``phase`` is set by the trainer as the loop goes; ``signum`` is the signal to stop for
    (``None``: none yet). ``run_path`` and ``name`` only go into the messages."""

    def __init__(self, dist: DistInfo, name: str, run_path):
        self.dist, self.name, self.run_path = dist, name, run_path
        self.signum: int | None = None
        self.phase = "setup"
        self._forwarded = False  # copies of each signal may arrive (set by install())
        self._signal_t: float | None = None  # when the first signal arrived
        self._old: dict = {}

    def install(self) -> None:
        from .._utils.parent_watch import signals_are_forwarded

        self._forwarded = self.dist.enabled or signals_are_forwarded()
        self._signal_t = None
        self._old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread: default behaviour
                pass

    def restore(self) -> None:
        for sig, handler in self._old.items():
            if self.signum == sig and self._forwarded:
                # The stop is under way; a copy of its signal may still be on its way and must not
                # kill the process by the old handler before it has said where it stopped.
                handler = self._late_copy_handler(handler)
            signal.signal(sig, handler)

    @contextlib.contextmanager
    def saving(self):
        """A save no signal may cut in half (weights written, state not): signals are only recorded."""
        phase, self.phase = self.phase, "saving"
        try:
            yield
        finally:
            self.phase = phase

    def agreed(self) -> int | None:
        """The signal to stop for at this step, the same on every rank (a collective under
        torchrun: ranks that have not seen it yet stop with the code of the one seen)."""
        if self.dist.enabled:
            signum = self.dist.max_int(self.signum or 0)
            if signum and self.signum is None:
                self._signal_t = time.monotonic()  # its copy may still reach this rank
            self.signum = signum or None
        return self.signum

    def stopped_with_checkpoint(self, step: int, total_steps: int) -> TrainingInterrupted:
        """The error to raise once the checkpoint of ``step`` is written."""
        return TrainingInterrupted(
            f"[{self.name}] {signal.Signals(self.signum).name}: stopped at step {step}/{total_steps}, checkpoint "
            f"saved. Continue with --resume {self.run_path}" if self.dist.is_main else "", 128 + self.signum)

    def _is_copy(self, signum: int) -> bool:
        """A second copy of the signal being handled, not a new request (see :meth:`_on_signal`)."""
        from .._utils.parent_watch import REPEAT_WINDOW_S

        t = self._signal_t
        return self._forwarded and signum == self.signum and t is not None and time.monotonic() - t < REPEAT_WINDOW_S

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
        first = self.signum is None
        self.signum = signum
        if first:
            self._signal_t = time.monotonic()
        if self.phase == "saving" or (first and self.phase in _FINISH_THE_STEP):
            if first:
                again = "send it again 2 s or more later" if self._forwarded else "send it again"
                self._print(f"\n[{self.name}] {signal.Signals(signum).name}: finishing this step, then saving a "
                            f"checkpoint ({again} to stop at once without saving this step).")
            return
        # A second signal, or one during an evaluation (whose starting state is on disk).
        raise TrainingInterrupted(
            f"[{self.name}] {signal.Signals(signum).name}: stopped at once; the checkpoint on disk is the last "
            f"complete one. Continue with --resume {self.run_path}" if self.dist.is_main else "", 128 + signum)

    def _print(self, *args) -> None:
        if self.dist.is_main:
            print(*args, flush=True)
