"""Data-parallel training is one-process training: the loss with padding, the record of a
resume on another world size, and the data of nodes without a shared file system.

All distributed runs here are real: ``torchrun`` with gloo on this CPU, 2 processes."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
TORCHRUN = shutil.which("torchrun")
needs_torchrun = pytest.mark.skipif(TORCHRUN is None or not torch.distributed.is_available(),
                                    reason="torchrun / torch.distributed not available")


def _env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1",
               TORCH_CPP_LOG_LEVEL="ERROR", MPLBACKEND="Agg", **extra)
    env.pop("WORLD_SIZE", None)  # a one-process reference must not think it is a rank
    return env


def _torchrun(args: list[str], n: int = 2, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [TORCHRUN, "--standalone", f"--nproc_per_node={n}", *args]
    return subprocess.run(cmd, env=env or _env(), capture_output=True, text=True, timeout=300)


def _check(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


# ---------------------------------------------------------------------------- 1. the loss
def _one_process(case: str):
    import _ddp_loss_worker as w

    torch.manual_seed(0)
    actor, loss = w.build(case)
    return w.step(loss, w.batch(case))


def _per_rank_means(case: str):
    """What DDP averaged before the loss counted globally: each half's own masked mean."""
    import _ddp_loss_worker as w

    halves = []
    for r in range(2):
        torch.manual_seed(0)
        actor, loss = w.build(case)
        halves.append(w.step(loss, w.batch(case)[r * w.B // 2:(r + 1) * w.B // 2])[0])
    return {k: (halves[0][k] + halves[1][k]) / 2 for k in halves[0]}


@pytest.mark.slow
@needs_torchrun
def test_ddp_gradient_on_a_padded_batch_is_the_one_process_gradient(tmp_path):
    import _ddp_loss_worker as w
    from safetensors.torch import load_file

    assert w.VALID[0] + w.VALID[1] != w.VALID[2] + w.VALID[3]  # the ranks hold different valid counts
    _check(_torchrun([str(REPO / "tests" / "_ddp_loss_worker.py"), str(tmp_path)]))
    logged = json.loads((tmp_path / "losses.json").read_text())
    for case in w.CASES:
        ref, ref_values = _one_process(case)
        two = load_file(str(tmp_path / f"grads-{case}.safetensors"))
        assert two.keys() == ref.keys() and len(ref) > 5
        flat = lambda g: torch.cat([g[k].flatten() for k in sorted(ref)])  # noqa: E731
        # DDP's average of the ranks' gradients == the gradient of the global masked mean.
        assert _rel(flat(two), flat(ref)) < 1e-5, (case, _rel(flat(two), flat(ref)))
        for k in ref:
            torch.testing.assert_close(two[k], ref[k], atol=1e-7, rtol=1e-5, msg=f"{case} {k}")
        # The average of per-rank means is far off on this batch (what this test caught).
        assert _rel(flat(_per_rank_means(case)), flat(ref)) > 0.05
        # The logged value (mean over the ranks) is the global batch's masked mean.
        for k, v in ref_values.items():
            assert logged[case][k] == pytest.approx(v, rel=1e-5, abs=1e-7), (case, k)


@pytest.mark.parametrize("case", ["continuous", "discrete"])
def test_one_process_loss_is_bit_for_bit_the_plain_masked_mean(case):
    import _ddp_loss_worker as w

    torch.manual_seed(0)
    actor, loss = w.build(case)
    td = w.batch(case)
    out = loss(td)
    pred = actor(td.copy())["action_pred"].float()
    mask = td["mask"]
    if case == "continuous":
        err = (pred - td["action"].float()).pow(2).sum(-1)
        want = torch.where(mask, err, torch.zeros_like(err)).sum() / (mask.sum().clamp_min(1) * pred.shape[-1])
    else:
        ce = torch.nn.functional.cross_entropy(pred.flatten(0, -2), td["action"].flatten().long(),
                                               reduction="none").reshape(mask.shape)
        want = torch.where(mask, ce, torch.zeros_like(ce)).sum() / mask.sum().clamp_min(1)
    assert torch.equal(out["loss_action"].detach(), want.detach())


# ---------------------------------------------------------------------------- 2. world-size record
@pytest.mark.slow
@needs_torchrun
def test_a_resume_on_another_world_size_records_which_steps_ran_on_how_many(data_root, tmp_path):
    from _tiny_minari import load_example

    out = tmp_path / "dt"
    _check(_torchrun([str(REPO / "examples" / "offline_dt.py"), "--preset", "smoke", "--stop-after", "3",
                      "--threads", "1", "--no-progress", "--out", str(out)]))
    state = torch.load(out / "checkpoint_state.pt", weights_only=True)
    first = [{"from_step": 0, "to_step": 3, "world_size": 2}]
    assert json.loads(state["train_state_json"])["world_segments"] == first  # kept in the checkpoint
    assert json.loads((out / "results.json").read_text())["train"]["segments"] == first
    res = load_example("offline_dt").main(["--resume", str(out), "--no-progress", "--threads", "1"])
    both = first + [{"from_step": 3, "to_step": 6, "world_size": 1}]
    assert res["finished"] and res["train"]["segments"] == both
    assert json.loads((out / "results.json").read_text())["train"]["segments"] == both
    assert res["config"]["distributed"]["world_size"] == 1  # this invocation's; the segments are the run's


def test_one_process_run_is_one_segment_and_a_same_world_resume_extends_it():
    from torchrl_lamo.trainer.loop import OfflineTrainer, TrainState

    t = OfflineTrainer.__new__(OfflineTrainer)
    from torchrl_lamo._utils.distributed import DistInfo

    t.dist, t.state, t._segment_start = DistInfo(), TrainState(step=7), 0
    assert t._world_segments() == [{"from_step": 0, "to_step": 7, "world_size": 1}]
    t.state = TrainState(step=9, world_segments=[{"from_step": 0, "to_step": 4, "world_size": 1}])
    t._segment_start = 4
    assert t._world_segments() == [{"from_step": 0, "to_step": 9, "world_size": 1}]
    t.dist = DistInfo(rank=0, world_size=4)
    assert t._world_segments()[-1] == {"from_step": 4, "to_step": 9, "world_size": 4}
