"""End-to-end runs of examples/offline_{lamo,dt,bc}.py on a tiny generated dataset.

The scripts are imported and their ``main(argv)`` called in-process (same code path as
the command line, without paying the imports again per run).
"""

import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import load_example  # noqa: E402

from torchrl_lamo.trainer.config import TrainingInterrupted, UsageError  # noqa: E402
from torchrl_lamo.trainer.loop import OfflineTrainer, StepOptions, TrainSchedule  # noqa: E402
from torchrl_lamo.trainer.optim import make_optimizer, warmup_constant  # noqa: E402
from torchrl_lamo.trainer.run_dir import RunDir, RunExistsError  # noqa: E402

SMOKE = ["--preset", "smoke", "--threads", "1", "--no-progress"]






@pytest.fixture(scope="module")
def lamo():
    return load_example("offline_lamo")


def _check_schema(res, out: Path, algorithm: str):
    assert res["finished"] is True and res["algorithm"] == algorithm
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["score"] == res["score"] and on_disk["finished"]
    cfg = on_disk["config"]
    for key in ("env", "dataset", "ratio", "seed", "steps", "eval_every", "eval_episodes", "targets", "device"):
        assert key in cfg
    for pkg in ("torch", "torchrl", "transformers", "peft"):
        assert cfg["versions"][pkg]
    src = cfg["source"]  # the suite runs from a checkout: the commit that ran, and whether it was changed
    assert src is None or (len(src["git_commit"]) == 40 and isinstance(src["dirty"], bool)), src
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


def test_resume_without_results_json_reads_config_yaml(data_root, lamo, tmp_path):
    """A kill between the first checkpoint and the first results.json left no results.json: the
    run still resumes, from the config.yaml written at its start, like an unbroken run."""
    full = lamo.main(SMOKE + ["--out", str(tmp_path / "full"), "--seed", "2"])
    lamo.main(SMOKE + ["--out", str(tmp_path / "part"), "--seed", "2", "--stop-after", "2"])
    (tmp_path / "part" / "results.json").unlink()
    resumed = lamo.main(["--resume", str(tmp_path / "part"), "--no-progress"])
    assert resumed["finished"] and resumed["config"]["seed"] == 2
    assert resumed["train_log"][-1] == full["train_log"][-1] and resumed["score"] == full["score"]
    (tmp_path / "part" / "results.json").unlink()
    (tmp_path / "part" / "config.yaml").write_text(": not yaml [")
    with pytest.raises(UsageError, match="cannot read the run's config"):
        lamo.main(["--resume", str(tmp_path / "part")])


def test_baselines_smoke(data_root, tmp_path):
    dt = load_example("offline_dt").main(SMOKE + ["--out", str(tmp_path / "dt")])
    _check_schema(dt, tmp_path / "dt", "torchrl-dt")
    bc = load_example("offline_bc").main(SMOKE + ["--out", str(tmp_path / "bc")])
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
    with pytest.raises(UsageError, match="known tasks"):
        lamo.main(SMOKE + ["--env", "pendulum", "--out", str(tmp_path / "a")])
    with pytest.raises(UsageError, match="--preset nonsense"):
        lamo.main(["--preset", "nonsense", "--out", str(tmp_path / "b")])
    with pytest.raises((ValueError, OSError), match="[Bb]ackbone"):
        lamo.main(SMOKE + ["--backbone", "no-such-model-xyz", "--out", str(tmp_path / "c")])
    with pytest.raises(UsageError, match="targets"):
        lamo.main(SMOKE + ["--targets", "36OO;1800", "--out", str(tmp_path / "d")])
    with pytest.raises(UsageError, match="tokenizer"):
        lamo.main(SMOKE + ["--lm-weight", "0.1", "--out", str(tmp_path / "e")])
    with pytest.raises(SystemExit):  # argparse: --finetune has choices
        lamo.main(SMOKE + ["--finetune", "partial", "--out", str(tmp_path / "f")])
    # an existing finished run is refused, --overwrite replaces it
    out = tmp_path / "done"
    lamo.main(SMOKE + ["--out", str(out), "--steps", "3"])
    with pytest.raises(RunExistsError, match="--overwrite"):
        lamo.main(SMOKE + ["--out", str(out), "--steps", "3"])
    assert lamo.main(SMOKE + ["--out", str(out), "--steps", "3", "--overwrite"])["finished"]
    # resume takes the run's own config
    with pytest.raises(UsageError, match="own saved config"):
        lamo.main(["--resume", str(out), "--lr", "1e-3"])
    with pytest.raises(RunExistsError, match="finished"):
        lamo.main(["--resume", str(out)])


def test_saved_config_reproduces_the_run(data_root, lamo, tmp_path):
    """config.yaml holds the run's config; --config FILE replays it (same losses, evals, score)."""
    first = lamo.main(SMOKE + ["--out", str(tmp_path / "a"), "--seed", "2", "--lr", "3e-3"])
    text = (tmp_path / "a" / "config.yaml").read_text()
    assert "lr: 0.003" in text and "seed: 2" in text
    again = lamo.main(["--config", str(tmp_path / "a" / "config.yaml"), "--out", str(tmp_path / "b"),
                       "--threads", "1", "--no-progress"])
    assert again["train_log"] == first["train_log"] and again["score"] == first["score"]
    assert {k: v for k, v in again["config"].items() if k not in ("out", "config", "versions", "source", "hardware")} == \
        {k: v for k, v in first["config"].items() if k not in ("out", "config", "versions", "source", "hardware")}


def test_csv_and_tensorboard_loggers(data_root, lamo, tmp_path):
    lamo.main(SMOKE + ["--out", str(tmp_path / "csv"), "--logger", "csv"])
    scalars = {p.name for p in (tmp_path / "csv" / "logs").rglob("*.csv")}
    assert {"train/loss_action.csv", "train/lr.csv", "train/grad_norm.csv"} <= \
        {f"{p.parent.name}/{p.name}" for p in (tmp_path / "csv" / "logs").rglob("*.csv")}, scalars
    assert any(p.name.startswith("target_") for p in (tmp_path / "csv" / "logs").rglob("*.csv"))
    rows = next((tmp_path / "csv" / "logs").rglob("loss_action.csv")).read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3, 4, 5, 6]
    pytest.importorskip("tensorboard")
    lamo.main(SMOKE + ["--out", str(tmp_path / "tb"), "--logger", "tensorboard"])
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb" / "logs").rglob("*"))


def _toy_trainer(tmp_path, model, x, evaluate, resume=False, steps=10):
    opt = make_optimizer(model.parameters(), 1e-2, 0.0)
    trainer = OfflineTrainer(run=RunDir(tmp_path / "r", resume=resume), model=model, optimizer=opt,
                             scheduler=warmup_constant(opt, 1), evaluate=evaluate, header=lambda: {"config": {}},
                             schedule=TrainSchedule(steps=steps, eval_every=5), options=StepOptions(batch_size=8),
                             progress=False)
    if resume:
        trainer.resume()
    return trainer


def test_sigint_inside_a_step_saves_that_step(tmp_path):
    """A real SIGINT in the middle of step 3 lets the step finish, checkpoints step 4 and raises
    TrainingInterrupted (exit code 130); the weights on disk are the model's."""
    import signal

    model = torch.nn.Linear(3, 1)
    x = torch.randn(8, 3)
    ev = lambda r: [{"target_return": 1.0, "normalized_score": 0.0, "mean_return": 0.0, "std_return": 0.0,
                     "episodes": []}]  # noqa: E731
    trainer = _toy_trainer(tmp_path, model, x, ev)
    with pytest.raises(TrainingInterrupted) as info:
        for step in trainer.steps():
            loss = model(x).pow(2).mean()
            if step == 3:
                signal.raise_signal(signal.SIGINT)
            trainer.update({"loss_action": loss})
    assert info.value.exit_code == 130 and "--resume" in str(info.value)
    trainer.run.close()
    weights, state = RunDir(tmp_path / "r", resume=True).load_checkpoint()
    assert state["step"] == 4
    torch.testing.assert_close(weights["weight"], model.weight.detach())
    with pytest.raises(RunExistsError, match="--resume"):
        RunDir(tmp_path / "r")


def test_interrupted_evaluation_is_redone_on_resume(tmp_path):
    import signal

    model = torch.nn.Linear(3, 1)
    x = torch.randn(8, 3)
    calls = []

    def evaluate(round_index):
        calls.append(round_index)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGTERM)  # during the step-5 evaluation: stops at once
        return [{"target_return": 1.0, "normalized_score": float(round_index * 5), "mean_return": 0.0,
                 "std_return": 0.0, "episodes": []}]

    def run_once(resume):
        trainer = _toy_trainer(tmp_path, model, x, evaluate, resume=resume)
        try:
            for _ in trainer.steps():
                trainer.update({"loss_action": model(x).pow(2).mean()})
            return trainer.finish()
        finally:
            trainer.run.close()

    with pytest.raises(TrainingInterrupted) as info:
        run_once(False)
    assert info.value.exit_code == 143
    first = json.loads((tmp_path / "r" / "results.json").read_text())
    assert first["finished"] is False and first["train"]["steps"] == 5 and first["evals"] == []
    second = run_once(True)
    assert second["finished"] and [e["step"] for e in second["evals"]] == [5, 10] and calls == [1, 1, 2]
    assert second["score"] == 10.0


def test_update_is_required_in_each_step(tmp_path):
    model = torch.nn.Linear(3, 1)
    trainer = _toy_trainer(tmp_path, model, None, lambda r: [])
    with pytest.raises(RuntimeError, match="update"):
        for _ in trainer.steps():
            pass


def test_bf16_precision_trains_and_is_recorded(data_root, lamo, tmp_path):
    from torchrl_lamo._utils.precision import resolve_precision

    try:
        resolve_precision("bf16", torch.device("cpu"))
    except ValueError:
        pytest.skip("this CPU has no native bf16")
    res = lamo.main(SMOKE + ["--out", str(tmp_path / "bf16"), "--precision", "bf16"])
    assert res["finished"] and res["train"]["autocast_dtype"] == "bfloat16"
    assert all(isinstance(r["loss_action"], float) and r["loss_action"] > 0 for r in res["train_log"])


def test_results_record_the_corpus_actually_used(data_root, lamo, tmp_path):
    """--lm-source auto resolves to a real corpus; results.json names it (source, blocks, tokens,
    hash), not "auto". SmolLM2 (1 block) has the tokenizer the language term needs."""
    res = lamo.main(SMOKE + ["--out", str(tmp_path / "lm"), "--backbone", "smollm2-135m", "--pretrained",
                             "--n-layers", "1", "--lm-weight", "0.1", "--lm-source", "auto", "--lm-block-len", "32",
                             "--lm-max-blocks", "16", "--lm-batch-size", "1", "--steps", "3", "--eval-every", "3"])
    corpus = json.loads((tmp_path / "lm" / "results.json").read_text())["corpus"]
    assert corpus["source"] in ("wikitext", "python-docs", "pydoc") and corpus["source"] != "auto"
    assert corpus["num_blocks"] == 16 and corpus["block_len"] == 32 and len(corpus["sha256"]) >= 16
    assert res["config"]["lm_source"] == "auto"  # what was asked stays in the config
    assert all(r["language_ce"] > 0 for r in res["train_log"])


def test_ablations_are_one_flag_away(data_root, lamo, tmp_path):
    from torchrl_lamo.trainer.config import parse_config

    from torchrl_lamo.trainer.config import UsageError

    for name, values in lamo.ABLATIONS.items():
        argv = ["--preset", "smoke", "--ablation", name]
        if values.get("lm_weight", 0) > 0 or values.get("pretrained"):
            # the smoke preset's random gpt2-tiny has no tokenizer and no pre-trained weights: an ablation
            # that needs either is refused before any work, in one line
            with pytest.raises(UsageError, match="tokenizer|without pre-trained weights"):
                parse_config(lamo.Config, lamo.PRESETS, argv, ablations=lamo.ABLATIONS)
            continue
        cfg = parse_config(lamo.Config, lamo.PRESETS, argv, ablations=lamo.ABLATIONS)
        assert cfg.ablation == name and all(getattr(cfg, k) == v for k, v in values.items()), name
        assert cfg.steps == lamo.PRESETS["smoke"]["steps"]  # the budget stays the preset's
    # explicit flags win over the ablation
    cfg = parse_config(lamo.Config, lamo.PRESETS, ["--preset", "smoke", "--ablation", "full", "--finetune", "lora"],
                       ablations=lamo.ABLATIONS)
    assert cfg.finetune == "lora" and cfg.ablation == "full"
    base = lamo.main(SMOKE + ["--out", str(tmp_path / "base"), "--steps", "3", "--eval-every", "3"])
    full = lamo.main(SMOKE + ["--out", str(tmp_path / "full"), "--steps", "3", "--eval-every", "3",
                              "--ablation", "full"])
    assert full["params"]["backbone_trainable"] == full["params"]["backbone_total"] > base["params"]["backbone_trainable"]
    assert full["config"]["ablation"] == "full" and "LaMo (full)" in full["config"]["name"]


def test_heldout_language_ce_is_tracked_and_exact(data_root, lamo, tmp_path):
    """--lm-heldout-blocks: the LM's CE on held-out blocks at each evaluation, in results.json,
    the logger and curve.png. With the LM frozen (--finetune frozen, lambda 0) the LM never
    changes, so the value must equal the plain pre-trained LM's CE on those blocks."""
    from torchrl_lamo import load_backbone, load_tokenizer
    from torchrl_lamo.datasets import LanguageCorpus

    args = ["--backbone", "smollm2-135m", "--pretrained", "--n-layers", "1", "--finetune", "frozen",
            "--lm-weight", "0", "--lm-heldout-blocks", "3", "--lm-source", "pydoc", "--lm-block-len", "32",
            "--lm-batch-size", "2", "--steps", "4", "--eval-every", "2"]
    res = lamo.main(SMOKE + ["--out", str(tmp_path / "held")] + args)
    extra = res["extra_evals"]
    assert [e["step"] for e in extra] == [2, 4]
    corpus = LanguageCorpus(load_tokenizer("smollm2-135m"), source="pydoc", block_len=32, heldout_blocks=3)
    lm = load_backbone("smollm2-135m", n_layers=1).eval()
    with torch.no_grad():
        ref = (float(lm.language_loss(corpus.heldout[:2])) * 2 + float(lm.language_loss(corpus.heldout[2:]))) / 3
    for e in extra:
        assert e["heldout_language_ce"] == pytest.approx(ref, rel=1e-5)
    assert next((tmp_path / "held" / "logs").rglob("heldout_language_ce.csv")).read_text().count("\n") == 2
    assert res["corpus"]["heldout_blocks"] == 3
    assert res["heldout_language_ce_dtype"] == "torch.float32"  # fp32 smoke run: nothing stored in bf16


def test_a_run_does_not_depend_on_whether_its_data_existed(lamo, tmp_path, monkeypatch):
    """Generating a missing dataset draws from the global RNG (the behaviour policy's init); the
    run that generated it and a later run that finds it must train identically."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    args = SMOKE + ["--generate-transitions", "300", "--steps", "3", "--eval-every", "3"]
    first = lamo.main(args + ["--out", str(tmp_path / "a")])
    again = lamo.main(args + ["--out", str(tmp_path / "b")])
    assert first["dataset"]["generated_this_run"] and not again["dataset"]["generated_this_run"]
    assert again["train_log"] == first["train_log"] and again["score"] == first["score"]


def test_source_revision_names_the_commit_and_any_change(tmp_path):
    """results.json's config.source: the checkout's commit, dirty once its package code changes,
    None outside a checkout."""
    import subprocess

    from torchrl_lamo._utils.runtime import source_revision

    assert source_revision(tmp_path) is None  # not a checkout
    (tmp_path / "torchrl_lamo").mkdir()
    (tmp_path / "torchrl_lamo" / "a.py").write_text("x = 1\n")

    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    git("add", "-A")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "t")
    head = git("rev-parse", "HEAD").strip()
    assert source_revision(tmp_path) == {"git_commit": head, "dirty": False, "checkout": str(tmp_path)}
    (tmp_path / "notes.txt").write_text("not code\n")  # untracked, outside the code: still clean
    assert source_revision(tmp_path)["dirty"] is False
    (tmp_path / "torchrl_lamo" / "b.py").write_text("y = 1\n")  # a new module, not yet committed
    assert source_revision(tmp_path)["dirty"] is True
    (tmp_path / "torchrl_lamo" / "b.py").unlink()
    (tmp_path / "torchrl_lamo" / "a.py").write_text("x = 2\n")
    assert source_revision(tmp_path)["dirty"] is True
