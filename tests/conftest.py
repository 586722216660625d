import atexit
import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest
import torch

# Tests must never wait on the Hugging Face hub (unreachable on CI machines).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

# Every data/cache root the package (and Minari) uses points into one session folder, set
# before any test module is imported, so the suite never reads or writes the user's
# ~/.minari/datasets or ~/.cache/torchrl_lamo. Tests that want their own roots monkeypatch
# these variables (restored to the session folder afterwards); module fixtures that generate
# data once for several tests keep working (the session folder lives for the whole run).
ROOT_VARS = ("MINARI_DATASETS_PATH", "TORCHRL_LAMO_CACHE")
# pytest-xdist workers inherit the controller's environment, in which these variables already point
# at the controller's session folder: the user's own values are the ones the first process saw.
_USER_VALUES = json.loads(os.environ.setdefault("TORCHRL_LAMO_TESTS_USER_ROOTS",
                                                json.dumps({v: os.environ.get(v) for v in ROOT_VARS})))
USER_ROOTS = sorted({Path(p).expanduser() for p in _USER_VALUES.values() if p}
                    | {Path.home() / ".minari" / "datasets", Path.home() / ".cache" / "torchrl_lamo"})
SESSION_ROOT = Path(tempfile.mkdtemp(prefix="torchrl_lamo-tests-"))
atexit.register(shutil.rmtree, SESSION_ROOT, ignore_errors=True)  # also the xdist controller's, which runs no test
os.environ["MINARI_DATASETS_PATH"] = str(SESSION_ROOT / "minari")
os.environ["TORCHRL_LAMO_CACHE"] = str(SESSION_ROOT / "cache")


def _snapshot(roots) -> dict:
    """``{path: (size, mtime_ns)}`` of everything under ``roots`` (missing roots: empty)."""
    out = {}
    for root in roots:
        if not root.exists():
            out[str(root)] = None
            continue
        for p in [root, *root.rglob("*")]:
            try:
                st = p.lstat()
            except OSError:
                continue
            out[str(p)] = (st.st_size if p.is_file() else 0, st.st_mtime_ns)
    return out


_USER_BEFORE = _snapshot(USER_ROOTS)


@pytest.fixture(scope="session")
def session_root() -> Path:
    """The session folder every data/cache root points into."""
    return SESSION_ROOT


@pytest.fixture(scope="session", autouse=True)
def _user_roots_untouched():
    """Fails the session (an error at teardown) if the suite changed the user's data folders."""
    yield
    after = _snapshot(USER_ROOTS)
    changed = sorted(k for k in set(_USER_BEFORE) | set(after) if _USER_BEFORE.get(k) != after.get(k))
    shutil.rmtree(SESSION_ROOT, ignore_errors=True)
    assert not changed, f"the test suite modified the user's data/cache folders: {changed[:10]}"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """A tiny hopper Minari dataset (6 short episodes) as the data and cache roots of a module."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from _tiny_minari import rollout_episodes, using_data_roots, write_dataset

    root = tmp_path_factory.mktemp("minari")
    write_dataset(root, rollout_episodes(limits=(30, 40, 25, 50, 20, 35), seed=3))
    with using_data_roots(root):
        yield root


# The fast tier (`pytest -m "not slow"`) leaves out whole files that drive real command lines,
# generate datasets, train, or start other processes; tests elsewhere mark themselves with
# @pytest.mark.slow. `make test` and CI run everything.
SLOW_FILES = {
    "test_atari.py", "test_benchmarks.py", "test_datasets.py", "test_distributed.py", "test_examples.py",
    "test_faults_data.py", "test_faults_trainer.py", "test_generate.py", "test_kitchen.py", "test_reacher2d.py",
    "test_readme.py", "test_records_config.py", "test_sweep.py", "test_sweep_budget.py", "test_sweep_interrupt.py",
    "test_training_data.py", "test_value_baselines.py",
}


# `make test` runs whole files on two pytest-xdist workers (`-n 2 --dist loadfile`: a file's
# module fixtures, such as the fault suite's job pool, are built once). Workers take files in
# collection order, so the longest files go first and the two workers end together; the rest keep
# pytest's order. The order is the per-file totals of a serial `--junitxml` run on the 2-core CI
# kind (CONTRIBUTING.md); a stale order only costs time.
LONGEST_FILES = (  # seconds alone, serial run of 2026-12-24 (CONTRIBUTING.md)
    "test_faults_trainer.py",  # 112
    "test_distributed.py",  # 94
    "test_faults_datasets_os.py",  # 79
    "test_faults_processes.py",  # 71
    "test_sweep.py",  # 66
    "test_examples.py",  # 61
    "test_faults_divergence.py",  # 53
    "test_faults_rundir.py",  # 45
    "test_distributed_loss.py",  # 41
    "test_backbones.py",  # 40
    "test_online_baselines.py",  # 35
    "test_online.py",  # 30
)


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # xdist would reorder by test count instead
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: pytest's order within
