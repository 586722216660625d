"""The score table of a sweep, read from the run folders' ``results.json`` alone (or, for a cell
whose run folder is gone, from its record: ``sweep/records.py``): the same numbers whichever
engine (or machine) ran the cells, and the same as a ``--collect`` later."""

from __future__ import annotations

import math
from collections.abc import Iterable
from contextlib import contextmanager
from typing import Any

from .cell import read_results
from .grid import Cell, Grid
from .records import read_record

__all__ = ["AGGREGATES", "aggregate_intervals", "collect", "finite_score", "format_markdown", "holm",
           "improvement_probability", "mean_std", "paired_permutation_test", "run_summary", "table_rows"]


def run_summary(res: dict) -> dict[str, Any]:
    """What a table needs of one finished run's ``results.json``."""
    tr = res.get("train") or {}
    cfg = res.get("config") or {}
    return {
        "score": res.get("score"),
        "score_detail": res.get("score_detail"),
        "train_wall_time_s": tr.get("wall_time_s"),
        "train_steps": tr.get("steps"),
        "script_wall_time_s": res.get("script_wall_time_s"),
        "params": res.get("params"),
        "backbone": cfg.get("backbone"),
        "run_seed": cfg.get("seed"),  # the seed the run itself recorded
        "n_evals": len(res.get("evals") or []),
        "versions": cfg.get("versions"),  # a table of cells run on several machines says where they differ
        "hardware": cfg.get("hardware"),
        "capped": score_capped(res),
    }


def score_capped(res: dict) -> dict[str, Any]:
    """How many of the episodes behind a run's score (its best target's evaluations in the score
    window) the evaluator's step cap cut: ``{"episodes", "of", "cap", "inferred"}``. Runs recorded
    before episodes carried ``truncated`` are judged by length (an episode of exactly the cap,
    below the task's own horizon): ``inferred`` True."""
    detail, evals = res.get("score_detail") or {}, res.get("evals") or []
    cfg = res.get("config") or {}
    best, start = detail.get("best_target"), detail.get("window_start_step")
    rows = [e for e in evals if best is not None and float(e.get("target_return", math.nan)) == float(best)]
    inside = [e for e in rows if start is None or e.get("step", 0) > start] or rows[-1:]
    cap = cfg.get("eval_max_steps")
    episodes = [ep for e in inside for ep in e.get("episodes") or ()]
    inferred = any("truncated" not in ep for ep in episodes)
    if inferred:
        from ..envs.tasks import get_task

        try:
            horizon = get_task(cfg.get("task") or cfg.get("env")).max_ep_len
        except (ValueError, TypeError):
            horizon = None
        below = cap is not None and horizon is not None and int(cap) < int(horizon)
        n = sum(1 for ep in episodes if ep.get("truncated", below and int(ep.get("length", 0)) >= int(cap)))
    else:
        n = sum(1 for ep in episodes if ep["truncated"])
    return {"episodes": int(n), "of": len(episodes), "cap": cap, "inferred": inferred}


def mean_std(scores: list[float]) -> tuple[float, float]:
    """Mean and population standard deviation (0 for one seed)."""
    n = len(scores)
    mean = sum(scores) / n
    return mean, (math.sqrt(sum((s - mean) ** 2 for s in scores) / n) if n > 1 else 0.0)


def finite_score(run: dict[str, Any]) -> float | None:
    """The run's score as a float, or ``None`` when it has none a table may use: missing, not a
    number, NaN or infinite, or a run that recorded ``"status": "diverged"``. Statistics never see
    such a run; :func:`table_rows` lists it under ``excluded``."""
    if str(run.get("status") or "").startswith("diverged"):
        return None
    v = run.get("score")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


# ------------------------------------------------------------------------------------------ statistics
# By the field's libraries: rliable (Agarwal et al., NeurIPS 2021) for the aggregates and their
# stratified bootstrap intervals and the probability of improvement, scipy for the exact paired
# permutation test, statsmodels for the Holm correction. Scores are D4RL-normalised percent.

AGGREGATES = ("iqm", "mean", "median", "optimality_gap")


@contextmanager
def _seeded_numpy(seed: int):
    """rliable's stratified bootstraps draw their indices from numpy's global generator (its
    ``random_state`` argument does not reach them, rliable 1.2): seed it for the call, then put
    the caller's state back."""
    import numpy as np

    saved = np.random.get_state()
    np.random.seed(int(seed))
    try:
        yield
    finally:
        np.random.set_state(saved)


def aggregate_intervals(scores: dict[str, Any], *, reps: int = 5_000, level: float = 0.95, seed: int = 0,
                        gamma: float = 100.0) -> dict[str, dict[str, dict[str, float]]]:
    """rliable's IQM, mean, median and optimality gap (threshold ``gamma``: 100 = the expert)
    of each method's ``[runs, tasks]`` score matrix, each with its stratified bootstrap interval
    (runs resampled within each task; ``reps`` resamples, percentile, seeded by ``seed``).

    Returns ``{method: {aggregate: {"value", "low", "high"}}}``."""
    import numpy as np
    from rliable import library as rly
    from rliable import metrics

    mats = {k: _matrix(v) for k, v in scores.items()}

    def fn(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x),
                         metrics.aggregate_optimality_gap(x, gamma)])

    with _seeded_numpy(seed):
        point, interval = rly.get_interval_estimates(mats, fn, reps=int(reps), confidence_interval_size=level)
    return {k: {a: {"value": float(point[k][i]), "low": float(interval[k][0, i]), "high": float(interval[k][1, i])}
                for i, a in enumerate(AGGREGATES)} for k in mats}


def improvement_probability(x: Any, y: Any, *, reps: int = 5_000, level: float = 0.95,
                            seed: int = 0) -> dict[str, float]:
    """rliable's probability of improvement P(X > Y) (Mann-Whitney, averaged over tasks) of the
    ``[runs_x, tasks]`` scores ``x`` over ``y``, with its stratified independent bootstrap
    interval (each side's runs resampled on their own, per task; seeded by ``seed``)."""
    import numpy as np
    from rliable import library as rly
    from rliable import metrics

    with _seeded_numpy(seed):
        point, interval = rly.get_interval_estimates({"p": [_matrix(x), _matrix(y)]},
                                                     metrics.probability_of_improvement, reps=int(reps),
                                                     confidence_interval_size=level)
    lo, hi = (float(v) for v in np.ravel(interval["p"]))
    return {"value": float(np.ravel(point["p"])[0]), "low": lo, "high": hi}


def paired_permutation_test(a: dict[int, float], b: dict[int, float], *, n_resamples: int = 100_000,
                            seed: int = 0) -> dict[str, Any]:
    """Two-sided paired permutation test of mean(``a`` - ``b``) = 0 over the seeds both hold
    (a seed fixes the kept trajectories and the evaluation episodes, so two methods' runs of one
    seed share their data): ``scipy.stats.permutation_test(..., permutation_type="samples")``,
    exact (all ``2^n`` sign flips) when ``2^n <= n_resamples``, else ``n_resamples`` draws seeded
    by ``seed``. ``p_min`` is the smallest ``p`` that ``n`` pairs allow at all (2 / 2^6 = 0.031 for
    6 seeds, whatever the scores). Seeds only one side holds are listed in ``unpaired_seeds``."""
    import numpy as np
    from scipy import stats

    common = sorted(set(a) & set(b))
    out: dict[str, Any] = {"n_pairs": len(common), "seeds": common,
                           "unpaired_seeds": sorted(set(a) ^ set(b))}
    if len(common) < 2:
        return {**out, "diff": None, "p": None, "p_min": None, "exact": None, "permutation_seed": None}
    x, y = np.array([a[s] for s in common], float), np.array([b[s] for s in common], float)
    exact = 2 ** len(common) <= n_resamples

    def run(u, v):
        return stats.permutation_test((u, v), lambda p, q, axis: np.mean(p - q, axis=axis), vectorized=True,
                                      permutation_type="samples", alternative="two-sided",
                                      n_resamples=np.inf if exact else n_resamples,
                                      rng=None if exact else np.random.default_rng(seed))

    res = run(x, y)
    floor = run(np.arange(1.0, len(common) + 1), np.zeros(len(common)))  # every difference of one sign
    return {**out, "diff": float(np.mean(x - y)), "p": float(res.pvalue), "p_min": float(floor.pvalue),
            "exact": exact, "permutation_seed": None if exact else seed}


def holm(pvalues: list[float | None]) -> list[float | None]:
    """Holm-adjusted p values of a family (``statsmodels.stats.multitest.multipletests``); a
    ``None`` (no test) stays ``None`` and is not counted in the family."""
    from statsmodels.stats.multitest import multipletests

    idx = [i for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = [None] * len(pvalues)
    if idx:
        adj = multipletests([pvalues[i] for i in idx], method="holm")[1]
        for i, q in zip(idx, adj):
            out[i] = float(q)
    return out


def _matrix(x: Any):
    import numpy as np

    m = np.asarray(x, dtype=float)
    m = m.reshape(-1, 1) if m.ndim == 1 else m
    if m.ndim != 2 or not m.size:
        raise ValueError(f"scores must be a non-empty [runs, tasks] matrix, got shape {m.shape}.")
    if not np.isfinite(m).all():  # a NaN would propagate into every resample: never average one
        raise ValueError("scores hold a NaN or an infinity; drop those runs first (finite_score).")
    return m


def collect(grid: Grid, cells: Iterable[Cell] | None = None) -> list[dict[str, Any]]:
    """One record per cell: its key fields, run folder and, when finished, its summary."""
    out = []
    for c in cells if cells is not None else grid.cells():
        rec: dict[str, Any] = {"method": c.method, "task": c.task, "ratio": c.ratio, "seed": c.seed,
                               "run_dir": str(grid.run_dir(c)), "finished": False}
        res = read_results(grid.run_dir(c))
        if res is not None and res.get("finished"):
            rec.update(run_summary(res), finished=True, source="run folder")
        elif (kept := read_record(grid, c)) is not None:
            rec.update(run_summary(kept["results"]), finished=True, source="record")
        out.append(rec)
    return out


def table_rows(runs: Iterable[dict[str, Any]], key: str = "method") -> list[dict[str, Any]]:
    """Mean +/- std of ``score`` per (method, task, ratio) over the finished runs' seeds,
    sorted by (method, task, ratio); ``key`` names the method field of ``runs``.

    Only finite scores count (:func:`finite_score`): the seeds of a diverged run, or of one whose
    score is NaN or infinite, are listed in the row's ``excluded`` and averaged nowhere. A group
    with no finite score still gets its row, with ``n_seeds`` 0 and ``mean``/``std`` ``None``.
    Runs with no score at all (unfinished) are left out."""
    groups: dict[tuple, list[tuple[int, float]]] = {}
    excluded: dict[tuple, list[int]] = {}
    for r in runs:
        if r.get("score") is None and not str(r.get("status") or "").startswith("diverged"):
            continue
        g = (r[key], r["task"], float(r["ratio"]))
        v = finite_score(r)
        if v is None:
            excluded.setdefault(g, []).append(int(r["seed"]))
            groups.setdefault(g, [])
        else:
            groups.setdefault(g, []).append((int(r["seed"]), v))
    rows = []
    for (method, task, ratio), pairs in sorted(groups.items()):
        pairs.sort()
        scores = [s for _, s in pairs]
        mean, std = mean_std(scores) if scores else (None, None)
        rows.append({key: method, "task": task, "ratio": ratio, "n_seeds": len(scores),
                     "seeds": [s for s, _ in pairs], "scores": scores, "mean": mean, "std": std,
                     "excluded": sorted(excluded.get((method, task, ratio), []))})
    return rows


def format_markdown(rows: list[dict[str, Any]], key: str = "method") -> str:
    lines = ["| method | task | ratio | score (mean +/- std) | seeds |", "|---|---|---|---|---|"]
    for r in rows:
        score = "no finite score" if r["mean"] is None else f"{r['mean']:.1f} +/- {r['std']:.1f}"
        left = f" (excluded, no finite score: {', '.join(map(str, r['excluded']))})" if r.get("excluded") else ""
        lines.append(f"| {r[key]} | {r['task']} | {r['ratio']:g} | {score} | "
                     f"{', '.join(map(str, r['seeds']))}{left} |")
    return "\n".join(lines) + "\n"
