"""The README's library example runs as written, on the dataset `make quickstart` makes."""

import re
from pathlib import Path


README = Path(__file__).resolve().parents[1] / "README.md"


def _five_lines() -> str:
    text = README.read_text()
    section = text[text.index("## Five lines"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_example_runs_after_quickstart(session_root):
    code = _five_lines()
    ids = re.findall(r'LaMoReplayBuffer\("([^"]+)"', code)
    assert ids == ["torchrl_lamo/hopper/medium-50k-seed0-v0"]
    from torchrl_lamo.datasets import generate_dataset, minari_root
    from torchrl_lamo.datasets.resolve import generated_dataset_id
    from torchrl_lamo.envs import get_task

    # What `make quickstart` generates (the cpu preset's 50K-transition hopper-medium).
    assert generated_dataset_id(get_task("hopper"), 50_000, 0) == ids[0]
    if not (minari_root() / ids[0]).exists():
        generate_dataset("hopper-medium", transitions=50_000, seed=0, dataset_id=ids[0], progress=False)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    losses = namespace["losses"]
    assert float(losses["loss_action"]) > 0
    lora = [p for n, p in namespace["actor"].named_parameters() if "lora_B" in n]
    assert lora and any(p.detach().abs().sum() > 0 for p in lora)  # B moved from zero: the step happened


def test_readme_collector_block_runs():
    text = README.read_text()
    section = text[text.index("## A rollout with a TorchRL collector"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    batch = namespace["batch"]
    assert batch.shape == (2, 50)
    assert batch["action"].abs().max() <= 1.0


def test_readme_stays_a_guide():
    """The README is a user's guide (issue 25): short, with an install line; history lives in docs/results.md."""
    text = README.read_text()
    assert len(text.splitlines()) <= 160
    assert "pip install" in text and "## Install" in text
    for doc in ("docs/results.md", "docs/index.md", "docs/reliability.md"):
        assert doc in text and (README.parent / doc).exists(), doc


def test_ci_runs_the_test_command_the_readme_prints():
    """`.ci/run` is `make test`; its pytest line must be the one README.md and CONTRIBUTING.md print."""
    root = README.parent
    assert "make test" in (root / ".ci" / "run").read_text()
    make = (root / "Makefile").read_text().split("\ntest:", 1)[1].split("\n\n", 1)[0]
    (command,) = [ln.strip().replace("$(PYTHON)", "python") for ln in make.splitlines() if "pytest" in ln]
    assert f"`{command}`" in README.read_text(), command
    assert command in (root / "CONTRIBUTING.md").read_text(), command
