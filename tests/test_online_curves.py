"""benchmarks/online_curves.py on fabricated online records: the offline score (online step 0), the
final score, the per-seed gain and the paired LaMo-minus-X comparisons against a direct computation."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def oc():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("online_curves", ROOT / "benchmarks" / "online_curves.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sys.modules["heldout_curves"].BOOTSTRAP = dict(reps=500, level=0.95, seed=0)  # the statistics' module: fewer resamples
    return mod


BASE = {"online-lamo": 20.0, "online-lamo-no-pretrain": 30.0, "online-torchrl-odt": 5.0}
SLOPE = {"online-lamo": 4.0, "online-lamo-no-pretrain": 1.0, "online-torchrl-odt": 0.5}  # per 1,000 steps


def _score(method, seed, steps):
    return BASE[method] + SLOPE[method] * steps / 1000 + 2.0 * seed + (seed * seed if method == "online-lamo" else 0)


def _record(method, seed, steps=(0, 1000, 2000)):
    scores = [{"step": 10 + s, "online_env_steps": s, "score": _score(method, seed, s)} for s in steps]
    window = [r["score"] for r in scores if r["online_env_steps"] >= 1000]  # the run's score: a window mean
    return {"method": method, "task": "hopper", "seed": seed,
            "results": {"finished": True, "score": sum(window) / len(window),
                        "online": {"scores": scores, "env_steps_per_s": 30.0 + seed}}}


def test_offline_final_gain_and_tests_match_a_direct_computation(oc, tmp_path):
    recs = [_record(m, s) for m in BASE for s in (0, 1, 2)]
    recs[0]["results"]["online"]["scores"].append({"step": 99, "online_env_steps": 3000, "score": float("nan")})
    out = oc.tables(recs)
    off = out["offline"]["tasks"]["hopper"]["final"]
    fin = out["final"]["tasks"]["hopper"]["final"]
    gain = out["gain"]["tasks"]["hopper"]["final"]
    last = out["last"]["tasks"]["hopper"]["final"]
    for m in BASE:
        assert off[m]["value"] == pytest.approx(np.mean([_score(m, s, 0) for s in range(3)]))
        assert last[m]["value"] == pytest.approx(np.mean([_score(m, s, 2000) for s in range(3)]))  # the NaN left out
        window = [np.mean([_score(m, s, 1000), _score(m, s, 2000)]) for s in range(3)]
        assert fin[m]["value"] == pytest.approx(np.mean(window))  # the run's score
        assert gain[m]["by_seed"] == pytest.approx({s: 1.5 * SLOPE[m] for s in range(3)})
    comps = {c["other"]: c for c in out["gain"]["tasks"]["hopper"]["comparisons"]}
    assert comps["online-torchrl-odt"]["diff"] == pytest.approx(1.5 * (4.0 - 0.5))
    assert comps["online-torchrl-odt"]["p"] == pytest.approx(0.25)  # 3 equal positive pairs: 2 / 2^3
    assert comps["online-torchrl-odt"]["holm_family"] == 4  # final and gain, two others each
    assert out["env_steps_per_s"]["online-lamo/hopper"] == pytest.approx(31.0)
    md = tmp_path / "t.md"
    oc.write_markdown(out, md, "note")
    text = md.read_text()
    assert "| LaMo | 23.7 [" in text and "TorchRL online DT" in text and "LaMo minus (gain)" in text
    oc.plot(out, tmp_path / "t.png", "t")
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
    json.dumps(out, default=str)
