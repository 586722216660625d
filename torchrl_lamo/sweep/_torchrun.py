"""``python -m torchrl_lamo.sweep._torchrun [torchrun options] SCRIPT ...``: torchrun, as a sweep runs
a cell with ``resources.nproc > 1``, with the exit status of a stopped run.

``torchrun`` itself ends with a ``SignalException`` traceback and exit 1 when it is signalled
(its workers checkpoint and exit 143), and with exit 1 and a failure report when its workers
were signalled directly and exited 130 / 143. Here it exits ``128 + signal`` in both cases,
with one line, like a one-process run: a stopped run is not a crashed one. Everything else is
torchrun's own behaviour (it forwards the signal to every worker once, and SIGKILLs the ones
still running 30 s later).
"""

from __future__ import annotations

import sys

__all__ = ["main"]

STOPPED = (130, 143)  # what a worker exits with after SIGINT / SIGTERM (trainer/config/entry.py cli)


def main(argv: list[str] | None = None) -> int:
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import parse_args, run

    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        run(args)
    except SignalException as err:
        code = 128 + int(err.sigval)
        print(f"[torchrun] stopped by {err.sigval.name}: the workers were asked to checkpoint and exit",
              file=sys.stderr, flush=True)
        return code
    except ChildFailedError as err:
        codes = {f.exitcode for f in err.failures.values()}
        if codes and codes <= set(STOPPED):
            print(f"[torchrun] the workers were stopped by a signal (exit {sorted(codes)})", file=sys.stderr,
                  flush=True)
            return max(codes)
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
