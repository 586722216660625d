"""``torchrl_lamo._utils.precision``: the ``--precision`` choice and bf16 autocast numerics.

The capability check (:func:`cpu_bf16_support`) is mocked to play CPUs with and without
AMX-BF16 / AVX512-BF16; the bf16 arithmetic itself is never mocked.
"""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from torchrl_lamo._utils import precision as P

NO_BF16 = {"amx_bf16": False, "avx512_bf16": False, "avx512_core": True, "source": "mock"}
AMX = {"amx_bf16": True, "avx512_bf16": True, "avx512_core": True, "source": "mock"}
AVX512_BF16_ONLY = {"amx_bf16": False, "avx512_bf16": True, "avx512_core": True, "source": "mock"}

# bf16 keeps 8 significant bits (relative step 2^-8 = 0.4%); the tiny model's loss is a mean
# over ~70 squared errors and a CE over 30 tokens, so its rounding mostly averages out.
# Measured here (AMX-BF16 Xeon, torch 2.13): relative loss difference 1.7e-3, flat-gradient
# cosine 0.99999 (worst single parameter 0.99997). The bounds leave ~6x / ~75x margin.
LOSS_RTOL = 1e-2
GRAD_COSINE_MIN = 0.999


def _mock_caps(monkeypatch, caps):
    monkeypatch.setattr(P, "cpu_bf16_support", lambda: dict(caps))


# --------------------------------------------------------------------------- resolution
def test_choices_are_what_the_config_field_accepts():
    """The precision choices the resolver knows are exactly the config field's Literal choices."""
    import typing

    from torchrl_lamo.trainer.config import BaseConfig

    hint = typing.get_type_hints(BaseConfig)["precision"]
    assert set(typing.get_args(hint)) == set(P.PRECISION_CHOICES)


def test_cpu_bf16_support_agrees_with_proc_cpuinfo():
    """The probe's answer against the kernel's own flag list (the reference), where Linux has one."""
    P.cpu_bf16_support.cache_clear()
    caps = P.cpu_bf16_support()
    assert {"amx_bf16", "avx512_bf16", "avx512_core", "source"} <= set(caps)
    try:
        flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    except (OSError, StopIteration):
        pytest.skip("no /proc/cpuinfo flags here")
    assert caps["avx512_bf16"] == ("avx512_bf16" in flags)
    assert caps["amx_bf16"] == ("amx_bf16" in flags)
    assert caps["avx512_core"] == all(f in flags for f in ("avx512f", "avx512bw", "avx512vl", "avx512dq"))


@pytest.mark.parametrize("caps", [AMX, AVX512_BF16_ONLY])
def test_auto_picks_bf16_on_a_cpu_with_native_bf16(monkeypatch, caps):
    _mock_caps(monkeypatch, caps)
    assert P.resolve_precision("auto", torch.device("cpu")) is torch.bfloat16
    assert P.resolve_precision("auto", "cpu") is torch.bfloat16
    assert P.resolve_precision("bf16", "cpu") is torch.bfloat16
    assert P.resolve_precision("fp32", "cpu") is None


def test_auto_picks_fp32_on_a_cpu_without_bf16(monkeypatch):
    _mock_caps(monkeypatch, NO_BF16)
    assert P.resolve_precision("auto", torch.device("cpu")) is None
    assert P.resolve_precision("fp32", torch.device("cpu")) is None


def test_bf16_on_a_cpu_without_it_is_a_one_line_error(monkeypatch):
    _mock_caps(monkeypatch, NO_BF16)
    with pytest.raises(ValueError) as err:
        P.resolve_precision("bf16", torch.device("cpu"))
    msg = str(err.value)
    assert "\n" not in msg
    assert "--precision bf16" in msg and "--precision fp32" in msg
    assert "AMX-BF16" in msg and "AVX512-BF16" in msg


def test_unknown_precision_lists_the_choices():
    with pytest.raises(ValueError, match="auto, fp32, bf16"):
        P.resolve_precision("fp16", "cpu")


def test_cuda_without_bf16(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda *a, **k: "Old GPU")
    assert P.resolve_precision("auto", "cuda") is None
    with pytest.raises(ValueError, match="--precision fp32"):
        P.resolve_precision("bf16", "cuda")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert P.resolve_precision("auto", "cuda") is torch.bfloat16


def test_autocast_context():
    import contextlib

    assert isinstance(P.autocast(None, "cpu"), contextlib.nullcontext)
    lin = torch.nn.Linear(4, 4)
    with P.autocast(torch.bfloat16, torch.device("cpu")):
        assert torch.is_autocast_enabled("cpu")
        assert lin(torch.randn(2, 4)).dtype is torch.bfloat16
    assert lin.weight.dtype is torch.float32  # master weights stay fp32
    assert P.precision_name(None) == "fp32" and P.precision_name(torch.bfloat16) == "bf16"


def test_cpu_autocast_fp32_ops_are_as_documented():
    """What the module docstring says about which loss ops autocast keeps in fp32 on CPU."""
    import torch.nn.functional as F

    pred = torch.randn(8, 4)
    with P.autocast(torch.bfloat16, "cpu"):
        p = torch.nn.Linear(4, 4)(pred)
        assert p.dtype is torch.bfloat16
        assert F.mse_loss(p, torch.randn(8, 4)).dtype is torch.float32
        assert F.cross_entropy(p, torch.zeros(8, dtype=torch.long)).dtype is torch.float32
        # hand-written MSE with the target cast to the prediction's dtype stays bf16
        assert (p - torch.randn(8, 4).to(p.dtype)).pow(2).sum().dtype is torch.bfloat16
        assert (p.float() - torch.randn(8, 4)).pow(2).sum().dtype is torch.float32


# --------------------------------------------------------------------------- numerics
def _batch(B=4, K=6, obs=5, act=3):
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        observation=torch.randn(B, K, obs, generator=g),
        action=torch.rand(B, K, act, generator=g) * 2 - 1,
        return_to_go=torch.rand(B, K, 1, generator=g),
        timestep=torch.arange(3, 3 + K).expand(B, K).clone(),
        mask=torch.ones(B, K, dtype=torch.bool),
        batch_size=[B, K],
    )
    td["mask"][0, :2] = False
    return td


def _loss_and_grads(model, loss_fn, td, dtype):
    model.zero_grad(set_to_none=True)
    with P.autocast(dtype, "cpu"):
        out = loss_fn(td)
    # the loss terms in fp32, as callers should (LaMoLoss's action term is bf16 under CPU autocast)
    loss = out["loss_action"].float() + out["loss_language"].float()
    loss.backward()
    grads = {n: (None if p.grad is None else p.grad.detach().clone()) for n, p in model.named_parameters()}
    return loss.detach(), out["loss_action"].dtype, grads


def test_bf16_autocast_matches_fp32_loss_and_grads():
    from torchrl_lamo import LaMoActor, LaMoLoss

    model = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=5, act_dim=3, pretrained=False, seed=0).eval()
    # LoRA B starts at zero, which zeroes LoRA A's gradient; perturb it so every trainable
    # parameter gets a non-trivial gradient to compare.
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0.0, 0.02, generator=torch.Generator().manual_seed(1))
    ids = torch.randint(0, model.backbone.lm.config.vocab_size, (2, 16), generator=torch.Generator().manual_seed(2))
    loss_fn = LaMoLoss(model, lm_weight=0.1, language_batches=itertools.repeat(ids))
    td = _batch()

    loss32, dtype32, g32 = _loss_and_grads(model, loss_fn, td, None)
    try:
        loss16, dtype16, g16 = _loss_and_grads(model, loss_fn, td, torch.bfloat16)
    except RuntimeError as err:  # only a CPU without bf16 *and* a failing CPU autocast may skip
        caps = P.cpu_bf16_support()
        if not (caps["amx_bf16"] or caps["avx512_bf16"]):
            pytest.skip(f"no native bf16 on this CPU and CPU autocast failed: {err}")
        raise

    assert dtype32 is torch.float32
    rel = abs(loss16.item() - loss32.item()) / abs(loss32.item())
    assert rel < LOSS_RTOL, (loss32.item(), loss16.item(), rel)

    # the same parameters get gradients; frozen ones stay None under both
    assert {n for n, g in g32.items() if g is None} == {n for n, g in g16.items() if g is None}
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert frozen and all(g32[n] is None for n in frozen)
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert trainable and all(g32[n] is not None and g16[n] is not None for n in trainable)
    assert all(g16[n].dtype is torch.float32 for n in trainable)  # grads land on fp32 master weights
    a = torch.cat([g32[n].flatten() for n in trainable])
    b = torch.cat([g16[n].flatten() for n in trainable])
    cos = torch.nn.functional.cosine_similarity(a, b, dim=0).item()
    assert cos > GRAD_COSINE_MIN, cos
    for p in model.parameters():
        assert p.dtype is torch.float32


# --------------------------------------------------------------------------- frozen weights stored in bf16
# LanguageBackbone.cast_frozen_ stores the frozen matmul weights in bf16 once; autocast casts those same
# fp32 weights to bf16 (round to nearest even) at every call, so the two give the same bf16 operands.
# Measured here (AMX Xeon, torch 2.13): losses and every gradient bitwise equal. The bound below is a
# tight tolerance, not a bf16-vs-fp32 one (that is LOSS_RTOL = 1e-2 above).
STORED_RTOL = 1e-6


def _perturbed_actor(name, finetune, seed=0):
    from torchrl_lamo import LaMoActor

    model = LaMoActor.from_pretrained(name, obs_dim=5, act_dim=3, pretrained=False, finetune=finetune, seed=seed)
    with torch.no_grad():  # LoRA B starts at zero (zero LoRA-A grads); perturb it
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0.0, 0.02, generator=torch.Generator().manual_seed(1))
    return model


def _train_step(model, td, ids, dtype, seed=5):
    """One seeded bf16 step in train mode (dropout on): loss, grads by name."""
    from torchrl_lamo import LaMoLoss

    model.train()
    model.zero_grad(set_to_none=True)
    loss_fn = LaMoLoss(model, lm_weight=0.1, language_batches=itertools.repeat(ids))
    torch.manual_seed(seed)  # the same dropout masks in both models
    with P.autocast(dtype, "cpu"):
        out = loss_fn(td)
    loss = out["loss_action"].float() + out["loss_language"].float()
    loss.backward()
    return loss.detach(), {n: (None if p.grad is None else p.grad.clone()) for n, p in model.named_parameters()}


def _needs_bf16():
    caps = P.cpu_bf16_support()
    if not (caps["amx_bf16"] or caps["avx512_bf16"]):
        pytest.skip("bf16 numerics need a CPU with native bf16 (AMX-BF16 / AVX512-BF16)")


@pytest.mark.parametrize("name,finetune", [("gpt2-tiny", "lora"), ("llama-tiny", "lora"), ("gpt2-tiny", "frozen")])
def test_frozen_weights_stored_in_bf16_equal_autocast_only(name, finetune):
    import copy

    _needs_bf16()
    ref = _perturbed_actor(name, finetune)
    cast = copy.deepcopy(ref).cast_frozen_(torch.bfloat16)
    ids = torch.randint(0, 1024, (2, 16), generator=torch.Generator().manual_seed(2))
    td = _batch()

    # which weights are bf16: exactly the frozen matmul weights of the LM blocks
    bf16 = {n for n, p in cast.named_parameters() if p.dtype is torch.bfloat16}
    assert bf16 and all(not p.requires_grad for n, p in cast.named_parameters() if n in bf16)
    assert all((".mlp." in n or "attn" in n or "_proj" in n) and n.endswith(("weight", "bias")) for n in bf16)
    for n, p in cast.named_parameters():
        if p.requires_grad or any(k in n for k in ("wte", "wpe", "embed_tokens", "lm_head", "ln_", "norm")):
            assert p.dtype is torch.float32, n  # master weights, embeddings, tied head, norms
    assert cast.backbone.frozen_dtype is torch.bfloat16 and ref.backbone.frozen_dtype is None
    frozen_before = {n: p.detach().clone() for n, p in cast.named_parameters() if not p.requires_grad}

    loss_ref, g_ref = _train_step(ref, td, ids, torch.bfloat16)
    loss_cast, g_cast = _train_step(cast, td, ids, torch.bfloat16)
    assert abs(loss_cast.item() - loss_ref.item()) <= STORED_RTOL * abs(loss_ref.item()), (loss_ref, loss_cast)
    assert {n for n, g in g_ref.items() if g is not None} == {n for n, g in g_cast.items() if g is not None}
    for n, g in g_ref.items():
        if g is not None:
            assert g_cast[n].dtype is torch.float32
            torch.testing.assert_close(g_cast[n], g, rtol=STORED_RTOL, atol=1e-9, msg=n)

    # an AdamW step moves the trainable fp32 weights only; the bf16 ones stay as they were
    opt = torch.optim.AdamW([p for p in cast.parameters() if p.requires_grad], lr=1e-2, weight_decay=0.1)
    opt.step()
    for n, p in cast.named_parameters():
        if n in frozen_before:
            assert p.dtype is frozen_before[n].dtype and torch.equal(p, frozen_before[n]), n


def test_cast_frozen_changes_nothing_in_full_finetune_or_fp32():
    from torchrl_lamo import LaMoActor

    full = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=5, act_dim=3, pretrained=False, finetune="full", seed=0)
    assert full.backbone.cast_frozen_(torch.bfloat16) == 0  # the LM's weights are master weights
    lora = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=5, act_dim=3, pretrained=False, seed=0)
    assert lora.backbone.cast_frozen_(None) == 0  # an fp32 run
    for m in (full, lora):
        assert all(p.dtype is torch.float32 for p in m.parameters()) and m.backbone.frozen_dtype is None
    # fp32 forward of the untouched actor equals a fresh one (nothing global changed)
    fresh = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=5, act_dim=3, pretrained=False, seed=0).eval()
    td = _batch()
    lora.eval()
    with torch.no_grad():
        assert torch.equal(lora(td.clone())["action_pred"], fresh(td.clone())["action_pred"])
    lora.backbone.cast_frozen_(torch.bfloat16)
    with pytest.raises(ValueError, match="build a new backbone"):
        lora.backbone.set_finetune_mode("full")


def test_bf16_stored_backbone_runs_outside_autocast():
    """Held-out language CE and plain calls in an fp32 context enter bf16 autocast themselves."""
    import copy

    _needs_bf16()
    ref = _perturbed_actor("gpt2-tiny", "lora").eval()
    cast = copy.deepcopy(ref).cast_frozen_(torch.bfloat16)
    td = _batch()
    ids = torch.randint(0, 1024, (2, 16), generator=torch.Generator().manual_seed(2))
    x = torch.randn(2, 9, ref.backbone.hidden_size, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        # the LM blocks: outside autocast == autocast-only, in the input's dtype
        outside = cast.backbone.forward_embeds(x)
        with P.autocast(torch.bfloat16, "cpu"):
            inside = ref.backbone.forward_embeds(x)
        assert outside.dtype is torch.float32
        torch.testing.assert_close(outside, inside.to(outside.dtype), rtol=STORED_RTOL, atol=1e-9)
        # the whole actor in an fp32 context: fp32 out, within bf16 rounding of the fp32 actor
        pred = cast(td.clone())["action_pred"]
        assert pred.dtype is torch.float32
        torch.testing.assert_close(pred, ref(td.clone())["action_pred"], rtol=0.05, atol=0.02)
        ce_out = cast.backbone.language_loss(ids)
        with P.autocast(torch.bfloat16, "cpu"):
            ce_in = ref.backbone.language_loss(ids)
        assert ce_out.dtype is torch.float32 and ce_out.item() == pytest.approx(ce_in.item(), rel=STORED_RTOL)


def test_offline_lamo_bf16_stores_frozen_weights_and_resumes(data_root, tmp_path, monkeypatch):
    """The example casts under bf16 only; the losses equal an autocast-only run's; a resumed run
    (checkpoint = trainable fp32 weights) equals the unbroken one."""
    import sys
    from pathlib import Path

    _needs_bf16()
    sys.path.insert(0, str(Path(__file__).parent))
    from _tiny_minari import load_example

    from torchrl_lamo import LaMoActor

    lamo = load_example("offline_lamo")
    smoke = ["--preset", "smoke", "--threads", "1", "--no-progress", "--seed", "1"]
    calls = []
    real = LaMoActor.cast_frozen_
    monkeypatch.setattr(LaMoActor, "cast_frozen_", lambda self, dtype=torch.bfloat16: calls.append(dtype)
                        or real(self, dtype))
    full = lamo.main(smoke + ["--precision", "bf16", "--out", str(tmp_path / "full")])
    assert calls == [torch.bfloat16]
    part = lamo.main(smoke + ["--precision", "bf16", "--out", str(tmp_path / "part"), "--stop-after", "4"])
    resumed = lamo.main(["--resume", str(tmp_path / "part"), "--threads", "1", "--no-progress"])
    assert part["finished"] is False and resumed["finished"] is True
    assert resumed["train_log"] == full["train_log"]
    assert [e["episodes"] for e in resumed["evals"]] == [e["episodes"] for e in full["evals"]]
    calls.clear()
    fp32 = lamo.main(smoke + ["--precision", "fp32", "--out", str(tmp_path / "fp32")])
    assert calls == [] and fp32["finished"]  # fp32 runs are untouched
    monkeypatch.setattr(LaMoActor, "cast_frozen_", lambda self, dtype=torch.bfloat16: self)  # autocast only
    plain = lamo.main(smoke + ["--precision", "bf16", "--out", str(tmp_path / "plain")])
    assert plain["train_log"] == full["train_log"]  # same losses and grad norms at every step
    assert [e["episodes"] for e in plain["evals"]] == [e["episodes"] for e in full["evals"]]
