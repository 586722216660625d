"""``--time-budget`` of the local engine starts no cell that its method's finished cells say
would end after the budget (``sweep/budget.py``), and fills the time with cells that fit.

The grids point at a tiny script in ``tmp_path`` that reports ``--steps`` as its script wall
time, so a method's "duration" is one flag: ``long`` claims 5,000 s a cell, ``short`` 3 s. The
sweep runs the script as it runs the examples (one subprocess a cell); nothing trains.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from torchrl_lamo.sweep import main
from torchrl_lamo.sweep.budget import expected_wall_s
from torchrl_lamo.sweep.grid import Cell, load_grid

SCRIPT = '''\
"""A tiny trainer whose results.json says it ran --steps seconds."""
import json
from dataclasses import dataclass
from pathlib import Path

from torchrl_lamo.trainer.config import BaseConfig, cli, parse_config


@dataclass
class Config(BaseConfig):
    pass


def main(argv=None):
    cfg = parse_config(Config, {"cpu": {}}, argv, default_preset="cpu")
    cfg.dataset = cfg.dataset or "hopper-medium"  # as OfflineSession fills it (records compare it)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"config": cfg.to_dict(), "finished": True, "score": float(cfg.seed), "evals": [],
           "train": {"steps": cfg.steps}, "script_wall_time_s": float(cfg.steps)}
    (out / "results.json").write_text(json.dumps(res))


if __name__ == "__main__":
    cli(main)
'''


def _grid(tmp_path: Path, seeds: list[int], tasks=("hopper",), out: str = "runs") -> Path:
    (tmp_path / "tiny.py").write_text(SCRIPT)
    path = tmp_path / f"grid-{len(seeds)}-{out}.yaml"
    path.write_text(yaml.safe_dump({
        "name": "budget", "root": str(tmp_path), "out": str(tmp_path / out), "records": str(tmp_path / "records"),
        "preset": "cpu", "tasks": list(tasks), "ratios": [1], "seeds": seeds,
        "methods": {"long": {"script": "tiny.py", "args": ["--steps", "5000"]},
                    "short": {"script": "tiny.py", "args": ["--steps", "3"]}},
        "session_args": ["--no-progress"]}))
    return path


def _statuses(summary: dict) -> dict[str, str]:
    return {c["key"]: c["status"] for c in summary["cells"]}


def test_a_cell_that_would_run_past_the_budget_waits_and_shorter_ones_run(tmp_path):
    first = main([str(_grid(tmp_path, [0]))])  # no budget: both methods finish once, and say how long they took
    assert set(_statuses(first).values()) == {"finished"}

    later = main([str(_grid(tmp_path, [0, 1, 2])), "--time-budget", "600"])
    status = _statuses(later)
    assert status["long/hopper-r1-s0"] == status["short/hopper-r1-s0"] == "skipped"
    for seed in (1, 2):
        assert status[f"long/hopper-r1-s{seed}"].startswith("not run (time budget: ~5000 s expected, ")
        assert status[f"short/hopper-r1-s{seed}"] == "finished"  # the worker went on to the short cells
        assert not (tmp_path / "runs" / "long" / f"hopper-r1-s{seed}").exists()  # never started

    again = main([str(_grid(tmp_path, [0, 1, 2]))])  # the next sweep, without a budget, runs what waited
    assert _statuses(again)["long/hopper-r1-s1"] == "finished"


def test_the_estimate_comes_from_records_on_a_fresh_machine(tmp_path):
    main([str(_grid(tmp_path, [0]))])  # writes the records
    fresh = main([str(_grid(tmp_path, [0, 1], out="fresh")), "--time-budget", "600"])  # no run folders here
    status = _statuses(fresh)
    assert status["long/hopper-r1-s0"] == "skipped"  # from its record
    assert status["long/hopper-r1-s1"].startswith("not run (time budget: ~5000 s expected")
    assert status["short/hopper-r1-s1"] == "finished"


def test_a_method_with_no_finished_cell_starts_while_the_budget_lasts(tmp_path):
    summary = main([str(_grid(tmp_path, [0])), "--time-budget", "600"])
    assert set(_statuses(summary).values()) == {"finished"}  # nothing known about `long` yet: it runs


def test_expected_wall_prefers_the_same_task_and_skips_unreadable_files(tmp_path):
    grid_file = _grid(tmp_path, [0, 1], tasks=("hopper", "walker2d"))
    grid = load_grid(grid_file)

    def put(path: Path, wall, finished=True):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"finished": finished, "script_wall_time_s": wall}))

    target = Cell("long", "hopper", 1.0, 1)
    assert expected_wall_s(grid, target) is None
    put(grid.run_dir(Cell("long", "walker2d", 1.0, 0)) / "results.json", 900.0)
    assert expected_wall_s(grid, target) == 900.0  # another task's, while this task has none
    put(grid.run_dir(Cell("long", "hopper", 1.0, 0)) / "results.json", 300.0)
    assert expected_wall_s(grid, target) == 300.0  # this task's, once there is one
    put(grid.run_dir(Cell("long", "walker2d", 1.0, 1)) / "results.json", 5e6, finished=False)  # cut: no estimate
    (grid.records / "long").mkdir(parents=True)
    (grid.records / "long" / "hopper-r1-s1.json").write_text("{not json")  # its own, corrupt: ignored
    assert expected_wall_s(grid, target) == 300.0
    rec = {"format": 1, "results": {"finished": True, "script_wall_time_s": 450.0}}
    (grid.records / "long" / "walker2d-r1-s1.json").write_text(json.dumps(rec))
    assert expected_wall_s(grid, target) == 300.0  # still this task's
    assert expected_wall_s(grid, Cell("short", "hopper", 1.0, 1)) is None  # per method
