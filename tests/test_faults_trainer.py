"""Fault cases of the offline trainers, through the real command line of
``examples/offline_{lamo,dt,bc}.py`` (subprocesses, cwd = the repository root) on a tiny
generated hopper dataset:

* real SIGINT / SIGTERM at seeded random points inside training steps, during an
  evaluation, twice in a row, and ``kill -9``: ``--resume`` must give the unbroken run's
  losses, evaluations and score exactly;
* two runs into one ``--out`` (flock, holder's pid, released by ``kill -9``);
* an unwritable ``--out``, bad flags, ``--help`` without torch, corrupt checkpoints, and what
  an existing run folder allows (finished / unfinished, ``--overwrite``).

Every scenario is a *job* that starts when the module starts, two at a time (a thread pool
of subprocesses), so the file takes about 3 minutes on 2 busy cores; each test waits for its
own job and checks it. Interrupt points come from ``FAULTS_SEED`` (default 0) and are part of
every assertion message. Interrupts are timed from the run's own CSV log
(``logs/**/train/loss_action.csv`` gets a line per step): the signal goes out a random
fraction of a step after step ``k`` was logged, so it lands inside step ``k + 1``.
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from _tiny_minari import rollout_episodes, write_dataset  # noqa: E402

SEED = int(os.environ.get("FAULTS_SEED", "0"))
WORKERS = int(os.environ.get("FAULTS_WORKERS", "2"))
PROC_TIMEOUT = 240  # seconds for any one subprocess
COMMON = ["--preset", "smoke", "--threads", "1", "--no-progress"]
RESUME = ["--threads", "1", "--no-progress"]
BIG = "1000"  # a checkpoint interval no run reaches: only signals and evaluations save

# name -> (script, flags, steps, eval_every). Larger batches than the smoke preset's so that a
# step lasts long enough (~0.05-0.1 s on one core) for a signal to land inside it.
RUNS = {
    "lamo": ("offline_lamo", ["--batch-size", "256", "--steps", "24", "--eval-every", "12", "--log-every", "1",
                              "--checkpoint-every", BIG, "--seed", "1"], 24, 12),
    # evaluation dominates: 20 episodes per target, episodes up to 1000 steps
    "lamo_eval": ("offline_lamo", ["--batch-size", "64", "--steps", "8", "--eval-every", "4", "--eval-episodes", "20",
                                   "--eval-max-steps", "1000", "--log-every", "1", "--checkpoint-every", BIG], 8, 4),
    "dt": ("offline_dt", ["--batch-size", "1024", "--steps", "30", "--eval-every", "15", "--log-every", "1",
                          "--checkpoint-every", BIG, "--seed", "2"], 30, 15),
    "bc": ("offline_bc", ["--batch-size", "65536", "--steps", "40", "--eval-every", "20", "--log-every", "1",
                          "--checkpoint-every", BIG, "--seed", "3"], 40, 20),
}


# ====================================================================== processes
@dataclass
class Result:
    cmd: list
    rc: int
    stdout: str
    stderr: str
    seconds: float

    def describe(self) -> str:
        return (f"$ {' '.join(map(str, self.cmd))}\nrc={self.rc} ({self.seconds:.1f} s)\n"
                f"--- stdout (tail)\n{self.stdout[-1500:]}\n--- stderr (tail)\n{self.stderr[-2500:]}")

    @property
    def lines(self) -> list[str]:
        return self.stderr.strip().splitlines()


_LIVE: list[subprocess.Popen] = []
_LIVE_LOCK = threading.Lock()


class Proc:
    """One script run in the background, stdout/stderr into files (no pipe can fill up)."""

    _n, _n_lock = 0, threading.Lock()

    def __init__(self, script: str, args, env: dict, logdir: Path, cmd: list | None = None):
        with Proc._n_lock:
            Proc._n += 1
            n = Proc._n
        logdir.mkdir(parents=True, exist_ok=True)
        self.out_path, self.err_path = logdir / f"p{n}.out", logdir / f"p{n}.err"
        self.cmd = cmd or [sys.executable, f"examples/{script}.py", *map(str, args)]
        self.t0 = time.monotonic()
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.p = subprocess.Popen(self.cmd, cwd=ROOT, env=env, stdout=out, stderr=err)
        with _LIVE_LOCK:
            _LIVE.append(self.p)
        self.pid = self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def send(self, sig: int) -> None:
        os.kill(self.pid, sig)  # only this process of ours

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def wait(self, timeout: float = PROC_TIMEOUT) -> Result:
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            rc = self.p.wait()
        return Result(self.cmd, rc, self.stdout(), self.err_path.read_text(errors="replace"),
                      time.monotonic() - self.t0)


def run(script: str, args, env: dict, logdir: Path, cmd: list | None = None) -> Result:
    return Proc(script, args, env, logdir, cmd).wait()


class StepWatch:
    """The steps one process logs: the lines it appends to ``loss_action.csv`` (a resumed run
    appends to the file of the run it continues, so only the bytes after ``offset`` count)."""

    def __init__(self, out: Path):
        self.out, self.path = Path(out), None
        self.path = self._find()
        self.offset = self.path.stat().st_size if self.path is not None else 0

    def _find(self):
        if self.path is None:
            self.path = next((self.out / "logs").rglob("train/loss_action.csv"), None) \
                if (self.out / "logs").exists() else None
        return self.path

    def last(self) -> int | None:
        if self._find() is None:
            return None
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = f.read()
        lines = [ln for ln in data.split(b"\n")[:-1] if ln.strip()]  # complete lines only
        return int(lines[-1].split(b",")[0]) if lines else None

    def wait(self, step: int, proc: Proc, timeout: float = 180) -> float:
        """Block until this process logged ``step``; returns the time it was seen."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            last = self.last()
            if last is not None and last >= step:
                return time.monotonic()
            if not proc.alive():
                raise RuntimeError(f"the run ended before step {step} was logged:\n{proc.wait().describe()}")
            time.sleep(0.002)
        raise RuntimeError(f"step {step} not logged within {timeout} s")


def wait_until(cond, proc: Proc, what: str, timeout: float = 180) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return
        if not proc.alive():
            raise RuntimeError(f"the run ended before {what}:\n{proc.wait().describe()}")
        time.sleep(0.002)
    raise RuntimeError(f"no {what} within {timeout} s")


def signal_inside_step(proc: Proc, watch: StepWatch, k: int, frac: float, sigs=(signal.SIGINT,),
                       gap: float = 0.0) -> tuple[float, bool]:
    """Send ``sigs`` (``gap`` step-lengths apart) ``frac`` of a step after step ``k`` was logged:
    inside step ``k + 1``. The step length is measured live (steps ``k - 1`` -> ``k``). Returns it
    and ``late``: step ``k + 1`` was already logged when the last signal went out (on a loaded
    machine the measured step can be a slow one), so the signals may have landed elsewhere."""
    t_prev = watch.wait(k - 1, proc)
    t_k = watch.wait(k, proc)
    step_s = max(t_k - t_prev, 0.02)
    time.sleep(frac * step_s)
    for i, sig in enumerate(sigs):
        if i:
            time.sleep(gap * step_s)
        proc.send(sig)
    return step_s, (watch.last() or 0) > k


def results(out: Path) -> dict:
    return json.loads((Path(out) / "results.json").read_text())


def pick_step(rng: random.Random, start: int, steps: int, every: int, span: int = 5) -> int:
    """A step ``k`` in ``[start + 2, start + 2 + span)`` (two steps logged by this process, so the
    step length is measured) with no evaluation right before, at, or after it."""
    ok = [k for k in range(start + 2, steps - 2) if all((k + d) % every for d in (-1, 0, 1))]
    near = [k for k in ok if k < start + 2 + span]
    return rng.choice(near or ok)


def same_run(got: dict, ref: dict) -> str | None:
    """``None`` when ``got`` has the unbroken run's losses at every step, evaluations and score."""
    if not got.get("finished"):
        return "the resumed run did not finish"
    if got["train_log"] != ref["train_log"]:
        a, b = got["train_log"], ref["train_log"]
        i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
        return (f"train_log differs first at row {i}: resumed {a[i] if i < len(a) else None} vs unbroken "
                f"{b[i] if i < len(b) else None} ({len(a)} vs {len(b)} rows)")
    ev = lambda r: [(e["step"], e["target_return"], e["episodes"]) for e in r["evals"]]  # noqa: E731
    if ev(got) != ev(ref):
        return f"evals differ: resumed {[e[:2] for e in ev(got)]} vs unbroken {[e[:2] for e in ev(ref)]}"
    if got["score"] != ref["score"]:
        return f"score differs: {got['score']} vs {ref['score']}"
    return None


def csv_logs(out: Path) -> dict:
    """``{relative path: text}`` of a run's CSV scalar files (``logs/<name>/scalars/**.csv``)."""
    return {str(p.relative_to(out)): p.read_text() for p in sorted(Path(out).glob("logs/*/scalars/**/*.csv"))}


def same_logs(out: Path, ref_out: Path) -> str | None:
    """``None`` when a resumed run's CSV logs equal the unbroken run's, row for row (the steps a
    resume trains again are cut from the files first, so none is repeated)."""
    got, ref = csv_logs(out), csv_logs(ref_out)
    if not ref:
        return "the unbroken run wrote no CSV logs"
    if got.keys() != ref.keys():
        return f"CSV files differ: {sorted(got.keys() ^ ref.keys())}"
    for k in ref:
        if got[k] != ref[k]:
            a, b = got[k].splitlines(), ref[k].splitlines()
            i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
            return (f"{k} differs first at row {i}: resumed {a[i] if i < len(a) else None!r} vs unbroken "
                    f"{b[i] if i < len(b) else None!r} ({len(a)} vs {len(b)} rows)")
    return None


def tree(folder: Path) -> dict:
    """``{relative path: sha1}`` of the files under ``folder`` (the lock file's pid aside)."""
    return {str(p.relative_to(folder)): ("lock" if p.name == ".lock" else hashlib.sha1(p.read_bytes()).hexdigest())
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ====================================================================== jobs
class Ctx:
    """What a job gets: the environment of the subprocesses, its own folder, the other jobs."""

    def __init__(self, env: dict, tmp: Path, futures: dict):
        self.env, self.tmp, self.futures = env, tmp, futures

    def ref(self, name: str) -> tuple[Path, dict]:
        return self.futures[f"ref_{name}"].result()


def job_ref(name):
    def job(c: Ctx):
        script, flags, *_ = RUNS[name]
        out = c.tmp / "unbroken"
        r = run(script, COMMON + flags + ["--out", out], c.env, c.tmp)
        assert r.rc == 0, f"unbroken reference run {name} failed:\n{r.describe()}"
        return out, results(out)
    return job


def _resume_to_end(c: Ctx, script: str, out: Path) -> Result:
    return run(script, ["--resume", out, *RESUME], c.env, c.tmp)


def job_signals(name: str, sigs: list):
    """Interrupt one run at len(sigs) random points inside steps (each resumed), then finish it.

    On a loaded machine the signal can go out after step ``k + 1`` was already logged (the step
    measured before it was a slow one): such a point is kept as ``late`` (checked for what holds
    wherever a signal lands) and its signal is tried again, at most twice in a job."""
    def job(c: Ctx):
        script, flags, steps, every = RUNS[name]
        rng = random.Random(f"{SEED}-signals-{name}")
        out, start, points, todo, retries = c.tmp / "run", 0, [], list(sigs), 2
        while todo:
            sig = todo[0]
            try:
                k, frac = pick_step(rng, start, steps, every), rng.uniform(0.05, 0.9)
            except IndexError:  # no step left to signal in
                break
            args = COMMON + flags + ["--out", out] if not points else ["--resume", out, *RESUME]
            watch = StepWatch(out)
            p = Proc(script, args, c.env, c.tmp)
            step_s, late = signal_inside_step(p, watch, k, frac, (sig,))
            r = p.wait()
            stopped = results(out)["train"]["steps"] if (out / "results.json").exists() else None
            points.append(dict(signal=signal.Signals(sig).name, after_step=k, fraction=round(frac, 3),
                               step_s=round(step_s, 3), stopped_at=stopped, result=r, late=late))
            if r.rc != 128 + sig or stopped is None:
                break
            start = stopped
            if late and retries:
                retries -= 1
            else:
                todo.pop(0)
        final = _resume_to_end(c, script, out)
        return dict(points=points, final=final, out=out)
    return job


def job_eval_signal(c: Ctx):
    """SIGINT while the step-4 evaluation runs (first results.json = the save before it)."""
    script, flags, *_ = RUNS["lamo_eval"]
    rng = random.Random(f"{SEED}-eval")
    delay = rng.uniform(0.02, 0.3)
    out = c.tmp / "run"
    p = Proc(script, COMMON + flags + ["--out", out], c.env, c.tmp)
    wait_until(lambda: (out / "results.json").exists(), p, "the save before the first evaluation")
    time.sleep(delay)
    p.send(signal.SIGINT)
    r = p.wait()
    state = results(out)
    return dict(delay=delay, result=r, state=state, final=_resume_to_end(c, script, out), out=out)


def job_double_sigint(c: Ctx):
    """Two SIGINTs inside one step after the step-12 evaluation: the second stops at once. A try
    whose signals a loaded machine delayed past the step is run again in a fresh folder (3 tries)."""
    script, flags, steps, every = RUNS["lamo"]
    rng = random.Random(f"{SEED}-double")
    for attempt in range(3):
        k, frac = pick_step(rng, every + 1, steps, every), rng.uniform(0.05, 0.4)
        out = c.tmp / f"run{attempt}"
        watch = StepWatch(out)
        p = Proc(script, COMMON + flags + ["--out", out], c.env, c.tmp)
        step_s, late = signal_inside_step(p, watch, k, frac, (signal.SIGINT, signal.SIGINT), gap=0.2)
        r = p.wait()
        if not late:
            break
    state = results(out)
    return dict(k=k, frac=frac, step_s=step_s, late=late, attempts=attempt + 1, result=r, state=state,
                final=_resume_to_end(c, script, out), out=out)


def job_kill9(c: Ctx):
    """kill -9 inside a random step of a run that checkpoints every 3 steps, then --resume (a kill
    that a loaded machine delayed past the step: again in a fresh folder, 3 tries)."""
    script, flags, steps, every = RUNS["lamo"]
    rng = random.Random(f"{SEED}-kill9")
    for attempt in range(3):
        k, frac = pick_step(rng, 2, steps, every, span=16), rng.uniform(0.05, 0.9)
        out = c.tmp / f"run{attempt}"
        watch = StepWatch(out)
        p = Proc(script, COMMON + flags + ["--out", out, "--checkpoint-every", "3"], c.env, c.tmp)
        step_s, late = signal_inside_step(p, watch, k, frac, (signal.SIGKILL,))
        r = p.wait()
        if not late:
            break
    state = results(out)
    return dict(k=k, frac=frac, step_s=step_s, late=late, attempts=attempt + 1, result=r, state=state,
                final=_resume_to_end(c, script, out), out=out)


def job_lock(c: Ctx):
    script, flags, *_ = RUNS["lamo"]
    out = c.tmp / "run"
    long_run = COMMON + flags + ["--out", out, "--steps", "5000", "--eval-every", "5000"]
    watch = StepWatch(out)
    holder = Proc(script, long_run, c.env, c.tmp)
    try:
        watch.wait(1, holder)  # training: the lock is held
        second = run(script, long_run, c.env, c.tmp)
        holder_alive = holder.alive()
        lock_text = (out / ".lock").read_text()
    finally:
        holder.send(signal.SIGKILL)
    killed = holder.wait()
    after = run(script, COMMON + ["--out", out, "--steps", "2", "--eval-every", "2"], c.env, c.tmp)
    return dict(holder_pid=holder.pid, second=second, holder_alive=holder_alive, lock_text=lock_text,
                killed=killed, after=after, out=out)


def job_unwritable(c: Ctx):
    """--out under a regular file, and (when not root) a folder of mode 0o500; an empty data
    root and --generate-transitions: any data work would generate a dataset there."""
    empty = c.tmp / "empty-minari"
    empty.mkdir()
    env = {**c.env, "MINARI_DATASETS_PATH": str(empty), "TORCHRL_LAMO_CACHE": str(c.tmp / "empty-cache")}
    blocker = c.tmp / "somefile"
    blocker.write_text("not a folder\n")
    ro = c.tmp / "readonly"
    ro.mkdir()
    ro.chmod(0o500)
    cases = {"under-file": blocker / "run", "mode-0500": ro / "run"}
    skip = {"mode-0500": os.access(ro, os.W_OK)}  # root writes anyway: that case cannot be made
    out = {}
    for case, target in cases.items():
        if skip.get(case):
            out[case] = None
            continue
        r = run("offline_lamo", COMMON + ["--out", target, "--generate-transitions", "1000"], env, c.tmp)
        out[case] = dict(result=r, data_files=sorted(str(p) for p in empty.rglob("*")),
                         cache_exists=(c.tmp / "empty-cache").exists())
    ro.chmod(0o700)
    return out


# --- bad command lines: (id, script, args, words the one stderr line must contain)
def _bad_cases(tmp: Path, fake_run: Path, yaml_unknown: Path):
    o = lambda i: ["--out", str(tmp / f"out-{i}")]  # noqa: E731
    cases = [
        ("steps-0", ["--steps", "0"], ["--steps"]),
        ("steps-neg", ["--steps", "-5"], ["--steps", "-5"]),
        ("eval-every-0", ["--eval-every", "0"], ["--eval-every"]),
        ("targets-empty", ["--targets", ""], ["--targets"]),
        ("ratio-0", ["--ratio", "0"], ["--ratio"]),
        ("ratio-1.5", ["--ratio", "1.5"], ["--ratio"]),
        ("lr-0", ["--lr", "0"], ["--lr"]),
        ("env-pendulum", ["--env", "pendulum"], ["--env", "pendulum"]),
        ("preset-nonsense", ["--preset", "nonsense"], ["--preset", "nonsense"]),
        ("logger-wandb", ["--logger", "wandb"], ["--logger", "wandb"]),
        ("config-missing", ["--config", str(tmp / "missing.yaml")], ["--config", "missing.yaml"]),
        ("config-unknown-field", ["--config", str(yaml_unknown)], ["--config", "no_such_field"]),
        ("dataset-typo", ["--dataset", "hoper-medium", "--generate-transitions", "1000"],
         ["hoper-medium", "searched"]),
    ]
    full = [(i, COMMON + args + o(i), words) for i, args, words in cases]
    full += [
        ("resume-not-a-run", ["--resume", str(tmp / "not-a-run")], ["--resume", "not-a-run"]),
        ("resume-with-lr", ["--resume", str(fake_run), "--lr", "1e-3"], ["--resume", "--lr"]),
    ]
    return full


def job_bad_inputs(c: Ctx):
    fake_run = c.tmp / "a-run"  # a run folder as far as --resume's config reading goes
    fake_run.mkdir()
    (fake_run / "results.json").write_text(json.dumps({"finished": False, "config": {"preset": "smoke", "steps": 6}}))
    yaml_unknown = c.tmp / "unknown.yaml"
    yaml_unknown.write_text("steps: 3\nno_such_field: 1\n")
    (c.tmp / "not-a-run").mkdir()
    empty = c.tmp / "empty-minari"  # the typo case must generate nothing here
    empty.mkdir()
    env = {**c.env, "MINARI_DATASETS_PATH": str(empty), "TORCHRL_LAMO_CACHE": str(c.tmp / "empty-cache")}
    out = {}
    for case, args, words in _bad_cases(c.tmp, fake_run, yaml_unknown):
        out[case] = (run("offline_lamo", args, env, c.tmp), words)
    out["_debug"] = run("offline_lamo", COMMON + ["--steps", "0", "--debug", "--out", c.tmp / "dbg"], env, c.tmp)
    out["_finetune"] = run("offline_lamo", COMMON + ["--finetune", "partial", "--out", c.tmp / "ft"], env, c.tmp)
    out["_data_files"] = sorted(str(p) for p in empty.rglob("*"))
    out["_fake_run"] = tree(fake_run)
    return out


HELP_PROBE = r"""
import contextlib, io, json, runpy, sys
shown = {}
for script, argv in [("offline_lamo", ["--help"]), ("offline_dt", ["--help"]), ("offline_bc", ["--help"])]:
    sys.argv, buf, code = [f"examples/{script}.py", *argv], io.StringIO(), None
    try:
        with contextlib.redirect_stdout(buf):
            runpy.run_path(sys.argv[0], run_name="__main__")
    except SystemExit as e:
        code = e.code
    shown[script] = {"code": code, "chars": len(buf.getvalue())}
print(json.dumps({"shown": shown, "torch": sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))}))
"""


def job_help(c: Ctx):
    probe = run("", [], c.env, c.tmp, cmd=[sys.executable, "-c", HELP_PROBE])
    walker = run("offline_lamo", ["--preset", "paper", "--env", "walker2d", "--help"], c.env, c.tmp)
    cpu = run("offline_lamo", ["--preset", "cpu", "--help"], c.env, c.tmp)
    hopper = run("offline_lamo", ["--preset", "paper", "--env", "hopper", "--help"], c.env, c.tmp)
    return dict(probe=probe, walker=walker, cpu=cpu, hopper=hopper)


CORRUPT = ("state-random", "state-empty", "state-truncated", "weights-random")


def job_corrupt(c: Ctx):
    script, flags, *_ = RUNS["lamo"]
    unfinished = c.tmp / "unfinished"
    r = run(script, COMMON + flags + ["--out", unfinished, "--stop-after", "2"], c.env, c.tmp)
    assert r.rc == 0, f"--stop-after 2 run failed:\n{r.describe()}"
    c.futures["_unfinished"] = unfinished  # for job_refusals (read after this job is done)
    out = {"unfinished_results": results(unfinished)}
    for case in CORRUPT:
        d = c.tmp / case
        shutil.copytree(unfinished, d)
        target = d / ("checkpoint_state.pt" if case.startswith("state") else "checkpoint.safetensors")
        data = target.read_bytes()
        how = case.split("-")[1]
        target.write_bytes({"random": random.Random(f"{SEED}-{case}").randbytes(len(data)), "empty": b"",
                            "truncated": data[: len(data) // 2]}[how])
        before = tree(d)
        res = run(script, ["--resume", d, *RESUME], c.env, c.tmp)
        out[case] = dict(result=res, target=target, before=before, after=tree(d))
    return out


def job_refusals(c: Ctx):
    script, flags, *_ = RUNS["lamo"]
    ref_out, _ = c.ref("lamo")
    c.futures["corrupt"].result()
    unfinished = c.futures["_unfinished"]
    done = c.tmp / "finished"
    shutil.copytree(ref_out, done)
    before_done, before_unf = tree(done), tree(unfinished)
    out = {
        "resume_finished": run(script, ["--resume", done, *RESUME], c.env, c.tmp),
        "new_into_finished": run(script, COMMON + flags + ["--out", done], c.env, c.tmp),
        "new_into_unfinished": run(script, COMMON + flags + ["--out", unfinished], c.env, c.tmp),
    }
    out["untouched"] = (tree(done) == before_done, tree(unfinished) == before_unf)
    out["overwrite"] = run(script, COMMON + ["--out", done, "--steps", "2", "--eval-every", "2", "--overwrite"],
                           c.env, c.tmp)
    out["overwritten"] = results(done) if (done / "results.json").exists() else None
    return out


# test name -> the jobs it needs (in submission order: long chains first)
JOBS = {
    "ref_lamo": job_ref("lamo"),
    "signals_lamo": job_signals("lamo", [signal.SIGINT, signal.SIGINT, signal.SIGTERM]),
    "ref_lamo_eval": job_ref("lamo_eval"),
    "ref_dt": job_ref("dt"),
    "ref_bc": job_ref("bc"),
    "corrupt": job_corrupt,
    "kill9": job_kill9,
    "double": job_double_sigint,
    "eval_signal": job_eval_signal,
    "signals_dt": job_signals("dt", [signal.SIGINT]),
    "signals_bc": job_signals("bc", [signal.SIGTERM]),
    "lock": job_lock,
    "refusals": job_refusals,
    "bad_inputs": job_bad_inputs,
    "help": job_help,
    "unwritable": job_unwritable,
}
NEEDS = {
    "test_lamo_exact_resume_after_signals_at_random_points": ["ref_lamo", "signals_lamo"],
    "test_baseline_exact_resume_after_a_signal": ["ref_dt", "ref_bc", "signals_dt", "signals_bc"],
    "test_signal_during_evaluation_stops_at_once_and_resume_redoes_it": ["ref_lamo_eval", "eval_signal"],
    "test_double_sigint_stops_at_once_and_resume_equals_unbroken": ["ref_lamo", "double"],
    "test_kill9_then_resume_equals_unbroken": ["ref_lamo", "kill9"],
    "test_second_run_into_same_out_refused_until_the_holder_dies": ["lock"],
    "test_unwritable_out_fails_fast_in_one_line": ["unwritable"],
    "test_bad_cli_input_is_one_line_and_exit_2": ["bad_inputs"],
    "test_debug_shows_the_traceback": ["bad_inputs"],
    "test_argparse_choices_exit_2": ["bad_inputs"],
    "test_help_does_not_import_torch": ["help"],
    "test_help_shows_the_presets_defaults": ["help"],
    "test_corrupt_checkpoint_refused_in_one_line": ["corrupt"],
    "test_existing_run_folders": ["ref_lamo", "corrupt", "refusals"],
}


@pytest.fixture(scope="module")
def data_env(tmp_path_factory):
    """The subprocesses' environment: a tiny hopper-medium (6 episodes) in a fresh Minari root,
    its memory-mapped cache built once here (so parallel runs never race to build it)."""
    root = tmp_path_factory.mktemp("faults-minari")
    write_dataset(root, rollout_episodes(limits=(30, 40, 25, 50, 20, 35), seed=3))
    env = {**os.environ, "MINARI_DATASETS_PATH": str(root), "TORCHRL_LAMO_CACHE": str(root / "cache"),
           "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1",
           "TOKENIZERS_PARALLELISM": "false"}
    saved = {k: os.environ.get(k) for k in ("MINARI_DATASETS_PATH", "TORCHRL_LAMO_CACHE")}
    os.environ.update({k: env[k] for k in saved})
    try:
        from torchrl_lamo.datasets import load_minari_tensordict

        load_minari_tensordict("torchrl_lamo/hopper/medium-v0")
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return env


@pytest.fixture(scope="module")
def jobs(request, data_env, tmp_path_factory):
    """Start the jobs of the selected tests, ``WORKERS`` at a time; yields ``name -> Future``."""
    here = Path(__file__).resolve()
    wanted = {j for item in request.session.items if Path(str(item.fspath)).resolve() == here
              for j in NEEDS.get(item.originalname, [])}
    futures: dict = {}
    pool = ThreadPoolExecutor(max_workers=WORKERS, thread_name_prefix="faults")
    for name, fn in JOBS.items():
        if name in wanted:
            futures[name] = pool.submit(fn, Ctx(data_env, tmp_path_factory.mktemp(name), futures))
    yield futures
    pool.shutdown(wait=False, cancel_futures=True)
    with _LIVE_LOCK:
        for p in _LIVE:  # only our own subprocesses, by their Popen handle
            if p.poll() is None:
                p.kill()
                p.wait()
    pool.shutdown(wait=True)


def _get(jobs, name):
    return jobs[name].result(timeout=900)


def _points_text(points) -> str:
    return "; ".join(f"{p['signal']} at {p['fraction']:.2f} of step {p['after_step'] + 1} "
                     f"(step {p['step_s'] * 1000:.0f} ms{', late' if p['late'] else ''}) "
                     f"-> stopped at {p['stopped_at']}, rc {p['result'].rc}" for p in points)


def _check_signal_points(job, name):
    _, _, steps, _ = RUNS[name]
    ctx = f"FAULTS_SEED={SEED} {name}: {_points_text(job['points'])}"
    assert any(not p["late"] for p in job["points"]), f"{ctx}: no signal landed inside a step"
    for p in job["points"]:
        r, sig = p["result"], signal.Signals[p["signal"]]
        assert r.rc == 128 + sig, f"{ctx}\n{r.describe()}"
        assert "--resume" in r.lines[-1] and "Traceback" not in r.stderr, f"{ctx}\n{r.describe()}"
        assert p["after_step"] < p["stopped_at"] < steps, f"{ctx}: stopped before the signal or never"
        if p["late"]:  # wherever it landed: one line, the last complete checkpoint, and resume (below)
            continue
        assert "finishing this step" in r.stdout, f"{ctx}\n{r.describe()}"
        assert "checkpoint saved" in r.lines[-1], f"{ctx}\n{r.describe()}"
        assert p["stopped_at"] == p["after_step"] + 1, f"{ctx}: not stopped right after the signalled step"
    return ctx


# ====================================================================== 1. signals
def test_lamo_exact_resume_after_signals_at_random_points(jobs):
    """SIGINT, SIGINT, SIGTERM (exit 130, 130, 143) at 3 random points inside steps of one LaMo
    run, each continued with --resume: the finished run equals the unbroken one."""
    job = _get(jobs, "signals_lamo")
    ctx = _check_signal_points(job, "lamo")
    assert sum(not p["late"] for p in job["points"]) == 3 or any(p["late"] for p in job["points"]), ctx
    assert job["final"].rc == 0, f"{ctx}\n{job['final'].describe()}"
    diff = same_run(results(job["out"]), _get(jobs, "ref_lamo")[1])
    assert diff is None, f"{ctx}: {diff}"
    logs = same_logs(job["out"], _get(jobs, "ref_lamo")[0])  # no step's rows repeated
    assert logs is None, f"{ctx}: {logs}"


@pytest.mark.parametrize("name", ["dt", "bc"])
def test_baseline_exact_resume_after_a_signal(jobs, name):
    """offline_dt.py (SIGINT) and offline_bc.py (SIGTERM) interrupted inside a random step."""
    job = _get(jobs, f"signals_{name}")
    ctx = _check_signal_points(job, name)
    assert job["final"].rc == 0, f"{ctx}\n{job['final'].describe()}"
    diff = same_run(results(job["out"]), _get(jobs, f"ref_{name}")[1])
    assert diff is None, f"{ctx}: {diff}"


def test_signal_during_evaluation_stops_at_once_and_resume_redoes_it(jobs):
    job = _get(jobs, "eval_signal")
    r, state = job["result"], job["state"]
    ctx = f"FAULTS_SEED={SEED} SIGINT {job['delay']:.3f} s into the step-4 evaluation"
    assert r.rc == 130, f"{ctx}\n{r.describe()}"
    assert "stopped at once" in r.lines[-1] and "--resume" in r.lines[-1], f"{ctx}\n{r.describe()}"
    assert "Traceback" not in r.stderr, f"{ctx}\n{r.describe()}"
    assert state["train"]["steps"] == 4 and state["evals"] == [] and not state["finished"], ctx
    assert job["final"].rc == 0, f"{ctx}\n{job['final'].describe()}"
    got = results(job["out"])
    assert [e["step"] for e in got["evals"]][:2] == [4, 4], ctx  # redone, once per target
    diff = same_run(got, _get(jobs, "ref_lamo_eval")[1])
    assert diff is None, f"{ctx}: {diff}"
    logs = same_logs(job["out"], _get(jobs, "ref_lamo_eval")[0])  # the step-4 evaluation's rows: once
    assert logs is None, f"{ctx}: {logs}"


def test_double_sigint_stops_at_once_and_resume_equals_unbroken(jobs):
    job = _get(jobs, "double")
    r, state = job["result"], job["state"]
    ctx = (f"FAULTS_SEED={SEED} SIGINT twice, at {job['frac']:.2f} and {job['frac'] + 0.2:.2f} of step "
           f"{job['k'] + 1} ({job['step_s'] * 1000:.0f} ms; try {job['attempts']})")
    assert not job["late"], f"{ctx}: every try's signals landed after their step"
    assert r.rc == 130, f"{ctx}\n{r.describe()}"
    assert "finishing this step" in r.stdout and "stopped at once" in r.lines[-1], f"{ctx}\n{r.describe()}"
    assert "Traceback" not in r.stderr, f"{ctx}\n{r.describe()}"
    # the step in flight is not saved: the checkpoint on disk is the one after the step-12 evaluation
    assert state["train"]["steps"] == 12 and not state["finished"], f"{ctx}: on disk {state['train']}"
    assert job["final"].rc == 0, f"{ctx}\n{job['final'].describe()}"
    diff = same_run(results(job["out"]), _get(jobs, "ref_lamo")[1])
    assert diff is None, f"{ctx}: {diff}"


# ====================================================================== 2. kill -9
def test_kill9_then_resume_equals_unbroken(jobs):
    job = _get(jobs, "kill9")
    r, state = job["result"], job["state"]
    ctx = (f"FAULTS_SEED={SEED} kill -9 at {job['frac']:.2f} of step {job['k'] + 1} ({job['step_s'] * 1000:.0f} ms; "
           f"try {job['attempts']})")
    assert not job["late"], f"{ctx}: every try's kill landed after its step"
    assert r.rc == -signal.SIGKILL, f"{ctx}\n{r.describe()}"
    saved = state["train"]["steps"]
    assert not state["finished"] and job["k"] - 3 <= saved <= job["k"] + 1 and (saved % 3 == 0 or saved % 12 == 0), \
        f"{ctx}: checkpoint on disk at step {saved}"
    assert job["final"].rc == 0, f"{ctx}\n{job['final'].describe()}"
    diff = same_run(results(job["out"]), _get(jobs, "ref_lamo")[1])
    assert diff is None, f"{ctx}: {diff}"
    logs = same_logs(job["out"], _get(jobs, "ref_lamo")[0])  # rows after the checkpoint cut, a cut line too
    assert logs is None, f"{ctx}: {logs}"


@pytest.mark.parametrize("cut", ["before-state", "before-promote"])
def test_a_save_cut_between_its_two_files_stays_resumable(tmp_path, monkeypatch, cut):
    """kill -9 can land between the weights file and the state file of one save: the folder must
    still resume (from the previous save, or from the new one once its state is on disk)."""
    import torch

    from torchrl_lamo.trainer import run_dir as rd

    run = rd.RunDir(tmp_path / "r")
    run.save_checkpoint({"w": torch.full((2,), 3.0)}, {"step": 3}, {"name": "t"})

    class Died(BaseException):
        pass

    def die(*args, **kwargs):
        raise Died

    if cut == "before-state":
        monkeypatch.setattr(rd, "atomic_torch_save", die)
    else:
        monkeypatch.setattr(rd.RunDir, "_promote_weights", die)
    with pytest.raises(Died):
        run.save_checkpoint({"w": torch.full((2,), 6.0)}, {"step": 6}, {"name": "t"})
    monkeypatch.undo()
    run.close()
    with rd.RunDir(tmp_path / "r", resume=True) as again:
        weights, state = again.load_checkpoint()
    expect = 3 if cut == "before-state" else 6
    assert state["step"] == expect and weights["w"].tolist() == [float(expect)] * 2


# ====================================================================== 3. one run per folder
def test_second_run_into_same_out_refused_until_the_holder_dies(jobs):
    job = _get(jobs, "lock")
    second = job["second"]
    assert second.rc == 2, second.describe()
    assert len(second.lines) == 1 and second.lines[0].startswith("error:"), second.describe()
    assert f"pid {job['holder_pid']}" in second.lines[0] and "in use" in second.lines[0], second.describe()
    assert job["holder_alive"], "the refused run disturbed the holder"
    assert job["lock_text"].strip() == str(job["holder_pid"])
    assert job["killed"].rc == -signal.SIGKILL
    assert job["after"].rc == 0, f"the lock was not released by kill -9:\n{job['after'].describe()}"
    assert results(job["out"])["finished"]


# ====================================================================== 4. unwritable --out
@pytest.mark.parametrize("case", ["under-file", "mode-0500"])
def test_unwritable_out_fails_fast_in_one_line(jobs, case):
    got = _get(jobs, "unwritable")[case]
    if got is None:
        pytest.skip("running as root: a 0o500 folder stays writable (the under-file case covers root)")
    r = got["result"]
    assert r.rc == 2, r.describe()
    assert len(r.lines) == 1 and r.lines[0].startswith("error: --out") and "not writable" in r.lines[0], r.describe()
    # before any data or model work: nothing generated, nothing loaded
    assert got["data_files"] == [] and not got["cache_exists"], got["data_files"]
    assert "LaMoReplayBuffer" not in r.stdout and "params:" not in r.stdout, r.describe()


# ====================================================================== 5. bad command lines
BAD_IDS = [c[0] for c in _bad_cases(Path("/x"), Path("/x"), Path("/x"))]


@pytest.mark.parametrize("case", BAD_IDS)
def test_bad_cli_input_is_one_line_and_exit_2(jobs, case):
    if case == "logger-wandb" and find_spec("wandb") is not None:
        pytest.skip("wandb is installed here")
    got = _get(jobs, "bad_inputs")
    r, words = got[case]
    assert r.rc == 2, r.describe()
    assert "Traceback" not in r.stderr, r.describe()
    assert len(r.lines) == 1 and r.lines[0].startswith("error:"), r.describe()
    for w in words:
        assert w in r.lines[0], f"{w!r} not named:\n{r.describe()}"
    if case == "dataset-typo":  # a typo must not generate a dataset
        assert got["_data_files"] == [], got["_data_files"]
        assert "generat" not in r.stdout.lower(), r.describe()
    if case == "resume-with-lr":
        assert "results.json" in got["_fake_run"]


def test_debug_shows_the_traceback(jobs):
    r = _get(jobs, "bad_inputs")["_debug"]
    assert r.rc not in (0, 2) and "Traceback" in r.stderr and "UsageError" in r.stderr, r.describe()
    assert "--steps 0: must be >= 1" in r.stderr, r.describe()


def test_argparse_choices_exit_2(jobs):
    r = _get(jobs, "bad_inputs")["_finetune"]
    assert r.rc == 2 and "invalid choice" in r.stderr and "partial" in r.stderr, r.describe()
    assert "Traceback" not in r.stderr, r.describe()


# ====================================================================== 6. --help
def test_help_does_not_import_torch(jobs):
    probe = _get(jobs, "help")["probe"]
    assert probe.rc == 0, probe.describe()
    info = json.loads(probe.stdout.strip().splitlines()[-1])
    for script, shown in info["shown"].items():
        assert shown["code"] == 0 and shown["chars"] > 500, (script, shown)
    assert info["torch"] == [], f"--help imported {info['torch'][:5]}"


def test_help_shows_the_presets_defaults(jobs):
    h = _get(jobs, "help")
    for key in ("walker", "cpu", "hopper"):
        assert h[key].rc == 0, h[key].describe()
    assert "weight decay (default: 0.0001)" in h["walker"].stdout, h["walker"].stdout
    assert "weight decay (default: 1e-05)" in h["hopper"].stdout, h["hopper"].stdout
    assert "optimiser steps (default: 400)" in h["cpu"].stdout, h["cpu"].stdout


# ====================================================================== 7. corrupt checkpoints
@pytest.mark.parametrize("case", CORRUPT)
def test_corrupt_checkpoint_refused_in_one_line(jobs, case):
    got = _get(jobs, "corrupt")
    assert got["unfinished_results"]["train"]["steps"] == 2 and not got["unfinished_results"]["finished"]
    got = got[case]
    r = got["result"]
    assert r.rc == 2, r.describe()
    assert len(r.lines) == 1 and r.lines[0].startswith("error:"), r.describe()
    line = r.lines[0]
    assert str(got["target"]) in line, f"the file is not named:\n{r.describe()}"
    assert "--overwrite" in line or "start again" in line, f"no advice:\n{r.describe()}"
    assert "weights_only" not in r.stderr and "Traceback" not in r.stderr, r.describe()
    assert got["after"] == got["before"], "the failed resume changed or deleted files"


# ====================================================================== 8. existing run folders
def test_existing_run_folders(jobs):
    """A finished run refuses --resume and a new run; an unfinished one refuses a new run
    (without --resume / --overwrite); nothing is touched; --overwrite replaces a finished run."""
    got = _get(jobs, "refusals")
    checks = {"resume_finished": ["--resume", "already finished"],
              "new_into_finished": ["--out", "finished run", "--overwrite"],
              "new_into_unfinished": ["--out", "unfinished run", "--resume", "--overwrite"]}
    for key, words in checks.items():
        r = got[key]
        assert r.rc == 2 and len(r.lines) == 1 and r.lines[0].startswith("error:"), f"{key}\n{r.describe()}"
        assert all(w in r.lines[0] for w in words), f"{key}\n{r.describe()}"
    assert got["untouched"] == (True, True), "a refused run changed the folder"
    assert got["overwrite"].rc == 0, got["overwrite"].describe()
    new = got["overwritten"]
    assert new["finished"] and new["train"]["steps"] == 2 and [e["step"] for e in new["evals"]][-1] == 2


def test_trim_csv_scalars_cuts_what_a_resume_logs_again(tmp_path):
    """The rule a resume applies to the CSV logs: rows after the checkpoint's step, the step's own
    evaluation rows unless that evaluation was saved, and a line cut by kill -9."""
    from torchrl.record.loggers.csv import CSVLogger

    from torchrl_lamo._utils.loggers import make_logger, trim_csv_scalars

    logger = make_logger("csv", tmp_path, "run")
    assert isinstance(logger, CSVLogger)
    for step in range(1, 7):
        logger.log_scalar("train/loss", 1.0 / step, step=step)
    for step in (3, 6):
        logger.log_scalar("eval/target_1", float(step), step=step)
    scalars = Path(logger.experiment.log_dir) / "scalars"
    with open(scalars / "train" / "loss.csv", "a") as f:
        f.write("7,0.14")  # kill -9 in the middle of a row
    logger.experiment.files.clear()  # (a new process: nothing open)
    assert trim_csv_scalars(logger, 6, evaluated_at_step=False) == 2  # the cut row, eval at 6
    assert (scalars / "train" / "loss.csv").read_text() == "".join(f"{s},{1.0 / s}\n" for s in range(1, 7))
    assert (scalars / "eval" / "target_1.csv").read_text() == "3,3.0\n"
    assert trim_csv_scalars(logger, 3, evaluated_at_step=True) == 3  # train 4-6; eval at 3 was saved: kept
    assert (scalars / "eval" / "target_1.csv").read_text() == "3,3.0\n"
    assert trim_csv_scalars(logger, 3, evaluated_at_step=True) == 0  # nothing left to cut: files untouched
    assert not [p for p in scalars.rglob("*") if ".tmp-" in p.name]
    assert trim_csv_scalars(None, 3, True) == 0
