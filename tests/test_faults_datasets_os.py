"""OS faults of the datasets CLI and data layer (issue 24, item 5): read-only / unwritable / full
data and cache roots, signals and ``kill -9`` during ``python -m torchrl_lamo.datasets generate``,
two generators of one dataset at once, bad ``generate`` arguments.

Subprocess tests run the real command line with the session's temporary roots (never
``~/.minari``). Read-only and full file systems are real ones where the test runs as root (a
private mount namespace, ``unshare -m``: a read-only bind mount, a small tmpfs; nothing is
mounted outside the child), a mode-0o555 folder otherwise; tests that need a mount are skipped
where ``unshare`` cannot make one.
"""
from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import rollout_episodes, write_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 240
CLI = [sys.executable, "-m", "torchrl_lamo.datasets"]
SIZED_2K = "torchrl_lamo/hopper/medium-2k-seed0-v0"


# ---------------------------------------------------------------------- helpers
def _env(minari: Path, cache: Path) -> dict:
    return {**os.environ, "MINARI_DATASETS_PATH": str(minari), "TORCHRL_LAMO_CACHE": str(cache),
            "PYTHONUNBUFFERED": "1"}


def _start(cmd, env, log: Path, **kw) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    out, err = open(log.with_suffix(".out"), "w"), open(log.with_suffix(".err"), "w")
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=err, **kw)


def _finish(p: subprocess.Popen, log: Path, timeout: float = TIMEOUT) -> tuple[int, str, str]:
    try:
        rc = p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        rc = p.wait()
    return rc, log.with_suffix(".out").read_text(errors="replace"), log.with_suffix(".err").read_text(errors="replace")


def _run(cmd, env, log: Path, timeout: float = TIMEOUT) -> tuple[int, str, str]:
    return _finish(_start(cmd, env, log), log, timeout)


def _lines(stderr: str) -> list[str]:
    """stderr without tqdm's progress bars (carriage-return redraws)."""
    out = []
    for line in stderr.replace("\r", "\n").splitlines():
        line = line.strip()
        if line and not line.startswith("generate Hopper"):
            out.append(line)
    return out


def _describe(rc, out, err) -> str:
    return f"rc={rc}\n--- stdout\n{out[-1500:]}\n--- stderr\n{err[-3000:]}"


def _leftovers(root: Path) -> list[str]:
    """Staging folders, kept copies and lock files anywhere under ``root``."""
    if not root.exists():
        return []
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")
                  if p.name.startswith(".tmp-") or p.name in (".keep", ".torchrl_lamo-locks") or p.suffix == ".lock")


def _datasets(root: Path) -> list[str]:
    return sorted(str(p.parent.relative_to(root)) for p in root.rglob("data") if p.is_dir()
                  and not any(part.startswith(".") for part in p.relative_to(root).parts))


def _wait_for(cond, p: subprocess.Popen, what: str, timeout: float = 180) -> None:
    t0 = time.monotonic()
    while not cond():
        if p.poll() is not None:
            raise AssertionError(f"the process ended (rc={p.returncode}) before {what}")
        if time.monotonic() - t0 > timeout:
            p.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def _collecting(log: Path, root: Path) -> bool:
    """Collection is under way: its progress bar is shown and its staging folder exists."""
    err = log.with_suffix(".err")
    return err.exists() and "generate Hopper-v5:" in err.read_text(errors="replace") and root.is_dir() and \
        any(p.name.startswith(".tmp-torchrl_lamo-") for p in root.iterdir())


def _mount_wrap(cmd: list, mounts: list[str]) -> list:
    """``cmd`` run in a private mount namespace after the shell ``mounts`` (root only)."""
    script = " && ".join(mounts) + ' && exec "$@"'
    return ["unshare", "-m", "--propagation", "private", "sh", "-c", script, "sh", *map(str, cmd)]


def _can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    try:
        return subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                              capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


CAN_MOUNT = _can_mount()
needs_mount = pytest.mark.skipif(not CAN_MOUNT, reason="needs root and `unshare -m` (private mounts)")


def _read_only(cmd: list, folder: Path) -> list:
    """``cmd`` with ``folder`` read-only: a read-only bind mount (root) or mode 0o555."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0:
        if not CAN_MOUNT:
            pytest.skip("root ignores file modes and `unshare -m` is not available for a read-only mount")
        q = shlex.quote(str(folder))
        return _mount_wrap(cmd, [f"mount --bind {q} {q}", f"mount -o remount,bind,ro {q}"])
    folder.chmod(0o555)
    return cmd


def _tmpfs(cmd: list, folder: Path, size: str) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    return _mount_wrap(cmd, [f"mount -t tmpfs -o size={size} tmpfs {shlex.quote(str(folder))}"])


@pytest.fixture
def roots(tmp_path, monkeypatch):
    minari, cache = tmp_path / "minari", tmp_path / "cache"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari))
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(cache))
    yield minari, cache
    for p in (minari, cache):  # a test may leave a folder read-only (mode 0o555)
        if p.exists():
            p.chmod(0o755)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny hopper dataset folder (6 short episodes), read from tests that need data to load."""
    root = tmp_path_factory.mktemp("tiny")
    return write_dataset(root, rollout_episodes(limits=(30, 40, 25, 50, 20, 35), seed=3))


def _size(path) -> int:
    from torchrl_lamo.datasets import load_minari_tensordict

    return int(load_minari_tensordict(path, cache=False).shape[0])


def _no_collection(monkeypatch):
    """Make any collection an error: what must be refused before it starts fails the test loudly."""
    import torchrl_lamo.data_making.generate as gen

    def collect(*a, **k):
        raise AssertionError("collection started before the root was checked")

    monkeypatch.setattr(gen, "collect_episodes", collect)


# ---------------------------------------------------------------------- 1. unwritable Minari root: before any work
@pytest.mark.parametrize("layout", ["file", "under-file"])
def test_generate_into_a_file_root_refused_before_collecting(roots, tmp_path, monkeypatch, capsys, layout):
    from torchrl_lamo.data_making.cli import main

    _no_collection(monkeypatch)
    f = tmp_path / "afile"
    f.write_text("a user's file\n")
    out = f if layout == "file" else f / "sub"
    assert main(["generate", "hopper-medium", "--transitions", "200", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(f) in err[0] and "--out" in err[0], err
    assert f.read_text() == "a user's file\n"


def test_minari_root_env_a_file_refused_before_collecting(roots, tmp_path, monkeypatch, capsys):
    from torchrl_lamo.data_making.cli import main

    _no_collection(monkeypatch)
    f = tmp_path / "afile"
    f.write_text("x")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(f))
    assert main(["generate", "hopper-medium", "--transitions", "200"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MINARI_DATASETS_PATH" in err[0] and str(f) in err[0], err


@pytest.mark.slow
def test_generate_into_a_read_only_root_refused_before_collecting(roots, tmp_path):
    minari, cache = roots
    ro = tmp_path / "ro"
    # 200,000 transitions: minutes of collection on today's code before the write fails
    cmd = _read_only([*CLI, "generate", "hopper-medium", "--transitions", "200000"], ro)
    rc, out, err = _run(cmd, _env(ro, cache), tmp_path / "logs" / "ro", timeout=90)
    lines = _lines(err)
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), _describe(rc, out, err)
    assert str(ro) in lines[0] and "MINARI_DATASETS_PATH" in lines[0] and "nothing was generated" in lines[0]
    assert "generate Hopper-v5" not in err, "collection started"
    assert not list(ro.iterdir())


@needs_mount
@pytest.mark.slow
def test_generate_on_a_full_disk_refused_before_collecting(roots, tmp_path):
    minari, cache = roots
    small = tmp_path / "small"
    cmd = _tmpfs([*CLI, "generate", "hopper-medium", "--transitions", "200000"], small, "2m")
    rc, out, err = _run(cmd, _env(small, cache), tmp_path / "logs" / "full", timeout=90)
    lines = _lines(err)
    assert rc == 2 and len(lines) == 1 and "MiB free" in lines[0] and str(small) in lines[0], _describe(rc, out, err)
    assert "generate Hopper-v5" not in err


# ---------------------------------------------------------------------- 2. read-only / unwritable cache
def test_cache_root_a_file_falls_back_with_one_note(roots, tiny, tmp_path, monkeypatch, capsys):
    from torchrl_lamo.datasets import load_minari_tensordict

    f = tmp_path / "cachefile"
    f.write_text("x")
    monkeypatch.setenv("TORCHRL_LAMO_CACHE", str(f))
    td = load_minari_tensordict(tiny)
    ref = load_minari_tensordict(tiny, cache=False)
    assert (td["observation"] == ref["observation"]).all() and (td["next", "reward"] == ref["next", "reward"]).all()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("note: ") and "TORCHRL_LAMO_CACHE" in err[0], err
    assert f.read_text() == "x"


@pytest.mark.slow
def test_read_only_cache_root_loads_with_one_note(roots, tiny, tmp_path):
    minari, _ = roots
    ro = tmp_path / "ro-cache"
    cmd = _read_only([*CLI, "info", str(tiny)], ro)
    rc, out, err = _run(cmd, _env(minari, ro), tmp_path / "logs" / "rocache", timeout=120)
    lines = _lines(err)
    assert rc == 0 and len(lines) == 1 and lines[0].startswith("note: "), _describe(rc, out, err)
    assert json.loads(out)["num_transitions"] == _size(tiny)
    assert not list(ro.iterdir())


@needs_mount
@pytest.mark.slow
def test_cache_on_a_full_disk_loads_with_one_note(roots, tiny, tmp_path):
    """A memory map written on a full disk is a SIGBUS, not an error: the space is checked first."""
    minari, _ = roots
    small = tmp_path / "small-cache"
    cmd = _tmpfs([*CLI, "info", str(tiny)], small, "16k")
    rc, out, err = _run(cmd, _env(minari, small), tmp_path / "logs" / "fullcache", timeout=120)
    lines = _lines(err)
    assert rc == 0 and len(lines) == 1 and "MiB free" in lines[0], _describe(rc, out, err)
    assert json.loads(out)["num_transitions"] == _size(tiny)


def test_two_loaders_build_one_cache(roots, tiny, monkeypatch):
    """The second builder finds the first one's cache in place (no folder swapped under a reader)."""
    import torchrl_lamo.datasets.loader as loader

    writes = []
    real = loader._write_cache

    def counting(td, target, resolved):
        writes.append(target)
        return real(td, target, resolved)

    monkeypatch.setattr(loader, "_write_cache", counting)
    a = loader.load_minari_tensordict(tiny)
    b = loader.load_minari_tensordict(tiny)
    assert len(writes) == 1 and (a["observation"] == b["observation"]).all()
    assert not _leftovers(roots[1])


# ---------------------------------------------------------------------- 3. bad generate arguments
@pytest.mark.parametrize("args, flag", [(["--num-envs", "5000"], "--num-envs"), (["--num-envs", "0"], "--num-envs"),
                                        (["--workers", "-1"], "--workers"), (["--transitions", "0"], "--transitions"),
                                        (["--seed", "-1"], "--seed")])
def test_bad_generate_args_one_line_before_work(roots, monkeypatch, capsys, args, flag):
    from torchrl_lamo.data_making.cli import main

    _no_collection(monkeypatch)
    try:
        rc = main(["generate", "hopper-medium", *args])
    except SystemExit as e:  # argparse's own range checks exit 2
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and flag in err[-1] and err[-1].count("\n") == 0, err
    assert not roots[0].exists() or not list(roots[0].iterdir())


# ---------------------------------------------------------------------- 4. signals and kill -9 during generate
# Long enough that the signal lands inside collection: an idle Zen 4 collects ~7K steps/s, so 40K
# once ended (written, exit 0) before the test's SIGINT was handled. The tests stop it early.
GEN_LONG = ["generate", "hopper-medium", "--transitions", "300000", "--num-envs", "8"]


@pytest.mark.slow
@pytest.mark.parametrize("sig, code, sigint_at_start", [
    (signal.SIGINT, 130, signal.SIG_DFL), (signal.SIGTERM, 143, signal.SIG_DFL),
    # how a shell starts a background job (`cmd &`): Python then never raises KeyboardInterrupt
    (signal.SIGINT, 130, signal.SIG_IGN)], ids=["SIGINT", "SIGTERM", "SIGINT-background-job"])
def test_signal_during_generate_exits_with_one_line(roots, tmp_path, sig, code, sigint_at_start):
    minari, cache = roots
    log = tmp_path / "logs" / "sig"
    # set explicitly: the child inherits an ignored SIGINT from a suite that was itself started with `&`
    p = _start([*CLI, *GEN_LONG], _env(minari, cache), log,
               preexec_fn=lambda: signal.signal(signal.SIGINT, sigint_at_start))
    _wait_for(lambda: _collecting(log, minari), p, "collection to start")
    p.send_signal(sig)
    rc, out, err = _finish(p, log)
    lines = _lines(err)
    assert rc == code and len(lines) == 1, _describe(rc, out, err)
    assert lines[0].startswith(f"interrupted ({signal.Signals(sig).name})") and "Traceback" not in err
    assert _datasets(minari) == [] and _leftovers(minari) == [], os.listdir(minari)


def _maps_torch(p: subprocess.Popen) -> bool:
    try:
        return "libtorch" in Path(f"/proc/{p.pid}/maps").read_text()
    except OSError:  # exited
        return True


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
@pytest.mark.parametrize("after_s", [0.0, 0.3, 0.8])
def test_sigint_while_the_command_is_still_importing_is_one_line(roots, tmp_path, after_s):
    """Ctrl-C while torch (and then the generator) is being imported: the command has installed
    its handler before any heavy import (the datasets packages import their modules on first
    use), so it is the same one line and exit 130, never a KeyboardInterrupt traceback, and
    never CPython's exit by SIGINT (-2) that a KeyboardInterrupt raised inside an extension's
    own Python code can leave behind even when it is caught."""
    minari, cache = roots
    log = tmp_path / "logs" / "early"
    p = _start([*CLI, *GEN_LONG], _env(minari, cache), log,
               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    _wait_for(lambda: _maps_torch(p), p, "torch to be loading")
    time.sleep(after_s)
    p.send_signal(signal.SIGINT)
    rc, out, err = _finish(p, log)
    lines = _lines(err)
    assert rc == 130 and len(lines) == 1 and lines[0].startswith("interrupted (SIGINT)"), _describe(rc, out, err)
    assert _datasets(minari) == [] and _leftovers(minari) == [], os.listdir(minari)


@pytest.mark.slow
def test_kill_9_during_generate_then_rerun(roots, tmp_path):
    minari, cache = roots
    log = tmp_path / "logs" / "k9"
    args = ["generate", "hopper-medium", "--transitions", "3000", "--num-envs", "8"]
    p = _start([*CLI, *args], _env(minari, cache), log)
    _wait_for(lambda: _collecting(log, minari), p, "collection to start")
    p.kill()
    p.wait()
    assert _datasets(minari) == []
    stale = [d for d in minari.iterdir() if d.name.startswith(".tmp-")]
    assert stale, "a staging folder of the killed run is expected"
    rc, out, err = _run([*CLI, *args], _env(minari, cache), tmp_path / "logs" / "k9-rerun")
    assert rc == 0, _describe(rc, out, err)
    assert _datasets(minari) == ["torchrl_lamo/hopper/medium-3k-seed0-v0"]
    assert _leftovers(minari) == [] and not any(d.exists() for d in stale)


# ---------------------------------------------------------------------- 5. two generators of one dataset at once
def _together(n: int, argv_of, env, logdir: Path, run: str = "module") -> list[tuple[int, str, str]]:
    """Start ``n`` processes that import the package first, then run the real command line at the
    same instant (a go-file), so that they really overlap whatever their import times."""
    go = logdir / "go"
    procs = []
    for i in range(n):
        argv = argv_of(i)
        if run == "module":
            start = f"import runpy; sys.argv = {['python -m torchrl_lamo.datasets', *argv]!r}; " \
                    "runpy.run_module('torchrl_lamo.datasets', run_name='__main__', alter_sys=True)"
        else:
            start = f"import runpy; sys.argv = {[run, *argv]!r}; runpy.run_path({run!r}, run_name='__main__')"
        code = ("import os, sys, time; import torchrl_lamo.data_making.generate, torchrl_lamo.datasets.frame_buffer\n"
                f"while not os.path.exists({str(go)!r}): time.sleep(0.02)\n" + start)
        log = logdir / f"p{i}"
        procs.append((_start([sys.executable, "-c", code], env, log), log))
    time.sleep(1.0)
    deadline = time.monotonic() + 120
    while any(not log.with_suffix(".err").exists() for _, log in procs) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(8.0 if run == "module" else 12.0)  # imports (seconds on a busy machine)
    go.write_text("go")
    return [_finish(p, log) for p, log in procs]


@pytest.mark.slow
def test_two_generate_commands_at_once(roots, tmp_path):
    minari, cache = roots
    res = _together(2, lambda i: ["generate", "hopper-medium", "--transitions", "2000"], _env(minari, cache),
                    tmp_path / "logs")
    for r in res:
        assert r[0] == 0, _describe(*r)
    infos = [json.loads(r[1]) for r in res]
    assert infos[0] == infos[1] and infos[0]["path"] == str(minari / SIZED_2K)
    assert _datasets(minari) == [SIZED_2K]
    assert _leftovers(minari) == [] and _leftovers(cache) == []
    waited = [r for r in res if "waiting for it" in r[2]]
    assert len(waited) == 1 and "using it" in waited[0][2], [_lines(r[2]) for r in res]


@pytest.mark.slow
def test_two_trainers_generating_one_dataset_at_once(roots, tmp_path):
    minari, cache = roots
    outs = [tmp_path / f"run{i}" for i in range(2)]
    res = _together(2, lambda i: ["--preset", "smoke", "--threads", "1", "--no-progress", "--generate-transitions",
                                  "3000", "--out", str(outs[i])], _env(minari, cache), tmp_path / "logs",
                    run="examples/offline_bc.py")
    for r in res:
        assert r[0] == 0 and "Traceback" not in r[2], _describe(*r)
    assert _datasets(minari) == ["torchrl_lamo/hopper/medium-3k-seed0-v0"]
    assert _leftovers(minari) == [] and _leftovers(cache) == []
    results = [json.loads((o / "results.json").read_text()) for o in outs]
    ds = [r.get("dataset") or {} for r in results]
    assert ds[0].get("fingerprint") == ds[1].get("fingerprint") and ds[0].get("fingerprint"), ds
    generated = sorted(bool(d.get("generated_this_run")) for d in ds)
    assert generated == [False, True], ds


def test_appeared_dataset_of_another_generation_is_refused(roots, tmp_path, monkeypatch):
    """A dataset that appears under the id while waiting, but from another policy, is not taken as ours."""
    from torchrl_lamo.data_making import generate as gen
    from torchrl_lamo.datasets.errors import DatasetExistsError

    minari, _ = roots
    final = minari / "torchrl_lamo/hopper/medium-150-seed0-v0"
    (final / "data").mkdir(parents=True)
    (final / "data" / "metadata.json").write_text(json.dumps({"torchrl_lamo": json.dumps(
        {"seed": 0, "requested_transitions": 150, "policy_file": "other.safetensors", "num_envs": 32})}))
    request = gen._request(gen.get_task("hopper"), 0, 150, None, 32)
    with pytest.raises(DatasetExistsError, match="another generation .*policy_file"):
        gen._existing(final, request, exist_ok=True, appeared=True)
    meta = json.loads((final / "data" / "metadata.json").read_text())
    meta["torchrl_lamo"] = json.dumps({**json.loads(meta["torchrl_lamo"]), "policy_file": "hopper-medium.safetensors"})
    (final / "data" / "metadata.json").write_text(json.dumps(meta))
    assert gen._existing(final, request, exist_ok=True, appeared=True) == final  # the same generation: used


@pytest.mark.slow
def test_trainer_interrupted_while_generating_then_rerun(roots, tmp_path):
    """SIGTERM while ``--generate-transitions`` collects: exit 143, no dataset or staging folder left;
    the same command again generates and trains."""
    minari, cache = roots
    out = tmp_path / "run"
    cmd = [sys.executable, "examples/offline_bc.py", "--preset", "smoke", "--threads", "1", "--no-progress",
           "--generate-transitions", "6000", "--out", str(out)]
    log = tmp_path / "logs" / "tr"
    p = _start(cmd, _env(minari, cache), log)
    _wait_for(lambda: minari.is_dir() and any(d.name.startswith(".tmp-torchrl_lamo-") for d in minari.iterdir()),
              p, "the generation's staging folder")
    p.send_signal(signal.SIGTERM)
    rc, o, err = _finish(p, log)
    assert rc == 143 and "Traceback" not in err, _describe(rc, o, err)
    assert _datasets(minari) == [] and _leftovers(minari) == []
    rc, o, err = _run(cmd, _env(minari, cache), tmp_path / "logs" / "tr-rerun")
    assert rc == 0, _describe(rc, o, err)
    assert json.loads((out / "results.json").read_text())["dataset"]["generated_this_run"] is True
    assert _datasets(minari) == ["torchrl_lamo/hopper/medium-6k-seed0-v0"] and _leftovers(minari) == []
