"""LaMo's parts composed with TorchRL's own: the plain network in TensorDictModule /
ProbabilisticActor, the actor inside TorchRL's DTLoss and OnlineDTLoss, the stochastic head in
an exploring collector, LaMoLoss on any TensorDict module, one backbone per actor, and a
trained actor rebuilt from its run folder (LaMoActor.from_run)."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhDelta
from torchrl.objectives import DTLoss, OnlineDTLoss

from torchrl_lamo import (
    BackboneConfig,
    LaMoActor,
    LaMoConfig,
    LaMoInferenceWrapper,
    LaMoLoss,
    LaMoNetwork,
    load_backbone,
    make_probabilistic_actor,
)

ROOT = Path(__file__).resolve().parents[1]
K = 4
IN_KEYS = ["return_to_go", "observation", "action", "timestep", "mask"]


def config(**kw) -> LaMoConfig:
    return LaMoConfig(obs_dim=11, act_dim=3, backbone="gpt2-tiny", pretrained=False, seed=0, **kw)


def batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(2, K, dtype=torch.bool)
    mask[0, 0] = False
    return TensorDict(
        observation=torch.randn(2, K, 11, generator=g), action=torch.rand(2, K, 3, generator=g) * 1.8 - 0.9,
        return_to_go=torch.rand(2, K, 1, generator=g), timestep=torch.arange(K).expand(2, K).clone(), mask=mask,
        batch_size=[2, K])


def lora_b(module) -> torch.Tensor:
    return module.backbone.lm.transformer.h[0].attn.c_attn.lora_B["default"].weight


def frozen_w(module) -> torch.Tensor:
    return module.backbone.lm.transformer.h[0].mlp.c_fc.weight


def step_and_check(net, loss_module, total):
    """One optimiser step over the loss's parameters, as TorchRL's DT scripts build it: the LoRA
    weights move, the frozen LM weights stay."""
    lora0, frozen0 = lora_b(net).detach().clone(), frozen_w(net).detach().clone()
    assert torch.isfinite(total)
    params = {id(p): p for p in loss_module.parameters()}.values()  # tied LM weights once
    opt = torch.optim.Adam(params, lr=1e-2)
    total.backward()
    opt.step()
    assert not torch.equal(lora_b(net), lora0), "LoRA weights did not move"
    assert torch.equal(frozen_w(net), frozen0), "a frozen LM weight moved"


# ---------------------------------------------------------------- the plain network
def test_network_is_the_actor_as_a_tensor_module():
    """Same seed, same parameter names and values as the actor; tensors in, tensors out; a
    LaMoActor checkpoint loads into it."""
    actor, net = LaMoActor(config()).eval(), LaMoNetwork(config()).eval()
    assert not hasattr(net, "in_keys")
    sa, sn = actor.state_dict(), net.state_dict()
    assert list(sa) == list(sn) and all(torch.equal(sa[k], sn[k]) for k in sa)
    td = batch()
    with torch.no_grad():
        out = net(*(td[k] for k in IN_KEYS))
        torch.testing.assert_close(out, actor(td.clone())["action_pred"], rtol=0, atol=0)
        wrapped = TensorDictModule(net, in_keys=IN_KEYS, out_keys=["action_pred"])
        torch.testing.assert_close(wrapped(td.clone())["action_pred"], out, rtol=0, atol=0)
    other = LaMoNetwork(LaMoConfig(obs_dim=11, act_dim=3, backbone="gpt2-tiny", pretrained=False, seed=5))
    other.load_trainable_state_dict(actor.trainable_state_dict())
    for n, t in actor.trainable_state_dict().items():
        assert torch.equal(other.state_dict()[n], t)


def test_stochastic_head_keeps_the_deterministic_weights():
    """The log-std head is built last: a seed gives the deterministic actor's weights for every
    other part, and loc is the deterministic prediction; scale lies in ODT's range."""
    det, sto = LaMoActor(config()).eval(), LaMoActor(config(stochastic=True)).eval()
    sd, ss = det.state_dict(), sto.state_dict()
    assert set(ss) - set(sd) and all(k.startswith("action_log_std.") for k in set(ss) - set(sd))
    assert all(torch.equal(sd[k], ss[k]) for k in sd)
    assert sto.out_keys == ["loc", "scale"] and det.out_keys == ["action_pred"]
    td = batch()
    with torch.no_grad():
        out = sto(td.clone())
        torch.testing.assert_close(out["loc"], det(td.clone())["action_pred"], rtol=0, atol=0)
    scale = out["scale"][td["mask"]]
    assert (scale >= torch.exp(torch.tensor(-5.0)) - 1e-6).all() and (scale <= torch.exp(torch.tensor(2.0))).all()
    # A deterministic actor's weights start a stochastic one (a fresh log-std head only).
    fresh = LaMoActor(LaMoConfig(obs_dim=11, act_dim=3, backbone="gpt2-tiny", pretrained=False, seed=3,
                                 stochastic=True))
    missing, unexpected = fresh.load_state_dict(det.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("action_log_std.") for k in missing)
    with pytest.raises(ValueError, match="continuous"):
        config(stochastic=True, action_space="discrete")


# ---------------------------------------------------------------- TorchRL's own DT losses
def test_actor_in_torchrl_dtloss():
    """LaMoActor as it is, inside TorchRL's DTLoss (functionalised by TorchRL)."""
    actor = LaMoActor(config())
    loss = DTLoss(actor)
    loss.set_keys(action_pred="action_pred")
    step_and_check(actor, loss, loss(batch())["loss"])


def test_network_in_torchrl_dtloss_as_in_torchrl_dt_script():
    """The plain network wrapped the way TorchRL's decision_transformer utils wrap DTActor:
    TensorDictModule -> ProbabilisticActor(TanhDelta)."""
    net = LaMoNetwork(config())
    policy = ProbabilisticActor(TensorDictModule(net, in_keys=IN_KEYS, out_keys=["param"]), in_keys=["param"],
                                out_keys=["action_pred"], spec=Bounded(-1.0, 1.0, (3,)), distribution_class=TanhDelta,
                                distribution_kwargs={"low": -1.0, "high": 1.0})
    loss = DTLoss(policy)
    loss.set_keys(action_pred="action_pred")
    step_and_check(net, loss, loss(batch())["loss"])


def test_stochastic_actor_in_torchrl_online_dtloss():
    """The stochastic head in its ProbabilisticActor (TanhNormal), inside TorchRL's OnlineDTLoss
    (target entropy from the action spec, learned temperature)."""
    actor = LaMoActor(config(stochastic=True))
    policy = make_probabilistic_actor(actor, spec=Bounded(-1.0, 1.0, (3,)), action_key="action")
    loss = OnlineDTLoss(policy, alpha_init=0.1)
    out = loss(batch())
    total = out["loss_log_likelihood"] + out["loss_entropy"] + out["loss_alpha"]
    alpha0 = loss.log_alpha.detach().clone()
    step_and_check(actor, loss, total)
    assert not torch.equal(loss.log_alpha.detach(), alpha0)
    assert torch.isfinite(out["entropy"])


def test_make_probabilistic_actor_refuses_a_deterministic_network():
    with pytest.raises(ValueError, match="stochastic=True"):
        make_probabilistic_actor(LaMoActor(config()))


# ---------------------------------------------------------------- LaMoLoss on any TD module
def test_lamoloss_takes_any_module_that_writes_the_prediction():
    actor = LaMoActor(config()).eval()
    wrapped = TensorDictModule(LaMoNetwork(config()).eval(), in_keys=IN_KEYS, out_keys=["action_pred"])
    td = batch()
    ref = LaMoLoss(actor)(td.clone())["loss_action"]
    torch.testing.assert_close(LaMoLoss(wrapped)(td.clone())["loss_action"], ref, rtol=0, atol=0)
    # A stochastic actor trains on its deterministic action.
    sto = make_probabilistic_actor(LaMoActor(config(stochastic=True)).eval())
    assert torch.isfinite(LaMoLoss(sto)(td.clone())["loss_action"])
    other = TensorDictModule(LaMoNetwork(config()), in_keys=IN_KEYS, out_keys=["pred"])
    with pytest.raises(KeyError, match="set_keys"):
        LaMoLoss(other)(td.clone())
    loss = LaMoLoss(other)
    loss.set_keys(action_pred="pred")
    assert torch.isfinite(loss(td.clone())["loss_action"])
    bc = TensorDictModule(torch.nn.Linear(11, 3), in_keys=["observation"], out_keys=["action_pred"])
    assert torch.isfinite(LaMoLoss(bc)(td.clone())["loss_action"])
    with pytest.raises(ValueError, match="LaMo network"):
        LaMoLoss(bc, lm_weight=0.1)
    with pytest.raises(ValueError, match="LaMoActor"):
        LaMoLoss(wrapped, alignment_weight=0.1, alignment_centers=torch.randn(4, 64))


# ---------------------------------------------------------------- one backbone per actor
def test_a_backbone_in_use_is_refused():
    backbone = load_backbone(BackboneConfig(name="gpt2-tiny", pretrained=False, seed=0))
    first = LaMoActor(config(), backbone=backbone)
    with pytest.raises(ValueError, match="already used by another LaMo actor"):
        LaMoActor(config(), backbone=backbone)
    with pytest.raises(ValueError, match="already used"):
        LaMoNetwork(config(), backbone=backbone)
    twin = copy.deepcopy(first)  # the copy owns its copied backbone
    assert twin.backbone is not first.backbone
    with pytest.raises(ValueError, match="already used"):
        LaMoActor(config(), backbone=twin.backbone)
    # A backbone nobody uses yet is adapted as before.
    fresh = load_backbone(BackboneConfig(name="gpt2-tiny", pretrained=False, seed=0))
    assert LaMoActor(config(), backbone=fresh).backbone is fresh


# ---------------------------------------------------------------- exploring collector
def hopper_env(n, wrapper):
    env = TransformedEnv(SerialEnv(n, lambda: GymEnv("Hopper-v5")), wrapper.env_transforms(max_steps=6))
    env.set_seed(0)
    return env


def collect_actions(policy, torch_seed: int, exploration: ExplorationType) -> torch.Tensor:
    wrapper = LaMoInferenceWrapper(policy, context_len=K, target_return=3600.0, return_scale=1000.0,
                                   action_low=-1.0, action_high=1.0)
    env = hopper_env(2, wrapper)
    torch.manual_seed(torch_seed)
    collector = Collector(env, wrapper, frames_per_batch=12, total_frames=12, exploration_type=exploration)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    return data["action"]


@pytest.fixture(scope="module")
def stochastic_policy():
    return make_probabilistic_actor(LaMoActor(config(stochastic=True)).eval())


def test_collector_explores_with_the_stochastic_head(stochastic_policy):
    """Under RANDOM (what a collector explores with) the actions depend on the sampling seed;
    under DETERMINISTIC they do not, and they are the mean network's."""
    r0 = collect_actions(stochastic_policy, 0, ExplorationType.RANDOM)
    r1 = collect_actions(stochastic_policy, 1, ExplorationType.RANDOM)
    d0 = collect_actions(stochastic_policy, 0, ExplorationType.DETERMINISTIC)
    d1 = collect_actions(stochastic_policy, 1, ExplorationType.DETERMINISTIC)
    assert r0.shape == (2, 6, 3) and not torch.allclose(r0, r1)
    torch.testing.assert_close(d0, d1, rtol=0, atol=0)
    assert not torch.allclose(r0, d0)


def test_a_deterministic_actor_is_deterministic_in_every_mode():
    actor = LaMoActor(config()).eval()
    r0 = collect_actions(actor, 0, ExplorationType.RANDOM)
    r1 = collect_actions(actor, 1, ExplorationType.RANDOM)
    d0 = collect_actions(actor, 0, ExplorationType.DETERMINISTIC)
    torch.testing.assert_close(r0, r1, rtol=0, atol=0)
    torch.testing.assert_close(r0, d0, rtol=0, atol=0)


def test_wrapper_gradients_only_where_they_must_be_off(stochastic_policy):
    """The policy call follows the caller's grad mode (a sampled action has a graph when grad is
    on); the context carried to the next step never holds one."""
    wrapper = LaMoInferenceWrapper(stochastic_policy, context_len=K, target_return=3600.0, return_scale=1000.0)
    td = TensorDict(observation=torch.randn(2, 11), episode_reward=torch.zeros(2, 1),
                    step_count=torch.zeros(2, 1, dtype=torch.int64), batch_size=[2])
    td.update(wrapper.context_spec().expand(2).zero())
    with set_exploration_type(ExplorationType.RANDOM):
        out = wrapper(td.clone())
    assert out["action"].requires_grad
    assert not any(t.requires_grad for t in out["next", "lamo_context"].values(True, True))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        assert not wrapper(td.clone())["action"].requires_grad


# ---------------------------------------------------------------- a trained actor from its run folder
@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, session_root) -> Path:
    out = tmp_path_factory.mktemp("compose") / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "examples/offline_lamo.py", "--preset", "smoke", "--generate-transitions",
                           "5000", "--threads", "1", "--no-progress", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return out


@pytest.mark.slow
def test_from_run_rebuilds_the_evaluated_actor(smoke_run):
    from safetensors.torch import load_file

    rebuilt = LaMoActor.from_run(smoke_run)
    assert not rebuilt.training
    # What the trainer built (examples/offline_lamo.py, smoke preset), with the checkpoint loaded.
    cfg = json.loads((smoke_run / "results.json").read_text())["config"]
    manual = LaMoActor(LaMoConfig(obs_dim=11, act_dim=3, backbone=cfg["backbone"], pretrained=cfg["pretrained"],
                                  n_layers=cfg["n_layers"], finetune=cfg["finetune"], lora_rank=cfg["lora_rank"],
                                  lora_alpha=cfg["lora_alpha"], lora_dropout=cfg["lora_dropout"],
                                  mlp_embedding=cfg["mlp_embedding"], max_ep_len=1000, seed=cfg["seed"],
                                  language_attn_dropout=cfg["lm_attn_dropout"]))
    manual.load_trainable_state_dict(load_file(str(smoke_run / "checkpoint.safetensors")))
    manual.eval()
    sm, sr = manual.state_dict(), rebuilt.state_dict()
    assert list(sm) == list(sr) and all(torch.equal(sm[k], sr[k]) for k in sm)
    td = batch(3)
    with torch.no_grad():
        torch.testing.assert_close(rebuilt(td.clone())["action_pred"], manual(td.clone())["action_pred"],
                                   rtol=0, atol=0)
    # The trained weights differ from a fresh actor's (the comparison can fail).
    fresh = dict(LaMoActor(manual.config).trainable_state_dict())
    assert any(not torch.equal(fresh[k], t) for k, t in rebuilt.trainable_state_dict().items())


@pytest.mark.slow
def test_wrong_calls_on_a_run_folder_point_to_from_run(smoke_run, tmp_path):
    with pytest.raises(ValueError, match=r"LaMoActor\.from_run\(") as err:
        LaMoActor.from_pretrained(str(smoke_run), obs_dim=11, act_dim=3)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="from_run"):
        LaMoActor.from_pretrained(str(smoke_run))
    # A run of another script: one line, naming it.
    other = tmp_path / "bc-run"
    other.mkdir()
    results = json.loads((smoke_run / "results.json").read_text())
    (other / "results.json").write_text(json.dumps({**results, "algorithm": "bc"}))
    with pytest.raises(ValueError, match="another script.*'bc'") as err:
        LaMoActor.from_run(other)
    assert "\n" not in str(err.value)
    with pytest.raises(FileNotFoundError, match="not a folder"):
        LaMoActor.from_run(tmp_path / "nothing")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "results.json").write_text(json.dumps(results))
    with pytest.raises(FileNotFoundError, match="checkpoint.safetensors"):
        LaMoActor.from_run(tmp_path / "half")


def test_evaluation_takes_the_mean_action_even_inside_an_exploring_context():
    """The evaluator's protocol is deterministic: a stochastic policy evaluated from inside
    ``ExplorationType.RANDOM`` (where an online trainer's collector runs) gives the episodes it
    gives outside any exploration context."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_lamo import make_probabilistic_actor
    from torchrl_lamo.evaluation import Evaluator

    policy = make_probabilistic_actor(LaMoActor(config(stochastic=True)))
    ev = Evaluator("hopper", targets=[3600.0], episodes=2, context_len=4, max_episode_steps=20, seed=0)
    try:
        plain = ev.evaluate(policy)[0]["episodes"]
        with set_exploration_type(ExplorationType.RANDOM):
            exploring = ev.evaluate(policy)[0]["episodes"]
    finally:
        ev.close()
    assert [e["return"] for e in exploring] == [e["return"] for e in plain]
    assert [e["length"] for e in exploring] == [e["length"] for e in plain]
