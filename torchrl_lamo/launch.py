"""``python -m torchrl_lamo.launch [torchrun options] SCRIPT [script options]``: ``torchrun`` with the
exit status and the one-line messages of a one-process run.

Plain ``torchrun`` turns every worker's non-zero exit into exit 1 and a ``ChildFailedError`` report,
and a signal to itself into a ``SignalException`` traceback. So a stopped run (workers exit 130 / 143
after saving), a usage error (2) and a diverged run (3) all look like a crash to a shell or a
scheduler. This launcher runs torchrun unchanged (same options, same rendezvous, same forwarding of
signals to the workers) and maps those outcomes back:

* torchrun signalled: ``128 + signal``, one line (its workers were asked to checkpoint and exit);
* every failed worker exited with one of the project's documented codes (2, 3, 130, 143): that code
  (the highest when they differ), one line; each worker already printed its own ``error:`` line;
* anything else (a crash): torchrun's own report, exit 1.
"""

from __future__ import annotations

import sys

__all__ = ["main", "DOCUMENTED_EXIT_CODES"]

# What a worker exits with on purpose (trainer/config/entry.py cli): usage error, divergence, SIGINT, SIGTERM.
DOCUMENTED_EXIT_CODES = (2, 3, 130, 143)
_MEANING = {2: "a usage error", 3: "a diverged run", 130: "stopped by SIGINT", 143: "stopped by SIGTERM"}


def main(argv: list[str] | None = None) -> int:
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import parse_args, run

    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        run(args)
    except SignalException as err:
        print(f"[torchrun] stopped by {err.sigval.name}: the workers were asked to checkpoint and exit",
              file=sys.stderr, flush=True)
        return 128 + int(err.sigval)
    except ChildFailedError as err:
        codes = sorted({f.exitcode for f in err.failures.values()})
        # Workers torchrun itself terminated after the first failure show a negative (signal) code.
        ours = [c for c in codes if c in DOCUMENTED_EXIT_CODES]
        if ours and all(c in DOCUMENTED_EXIT_CODES or c < 0 for c in codes):
            code, codes = max(ours), ours
            print(f"[torchrun] workers exited {codes} ({', '.join(_MEANING[c] for c in codes)}); see their "
                  "error lines above", file=sys.stderr, flush=True)
            return code
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
