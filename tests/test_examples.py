"""End-to-end runs of examples/offline_{lamo,dt,bc}.py on a tiny generated dataset.

The scripts are imported and their ``main(argv)`` called in-process (same code path as
the command line, without paying the imports again per run).
"""

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import rollout_episodes, write_dataset  # noqa: E402

from torchrl_lamo.training import RunDir, RunExistsError, make_optimizer, train, warmup_constant  # noqa: E402

SMOKE = ["--preset", "smoke", "--threads", "1", "--no-progress"]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the file executes
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    old = {k: os.environ.get(k) for k in ("MINARI_DATASETS_PATH", "TORCHRL_LAMO_CACHE")}
    write_dataset(root, rollout_episodes(limits=(30, 40, 25, 50, 20, 35), seed=3))
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    os.environ["TORCHRL_LAMO_CACHE"] = str(root / "cache")
    yield root
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def lamo():
    return _load("offline_lamo")


def _check_schema(res, out: Path, algorithm: str):
    assert res["finished"] is True and res["algorithm"] == algorithm
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["score"] == res["score"] and on_disk["finished"]
    cfg = on_disk["config"]
    for key in ("env", "dataset", "ratio", "seed", "steps", "eval_every", "eval_episodes", "targets", "device"):
        assert key in cfg
    for pkg in ("torch", "torchrl", "transformers", "peft"):
        assert cfg["versions"][pkg]
    assert set(on_disk["params"]) >= {"total", "trainable", "backbone_trainable"}
    evals = on_disk["evals"]
    assert {e["step"] for e in evals} == {3, 6}
    for e in evals:
        assert set(e) >= {"step", "target_return", "mean_return", "std_return", "normalized_score", "episodes"}
        assert len(e["episodes"]) == 2 and all("seed" in x for x in e["episodes"])
    assert set(on_disk["train"]) >= {"steps", "wall_time_s", "samples_per_s", "final_loss_action",
                                     "final_loss_language"}
    assert on_disk["train"]["steps"] == 6
    # paper score: last 20% of 6 steps -> only the step-6 evaluation; best target
    last = {e["target_return"]: e["normalized_score"] for e in evals if e["step"] == 6}
    assert on_disk["score"] == pytest.approx(max(last.values()))
    assert set(on_disk["score_detail"]["per_target"]) == {f"{t:g}" for t in last}
    assert (out / "curve.png").stat().st_size > 10_000


def test_lamo_smoke_files_and_schema(data_root, lamo, tmp_path):
    out = tmp_path / "run"
    res = lamo.main(SMOKE + ["--out", str(out)])
    _check_schema(res, out, "lamo")
    from safetensors.torch import load_file

    weights = load_file(str(out / "checkpoint.safetensors"))
    n_trainable = res["params"]["trainable"]
    assert sum(v.numel() for v in weights.values()) == n_trainable < res["params"]["total"]
    assert any("lora" in k for k in weights)
    state = torch.load(out / "checkpoint_state.pt", weights_only=True)
    assert state["step"] == 6
    assert res["config"]["seed"] == 0 and res["dataset"]["num_trajectories"] == 6


def test_lamo_resume_equals_unbroken_run(data_root, lamo, tmp_path):
    full = lamo.main(SMOKE + ["--out", str(tmp_path / "full"), "--seed", "1"])
    part = lamo.main(SMOKE + ["--out", str(tmp_path / "part"), "--seed", "1", "--stop-after", "4"])
    assert part["finished"] is False and part["train"]["steps"] == 4
    resumed = lamo.main(["--resume", str(tmp_path / "part"), "--threads", "1", "--no-progress"])
    assert resumed["finished"] is True
    assert resumed["train_log"] == full["train_log"]  # same losses at the same steps
    strip = [(e["step"], e["target_return"], e["episodes"]) for e in full["evals"]]
    assert [(e["step"], e["target_return"], e["episodes"]) for e in resumed["evals"]] == strip
    assert resumed["score"] == full["score"]
    assert resumed["config"]["seed"] == 1


def test_baselines_smoke(data_root, tmp_path):
    dt = _load("offline_dt").main(SMOKE + ["--out", str(tmp_path / "dt")])
    _check_schema(dt, tmp_path / "dt", "torchrl-dt")
    bc = _load("offline_bc").main(SMOKE + ["--out", str(tmp_path / "bc")])
    _check_schema(bc, tmp_path / "bc", "bc")


def test_paper_dt_flag_set(data_root, lamo, tmp_path):
    out = tmp_path / "dtpaper"
    res = lamo.main(SMOKE + ["--out", str(out), "--backbone", "dt-paper", "--no-pretrained", "--finetune", "full",
                             "--no-mlp-embedding", "--steps", "3", "--eval-every", "3"])
    assert res["finished"]
    p = res["params"]
    assert p["backbone_trainable"] == p["backbone_total"] > 0  # full fine-tuning of the 3-layer GPT-2
    assert res["config"]["mlp_embedding"] is False and res["config"]["pretrained"] is False


def test_bad_inputs(data_root, lamo, tmp_path):
    with pytest.raises(ValueError, match="known tasks"):
        lamo.main(SMOKE + ["--env", "pendulum", "--out", str(tmp_path / "a")])
    with pytest.raises(SystemExit):
        lamo.main(["--preset", "nonsense", "--out", str(tmp_path / "b")])
    with pytest.raises((ValueError, OSError), match="[Bb]ackbone"):
        lamo.main(SMOKE + ["--backbone", "no-such-model-xyz", "--out", str(tmp_path / "c")])
    with pytest.raises(ValueError, match="targets"):
        lamo.main(SMOKE + ["--targets", "36OO;1800", "--out", str(tmp_path / "d")])
    with pytest.raises(SystemExit, match="tokenizer"):
        lamo.main(SMOKE + ["--lm-weight", "0.1", "--out", str(tmp_path / "e")])
    with pytest.raises(SystemExit, match="finetune"):
        lamo.main(SMOKE + ["--finetune", "partial", "--out", str(tmp_path / "f")])
    # an existing finished run is refused, --overwrite replaces it
    out = tmp_path / "done"
    lamo.main(SMOKE + ["--out", str(out), "--steps", "3"])
    with pytest.raises(RunExistsError, match="--overwrite"):
        lamo.main(SMOKE + ["--out", str(out), "--steps", "3"])
    assert lamo.main(SMOKE + ["--out", str(out), "--steps", "3", "--overwrite"])["finished"]
    # resume takes the run's own config
    with pytest.raises(SystemExit, match="own saved config"):
        lamo.main(["--resume", str(out), "--lr", "1e-3"])
    with pytest.raises(RunExistsError, match="finished"):
        lamo.main(["--resume", str(out)])


def test_ctrl_c_saves_checkpoint(tmp_path):
    """A KeyboardInterrupt mid-run leaves a loadable checkpoint of the last finished step."""
    model = torch.nn.Linear(3, 1)
    opt = make_optimizer(model.parameters(), 1e-2, 0.0)
    sched = warmup_constant(opt, 1)
    x = torch.randn(8, 3)

    def loss_fn(step):
        if step == 3:
            raise KeyboardInterrupt
        return {"loss_action": model(x).pow(2).mean()}

    run = RunDir(tmp_path / "r")
    kw = dict(run=run, model=model, optimizer=opt, scheduler=sched, loss_fn=loss_fn,
              evaluate_fn=lambda s, r: [{"target_return": 1.0, "normalized_score": 0.0, "mean_return": 0.0,
                                         "std_return": 0.0, "episodes": []}],
              trainable_state=model.state_dict, load_trainable_state=model.load_state_dict,
              extra_state=dict, load_extra_state=lambda s: None, results_header=lambda: {"config": {}},
              steps=10, eval_every=5, batch_size=8, progress=False)
    res = train(**kw)
    assert res["finished"] is False and res["train"]["steps"] == 3
    weights, state = RunDir(tmp_path / "r", resume=True).load_checkpoint()
    assert state["step"] == 3
    torch.testing.assert_close(weights["weight"], model.weight.detach())
    with pytest.raises(RunExistsError, match="--resume"):
        RunDir(tmp_path / "r")


def test_interrupted_evaluation_is_redone_on_resume(tmp_path):
    model = torch.nn.Linear(3, 1)
    x = torch.randn(8, 3)
    calls = []

    def evaluate_fn(step, round_index):
        calls.append(step)
        if len(calls) == 1:
            raise KeyboardInterrupt  # Ctrl-C during the step-5 evaluation
        return [{"target_return": 1.0, "normalized_score": float(step), "mean_return": 0.0, "std_return": 0.0,
                 "episodes": []}]

    def run_once(resume):
        opt = make_optimizer(model.parameters(), 1e-2, 0.0)
        return train(run=RunDir(tmp_path / "r", resume=resume), model=model, optimizer=opt,
                     scheduler=warmup_constant(opt, 1), loss_fn=lambda s: {"loss_action": model(x).pow(2).mean()},
                     evaluate_fn=evaluate_fn, trainable_state=model.state_dict,
                     load_trainable_state=model.load_state_dict, extra_state=dict, load_extra_state=lambda s: None,
                     results_header=lambda: {"config": {}}, steps=10, eval_every=5, batch_size=8, progress=False)

    first = run_once(False)
    assert first["finished"] is False and first["train"]["steps"] == 5 and first["evals"] == []
    second = run_once(True)
    assert second["finished"] and [e["step"] for e in second["evals"]] == [5, 10] and calls == [5, 5, 10]
    assert second["score"] == 10.0
