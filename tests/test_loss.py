"""LaMoLoss: the masked action term, the language term and their wiring."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from torchrl_lamo import LaMoActor, LaMoLoss


def batch(B=4, K=5):
    td = TensorDict(
        observation=torch.randn(B, K, 4),
        action=torch.randn(B, K, 2),
        return_to_go=torch.randn(B, K, 1),
        timestep=torch.arange(K).expand(B, K).clone(),
        mask=torch.ones(B, K, dtype=torch.bool),
        batch_size=[B, K],
    )
    td["mask"][0, :3] = False
    td["mask"][2, :1] = False
    return td


@pytest.fixture
def model():
    return LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=4, act_dim=2, seed=0).eval()


def test_is_a_torchrl_loss_module_with_loss_entries(model):
    loss = LaMoLoss(model, lm_weight=0.1)
    assert isinstance(loss, LossModule)
    td = batch()
    td.set_non_tensor("language_input_ids", torch.randint(0, 1024, (2, 12)))
    out = loss(td)
    assert set(out.keys()) == {"loss_action", "loss_language", "language_ce"}
    assert not out["language_ce"].requires_grad
    torch.testing.assert_close(out["loss_language"].detach(), 0.1 * out["language_ce"])


def test_action_loss_is_masked_mse(model):
    td = batch()
    out = LaMoLoss(model)(td)
    pred = model(td.clone())["action_pred"]
    m = td["mask"]
    expect = ((pred - td["action"])[m] ** 2).mean()
    torch.testing.assert_close(out["loss_action"], expect)
    # Changing targets under the mask changes nothing.
    td2 = td.clone()
    td2["action"][~m] = 1e3
    torch.testing.assert_close(LaMoLoss(model)(td2)["loss_action"], expect)
    assert "action_pred" not in td.keys()  # the caller's batch is not modified


def test_language_term_equals_backbone_language_loss(model):
    ids = torch.randint(0, 1024, (2, 20))
    out = LaMoLoss(model, lm_weight=1.0, language_batches=iter([ids]))(batch())
    torch.testing.assert_close(out["loss_language"], model.backbone.language_loss(ids))


def test_zero_weight_runs_no_language_forward(model, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("language forward ran with lm_weight=0")

    monkeypatch.setattr(model.backbone, "language_loss", boom)
    out = LaMoLoss(model, lm_weight=0.0)(batch())
    assert out["loss_language"].item() == 0.0


def test_language_batches_are_drawn_per_call(model):
    blocks = [torch.randint(0, 1024, (1, 10)) for _ in range(2)]
    loss = LaMoLoss(model, lm_weight=1.0, language_batches=blocks)
    a, b = loss(batch())["language_ce"], loss(batch())["language_ce"]
    assert a != b
    with pytest.raises(RuntimeError, match="exhausted"):
        loss(batch())


def test_bad_loss_inputs(model):
    with pytest.raises(RuntimeError, match="language_batches"):
        LaMoLoss(model, lm_weight=0.1)(batch())
    with pytest.raises(ValueError, match=">= 0"):
        LaMoLoss(model, lm_weight=-1)
    with pytest.raises(TypeError, match="LaMoActor"):
        LaMoLoss(torch.nn.Linear(2, 2))


def test_set_keys(model):
    """The action target can live under another key than the actor's action input:
    the loss must read its target there (non-zero data, so the assertion can fail)."""
    loss = LaMoLoss(model)
    loss.set_keys(action_target="expert_action")
    td = batch()
    td["expert_action"] = torch.randn_like(td["action"]) * 3
    out = loss(td)["loss_action"]
    pred = model(td.clone())["action_pred"]
    m = td["mask"]
    torch.testing.assert_close(out, ((pred - td["expert_action"])[m] ** 2).mean())
    assert not torch.allclose(out, LaMoLoss(model)(td)["loss_action"])
    assert "expert_action" in loss.in_keys


def test_default_keys_is_an_instance():
    assert isinstance(LaMoLoss.default_keys, LaMoLoss._AcceptedKeys)


def test_tensordict_keys_renamed_everywhere(model):
    """torchrl's ``tensordict_keys_test``: rename every key of the actor and of the loss,
    move the data there; the losses equal those under the default keys."""
    ids = torch.randint(0, 1024, (2, 12))
    td = batch()
    td.set_non_tensor("language_input_ids", ids)
    ref = LaMoLoss(model, lm_weight=0.5)(td)
    actor_keys = {"return_to_go": ("ctx", "rtg"), "observation": ("ctx", "obs"), "action": ("ctx", "act"),
                  "timestep": "t", "mask": "valid", "action_pred": "pred"}
    loss_keys = {"action_target": "target_act", "action_pred": "pred", "mask": "valid",
                 "language_input_ids": ("lang", "ids")}
    renamed = TensorDict(batch_size=td.batch_size)
    for old, new in [("return_to_go", ("ctx", "rtg")), ("observation", ("ctx", "obs")),
                     ("action", ("ctx", "act")), ("timestep", "t"), ("mask", "valid")]:
        renamed.set(new, td.get(old))
    renamed.set("target_act", td.get("action"))
    renamed.set_non_tensor(("lang", "ids"), ids)
    model.set_keys(**actor_keys)
    try:
        loss = LaMoLoss(model, lm_weight=0.5)
        loss.set_keys(**loss_keys)
        out = loss(renamed)
        for k in ("loss_action", "loss_language", "language_ce"):
            torch.testing.assert_close(out[k], ref[k])
        assert set(map(str, loss.in_keys)) >= {str(("ctx", "rtg")), "target_act", "valid", str(("lang", "ids"))}
    finally:
        model.set_keys(**LaMoActor.default_keys)


def test_call_with_keyword_tensors(model):
    """``@dispatch``: the loss runs on plain tensors and returns its out_keys in order."""
    td = batch()
    ids = torch.randint(0, 1024, (2, 12))
    td.set_non_tensor("language_input_ids", ids)
    loss = LaMoLoss(model, lm_weight=0.1)
    ref = loss(td)
    loss_action, loss_language, ce = loss(
        return_to_go=td["return_to_go"], observation=td["observation"], action=td["action"],
        timestep=td["timestep"], mask=td["mask"], language_input_ids=ids)
    torch.testing.assert_close(loss_action, ref["loss_action"])
    torch.testing.assert_close(loss_language, ref["loss_language"])
    torch.testing.assert_close(ce, ref["language_ce"])


def test_state_dict_round_trip(model):
    loss = LaMoLoss(model)
    sd = loss.state_dict()
    other = LaMoLoss(LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=4, act_dim=2, seed=5).eval())
    other.load_state_dict(sd)
    td = batch()
    torch.testing.assert_close(other(td)["loss_action"], loss(td)["loss_action"])
