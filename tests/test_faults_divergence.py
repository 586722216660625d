"""Divergence and failed saves, through the real command lines (``examples/offline_*.py`` in
subprocesses, on the tiny hopper dataset of ``tests/test_faults_trainer.py``) and through
:class:`~torchrl_lamo.trainer.loop.OfflineTrainer` in-process for what no flag can produce:

* a non-finite loss, gradient norm, weight or evaluation return stops the run: one ``error:``
  line naming the step, exit 3, ``results.json`` says ``"status": "diverged"`` with the
  ``divergence``, and the last finite checkpoint is the one on disk (nothing saved after it);
* a loss that explodes while finite is flagged (one warning line, ``loss_explosion``);
* ``results.json`` is strict JSON (no ``NaN``/``Infinity``);
* a checkpoint that cannot be written (a file-size limit: real ``EFBIG``; a full tmpfs: real
  ``ENOSPC``; a read-only remount: real ``EROFS``) is one line naming the file, exit 2, the
  previous checkpoint intact and resumable, no temporary file left.
"""
from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_faults_trainer import COMMON, PROC_TIMEOUT, ROOT, RESUME, Result, data_env  # noqa: E402,F401

pytestmark = pytest.mark.slow


def _run(script: str, args, env: dict, preexec=None, timeout: float = PROC_TIMEOUT) -> Result:
    cmd = [sys.executable, f"examples/{script}.py", *map(str, args)]
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout, preexec_fn=preexec)
    return Result(cmd, p.returncode, p.stdout, p.stderr, time.monotonic() - t0)


def strict_results(out: Path) -> dict:
    """``results.json`` read by a strict parser: ``NaN``/``Infinity`` fail the test."""
    def refuse(token):
        raise AssertionError(f"{out}/results.json holds {token}: not strict JSON")

    return json.loads((Path(out) / "results.json").read_text(), parse_constant=refuse)


def checkpoint_step_and_finite(out: Path) -> tuple[str, bool]:
    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(out / "checkpoint.safetensors"), framework="pt") as f:
        step = (f.metadata() or {}).get("step")
    weights = load_file(str(out / "checkpoint.safetensors"))
    state = torch.load(out / "checkpoint_state.pt", weights_only=True)
    assert str(state["step"]) == step, (state["step"], step)
    return step, all(bool(torch.isfinite(t).all()) for t in weights.values() if t.is_floating_point())


def leftovers(out: Path) -> list[str]:
    """Temporary files of the atomic writer and a save's pending weights."""
    return sorted(p.name for p in Path(out).iterdir()
                  if p.name.startswith(".") and p.name not in (".lock", ".torchrl_lamo_run")
                  or p.name == "checkpoint.next.safetensors")


def assert_diverged(r: Result, out: Path, step: int, what: str, kept: int | None) -> dict:
    text = r.describe()
    assert r.rc == 3, text
    assert "Traceback" not in r.stderr, text
    last = r.lines[-1]
    assert last.startswith("error: ") and f"diverged at step {step} ({what}" in last, text
    if kept is None:
        assert "no checkpoint had been saved" in last, text
    else:
        assert f"the last finite checkpoint (step {kept}) is kept in {out}" in last, text
    res = strict_results(out)
    assert res["finished"] is False and res["status"] == "diverged", res.get("status")
    assert res["divergence"]["step"] == step and res["divergence"]["what"].startswith(what), res["divergence"]
    assert res["divergence"]["value"] in ("nan", "inf", "-inf"), res["divergence"]
    assert all(row["step"] < step for row in res["train_log"]), "a row of the diverged step was logged"
    if kept is not None:
        assert checkpoint_step_and_finite(out) == (str(kept), True)
    else:
        assert not (out / "checkpoint.safetensors").exists()
    assert not leftovers(out), leftovers(out)
    return res


# ====================================================================== divergence
def test_lr_1e6_diverges_keeps_last_finite_checkpoint(data_env, tmp_path):
    out = tmp_path / "lr1e6"
    r = _run("offline_lamo", [*COMMON, "--lr", "1e6", "--checkpoint-every", "1", "--out", out], data_env)
    # step 1 is finite (checkpointed); step 2's gradient norm is inf
    assert_diverged(r, out, step=2, what="non-finite gradient norm", kept=1)


def test_unclipped_inf_gradient_diverges(data_env, tmp_path):
    out = tmp_path / "clip0"
    r = _run("offline_lamo", [*COMMON, "--lr", "1e6", "--grad-clip", "0", "--out", out], data_env)
    # no clip: the norm is still read (and logged); no checkpoint before step 3
    res = assert_diverged(r, out, step=2, what="non-finite gradient norm", kept=None)
    assert "grad_norm" in res["train_log"][0], res["train_log"]


def test_value_based_divergence(data_env, tmp_path):
    """The value-based baselines train through the same trainer (unclipped, several optimisers)."""
    script = "offline_td3bc"
    out = tmp_path / script
    r = _run(script, [*COMMON, "--lr", "1e6", "--actor-lr", "1e6", "--checkpoint-every", "1", "--out", out], data_env)
    assert_diverged(r, out, step=2, what="non-finite loss loss_", kept=1)


@pytest.mark.parametrize("flag", [["--lora-alpha", "nan"], ["--weight-decay", "inf"]])
def test_non_finite_flags_never_finish(data_env, tmp_path, flag):
    """Refused before any work (exit 2, naming the flag) or stopped as diverged (exit 3): never a
    finished run with NaN weights."""
    out = tmp_path / "flag"
    r = _run("offline_lamo", [*COMMON, *flag, "--checkpoint-every", "1", "--out", out], data_env)
    assert r.rc in (2, 3), r.describe()
    if r.rc == 2:
        assert r.lines[-1].startswith(f"error: {flag[0]}") and len(r.lines) == 1, r.describe()
    else:
        res = strict_results(out)
        assert res["status"] == "diverged", r.describe()


def test_finite_loss_explosion_is_flagged(data_env, tmp_path):
    out = tmp_path / "lr10"
    r = _run("offline_lamo", [*COMMON, "--lr", "10", "--out", out], data_env)
    assert r.rc == 0, r.describe()
    res = strict_results(out)
    assert res["status"] == "finished" and res["finished"] is True
    ex = res["loss_explosion"]
    assert ex and ex["step"] == 2 and ex["ratio"] > 1e3, ex
    assert any("loss exploded at step 2" in w for w in res["warnings"]), res["warnings"]
    warned = [ln for ln in r.lines if ln.startswith("warning:") and "loss exploded" in ln]
    assert len(warned) == 1, r.describe()


# ====================================================================== in-process: what no flag produces
def _trainer(tmp_path, evaluate, *, weight_decay=0.0, steps=2, extra=None, checkpoint_every=None, resume=False):
    import torch

    from torchrl_lamo.trainer.loop import OfflineTrainer, StepOptions, TrainSchedule
    from torchrl_lamo.trainer.run_dir import RunDir

    model = torch.nn.Linear(3, 1)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    run = RunDir(tmp_path / "run", resume=resume)
    trainer = OfflineTrainer(run=run, model=model, optimizer=opt, scheduler=sched, evaluate=evaluate,
                             header=lambda: {"config": {"name": "t"}},
                             schedule=TrainSchedule(steps=steps, eval_every=steps, checkpoint_every=checkpoint_every,
                                                    log_every=1),
                             options=StepOptions(batch_size=4), progress=False, name="t", extra_evaluate=extra)
    if resume:
        trainer.resume()
    return trainer, model, run


def _train(trainer, model):
    import torch

    x = torch.ones(4, 3)
    for _ in trainer.steps():
        trainer.update({"loss_action": model(x).pow(2).mean()})
    return trainer.finish()


def _row(score):
    return {"target_return": 3600.0, "mean_return": score, "std_return": 0.0, "normalized_score": score,
            "normalized_std": 0.0, "mean_length": 1.0, "episodes": []}


def test_nan_evaluation_return_is_divergence(tmp_path):
    from torchrl_lamo._utils.errors import TrainingDiverged

    trainer, model, run = _trainer(tmp_path, lambda i: [_row(float("nan"))])
    with pytest.raises(TrainingDiverged, match=r"diverged at step 2 \(non-finite evaluation return.*checkpoint "
                                               r"\(step 2\) is kept"):
        _train(trainer, model)
    res = strict_results(run.path)
    assert res["status"] == "diverged" and res["evals"] == [] and res["score"] is None, res


def test_non_finite_weights_are_never_saved(tmp_path):
    from torchrl_lamo._utils.errors import TrainingDiverged

    # AdamW with an infinite weight decay: step 1's loss and gradient are finite, its weights are not.
    trainer, model, run = _trainer(tmp_path, lambda i: [_row(1.0)], weight_decay=math.inf, checkpoint_every=1)
    with pytest.raises(TrainingDiverged, match=r"diverged at step 1 \(non-finite weights after the optimiser step"):
        _train(trainer, model)
    assert not (run.path / "checkpoint.safetensors").exists() and not leftovers(run.path)
    assert strict_results(run.path)["divergence"]["step"] == 1


def test_non_finite_heldout_metric_is_flagged_not_hidden(tmp_path, capsys):
    trainer, model, run = _trainer(tmp_path, lambda i: [_row(1.0)], extra=lambda: {"language_ce": float("nan")})
    res = _train(trainer, model)
    assert res["finished"]
    saved = strict_results(run.path)
    assert saved["extra_evals"] == [{"step": 2, "language_ce": None}], saved["extra_evals"]
    assert "extra_evals[0].language_ce" in saved["non_finite"], saved.get("non_finite")
    assert any("language_ce at step 2" in w for w in saved["warnings"]), saved["warnings"]
    assert "warning: [t] language_ce at step 2 is nan" in capsys.readouterr().err


def test_json_writer_is_strict(tmp_path):
    import numpy as np

    from torchrl_lamo._utils.io import atomic_write_json

    atomic_write_json(tmp_path / "r.json", {"score": float("nan"), "evals": [{"x": np.float32("inf")}], "ok": 1.5})
    got = strict_results(tmp_path) if (tmp_path / "results.json").exists() else json.loads(
        (tmp_path / "r.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in strict JSON"))
    assert got == {"score": None, "evals": [{"x": None}], "ok": 1.5, "non_finite": ["evals[0].x", "score"]}


# ====================================================================== failed saves
def _tree(folder: Path) -> dict:
    return {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
            if p.name in ("checkpoint.safetensors", "checkpoint_state.pt", "config.yaml")}


@pytest.fixture(scope="module")
def _stopped(data_env, tmp_path_factory):
    out = tmp_path_factory.mktemp("stopped") / "run"
    r = _run("offline_lamo", [*COMMON, "--steps", "10", "--eval-every", "5", "--stop-after", "3", "--out", out],
             data_env)
    assert r.rc == 0, r.describe()
    return out


@pytest.fixture()
def stopped_run(_stopped, tmp_path):
    """A copy of a run stopped after 3 of 10 steps (next save at step 5): its checkpoint at step 3."""
    out = tmp_path / "stopped"
    shutil.copytree(_stopped, out)
    return out


def test_stopped_run_status(stopped_run):
    res = strict_results(stopped_run)
    assert (res["status"], res["finished"], res["divergence"], res["loss_explosion"], res["warnings"]) == \
        ("stopped", False, None, None, [])


def _assert_save_failed(r: Result, out: Path, before: dict, file: str, reason: str) -> None:
    text = r.describe()
    assert r.rc == 2, text
    assert "Traceback" not in r.stderr and "unexpected pos" not in r.stderr, text
    last = r.lines[-1]
    assert last.startswith(f"error: cannot write {out / file}: {reason}"), text
    assert "the previous checkpoint (step 3) is kept" in last and f"--resume {out}" in last, text
    assert _tree(out) == before, "the previous checkpoint changed"
    assert not leftovers(out), leftovers(out)


def _file_size_limit(limit: int):
    def preexec():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit then fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_file_size_limit_while_saving(data_env, stopped_run):
    """The state file (~0.8 MB) crosses a 0.5 MB file-size limit, the weights (~0.4 MB) do not:
    torch.save's own failure ("unexpected pos ...") today."""
    out, before = stopped_run, _tree(stopped_run)
    r = _run("offline_lamo", ["--resume", out, *RESUME], data_env, preexec=_file_size_limit(500_000))
    _assert_save_failed(r, out, before, "checkpoint_state.pt", "file too large")
    r = _run("offline_lamo", ["--resume", out, *RESUME], data_env)  # the kept checkpoint resumes
    assert r.rc == 0, r.describe()
    res = strict_results(out)
    assert (res["status"], res["finished"], res["divergence"]) == ("finished", True, None)


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_disk_full_while_saving(data_env, stopped_run, tmp_path):
    """A real full disk (a tmpfs): room for the new weights, not for the state file."""
    mnt = tmp_path / "small-disk"
    if not _tmpfs(mnt, "16m"):
        pytest.skip("needs root and tmpfs mounts")
    try:
        out = mnt / "run"
        shutil.copytree(stopped_run, out)
        st = os.statvfs(mnt)
        used = (st.f_blocks - st.f_bfree) * st.f_frsize
        room = (out / "checkpoint.safetensors").stat().st_size + (out / "checkpoint_state.pt").stat().st_size // 2
        subprocess.run(["mount", "-o", f"remount,size={used + room}", str(mnt)], check=True)
        before = _tree(out)
        r = _run("offline_lamo", ["--resume", out, *RESUME], data_env)
        _assert_save_failed(r, out, before, "checkpoint_state.pt", "no space left on device")
    finally:
        _umount(mnt)


@pytest.mark.parametrize("code,reason", [(errno.EROFS, "read-only file system"),
                                         (errno.ENOSPC, "no space left on device")])
def test_file_system_fails_mid_run(tmp_path, monkeypatch, code, reason):
    """The file system turns read-only (or full) after the step-2 checkpoint: the step-3 save's
    first file cannot be created. In-process, injected where the atomic writer creates its
    temporary file (a read-only remount is refused while the run holds its lock file open)."""
    import tempfile

    from torchrl_lamo._utils.errors import SaveError

    trainer, model, run = _trainer(tmp_path, lambda i: [_row(1.0)], steps=4, checkpoint_every=1)
    real = tempfile.mkstemp

    def refuse(*a, **k):
        raise OSError(code, os.strerror(code))

    x = __import__("torch").ones(4, 3)
    before = None
    with pytest.raises(SaveError) as err:
        for step in trainer.steps():
            if step == 2:  # steps 1 and 2 are saved
                before = _tree(run.path)
                monkeypatch.setattr(tempfile, "mkstemp", refuse)
            trainer.update({"loss_action": model(x).pow(2).mean()})
    monkeypatch.setattr(tempfile, "mkstemp", real)
    text = str(err.value)
    assert text.startswith(f"cannot write {run.path / 'checkpoint.next.safetensors'}: {reason};"), text
    assert "the previous checkpoint (step 2) is kept" in text, text
    assert _tree(run.path) == before and not leftovers(run.path)
    assert strict_results(run.path)["train"]["steps"] == 2


def test_write_error_names_the_reason(tmp_path):
    """errno -> reason and fix, for the codes no test above can produce as root."""
    from torchrl_lamo.trainer.write_errors import write_error_text

    for code, reason in ((errno.EACCES, "permission denied"), (errno.EDQUOT, "disk quota exceeded")):
        text = write_error_text(OSError(code, os.strerror(code), str(tmp_path / "results.json")), tmp_path, 7)
        assert text.startswith(f"cannot write {tmp_path / 'results.json'}: {reason};"), text
        assert "pick another --out" in text and "the previous checkpoint (step 7) is kept" in text, text


def test_a_signal_during_the_save_before_an_evaluation_stops_before_it(tmp_path, monkeypatch):
    """SIGINT while the checkpoint before the final evaluation is written: the save completes, the
    run stops with that checkpoint (exit 130) and resume evaluates; it never plays the evaluation
    and finishes as if no one had asked it to stop."""
    import signal

    from torchrl_lamo.trainer.config.entry import TrainingInterrupted

    calls, sent = [], []
    trainer, model, run = _trainer(tmp_path, lambda i: calls.append(i) or [_row(1.0)])
    save = trainer._save

    def save_with_a_signal():
        with trainer.signals.saving():
            if trainer.state.step == 2 and not sent:  # the save before the final evaluation
                sent.append(trainer.signals.phase)
                trainer.signals._on_signal(signal.SIGINT, None)  # what the handler does while saving
            save()

    monkeypatch.setattr(trainer, "_save", save_with_a_signal)
    with pytest.raises(TrainingInterrupted, match=r"stopped at step 2/2, checkpoint saved") as info:
        _train(trainer, model)
    assert info.value.exit_code == 128 + signal.SIGINT and calls == [] and sent == ["saving"]
    run.close()
    res = strict_results(run.path)
    assert res["status"] == "stopped" and res["evals"] == [], res
    again, model, run = _trainer(tmp_path, lambda i: calls.append(i) or [_row(1.0)], resume=True)
    res = _train(again, model)  # resume: no step left to train, the evaluation, then finished
    assert len(calls) == 1 and res["status"] == "finished" and [e["step"] for e in res["evals"]] == [2], res
