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
    from torchrl_lamo.trainer.checkpointing import world_segments

    assert world_segments([], 0, 7, 1) == [{"from_step": 0, "to_step": 7, "world_size": 1}]
    saved = [{"from_step": 0, "to_step": 4, "world_size": 1}]
    assert world_segments(saved, 4, 9, 1) == [{"from_step": 0, "to_step": 9, "world_size": 1}]
    assert world_segments(saved, 4, 9, 4)[-1] == {"from_step": 4, "to_step": 9, "world_size": 4}


# ---------------------------------------------------------------------------- 3. nodes without a shared disk
def _node_reports(root: Path) -> list[dict]:
    return [json.loads((root / f"rank{r}.json").read_text()) for r in range(3)]


@pytest.mark.slow
@needs_torchrun
def test_one_writer_per_node_and_a_node_failure_stops_every_rank(tmp_path):
    worker = str(REPO / "tests" / "_node_worker.py")
    # The old order (rank 0, then all others at once): node b's two ranks write at once.
    _check(_torchrun([worker, str(tmp_path / "old"), "main_first"], n=3))
    old = _node_reports(tmp_path / "old")
    assert sum("FileExistsError" in str(r["phase1"]) for r in old) == 1
    assert len(list((tmp_path / "old" / "node-b").glob("generated-by-*"))) == 2
    # Node first: rank 0, then node b's first rank, then its other rank (which finds the copy).
    _check(_torchrun([worker, str(tmp_path / "new"), "node_first"], n=3))
    new = _node_reports(tmp_path / "new")
    assert [r["phase1"] for r in new] == ["hopper"] * 3
    assert [p.name for p in (tmp_path / "new" / "node-b").glob("generated-by-*")] == ["generated-by-1"]
    assert [p.name for p in (tmp_path / "new" / "node-a").glob("generated-by-*")] == ["generated-by-0"]
    # A failure on node b's first rank reaches every rank, naming the rank and its host.
    host = socket.gethostname()
    assert new[1]["phase2"] == "RuntimeError: no dataset here\nsecond line"
    for r in (0, 2):
        assert new[r]["phase2"] == f"UsageError: rank {r}: rank 1 ({host}) failed: no dataset here"


def _two_nodes(script: str, args: list[str], roots: list[Path], port: int) -> list[subprocess.CompletedProcess]:
    """``torchrun --nnodes 2`` twice on this machine (static rendezvous on localhost), node n
    with its own Minari and cache roots: two nodes without a shared file system."""
    procs = []
    for node, root in enumerate(roots):
        cmd = [TORCHRUN, "--nnodes=2", "--nproc_per_node=1", f"--node_rank={node}", "--rdzv_backend=static",
               "--master_addr=127.0.0.1", f"--master_port={port}", script, *args]
        env = _env(MINARI_DATASETS_PATH=str(root / "minari"), TORCHRL_LAMO_CACHE=str(root / "cache"))
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@needs_torchrun
def test_nodes_holding_different_copies_of_the_data_refuse_to_train(tmp_path):
    from _tiny_minari import rollout_episodes, write_dataset

    roots = [tmp_path / "node0", tmp_path / "node1"]
    write_dataset(roots[0] / "minari", rollout_episodes(limits=(30, 40, 25, 50, 20, 35), seed=3))
    write_dataset(roots[1] / "minari", rollout_episodes(limits=(30, 40, 25, 50, 20, 35), seed=4))  # other data
    out = tmp_path / "run"
    procs = _two_nodes(str(REPO / "examples" / "offline_dt.py"),
                       ["--preset", "smoke", "--threads", "1", "--no-progress", "--out", str(out)], roots, _free_port())
    logs = [p.stdout + p.stderr for p in procs]
    assert all(p.returncode != 0 for p in procs), logs
    host = socket.gethostname()
    want = f"error: the ranks do not hold the same data for --dataset hopper-medium: rank 0 ({host}): fingerprint "
    line = next((ln for ln in logs[0].splitlines() if ln.startswith(want)), None)
    assert line is not None, logs[0][-3000:]
    assert "shared file system" in line
    fp0, fp1 = line[len(want):].split(". Give")[0].split(f"; rank 1 ({host}): ")
    assert fp0 != fp1 and len(fp0) == len(fp1) == 16
    # One line from the script, no traceback of ours (torchrun adds its own report of the exit code).
    ours = [ln for ln in "".join(logs).splitlines() if ln.strip().startswith("File ") and str(REPO) in ln]
    assert not ours, ours
    assert not (out / "checkpoint_state.pt").exists()  # refused before any training step
