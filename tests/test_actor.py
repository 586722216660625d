"""LaMoActor: token layout, causality, padding, training modes, parameter counts."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_lamo import LaMoActor, LaMoConfig, LaMoLoss

OBS, ACT = 5, 3


def make_batch(B=3, K=6, obs=OBS, act=ACT, pad=None):
    td = TensorDict(
        observation=torch.randn(B, K, obs),
        action=torch.rand(B, K, act) * 2 - 1,
        return_to_go=torch.rand(B, K, 1),
        timestep=torch.arange(10, 10 + K).expand(B, K).clone(),
        mask=torch.ones(B, K, dtype=torch.bool),
        batch_size=[B, K],
    )
    if pad:
        td["mask"][:, :pad] = False
    return td


def actor(backbone="gpt2-tiny", **kw):
    kw.setdefault("pretrained", False)
    kw.setdefault("seed", 0)
    return LaMoActor.from_pretrained(backbone, obs_dim=OBS, act_dim=ACT, **kw)


@pytest.mark.parametrize("backbone", ["gpt2-tiny", "llama-tiny"])
@pytest.mark.parametrize("mlp", [True, False])
def test_action_at_t_ignores_everything_after_state_t(backbone, mlp):
    model = actor(backbone, mlp_embedding=mlp).eval()
    td = make_batch()
    base = model(td.clone())["action_pred"]
    t = 2
    changed = td.clone()
    changed["action"][:, t:] = torch.randn_like(changed["action"][:, t:])  # a_t and later
    changed["observation"][:, t + 1 :] += 5.0
    changed["return_to_go"][:, t + 1 :] -= 3.0
    changed["timestep"][:, t + 1 :] += 7
    out = model(changed)["action_pred"]
    torch.testing.assert_close(out[:, : t + 1], base[:, : t + 1], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out[:, t + 1 :], base[:, t + 1 :])
    # ...and it does depend on the present state and the past action.
    earlier = td.clone()
    earlier["action"][:, t - 1] += 1.0
    assert not torch.allclose(model(earlier)["action_pred"][:, t], base[:, t])


@pytest.mark.parametrize("backbone", ["gpt2-tiny", "llama-tiny"])
def test_left_padding_does_not_change_valid_outputs(backbone):
    model = actor(backbone).eval()
    short = make_batch(K=4)
    pad = 3
    padded = make_batch(K=4 + pad)
    for key in ("observation", "action", "return_to_go", "timestep"):
        padded[key][:, pad:] = short[key]
        padded[key][:, :pad] = padded[key][:, :pad] * 100  # garbage under the mask
    padded["mask"][:, :pad] = False
    out_short = model(short)["action_pred"]
    out_padded = model(padded)["action_pred"]
    torch.testing.assert_close(out_padded[:, pad:], out_short, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(out_padded).all() and (out_padded[:, :pad] == 0).all()


def test_padded_batch_gives_finite_gradients():
    model = actor().train()
    td = make_batch(pad=4)
    loss = LaMoLoss(model)(td)["loss_action"]
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_token_layout_and_timestep_embedding():
    """The action is read at the state token; timestep embeddings are added after the LN."""
    model = actor().eval()
    seen = {}
    model.backbone.forward_embeds = (lambda f: lambda x, m: seen.update(x=x, m=m) or f(x, m))(
        model.backbone.forward_embeds
    )
    td = make_batch(B=1, K=3, pad=1)
    model(td)
    x, m = seen["x"], seen["m"]
    assert x.shape == (1, 9, model.backbone.hidden_size)
    assert m.tolist() == [[0, 0, 0, 1, 1, 1, 1, 1, 1]]
    R = model.embed_return(td["return_to_go"][0, 1])
    expect = model.embed_ln(R) + model.embed_timestep(td["timestep"][0, 1])
    torch.testing.assert_close(x[0, 3], expect)  # token 3 = return-to-go of step 1
    S = model.embed_state(td["observation"][0, 1])
    torch.testing.assert_close(x[0, 4], model.embed_ln(S) + model.embed_timestep(td["timestep"][0, 1]))


def _step(model, loss_fn, td, lm_ids=None, steps=1):
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2, weight_decay=0.0)
    for _ in range(steps):
        if lm_ids is not None:
            td = td.clone()
            td.set_non_tensor("language_input_ids", lm_ids)
        out = loss_fn(td)
        total = out["loss_action"] + out["loss_language"]
        opt.zero_grad()
        total.backward()
        opt.step()


@pytest.mark.parametrize("backbone", ["gpt2-tiny", "llama-tiny"])
def test_lora_mode_trains_only_adapters_and_lamo_layers(backbone):
    model = actor(backbone)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    lm_ids = torch.randint(0, 1024, (2, 16))
    # B starts at zero, so A only receives a gradient from step 2 on: take two steps.
    _step(model, LaMoLoss(model, lm_weight=0.5), make_batch(), lm_ids, steps=2)
    after = dict(model.named_parameters())
    moved = {n for n in before if not torch.equal(before[n], after[n])}
    for n, p in model.named_parameters():
        if n.startswith("backbone.") and "lora_" not in n and not (backbone == "gpt2-tiny" and "c_attn" in n and n.endswith("bias")):
            assert n not in moved, f"frozen weight {n} moved"
    assert any("lora_A" in n for n in moved) and any("lora_B" in n for n in moved)
    assert all(n in moved for n in before if "lora_" in n)
    for prefix in ("embed_return", "embed_state", "embed_action", "embed_ln", "embed_timestep", "action_head"):
        assert any(n.startswith(prefix) for n in moved), prefix


def test_frozen_mode_keeps_backbone_fixed_full_mode_moves_it():
    frozen = actor(finetune="frozen")
    before = {n: p.detach().clone() for n, p in frozen.backbone.named_parameters()}
    _step(frozen, LaMoLoss(frozen), make_batch())
    assert all(torch.equal(before[n], p) for n, p in frozen.backbone.named_parameters())
    assert frozen.parameter_counts()["backbone_trainable"] == 0

    full = actor(finetune="full")
    before = {n: p.detach().clone() for n, p in full.backbone.named_parameters()}
    _step(full, LaMoLoss(full, lm_weight=1.0), make_batch(), torch.randint(0, 1024, (2, 16)))
    moved = [n for n, p in full.backbone.named_parameters() if not torch.equal(before[n], p)]
    # Every backbone tensor trains in full mode (wpe only gets gradient from the LM path).
    assert len(moved) == len(before), set(before) - set(moved)


def test_parameter_counts_gpt2_small_shape():
    model = LaMoActor.from_pretrained("gpt2", pretrained=False, obs_dim=11, act_dim=3, seed=0)
    counts = model.parameter_counts()
    assert counts["backbone_trainable"] == 884_736 + 27_648
    assert 3.4e6 < counts["trainable"] < 4.2e6  # paper: ~3.5M trainable on MuJoCo
    assert counts["total"] == counts["backbone_total"] + counts["trainable"] - counts["backbone_trainable"]


def test_trainable_state_dict_roundtrip_through_safetensors(tmp_path):
    from safetensors.torch import load_file, save_file

    a, b = actor(seed=0), actor(seed=0)  # same frozen backbone, as with pre-trained weights
    with torch.no_grad():
        for p in b.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p))
    sd = a.trainable_state_dict()
    assert all("lora_" in k or not k.startswith("backbone.") or k.endswith("bias") for k in sd)
    save_file(sd, tmp_path / "w.safetensors")
    b.load_trainable_state_dict(load_file(tmp_path / "w.safetensors"))
    td = make_batch()
    a.eval(), b.eval()
    torch.testing.assert_close(a(td.clone())["action_pred"], b(td.clone())["action_pred"])
    with pytest.raises(KeyError, match="same backbone"):
        actor(finetune="full").load_trainable_state_dict(sd)


def test_custom_keys():
    """Renamed keys read the same inputs: the output equals the default-key actor's on the same data."""
    model = actor(observation=("obs", "state"), action_pred="pred").eval()
    reference = actor().eval()  # same seed, same weights
    td = make_batch()
    expect = reference(td.clone())["action_pred"]
    td["obs", "state"] = td.pop("observation")
    torch.testing.assert_close(model(td)["pred"], expect)
    assert ("obs", "state") in model.in_keys and model.out_keys == ["pred"]
    with pytest.raises(KeyError, match="settable keys"):
        model.set_keys(reward="r")


def test_extra_batch_dims_and_missing_mask():
    """Leading batch dims are flattened and a missing mask means every step is valid: the values
    equal the flat batch with an all-True mask, element for element."""
    model = actor().eval()
    flat = make_batch(B=6)
    expect = model(flat.clone())["action_pred"]
    td = flat.clone().reshape(2, 3, 6)  # [2, 3, K]
    del td["mask"]
    out = model(td)["action_pred"]
    assert out.shape == (2, 3, 6, ACT)
    torch.testing.assert_close(out.reshape(6, 6, ACT), expect)


def test_wrong_dims_and_options_raise():
    model = actor()
    td = make_batch(obs=OBS + 1)
    with pytest.raises(ValueError, match="obs_dim=5"):
        model(td)
    with pytest.raises(ValueError, match="act_dim=3"):
        model(make_batch(act=ACT + 2))
    with pytest.raises(ValueError, match="finetune"):
        LaMoConfig(obs_dim=3, act_dim=1, finetune="prefix")
    with pytest.raises(ValueError, match="positive integer"):
        LaMoConfig(obs_dim=0, act_dim=1)
    with pytest.raises(ValueError, match="only meaningful"):
        LaMoConfig(obs_dim=3, act_dim=1, finetune="full", lora_target_modules=("c_attn",))
