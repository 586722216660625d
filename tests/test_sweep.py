"""``python -m torchrl_lamo.sweep``: a 2-cell smoke grid (hopper, ratio 1, seeds 0 and 1, LaMo's
smoke preset on the module's tiny dataset) through ``--engine local``, ``--engine ray`` (a local
Ray instance with 2 CPUs) and ``--engine submitit`` (its local executor).

In each engine's run one cell's first attempt is killed (SIGKILL, the pid its run folder's lock
names) once it has written a checkpoint: the engine must retry it with ``--resume``. A different
cell is killed in each engine, so every cell is unbroken in one engine and resumed in another:
the three tables are equal only if retry + exact resume work. A re-run skips every finished
cell; bad grids fail in one line before any work. The file takes about 1.5 min on 2 cores.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import threading
import time
from pathlib import Path

import pytest
import yaml

from torchrl_lamo.sweep import main
from torchrl_lamo.sweep.cli import run_cli
from torchrl_lamo.trainer.config import UsageError

ROOT = Path(__file__).resolve().parents[1]
STEPS = 40  # long enough that a kill after the first checkpoint (step 4) lands before the end

LAMO = str(ROOT / "examples" / "offline_lamo.py")
SMOKE_GRID = {
    "root": str(ROOT), "method_table": str(ROOT / "benchmarks" / "grids" / "methods.yaml"), "preset": "smoke", "tasks": ["hopper"], "ratios": [1], "seeds": [0, 1], "methods": ["lamo"],
    "args": ["--generate-transitions", "0", "--steps", str(STEPS), "--eval-every", str(STEPS // 2),
             "--checkpoint-every", "4"],
    "session_args": ["--threads", "1", "--no-progress"], "retries": 1,
}


@pytest.fixture(scope="module")
def grid(data_root, tmp_path_factory):
    """The smoke GRID.yaml on the module's tiny hopper-medium (its cache built once here, so
    concurrent cells never race to build it)."""
    from torchrl_lamo.datasets import load_minari_tensordict

    load_minari_tensordict("torchrl_lamo/hopper/medium-v0")
    path = tmp_path_factory.mktemp("grid") / "smoke.yaml"
    path.write_text(yaml.safe_dump(SMOKE_GRID))
    return path


class Killer(threading.Thread):
    """SIGKILLs the first attempt of one run once its checkpoint exists (a real crash mid-run)."""

    def __init__(self, run_dir: Path):
        super().__init__(daemon=True)
        self.run_dir, self.killed, self.stop = run_dir, None, threading.Event()

    def run(self):
        while not self.stop.is_set():
            if (self.run_dir / "checkpoint_state.pt").exists() and (self.run_dir / "results.json").exists():
                pid = int((self.run_dir / ".lock").read_text())
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
                assert str(self.run_dir) in cmdline  # the run's own process, nothing else
                os.kill(pid, signal.SIGKILL)
                self.killed = pid
                return
            time.sleep(0.01)


def _sweep(grid: Path, out: Path, engine_args: list[str], kill_seed: int) -> dict:
    killer = Killer(out / "lamo" / f"hopper-r1-s{kill_seed}")
    killer.start()
    try:
        return main([str(grid), "--out", str(out), *engine_args])
    finally:
        killer.stop.set()
        killer.join()
        assert killer.killed, "the run finished before it could be killed"


def _by_seed(summary: dict) -> dict:
    return {c["seed"]: c for c in summary["cells"]}


def _check_retried(summary: dict, engine: str, killed_seed: int) -> None:
    assert summary["engine"] == engine and summary["seeds"] == [0, 1]
    cells = _by_seed(summary)
    assert {c["status"] for c in cells.values()} == {"finished"}
    for seed, c in cells.items():
        recs = c["attempt_records"]
        assert all(r["engine"] == engine for r in recs)
        assert c["run_seed"] == seed and c["train_steps"] == STEPS
        if seed != killed_seed:
            assert [r["rc"] for r in recs] == [0] and recs[0]["state_before"] == "new"
            continue
        assert c["attempts"] == 2
        assert recs[0]["rc"] == -signal.SIGKILL and not recs[0]["ok"]
        assert recs[1]["state_before"] == "checkpoint" and "--resume" in recs[1]["command"]
        assert "--preset" not in recs[1]["command"]  # the run's saved config, only session flags
        assert recs[1]["ok"] and recs[1]["rc"] == 0


@pytest.fixture(scope="module")
def local_summary(grid, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep-local")
    return out, _sweep(grid, out, ["--engine", "local", "--max-concurrent", "2"], kill_seed=1)


def test_local_runs_grid_and_retries_killed_cell(local_summary):
    out, s = local_summary
    _check_retried(s, "local", killed_seed=1)
    # the table is the runs' own results.json, mean and population std over seeds
    scores = [json.loads((out / "lamo" / f"hopper-r1-s{seed}" / "results.json").read_text())["score"]
              for seed in (0, 1)]
    (row,) = s["table"]
    assert (row["method"], row["task"], row["ratio"], row["seeds"]) == ("lamo", "hopper", 1.0, [0, 1])
    assert row["scores"] == scores
    assert row["mean"] == pytest.approx(statistics.mean(scores))
    assert row["std"] == pytest.approx(statistics.pstdev(scores))
    on_disk = json.loads((out / "sweep_summary.json").read_text())
    assert on_disk["table"] == s["table"] and on_disk["counts"] == {"finished": 2}
    assert "| lamo | hopper | 1 |" in (out / "sweep_summary.md").read_text()


def test_ray_same_table_and_retries_killed_trial(grid, local_summary, tmp_path):
    pytest.importorskip("ray.tune")
    _, local = local_summary
    s = _sweep(grid, tmp_path, ["--engine", "ray", "--num-cpus", "2"], kill_seed=0)
    _check_retried(s, "ray", killed_seed=0)
    assert s["table"] == local["table"]
    # a re-run through Ray starts nothing: both cells are finished
    again = main([str(grid), "--out", str(tmp_path), "--engine", "ray", "--num-cpus", "2"])
    assert [c["status"] for c in again["cells"]] == ["skipped", "skipped"]
    assert [c["attempts"] for c in again["cells"]] == [0, 0] and again["table"] == local["table"]


def test_submitit_local_executor_same_table(grid, local_summary, tmp_path):
    pytest.importorskip("submitit")
    _, local = local_summary
    s = _sweep(grid, tmp_path, ["--engine", "submitit", "--submitit-cluster", "local"], kill_seed=1)
    _check_retried(s, "submitit", killed_seed=1)
    assert s["table"] == local["table"]


def test_rerun_skips_finished_cells(grid, local_summary):
    out, local = local_summary
    # the summary and the sweep's own lock file are rewritten by every sweep, by design
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()
              and p.name not in ("sweep_summary.json", "sweep_summary.md", ".sweep.lock")}
    again = main([str(grid), "--out", str(out)])
    assert [c["status"] for c in again["cells"]] == ["skipped", "skipped"]
    assert [c["attempts"] for c in again["cells"]] == [0, 0]
    assert again["table"] == local["table"] and again["seeds"] == [0, 1]
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes  # no run, log or attempt file touched
    # --collect rebuilds the same table, --dry-run prints the commands of unfinished cells only
    assert main([str(grid), "--out", str(out), "--collect"])["table"] == local["table"]
    dry = main([str(grid), "--out", str(out), "--dry-run"])
    assert [c["status"] for c in dry["cells"]] == ["skipped", "skipped"]


def test_collect_beside_a_running_sweep_reads_it_and_leaves_its_summary(grid, local_summary, capsys):
    """``--collect`` while another sweep holds the folders' lock: the same table from the finished
    cells, and that sweep's summary untouched (it is the running sweep's to write); a sweep that
    would run cells is still refused in one line."""
    import fcntl

    out, local = local_summary
    summary = out / "sweep_summary.json"
    before = summary.read_bytes()
    fd = os.open(out / ".sweep.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": 4242, "host": "elsewhere", "grid_file": "g.yaml"}).encode())
        got = main([str(grid), "--out", str(out), "--collect"])
        assert got["table"] == local["table"]
        assert summary.read_bytes() == before, "--collect wrote over the running sweep's summary"
        said = capsys.readouterr().out
        assert "another sweep is running (pid 4242 on elsewhere, g.yaml); collecting its finished cells" in said
        assert "wrote" not in said
        with pytest.raises(UsageError, match="another sweep is running .*pid 4242.*--collect reads"):
            main([str(grid), "--out", str(out)])
    finally:
        os.close(fd)


def test_records_let_a_fresh_checkout_skip_finished_cells(local_summary, tmp_path):
    """A grid with ``records``: finished cells are copied there; a new machine (no run folders)
    skips them and builds the same table; changed flags or a corrupt record run the cell again."""
    out, local = local_summary
    records = tmp_path / "records"
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump({**SMOKE_GRID, "records": str(records)}))
    first = main([str(path), "--out", str(out), "--collect"])  # the finished run folders are recorded
    assert first["table"] == local["table"]
    files = sorted(records.rglob("*.json"))
    assert [f.relative_to(records).as_posix() for f in files] == ["lamo/hopper-r1-s0.json", "lamo/hopper-r1-s1.json"]
    rec = json.loads(files[0].read_text())
    res = json.loads((out / "lamo" / "hopper-r1-s0" / "results.json").read_text())
    assert rec["results"] == {k: v for k, v in res.items() if k != "train_log"} and rec["seed"] == 0
    # the method table's script, named relative to the grid file's folder (the same from any working folder)
    assert rec["command"][0] == os.path.relpath(ROOT / "examples" / "offline_lamo.py", tmp_path)
    assert "--out" not in rec["command"]
    assert "--threads" not in rec["command"]  # session flags do not change what a cell is
    mtimes = [f.stat().st_mtime_ns for f in files]
    main([str(path), "--out", str(out), "--collect"])
    assert [f.stat().st_mtime_ns for f in files] == mtimes  # an unchanged record is not rewritten

    fresh = tmp_path / "fresh-machine"  # no run folders at all
    again = main([str(path), "--out", str(fresh)])
    assert [c["status"] for c in again["cells"]] == ["skipped", "skipped"]
    assert [c["source"] for c in again["cells"]] == ["record", "record"]
    assert again["table"] == local["table"] and not (fresh / "lamo").exists()

    files[1].write_text("{not json")  # a cut or corrupt record: that cell is not finished
    dry = main([str(path), "--out", str(fresh), "--dry-run"])
    assert [c["status"] for c in dry["cells"]] == ["skipped", "dry-run"]
    changed = tmp_path / "changed.yaml"  # other flags: the record is not this cell's result
    changed.write_text(yaml.safe_dump({**SMOKE_GRID, "records": str(records),
                                       "args": [*SMOKE_GRID["args"], "--lr", "1e-4"]}))
    dry = main([str(changed), "--out", str(fresh), "--dry-run"])
    assert [c["status"] for c in dry["cells"]] == ["dry-run", "dry-run"]
    same_as_out = tmp_path / "same.yaml"
    same_as_out.write_text(yaml.safe_dump({**SMOKE_GRID, "out": str(out), "records": str(out)}))
    with pytest.raises(UsageError, match="records is the run folders' root"):
        main([str(same_as_out)])


def test_local_engine_notes_idle_or_oversubscribed_cores(tmp_path):
    from torchrl_lamo.sweep import Grid
    from torchrl_lamo.sweep.engines import cpu_use_note

    g = Grid.from_dict({**SMOKE_GRID, "out": str(tmp_path), "methods": {"lamo": {}, "wide": {
        "script": LAMO, "resources": {"cpus": 2}}}})
    narrow = [c for c in g.cells() if c.method == "lamo"]  # 2 cells of 1 CPU
    note = cpu_use_note(g, narrow, max_concurrent=1, cores=2)
    assert "use 1 of this machine's 2 cores" in note and "--max-concurrent 2" in note
    assert cpu_use_note(g, narrow, max_concurrent=2, cores=2) is None  # fills the machine
    assert cpu_use_note(g, narrow[:1], max_concurrent=1, cores=1) is None
    wide = [c for c in g.cells() if c.method == "wide"]
    assert cpu_use_note(g, wide, max_concurrent=1, cores=2) is None
    over = cpu_use_note(g, wide, max_concurrent=2, cores=2)
    assert "up to 4 threads on 2 cores" in over and "\n" not in over
    assert cpu_use_note(g, [], max_concurrent=2, cores=2) is None


def test_torchrun_and_gpu_cells_command_and_resources(tmp_path):
    from torchrl_lamo.sweep import Grid
    from torchrl_lamo.sweep.cell import cell_command
    from torchrl_lamo.sweep.engines import ray_resources

    g = Grid.from_dict({**SMOKE_GRID, "out": str(tmp_path), "methods": {
        "lamo": {"resources": {"cpus": 2, "gpus": 0.25}},
        "ddp": {"script": LAMO, "args": ["--batch-size", "16"],
                "resources": {"gpus": 4, "nproc": 4}}}})
    lamo, ddp = g.cells()[:2]
    assert ray_resources(g, lamo) == {"CPU": 2.0, "GPU": 0.25}
    assert ray_resources(g, ddp) == {"CPU": 4.0, "GPU": 4.0}  # cpus default to nproc
    cmd = cell_command(g, ddp)
    assert cmd[1:6] == ["-m", "torchrl_lamo.sweep._torchrun", "--standalone", "--nproc_per_node", "4"]
    assert cmd[6] == str(ROOT / "examples" / "offline_lamo.py") and cmd[-5:] == ["--batch-size", "16", "--threads", "1", "--no-progress"]
    assert cmd[cmd.index("--out") + 1] == str(tmp_path / "ddp" / "hopper-r1-s0")
    resume = cell_command(g, ddp, "checkpoint")
    assert resume[6:] == [str(ROOT / "examples" / "offline_lamo.py"), "--resume", str(tmp_path / "ddp" / "hopper-r1-s0"),
                          "--threads", "1", "--no-progress"]
    assert cell_command(g, lamo, "started")[-1] == "--overwrite"


def test_run_folder_names_agree_with_run_dir():
    from torchrl_lamo.sweep import cell
    from torchrl_lamo.trainer import run_dir

    assert (cell.RESULTS, cell.STATE, cell.WEIGHTS, cell.WEIGHTS_NEXT) == (
        run_dir.RESULTS, run_dir.STATE, run_dir.WEIGHTS, run_dir.WEIGHTS_NEXT)


@pytest.mark.parametrize("change, match", [
    ({"tasks": ["pendulum"]}, "tasks: 'pendulum' is not a known task"),
    ({"ratios": [0]}, r"ratios: 0 is not a fraction in \(0, 1\]"),
    ({"seeds": None}, "seeds is missing"),
    ({"seeds": [0, 0]}, "seeds lists a value twice"),
    ({"taks": ["hopper"]}, "unknown field 'taks'"),
    ({"methods": ["nope"]}, "methods.nope is not in the method table .*methods.yaml"),
    ({"methods": ["lamo"], "method_table": None}, "methods.lamo is not defined: the grid has no method_table"),
    ({"method_table": "nope.yaml"}, "method_table: .*nope.yaml is not a file"),
    ({"methods": {"x": {"script": "examples/nope.py"}}}, "methods.x.script: examples/nope.py is not a file"),
    ({"methods": {"lamo": {"resources": {"gpus": 1.5}}}}, "methods.lamo.resources.gpus: 1.5 is more than one GPU"),
    ({"methods": {"lamo": {"resources": {"nproc": 2, "gpus": 1}}}}, "takes one GPU per process; set gpus: 2"),
    ({"methods": {"lamo": {"resorces": {}}}}, "methods.lamo: unknown field 'resorces'"),
    ({"session_args": ["--steps", "3"]}, "session_args: --steps is a run setting"),
    ({"retries": -1}, "retries must be an integer >= 0"),
    ({"datasets": {"walker2d": "x"}}, "datasets: 'walker2d' is not in tasks"),
])
def test_bad_grid_is_one_line_naming_the_field(tmp_path, change, match):
    values = {**SMOKE_GRID, "out": str(tmp_path / "out"), **change}
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in values.items() if v is not None}))
    with pytest.raises(UsageError, match=match):
        main([str(path)])
    assert not (tmp_path / "out").exists()  # nothing started


def test_bad_grid_file_and_flags_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tasks: [hopper\n")
    for argv, match in (([str(bad)], "not valid YAML"), ([str(tmp_path / "missing.yaml")], "cannot read it"),
                        ([str(bad), "--engine", "mpi"], "invalid choice")):
        with pytest.raises(SystemExit) as err:
            run_cli(argv)
        assert err.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert match in lines[-1] and (len(lines) == 1 or "invalid choice" in match)
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump({**SMOKE_GRID, "out": str(tmp_path / "out")}))
    with pytest.raises(UsageError, match="--time-budget is for --engine local"):
        main([str(good), "--engine", "ray", "--time-budget", "5"])
    with pytest.raises(UsageError, match="are for --engine ray"):
        main([str(good), "--address", "auto"])
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------- score table verdicts
# (the statistics themselves: tests/test_stats.py)
def test_score_table_verdicts_name_the_separation():
    import importlib.util

    spec = importlib.util.spec_from_file_location("scores_for_test", ROOT / "benchmarks" / "scores.py")
    scores = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scores)
    cell = lambda algo, vals: {"task": "hopper", "ratio": 0.01, "algo": algo, "seeds": list(range(len(vals))),  # noqa: E731
                               "scores": vals, "mean": sum(vals) / len(vals)}
    comps = scores.comparisons([cell("lamo", [60.0, 62, 61, 63, 59, 60]), cell("bc", [40.0, 41, 43, 39, 42, 40]),
                                cell("iql", [58.0, 66, 55, 64, 61, 60]), cell("cql", [70.0])])
    verdict = {c["other"]: c["verdict"] for c in comps}
    # 6 paired seeds: p = 2/64 for BC, Holm over the family of 2 tests (CQL has none) doubles it
    assert verdict["bc"].startswith("LaMo and BC are not separated: mean difference +20.0 over 6 paired seeds, "
                                    "exact permutation p = 0.031 (floor 0.031), Holm-adjusted over 2 comparisons p = 0.062")
    assert "are not separated" in verdict["iql"]
    assert verdict["cql"] == "LaMo vs CQL: fewer than 2 paired seeds, no test."
    one = scores.comparisons([cell("lamo", [60.0, 62, 61, 63, 59, 60]), cell("bc", [40.0, 41, 43, 39, 42, 40])])
    assert one[0]["verdict"].startswith("LaMo beats BC: ")  # a family of one: p = 0.031 < 0.05
    # the header says when cells ran with other library versions (a MuJoCo upgrade changes the data)
    runs = [{"versions": {"torch": "2.13.0", "mujoco": "4.0.1"}}, {"versions": {"torch": "2.13.0", "mujoco": "4.1.0"}},
            {"versions": {"torch": "2.13.0", "mujoco": "4.1.0"}}]
    assert scores.run_versions(runs[1:]) == "- runs' versions: torch 2.13.0, mujoco 4.1.0"
    assert "DIFFER" in scores.run_versions(runs) and "mujoco 4.0.1 (1 runs), 4.1.0 (2 runs)" in scores.run_versions(runs)
    runs[2]["hardware"] = {"cpu_model": "AMD EPYC", "cpu_capability": "AVX2"}
    assert "cpu_capability" in scores.run_versions(runs[1:]) and "DIFFER" not in scores.run_versions(runs[2:])


def test_score_table_default_prefix_never_overwrites_the_comparison_table(tmp_path, monkeypatch):
    """``benchmarks/results/scores.*`` is the comparison grid's table; a preset run or another grid
    writes beside it unless ``--out-prefix`` says otherwise."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("scores_for_prefix", ROOT / "benchmarks" / "scores.py")
    scores = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scores)
    monkeypatch.chdir(ROOT)
    base = ["--dry-run", "--runs-dir", str(tmp_path / "runs")]
    results = ROOT / "benchmarks" / "results"
    assert scores.main(["--preset", "cpu", "--tasks", "hopper", "--seeds", "0", *base])["out_prefix"] == str(results / "scores_cpu")
    grid = scores.main(["--grid", "benchmarks/grids/cpu_kitchen.yaml", *base])
    assert grid["out_prefix"] == str(results / "scores_cpu_kitchen")
    assert scores.main(["--preset", "cpu", "--tasks", "hopper", "--seeds", "0", "--out-prefix", str(tmp_path / "t"),
                        *base])["out_prefix"] == str(tmp_path / "t")


@pytest.mark.parametrize("path", sorted(p for p in (ROOT / "benchmarks" / "grids").glob("*.yaml")
                                         if p.name != "methods.yaml"), ids=lambda p: p.stem)
def test_committed_grids_load_and_their_methods_have_score_labels(path, monkeypatch):
    """Every grid file in benchmarks/grids parses, keeps its records apart from its run folders, and
    names only methods the score table can label (so --collect never fails on it)."""
    import importlib.util

    from torchrl_lamo.sweep import load_grid

    monkeypatch.chdir(ROOT)  # the grid files' paths are relative to the repository root
    grid = load_grid(path)
    assert grid.records is not None and grid.records != grid.out
    spec = importlib.util.spec_from_file_location("scores_for_grids", ROOT / "benchmarks" / "scores.py")
    scores = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scores)
    assert {m.name for m in grid.methods} <= set(scores.ALGOS)
