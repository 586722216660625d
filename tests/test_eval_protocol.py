"""Evaluation protocol (issue 28): how a discrete policy picks its action (``eval_action``:
argmax, LaMo's Atari code; sample, DT's) and capped episodes (``truncated`` per episode, the
capped share per round, the note on the score)."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_lamo.evaluation import Evaluator, capped_note
from torchrl_lamo.modules.inference import LaMoInferenceWrapper
from torchrl_lamo.trainer.scoring import paper_score

LOGITS = torch.tensor([[0.1, 2.0, -1.0, 0.5], [3.0, 0.0, 2.9, -2.0]])  # two envs, 4 actions


class _KnownLogits(torch.nn.Module):
    """Writes the same known logits at every context position."""

    def forward(self, td):
        k = td["observation"].shape[1]
        td["action_pred"] = LOGITS[:, None, :].expand(-1, k, -1).clone()
        return td


def _policy(sample_seeds=None):
    return LaMoInferenceWrapper(_KnownLogits(), context_len=3, target_return=torch.tensor([1.0, 1.0]),
                                return_scale=1.0, obs_dim=2, act_dim=4, discrete=True, sample_seeds=sample_seeds)


def _td():
    pol = _policy()
    ctx = pol.primer().primers[pol.context_key].zero((2,))
    return TensorDict({"observation": torch.zeros(2, 2), "step_count": torch.zeros(2, 1, dtype=torch.int64),
                       "episode_reward": torch.zeros(2, 1), pol.context_key: ctx}, batch_size=[2])


def _actions(pol, n):
    return [pol(_td())["action"].argmax(-1).tolist() for _ in range(n)]  # one-hot -> index


def test_argmax_picks_the_largest_logit():
    assert _actions(_policy(None), 3) == [[1, 0]] * 3


def test_sample_draws_from_the_softmax_of_each_envs_own_seeded_stream():
    seeds = [11, 12]
    drawn = _actions(_policy(seeds), 200)
    # a direct draw: env i's generator seeded with seeds[i], one multinomial per step on softmax(logits)
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    probs = torch.softmax(LOGITS, -1)
    expected = [[int(torch.multinomial(probs[i], 1, generator=gens[i])) for i in range(2)] for _ in range(200)]
    assert drawn == expected
    assert _actions(_policy(seeds), 200) == drawn  # reproducible
    first = np.array([d[0] for d in drawn])
    assert len(set(first.tolist())) > 1  # really sampled, not the argmax
    # env 0's frequencies follow its softmax (200 draws: within 0.1 of each probability)
    freq = np.bincount(first, minlength=4) / len(first)
    np.testing.assert_allclose(freq, probs[0].numpy(), atol=0.1)


def test_evaluator_rejects_an_unknown_action_rule():
    with pytest.raises(ValueError, match="eval_action"):
        Evaluator("hopper", targets=[1800], episodes=1, eval_action="greedy")


def _zero_policy():
    class Zero(torch.nn.Module):
        def forward(self, obs):
            return torch.zeros(*obs.shape[:-1], 3)

    return TensorDictModule(Zero(), in_keys=["observation"], out_keys=["action_pred"])


def test_capped_episodes_are_flagged_counted_and_noted():
    """Hopper with zero actions falls after ~140 steps: a 5-step cap cuts every episode, the
    task's own 1,000-step horizon none (they terminate)."""
    pol = _zero_policy()
    ev = Evaluator("hopper", targets=[1800, 3600], episodes=2, context_len=2, max_episode_steps=5, seed=0)
    rows = ev.evaluate(pol)
    ev.close()
    for r in rows:
        assert [e["truncated"] for e in r["episodes"]] == [True, True]
        assert r["n_truncated"] == 2 and r["truncated_share"] == 1.0 and r["max_episode_steps"] == 5
        assert r["action_selection"] == "prediction"  # continuous: no action rule applies
    assert capped_note(rows) == "includes 4 of 4 episodes capped at 5 steps (not full games)"
    evals = [{"step": 10, **r} for r in rows]
    assert paper_score(evals, total_steps=10)["capped_note"] == "includes 2 of 2 episodes capped at 5 steps (not full games)"

    full = Evaluator("hopper", targets=[1800], episodes=2, context_len=2, seed=0)  # the task's 1,000 steps
    rows = full.evaluate(pol)
    full.close()
    assert all(not e["truncated"] and e["length"] < 1000 for e in rows[0]["episodes"])
    assert rows[0]["n_truncated"] == 0 and capped_note(rows) == ""
    assert paper_score([{"step": 10, **rows[0]}], total_steps=10)["capped_note"] == ""


def test_an_episode_ending_at_the_tasks_own_horizon_is_not_capped():
    ev = Evaluator("hopper", targets=[1800], episodes=1, max_episode_steps=1000)
    # 1,000 steps is Hopper's own time limit: a surviving episode finished its game
    assert not ev.capped(np.array([1000]), np.array([False])).any()
    short = Evaluator("hopper", targets=[1800], episodes=1, max_episode_steps=50)
    assert short.capped(np.array([50, 50, 20]), np.array([False, True, True])).tolist() == [True, False, False]


class _FrameLogits(torch.nn.Module):
    """Deterministic logits from a few frame rows (differ per env and step)."""

    def forward(self, td):
        rows = td["observation"][..., -1, 60:80, :].mean((-1, -2))
        td["action_pred"] = torch.stack([rows * k for k in (10.0, 20.0, 5.0, 15.0)], -1)
        return td


def test_atari_evaluation_records_its_action_rule_and_the_cap():
    pytest.importorskip("ale_py")
    pytest.importorskip("cv2")
    kw = dict(targets=[90], episodes=2, context_len=2, obs_loc=torch.tensor(0.0), obs_scale=torch.tensor(255.0),
              max_episode_steps=40, seed=3)
    out = {}
    for rule in ("argmax", "sample"):
        ev = Evaluator("breakout", eval_action=rule, **kw)
        rows, td = ev.evaluate(_FrameLogits(), return_rollout=True)
        ev.close()
        assert rows[0]["action_selection"] == rule
        # 40 agent steps are far below Atari's 27,000-step horizon: every game is cut, and says so
        assert rows[0]["truncated_share"] == 1.0 and all(e["truncated"] for e in rows[0]["episodes"])
        out[rule] = td["action"].argmax(-1)
    # argmax: index 1 has the largest weight (20) on non-negative rows, so every action is 1 (FIRE)
    assert bool((out["argmax"] == 1).all())
    assert bool((out["sample"] != 1).any())


def test_the_curve_draws_every_logged_loss_without_warnings(tmp_path):
    """curve.png of an online run: its losses (loss_log_likelihood, a negative loss_entropy) are
    drawn on a symlog axis, with no matplotlib warning (an empty legend warned in every online log)."""
    import warnings

    from PIL import Image

    from torchrl_lamo.trainer.scoring import plot_curve

    evals = [{"step": s, "target_return": 1800.0, "normalized_score": 10.0 + s} for s in (4, 8)]
    log = [{"step": s, "loss_log_likelihood": 90.0 - s, "loss_entropy": -0.1 * s, "alpha": 0.1} for s in (1, 2, 3)]
    offline = [{"step": s, "loss_action": 0.3 / s, "loss_language": 0.0} for s in (1, 2, 3)]
    for i, train_log in enumerate((log, offline)):
        path = tmp_path / f"curve{i}.png"
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            plot_curve({"evals": evals, "train_log": train_log, "score": 18.0}, path)
        assert Image.open(path).size[0] > 500
