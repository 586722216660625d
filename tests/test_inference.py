"""The inference wrapper and composition with TorchRL's env, collector and actor classes."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_lamo import LaMoActor, LaMoInferenceWrapper

K = 4


@pytest.fixture(scope="module")
def actor():
    return LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=11, act_dim=3, seed=0).eval()


def hopper_env(n, wrapper, **kw):
    return TransformedEnv(SerialEnv(n, lambda: GymEnv("Hopper-v5")), wrapper.env_transforms(**kw))


def test_rolling_context_matches_a_direct_computation(actor):
    targets = torch.tensor([3600.0, 1800.0])
    wrapper = LaMoInferenceWrapper(actor, context_len=K, target_return=targets, return_scale=1000.0)
    env = hopper_env(2, wrapper)
    env.set_seed(0)
    T = 7
    td = env.rollout(T, wrapper, break_when_any_done=False)
    obs, act, rew = td["observation"], td["action"], td["next", "reward"][..., 0]
    rtg = (targets[:, None] - torch.cumsum(rew, 1) + rew) / 1000.0  # target minus rewards before t
    for t in range(T):
        lo = max(0, t - K + 1)
        n = t + 1 - lo
        ctx = dict(
            observation=torch.zeros(2, K, 11),
            action=torch.zeros(2, K, 3),
            return_to_go=torch.zeros(2, K, 1),
            timestep=torch.zeros(2, K, dtype=torch.long),
            mask=torch.zeros(2, K, dtype=torch.bool),
        )
        ctx["observation"][:, K - n :] = obs[:, lo : t + 1]
        ctx["action"][:, K - n : K - 1] = act[:, lo:t]  # the current action slot stays 0
        ctx["return_to_go"][:, K - n :, 0] = rtg[:, lo : t + 1]
        ctx["timestep"][:, K - n :] = torch.arange(lo, t + 1)
        ctx["mask"][:, K - n :] = True
        with torch.no_grad():
            expect = actor.predict(**ctx)[:, -1]
        torch.testing.assert_close(act[:, t], expect, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(td["next", "lamo_context", "return_to_go"][:, t, :, 0][ctx["mask"]],
                                   ctx["return_to_go"][..., 0][ctx["mask"]])


def test_reset_clears_the_context_of_that_env_only(actor):
    wrapper = LaMoInferenceWrapper(actor, context_len=K, target_return=1000.0, return_scale=1000.0)
    env = hopper_env(2, wrapper, max_steps=3)  # both envs truncate after 3 steps
    td = env.reset()
    for _ in range(3):
        td = env.step_and_maybe_reset(wrapper(td))[1]
    assert (td["step_count"] == 0).all()
    assert not td["lamo_context", "mask"].any()  # fresh episode: empty context


def test_as_policy_of_a_torchrl_collector(actor):
    wrapper = LaMoInferenceWrapper(actor, context_len=K, target_return=3600.0, return_scale=1000.0,
                                   action_low=-1.0, action_high=1.0)
    env = hopper_env(3, wrapper, max_steps=20)
    collector = Collector(env, wrapper, frames_per_batch=60, total_frames=120)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].shape == (3, 20)
    for b in batches:
        a = b["action"]
        assert a.abs().max() <= 1.0
        # The context grows to K and restarts with each episode.
        valid = b["next", "lamo_context", "mask"].sum(-1)
        assert valid.max() == K and valid.min() == 1


class StateIndependentScale(torch.nn.Module):
    """A learned log-std, as in TorchRL's PPO/online-DT examples."""

    def __init__(self, act_dim):
        super().__init__()
        self.log_std = torch.nn.Parameter(torch.zeros(act_dim))

    def forward(self, loc):
        return loc, self.log_std.exp().expand_as(loc)


def test_wrapped_by_probabilistic_actor():
    """LaMoActor as the mean network of TorchRL's ProbabilisticActor (online-DT style)."""
    lamo = LaMoActor.from_pretrained("gpt2-tiny", pretrained=False, obs_dim=11, act_dim=3, seed=0, action_pred="loc")
    scale = TensorDictModule(StateIndependentScale(3), in_keys=["loc"], out_keys=["loc", "scale"])
    policy = ProbabilisticActor(
        TensorDictSequential(lamo, scale),
        in_keys=["loc", "scale"],
        out_keys=["sampled_action"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    td = TensorDict(
        observation=torch.randn(2, K, 11), action=torch.zeros(2, K, 3), return_to_go=torch.ones(2, K, 1),
        timestep=torch.arange(K).expand(2, K), mask=torch.ones(2, K, dtype=torch.bool), batch_size=[2, K],
    )
    out = policy(td)
    assert out["sampled_action"].shape == (2, K, 3) and out["sampled_action"].abs().max() < 1
    dist = policy.get_dist(td)
    (-dist.log_prob(torch.zeros(2, K, 3)).mean()).backward()
    assert lamo.backbone.lm.transformer.h[0].attn.c_attn.lora_B["default"].weight.grad.abs().sum() > 0


def test_wrapper_bad_inputs(actor):
    with pytest.raises(ValueError, match="context_len"):
        LaMoInferenceWrapper(actor, context_len=0, target_return=1.0, return_scale=1.0)
    with pytest.raises(ValueError, match="return_scale"):
        LaMoInferenceWrapper(actor, context_len=2, target_return=1.0, return_scale=0.0)
    w = LaMoInferenceWrapper(actor, context_len=2, target_return=1.0, return_scale=1.0)
    with pytest.raises(ValueError, match="both"):
        w.env_transforms(obs_loc=torch.zeros(11))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e30])
def test_a_diverged_env_cannot_spoil_the_other_rows(actor, bad):
    """A finished env still stepped in the batch can diverge (inf/NaN observations); the wrapper
    clamps what the actor sees, so the other rows' actions are those of a batch without it
    (in bf16 autocast where the CPU has it: non-finite rows were seen to spread there)."""
    from torchrl_lamo._utils.precision import resolve_precision

    wrapper = LaMoInferenceWrapper(actor, context_len=K, target_return=3600.0, return_scale=1000.0)
    ctx = wrapper.context_spec().expand(3).zero()
    td = TensorDict(observation=torch.randn(3, 11), episode_reward=torch.zeros(3, 1),
                    step_count=torch.zeros(3, 1, dtype=torch.int64), batch_size=[3])
    td.update(ctx)
    sane = td.clone()
    td["observation"][1] = bad
    try:
        dtype = resolve_precision("bf16", torch.device("cpu"))
    except ValueError:
        dtype = None
    with torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None):
        out, ref = wrapper(td.clone()), wrapper(sane.clone())
    seen = out["next", "lamo_context", "observation"][1, -1]
    assert torch.isfinite(seen).all() and seen.abs().max() <= wrapper.observation_clip
    torch.testing.assert_close(out["action"][[0, 2]], ref["action"][[0, 2]])
    assert torch.isfinite(out["action"]).all()
