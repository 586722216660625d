"""benchmarks/heldout_curves.py on fabricated sweep records: the curves, the final-step values and
the paired LaMo-minus-X comparisons against a direct computation."""

import importlib.util
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def hc():
    spec = importlib.util.spec_from_file_location("heldout_curves", ROOT / "benchmarks" / "heldout_curves.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.BOOTSTRAP = dict(reps=500, level=0.95, seed=0)
    return mod


def _loss(method, task, seed, step):
    base = {"lamo": 0.5, "dt-paper": 0.8, "lamo-no-pretrain": 0.6}[method] + (0.3 if task == "walker2d" else 0)
    return base / (1 + step / 100) + 0.01 * seed + (0.02 * seed * seed if method == "dt-paper" else 0)


def _record(method, task, seed, steps=(50, 100, 150)):
    evals = [{"step": s, "target_return": t, "heldout_action_loss": _loss(method, task, seed, s)}
             for s in steps for t in (1800.0, 3600.0)]  # two target rows per round, one loss
    return {"method": method, "task": task, "seed": seed, "results": {"finished": True, "evals": evals}}


def _exact_p(d):
    obs = abs(np.mean(d))
    flips = [abs(np.mean(np.array(s) * d)) for s in itertools.product((1, -1), repeat=len(d))]
    return np.mean([f >= obs - 1e-12 for f in flips])


def test_curves_finals_and_tests_match_a_direct_computation(hc, tmp_path):
    recs = [_record(m, t, s) for m in ("lamo", "dt-paper", "lamo-no-pretrain") for t in ("hopper", "walker2d")
            for s in (0, 1, 2)]
    recs.append(_record("lamo", "hopper", 3, steps=(50, 100)))  # a seed that stopped early: not in the final step
    recs[0]["results"]["evals"].append({"step": 200, "heldout_action_loss": None})  # a null round: left out
    out = hc.summarise(hc.curves_from_records(recs))
    hop = out["tasks"]["hopper"]
    assert hop["methods"] == ["lamo", "lamo-no-pretrain", "dt-paper"]
    c = hop["curves"]["lamo"]
    assert c[100]["n"] == 4 and c[150]["n"] == 3
    assert c[100]["value"] == pytest.approx(np.mean([_loss("lamo", "hopper", s, 100) for s in range(4)]))
    lo = min(_loss("lamo", "hopper", s, 100) for s in range(4))
    hi = max(_loss("lamo", "hopper", s, 100) for s in range(4))
    assert lo - 1e-9 <= c[100]["low"] <= c[100]["value"] <= c[100]["high"] <= hi + 1e-9
    fin = hop["final"]["lamo"]
    assert fin["step"] == 100 and sorted(fin["by_seed"]) == [0, 1, 2, 3]  # the last step every seed logged
    # lamo's final step (100) differs from the others' (150): no comparison on hopper
    assert hop["comparisons"] == []
    walk = out["tasks"]["walker2d"]
    comps = {c["other"]: c for c in walk["comparisons"]}
    ps = []
    for other in ("lamo-no-pretrain", "dt-paper"):
        d = np.array([_loss("lamo", "walker2d", s, 150) - _loss(other, "walker2d", s, 150) for s in range(3)])
        assert comps[other]["diff"] == pytest.approx(d.mean())
        assert comps[other]["p"] == pytest.approx(_exact_p(d))
        assert comps[other]["p_min"] == pytest.approx(0.25)
        assert d.min() - 1e-9 <= comps[other]["diff_low"] <= comps[other]["diff_high"] <= d.max() + 1e-9
        ps.append(comps[other]["p"])
    order = np.argsort(ps)  # Holm by hand over the family of two
    adj = np.maximum.accumulate([min(1.0, (len(ps) - k) * ps[i]) for k, i in enumerate(order)])
    for k, i in enumerate(order):
        assert comps[("lamo-no-pretrain", "dt-paper")[i]]["p_holm"] == pytest.approx(adj[k])
    # paired curves: LaMo minus X on the seeds both logged at a step (hopper's seed 3 has no partner)
    for task, t in out["tasks"].items():
        for other in ("lamo-no-pretrain", "dt-paper"):
            rows = t["paired_curves"][other]
            assert sorted(rows) == [50, 100, 150]
            for step, row in rows.items():
                d = {s: _loss("lamo", task, s, step) - _loss(other, task, s, step) for s in range(3)}
                assert row["by_seed"] == pytest.approx(d) and row["value"] == pytest.approx(np.mean(list(d.values())))
                assert min(d.values()) - 1e-9 <= row["low"] <= row["value"] <= row["high"] <= max(d.values()) + 1e-9
    assert "lamo" not in out["tasks"]["hopper"]["paired_curves"]
    hc.write_markdown(out, tmp_path / "h.md", "note")
    hc.plot(out, tmp_path / "h.png", "t")
    json.dumps(out, default=str)
    assert "paired by seed" in (tmp_path / "h.md").read_text()
    assert "0.25" in (tmp_path / "h.md").read_text() and (tmp_path / "h.png").stat().st_size > 1000


def test_two_ratios_of_one_seed_are_two_groups_never_one(hc, tmp_path):
    """The tables key a task's seeds by seed: a grid with two ratios must give two groups, or the
    second ratio's run of a seed would replace the first's without a word."""
    import yaml

    (tmp_path / "x.py").write_text("")
    grid = tmp_path / "g.yaml"
    grid.write_text(yaml.safe_dump({"name": "g", "root": str(tmp_path), "out": str(tmp_path / "runs"),
                                    "preset": "cpu", "tasks": ["hopper"], "ratios": [0.01, 1], "seeds": [0],
                                    "methods": {"lamo": {"script": "x.py"}}}))
    for ratio, shift in (("0.01", 0.0), ("1", 0.2)):
        run = tmp_path / "runs" / "lamo" / f"hopper-r{ratio}-s0"
        run.mkdir(parents=True)
        res = _record("lamo", "hopper", 0)["results"]
        for e in res["evals"]:
            e["heldout_action_loss"] += shift
        (run / "results.json").write_text(json.dumps(res))
    recs, missing = hc.load_records(grid, run_folders=True)
    assert missing == [] and sorted(r["task"] for r in recs) == ["hopper (ratio 0.01)", "hopper (ratio 1)"]
    out = hc.summarise(hc.curves_from_records(recs))
    one, full = out["tasks"]["hopper (ratio 0.01)"], out["tasks"]["hopper (ratio 1)"]
    assert full["curves"]["lamo"][50]["value"] == pytest.approx(one["curves"]["lamo"][50]["value"] + 0.2)


def test_a_one_ratio_grid_outside_the_repo_names_its_ratio(hc, tmp_path):
    """Groups of a one-ratio grid are named by task alone, so the note and the plot's title say the
    ratio; a grid file outside the repository is named by its full path."""
    import yaml

    (tmp_path / "x.py").write_text("")
    grid = tmp_path / "g.yaml"
    grid.write_text(yaml.safe_dump({"name": "g", "root": str(tmp_path), "out": str(tmp_path / "runs"),
                                    "preset": "cpu", "tasks": ["hopper"], "ratios": [0.01], "seeds": [0, 1],
                                    "methods": {"lamo": {"script": "x.py"}}}))
    for seed in (0, 1):
        run = tmp_path / "runs" / "lamo" / f"hopper-r0.01-s{seed}"
        run.mkdir(parents=True)
        (run / "results.json").write_text(json.dumps(_record("lamo", "hopper", seed)["results"]))
    prefix = tmp_path / "out" / "curves"
    prefix.parent.mkdir()
    assert hc.main(["--grid", str(grid), "--run-folders", "--out-prefix", str(prefix)]) == 0
    summary = json.loads(prefix.with_suffix(".json").read_text())
    assert summary["grid"] == str(grid) and summary["ratios"] == [0.01] and list(summary["tasks"]) == ["hopper"]
    assert summary["note"].startswith(f"Grid `{grid}` (ratio 0.01), 2 finished cells (run folders)"), summary["note"]
    assert "(ratio 0.01)" in prefix.with_suffix(".md").read_text()
