"""The benchmark scripts run in a tiny mode and write the documented JSON schema.

No timing is asserted: the figures depend on the machine and its load.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TINY_PEAK = ["--peak-size", "128", "--peak-seconds", "0.05"]


def _machine_ok(m: dict):
    for key in ("date_utc", "cpu_model", "cpu_cores", "versions", "device", "loadavg_start"):
        assert key in m, key
    for pkg in ("torch", "torchrl", "transformers", "peft"):
        assert m["versions"][pkg], pkg


def test_flop_counter_counts_lora_backward_without_frozen_weight_grads():
    common = _load("_common")
    from torchrl_lamo import LaMoActor

    import torch

    actor = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=3, act_dim=2, pretrained=False, seed=0)
    counter = common.ModelFlopCounter(actor)
    bb = actor.backbone
    counter.watch_decoder(bb.decoder, bb.num_layers, bb.hidden_size)
    B, K, d = 2, 4, bb.hidden_size
    with counter.active():
        actor.predict(torch.zeros(B, K, 1), torch.zeros(B, K, 3), torch.zeros(B, K, 2),
                      torch.zeros(B, K, dtype=torch.long), torch.ones(B, K, dtype=torch.bool))
    s = counter.summary()
    n = B * 3 * K
    # every frozen GPT-2 matrix: forward and input-grad, no weight-grad
    frozen = bb.num_layers * 2 * n * (d * 3 * d + d * d + 2 * d * 4 * d)
    assert s["by_kind"]["Conv1D"] == pytest.approx(2 * frozen)
    assert s["attention_forward"] == pytest.approx(bb.num_layers * 4 * B * (3 * K) ** 2 * d)
    assert s["attention_backward"] == pytest.approx(2 * s["attention_forward"])
    # weight grads only for the small trainable parts (embeddings, head, LoRA)
    assert 0 < s["backward_weight_grad"] < 0.5 * s["forward_matmul"]
    counter.remove()


def test_train_speed_tiny(tmp_path):
    ts = _load("train_speed")
    out = tmp_path / "train.json"
    ts.main(["--tiny", "--in-process", "--rows", "lamo-gpt2-lm,dt-paper,torchrl-dt", "--steps", "1", "--warmup", "1",
             "--batch", "4", "--context", "5", "--lm-len", "32", "--reference", "dt-paper",
             "--device", "cpu", "--out", str(out), *TINY_PEAK])
    res = json.loads(out.read_text())
    assert res["benchmark"] == "train_speed" and res["reference"] == "dt-paper"
    _machine_ok(res["machine"])
    assert [r["row"] for r in res["rows"]] == ["lamo-gpt2-lm", "dt-paper", "torchrl-dt"]
    for r in res["rows"]:
        assert "error" not in r, r.get("error")
        for key in ("step_s", "steps_per_s", "samples_per_s", "model_flop_per_step", "executed_flop_per_step",
                    "achieved_model_flops", "matmul_peak_flops", "fraction_of_peak", "fraction_of_peak_cpu_time",
                    "peak_memory_bytes", "params", "time_ratio_to_reference", "loadavg_before"):
            assert key in r, (r["row"], key)
        assert r["model_flop_per_step"]["total"] > 0 and r["peak_memory_bytes"] > 0
        assert len(r["step_times_s"]) == 1
    lm = res["rows"][0]
    assert lm["spec"]["lm_weight"] == 0.1 and lm["spec"]["lm_batch"] == [2, 32]
    # the checkpointed LM head is recomputed: executed > model FLOP
    assert lm["executed_flop_per_step"] > lm["model_flop_per_step"]["total"]
    assert res["rows"][1]["time_ratio_to_reference"] == pytest.approx(1.0)
    assert (tmp_path / "train.md").read_text().startswith("# Training speed")


def test_train_speed_stored_bf16_compile_and_fused_adamw_tiny(tmp_path):
    """The bf16-stored variant (frozen LM weights stored in bf16), --compile and --adamw fused,
    as gpu_check.sh runs them (compile through dynamo's "eager" backend: seconds, not minutes)."""
    from torchrl_lamo._utils.precision import cpu_bf16_support

    caps = cpu_bf16_support()
    if not (caps["amx_bf16"] or caps["avx512_bf16"]):
        pytest.skip("bf16 needs native CPU support")
    ts = _load("train_speed")
    out = tmp_path / "train.json"
    ts.main(["--tiny", "--in-process", "--rows", "lamo-gpt2,lamo-smollm2-shape,dt-paper", "--steps", "1",
             "--warmup", "1", "--batch", "4", "--context", "5", "--precision", "bf16", "--adamw", "fused",
             "--adamw-reps", "1", "--compile", "--compile-backend", "eager", "--device", "cpu", "--out", str(out),
             *TINY_PEAK])
    res = json.loads(out.read_text())
    by = {r["row"]: r for r in res["rows"]}
    for name in ("lamo-gpt2", "lamo-smollm2-shape"):  # LoRA rows: autocast alone, then weights stored in bf16
        r = by[name]
        assert "error" not in r, r.get("error")
        assert r["precisions"] == ["bf16", "bf16-stored"] and r["spec"]["frozen_weights_cast_to_bf16"] > 0
        assert r["by_precision"]["bf16-stored"]["matmul_peak_flops"] == r["by_precision"]["bf16"]["matmul_peak_flops"]
        assert r["bf16_stored"]["vs_bf16_step_speedup"] > 0
        assert r["compile"]["enabled"] and r["compile"]["target"] == "LaMoActor.predict (fullgraph)"
        assert all(d["first_compiled_step_s"] > 0 for d in r["by_precision"].values())
        assert r["adamw"] == "fused" and {"default", "foreach", "fused"} <= set(r["adamw_step_s"])
    assert by["dt-paper"]["precisions"] == ["bf16"]  # full finetune: nothing frozen to store
    assert by["dt-paper"]["compile"]["enabled"]  # the paper's DT runs on the LaMo code path
    md = (tmp_path / "train.md").read_text()
    assert "| lamo-gpt2 | bf16-stored |" in md and "compiled (LaMoActor.predict" in md


def test_smollm2_shape_config_is_the_gguf_one():
    common = _load("_common")
    from torchrl_lamo.modules.backbones import BackboneConfig, _load_config

    from transformers import AutoConfig

    ref = _load_config(BackboneConfig(name="smollm2-135m"))  # read from the GGUF file the wheel ships
    shape = AutoConfig.from_pretrained(common.smollm2_shape_dir())
    for key in ("model_type", "vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                "num_attention_heads", "num_key_value_heads", "head_dim", "hidden_act", "tie_word_embeddings",
                "max_position_embeddings", "attention_bias", "mlp_bias"):
        assert getattr(shape, key) == getattr(ref, key), key
    assert shape.rms_norm_eps == pytest.approx(ref.rms_norm_eps, rel=1e-6)  # GGUF stores it as float32
    assert shape.rope_parameters["rope_theta"] == ref.rope_parameters["rope_theta"]


GPU_CHECK = BENCH / "gpu_check.sh"


def test_gpu_check_without_a_gpu_says_so_in_one_line(tmp_path):
    """No CUDA GPU: one line, exit 3, nothing written (the CPU version is --self-test)."""
    import os
    import subprocess
    results = tmp_path / "results"
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "RESULTS": str(results), "OUT": str(tmp_path)}
    proc = subprocess.run(["bash", str(GPU_CHECK)], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gpu_check: no CUDA GPU here") and "--self-test" in lines[0]
    assert not results.exists() and list(tmp_path.iterdir()) == []


def test_gpu_check_steps_cover_the_issue_and_parse(tmp_path):
    """--dry-run prints the GPU commands; each one must pass its script's own argument check, and
    together they cover issue 11's GPU list."""
    import shlex
    import subprocess

    gpu_results = BENCH / "results" / "gpu"
    existed = gpu_results.exists()
    proc = subprocess.run(["bash", str(GPU_CHECK), "--dry-run"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert gpu_results.exists() == existed  # a dry run writes nothing
    steps = {}
    for line in proc.stdout.splitlines():
        name, cmd = line.removeprefix("=== ").split(":", 1)
        steps[name] = shlex.split(cmd)
    assert list(steps) == ["train_eager", "train_compile", "eval", "eval_graphs", "scores"]
    scripts = {"train_speed.py": _load("train_speed"), "eval_speed.py": _load("eval_speed")}
    for name, argv in steps.items():
        assert argv[0] == "python3" and "--device" in argv and argv[argv.index("--device") + 1] == "cuda" \
            or name == "scores"
        script = Path(argv[1]).name
        if script in scripts:
            res = scripts[script].main(argv[2:] + ["--check-args"])
            assert res["check_args"] is True
            assert res["args"]["out"].startswith("benchmarks/results/gpu/")
    rows = lambda n: steps[n][steps[n].index("--rows") + 1].split(",")  # noqa: E731
    # bf16 + compile, GPT-2 small and SmolLM2 shapes, with and without the language term; fused AdamW
    assert {"lamo-gpt2", "lamo-gpt2-lm", "lamo-smollm2-shape", "lamo-smollm2-shape-lm"} <= set(rows("train_eager"))
    assert {"lamo-gpt2-lm", "lamo-smollm2-shape-lm"} <= set(rows("train_compile"))
    for n in ("train_eager", "train_compile"):
        assert "bf16" in steps[n] and steps[n][steps[n].index("--adamw") + 1] == "fused"
    assert "--compile" in steps["train_compile"] and "--compile" in steps["eval_graphs"]
    assert steps["eval_graphs"][steps["eval_graphs"].index("--compile-mode") + 1] == "reduce-overhead"  # CUDA graphs
    # several short score runs at once on the one GPU
    sc = steps["scores"]
    assert int(sc[sc.index("--max-concurrent") + 1]) >= 2 and "--device cuda" in sc
    assert sc[sc.index("--out-prefix") + 1].startswith("benchmarks/results/gpu/")
    planned = _load("scores").main(sc[2:] + ["--dry-run"])["runs"]  # scores.py's own parser; writes nothing
    assert len(planned) >= 4 and all("--device cuda" in r["command"] for r in planned)


def test_eval_speed_tiny(tmp_path):
    es = _load("eval_speed")
    out = tmp_path / "eval.json"
    es.main(["--backbone", "gpt2-tiny", "--episodes", "1", "--targets", "3600,1800", "--max-steps", "3",
             "--seq-episodes", "1", "--context", "4", "--device", "cpu", "--out", str(out), *TINY_PEAK])
    res = json.loads(out.read_text())
    assert res["benchmark"] == "eval_speed"
    _machine_ok(res["machine"])
    b, s = res["batched"], res["sequential"]
    assert b["n_envs"] == 2 and b["actor_calls"] >= 1 and b["env_steps"] >= 2
    assert s["episodes_run"] == 1 and s["extrapolated"] is True
    # the sequential loop replays the batched episode exactly
    assert s["lengths_equal_batched"] and s["max_abs_return_diff_vs_batched"] < 1e-3
    for key in ("speedup", "matmul_peak_flops", "note"):
        assert key in res
    for d in (b, s):
        for key in ("env_steps_per_s", "model_flops_actor", "fraction_of_peak_actor", "fraction_of_peak_wall"):
            assert d[key] > 0
    assert (tmp_path / "eval.md").exists()


def test_scores_tables_from_cached_runs(tmp_path):
    sc = _load("scores")
    runs = tmp_path / "runs"
    for algo, seed, score in (("lamo", 0, 40.0), ("lamo", 1, 50.0), ("bc", 0, 30.0)):
        d = runs / algo / f"hopper-r0.01-s{seed}"
        d.mkdir(parents=True)
        (d / "results.json").write_text(json.dumps(
            {"finished": True, "score": score, "evals": [{}], "train": {"steps": 10, "wall_time_s": 1.0},
             "config": {"backbone": "x"}, "params": {"total": 1}}))
    prefix = tmp_path / "out" / "scores"
    res = sc.main(["--preset", "cpu", "--tasks", "hopper", "--ratios", "0.01", "--seeds", "0,1",
                   "--algos", "lamo,bc,torchrl-dt", "--runs-dir", str(runs), "--out-prefix", str(prefix),
                   "--dataset", "unused", "--dry-run"])
    assert not prefix.parent.exists()  # a dry run writes nothing (the committed results stay)
    assert {r["status"] for r in res["runs"]} == {"done (cached)", "dry-run"}
    cmd = next(r["command"] for r in res["runs"] if r["algo"] == "torchrl-dt")
    assert "--preset cpu" in cmd and "--ratio 0.01" in cmd and "--dataset unused" in cmd
    res = sc.main(["--preset", "cpu", "--tasks", "hopper", "--ratios", "0.01", "--seeds", "0,1",
                   "--algos", "lamo,bc,torchrl-dt", "--runs-dir", str(runs), "--out-prefix", str(prefix),
                   "--dataset", "unused", "--collect"])
    saved = json.loads(prefix.with_suffix(".json").read_text())
    assert saved["cells"] == res["cells"]
    by = {(c["algo"]): c for c in saved["cells"]}
    assert by["lamo"]["mean"] == pytest.approx(45.0) and by["lamo"]["std"] == pytest.approx(5.0)
    assert by["lamo"]["n_seeds"] == 2 and by["lamo"]["paper"] == 52.0 and by["bc"]["paper"] == 50.0
    statuses = {(r["algo"], r["seed"]): r["status"] for r in saved["runs"]}
    assert statuses[("lamo", 0)] == "done (cached)"
    assert statuses[("torchrl-dt", 0)] == "not run (--collect)"
    md = prefix.with_suffix(".md").read_text()
    assert "45.0 +/- 5.0" in md and "52.0 (LaMo)" in md
    assert prefix.with_suffix(".png").stat().st_size > 0


def test_official_speed_bad_paths_give_one_line_errors(tmp_path):
    """``official_speed.py`` says in one line which of --official-dir / --official-python is wrong
    (no official code or venv needed: the checks run before any worker starts)."""
    osp = _load("official_speed")

    def error(*argv):
        with pytest.raises(SystemExit) as exc:
            osp.main(list(argv))
        msg = str(exc.value)
        assert "\n" not in msg and "Traceback" not in msg
        return msg

    assert error("--official-dir", str(tmp_path), "--official-python", sys.executable).startswith(
        f"--official-dir {tmp_path}:")
    checkout = tmp_path / "lamo"  # looks like the official checkout: the python is checked next
    (checkout / "experiment-d4rl" / "decision_transformer" / "models").mkdir(parents=True)
    (checkout / "experiment-d4rl" / "decision_transformer" / "models" / "decision_transformer.py").write_text("")
    assert "not an executable file" in error("--official-dir", str(checkout),
                                             "--official-python", str(tmp_path / "no-python"))
    fake = tmp_path / "python-without-loralib"
    fake.write_text("#!/bin/sh\necho \"ModuleNotFoundError: No module named 'loralib'\" >&2\nexit 1\n")
    fake.chmod(0o755)
    msg = error("--official-dir", str(checkout), "--official-python", str(fake))
    assert msg.startswith(f"--official-python {fake}: cannot import") and "loralib" in msg
    assert "--official-variants" in error("--official-dir", str(checkout), "--official-python", str(fake),
                                          "--official-variants", "nope")


def test_official_speed_interleaves_and_compares():
    osp = _load("official_speed")
    order = osp.schedule(["no_lm", "runsh", "lm"], [("lm0", "fp32"), ("lm", "fp32")])
    assert [k for k, _ in order] == ["official", "ours", "official", "ours", "official"]
    recs = [{"label": lbl, "wall_s": w, "cpu_s": w, "loss": 0.1, "loadavg": [2.0, 2.0, 2.0]}
            for lbl, w in (("official/no_lm", 20.0), ("official/lm", 40.0), ("ours/lm0/fp32", 5.0),
                           ("ours/lm/fp32", 10.0), ("official/no_lm", 22.0), ("ours/lm0/fp32", 5.0))]
    rows = osp.summarise(recs, threads=2)
    assert rows["official/no_lm"]["step_s"] == pytest.approx(21.0) and rows["ours/lm0/fp32"]["cpu_share"] == 0.5
    r = osp.ratios(rows, ["fp32"])
    assert r["lambda0_vs_official_no_lm/fp32"]["speedup"] == pytest.approx(4.2)
    assert r["lambda0_vs_official_no_lm/fp32"]["meets_target"]
    assert r["lm_vs_official_lm/fp32"]["speedup"] == pytest.approx(4.0)
    assert "lambda0_vs_official_runsh/fp32" not in r  # no runsh row timed


@pytest.mark.parametrize("script", ["scores", "heldout_curves", "online_curves"])
def test_result_scripts_say_a_bad_grid_in_one_line(script, tmp_path):
    """The scripts that build the committed tables: a usage error is one line and exit 2 (the
    traceback only with --debug), like every command of the package."""
    import subprocess

    cmd = [sys.executable, str(BENCH / f"{script}.py"), "--grid", str(tmp_path / "none.yaml")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stderr.strip().splitlines() == [f"error: {tmp_path / 'none.yaml'}: cannot read it (No such file or "
                                             f"directory); pass the path of a GRID.yaml."], r.stderr
    debug = subprocess.run([*cmd, "--debug"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert debug.returncode not in (0, 2) and "Traceback" in debug.stderr, debug.stderr[-2000:]
