"""Engines: who runs the cells, and where. Each one runs a cell through
:func:`~torchrl_lamo.sweep.cell.run_attempt` and retries a failed one (``--resume`` when it
left a checkpoint); none of them schedules anything itself beyond what its library does.

* ``local``: this machine, a ``concurrent.futures`` pool of ``max_concurrent`` cells.
* ``ray``: every cell is a Ray Tune trial (``tune.with_resources`` with the method's CPUs and
  GPUs, fractions allowed; ``FailureConfig(max_failures=retries)``), on a local Ray instance
  or a running cluster (``address``): :mod:`.ray_engine`.
* ``submitit``: every cell is a submitit job (SLURM, or its local executor); failed jobs are
  submitted again, up to ``retries`` times.

Each engine calls ``on_event(cell, event, info)`` as cells start and end, in the process that
started the sweep, and returns ``{cell.key: status}``: ``finished``, ``failed``, ``diverged``
(failed, never retried: it would diverge again), ``interrupted`` or ``not run (...)``.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from .._utils.errors import UsageError
from .budget import expected_wall_s
from .cell import Event, cell_state, child_pythonpath, final_status, run_attempt, stop_live
from .grid import Cell, Grid
from .ray_engine import connect_ray, ray_resources, run_ray, soft_stop, soft_stopping

__all__ = ["ENGINES", "connect_ray", "ray_resources", "run_local", "run_ray", "run_submitit", "soft_stop",
           "soft_stopping"]


# ---------------------------------------------------------------------- local
def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))  # what this process may use (containers, taskset)
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cpu_use_note(grid: Grid, cells: Sequence[Cell], max_concurrent: int, cores: int) -> str | None:
    """One line when the local engine would leave cores idle or oversubscribe them, else None.

    Each cell's threads are its method's ``resources.cpus`` (``OMP_NUM_THREADS``, cell.py), 1
    by default: one cell at a time on a 2-core machine uses half of it, and 4 cells of 1 CPU on
    2 cores slow each other more than they gain (torch threads spin)."""
    if not cells:
        return None
    per_cell = [max(1, int(grid.method(c.method).resources.cpus)) for c in cells]
    at_once = min(max(1, max_concurrent), len(cells))
    # the busiest and the idlest moments of the run: the at_once widest / narrowest cells together
    widest, narrowest = sum(sorted(per_cell)[-at_once:]), sum(sorted(per_cell)[:at_once])
    if widest > cores:
        return (f"[sweep] note: {at_once} cell(s) at once x their methods' CPUs use up to {widest} threads on "
                f"{cores} cores, so cells slow each other; lower --max-concurrent or methods.NAME.resources.cpus.")
    if narrowest < cores and len(cells) > at_once:
        return (f"[sweep] note: {at_once} cell(s) at once x their methods' CPUs use {narrowest} of this machine's "
                f"{cores} cores; raise --max-concurrent (e.g. --max-concurrent {cores}) or give the methods more "
                f"threads (methods.NAME.resources: {{cpus: N}}).")
    return None


def run_local(grid: Grid, cells: Sequence[Cell], *, sweep_id: str, on_event: Event, max_concurrent: int = 1,
              time_budget_s: float | None = None, time_limit_s: float | None = None, **_: Any) -> dict[str, str]:
    """Cells on this machine, ``max_concurrent`` at a time; no new cell after ``time_budget_s``,
    nor a new one that its method's finished cells say would run past it (:mod:`.budget`). At
    ``time_limit_s`` the running cells are stopped as on Ctrl-C (each checkpoints; ``interrupted``)
    and no cell starts after it: a session or batch job that ends keeps every step run so far."""
    note = cpu_use_note(grid, cells, max_concurrent, _cores())
    if note:
        print(note, file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    lock = threading.Lock()
    stopping = threading.Event()  # the sweep was interrupted: no new cell, no retry
    limit_hit = threading.Event()  # ... by its --time-limit

    def attempts(cell: Cell) -> str:
        if stopping.is_set():
            return "not run (time limit)" if limit_hit.is_set() else "not run (sweep stopped)"
        if time_budget_s is not None:
            left = time_budget_s - (time.perf_counter() - t0)
            if left <= 0:
                return "not run (time budget)"
            # A cell that would run past the budget is left for the next sweep, and the worker
            # takes the next cell (maybe a shorter method's): cut at a session's end, it would
            # keep its checkpoint only in a run folder that a fresh machine does not have.
            # (A cell with a checkpoint resumes, shorter than a whole one: it starts while time is left.)
            resumes = cell_state(grid.run_dir(cell)) == "checkpoint"
            expected = None if resumes else expected_wall_s(grid, cell)
            if expected is not None and expected > left:
                return f"not run (time budget: ~{expected:.0f} s expected, {left:.0f} s left)"
        for attempt in range(grid.retries + 1):
            with lock:
                on_event(cell, "start", {"attempt": attempt + 1})
            rec = run_attempt(grid, cell, sweep_id=sweep_id, engine="local", stopping=stopping)
            with lock:
                on_event(cell, "attempt", rec)
            if rec["ok"]:
                return "finished"
            if final_status(rec):
                return final_status(rec)  # type: ignore[return-value]
            if stopping.is_set():  # stopped by the sweep's interrupt or time limit (it checkpointed): no retry
                return "stopped (time limit)" if limit_hit.is_set() and rec.get("stopped_by_sweep") else "interrupted"
        return "failed"

    def one(cell: Cell) -> str:
        status = attempts(cell)
        with lock:
            on_event(cell, "done", {"status": status})
        return status

    def at_limit() -> None:
        with lock:
            print(f"[sweep] --time-limit {time_limit_s:g} s reached: starting no new cell; the running ones "
                  "checkpoint and stop.", file=sys.stderr, flush=True)
        limit_hit.set()
        stopping.set()
        stop_live()

    timer = threading.Timer(time_limit_s, at_limit) if time_limit_s is not None else None
    pool = ThreadPoolExecutor(max_workers=max(1, max_concurrent), thread_name_prefix="sweep-cell")
    try:
        if timer is not None:
            timer.daemon = True
            timer.start()
        futures = {c.key: pool.submit(one, c) for c in cells}
        status = {key: f.result() for key, f in futures.items()}
        if limit_hit.is_set():
            stopped = sum(s == "stopped (time limit)" for s in status.values())
            print(f"[sweep] stopped at --time-limit {time_limit_s:g} s: {stopped} cell(s) checkpointed; run the "
                  "same command again to resume them.", file=sys.stderr, flush=True)
        return status
    except BaseException:
        stopping.set()
        pool.shutdown(wait=False, cancel_futures=True)
        stop_live()  # the running attempts checkpoint and exit; a re-run resumes them
        raise
    finally:
        if timer is not None:
            timer.cancel()
        pool.shutdown(wait=True)


# ---------------------------------------------------------------------- submitit
def _submitit_job(grid: Grid, cell: Cell, sweep_id: str) -> dict:
    return run_attempt(grid, cell, sweep_id=sweep_id, engine="submitit")


def run_submitit(grid: Grid, cells: Sequence[Cell], *, sweep_id: str, on_event: Event,
                 cluster: str | None = None, submitit_params: dict | None = None, max_concurrent: int | None = None,
                 **_: Any) -> dict[str, str]:
    """Cells as submitit jobs: SLURM when ``cluster`` is None and sbatch is found, ``local`` for its
    local executor (subprocesses on this machine). The cells go as one job array per method; a
    job that failed is submitted again as soon as it ends, up to ``retries`` times."""
    try:
        import submitit
        from submitit.helpers import as_completed
    except ImportError:
        raise UsageError("--engine submitit needs submitit: pip install 'torchrl-lamo[submitit]'.") from None
    ex = submitit.AutoExecutor(folder=grid.out / "_submitit" / sweep_id, cluster=cluster)
    tries = {c.key: 0 for c in cells}

    def submit(batch: list[Cell]) -> list[tuple[Cell, Any]]:
        out = []
        for name in dict.fromkeys(c.method for c in batch):
            r = grid.method(name).resources
            params: dict[str, Any] = dict(name=f"sweep-{name}", nodes=1, tasks_per_node=1,
                                          cpus_per_task=max(1, math.ceil(r.cpus)), gpus_per_node=math.ceil(r.gpus),
                                          timeout_min=math.ceil(grid.timeout_s / 60) + 5 if grid.timeout_s else 24 * 60)
            params[f"{ex.cluster}_setup"] = [f"export PYTHONPATH={child_pythonpath()}"]
            if max_concurrent and ex.cluster == "slurm":
                params["slurm_array_parallelism"] = max_concurrent
            params.update(submitit_params or {})
            try:
                ex.update_parameters(**params)
            except (ValueError, TypeError, AssertionError) as err:
                raise UsageError(f"--submitit-param: {str(err).splitlines()[0]}") from None
            mine = [c for c in batch if c.method == name]
            for c in mine:
                tries[c.key] += 1
                on_event(c, "start", {"attempt": tries[c.key]})
            with ex.batch():
                jobs = [ex.submit(_submitit_job, grid, c, sweep_id) for c in mine]
            out += list(zip(mine, jobs))
        return out

    status = {}
    live = submit(list(cells))
    while live:
        job = next(as_completed([j for _, j in live], poll_frequency=1))
        cell = next(c for c, j in live if j is job)
        live = [(c, j) for c, j in live if j is not job]
        try:
            rec = job.result()
        except Exception as err:  # noqa: BLE001 - the job died (node failure, time limit): retry it
            rec = {"ok": False, "rc": None, "detail": f"submitit job {job.job_id}: {str(err).strip().splitlines()[-1]}"}
        on_event(cell, "attempt", rec)
        if rec["ok"] or final_status(rec) or tries[cell.key] > grid.retries:
            status[cell.key] = "finished" if rec["ok"] else (final_status(rec) or "failed")
            on_event(cell, "done", {"status": status[cell.key]})
        else:
            live += submit([cell])
    return status


ENGINES: dict[str, Callable[..., dict[str, str]]] = {"local": run_local, "ray": run_ray, "submitit": run_submitit}
