"""The trainers' data step: a generated small dataset never takes the canonical name, and a
name that does not resolve is never replaced by generated data."""

import pytest

from torchrl_lamo.datasets import DatasetNotFoundError
from torchrl_lamo.envs import get_task
from torchrl_lamo.trainer.data import load_offline_data


def test_small_generated_dataset_gets_its_own_id(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    kw = dict(ratio=1.0, seed=0, context_len=4, batch_size=2, generate_transitions=300, progress=False)
    rb, info = load_offline_data("hopper-medium", get_task("hopper"), **kw)
    assert info["generated_this_run"] and rb.num_transitions >= 300
    assert rb.dataset_id == "torchrl_lamo/hopper/medium-300-seed0-v0"
    assert not (tmp_path / "torchrl_lamo" / "hopper" / "medium-v0").exists()  # canonical name left free
    again, info2 = load_offline_data("hopper-medium", get_task("hopper"), **kw)
    assert not info2["generated_this_run"] and again.num_transitions == rb.num_transitions  # reused


@pytest.mark.parametrize("name", ["hoper-medium", "hopper-medum", "no/such/dataset-v0", "./missing-dir"])
def test_unresolved_dataset_is_an_error_not_a_substitution(tmp_path, monkeypatch, name):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises((DatasetNotFoundError, ValueError)):
        load_offline_data(name, get_task("hopper"), ratio=1.0, seed=0, context_len=4, batch_size=2,
                          generate_transitions=300, progress=False)
    assert not any(tmp_path.rglob("metadata.json"))  # nothing was generated


def test_the_name_is_resolved_once(tmp_path, monkeypatch):
    """The run's data are the files found at the start: a dataset that appears under the name's
    first choice afterwards (the official Minari one) changes neither the record nor what the
    transition sampler of the TD-learning baselines reads."""
    from _tiny_minari import DATASET_ID, rollout_episodes, write_dataset

    from torchrl_lamo.datasets import TransitionSampler, resolve_dataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    write_dataset(tmp_path, rollout_episodes())
    rb, info = load_offline_data("hopper-medium", get_task("hopper"), ratio=1.0, seed=0, context_len=4, batch_size=2,
                                 progress=False)
    assert info["resolved"] == rb.dataset_id == rb.resolved.dataset_id == DATASET_ID
    write_dataset(tmp_path, rollout_episodes(seed=1), dataset_id="mujoco/hopper/medium-v0")
    assert resolve_dataset("hopper-medium", allow_download=False).dataset_id == "mujoco/hopper/medium-v0"
    sampler = TransitionSampler(rb, 4, 0)  # reads rb.resolved: the rows are checked against the buffer's
    assert sampler.num_transitions == rb.num_transitions
