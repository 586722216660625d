"""Fault cases of torchrl_lamo.datasets: import cycle, atomic writes, seed plan, dataset
substitution, damaged/hostile files, non-finite data, stale staging folders, test roots."""
import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _tiny_minari import DATASET_ID, rollout_episodes, write_dataset

import torchrl_lamo.datasets as datasets
from torchrl_lamo._utils.seeds import BEHAVIOUR_STREAMS, behaviour_seed
from torchrl_lamo.datasets import (
    DatasetCorruptError,
    DatasetNotFoundError,
    InvalidDataError,
    LaMoReplayBuffer,
    SegmentSampler,
    ensure_dataset,
    generated_dataset_id,
    load_minari_tensordict,
    resolve_dataset,
)
from torchrl_lamo.data_making.behaviour import make_actor_net

PKG = Path(datasets.__file__).resolve().parent
MAKING = PKG.parent / "data_making"
SOURCES = sorted([*PKG.glob("*.py"), *MAKING.glob("*.py")])


@pytest.fixture
def roots(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(tmp_path / "cache"))
    return root


@pytest.fixture
def random_policy(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    net = make_actor_net(11, 3)
    p = tmp_path / "policy.safetensors"
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(p))
    return p


class _Hostile:
    """Pickled as code: a weights-only load must refuse it."""


DAMAGE = ("truncated", "random", "empty")


def _damage(path: Path, how: str, same_size: bool = False) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: max(1, len(data) // 3)])
    elif how == "random":
        path.write_bytes(np.random.default_rng(0).bytes(len(data) if same_size else 4096))
    else:
        path.write_bytes(b"")


def _check_message(err: BaseException, *needles) -> None:
    msg = str(err)
    assert isinstance(err, ValueError), type(err)  # DatasetCorruptError is a ValueError (and RuntimeError)
    assert "\n" not in msg, msg  # one line
    assert "weights_only=False" not in msg and "weights_only` set to `False" not in msg
    for n in needles:
        assert str(n) in msg, (n, msg)


# ---------------------------------------------------------------------- 1. import cycle, lazy SAC


def test_import_is_light_and_sac_is_lazy():
    code = ("import sys, torchrl_lamo.datasets as d; "
            "assert 'torchrl_lamo.data_making.sac' not in sys.modules, 'SAC module imported eagerly'; "
            "assert 'torchrl_lamo.data_making' not in sys.modules, 'the reader imported the maker'; "
            "assert 'torchrl.objectives' not in sys.modules and 'torchrl.collectors' not in sys.modules; "
            "f = d.train_policy; assert 'torchrl_lamo.data_making.sac' in sys.modules; "
            "from torchrl_lamo.datasets import BatchedPolicy, evaluate_policy, load_policy, policy_path; "
            "assert not hasattr(d, 'TrajectoryDataset')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]


def test_behaviour_module_does_not_import_the_trainer():
    tree = ast.parse((MAKING / "sac.py").read_text())
    mods = {(n.module or "", n.level) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not [m for m, lvl in mods if m.split(".")[0] in ("training", "trainer") and lvl >= 2]
    assert ("_utils.rng", 2) in mods


# ---------------------------------------------------------------------- 2. one atomic-write helper


def test_no_hand_written_atomic_writes_or_thread_juggling():
    for f in SOURCES:
        src = f.read_text()
        if f.name != "_staging.py":  # the one folder-level helper
            assert "os.replace(" not in src, f"{f.name}: write files through torchrl_lamo._utils.io"
            assert "mkdtemp(" not in src and "mkstemp(" not in src, f.name
        assert "set_num_threads(" not in src, f"{f.name}: use _utils.runtime.num_threads"
        assert not re.search(r"(?<!atomic_)torch\.save\(", src), f"{f.name}: use atomic_torch_save"
        assert not re.search(r"\bsave_file\(", src), f"{f.name}: use atomic_safetensors"


# ---------------------------------------------------------------------- 3. seed plan


def test_behaviour_seed_streams_are_disjoint():
    episodes = 1000  # the most episodes any behaviour evaluation uses is 50
    bands = {}
    for stream in BEHAVIOUR_STREAMS:
        lo = min(behaviour_seed(stream, s) for s in range(10))
        hi = max(behaviour_seed(stream, s) for s in range(10)) + episodes
        bands[stream] = (lo, hi)
    conf = [behaviour_seed("confirmation", s, f) for s in range(10) for f in (0, 10_000, 999_999, 1_000_000)]
    bands["confirmation"] = (min(conf), max(conf) + episodes)
    names = sorted(bands)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            (a0, a1), (b0, b1) = bands[a], bands[b]
            assert a1 <= b0 or b1 <= a0, (a, bands[a], b, bands[b])
    # confirmations of one seed never meet another seed's, for any frames up to 1e6
    assert behaviour_seed("confirmation", 0, 1_000_000) + episodes < behaviour_seed("confirmation", 1, 0)
    # the non-colliding streams keep their old values (committed policy cards stay valid)
    assert [behaviour_seed(s, 3) for s in ("policy_eval", "fresh", "final", "screening")] == \
        [10_003, 20_003, 30_003, 50_003]


def test_sac_trainer_uses_the_seed_plan(tmp_path, monkeypatch):
    from torchrl_lamo.data_making import sac as behavior

    src = (MAKING / "behaviour.py").read_text() + (MAKING / "sac.py").read_text()
    assert not re.search(r"\b[1-5]0_000\s*\+\s*seed", src), "magic seed offsets left in the behaviour modules"
    calls = []

    def fake_eval(policy, env_id, num_episodes=20, seed=0, max_steps=None):
        calls.append(seed)
        return np.zeros(num_episodes)

    monkeypatch.setattr(behavior, "evaluate_policy", fake_eval)
    from torchrl_lamo.data_making import behaviour  # the card's evaluations

    monkeypatch.setattr(behaviour, "evaluate_policy", fake_eval)
    res = behavior.train_policy("hopper", steps=200, seed=2, workdir=tmp_path / "w", out_dir=tmp_path / "out",
                                init_random_frames=100, frames_per_batch=50, eval_every=100, eval_episodes=2,
                                confirm_episodes=2, batch_size=32, band=(-1.0, 1.0))
    assert res["train_env_steps"] == 100
    # evaluation, confirmation at frames=100, deterministic + fresh card evaluations
    assert calls == [behaviour_seed("policy_eval", 2), behaviour_seed("confirmation", 2, 100),
                     behaviour_seed("policy_eval", 2), behaviour_seed("fresh", 2)]
    card = json.loads((tmp_path / "out" / "hopper-medium.json").read_text())
    assert card["eval_independent"]["reset_seeds"] == f"{behaviour_seed('fresh', 2)}..{behaviour_seed('fresh', 2) + 1}"


# ---------------------------------------------------------------------- 4. datasets never substituted


def test_generated_dataset_ids():
    assert generated_dataset_id("hopper") == "torchrl_lamo/hopper/medium-v0"
    assert generated_dataset_id("hopper", 1_000_000, 0) == "torchrl_lamo/hopper/medium-v0"
    assert generated_dataset_id("hopper", 50_000, 0) == "torchrl_lamo/hopper/medium-50k-seed0-v0"
    assert generated_dataset_id("walker2d", 300, 2) == "torchrl_lamo/walker2d/medium-300-seed2-v0"
    assert generated_dataset_id("hopper", 1_000_000, 1) == "torchrl_lamo/hopper/medium-1000k-seed1-v0"


def test_cli_generate_small_dataset_takes_a_sized_id(roots, random_policy, capsys):
    from torchrl_lamo.data_making.cli import main

    rc = main(["generate", "hopper-medium", "--transitions", "120", "--seed", "1", "--policy", str(random_policy),
               "--num-envs", "2"])
    assert rc == 0
    assert (roots / "torchrl_lamo/hopper/medium-120-seed1-v0" / "data").is_dir()
    assert not (roots / DATASET_ID).exists()  # the canonical name stays free for the 1M dataset
    with pytest.raises(DatasetNotFoundError):
        LaMoReplayBuffer("hopper-medium", allow_download=False)  # the small data is never substituted


@pytest.fixture
def small_generator(monkeypatch, random_policy):
    """generate_dataset with a random policy and 2 envs (fast), counting its calls."""
    from torchrl_lamo.data_making import generate

    real, calls = generate.generate_dataset, []

    def fast(name, **kw):
        calls.append((name, kw))
        return real(name, policy_file=random_policy, num_envs=2, **kw)

    monkeypatch.setattr(generate, "generate_dataset", fast)
    return calls


def test_ensure_dataset_generates_only_the_canonical_name(roots, small_generator):
    resolved, generated, secs = ensure_dataset("hopper-medium", task="hopper", generate_transitions=120, progress=False)
    name = resolved.dataset_id
    assert (name, generated, resolved.source) == ("torchrl_lamo/hopper/medium-120-seed0-v0", True, "generated")
    assert secs > 0 and resolved.path == roots / name and resolved.task.name == "hopper"
    assert not (roots / DATASET_ID).exists()
    assert LaMoReplayBuffer(name, allow_download=False).num_transitions >= 120
    again = ensure_dataset("hopper-medium", task="hopper", generate_transitions=120, progress=False)
    assert again == (resolved, False, 0.0) and len(small_generator) == 1  # reused, not regenerated
    # the task's sized id is generated with the id's own size and seed
    sized = "torchrl_lamo/hopper/medium-80-seed4-v0"
    got = ensure_dataset(sized, task="hopper", generate_transitions=5, progress=False)
    assert (got[0].dataset_id, got[1]) == (sized, True) and small_generator[-1][1]["transitions"] == 80
    assert small_generator[-1][1]["seed"] == 4
    # nothing to generate: the name resolves to the canonical dataset, the value resolve_dataset gives
    write_dataset(roots, rollout_episodes(limits=(5, 6)))
    found = ensure_dataset("hopper-medium", task="hopper", generate_transitions=120, progress=False)
    assert found == (resolve_dataset("hopper-medium", allow_download=False), False, 0.0)
    assert found[0].dataset_id == DATASET_ID


@pytest.mark.parametrize("name, needles", [
    ("hoper-medium", ["hoper-medium", "known datasets"]),  # a typo
    ("walker2d-medium", ["walker2d-medium", "torchrl_lamo/walker2d/medium-v0", "generate walker2d-medium"]),
    ("/no/such/folder", ["/no/such/folder", "does not exist"]),
    ("mujoco/ant/expert-v0", ["mujoco/ant/expert-v0", "under"]),
    ("torchrl_lamo/walker2d/medium-50k-seed0-v0", ["torchrl_lamo/walker2d/medium-50k-seed0-v0"]),
])
def test_ensure_dataset_never_generates_for_other_names(roots, small_generator, name, needles):
    with pytest.raises(DatasetNotFoundError) as info:
        ensure_dataset(name, task="hopper", generate_transitions=120, progress=False)
    assert not small_generator
    msg = str(info.value)
    assert "searched" in msg and info.value.searched, msg
    for n in needles:
        assert n in msg, (n, msg)
    assert "datasets generate" in msg or "known datasets" in msg  # how to fix it


def test_unresolved_name_lists_what_was_searched(roots):
    with pytest.raises(DatasetNotFoundError) as info:
        LaMoReplayBuffer("hopper-medium", allow_download=False)
    msg = str(info.value)
    for n in (roots / "mujoco/hopper/medium-v0", roots / DATASET_ID, "python -m torchrl_lamo.datasets generate hopper-medium"):
        assert str(n) in msg, msg
    assert "medium-50k" not in msg


# ---------------------------------------------------------------------- 5. damaged / hostile files


@pytest.fixture
def tiny(roots):
    return write_dataset(roots, rollout_episodes())


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_minari_hdf5(tiny, how):
    h5 = tiny / "data" / "main_data.hdf5"
    _damage(h5, how)
    before = h5.read_bytes()
    with pytest.raises(DatasetCorruptError) as info:
        load_minari_tensordict("hopper-medium", allow_download=False)
    _check_message(info.value, tiny, "regenerate")
    assert h5.read_bytes() == before  # nothing deleted or rewritten


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_minari_metadata(tiny, how):
    meta = tiny / "data" / "metadata.json"
    _damage(meta, how)
    with pytest.raises(DatasetCorruptError) as info:
        load_minari_tensordict(tiny, allow_download=False)
    _check_message(info.value, tiny, "regenerate")


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_memmap_cache(tiny, tmp_path, how):
    load_minari_tensordict("hopper-medium", allow_download=False)
    f = next((tmp_path / "cache").rglob("observation.memmap"))
    _damage(f, how, same_size=True)
    with pytest.raises(DatasetCorruptError) as info:
        load_minari_tensordict("hopper-medium", allow_download=False)
    _check_message(info.value, "delete the cache folder")
    assert str(f.parent.parent) in str(info.value) or str(f.parent) in str(info.value)


@pytest.mark.parametrize("how", DAMAGE + ("other-tensors",))
def test_damaged_behaviour_policy(tmp_path, how):
    from torchrl_lamo.data_making.behaviour import load_policy, policy_path

    st = tmp_path / "hopper-medium.safetensors"
    if how == "other-tensors":
        from safetensors.torch import save_file

        save_file({"w": torch.zeros(2)}, str(st))
    else:
        st.write_bytes(policy_path("hopper")[0].read_bytes())
        _damage(st, how)
    with pytest.raises(DatasetCorruptError) as info:
        load_policy("hopper", st)
    _check_message(info.value, st, "move it aside")


def test_non_finite_behaviour_policy(tmp_path):
    from safetensors.torch import save_file

    from torchrl_lamo.data_making.behaviour import load_policy

    net = make_actor_net(11, 3)
    sd = {k: v.clone() for k, v in net.state_dict().items()}
    sd["0.0.weight"][0, 0] = float("nan")
    st = tmp_path / "p.safetensors"
    save_file(sd, str(st))
    with pytest.raises(DatasetCorruptError, match="non-finite"):
        load_policy("hopper", st)


@pytest.mark.parametrize("how", DAMAGE + ("not-an-object",))
def test_damaged_policy_card(tmp_path, how):
    from torchrl_lamo.data_making.behaviour import load_policy_card, policy_path

    card = tmp_path / "hopper-medium.json"
    card.write_bytes(policy_path("hopper")[1].read_bytes())
    if how == "not-an-object":
        card.write_text("[1, 2]")
    else:
        _damage(card, how)
    with pytest.raises(DatasetCorruptError) as info:
        load_policy_card("hopper", card)
    _check_message(info.value, card)
    assert load_policy_card("hopper")["env_id"] == "Hopper-v5"  # the committed one reads


@pytest.mark.parametrize("how", DAMAGE + ("hostile", "not-a-checkpoint"))
def test_damaged_sac_checkpoint(tmp_path, how):
    from torchrl_lamo.data_making.sac import train_policy

    work = tmp_path / "work"
    work.mkdir()
    ck = work / "checkpoint.pt"
    if how == "hostile":
        torch.save({"state": _Hostile()}, ck)
    elif how == "not-a-checkpoint":
        torch.save({"state": {}}, ck)
    else:
        torch.save({"loss": {"w": torch.zeros(100)}, "state": {"frames": 0}}, ck)
        _damage(ck, how)
    before = ck.read_bytes()
    with pytest.raises(DatasetCorruptError) as info:
        train_policy("hopper", steps=100, workdir=work, out_dir=tmp_path / "out")
    _check_message(info.value, ck, "move its folder")
    assert ck.read_bytes() == before


@pytest.mark.parametrize("how", DAMAGE + ("hostile", "not-a-state"))
def test_damaged_sampler_state(tmp_path, how):
    s = SegmentSampler(torch.tensor([0, 5]), torch.tensor([5, 7]), 4, torch.Generator().manual_seed(0))
    s.dumps(tmp_path)
    f = tmp_path / "segment_sampler.pt"
    assert f.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    if how == "hostile":
        torch.save({"generator": _Hostile()}, f)
    elif how == "not-a-state":
        torch.save({"generator": torch.zeros(3)}, f)
    else:
        _damage(f, how)
    with pytest.raises(DatasetCorruptError) as info:
        s.loads(tmp_path)
    _check_message(info.value, f)


def test_every_torch_load_is_weights_only():
    for f in SOURCES:
        for call in re.finditer(r"torch\.load\(([^)]*)\)", f.read_text()):
            assert "weights_only=True" in call.group(1), f"{f.name}: {call.group(0)}"


@pytest.fixture(scope="module")
def tokenizer():
    from torchrl_lamo.datasets import smollm2_tokenizer

    try:
        return smollm2_tokenizer()
    except ImportError as err:
        pytest.skip(str(err))


@pytest.mark.parametrize("how", DAMAGE + ("hostile", "not-token-ids"))
def test_damaged_corpus_cache(tokenizer, tmp_path, how):
    from torchrl_lamo.datasets import LanguageCorpus

    text = tmp_path / "a.txt"
    text.write_text("The cat sat on the mat. " * 100)
    c = LanguageCorpus(tokenizer, source="files", files=[text], block_len=32, cache_dir=tmp_path / "cache")
    f = c.cache_path
    if how == "hostile":
        torch.save(_Hostile(), f)
    elif how == "not-token-ids":
        torch.save(torch.full((100,), 10**9, dtype=torch.int64), f)
    else:
        _damage(f, how)
    with pytest.raises(DatasetCorruptError) as info:
        LanguageCorpus(tokenizer, source="files", files=[text], block_len=32, cache_dir=tmp_path / "cache")
    _check_message(info.value, f, "delete the cache file")


# ---------------------------------------------------------------------- 6. non-finite / absurd data


@pytest.mark.parametrize("field, episode, value", [
    ("observations", 2, 1e30), ("observations", 5, float("nan")), ("actions", 1, float("nan")),
    ("actions", 3, 3e7), ("rewards", 6, float("inf")),
])
@pytest.mark.parametrize("cache", [True, False])
def test_non_finite_or_absurd_values_rejected(roots, tmp_path, field, episode, value, cache):
    eps = rollout_episodes()
    arr = getattr(eps[episode], field)
    if field == "rewards":
        arr[1] = value
    else:
        arr[1, 0] = value
    write_dataset(roots, eps)
    label = {"observations": "observation", "actions": "action", "rewards": "reward"}[field]
    with pytest.raises(InvalidDataError) as info:
        load_minari_tensordict("hopper-medium", allow_download=False, cache=cache)
    _check_message(info.value, DATASET_ID, f"episode {episode}, step 1", f"'{label}'")
    assert not list((tmp_path / "cache").rglob("complete.json"))  # bad data never reaches the cache
    with pytest.raises(InvalidDataError):
        LaMoReplayBuffer("hopper-medium", allow_download=False)


def test_final_observation_checked(roots):
    eps = rollout_episodes()
    eps[0].observations[-1, 2] = float("-inf")  # only a next/observation
    write_dataset(roots, eps)
    with pytest.raises(InvalidDataError, match="episode 0.*next observation"):
        load_minari_tensordict("hopper-medium", allow_download=False)


def test_real_mujoco_values_pass(roots):
    write_dataset(roots, rollout_episodes(scale=1.0))  # full-range random actions
    assert load_minari_tensordict("hopper-medium", allow_download=False).shape[0] > 0


def test_tensordict_input_checked():
    from test_sampler import synthetic_loader_td

    td = synthetic_loader_td([5, 6])
    td["observation"][7, 1] = float("nan")
    with pytest.raises(InvalidDataError, match="episode 1, step 2 .*'observation'"):
        LaMoReplayBuffer(td)


# ---------------------------------------------------------------------- 7. stale staging folders


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_generation_folders_removed(roots, random_policy):
    from torchrl_lamo.datasets import generate_dataset

    roots.mkdir(parents=True)
    dead = roots / f".tmp-torchrl_lamo-{_dead_pid()}-abc123"
    live = roots / f".tmp-torchrl_lamo-{os.getpid()}-def456"
    kept = roots / f".tmp-torchrl_lamo-{_dead_pid()}-kept99"
    legacy = roots / ".tmp-torchrl_lamo-k2j3h4"  # an older version's folder: no pid recorded
    for d in (dead, live, kept, legacy):
        (d / "torchrl_lamo" / "hopper" / "medium-v0" / "data").mkdir(parents=True)
    (kept / ".keep").write_text("kept for the user")
    generate_dataset("hopper-medium", transitions=60, policy_file=random_policy, num_envs=2, progress=False)
    assert not dead.exists()
    assert live.exists() and kept.exists() and legacy.exists()
    assert sorted(p.name for p in roots.iterdir() if p.name.startswith(".tmp")) == sorted(
        [live.name, kept.name, legacy.name])  # and the new run left none of its own


def test_stale_cache_staging_removed(tmp_path):
    from torchrl_lamo.datasets._staging import remove_stale_staging, staging_dir

    parent = tmp_path / "x"
    with staging_dir(parent, "cache") as live:
        dead = parent / f".tmp-cache-{_dead_pid()}-zz"
        dead.mkdir()
        assert remove_stale_staging(parent) == [dead]
        assert live.exists()
    assert not live.exists()


# ---------------------------------------------------------------------- 8. tests write only under tmp


def test_roots_point_into_the_session_folder(session_root):
    from torchrl_lamo.datasets.loader import cache_root
    from torchrl_lamo.datasets.resolve import minari_root

    for root in (cache_root(), minari_root()):
        assert root.resolve().is_relative_to(session_root.resolve()), root
        assert not root.resolve().is_relative_to(Path.home() / ".cache")
