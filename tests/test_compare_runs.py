"""benchmarks/compare_runs.py: two run folders of the same command are the same behaviour only when
their logged losses, evaluation episodes and score agree (lengths exactly, values to --rtol)."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("compare_runs", ROOT / "benchmarks" / "compare_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _results(loss=0.5, length=100, ret=300.0, score=30.0, wall=10.0):
    eps = [{"seed": 1, "return": ret, "length": length}, {"seed": 2, "return": ret + 1, "length": length + 5}]
    return {"finished": True, "score": score, "script_wall_time_s": wall,
            "train": {"wall_time_s": wall / 2, "eval_time_s": wall / 4},
            "train_log": [{"step": 10, "loss_action": loss}, {"step": 20, "loss_action": loss / 2}],
            "evals": [{"step": 20, "episodes": eps, "lora_merged": True}]}


def test_same_behaviour_and_each_kind_of_difference(tmp_path):
    cr = _module()
    same = cr.compare(_results(), _results(loss=0.5 * (1 + 1e-7), wall=8.0), rtol=1e-5)
    assert same["same_behaviour"] and same["problems"] == []
    assert same["wall_time_s"]["script"]["speedup"] == 10.0 / 8.0
    assert not cr.compare(_results(), _results(length=101), rtol=1e-5)["episode_lengths_equal"]
    for other, needle in ((_results(loss=0.6), "action loss"), (_results(ret=301.0), "episode return"),
                          (_results(score=31.0), "score"), (_results(length=101), "another length")):
        res = cr.compare(_results(), other, rtol=1e-5)
        assert not res["same_behaviour"] and any(needle in p for p in res["problems"]), res["problems"]
    # the command line: exit 0 / 1, the table written, an unfinished run refused
    for name, res in (("a", _results()), ("b", _results()), ("c", _results(score=1.0)), ("d", {"finished": False})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(res))
    assert cr.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "out")]) == 0
    assert "behaviour kept: **yes**" in (tmp_path / "out.md").read_text()
    assert json.loads((tmp_path / "out.json").read_text())["same_behaviour"] is True
    assert cr.main([str(tmp_path / "a"), str(tmp_path / "c")]) == 1
    assert cr.main([str(tmp_path / "a"), str(tmp_path / "d")]) == 2
    for bad in ("nan", "inf", "-1"):  # a NaN tolerance would call any two runs the same
        assert cr.main([str(tmp_path / "a"), str(tmp_path / "c"), "--rtol", bad]) == 2
