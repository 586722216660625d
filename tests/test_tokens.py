"""Configurable token parts: state encoders (MLP, linear, CNN, user modules) and the
discrete action head with its masked cross-entropy, through the actor, loss and wrapper."""

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_lamo import LaMoActor, LaMoConfig, LaMoInferenceWrapper, LaMoLoss
from torchrl_lamo.modules.tokens import AtariCNNEncoder, DiscreteActionEmbedding


def _batch(B, K, obs_shape, act, discrete):
    td = TensorDict(
        observation=torch.randn(B, K, *obs_shape),
        action=torch.randint(0, act, (B, K)) if discrete else torch.randn(B, K, act),
        return_to_go=torch.randn(B, K, 1), timestep=torch.arange(K).expand(B, K).clone(),
        mask=torch.ones(B, K, dtype=torch.bool), batch_size=[B, K])
    td["mask"][0, :2] = False
    return td


def test_discrete_actor_loss_is_masked_cross_entropy_and_trains():
    actor = LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=4, act_dim=6, seed=0,
                                      action_space="discrete").eval()  # no dropout: two passes agree
    assert isinstance(actor.embed_action, DiscreteActionEmbedding)
    td = _batch(3, 5, (4,), 6, True)
    loss = LaMoLoss(actor)
    out = loss(td)
    logits = actor(td.clone())["action_pred"]
    assert logits.shape == (3, 5, 6)
    m = td["mask"]
    torch.testing.assert_close(out["loss_action"], F.cross_entropy(logits[m], td["action"][m]))
    td2 = td.clone()
    td2["action"][~m] = 5 - td2["action"][~m]  # targets under the mask do not count
    torch.testing.assert_close(loss(td2)["loss_action"], out["loss_action"])
    one_hot = td.clone()
    one_hot["action"] = F.one_hot(td["action"], 6).float()  # one-hot targets are read as indices
    torch.testing.assert_close(loss(one_hot)["loss_action"], out["loss_action"])
    opt = torch.optim.AdamW([p for p in actor.parameters() if p.requires_grad], lr=1e-2)
    before = {n: p.detach().clone() for n, p in actor.named_parameters()}
    out["loss_action"].backward()
    opt.step()
    moved = {n for n, p in actor.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert any("lora_B" in n for n in moved) and any(n.startswith("embed_action") for n in moved)
    assert not any("wte" in n or "ln_f" in n for n in moved)  # frozen LM weights stay frozen


def test_cnn_state_encoder_on_frames_is_causal():
    actor = LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=4 * 84 * 84, act_dim=4, seed=0,
                                      obs_shape=(4, 84, 84), state_encoder="cnn", action_space="discrete").eval()
    assert isinstance(actor.embed_state, AtariCNNEncoder)
    frames = torch.randint(0, 256, (2, 3, 4, 84, 84), dtype=torch.uint8)
    td = TensorDict(observation=frames, action=torch.randint(0, 4, (2, 3)), return_to_go=torch.randn(2, 3, 1),
                    timestep=torch.arange(3).expand(2, 3).clone(), batch_size=[2, 3])
    a = actor(td.clone())["action_pred"]
    assert a.shape == (2, 3, 4)
    later = td.clone()
    later["observation"][:, 2] = 255 - later["observation"][:, 2]  # change only the last frame stack
    b = actor(later)["action_pred"]
    torch.testing.assert_close(a[:, :2], b[:, :2])  # earlier steps cannot see it
    assert not torch.allclose(a[:, 2], b[:, 2])
    # uint8 frames are scaled to [0, 1]: the same frames as floats / 255 give the same logits
    as_float = td.clone()
    as_float["observation"] = frames.float() / 255.0
    torch.testing.assert_close(actor(as_float)["action_pred"], a, rtol=1e-4, atol=1e-5)


def test_user_state_encoder_module_is_used():
    enc = torch.nn.Sequential(torch.nn.Linear(4, 64), torch.nn.Tanh())
    actor = LaMoActor(LaMoConfig(obs_dim=4, act_dim=2, backbone="gpt2-tiny", pretrained=False, seed=0),
                      state_encoder=enc)
    assert actor.embed_state is enc
    td = _batch(2, 4, (4,), 2, False)
    LaMoLoss(actor)(td)["loss_action"].backward()
    assert enc[0].weight.grad is not None and enc[0].weight.grad.abs().sum() > 0


def test_bad_token_config():
    with pytest.raises(ValueError, match="state_encoder"):
        LaMoConfig(obs_dim=4, act_dim=2, state_encoder="transformer")
    with pytest.raises(ValueError, match="action_space"):
        LaMoConfig(obs_dim=4, act_dim=2, action_space="hybrid")
    with pytest.raises(ValueError, match="obs_shape"):
        LaMoConfig(obs_dim=5, act_dim=2, obs_shape=(2, 2))
    with pytest.raises(ValueError, match="C, H, W"):
        LaMoActor(LaMoConfig(obs_dim=4, act_dim=2, backbone="gpt2-tiny", pretrained=False, state_encoder="cnn"))


def test_discrete_actor_steps_a_discrete_torchrl_env():
    """CartPole through GymEnv: the wrapper feeds the context, sends one-hot argmax actions and
    keeps the chosen indices in the context."""
    from torchrl.envs import GymEnv, TransformedEnv

    actor = LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=4, act_dim=2, seed=0,
                                      action_space="discrete").eval()
    policy = LaMoInferenceWrapper(actor, context_len=4, target_return=100.0, return_scale=10.0)
    env = TransformedEnv(GymEnv("CartPole-v1"), policy.env_transforms(max_steps=12))
    env.set_seed(0)
    td = env.rollout(12, policy, break_when_any_done=True)
    env.close()
    act = td["action"]
    assert act.shape[-1] == 2 and torch.equal(act.sum(-1), torch.ones(act.shape[:-1]))
    ctx_act = td["next", "lamo_context", "action"][..., -1]
    torch.testing.assert_close(ctx_act, act.argmax(-1))
    # the last context step equals a fresh actor call on that context
    ctx = td["next", "lamo_context"][-1]
    logits = actor(ctx.clone().unsqueeze(0))["action_pred"][0, -1]
    assert int(logits.argmax()) == int(act[-1].argmax())
