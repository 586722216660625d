"""The score tables' statistics (issue 28): our calls of rliable, scipy and statsmodels against
direct computations on small examples, and the never-average-a-NaN rule."""

import itertools
import math

import numpy as np
import pytest
from scipy import stats

from torchrl_lamo.sweep.table import (aggregate_intervals, finite_score, holm, improvement_probability,
                                      paired_permutation_test, table_rows)

SCORES = np.array([[10.0, 80.0], [20.0, 70.0], [30.0, 60.0], [40.0, 90.0], [95.0, 5.0], [50.0, 55.0]])  # 6 runs x 2 tasks


def test_aggregates_equal_a_direct_computation():
    out = aggregate_intervals({"m": SCORES}, reps=500, seed=3)["m"]
    flat = np.sort(SCORES.ravel())  # 12 scores: IQM drops the 3 lowest and the 3 highest
    assert out["iqm"]["value"] == pytest.approx(flat[3:9].mean()) == pytest.approx(stats.trim_mean(SCORES, 0.25, axis=None))
    assert out["mean"]["value"] == pytest.approx(SCORES.mean())
    assert out["median"]["value"] == pytest.approx(np.median(SCORES.mean(0)))  # median of the task means
    assert out["optimality_gap"]["value"] == pytest.approx(100 - np.minimum(SCORES, 100).mean())
    for v in out.values():
        assert v["low"] <= v["value"] <= v["high"]
    # seeded: the same call gives the same interval, another seed another one, and the caller's
    # numpy global state is left as it was
    np.random.seed(123)
    before = np.random.random()
    np.random.seed(123)
    again = aggregate_intervals({"m": SCORES}, reps=500, seed=3)["m"]
    assert np.random.random() == before
    assert again == out
    assert aggregate_intervals({"m": SCORES}, reps=500, seed=4)["m"]["iqm"] != out["iqm"]


def test_probability_of_improvement_equals_counting_pairs():
    x, y = np.array([[3.0], [5.0], [7.0]]), np.array([[4.0], [6.0]])
    # pairs (x > y): 3>? none; 5>4; 7>4, 7>6 -> 3 of 6
    out = improvement_probability(x, y, reps=300, seed=0)
    assert out["value"] == pytest.approx(3 / 6)
    assert 0 <= out["low"] <= out["value"] <= out["high"] <= 1
    assert improvement_probability(x + 10, y, reps=300, seed=0) == {"value": 1.0, "low": 1.0, "high": 1.0}


def test_paired_permutation_p_equals_enumerating_the_sign_flips():
    a, b = {0: 5.0, 1: 1.0, 2: 4.0}, {0: 2.0, 1: 2.0, 2: 0.0}
    d = np.array([3.0, -1.0, 4.0])
    obs = abs(d.mean())
    flips = [abs((np.array(s) * d).mean()) for s in itertools.product((1, -1), repeat=3)]  # all 8
    expected = sum(f >= obs - 1e-12 for f in flips) / 8
    out = paired_permutation_test(a, b)
    assert out["exact"] and out["n_pairs"] == 3 and out["diff"] == pytest.approx(d.mean())
    assert out["p"] == pytest.approx(expected) == pytest.approx(4 / 8)  # |sum| >= 6: +-(3-1+4), +-(3+1+4)
    assert out["p_min"] == pytest.approx(2 / 8)  # the floor of 3 pairs
    six = paired_permutation_test({s: 10.0 + s for s in range(6)}, {s: float(s) for s in range(6)})
    assert six["p"] == pytest.approx(2 / 64) == six["p_min"]
    # pairs only the seeds both hold, and says which it left out
    part = paired_permutation_test({0: 5.0, 1: 1.0, 2: 4.0, 7: 9.0}, {0: 2.0, 1: 2.0, 2: 0.0, 8: 1.0})
    assert part["p"] == out["p"] and part["unpaired_seeds"] == [7, 8]
    assert paired_permutation_test({0: 1.0}, {0: 2.0})["p"] is None  # one pair: no test


def test_holm_on_known_p_values():
    # sorted 0.01, 0.03, 0.04 over m = 3: 3*0.01, max(0.03, 2*0.03), max(0.06, 1*0.04) = 0.03, 0.06, 0.06
    assert holm([0.04, 0.01, None, 0.03]) == pytest.approx([0.06, 0.03, None, 0.06])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # 2 x 0.5, then monotone; capped at 1
    assert holm([0.5, 0.03, 0.01, 0.02]) == pytest.approx([0.5, 0.06, 0.04, 0.06])  # 4x, 3x, 2x, 1x
    assert holm([None]) == [None]


def test_non_finite_and_diverged_scores_are_never_averaged():
    runs = [{"method": "lamo", "task": "hopper", "ratio": 0.01, "seed": s, "score": v}
            for s, v in enumerate([50.0, float("nan"), 60.0, float("inf")])]
    runs.append({"method": "lamo", "task": "hopper", "ratio": 0.01, "seed": 4, "score": 70.0, "status": "diverged"})
    runs.append({"method": "bc", "task": "hopper", "ratio": 0.01, "seed": 0, "score": float("nan")})
    runs.append({"method": "bc", "task": "hopper", "ratio": 0.01, "seed": 1, "score": None})  # unfinished
    rows = {r["method"]: r for r in table_rows(runs)}
    assert rows["lamo"]["scores"] == [50.0, 60.0] and rows["lamo"]["mean"] == 55.0
    assert rows["lamo"]["excluded"] == [1, 3, 4]
    assert rows["bc"]["n_seeds"] == 0 and rows["bc"]["mean"] is None and rows["bc"]["excluded"] == [0]
    assert finite_score({"score": 1.0}) == 1.0 and finite_score({"score": True}) is None
    with pytest.raises(ValueError, match="NaN"):
        aggregate_intervals({"m": np.array([[1.0], [math.nan]])}, reps=100)
