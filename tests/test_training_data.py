"""The trainers' data step: a generated small dataset never takes the canonical name."""

from torchrl_lamo.training import load_offline_data


def test_small_generated_dataset_gets_its_own_id(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    kw = dict(ratio=1.0, seed=0, context_len=4, batch_size=2, generate_transitions=300, progress=False)
    rb, task, generated, _ = load_offline_data("hopper-medium", "hopper", **kw)
    assert generated and task.name == "hopper" and rb.num_transitions >= 300
    assert rb.dataset_id == "torchrl_lamo/hopper/medium-300-seed0-v0"
    assert not (tmp_path / "torchrl_lamo" / "hopper" / "medium-v0").exists()  # canonical name left free
    again, _, generated_again, _ = load_offline_data("hopper-medium", "hopper", **kw)
    assert not generated_again and again.num_transitions == rb.num_transitions  # reused, not regenerated
