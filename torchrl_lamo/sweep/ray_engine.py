"""The ``ray`` engine: every cell a Ray Tune trial (``tune.with_resources`` with the method's
CPUs and GPUs, fractions allowed; ``FailureConfig(max_failures=retries)``), on a local Ray
instance or a running cluster (``address``). A signal to the sweep is the sweep's, not Tune's:
:func:`soft_stop` hands it to the run's stopper, and the stopped runs save before the sweep exits."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from .._utils.errors import UsageError
from .cell import CellFailed, Event, child_pythonpath, lock_holder, run_attempt, status_from_run
from .grid import Cell, Grid

__all__ = ["connect_ray", "ray_resources", "run_ray", "soft_stop", "soft_stopping"]

_SINKS: dict[str, Event] = {}  # sweep id -> its on_event, for the Ray Tune callback
_GRIDS: dict[str, Grid] = {}  # sweep id -> its grid, for the callback's status of a trial
_STOPS: dict[str, list[int]] = {}  # sweep id -> the signals that asked its Ray Tune run to stop
_SOFT_STOPS: list[Callable[[int], None]] = []  # engines that stop themselves at a signal (see soft_stop)


def soft_stopping() -> bool:
    """Whether the engine running now stops by itself at a signal (see :func:`soft_stop`)."""
    return bool(_SOFT_STOPS)


def soft_stop(signum: int) -> bool:
    """Hand a first SIGINT/SIGTERM to the engine running now, if it stops by itself (Ray Tune:
    the sweep's stopper ends the experiment and the trials stop as Tune stops them); False when
    the caller must stop the sweep by raising (the local and submitit engines)."""
    if not _SOFT_STOPS:
        return False
    _SOFT_STOPS[-1](signum)
    return True


def _ray_trial(config: dict, grid: Grid, sweep_id: str) -> None:
    """One Tune trial: one attempt at its cell. Raising makes Tune retry it (FailureConfig)."""
    from ray import tune

    rec = run_attempt(grid, Cell(**config["cell"]), sweep_id=sweep_id, engine="ray")
    if not rec["ok"] and rec.get("final"):  # no retry can change it: the sweep reads its status from the run folder
        tune.report({"finished": False, "attempt": rec["attempt"], "attempt_wall_s": rec["wall_s"]})
        return
    if not rec["ok"]:
        raise CellFailed(f"{Cell(**config['cell']).label()}: attempt {rec['attempt']} exited {rec['rc']}: "
                         f"{rec.get('detail', '')}")
    tune.report({"finished": True, "attempt": rec["attempt"], "attempt_wall_s": rec["wall_s"]})


def connect_ray(address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None) -> bool:
    """``ray.init`` as the sweep wants it; True when this call started Ray (the caller stops it).
    An instance this process already runs is used as it is."""
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    kw: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level="warning",
                              runtime_env={"env_vars": {"PYTHONPATH": child_pythonpath()}})
    # ray.init sets a SIGTERM handler that exits at once (sys.exit(15)): keep the sweep's, which
    # stops the cells and lets them save (cli.py).
    sigterm = signal.getsignal(signal.SIGTERM)
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus, num_gpus=num_gpus, **kw)
    finally:
        if threading.current_thread() is threading.main_thread() and sigterm is not None:
            signal.signal(signal.SIGTERM, sigterm)
    return True


def ray_resources(grid: Grid, cell: Cell) -> dict[str, float]:
    r = grid.method(cell.method).resources
    return {"CPU": r.cpus, "GPU": r.gpus}


def run_ray(grid: Grid, cells: Sequence[Cell], *, sweep_id: str, on_event: Event, address: str | None = None,
            num_cpus: int | None = None, num_gpus: int | None = None, max_concurrent: int | None = None,
            **_: Any) -> dict[str, str]:
    """Cells as Ray Tune trials. Attaches to ``address`` (a running head: ``auto`` or ``host:6379``,
    also read from ``RAY_ADDRESS``), else starts a local instance with ``num_cpus`` / ``num_gpus``
    (and stops it at the end); an instance this process already started is used as it is."""
    try:
        import ray
        import ray.tune  # noqa: F401
    except ImportError:
        raise UsageError("--engine ray needs Ray Tune: pip install 'torchrl-lamo[ray]' (or 'ray[tune]').") from None
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # with verbose=0: no tables; the sweep prints per cell
    os.environ.setdefault("RAY_CHDIR_TO_TRIAL_DIR", "0")
    # Ctrl-C is the sweep's, not Tune's: Tune's handler ends the run as if it had finished, and
    # the sweep could only guess afterwards which trials it cut (a race that once called a
    # stopped cell failed). The sweep's handler sets _STOPS, the stopper below ends the run.
    os.environ.setdefault("TUNE_DISABLE_SIGINT_HANDLER", "1")
    # A Ray worker that exits SIGKILLs its children, so a run stopped with its trial lost the
    # steps since its last checkpoint. Off, the run gets SIGTERM when its trial's worker goes
    # (PR_SET_PDEATHSIG, cell.py), saves a checkpoint and exits. For the instance started here;
    # a running cluster keeps its own setting (set it when starting the head: docs/sweeps.md).
    os.environ.setdefault("RAY_kill_child_processes_on_worker_exit", "0")
    started = connect_ray(address=address, num_cpus=num_cpus, num_gpus=num_gpus)
    _STOPS[sweep_id] = stops = []
    _SOFT_STOPS.append(stops.append)
    try:
        out = _tune(grid, cells, sweep_id=sweep_id, on_event=on_event, max_concurrent=max_concurrent)
    finally:  # a second signal raises out of Tune's loop: stop Ray now, wait for nothing
        _SOFT_STOPS.remove(stops.append)
        _STOPS.pop(sweep_id, None)
        if started:
            ray.shutdown()
    if stops:
        # The cells the stop cut are the sweep's to call interrupted (cli.py): their trials end
        # as terminated, and an attempt cut by a signal is not a failure.
        from ..trainer.config import TrainingInterrupted

        _wait_for_runs_to_stop(grid, cells)
        raise TrainingInterrupted(f"[sweep] stopped by {signal.Signals(stops[0]).name}; run the same command again "
                                  "to resume the interrupted cells from their checkpoints.", 128 + stops[0])
    return out


def _wait_for_runs_to_stop(grid: Grid, cells: Sequence[Cell], timeout_s: float = 600.0) -> None:
    """After a stop: wait until the stopped runs have saved their checkpoints and let go of
    their folders (their ``.lock``), so a sweep started next resumes them instead of finding
    them in use. Runs on other machines are seen through a shared file system, if any."""
    deadline = time.monotonic() + timeout_s
    said = False
    while time.monotonic() < deadline:
        held = [c for c in cells if lock_holder(grid.run_dir(c)) is not None]
        if not held:
            return
        if not said:
            print(f"[sweep] waiting for {len(held)} stopped run(s) to save their checkpoints ...", file=sys.stderr,
                  flush=True)
            said = True
        time.sleep(0.5)
    print(f"[sweep] {len(held)} stopped run(s) still hold their folders after {timeout_s:.0f} s "
          f"(e.g. {grid.run_dir(held[0])}); a sweep started now calls them in use.", file=sys.stderr, flush=True)


def _tune(grid: Grid, cells: Sequence[Cell], *, sweep_id: str, on_event: Event, max_concurrent: int | None):
    import ray
    from ray import tune

    have = ray.cluster_resources()
    for c in cells:
        for res, n in ray_resources(grid, c).items():
            if n > have.get(res, 0):
                raise UsageError(f"{c.label()} asks for {n:g} {res} but the Ray cluster has {have.get(res, 0):g}; "
                                 f"lower methods.{c.method}.resources or add nodes (--num-cpus/--num-gpus locally).")
    # Tune pickles its callbacks with the experiment state: the callback holds only the sweep id,
    # the driver-side sink stays in this process.
    _SINKS[sweep_id] = on_event
    _GRIDS[sweep_id] = grid

    class Progress(tune.Callback):
        def __init__(self, sweep_id: str):
            self.sweep_id = sweep_id

        def _emit(self, trial, event: str, info: dict) -> None:
            sink = _sink(self.sweep_id)
            if sink is not None:
                sink(Cell(**trial.config["cell"]), event, info)

        def on_trial_start(self, iteration, trials, trial, **info):
            self._emit(trial, "start", {"attempt": trial.num_failures + 1})

        def on_trial_recover(self, iteration, trials, trial, **info):
            self._emit(trial, "attempt", {"ok": False, "rc": "see log", "detail": "trial failed; Tune retries it"})

        def on_trial_complete(self, iteration, trials, trial, **info):
            grid, cell = _GRIDS.get(self.sweep_id), Cell(**trial.config["cell"])
            status = "finished" if grid is None else status_from_run(grid, cell, self.sweep_id, errored=False)
            self._emit(trial, "done", {"status": status})

        def on_trial_error(self, iteration, trials, trial, **info):
            self._emit(trial, "done", {"status": "failed"})

    class StopOnSignal(tune.Stopper):
        """Ends the Tune run once the sweep was signalled (cli.py hands it the signal)."""

        def __init__(self, sweep_id: str):
            self.sweep_id = sweep_id

        def __call__(self, trial_id, result) -> bool:
            return False

        def stop_all(self) -> bool:
            return bool(_STOPS.get(self.sweep_id))

    trainable = tune.with_resources(
        tune.with_parameters(_ray_trial, grid=grid, sweep_id=sweep_id),
        resources=lambda config: tune.PlacementGroupFactory([ray_resources(grid, Cell(**config["cell"]))]))
    tuner = tune.Tuner(
        trainable,
        param_space={"cell": tune.grid_search([dict(method=c.method, task=c.task, ratio=c.ratio, seed=c.seed)
                                               for c in cells])},
        tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent, reuse_actors=True,
                                    trial_name_creator=lambda t: Cell(**t.config["cell"]).key.replace("/", "-"),
                                    trial_dirname_creator=lambda t: Cell(**t.config["cell"]).key.replace("/", "-")),
        run_config=tune.RunConfig(name=f"sweep-{sweep_id}", storage_path=str(grid.out / "_ray"), verbose=0,
                                  failure_config=tune.FailureConfig(max_failures=grid.retries),
                                  stop=StopOnSignal(sweep_id), callbacks=[Progress(sweep_id)]))
    try:
        results = tuner.fit()
        if _STOPS.get(sweep_id):
            return {}  # run_ray says the sweep was stopped
        out = {}
        for r in results:
            cell = Cell(**r.config["cell"])
            out[cell.key] = status_from_run(grid, cell, sweep_id, errored=r.error is not None)
        return out
    finally:
        _SINKS.pop(sweep_id, None)
        _GRIDS.pop(sweep_id, None)


def _sink(sweep_id: str) -> Event | None:
    """A module function, so a pickled callback refers to it instead of copying the sinks."""
    return _SINKS.get(sweep_id)
