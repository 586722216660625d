"""A sweep needs no checkout: a grid names the script it runs (relative to the grid file) or an
importable module (``python -m``), and its records name them the same way from any folder.

The grid, its method table, a tiny trainer script and a tiny installed-style package all live in
``tmp_path``; the sweep runs as a subprocess whose working folder is neither the checkout nor the
grid's folder. Nothing trains (the trainer writes the ``results.json`` a cell expects).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from torchrl_lamo.sweep import Grid, load_grid
from torchrl_lamo.sweep.cell import cell_command
from torchrl_lamo.trainer.config import UsageError

pytestmark = pytest.mark.slow  # drives the sweep's command line

ROOT = Path(__file__).resolve().parents[1]

TRAINER = '''\
"""A tiny trainer: a finished results.json whose score is the seed."""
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
    res = {"config": cfg.to_dict(), "finished": True, "score": float(cfg.seed) + SHIFT, "evals": [],
           "train": {"steps": cfg.steps}, "script_wall_time_s": 0.1}
    (out / "results.json").write_text(json.dumps(res))


if __name__ == "__main__":
    cli(main)
'''


@pytest.fixture()
def layout(tmp_path):
    """tmp/grids/{grid,table}.yaml, tmp/scripts/tiny.py, tmp/lib/tinytrainer/train.py, tmp/elsewhere."""
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "tiny.py").write_text(TRAINER.replace("SHIFT", "0.0"))
    pkg = tmp_path / "lib" / "tinytrainer"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "train.py").write_text(TRAINER.replace("SHIFT", "100.0"))
    grids = tmp_path / "grids"
    grids.mkdir()
    (grids / "table.yaml").write_text(yaml.safe_dump({"mod": {"module": "tinytrainer.train", "args": ["--lr", "1e-4"]}}))
    grid = {"name": "installed", "out": str(tmp_path / "runs"), "records": str(tmp_path / "records"), "preset": "cpu",
            "tasks": ["hopper"], "ratios": [1], "seeds": [0, 1], "method_table": "table.yaml",
            "methods": {"tiny": {"script": "../scripts/tiny.py", "args": ["--steps", "3"]}, "mod": {}},
            "session_args": ["--no-progress"], "retries": 0}
    (grids / "grid.yaml").write_text(yaml.safe_dump(grid))
    (tmp_path / "elsewhere").mkdir()
    return tmp_path


def _sweep(tmp: Path, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp / "lib")])}
    return subprocess.run([sys.executable, "-m", "torchrl_lamo.sweep", str(tmp / "grids" / "grid.yaml"), *args],
                          cwd=cwd or tmp / "elsewhere", env=env, capture_output=True, text=True, timeout=300)


def test_grid_runs_its_own_script_and_module_from_any_folder(layout):
    tmp = layout
    proc = _sweep(tmp)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    for seed in (0, 1):
        tiny = json.loads((tmp / "runs" / "tiny" / f"hopper-r1-s{seed}" / "results.json").read_text())
        mod = json.loads((tmp / "runs" / "mod" / f"hopper-r1-s{seed}" / "results.json").read_text())
        assert tiny["score"] == seed and tiny["config"]["steps"] == 3  # the script, with the grid's flags
        assert mod["score"] == 100.0 + seed and mod["config"]["lr"] == pytest.approx(1e-4)  # the module, its table's flags
    # records name the script relative to the grid's folder and the module by name: no absolute path
    rec = json.loads((tmp / "records" / "tiny" / "hopper-r1-s0.json").read_text())
    assert rec["command"] == ["../scripts/tiny.py", "--preset", "cpu", "--env", "hopper", "--ratio", "1", "--seed", "0",
                              "--steps", "3"]
    rec = json.loads((tmp / "records" / "mod" / "hopper-r1-s1.json").read_text())
    assert rec["command"] == ["-m", "tinytrainer.train", "--preset", "cpu", "--env", "hopper", "--ratio", "1",
                              "--seed", "1", "--lr", "1e-4"]
    # from another folder and without the run folders, the records still match: every cell is skipped
    (tmp / "elsewhere" / "deeper").mkdir()
    again = _sweep(tmp, "--out", str(tmp / "fresh"), cwd=tmp / "elsewhere" / "deeper")
    assert again.returncode == 0, again.stderr[-2000:]
    summary = json.loads(next((tmp / "fresh").glob("*summary*.json")).read_text())
    assert {c["status"] for c in summary["cells"]} == {"skipped"}
    assert not (tmp / "fresh" / "tiny").exists()


def test_missing_script_is_one_line_naming_the_grid_and_the_fix(layout):
    tmp = layout
    grid = yaml.safe_load((tmp / "grids" / "grid.yaml").read_text())
    grid["methods"]["tiny"]["script"] = "scripts/tiny.py"  # relative to the checkout's habit, not to the grid
    (tmp / "grids" / "grid.yaml").write_text(yaml.safe_dump(grid))
    proc = _sweep(tmp)
    assert proc.returncode == 2 and not (tmp / "runs").exists()
    line = proc.stderr.strip().splitlines()
    assert len(line) == 1, proc.stderr
    assert str(tmp / "grids" / "grid.yaml") in line[0]
    assert "methods.tiny.script: scripts/tiny.py is not a file" in line[0]
    assert str(tmp / "grids") in line[0] and "fix the path" in line[0]
    with pytest.raises(UsageError, match=r"methods.mod.module: nosuch.mod is not importable here; install"):
        Grid.from_dict({**grid, "method_table": None, "methods": {"mod": {"module": "nosuch.mod"}}}, folder=tmp)
    with pytest.raises(UsageError, match="gives both script and module"):
        Grid.from_dict({**grid, "methods": {"x": {"script": "a.py", "module": "b"}}}, folder=tmp / "grids")


def test_module_method_commands_plain_and_under_torchrun(layout, monkeypatch):
    monkeypatch.syspath_prepend(str(layout / "lib"))
    grid = yaml.safe_load((layout / "grids" / "grid.yaml").read_text())
    grid["methods"]["ddp"] = {"module": "tinytrainer.train", "resources": {"nproc": 2}}
    (layout / "grids" / "grid.yaml").write_text(yaml.safe_dump(grid))
    g = load_grid(layout / "grids" / "grid.yaml")
    by = {c.method: c for c in g.cells()}
    assert cell_command(g, by["mod"])[:3] == [sys.executable, "-m", "tinytrainer.train"]
    assert cell_command(g, by["tiny"])[1] == str(layout / "scripts" / "tiny.py")
    ddp = cell_command(g, by["ddp"], "checkpoint")
    assert ddp[1:9] == ["-m", "torchrl_lamo.sweep._torchrun", "--standalone", "--nproc_per_node", "2",
                        "-m", "tinytrainer.train", "--resume"]
