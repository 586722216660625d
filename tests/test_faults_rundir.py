"""Fault cases of run folders and of the data a run trains on, through the real command lines of
``examples/offline_{bc,lamo,dt}.py`` (subprocesses, as in ``tests/test_faults_trainer.py``, whose
helpers this file reuses):

* ``--resume`` refuses other data under the dataset's id, and a name that now resolves to
  another id (a canonical dataset appearing beside the sized one the run used);
* a run folder of another script is one line and exit 2, for ``--resume`` and ``--out``, with
  nothing written (file list, bytes and mtimes compared);
* a user's folder is never touched: ``--out`` it is refused unless ``--overwrite``, and
  ``--overwrite`` writes only the run's own file names; ``--overwrite`` of a run starts clean logs;
* the dataset's env id and dimensions are checked against ``--env`` before training.

The jobs start when the module starts, two at a time (about 2 minutes on 2 busy cores).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import rollout_episodes, write_dataset  # noqa: E402
from test_faults_trainer import COMMON, RESUME, _LIVE, _LIVE_LOCK, results, run  # noqa: E402

BC = ["--steps", "6", "--eval-every", "6", "--log-every", "1"]
LIMITS = (30, 40, 25, 50, 20, 35)
# Minari writes under the root named by MINARI_DATASETS_PATH, a process-wide variable: one job at a time.
_WRITING = threading.Lock()


def write_tiny(root: Path, seed: int, dataset_id: str = "torchrl_lamo/hopper/medium-v0") -> None:
    with _WRITING:
        write_dataset(root, rollout_episodes(limits=LIMITS, seed=seed), dataset_id=dataset_id)


# ====================================================================== data
def _episodes(env_id: str, limits, seed: int):
    """Random-action episodes of ``env_id`` (and its spaces), as Minari buffers."""
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    rng, out, spaces = np.random.default_rng(seed), [], None
    for i, limit in enumerate(limits):
        env = gym.make(env_id, max_episode_steps=limit)
        o, _ = env.reset(seed=seed * 100 + i)
        obs, act, rew, term, trunc = [o], [], [], [], []
        while True:
            a = (rng.uniform(-1, 1, size=env.action_space.shape[0]) * 0.3).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            obs.append(o), act.append(a), rew.append(float(r)), term.append(bool(te)), trunc.append(bool(tr))
            if te or tr:
                break
        spaces = (env.observation_space, env.action_space)
        env.close()
        out.append(EpisodeBuffer(id=i, seed=seed * 100 + i, observations=np.stack(obs), actions=np.stack(act),
                                 rewards=rew, terminations=term, truncations=trunc, infos={}))
    return out, spaces


def _write(root: Path, dataset_id: str, env_id: str, *, record_env: bool, seed: int = 0, limits=(20, 30, 25)):
    """A Minari dataset ``dataset_id`` under ``root`` of ``env_id`` episodes; ``record_env=False``:
    only its spaces are recorded, no env id (as a dataset converted by hand)."""
    import minari

    from torchrl_lamo.data_making.generate import using_minari_root

    episodes, (obs_space, act_space) = _episodes(env_id, limits, seed)
    where = {"env": env_id} if record_env else {"observation_space": obs_space, "action_space": act_space}
    with _WRITING, using_minari_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(dataset_id=dataset_id, buffer=episodes, algorithm_name="random",
                                           author="tests", author_email="n/a", code_permalink="tests", **where)


def _env(root: Path) -> dict:
    return {**os.environ, "MINARI_DATASETS_PATH": str(root), "TORCHRL_LAMO_CACHE": str(root / "cache"),
            "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1",
            "TOKENIZERS_PARALLELISM": "false"}


def snapshot(folder: Path) -> dict:
    """``{relative path: (kind, size, mtime_ns, sha1)}`` of ``folder`` and everything under it."""
    out = {}
    for p in [folder, *sorted(folder.rglob("*"))]:
        st = p.lstat()
        digest = hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() and not p.is_symlink() else None
        out[str(p.relative_to(folder))] = ("dir" if p.is_dir() else "file", st.st_size, st.st_mtime_ns, digest)
    return out


def one_error_line(r) -> str:
    assert r.rc == 2, r.describe()
    assert "Traceback" not in r.stderr, r.describe()
    assert len(r.lines) == 1 and r.lines[0].startswith("error:"), r.describe()
    return r.lines[0]


def marker(folder: Path) -> dict | None:
    path = Path(folder) / ".torchrl_lamo_run"
    return json.loads(path.read_text()) if path.exists() else None


def loss_rows(out: Path) -> list[int]:
    path = next(Path(out).glob("logs/*/scalars/train/loss_action.csv"))
    return [int(line.split(",")[0]) for line in path.read_text().splitlines() if line.strip()]


# ====================================================================== jobs
def job_data_changed(tmp: Path):
    """A run on the sized generated dataset (hopper-medium + --generate-transitions 1000, found
    locally), stopped after 2 steps. A copy of its folder is resumed after the dataset was replaced
    by other episodes under the same id; the folder itself after the canonical mujoco/hopper/medium-v0
    appeared, which hopper-medium now resolves to."""
    root, sized = tmp / "minari", "torchrl_lamo/hopper/medium-1k-seed0-v0"
    write_tiny(root, 3, sized)
    env, out, copy = _env(root), tmp / "run", tmp / "copy"
    first = run("offline_bc", COMMON + BC + ["--out", out, "--stop-after", "2", "--generate-transitions", "1000"],
                env, tmp)
    assert first.rc == 0, first.describe()
    pinned = (marker(out) or {}).get("data")
    shutil.copytree(out, copy)
    shutil.rmtree(root / sized)
    write_tiny(root, 4, sized)
    before = snapshot(copy)
    same_id = run("offline_bc", ["--resume", copy, *RESUME], env, tmp)
    after = snapshot(copy)
    write_tiny(root, 5, "mujoco/hopper/medium-v0")
    other_id = run("offline_bc", ["--resume", out, *RESUME], env, tmp)
    return dict(pinned=pinned, same_id=same_id, before=before, after=after, other_id=other_id, out=out)


def job_other_scripts(tmp: Path):
    """A BC run (started in an existing empty folder) and a LaMo run, both stopped; then each
    script is pointed at the other's folder."""
    root = tmp / "minari"
    write_tiny(root, 3)
    env = _env(root)
    bc_run, lamo_run = tmp / "bc-run", tmp / "lamo-run"
    bc_run.mkdir()  # an empty existing folder is fine
    r = run("offline_bc", COMMON + BC + ["--out", bc_run, "--stop-after", "2"], env, tmp)
    assert r.rc == 0, r.describe()
    r = run("offline_lamo", COMMON + ["--out", lamo_run, "--stop-after", "1"], env, tmp)
    assert r.rc == 0, r.describe()
    cases = {
        "bc-resume-lamo": ("offline_bc", ["--resume", lamo_run, *RESUME], lamo_run, "offline_lamo.py"),
        "lamo-resume-bc": ("offline_lamo", ["--resume", bc_run, *RESUME], bc_run, "offline_bc.py"),
        "dt-resume-bc": ("offline_dt", ["--resume", bc_run, *RESUME], bc_run, "offline_bc.py"),
        "dt-out-lamo": ("offline_dt", COMMON + ["--out", lamo_run], lamo_run, "offline_lamo.py"),
    }
    out = {}
    for case, (script, args, folder, owner) in cases.items():
        before = snapshot(folder)
        r = run(script, args, env, tmp)
        out[case] = dict(result=r, before=before, after=snapshot(folder), owner=owner)
    return out


def _user_folder(path: Path, logs: bool) -> Path:
    path.mkdir(parents=True)
    (path / "config.yaml").write_text("learning_rate: 0.1  # my own experiment\n")
    (path / "results.json").write_text(json.dumps({"score": 87.5, "seeds": 3}))
    (path / "curve.png").write_bytes(b"\x89PNG my plot")
    (path / "notes.txt").write_text("do not lose me\n")
    if logs:
        (path / "logs").mkdir()
        (path / "logs" / "mine.csv").write_text("1,0.5\n2,0.25\n")
    return path


def job_user_folders(tmp: Path):
    root = tmp / "minari"
    write_tiny(root, 3)
    env = _env(root)
    with_logs = _user_folder(tmp / "user-with-logs", logs=True)
    plain = _user_folder(tmp / "user-plain", logs=False)
    out = {}
    for case, folder, extra in (("out", with_logs, []), ("overwrite-with-logs", with_logs, ["--overwrite"])):
        before = snapshot(folder)
        r = run("offline_bc", COMMON + ["--out", folder, *extra], env, tmp)
        out[case] = dict(result=r, before=before, after=snapshot(folder))
    notes = (plain / "notes.txt").read_bytes()
    short = ["--steps", "2", "--eval-every", "2", "--log-every", "1"]
    r = run("offline_bc", COMMON + short + ["--out", plain, "--overwrite"], env, tmp)
    out["overwrite-plain"] = dict(result=r, notes_kept=(plain / "notes.txt").read_bytes() == notes,
                                  config=(plain / "config.yaml").read_text(),
                                  marker=marker(plain))
    # --overwrite of a run of ours (the one just written): a clean log, not the old rows then the new ones
    old_rows = loss_rows(plain) if r.rc == 0 else None
    r = run("offline_bc", COMMON + ["--steps", "1", "--eval-every", "1", "--log-every", "1", "--out", plain,
                                    "--overwrite"], env, tmp)
    out["overwrite-ours"] = dict(result=r, old_rows=old_rows, rows=loss_rows(plain) if r.rc == 0 else None)
    return out


def job_env_checks(tmp: Path):
    root = tmp / "minari"
    _write(root, "user/hopper-noenv-v0", "Hopper-v5", record_env=False)
    _write(root, "user/walker-v0", "Walker2d-v5", record_env=True)
    _write(root, "user/walker-noenv-v0", "Walker2d-v5", record_env=False)
    env = _env(root)
    short = ["--steps", "2", "--eval-every", "2"]
    out = {}
    for case, dataset, task in (("hopper-noenv-on-walker2d", "user/hopper-noenv-v0", "walker2d"),
                                ("walker-on-halfcheetah", "user/walker-v0", "halfcheetah"),
                                ("walker-noenv-on-halfcheetah", "user/walker-noenv-v0", "halfcheetah")):
        o = tmp / case
        r = run("offline_bc", COMMON + short + ["--dataset", dataset, "--env", task, "--out", o], env, tmp)
        out[case] = dict(result=r, out=o, results=results(o) if (o / "results.json").exists() else None)
    return out


JOBS = {"data_changed": job_data_changed, "other_scripts": job_other_scripts, "user_folders": job_user_folders, "env_checks": job_env_checks}


@pytest.fixture(scope="module")
def jobs(request, tmp_path_factory):
    here = Path(__file__).resolve()
    wanted = {j for item in request.session.items if Path(str(item.fspath)).resolve() == here
              for j in getattr(item.function, "jobs", ())}
    pool = ThreadPoolExecutor(max_workers=int(os.environ.get("FAULTS_WORKERS", "2")), thread_name_prefix="rundir")
    futures = {name: pool.submit(fn, tmp_path_factory.mktemp(name)) for name, fn in JOBS.items() if name in wanted}
    yield futures
    pool.shutdown(wait=False, cancel_futures=True)
    with _LIVE_LOCK:
        for p in _LIVE:  # only our own subprocesses, by their Popen handle
            if p.poll() is None:
                p.kill()
                p.wait()
    pool.shutdown(wait=True)


def needs(*names):
    def mark(fn):
        fn.jobs = names
        return pytest.mark.slow(fn)
    return mark


def _get(jobs, name):
    return jobs[name].result(timeout=900)


# ====================================================================== 1. the data a run started on
@needs("data_changed")
def test_resume_refuses_other_data_under_the_same_id(jobs):
    got = _get(jobs, "data_changed")
    line = one_error_line(got["same_id"])
    pinned = got["pinned"]
    assert pinned["resolved_id"] == "torchrl_lamo/hopper/medium-1k-seed0-v0" and len(pinned["fingerprint"]) == 32, pinned
    assert "--resume" in line and pinned["resolved_id"] in line and pinned["fingerprint"][:12] in line, line
    assert "--out" in line, line  # what to do
    changed = {k for k in got["before"].keys() | got["after"].keys()
               if got["before"].get(k) != got["after"].get(k) and k not in (".lock", ".")}
    assert not changed, f"the refused resume changed {sorted(changed)}"


@needs("data_changed")
def test_resume_refuses_a_name_that_now_resolves_to_another_id(jobs):
    got = _get(jobs, "data_changed")
    line = one_error_line(got["other_id"])
    assert "torchrl_lamo/hopper/medium-1k-seed0-v0" in line and "mujoco/hopper/medium-v0" in line, line
    assert "aside" in line and "--out" in line, line
    assert results(got["out"])["train"]["steps"] == 2  # nothing trained on the new data


# ====================================================================== 2. another script's run folder
OTHER_CASES = ["bc-resume-lamo", "lamo-resume-bc", "dt-resume-bc", "dt-out-lamo"]


@needs("other_scripts")
@pytest.mark.parametrize("case", OTHER_CASES)
def test_another_scripts_run_folder_is_one_line_and_nothing_written(jobs, case):
    got = _get(jobs, "other_scripts")[case]
    line = one_error_line(got["result"])
    assert got["owner"] in line, line  # names the script that owns the folder
    assert got["after"] == got["before"], "the refused run wrote into the folder: " + str(
        sorted(k for k in got["before"].keys() | got["after"].keys() if got["before"].get(k) != got["after"].get(k)))


# ====================================================================== 3. a user's files
@needs("user_folders")
@pytest.mark.parametrize("case", ["out", "overwrite-with-logs"])
def test_a_users_folder_is_refused_and_untouched(jobs, case):
    got = _get(jobs, "user_folders")[case]
    line = one_error_line(got["result"])
    assert "--out" in line and ("not a torchrl_lamo run folder" in line and "--overwrite" in line
                                if case == "out" else "logs" in line), line
    assert got["after"] == got["before"], "a user's folder was changed"


@needs("user_folders")
def test_overwrite_of_a_users_folder_writes_only_run_files(jobs):
    got = _get(jobs, "user_folders")["overwrite-plain"]
    assert got["result"].rc == 0, got["result"].describe()
    assert got["notes_kept"], "--overwrite deleted or changed a file that is not the run's"
    assert got["config"].startswith("# torchrl_lamo run config"), got["config"]
    assert (got["marker"] or {}).get("algorithm") == "bc", f"no run marker written: {got['marker']}"


@needs("user_folders")
def test_overwrite_of_a_run_starts_clean_logs(jobs):
    got = _get(jobs, "user_folders")["overwrite-ours"]
    assert got["old_rows"] == [1, 2]
    assert got["result"].rc == 0, got["result"].describe()
    assert got["rows"] == [1], f"the new run's log holds {got['rows']} (the old run's rows mixed in)"


# ====================================================================== 4. dataset vs --env
@needs("env_checks")
@pytest.mark.parametrize("case,words", [
    ("hopper-noenv-on-walker2d", ["user/hopper-noenv-v0", "11", "3", "--env walker2d", "17", "6"]),
    ("walker-on-halfcheetah", ["user/walker-v0", "Walker2d-v5", "--env halfcheetah"]),
])
def test_dataset_of_another_env_refused_before_training(jobs, case, words):
    got = _get(jobs, "env_checks")[case]
    line = one_error_line(got["result"])
    for w in words:
        assert w in line, f"{w!r} not named: {line}"
    assert got["results"] is None and "params" not in got["result"].stdout, "it trained before the check"


@needs("env_checks")
def test_dataset_without_env_id_is_accepted_on_its_dimensions_with_a_note(jobs):
    got = _get(jobs, "env_checks")["walker-noenv-on-halfcheetah"]
    r = got["result"]
    assert r.rc == 0, r.describe()
    assert "records no env id" in r.stderr and "--env halfcheetah" in r.stderr, r.describe()
    entry = got["results"]["dataset"]
    assert "records no env id" in entry["note"] and entry["env_check"]["recorded_env_id"] is None, entry


# ====================================================================== in-process: how a folder is recognised
def test_run_folders_are_recognised_and_nothing_else(tmp_path):
    from torchrl_lamo.trainer.run_dir import RunDir, RunExistsError, run_owner

    legacy = tmp_path / "legacy"  # a folder of an earlier version: no marker
    legacy.mkdir()
    (legacy / "results.json").write_text(json.dumps({"algorithm": "lamo", "config": {}, "finished": True}))
    (legacy / "config.yaml").write_text("# torchrl_lamo run config: rerun with --config this-file\nsteps: 2\n")
    assert run_owner(legacy).algorithm == "lamo"
    with pytest.raises(RunExistsError, match="finished run"):
        RunDir(legacy, algorithm="lamo")
    with pytest.raises(RunExistsError, match="offline_lamo.py"):
        RunDir(legacy, algorithm="bc")
    foreign = tmp_path / "foreign"  # a results.json that is not ours
    foreign.mkdir()
    (foreign / "results.json").write_text(json.dumps({"finished": True}))
    assert run_owner(foreign) is None
    with pytest.raises(RunExistsError, match="not a torchrl_lamo run folder"):
        RunDir(foreign, algorithm="bc")
    with RunDir(tmp_path / "new", algorithm="bc") as run:  # marker written at creation
        assert run_owner(run.path).algorithm == "bc"


def test_out_symlinks(tmp_path):
    from torchrl_lamo._utils.errors import UsageError
    from torchrl_lamo.trainer.run_dir import RunDir

    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "missing")
    with pytest.raises(UsageError, match="symbolic link"):
        RunDir(dangling, algorithm="bc")
    assert not (tmp_path / "missing").exists()
    target = tmp_path / "victim.txt"  # a .lock planted as a link: the pid is never written through it
    target.write_text("precious\n")
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / ".lock").symlink_to(target)
    with pytest.raises(UsageError, match="lock"):
        RunDir(folder, algorithm="bc", overwrite=True)
    assert target.read_text() == "precious\n"


def test_pinned_data_of_a_folder_of_an_earlier_version(tmp_path):
    """A folder without the marker pins the id its results.json records (no fingerprint: the
    resume then records one); the marker's pin wins once written."""
    from torchrl_lamo.trainer.run_dir import RunDir

    folder = tmp_path / "legacy"
    with RunDir(folder, algorithm="bc") as run:
        (folder / ".torchrl_lamo_run").unlink()
        (folder / "results.json").write_text(json.dumps({"algorithm": "bc", "config": {}, "dataset": {
            "dataset": "torchrl_lamo/hopper/medium-v0"}}))
        assert run.pinned_data() == {"resolved_id": "torchrl_lamo/hopper/medium-v0", "fingerprint": None,
                                     "pinned": "results.json"}
        run.pin_data({"resolved_id": "torchrl_lamo/hopper/medium-v0", "fingerprint": "f" * 32})
        assert run.pinned_data()["fingerprint"] == "f" * 32
        assert json.loads((folder / ".torchrl_lamo_run").read_text())["algorithm"] == "bc"


def test_the_same_checkpoint_is_the_same_bytes(tmp_path):
    """safetensors keeps the metadata in a Rust HashMap, whose order changes from call to call: the
    same weights and metadata must still be written as the same bytes (a checkpoint's hash, or a
    byte compare of two runs, says "same" only then), and read back as written."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import load, save

    from torchrl_lamo._utils.io import canonical_safetensors
    from torchrl_lamo.trainer import run_dir as rd

    weights = {f"layer{i}.{k}": torch.arange(6.0).reshape(2, 3) * i for i in range(4) for k in ("w", "b")}
    weights["steps"] = torch.tensor([7], dtype=torch.int64)
    meta = {k: f"value-{k}" for k in ("name", "env", "seed", "ratio", "preset", "config", "format", "é")}
    blobs = []
    for i in range(6):
        with rd.RunDir(tmp_path / f"r{i}") as run:
            run.save_checkpoint(weights, {"step": 3}, meta)
        blobs.append((tmp_path / f"r{i}" / rd.WEIGHTS).read_bytes())
    assert all(b == blobs[0] for b in blobs), "the same checkpoint was written as different bytes"
    with safe_open(str(tmp_path / "r0" / rd.WEIGHTS), framework="pt") as f:
        assert f.metadata() == {**meta, "step": "3"}
        assert {k: f.get_tensor(k) for k in f.keys()}.keys() == weights.keys()
    raw = save(weights, metadata=meta)
    again = canonical_safetensors(raw)
    assert len(again) % 8 == len(raw) % 8 == 0 and again[8:].startswith(b'{"__metadata__":{"config"')
    got = load(again)
    assert got.keys() == weights.keys() and all(torch.equal(got[k], weights[k]) for k in weights)
