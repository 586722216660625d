"""``python -m torchrl_lamo.sweep GRID.yaml [--engine local|ray|submitit]``: run every
(task, ratio, seed, method) cell of a grid, skip the finished ones, retry the failed ones,
and collect every ``results.json`` into the score table.

Writes, beside the run folders (``out`` of the grid): ``sweep_summary.json`` (every cell:
status, attempts with their commands and exit codes, wall time; the engine, the grid and its
seeds; the table), rewritten atomically as cells end, and the table alone in ``sweep_summary.md``.
See ``docs/sweeps.md``.

    python -m torchrl_lamo.sweep grid.yaml                             # this machine, one cell at a time
    python -m torchrl_lamo.sweep grid.yaml --engine local --max-concurrent 2
    python -m torchrl_lamo.sweep grid.yaml --engine ray --num-cpus 8   # a local Ray instance
    python -m torchrl_lamo.sweep grid.yaml --engine ray --address auto # a running cluster (ray start --head)
    python -m torchrl_lamo.sweep grid.yaml --engine submitit           # SLURM, through submitit
    python -m torchrl_lamo.sweep grid.yaml --collect                   # run nothing: the table only
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shlex
import socket
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from .._utils.cli_args import ArgumentParser, nonneg_int, positive_float, positive_int
from .._utils.errors import UsageError
from .._utils.io import atomic_write_bytes, atomic_write_json
from .cell import attempt_records, cell_command, cell_state, divergence_note, read_results, score_is_finite, stop_live
from .engines import ENGINES, soft_stop
from .grid import Cell, Grid, load_grid
from .records import read_record, stale_run_note, sync_record
from .table import collect, format_markdown, table_rows

__all__ = ["FAILED", "main", "run_sweep", "summary_paths"]

FAILED = ("failed", "diverged", "interrupted")  # statuses that make the sweep exit non-zero
LOCK = ".sweep.lock"


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m torchrl_lamo.sweep", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grid", help="the GRID.yaml (docs/sweeps.md)")
    p.add_argument("--engine", choices=sorted(ENGINES), default="local", help="who runs the cells (default local)")
    p.add_argument("--out", default=None, help="run folders' root (replaces the grid's out)")
    p.add_argument("--retries", type=nonneg_int, default=None, help="retries of a failed cell (replaces the grid's)")
    p.add_argument("--max-concurrent", type=positive_int, default=None,
                   help="cells at once (local: default 1; ray: default as many as the resources allow; "
                        "submitit on SLURM: the array parallelism)")
    p.add_argument("--address", default=None, help="ray: attach to this running Ray head (auto, or host:6379)")
    p.add_argument("--num-cpus", type=positive_int, default=None, help="ray: CPUs of the local instance (default all)")
    p.add_argument("--num-gpus", type=nonneg_int, default=None, help="ray: GPUs of the local instance (default all)")
    p.add_argument("--submitit-cluster", default=None, choices=["slurm", "local"],
                   help="submitit: the executor (default: slurm where sbatch is found, else local)")
    p.add_argument("--submitit-param", action="append", default=[], metavar="KEY=VALUE",
                   help="submitit: an executor parameter, e.g. slurm_partition=gpu (repeatable)")
    p.add_argument("--time-budget", type=positive_float, default=None,
                   help="local: start no new cell after this many seconds, nor one that its method's finished "
                        "cells (run folders, records) say would end after them")
    p.add_argument("--time-limit", type=positive_float, default=None,
                   help="local: after this many seconds the running cells checkpoint and stop, as on Ctrl-C "
                        "(status 'stopped (time limit)'), and the sweep ends, exit 0 unless a cell failed; the "
                        "same command resumes them")
    p.add_argument("--summary", default=None, help="the summary JSON (default <out>/sweep_summary.json)")
    p.add_argument("--dry-run", action="store_true", help="print each cell's command; run and write nothing")
    p.add_argument("--collect", action="store_true", help="run nothing: the summary and table of the finished cells")
    p.add_argument("--debug", action="store_true", help="tracebacks for usage errors")
    return p


def summary_paths(grid: Grid, summary: str | Path | None = None) -> tuple[Path, Path]:
    path = Path(summary) if summary else grid.out / "sweep_summary.json"
    return path, path.with_suffix(".md")


def _submitit_params(items: list[str]) -> dict[str, Any]:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise UsageError(f"--submitit-param {item}: write KEY=VALUE, e.g. slurm_partition=gpu.")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def run_sweep(grid: Grid, *, engine: str = "local", dry_run: bool = False, collect_only: bool = False,
              summary: str | Path | None = None, command: list[str] | None = None, **engine_kw: Any) -> dict:
    """Run ``grid`` with ``engine`` (keywords: see :mod:`torchrl_lamo.sweep.engines`); returns the summary."""
    if engine not in ENGINES:
        raise UsageError(f"--engine {engine}: choose one of {', '.join(sorted(ENGINES))}.")
    for key, flag in (("time_budget_s", "--time-budget"), ("time_limit_s", "--time-limit")):
        if engine != "local" and engine_kw.get(key) is not None:
            raise UsageError(f"{flag} is for --engine local; drop it (or use the engine's own time limits).")
    if engine != "ray" and any(engine_kw.get(k) is not None for k in ("address", "num_cpus", "num_gpus")):
        raise UsageError("--address/--num-cpus/--num-gpus are for --engine ray; drop them or add --engine ray.")
    if engine == "ray" and not (dry_run or collect_only):
        try:
            import ray.tune  # noqa: F401
        except ImportError:
            raise UsageError("--engine ray needs Ray Tune: pip install 'torchrl-lamo[ray]' (or 'ray[tune]').") \
                from None
    sweep_id = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
    t0 = time.perf_counter()
    cells = grid.cells()
    pending: list[Cell] = []
    status: dict[str, str] = {}
    states: dict[str, str] = {}
    for c in cells:
        state = states[c.key] = cell_state(grid.run_dir(c))
        if state == "diverged":
            # Its last finite checkpoint would train into the same divergence: failed, not retried.
            status[c.key] = "diverged"
            print(f"[sweep] {c.label()}: {divergence_note(read_results(grid.run_dir(c)))} in an earlier attempt; "
                  f"not run again (it would diverge again): change its flags, or move {grid.run_dir(c)} aside",
                  flush=True)
        elif state == "finished":
            status[c.key] = "skipped"
            note = stale_run_note(grid, c)
            if note:
                print(note, flush=True)
        elif read_record(grid, c) is not None:
            status[c.key] = "skipped"
        elif collect_only:
            status[c.key] = "not run (--collect)"
        else:
            status[c.key] = "dry-run" if dry_run else "pending"
            pending.append(c)
    summary_json, table_md = summary_paths(grid, summary)
    result: dict[str, Any] = {
        "sweep": grid.name, "sweep_id": sweep_id, "engine": engine, "grid_file": grid.source,
        "command": command, "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "seeds": list(grid.seeds), "grid": grid.to_dict(),
        "engine_options": {k: v for k, v in engine_kw.items() if v is not None}}
    if pending and not collect_only:
        from .preflight import preflight

        preflight(grid, pending, states)  # the scripts' own parsers, before any cell or file
    try:
        sweep_lock = None if dry_run else _lock_sweep(grid, sweep_id)
    except SweepRunning as busy:
        if not collect_only:
            raise
        # Reading finished cells is safe beside the running sweep; its summary is its own to write.
        sweep_lock, summary_json, table_md = None, None, None
        print(f"[sweep] {grid.out}: another sweep is running ({busy.holder}); collecting its finished cells, "
              f"its summary left as it is.", flush=True)
    if not dry_run:
        _sync_records(grid, cells)
    n = len(cells)
    n_skip = sum(s == "skipped" for s in status.values())
    print(f"[sweep] {grid.name}: {n} cells, {n_skip} finished already (skipped), engine {engine}; runs in {grid.out}",
          flush=True)
    try:
        return _run(grid, engine, engine_kw, cells, pending, status, result, sweep_id, t0, summary_json, table_md,
                    dry_run)
    finally:
        if sweep_lock is not None:
            os.close(sweep_lock)


def _run(grid, engine, engine_kw, cells, pending, status, result, sweep_id, t0, summary_json, table_md, dry_run):
    if dry_run:
        for c in cells:
            cmd = None if status[c.key] == "skipped" else shlex.join(cell_command(grid, c, cell_state(grid.run_dir(c))))
            print(f"[sweep] {c.label()}: " + (cmd or "finished (skipped)"), flush=True)
        result["cells"] = _cell_records(grid, cells, status, sweep_id, dry_run=True)
        return result

    lock = threading.RLock()
    done = [0]

    def write() -> None:
        with lock:
            result["cells"] = _cell_records(grid, cells, status, sweep_id)
            result["counts"] = {s: sum(v == s for v in status.values()) for s in sorted(set(status.values()))}
            # A diverged cell is listed among its group's excluded seeds, never averaged.
            result["table"] = table_rows({**r, "score": None} if r["status"] == "diverged" else r
                                         for r in result["cells"] if r["finished"] or r["status"] == "diverged")
            result["wall_s"] = time.perf_counter() - t0
            if summary_json is not None:
                atomic_write_json(summary_json, result)

    def on_event(cell: Cell, event: str, info: dict) -> None:
        with lock:
            if event == "start":
                status[cell.key] = "running"
                print(f"[sweep] {cell.label()}: attempt {info.get('attempt', '?')} started", flush=True)
                return
            if event == "attempt" and not info.get("ok"):
                what = "stopped by the sweep" if info.get("stopped_by_sweep") else "failed"
                print(f"[sweep] {cell.label()}: attempt {what} (exit {info.get('rc', '?')}): "
                      f"{info.get('detail', '')}", flush=True)
                return
            if event == "done":
                status[cell.key] = info["status"]
                _sync_records(grid, [cell])
                done[0] += 1
                recs = attempt_records(grid, cell, sweep_id)
                wall = sum(r.get("wall_s") or 0 for r in recs)
                res = collect(grid, [cell])[0]
                score = f", score {res['score']:.1f}" if res.get("score") is not None and score_is_finite(res) else ""
                print(f"[sweep] {done[0]}/{len(pending)} {cell.label()}: {info['status']} after {len(recs)} "
                      f"attempt(s), {wall:.0f} s{score}", flush=True)
                write()

    write()
    try:
        if pending:
            final = ENGINES[engine](grid, pending, sweep_id=sweep_id, on_event=on_event, **engine_kw)
            with lock:
                status.update(final)
    finally:
        with lock:
            for c in pending:  # a sweep stopped half-way: say what never ended
                if status[c.key] in ("pending", "running"):
                    if cell_state(grid.run_dir(c)) == "finished":  # ended as the stop came
                        status[c.key] = "finished"
                        _sync_records(grid, [c])
                    else:
                        status[c.key] = "not run (sweep stopped)" if status[c.key] == "pending" else "interrupted"
        write()
    rows = result["table"]
    if table_md is not None:
        atomic_write_bytes(table_md, (f"# Sweep {grid.name} ({engine})\n\n" + format_markdown(rows)).encode())
        print(f"[sweep] wrote {summary_json} and {table_md}")
    print(format_markdown(rows), end="")
    return result


class SweepRunning(UsageError):
    """Another sweep holds ``<out>/.sweep.lock``; ``holder`` says which (pid, host, grid, start)."""

    def __init__(self, message: str, holder: str):
        super().__init__(message)
        self.holder = holder


def _lock_sweep(grid: Grid, sweep_id: str) -> int:
    """Hold ``<out>/.sweep.lock`` (``flock``) for this sweep: a second sweep over the same run
    folders would retry the cells the first is running (their run locks fail) and write its
    summary over the first's, calling finished cells failed. Dropped when this process ends,
    however it ends (``kill -9`` included)."""
    import fcntl

    grid.out.mkdir(parents=True, exist_ok=True)
    path = grid.out / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        try:
            held = json.loads(path.read_text())
        except (OSError, ValueError):
            held = {}
        who = f"pid {held.get('pid', '?')}" + (f" on {held['host']}" if held.get("host") else "")
        what = f", {held['grid_file']}" if held.get("grid_file") else ""
        since = f", since {held['started_utc']}" if held.get("started_utc") else ""
        raise SweepRunning(f"{grid.out}: another sweep is running on these run folders ({who}{what}{since}); wait "
                           f"for it to end or stop it (kill {held.get('pid', 'PID')}), then run this again "
                           f"(--collect reads its finished cells meanwhile).", holder=f"{who}{what}{since}") from None
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "sweep_id": sweep_id,
                             "grid_file": grid.source,
                             "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}).encode())
    return fd


def _sync_records(grid: Grid, cells: list[Cell]) -> None:
    """Copy the results of every finished run folder among ``cells`` to the grid's records."""
    if grid.records is None:
        return
    from .cell import read_results

    for c in cells:
        res = read_results(grid.run_dir(c))
        if res is not None and res.get("finished") and sync_record(grid, c, res):
            print(f"[sweep] {c.label()}: recorded in {grid.records}", flush=True)


def _cell_records(grid: Grid, cells: list[Cell], status: dict[str, str], sweep_id: str,
                  dry_run: bool = False) -> list[dict]:
    out = []
    for c, res in zip(cells, collect(grid, cells)):
        run_dir = grid.run_dir(c)
        recs = [] if dry_run else attempt_records(grid, c, sweep_id)
        rec = {"key": c.key, **res, "status": status[c.key], "attempts": len(recs),
               "wall_s": sum(r.get("wall_s") or 0 for r in recs), "attempt_records": recs,
               "log": str(run_dir.parent / f"{run_dir.name}.log")}
        if dry_run and status[c.key] != "skipped":
            rec["command"] = shlex.join(cell_command(grid, c, cell_state(run_dir)))
        out.append(rec)
    return out


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    grid = load_grid(args.grid, out=args.out, retries=args.retries)
    for name in ("max_concurrent", "num_cpus", "num_gpus"):
        v = getattr(args, name)
        if v is not None and v < (0 if name == "num_gpus" else 1):
            raise UsageError(f"--{name.replace('_', '-')} {v}: must be >= {0 if name == 'num_gpus' else 1}.")
    kw: dict[str, Any] = dict(max_concurrent=args.max_concurrent, time_budget_s=args.time_budget,
                              time_limit_s=args.time_limit)
    if args.engine == "ray":
        kw.update(address=args.address, num_cpus=args.num_cpus, num_gpus=args.num_gpus)
    elif args.address or args.num_cpus is not None or args.num_gpus is not None:
        raise UsageError("--address/--num-cpus/--num-gpus are for --engine ray; drop them or add --engine ray.")
    if args.engine == "submitit":
        kw.update(cluster=args.submitit_cluster, submitit_params=_submitit_params(args.submitit_param))
    elif args.submitit_cluster or args.submitit_param:
        raise UsageError("--submitit-cluster/--submitit-param are for --engine submitit; drop them.")
    if args.engine == "local" and kw["max_concurrent"] is None:
        kw["max_concurrent"] = 1
    return run_sweep(grid, engine=args.engine, dry_run=args.dry_run, collect_only=args.collect,
                     summary=args.summary,
                     command=[sys.executable, "-m", "torchrl_lamo.sweep", *(argv if argv is not None else sys.argv[1:])],
                     **kw)


def _stop_on_signals() -> None:
    """SIGTERM (``kill``, a batch system's preemption) stops the sweep as Ctrl-C does: no new cell,
    the running ones checkpoint and stop, the summary says so, exit 143 (130 for Ctrl-C). Without
    this SIGTERM killed the sweep at once: its children still checkpointed (PR_SET_PDEATHSIG),
    but the summary kept them "running". A second signal stops the running cells at once."""
    from ..trainer.config import TrainingInterrupted

    received: list[int] = []
    soft: list[int] = []  # the first signal was handed to the engine

    def handler(signum, frame):
        received.append(signum)
        name = signal.Signals(signum).name
        if len(received) > 1:
            stop_live(signal.SIGKILL)
            if soft:  # raised inside Ray Tune's loop, which may turn it into a bare KeyboardInterrupt: say it now
                print(f"[sweep] {name} again: stopping Ray now (its runs on this machine still save a checkpoint "
                      "as they stop); run the same command again to resume them.", file=sys.stderr, flush=True)
                raise TrainingInterrupted("", 128 + signum)
            raise TrainingInterrupted(f"[sweep] {name} again: the running cells were killed; run the same command "
                                      "again to resume them from their last checkpoints.", 128 + signum)
        print(f"\n[sweep] {name}: starting no new cell; the running ones checkpoint and stop (send it again "
              "to stop at once).", file=sys.stderr, flush=True)
        if soft_stop(signum):  # Ray Tune: its trials stop as it stops them, and the sweep exits after
            soft.append(signum)
            return
        raise TrainingInterrupted(f"[sweep] stopped by {name}; run the same command again to resume the "
                                  "interrupted cells from their checkpoints.", 128 + signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def run_cli(argv: list[str] | None = None) -> None:
    """The command: usage errors as one line (exit 2); exit 1 when a cell failed; 130 / 143 after
    SIGINT / SIGTERM (the running cells checkpointed)."""
    from ..trainer.config import cli

    def _main(a):
        res = main(a)
        if any(c["status"] in FAILED for c in res.get("cells", [])):
            sys.exit(1)

    _stop_on_signals()
    cli(_main, argv)
