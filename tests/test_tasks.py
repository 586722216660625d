import dataclasses

import gymnasium as gym
import pytest

from torchrl_lamo.envs import TASKS, get_task, known_datasets


def test_registry_values():
    h, c, w = get_task("hopper"), get_task("halfcheetah"), get_task("walker2d")
    assert (h.env_id, c.env_id, w.env_id) == ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5")
    assert (h.ref_min_score, h.ref_max_score) == (-20.272305, 3234.3)
    assert (c.ref_min_score, c.ref_max_score) == (-280.178953, 12135.0)
    assert (w.ref_min_score, w.ref_max_score) == (1.629008, 4592.3)
    assert h.target_returns == (3600, 2600, 2200, 1800)
    assert c.target_returns == (12000, 8000, 6000, 4500)
    assert w.target_returns == (5000, 4000, 3000, 2500)
    for t in (t for t in TASKS.values() if t.suite == "d4rl"):  # reacher2d: tests/test_reacher2d.py
        assert t.return_scale == 1000 and t.max_ep_len == 1000
        assert t.minari_remote_id == f"mujoco/{t.name}/medium-v0"
        gym.spec(t.env_id)  # a registered gymnasium id


def test_normalized_score_percent():
    t = get_task("hopper")
    assert t.normalized_score(t.ref_min_score) == pytest.approx(0.0)
    assert t.normalized_score(t.ref_max_score) == pytest.approx(100.0)
    assert t.normalized_score(1500.0) == pytest.approx(100 * (1500 + 20.272305) / (3234.3 + 20.272305))


def test_names_and_errors():
    assert get_task("hopper-medium") is get_task("hopper") is get_task("Hopper-v5")
    assert known_datasets() == ["breakout-medium", "halfcheetah-medium", "hopper-medium", "kitchen-complete",
                                "kitchen-mixed", "kitchen-partial", "pong-medium", "qbert-medium",
                                "reacher2d-medium", "walker2d-medium"]
    with pytest.raises(ValueError, match="halfcheetah.*hopper.*reacher2d.*walker2d"):
        get_task("ant-expert")
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_task("hopper").return_scale = 1.0


def test_env_flag_help_names_every_task():
    import dataclasses

    from torchrl_lamo.envs import known_tasks
    from torchrl_lamo.trainer.config import BaseConfig

    text = next(f for f in dataclasses.fields(BaseConfig) if f.name == "env").metadata["help"]
    assert [t for t in known_tasks() if t.split("-")[-1] not in text] == []  # kitchen-x: "-partial" etc.
