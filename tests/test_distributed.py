"""Data-parallel training under torchrun (gloo on CPU): parity with one process on the same
global batch, rank-0-only writes, split evaluation, kill/resume, and cross-world resume."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_lamo._utils.distributed import DistInfo, per_rank, rank_seed
from torchrl_lamo._utils.errors import UsageError

REPO = Path(__file__).resolve().parents[1]
TORCHRUN = shutil.which("torchrun")
needs_torchrun = pytest.mark.skipif(TORCHRUN is None or not torch.distributed.is_available(),
                                    reason="torchrun / torch.distributed not available")


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1",
               TORCH_CPP_LOG_LEVEL="ERROR", MPLBACKEND="Agg")
    env.pop("WORLD_SIZE", None)  # the one-process reference must not think it is a rank
    return env


def _torchrun(args: list[str], n: int = 2, **kw) -> subprocess.CompletedProcess:
    cmd = [TORCHRUN, "--standalone", f"--nproc_per_node={n}", *args]
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300, **kw)


def _check(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


# ---------------------------------------------------------------------------- no process group
def test_one_process_helpers_are_no_ops():
    d = DistInfo()
    assert not d.enabled and d.is_main
    assert d.all_gather_object({"a": 1}) == [{"a": 1}]
    assert d.broadcast_object(3) == 3 and d.any(True) and not d.any(False) and d.max_int(7) == 7
    assert d.mean_floats({"x": 2.0}) == {"x": 2.0}
    assert d.main_first(lambda: 5) == 5


def test_rank_seeds_keep_rank_zero_and_are_disjoint():
    assert rank_seed(3, 0) == 3  # one process is unchanged
    seeds = {rank_seed(s, r) for s in range(5) for r in range(1, 9)}
    assert len(seeds) == 40 and min(seeds) > 10**12  # above every other stream of the seed plan


def test_a_batch_that_does_not_split_is_a_usage_error():
    assert per_rank(64, DistInfo(rank=0, world_size=4), "--batch-size") == 16
    with pytest.raises(UsageError, match="--batch-size 10 does not split over 4 processes; use a multiple of 4"):
        per_rank(10, DistInfo(rank=0, world_size=4), "--batch-size")


def test_evaluator_shards_cover_every_episode_once():
    from torchrl_lamo.evaluation import Evaluator

    shards = [Evaluator("hopper", targets=[3600.0, 1800.0], episodes=3, rank=r, world_size=3)._local
              for r in range(3)]
    assert sorted(i for s in shards for i in s) == list(range(6))
    with pytest.raises(ValueError, match="rank must be in"):
        Evaluator("hopper", episodes=3, rank=2, world_size=2)


# ---------------------------------------------------------------------------- torchrun, gloo
@needs_torchrun
def test_two_ranks_train_like_one_process_on_the_global_batch(tmp_path):
    worker = str(REPO / "tests" / "_ddp_worker.py")
    _check(subprocess.run([sys.executable, worker, str(tmp_path / "one")], env=_env(), capture_output=True,
                          text=True, timeout=300))
    _check(_torchrun([worker, str(tmp_path / "two")]))
    from safetensors.torch import load_file

    one, two = (load_file(str(tmp_path / f"{n}-reports" / "params.safetensors")) for n in ("one", "two"))
    assert one.keys() == two.keys() and len(one) > 10
    for k in one:  # DDP's gradient average on two halves == the gradient of the whole batch
        torch.testing.assert_close(two[k], one[k], atol=2e-5, rtol=1e-4, msg=k)
    moved = [k for k in one if "lora_B" in k]
    assert moved and all(one[k].abs().sum() > 0 for k in moved)  # LoRA B starts at 0: it trained
    r1 = json.loads((tmp_path / "one-reports" / "rank0.json").read_text())
    r20, r21 = (json.loads((tmp_path / "two-reports" / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r20["world_size"] == 2 and r21["world_size"] == 2
    for a, b in zip(r1["train_log"], r20["train_log"]):  # logged losses: mean over the ranks
        assert b["loss_action"] == pytest.approx(a["loss_action"], rel=1e-5)
    # The evaluation round, split over the ranks and gathered: the same episodes, seeds, returns.
    assert [e["target_return"] for e in r20["evals"]] == [e["target_return"] for e in r1["evals"]]
    for a, b in zip(r1["evals"], r20["evals"]):
        assert [x["seed"] for x in a["episodes"]] == [x["seed"] for x in b["episodes"]]
        assert [x["length"] for x in a["episodes"]] == [x["length"] for x in b["episodes"]]
        assert [x["return"] for x in b["episodes"]] == pytest.approx([x["return"] for x in a["episodes"]], rel=1e-4)
    # Only rank 0 wrote, and it wrote what one process writes.
    assert r21["written"] == [] and r21["run_is_none"] and r21["logger_is_none"]
    assert [Path(p).name for p in r20["written"]] == [Path(p).name for p in r1["written"]]
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())


def _strip_walls(evals: list[dict]) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in ("wall_time_s", "env_steps_per_s")} for e in evals]


@needs_torchrun
def test_torchrun_example_killed_and_resumed_equals_an_unbroken_run(data_root, tmp_path):
    script = str(REPO / "examples" / "offline_lamo.py")
    args = ["--preset", "smoke", "--steps", "12", "--eval-every", "6", "--checkpoint-every", "1", "--no-progress"]
    _check(_torchrun([script, *args, "--out", str(tmp_path / "unbroken")]))
    out = tmp_path / "killed"
    cmd = [TORCHRUN, "--standalone", "--nproc_per_node=2", script, *args, "--out", str(out)]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 240
    while not (out / "checkpoint_state.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # torchrun forwards it to both ranks
    log = proc.communicate(timeout=120)[0]
    if proc.returncode == 0 or json.loads((out / "results.json").read_text())["finished"]:
        # The signal landed after the last step (the final evaluation's bookkeeping): the run
        # finished, and torchrun, signalled itself, exits non-zero. Nothing was left to resume.
        pytest.skip("the run finished before the signal landed (a fast or a very loaded machine)")
    assert "checkpoint saved. Continue with --resume" in log or "stopped at once" in log, log[-3000:]
    assert not json.loads((out / "results.json").read_text())["finished"]
    _check(_torchrun([script, "--resume", str(out), "--no-progress"]))
    a, b = (json.loads((p / "results.json").read_text()) for p in (tmp_path / "unbroken", out))
    assert b["finished"] and b["config"]["distributed"]["world_size"] == 2
    assert b["config"]["distributed"]["batch_size_per_rank"] == a["config"]["batch_size"] // 2
    assert _strip_walls(b["evals"]) == _strip_walls(a["evals"])
    assert b["train_log"] == a["train_log"] and b["score"] == a["score"]


@needs_torchrun
def test_dt_baseline_under_torchrun_and_its_checkpoint_resumes_on_one_process(data_root, tmp_path, capsys):
    from _tiny_minari import load_example

    out = tmp_path / "dt"
    proc = _torchrun([str(REPO / "examples" / "offline_dt.py"), "--preset", "smoke", "--stop-after", "3",
                      "--no-progress", "--out", str(out)])
    _check(proc)
    state = torch.load(out / "checkpoint_state.pt", weights_only=True)
    assert state["world_size"] == 2 and len(state["rank_streams"]) == 1
    res = load_example("offline_dt").main(["--resume", str(out), "--no-progress"])
    assert res["finished"] and res["train"]["steps"] == res["train"]["total_steps"]
    assert "resuming a 2-process checkpoint on 1 process" in capsys.readouterr().out


@needs_torchrun
def test_fsdp_shards_train_like_one_process(tmp_path):
    worker = str(REPO / "tests" / "_ddp_worker.py")
    _check(subprocess.run([sys.executable, worker, str(tmp_path / "one")], env=_env(), capture_output=True,
                          text=True, timeout=300))
    _check(_torchrun([worker, str(tmp_path / "fsdp"), "fsdp"]))
    from safetensors.torch import load_file

    one, two = (load_file(str(tmp_path / f"{n}-reports" / "params.safetensors")) for n in ("one", "fsdp"))
    assert one.keys() == two.keys()
    for k in one:  # FSDP's reduce-scattered gradients == the whole batch's
        torch.testing.assert_close(two[k], one[k], atol=2e-5, rtol=1e-4, msg=k)
    r1, r2 = (json.loads((tmp_path / f"{n}-reports" / "rank0.json").read_text()) for n in ("one", "fsdp"))
    for a, b in zip(r1["evals"], r2["evals"]):
        assert b["mean_return"] == pytest.approx(a["mean_return"], rel=1e-4)
    # The checkpoint holds whole tensors (not shards): the same layout as one process writes.
    from safetensors import safe_open

    with safe_open(str(tmp_path / "fsdp" / "checkpoint.safetensors"), "pt") as f1, \
            safe_open(str(tmp_path / "one" / "checkpoint.safetensors"), "pt") as f2:
        assert {k: f1.get_slice(k).get_shape() for k in f1.keys()} == {k: f2.get_slice(k).get_shape() for k in f2.keys()}


@needs_torchrun
def test_fsdp_example_checkpoint_resumes_on_one_process(data_root, tmp_path, capsys):
    from _tiny_minari import load_example

    out = tmp_path / "fsdp"
    _check(_torchrun([str(REPO / "examples" / "offline_lamo.py"), "--preset", "smoke", "--fsdp", "--stop-after", "3",
                      "--no-progress", "--out", str(out)]))
    assert json.loads((out / "results.json").read_text())["config"]["distributed"]["strategy"] == "fsdp"
    lamo = load_example("offline_lamo")
    res = lamo.main(["--resume", str(out), "--no-progress"])  # no --fsdp, one process
    assert res["finished"] and res["config"]["distributed"]["world_size"] == 1
    with pytest.raises(UsageError, match="--fsdp shards the model across torchrun processes"):
        lamo.main(["--preset", "smoke", "--fsdp", "--out", str(tmp_path / "single")])


@needs_torchrun
def test_a_script_that_is_not_data_parallel_refuses_torchrun(data_root, tmp_path):
    proc = _torchrun([str(REPO / "examples" / "offline_bc.py"), "--preset", "smoke", "--out", str(tmp_path / "bc")])
    assert proc.returncode != 0
    assert "error: BC does not train data-parallel: run it without torchrun" in proc.stderr
    assert not (tmp_path / "bc").exists()  # refused before any work
