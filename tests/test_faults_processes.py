"""Fault cases of processes and sweeps (issue 24, item 6), through the real command lines:

* ``kill -9`` of ``torchrun`` (2 gloo ranks, smoke preset): its workers, which torchrun starts
  in sessions of their own, die with it and release the run folder's lock;
* SIGTERM to every process of a torchrun run at once (a batch scheduler): each worker gets it
  twice (directly and forwarded), still saves, only rank 0 says so, and the sweep's launcher
  exits 143;
* the sweep's SIGKILL (a second signal) reaches a cell's processes in sessions of their own;
* two sweeps on one grid, a grid whose ``preset:`` / ``args:`` its script refuses, a diverged
  cell (never retried, never averaged), a grid that is not YAML, and Ctrl-C of a Ray sweep.

Cells of the sweep tests are tiny scripts in ``tmp_path`` (nothing trains) except the
pre-flight ones, which ask the real ``examples/offline_lamo.py`` parser.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from test_distributed import TORCHRUN, _env, needs_torchrun  # noqa: E402
from test_sweep_interrupt import _alive  # noqa: E402

pytestmark = pytest.mark.slow

LONG = ["--preset", "smoke", "--threads", "1", "--no-progress", "--steps", "100000", "--eval-every", "50000",
        "--checkpoint-every", "20"]


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _wait_for(cond, proc: subprocess.Popen, what: str, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, f"ended before {what}: rc {proc.returncode}"
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.05)


def _lock_is_free(run_dir: Path) -> bool:
    import fcntl

    fd = os.open(run_dir / ".lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _start_torchrun(out: Path, log: Path, launcher: list[str]) -> tuple[subprocess.Popen, list[int]]:
    with open(log, "w") as f:
        proc = subprocess.Popen([*launcher, "--standalone", "--nproc_per_node=2", str(ROOT / "examples" / "offline_lamo.py"),
                                 *LONG, "--out", str(out)], env=_env(), stdout=f, stderr=subprocess.STDOUT,
                                cwd=ROOT)
    _wait_for(lambda: (out / "checkpoint_state.pt").exists() and (out / "results.json").exists(), proc,
              "first checkpoint")
    workers = _children(proc.pid)
    assert len(workers) == 2, workers
    return proc, workers


def _reap(pids: list[int]) -> None:
    for pid in pids:  # only the workers this test started
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@needs_torchrun
def test_sigkill_of_torchrun_takes_its_workers_with_it(data_root, tmp_path):
    out = tmp_path / "run"
    proc, workers = _start_torchrun(out, tmp_path / "log", [TORCHRUN])
    try:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        deadline = time.monotonic() + 40
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers), "a worker outlived its torchrun"
        assert _lock_is_free(out)  # a retry of the run can take it
        res = json.loads((out / "results.json").read_text())
        assert not res["finished"] and res["train"]["steps"] >= 20
    finally:
        _reap(workers)


@needs_torchrun
def test_a_signal_to_every_process_still_saves_and_rank_0_alone_says_so(data_root, tmp_path):
    out, log = tmp_path / "run", tmp_path / "log"
    launcher = [sys.executable, "-m", "torchrl_lamo.sweep._torchrun"]  # what a sweep runs for nproc > 1
    proc, workers = _start_torchrun(out, log, launcher)
    try:
        for pid in [proc.pid, *workers]:  # what a batch scheduler does: every process at once
            os.kill(pid, signal.SIGTERM)
        rc = proc.wait(120)
        text = log.read_text()
        assert rc == 143, text[-3000:]
        assert "stopped at once" not in text, text[-3000:]  # the forwarded copy is the same request
        assert text.count("checkpoint saved. Continue with --resume") == 1, text[-3000:]  # rank 0 only
        assert text.count("finishing this step") <= 1, text[-3000:]
        assert "Traceback" not in text, text[-3000:]
        res = json.loads((out / "results.json").read_text())
        saved = __import__("torch").load(out / "checkpoint_state.pt", weights_only=False)
        assert saved["step"] == res["train"]["steps"] and not res["finished"]
        assert f"stopped at step {saved['step']}/" in text  # the checkpoint is of the step it stopped at
    finally:
        _reap(workers)


# ---------------------------------------------------------------------- sweeps with tiny cells
SCRIPT = '''\
"""A tiny trainer: --steps 10 finishes at once; 11 diverges (exit 3); 12 records a NaN score as finished;
13 spawns a helper in a session of its own (as torchrun does), then waits; 20 holds its folder's lock
and saves for 2 s at SIGTERM; else waits for SIGTERM."""
import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from torchrl_lamo.trainer.config import BaseConfig, cli, parse_config


@dataclass
class Config(BaseConfig):
    pass


def main(argv=None):
    cfg = parse_config(Config, {"cpu": {}}, argv, default_preset="cpu")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "attempts").open("a").write("x")
    if cfg.steps == 10:
        (out / "results.json").write_text(json.dumps({"finished": True, "score": 50.0 + cfg.seed, "config": {}}))
        return
    if cfg.steps == 11:
        (out / "results.json").write_text(json.dumps({"finished": False, "status": "diverged",
                                                      "divergence": {"step": 7, "what": "loss is nan"}}))
        sys.exit(3)
    if cfg.steps == 12:
        (out / "results.json").write_text('{"finished": true, "score": NaN, "config": {}}')
        return
    if cfg.steps == 20:  # as a real run: holds its folder's lock; SIGTERM saves (slowly), then exits 143
        import fcntl, os
        lock = open(out / ".lock", "w")
        fcntl.flock(lock, fcntl.LOCK_EX)
        lock.write(str(os.getpid()))
        lock.flush()

        def save_and_stop(signum, frame):
            (out / "got_sigterm").write_text("1")
            time.sleep(2.0)
            (out / "checkpointed").write_text("1")
            sys.exit(143)

        signal.signal(signal.SIGTERM, save_and_stop)
    if cfg.steps == 13:
        helper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"], start_new_session=True)
        (out / "helper").write_text(str(helper.pid))
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a run that never stops by itself
    (out / "started").write_text("1")
    time.sleep(300)


cli(main)
'''


def _tiny_grid(tmp_path: Path, steps: list[int], **extra) -> Path:
    """One cell (seed 0) per method ``s<steps>``: the tiny script with ``--steps steps``."""
    (tmp_path / "tiny.py").write_text(SCRIPT)
    methods = {f"s{n}": {"script": "tiny.py", "args": ["--steps", str(n)]} for n in steps}
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump({
        "name": "tiny", "root": str(tmp_path), "out": str(tmp_path / "runs"), "preset": "cpu", "tasks": ["hopper"],
        "ratios": [1], "seeds": [0], "methods": methods, "retries": 2, **extra}))
    return path


def _sweep(grid: Path, *args, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "torchrl_lamo.sweep", str(grid), *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_two_sweeps_on_one_grid_the_second_exits_2_naming_the_first(tmp_path):
    grid = _tiny_grid(tmp_path, [19])
    first = _sweep(grid)
    try:
        _wait_for(lambda: (tmp_path / "runs" / "s19" / "hopper-r1-s0" / "started").exists(), first, "the first cell")
        second = _sweep(grid)
        try:
            out, err = second.communicate(timeout=120)
        except subprocess.TimeoutExpired:  # today's behaviour: it runs (and retries) the cell the first holds
            second.send_signal(signal.SIGTERM)
            second.communicate(timeout=60)
            raise
        assert second.returncode == 2, (out, err)
        line = err.strip().splitlines()[-1]
        assert line.startswith("error: ") and f"another sweep is running on these run folders (pid {first.pid}" in line
        assert "Traceback" not in err
        # the second one started nothing and wrote no summary over the first's
        assert (tmp_path / "runs" / "s19" / "hopper-r1-s0" / "attempts").read_text() == "x"
        summary = json.loads((tmp_path / "runs" / "sweep_summary.json").read_text())
        assert [c["status"] for c in summary["cells"]] in (["pending"], ["running"])  # the first's
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)


@pytest.mark.parametrize("change, bad", [({"preset": "smok"}, "--preset smok"), ({"args": ["--stepz", "5"]}, "--stepz")],
                         ids=["preset", "args"])
def test_a_grid_its_script_refuses_stops_before_any_cell(tmp_path, change, bad):
    grid = tmp_path / "grid.yaml"
    grid.write_text(yaml.safe_dump({"root": str(ROOT), "out": str(tmp_path / "runs"), "preset": "smoke",
                                    "method_table": str(ROOT / "benchmarks" / "grids" / "methods.yaml"),
                                    "tasks": ["hopper"], "ratios": [1], "seeds": [0, 1], "methods": ["lamo", "bc"],
                                    "args": ["--generate-transitions", "0"], **change}))
    proc = _sweep(grid)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {grid}: lamo hopper r=1 s=0: ")
    assert "examples/offline_lamo.py: " in lines[0]  # the script, as the grid's method table resolves it
    assert bad in lines[0] and "No cell was started" in lines[0]
    assert not (tmp_path / "runs").exists()  # nothing written


def test_a_diverged_cell_is_failed_never_retried_never_averaged(tmp_path):
    grid = _tiny_grid(tmp_path, [10, 11, 12])
    proc = _sweep(grid)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, (out, err)
    runs = tmp_path / "runs"
    summary = json.loads((runs / "sweep_summary.json").read_text())
    status = {c["key"]: c["status"] for c in summary["cells"]}
    assert status == {"s10/hopper-r1-s0": "finished", "s11/hopper-r1-s0": "diverged", "s12/hopper-r1-s0": "diverged"}
    assert (runs / "s11" / "hopper-r1-s0" / "attempts").read_text() == "x"  # retries: 2, yet one attempt
    assert (runs / "s12" / "hopper-r1-s0" / "attempts").read_text() == "x"
    assert "diverged at step 7 (loss is nan)" in out
    assert "nan" not in (runs / "sweep_summary.md").read_text().lower()
    # a later sweep does not run them again either, and says why
    again = _sweep(grid)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 1, (out, err)
    assert "not run again (it would diverge again)" in out
    assert (runs / "s11" / "hopper-r1-s0" / "attempts").read_text() == "x"


def test_the_sweeps_second_signal_kills_a_cells_own_sessions(tmp_path):
    grid = _tiny_grid(tmp_path, [13])
    sweep = _sweep(grid)
    run = tmp_path / "runs" / "s13" / "hopper-r1-s0"
    _wait_for(lambda: (run / "started").exists() and (run / "helper").exists(), sweep, "the cell")
    helper = int((run / "helper").read_text())
    try:
        sweep.send_signal(signal.SIGTERM)  # the cell ignores it (a checkpoint that never ends)
        time.sleep(1.0)
        sweep.send_signal(signal.SIGTERM)  # kill at once: the cell and all below it
        sweep.communicate(timeout=60)
        deadline = time.monotonic() + 10
        while _alive(helper) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(helper), "a process of the cell in a session of its own outlived the sweep's SIGKILL"
    finally:
        _reap([helper])


def test_a_grid_that_is_not_yaml_is_one_line(tmp_path):
    grid = tmp_path / "grid.yaml"
    grid.write_text("tasks: [hopper\nseeds: {0\n")
    proc = _sweep(grid)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and err.strip().splitlines()[-1].startswith(f"error: {grid}: not valid YAML")
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_a_ray_sweep_checkpoints_the_runs_and_exits_128_plus_it(tmp_path, sig):
    """The signal is the sweep's, not Tune's: it ends the Tune run, the stopped run gets SIGTERM
    (not the SIGKILL a Ray worker gives its children by default), saves, and the sweep waits for it
    to let go of its folder. The cell is interrupted whatever the timing of its attempt's end (Tune
    used to take Ctrl-C, and a loaded machine once made the sweep call the cell failed, exit 1)."""
    pytest.importorskip("ray.tune")
    grid = _tiny_grid(tmp_path, [20])
    sweep = _sweep(grid, "--engine", "ray", "--num-cpus", "2")
    run = tmp_path / "runs" / "s20" / "hopper-r1-s0"
    _wait_for(lambda: (run / "started").exists(), sweep, "the Ray trial", timeout=300)
    sweep.send_signal(sig)
    out, err = sweep.communicate(timeout=240)
    assert sweep.returncode == 128 + sig, (out[-2000:], err[-3000:])
    assert (run / "got_sigterm").exists() and (run / "checkpointed").exists(), err[-3000:]
    from torchrl_lamo.sweep.cell import lock_holder

    assert lock_holder(run) is None  # the sweep exited after the run let go of its folder
    summary = json.loads((tmp_path / "runs" / "sweep_summary.json").read_text())
    assert [c["status"] for c in summary["cells"]] == ["interrupted"]
    assert f"[sweep] stopped by {sig.name}" in err.strip().splitlines()[-1]
    assert "Traceback" not in err
