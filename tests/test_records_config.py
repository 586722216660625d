"""Sweep records match on the config a cell resolves to now, not only on its flags.

``--print-config`` (``trainer/config/parsing.py``) prints the checked config and exits before any work;
``sweep/records.py`` runs each cell's script with it and compares the result with the record's
``results.config``. The grids here point at a tiny script in ``tmp_path`` that uses
``parse_config`` with presets read from a JSON file beside it, so a test changes a preset
between two sweeps the way an edit of an example's ``PRESETS`` would, while the grid's flags
stay the same. No data, model or training: the script writes its ``results.json`` at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import pytest
import yaml

from torchrl_lamo.sweep import main
from torchrl_lamo.sweep import records as records_mod
from torchrl_lamo.trainer.config import BaseConfig, UsageError

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = '''\
"""A tiny trainer: parse_config with presets from presets.json, results.json at once."""
import json
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_lamo.trainer.config import BaseConfig, cli, parse_config

PRESETS = json.loads((Path(__file__).parent / "presets.json").read_text())


@dataclass
class Config(BaseConfig):
    hidden: int = field(default=8, metadata={"help": "width"})
    # EXTRA FIELD


def main(argv=None):
    cfg = parse_config(Config, PRESETS, argv, default_preset="cpu")
    cfg.dataset = cfg.dataset or "hopper-medium"  # as OfflineSession fills it
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"config": {**cfg.to_dict(), "name": "tiny " + cfg.env, "versions": {"python": "x"}},
           "finished": True, "score": float(cfg.steps), "train": {"steps": cfg.steps}, "evals": []}
    (out / "results.json").write_text(json.dumps(res))
    return res


if __name__ == "__main__":
    cli(main)
'''

PRESETS = {"cpu": {"steps": 400, "eval_every": 200, "batch_size": 16}, "other": {"steps": 7}}


def _tiny(folder: Path, presets=PRESETS, extra_field: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "presets.json").write_text(json.dumps(presets))
    script = folder / "tiny.py"
    script.write_text(SCRIPT.replace("    # EXTRA FIELD", extra_field))
    return script


def _load(script: Path, name: str):
    """The tiny script as a module (as the sweep's resolver imports it)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, script)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _expected(mod, **values) -> dict:
    """The reference: the dataclass built directly from defaults < preset < flags."""
    return json.loads(json.dumps(dataclasses.asdict(mod.Config(**values))))


# ---------------------------------------------------------------------- --print-config
def test_print_config_prints_the_preset_resolved_config_and_exits_before_any_work(tmp_path, capsys):
    mod = _load(_tiny(tmp_path / "s"), "tiny_print_config")
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        mod.main(["--preset", "cpu", "--env", "walker2d", "--seed", "3", "--lr", "0.002", "--out", str(out),
                  "--print-config"])
    assert stop.value.code == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert len(printed) == 1
    want = _expected(mod, **PRESETS["cpu"], preset="cpu", env="walker2d", seed=3, lr=0.002, out=str(out))
    assert json.loads(printed[0]) == want and want["steps"] == 400
    assert not out.exists()  # nothing was set up
    assert "print_config" not in want  # an action of this invocation, not a field

    mod.main(["--out", str(out)])  # a real run (the default preset), then --print-config of its --resume
    with pytest.raises(SystemExit) as stop:
        mod.main(["--resume", str(out), "--no-progress", "--print-config"])
    assert stop.value.code == 0
    resumed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = json.loads((out / "results.json").read_text())["config"]
    assert resumed["resume"] == str(out) and resumed["progress"] is False
    assert {k: resumed[k] for k in ("steps", "eval_every", "batch_size", "preset", "dataset", "hidden")} == \
        {k: saved[k] for k in ("steps", "eval_every", "batch_size", "preset", "dataset", "hidden")}
    with pytest.raises(UsageError, match="drop --steps"):  # a resume still refuses run settings
        mod.main(["--resume", str(out), "--steps", "9", "--print-config"])


def test_print_config_is_in_help_and_not_saved(tmp_path, capsys):
    mod = _load(_tiny(tmp_path / "s"), "tiny_print_help")
    with pytest.raises(SystemExit):
        mod.main(["--help"])
    assert "--print-config" in capsys.readouterr().out
    from torchrl_lamo.trainer.config import config_to_yaml

    cfg = mod.Config()
    assert "print" not in config_to_yaml(cfg) and "print_config" not in {f.name for f in dataclasses.fields(cfg)}
    assert issubclass(mod.Config, BaseConfig)


# ---------------------------------------------------------------------- the comparison
def test_config_diff_rules():
    diff = records_mod.config_diff
    old = {"env": "hopper", "dataset": "hopper-medium", "steps": 400, "lr": 1e-4, "ratio": 1.0, "out": "/a",
           "device": "cpu", "threads": 2, "progress": True, "versions": {"torch": "1"}, "name": "x"}
    new = {"env": "hopper", "dataset": None, "steps": 400, "lr": 0.0001, "ratio": 1, "out": None, "device": "auto",
           "threads": None, "progress": False, "resume": None, "overwrite": False, "config": None}
    assert diff(new, old) == []  # session fields, the run folder, record-only keys; dataset as the run fills it
    assert diff({**new, "steps": 1500}, old) == [("steps", 400, 1500)]
    assert diff({**new, "dataset": "hopper-expert"}, old) == [("dataset", "hopper-medium", "hopper-expert")]
    # a field the record lacks: matches at its default, else differs (and with no known default)
    assert diff({**new, "knob": 3}, old, {"knob": 3}) == []
    assert [d[0] for d in diff({**new, "knob": 5}, old, {"knob": 3})] == ["knob"]
    assert [d[0] for d in diff({**new, "knob": 3}, old, {})] == ["knob"]
    assert diff({**new, "targets": (1, 2)}, {**old, "targets": [1, 2]}) == []  # after a JSON round-trip


# ---------------------------------------------------------------------- records in a sweep
def _grid(tmp_path: Path, script: Path, records: Path, name: str = "grid.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump({
        "name": "tiny", "root": str(script.parent), "out": str(tmp_path / "runs"), "records": str(records),
        "preset": "cpu", "tasks": ["hopper"], "ratios": [1], "seeds": [0],
        "methods": {"tiny": {"script": os.path.relpath(script, tmp_path)}}, "args": ["--hidden", "16"],
        "session_args": ["--no-progress"]}))
    return path


@pytest.fixture
def resolve_in_process(monkeypatch):
    """The resolver's own code (``sweep/_resolve.py``) in this process, where torch is imported
    already: seconds less per sweep than its subprocess (which the preset-change test's last
    sweep runs)."""
    import tempfile

    from torchrl_lamo.sweep import _resolve

    def resolve_configs(grid, cells):
        with tempfile.TemporaryDirectory() as scratch:
            answers = _resolve.resolve([records_mod._request(grid, c, Path(scratch)) for c in cells])
        return {c.key: a for c, a in zip(cells, answers)}

    monkeypatch.setattr(records_mod, "resolve_configs", resolve_configs)


def _record_and_forget(tmp_path: Path, script: Path) -> tuple[Path, Path, Path]:
    """A finished cell recorded (its run made in-process, then --collect), and a fresh 'machine'."""
    records = tmp_path / "records"
    grid = _grid(tmp_path, script, records)
    mod = _load(script, f"tiny_run_{abs(hash(str(tmp_path)))}")
    mod.main(["--preset", "cpu", "--env", "hopper", "--ratio", "1", "--seed", "0",
              "--out", str(tmp_path / "runs" / "tiny" / "hopper-r1-s0"), "--hidden", "16", "--no-progress"])
    main([str(grid), "--collect"])
    (rec_file,) = records.rglob("*.json")
    assert json.loads(rec_file.read_text())["results"]["config"]["steps"] == 400
    return grid, rec_file, tmp_path / "fresh"


def test_stale_record_after_a_preset_change_runs_again(tmp_path, capsys, resolve_in_process, monkeypatch):
    script = _tiny(tmp_path / "s")
    grid, rec_file, fresh = _record_and_forget(tmp_path, script)
    capsys.readouterr()

    same = main([str(grid), "--out", str(fresh)])  # nothing changed: the record is the cell's result
    assert [(c["status"], c["source"]) for c in same["cells"]] == [("skipped", "record")]
    assert not (fresh / "tiny").exists() and "is stale:" not in capsys.readouterr().out

    _tiny(tmp_path / "s", {**PRESETS, "cpu": {**PRESETS["cpu"], "steps": 1500}})  # same flags, new preset
    collected = main([str(grid), "--out", str(fresh), "--collect"])
    assert [c["status"] for c in collected["cells"]] == ["not run (--collect)"]
    assert collected["table"] == [] and not collected["cells"][0]["finished"]
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "is stale:" in ln]
    assert lines == ["[sweep] record of tiny hopper r=1 s=0 is stale: steps 400 -> 1500; the cell runs again"]

    monkeypatch.undo()  # from here the sweep's own resolver subprocess
    again = main([str(grid), "--out", str(fresh)])  # the cell runs again and its record is replaced
    assert "[sweep] record of tiny hopper r=1 s=0 is stale: steps 400 -> 1500; the cell runs again" in \
        capsys.readouterr().out
    assert [(c["status"], c["source"], c["score"]) for c in again["cells"]] == [("finished", "run folder", 1500.0)]
    assert json.loads(rec_file.read_text())["results"]["config"]["steps"] == 1500


def test_record_without_a_new_default_field_still_matches(tmp_path, capsys, resolve_in_process):
    script = _tiny(tmp_path / "s")
    grid, rec_file, fresh = _record_and_forget(tmp_path, script)
    assert "knob" not in json.loads(rec_file.read_text())["results"]["config"]

    field = '    knob: int = field(default=3, metadata={"help": "added after the record"})'
    _tiny(tmp_path / "s", extra_field=field)  # a field added later, at its default: old runs unchanged
    kept = main([str(grid), "--out", str(fresh), "--dry-run"])
    assert [c["status"] for c in kept["cells"]] == ["skipped"]

    _tiny(tmp_path / "s", {**PRESETS, "cpu": {**PRESETS["cpu"], "knob": 5}}, extra_field=field)
    dry = main([str(grid), "--out", str(fresh), "--dry-run"])  # the preset sets it: another experiment
    assert [c["status"] for c in dry["cells"]] == ["dry-run"]
    assert "[sweep] record of tiny hopper r=1 s=0 is stale: knob (absent) -> 5; the cell runs again" in \
        capsys.readouterr().out


def test_a_script_that_cannot_resolve_leaves_its_record_unmatched(tmp_path, capsys, resolve_in_process):
    script = _tiny(tmp_path / "s")
    grid, _, fresh = _record_and_forget(tmp_path, script)
    _tiny(tmp_path / "s", {**PRESETS, "cpu": {**PRESETS["cpu"], "steps": 0}})  # the preset no longer validates
    # The record is not taken as this cell's (it cannot be checked) ... and the pre-flight then refuses
    # the grid before any cell starts, naming the cell and the bad value (it would fail in every cell).
    with pytest.raises(UsageError, match=r"tiny hopper r=1 s=0: s/tiny.py: --steps 0: must be >= 1\. No cell was started"):
        main([str(grid), "--out", str(fresh), "--dry-run"])
    out = capsys.readouterr().out
    assert "[sweep] record of tiny hopper r=1 s=0 cannot be checked (s/tiny.py --print-config: --steps 0: must be " \
           ">= 1.); the cell runs again" in out
    assert not (fresh / "tiny").exists()


def test_a_finished_run_folder_with_another_config_is_kept_and_named(tmp_path, capsys, resolve_in_process):
    script = _tiny(tmp_path / "s")
    grid, _, _ = _record_and_forget(tmp_path, script)  # its run folder (tmp_path/runs) is finished
    run_file = tmp_path / "runs" / "tiny" / "hopper-r1-s0" / "results.json"
    before = run_file.read_bytes()
    capsys.readouterr()
    same = main([str(grid), "--dry-run"])
    assert [c["status"] for c in same["cells"]] == ["skipped"] and "another config" not in capsys.readouterr().out

    _tiny(tmp_path / "s", {**PRESETS, "cpu": {**PRESETS["cpu"], "steps": 1500}})
    kept = main([str(grid)])  # a real sweep: the user's run folder is neither rerun nor touched
    assert [(c["status"], c["score"]) for c in kept["cells"]] == [("skipped", 400.0)]
    assert run_file.read_bytes() == before
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if "another config" in ln]
    assert line.startswith("[sweep] run folder of tiny hopper r=1 s=0 finished with another config than the grid "
                           "gives now (steps 400 -> 1500); kept and counted as finished: move ")
    assert line.endswith("aside (or set another out) to run it again")


def test_a_record_made_under_another_sampling_scheme_is_stale():
    """No flag sets the data sampling scheme (it is the task's): a Breakout record made before the
    Atari scheme (no ``dataset.sampling``, i.e. lamo-mujoco) is another experiment than the cell runs
    now; a MuJoCo record without the field is the same one."""
    from torchrl_lamo.sweep.grid import Cell
    from torchrl_lamo.sweep.records import behaviour_diff

    breakout, hopper = Cell("lamo", "breakout", 1.0, 0), Cell("lamo", "hopper", 0.01, 0)
    old = {"dataset": {"dataset_id": "x"}}  # made before buffers recorded their scheme
    assert behaviour_diff(old, breakout) == [("sampling", "lamo-mujoco", "lamo-atari")]
    assert behaviour_diff(old, hopper) == []
    assert behaviour_diff({"dataset": {"sampling": "lamo-atari"}}, breakout) == []
    assert behaviour_diff({"dataset": {"sampling": "lamo-atari"}}, hopper) == [("sampling", "lamo-atari", "lamo-mujoco")]
    assert behaviour_diff({}, breakout) == []  # no dataset section: nothing to compare
