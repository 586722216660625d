"""A real SIGTERM / SIGINT to a running ``python -m torchrl_lamo.sweep`` (the local engine, two
cells at once, a third waiting): it starts no new cell and no retry, its running cells get
SIGTERM (they checkpoint and stop), the summary calls them ``interrupted`` and the waiting one
``not run (sweep stopped)``, and it exits 143 / 130. A second signal kills the running cells at
once, for a cell that takes long to checkpoint.

The grid points at a tiny script in ``tmp_path`` that marks its start, then waits; on SIGTERM it
marks the stop (where a trainer saves its checkpoint) and exits 143, or, with ``--steps 1``,
takes 60 s to do so (a slow checkpoint). Nothing trains.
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

SCRIPT = '''\
"""A tiny trainer that runs until SIGTERM."""
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from torchrl_lamo.trainer.config import BaseConfig, parse_config


@dataclass
class Config(BaseConfig):
    pass


cfg = parse_config(Config, {"cpu": {}}, sys.argv[1:], default_preset="cpu")
out = Path(cfg.out)
out.mkdir(parents=True, exist_ok=True)


def on_term(signum, frame):
    (out / "stopped").write_text(signal.Signals(signum).name)
    if cfg.steps == 1:  # a checkpoint that takes long
        time.sleep(60)
    sys.exit(143)


signal.signal(signal.SIGTERM, on_term)
(out / "started").write_text(str(__import__("os").getpid()))
time.sleep(120)
'''


def _grid(tmp_path: Path, steps: int) -> Path:
    (tmp_path / "tiny.py").write_text(SCRIPT)
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump({
        "name": "interrupt", "root": str(tmp_path), "out": str(tmp_path / "runs"), "preset": "cpu",
        "tasks": ["hopper"], "ratios": [1], "seeds": [0, 1, 2],
        "methods": {"tiny": {"script": "tiny.py", "args": ["--steps", str(steps)]}},
        "session_args": ["--no-progress"], "retries": 1}))
    return path


def _start(grid: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "torchrl_lamo.sweep", str(grid), "--max-concurrent", "2", *extra],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_started(runs: Path, sweep: subprocess.Popen, n: int = 2) -> list[int]:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        marks = sorted(runs.glob("tiny/*/started"))
        if len(marks) == n and all(m.read_text() for m in marks):
            return [int(m.read_text()) for m in marks]
        assert sweep.poll() is None, sweep.communicate()
        time.sleep(0.05)
    raise AssertionError("the cells did not start")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "sigint"])
def test_a_signalled_sweep_stops_its_cells_and_says_so(tmp_path, sig):
    runs = tmp_path / "runs"
    sweep = _start(_grid(tmp_path, steps=100))
    pids = _wait_started(runs, sweep)
    sweep.send_signal(sig)
    out, err = sweep.communicate(timeout=60)
    assert sweep.returncode == 128 + sig, (out, err)
    assert f"[sweep] {signal.Signals(sig).name}: starting no new cell" in err
    assert err.strip().splitlines()[-1].startswith(f"[sweep] stopped by {signal.Signals(sig).name}")
    assert "Traceback" not in err

    summary = json.loads((runs / "sweep_summary.json").read_text())
    status = {c["key"]: c["status"] for c in summary["cells"]}
    assert status == {"tiny/hopper-r1-s0": "interrupted", "tiny/hopper-r1-s1": "interrupted",
                      "tiny/hopper-r1-s2": "not run (sweep stopped)"}
    for seed in (0, 1):
        run = runs / "tiny" / f"hopper-r1-s{seed}"
        assert (run / "stopped").read_text() == "SIGTERM"  # each cell was asked to checkpoint
        lines = (runs / "tiny" / f"hopper-r1-s{seed}.attempts.jsonl").read_text().splitlines()
        attempt = json.loads(lines[-1])
        assert len(lines) == 1 and attempt["rc"] == 143  # and was not retried
        assert attempt["stopped_by_sweep"] is True, attempt  # its own stop, not the cell's failure
        assert f"[sweep] tiny hopper r=1 s={seed}: attempt stopped by the sweep (exit 143)" in out, out
    assert "attempt failed" not in out, out
    assert not (runs / "tiny" / "hopper-r1-s2").exists()  # the waiting cell never started
    assert not any(_alive(p) for p in pids)


def test_a_second_signal_kills_a_slow_checkpoint(tmp_path):
    runs = tmp_path / "runs"
    sweep = _start(_grid(tmp_path, steps=1))  # each cell takes 60 s to checkpoint after SIGTERM
    pids = _wait_started(runs, sweep)
    sweep.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 30
    while len(list(runs.glob("tiny/*/stopped"))) < 2:  # both are checkpointing, slowly
        assert time.monotonic() < deadline
        time.sleep(0.05)
    t0 = time.monotonic()
    sweep.send_signal(signal.SIGTERM)
    out, err = sweep.communicate(timeout=30)
    assert time.monotonic() - t0 < 20  # not the 60 s of the slow checkpoints
    assert sweep.returncode == 143, (out, err)
    assert "[sweep] SIGTERM again: the running cells were killed" in err
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids):
        assert time.monotonic() < deadline, "a cell outlived the second signal"
        time.sleep(0.05)


def test_a_time_limit_stops_the_running_cells_like_a_signal_and_exits_0(tmp_path):
    """``--time-limit S``: at S seconds the running cells get SIGTERM (they checkpoint), none is
    retried, the waiting one never starts, the summary says why for each, and the sweep ends with
    exit 0 and one last line saying how to resume, so a batch job or session can plan its end."""
    runs = tmp_path / "runs"
    sweep = _start(_grid(tmp_path, steps=100), "--time-limit", "8")
    t0 = time.monotonic()
    pids = _wait_started(runs, sweep)
    out, err = sweep.communicate(timeout=90)
    assert sweep.returncode == 0, (out, err)
    assert time.monotonic() - t0 < 60  # the cells would sleep 120 s
    assert "[sweep] --time-limit 8 s reached: starting no new cell" in err
    assert err.strip().splitlines()[-1] == ("[sweep] stopped at --time-limit 8 s: 2 cell(s) checkpointed; run the "
                                            "same command again to resume them."), err
    assert "Traceback" not in err
    summary = json.loads((runs / "sweep_summary.json").read_text())
    status = {c["key"]: c["status"] for c in summary["cells"]}
    assert status == {"tiny/hopper-r1-s0": "stopped (time limit)", "tiny/hopper-r1-s1": "stopped (time limit)",
                      "tiny/hopper-r1-s2": "not run (time limit)"}, status
    for seed in (0, 1):
        assert (runs / "tiny" / f"hopper-r1-s{seed}" / "stopped").read_text() == "SIGTERM"
        lines = (runs / "tiny" / f"hopper-r1-s{seed}.attempts.jsonl").read_text().splitlines()
        assert len(lines) == 1 and json.loads(lines[0])["stopped_by_sweep"] is True  # not retried
    assert not (runs / "tiny" / "hopper-r1-s2").exists()
    assert not any(_alive(p) for p in pids)


def test_the_time_limit_is_for_the_local_engine(tmp_path):
    from torchrl_lamo.sweep.cli import main
    from torchrl_lamo._utils.errors import UsageError

    with pytest.raises(UsageError, match="--time-limit is for --engine local"):
        main([str(_grid(tmp_path, steps=100)), "--engine", "submitit", "--time-limit", "10", "--dry-run"])
