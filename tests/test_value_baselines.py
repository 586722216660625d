"""The value-based baselines (examples/offline_{iql,cql,td3bc}.py) and their transition sampler,
on the tiny generated dataset of tests/test_examples.py."""

import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import load_example  # noqa: E402
from test_examples import _check_schema  # noqa: E402

SMOKE = ["--preset", "smoke", "--threads", "1", "--no-progress"]
ALGOS = {"offline_iql": "iql", "offline_cql": "cql", "offline_td3bc": "td3bc"}






def test_transitions_are_the_datasets_rows(data_root):
    import minari

    from torchrl_lamo.datasets import LaMoReplayBuffer, TransitionSampler, load_minari_tensordict, resolve_dataset
    from torchrl_lamo.data_making.generate import using_minari_root

    rb = LaMoReplayBuffer("hopper-medium", ratio=0.5, seed=1, context_len=1, batch_size=8)
    ts = TransitionSampler(rb, batch_size=64, seed=3)
    assert ts.num_transitions == rb.num_transitions == int(rb.episode_lengths.sum())
    raw = load_minari_tensordict(resolve_dataset(rb.dataset_id))
    batch, info = ts.sample(return_info=True)
    assert batch.batch_size == torch.Size([64])
    i = info["dataset_index"]
    loc, scale = rb.obs_loc, rb.obs_scale
    torch.testing.assert_close(batch["observation"], (raw["observation"][i].float() - loc) / scale)
    torch.testing.assert_close(batch["next", "observation"], (raw["next", "observation"][i].float() - loc) / scale)
    torch.testing.assert_close(batch["action"], raw["action"][i].float())
    torch.testing.assert_close(batch["next", "reward"], raw["next", "reward"][i].float().reshape(-1, 1))
    for k in ("done", "terminated", "truncated"):
        assert torch.equal(batch["next", k], raw["next", k][i].bool().reshape(-1, 1))
    # ... and Minari's own episodes, step by step (only kept episodes are ever drawn)
    with using_minari_root(data_root):
        ds = minari.load_dataset(rb.dataset_id)
        episodes = {int(e.id): e for e in ds.iterate_episodes()}
    for j, row in enumerate(i.tolist()):
        ep, t = int(raw["episode"][row]), int(raw["step"][row])
        assert ep in rb.kept_episode_ids
        e = episodes[ep]
        f32 = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
        torch.testing.assert_close(batch["observation"][j], (f32(e.observations[t]) - loc) / scale)
        torch.testing.assert_close(batch["next", "observation"][j], (f32(e.observations[t + 1]) - loc) / scale)
        torch.testing.assert_close(batch["action"][j], f32(e.actions[t]))
        assert float(batch["next", "reward"][j]) == pytest.approx(float(e.rewards[t]), rel=1e-6)
        assert bool(batch["next", "terminated"][j]) == bool(e.terminations[t])
        assert bool(batch["next", "done"][j]) == bool(e.terminations[t] or e.truncations[t])
    # the buffer's normalisation, exactly
    assert torch.equal(ts.storage["observation"], rb.storage_data["observation"])
    # uniform over the kept transitions: every one is drawn, none far from N * B / n
    counts = torch.bincount(ts.sample(40_000, return_info=True)[1]["index"], minlength=ts.num_transitions)
    expected = 40_000 / ts.num_transitions
    assert counts.min() > 0.5 * expected and counts.max() < 1.6 * expected
    # seeded, with exact resume
    state = ts.state_dict()
    a = ts.sample()
    ts.load_state_dict(state)
    assert (ts.sample() == a).all()
    assert (TransitionSampler(rb, 64, seed=3).sample() == TransitionSampler(rb, 64, seed=3).sample()).all()
    scaled = TransitionSampler(rb, 64, seed=3, reward_scale=2.0).sample()
    plain = TransitionSampler(rb, 64, seed=3).sample()
    torch.testing.assert_close(scaled["next", "reward"], 2 * plain["next", "reward"])


@pytest.mark.parametrize("name", list(ALGOS))
def test_smoke_schema_and_exact_resume(data_root, tmp_path, name):
    mod = load_example(name)
    full = mod.main(SMOKE + ["--out", str(tmp_path / "full"), "--seed", "1"])
    _check_schema(full, tmp_path / "full", ALGOS[name])
    assert full["config"]["context_len"] == 1 and full["baseline"]["transitions"] == full["dataset"]["num_transitions"]
    part = mod.main(SMOKE + ["--out", str(tmp_path / "part"), "--seed", "1", "--stop-after", "4"])
    assert part["finished"] is False and part["train"]["steps"] == 4
    resumed = mod.main(["--resume", str(tmp_path / "part"), "--threads", "1", "--no-progress"])
    assert resumed["finished"] is True
    assert resumed["train_log"] == full["train_log"]  # same losses at the same steps
    strip = [(e["step"], e["target_return"], e["episodes"]) for e in full["evals"]]
    assert [(e["step"], e["target_return"], e["episodes"]) for e in resumed["evals"]] == strip
    assert resumed["score"] == full["score"]


@pytest.fixture
def one_thread():
    """Tiny networks: one thread is faster, and much faster on a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("name", list(ALGOS))
def test_losses_reach_only_their_own_optimizer_and_critic_loss_decreases(data_root, one_thread, name):
    """One backward of the summed loss_* terms equals per-network updates; and on a fixed
    batch of the tiny dataset the critic's loss goes down within 60 steps."""
    from torchrl_lamo.datasets import LaMoReplayBuffer, TransitionSampler

    mod = load_example(name)
    cfg = mod.Config(hidden=64, steps=60, **({"depth": 2, "cql_n_actions": 4} if name == "offline_cql" else {}))
    rb = LaMoReplayBuffer("hopper-medium", ratio=1.0, seed=0, context_len=1, batch_size=8)
    batch = TransitionSampler(rb, batch_size=128, seed=0).sample()
    torch.manual_seed(0)
    loss, policy, optimizer, scheduler, updater = mod.build(cfg, rb.obs_dim, rb.act_dim)
    owner = {id(p): k for k, o in optimizer.optimizers.items() for g in o.param_groups for p in g["params"]}
    assert len(owner) == sum(p.numel() > 0 for p in loss.parameters())  # every trainable tensor has one optimizer
    own = {"loss_actor": {"actor"}, "loss_qvalue": {"qvalue"}, "loss_value": {"value"}, "loss_cql": {"qvalue"},
           "loss_alpha": {"alpha"}}
    out = loss(batch.clone())
    for key in [k for k in out.keys() if k.startswith("loss_") and k != "loss_actor_bc"]:
        grads = torch.autograd.grad(out[key], list(loss.parameters()), retain_graph=True, allow_unused=True)
        reached = {owner[id(p)] for p, g in zip(loss.parameters(), grads) if g is not None and g.abs().sum() > 0}
        assert reached <= own[key], (key, reached)
    critic = "loss_value" if name == "offline_iql" else "loss_qvalue"
    hist = []
    for step in range(60):
        out = loss(batch.clone())
        keys = [k for k in out.keys() if k.startswith("loss_") and k != "loss_actor_bc"]
        if name == "offline_td3bc" and (step + 1) % cfg.policy_freq:
            keys.remove("loss_actor")
        optimizer.zero_grad()
        sum(out[k] for k in keys).backward()
        optimizer.step()
        scheduler.step()
        updater.step()
        hist.append({k: float(out[k]) for k in ("loss_qvalue", critic)})
    for k in {critic, "loss_qvalue"}:
        first, last = sum(h[k] for h in hist[:10]) / 10, sum(h[k] for h in hist[-10:]) / 10
        assert last < first, (k, first, last)
    # the evaluation policy runs the trained actor's parameters, deterministically, with K=1
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ctx = batch[:4].unsqueeze(1).select("observation")
        a1, a2 = policy(ctx.clone())["action_pred"], policy(ctx.clone())["action_pred"]
    assert a1.shape == (4, 1, rb.act_dim) and torch.equal(a1, a2) and a1.abs().max() <= 1
