"""examples/online_lamo.py's baselines (issue 27 item 3): LaMo w/o pre-training and TorchRL's own
online DT fine-tuned by the same online loop.

Fast: a bad --policy / ablation / ODT flag is one line before any work. Slow (in-process runs on
the tiny hopper dataset of conftest's ``data_root``): each policy runs the smoke preset end to end
and its results.json names it; TorchRL's OnlineDTActor's weights move in the online phase; a run
of it stopped in the online phase and resumed equals the unbroken run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import load_example  # noqa: E402

SMOKE = ["--preset", "smoke", "--threads", "1", "--no-progress"]
# The pre-trained LM and its random-init twin: SmolLM2-135M's first block (the offline GGUF file).
LM = ["--backbone", "smollm2-135m", "--n-layers", "1"]
POLICIES = {
    "lamo": LM + ["--pretrained"],
    "lamo-no-pretrain": LM + ["--ablation", "no-pretrain"],
    "torchrl-odt": ["--policy", "torchrl-odt"],
}


@pytest.fixture(scope="module")
def online():
    return load_example("online_lamo")


def _weights(out: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(out / "checkpoint.safetensors"))


# ---------------------------------------------------------------- fast
@pytest.mark.parametrize("args, words", [
    (["--policy", "odt"], ["--policy", "odt", "lamo", "torchrl-odt"]),
    (["--ablation", "frozen"], ["--ablation frozen", "no-pretrain"]),
    (["--policy", "torchrl-odt", "--ablation", "no-pretrain"], ["--ablation no-pretrain", "drop --ablation"]),
    (["--policy", "torchrl-odt", "--init-from", "/nonexistent/run"], ["--init-from", "--offline-steps"]),
    (["--policy", "torchrl-odt", "--lm-weight", "0.1"], ["--lm-weight 0.1", "no language"]),
    (["--policy", "torchrl-odt", "--odt-n-embd", "30", "--odt-n-head", "4"], ["--odt-n-embd 30", "--odt-n-head 4"]),
    (["--policy", "torchrl-odt", "--odt-dropout", "1.0"], ["--odt-dropout 1.0", "[0, 1)"]),
    (["--policy", "torchrl-odt", "--context-len", "400"], ["--context-len 400", "1024 positions"]),
])
def test_bad_choices_are_one_line(online, args, words, capsys, tmp_path):
    from torchrl_lamo.trainer.config import cli

    with pytest.raises(SystemExit) as exc:
        cli(online.main, SMOKE + args + ["--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2, err
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "run").exists()  # refused before any work


def test_the_record_names_what_runs(online, tmp_path):
    """The name comes from the model that is built: a LaMo actor on a random-init LM is
    lamo-no-pretrain whatever flag asked for it; a run folder's own config decides with --init-from."""
    from torchrl_lamo.trainer.config import parse_config

    def name(args):
        return online.policy_name(parse_config(online.Config, online.PRESETS, SMOKE + args,
                                               ablations=online.ABLATIONS))

    assert name(LM + ["--pretrained"]) == "lamo"
    assert name(LM + ["--ablation", "no-pretrain"]) == name(LM + ["--no-pretrained"]) == "lamo-no-pretrain"
    assert name([]) == "lamo-no-pretrain"  # the smoke preset's gpt2-tiny has no pre-trained weights
    assert name(["--policy", "torchrl-odt"]) == "torchrl-odt"
    run = tmp_path / "off"
    run.mkdir()
    (run / "results.json").write_text(json.dumps({"config": {"pretrained": True}}))
    cfg = parse_config(online.Config, online.PRESETS, SMOKE + ["--no-pretrained"], ablations=online.ABLATIONS)
    cfg.init_from = str(run)  # (validation of the folder itself: tests/test_online.py)
    assert online.policy_name(cfg) == "lamo"


# ---------------------------------------------------------------- slow: the same loop for every policy
@pytest.mark.slow
@pytest.mark.parametrize("policy", sorted(POLICIES))
def test_each_policy_runs_the_smoke_preset(data_root, online, policy, tmp_path):
    out = tmp_path / policy
    res = online.main(SMOKE + POLICIES[policy] + ["--out", str(out)])
    on_disk = json.loads((out / "results.json").read_text())  # strict JSON
    assert on_disk["finished"] and on_disk["policy"] == res["policy"] == policy
    assert on_disk["algorithm"] == ("online-torchrl-odt" if policy == "torchrl-odt" else "online-lamo")
    assert on_disk["config"]["policy"] == ("torchrl-odt" if policy == "torchrl-odt" else "lamo")
    if policy != "torchrl-odt":
        assert on_disk["config"]["pretrained"] is (policy == "lamo")
        assert on_disk["config"]["backbone"] == "smollm2-135m" and on_disk["config"]["finetune"] == "lora"
    # the same online protocol for all: 3 rollouts of 40 env steps, evaluations at 0, 80, 120
    assert on_disk["offline"]["steps"] == 4 and isinstance(on_disk["offline"]["score"], float)
    on = on_disk["online"]
    assert on["env_steps"] == 120 and on["rollouts"] == 3 and on["online_trajectories_added"] >= 6
    assert [s["online_env_steps"] for s in on["scores"]] == [0, 80, 120]
    assert on["final_score"] == on["scores"][-1]["score"]
    assert [r["step"] for r in on_disk["train_log"]] == list(range(1, 11))
    assert all(torch.isfinite(torch.tensor(r["loss_log_likelihood"])) for r in on_disk["train_log"])


@pytest.mark.slow
def test_lamo_with_and_without_pretraining_have_the_same_trainable_parts(data_root, online, tmp_path):
    """Same architecture and LoRA settings: the checkpoints hold the same tensors (names, shapes),
    and their parameter counts agree; only the LM's weights were loaded or not."""
    runs = {p: online.main(SMOKE + POLICIES[p] + ["--out", str(tmp_path / p), "--stop-after", "1"])
            for p in ("lamo", "lamo-no-pretrain")}
    assert runs["lamo"]["params"] == runs["lamo-no-pretrain"]["params"]
    a, b = _weights(tmp_path / "lamo"), _weights(tmp_path / "lamo-no-pretrain")
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}
    assert any("lora" in k for k in a)


@pytest.fixture(scope="module")
def odt_unbroken(data_root, online, tmp_path_factory):
    out = tmp_path_factory.mktemp("odt") / "unbroken"
    res = online.main(SMOKE + POLICIES["torchrl-odt"] + ["--out", str(out)])
    assert res["finished"]
    return out


@pytest.mark.slow
def test_odt_weights_move_in_the_online_phase(data_root, online, odt_unbroken, tmp_path):
    """The weights at the end of the offline phase (a run stopped there: 4 steps) differ from the
    final ones (6 online updates later), every tensor of the actor is in the checkpoint (all
    trainable), and they are finite."""
    off = tmp_path / "offline-end"
    res = online.main(SMOKE + POLICIES["torchrl-odt"] + ["--out", str(off), "--stop-after", "4"])
    assert res["finished"] is False and res["train"]["steps"] == 4
    a, b = _weights(off), _weights(odt_unbroken)
    assert a.keys() == b.keys() and sum(v.numel() for v in b.values()) == res["params"]["trainable"]
    assert any("transformer" in k for k in b) and all(torch.isfinite(v).all() for v in b.values())
    moved = [k for k in a if not torch.equal(a[k], b[k])]
    assert any("transformer.transformer.h.0" in k for k in moved), moved  # the GPT-2 block itself
    assert any("action_layer_mean" in k for k in moved) and any("action_layer_logstd" in k for k in moved)


@pytest.mark.slow
def test_odt_stopped_in_the_online_phase_then_resumed_equals_the_unbroken_run(data_root, online, odt_unbroken,
                                                                              tmp_path):
    out = tmp_path / "part"
    part = online.main(SMOKE + POLICIES["torchrl-odt"] + ["--out", str(out), "--stop-after", "7"])
    assert part["finished"] is False and part["online"]["rollouts"] == 2  # inside the online phase
    got = online.main(["--resume", str(out), "--threads", "1", "--no-progress"])
    ref = json.loads((odt_unbroken / "results.json").read_text())
    assert got["finished"] and got["policy"] == "torchrl-odt"
    assert got["train_log"] == ref["train_log"]
    assert got["offline"] == ref["offline"]
    assert got["online"]["scores"] == ref["online"]["scores"]
    assert got["online"]["episode_returns"] == ref["online"]["episode_returns"]
    a, b = _weights(out), _weights(odt_unbroken)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
