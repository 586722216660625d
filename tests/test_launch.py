"""``python -m torchrl_lamo.launch``: torchrun with a one-process run's exit codes (issue 24, item 6).

Plain torchrun exits 1 with a ChildFailedError report when a worker exits 2 (usage), 3 (diverged) or
130 / 143 (stopped); the launcher passes the documented code through with one line."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not available")]


def _launch(tmp_path, *args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1",
               MINARI_DATASETS_PATH=str(tmp_path / "minari"), TORCHRL_LAMO_CACHE=str(tmp_path / "cache"))
    env.pop("WORLD_SIZE", None)
    cmd = [sys.executable, "-m", "torchrl_lamo.launch", "--standalone", "--nproc_per_node", "2",
           str(REPO / "examples" / "offline_lamo.py"), "--preset", "smoke", "--threads", "1", "--no-progress",
           "--generate-transitions", "3000", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=tmp_path)


def test_a_diverged_torchrun_run_exits_3_with_one_line_per_cause(tmp_path):
    out = tmp_path / "run"
    proc = _launch(tmp_path, "--lr", "1e6", "--out", str(out))
    ctx = proc.stdout[-2000:] + proc.stderr[-3000:]
    assert proc.returncode == 3, ctx
    assert "ChildFailedError" not in proc.stderr and "Traceback" not in proc.stderr, ctx
    assert "training diverged at step" in proc.stderr, ctx
    assert proc.stderr.strip().splitlines()[-1].startswith("[torchrun] workers exited"), ctx


def test_a_successful_torchrun_run_exits_0(tmp_path):
    proc = _launch(tmp_path, "--steps", "2", "--eval-every", "2", "--out", str(tmp_path / "ok"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "ok" / "results.json").exists()
