"""The score table of a sweep, read from the run folders' ``results.json`` alone (or, for a cell
whose run folder is gone, from its record: ``sweep/records.py``): the same numbers whichever
engine (or machine) ran the cells, and the same as a ``--collect`` later."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from .cell import read_results
from .grid import Cell, Grid
from .records import read_record

__all__ = ["bootstrap_difference", "collect", "permutation_test", "format_markdown", "mean_std", "run_summary", "table_rows"]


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
    }


def mean_std(scores: list[float]) -> tuple[float, float]:
    """Mean and population standard deviation (0 for one seed)."""
    n = len(scores)
    mean = sum(scores) / n
    return mean, (math.sqrt(sum((s - mean) ** 2 for s in scores) / n) if n > 1 else 0.0)


def bootstrap_difference(a: dict[int, float], b: dict[int, float], *, n_boot: int = 10_000, level: float = 0.95,
                         seed: int = 0) -> dict[str, Any]:
    """Mean of ``a`` minus mean of ``b`` (scores by run seed) with a percentile bootstrap interval.

    Paired when both hold the same seeds (a seed fixes the kept trajectories and the evaluation
    episodes, so two methods' runs of one seed share their data): seeds are resampled together and
    the differences averaged. Otherwise each side is resampled on its own. ``seed`` seeds the
    resampling, so the interval is reproducible."""
    import numpy as np

    if not a or not b:
        raise ValueError("bootstrap_difference needs at least one score on each side.")
    rng = np.random.default_rng(seed)
    paired = set(a) == set(b)
    if paired:
        seeds = sorted(a)
        d = np.array([a[s] - b[s] for s in seeds])
        boot = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(1)
        diff = float(d.mean())
    else:
        xa, xb = np.array(list(a.values())), np.array(list(b.values()))
        boot = (xa[rng.integers(0, len(xa), size=(n_boot, len(xa)))].mean(1)
                - xb[rng.integers(0, len(xb), size=(n_boot, len(xb)))].mean(1))
        diff = float(xa.mean() - xb.mean())
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return {"diff": diff, "low": float(lo), "high": float(hi), "level": level, "paired": paired,
            "n_a": len(a), "n_b": len(b), "n_boot": n_boot, "bootstrap_seed": seed}


def permutation_test(a: dict[int, float], b: dict[int, float], *, n_resamples: int = 100_000,
                     seed: int = 0) -> dict[str, Any]:
    """Two-sided permutation test of mean(``a``) = mean(``b``), beside the bootstrap interval.

    The percentile bootstrap under-covers with 3-5 seeds (3 paired seeds have 10 distinct resample
    means), so a table should also say how surprising the gap is if the labels did not matter.
    Paired (same seeds, as :func:`bootstrap_difference`): the signs of the per-seed differences
    are flipped, all ``2^n`` ways when that is at most ``n_resamples``. Unpaired: the pooled scores
    are split every ``C(n_a + n_b, n_a)`` way when that fits, else ``n_resamples`` seeded draws.
    Returns ``p`` (the share of relabellings whose |mean difference| is at least the observed one)
    and ``p_min``, the smallest ``p`` these seed counts allow at all (2 / 2^5 = 0.0625 for 5 paired
    seeds: no 5-seed paired test reaches 0.05, whatever the scores)."""
    import itertools

    import numpy as np

    if not a or not b:
        raise ValueError("permutation_test needs at least one score on each side.")
    paired = set(a) == set(b)
    if paired:
        d = np.array([a[s] - b[s] for s in sorted(a)])
        n = len(d)
        if 2 ** n <= n_resamples:
            signs = np.array(list(itertools.product((1.0, -1.0), repeat=n)))
            exact = True
        else:
            signs = np.random.default_rng(seed).choice((1.0, -1.0), size=(n_resamples, n))
            exact = False
        stats = np.abs((signs * d).mean(1))
        observed = abs(float(d.mean()))
    else:
        xa, xb = np.array(list(a.values()), dtype=float), np.array(list(b.values()), dtype=float)
        pooled, na = np.concatenate([xa, xb]), len(xa)
        total = pooled.sum()
        if math.comb(len(pooled), na) <= n_resamples:
            picks = np.array([list(c) for c in itertools.combinations(range(len(pooled)), na)])
            exact = True
        else:
            rng = np.random.default_rng(seed)
            picks = np.argsort(rng.random((n_resamples, len(pooled))), axis=1)[:, :na]
            exact = False
        sa = pooled[picks].sum(1)
        stats = np.abs(sa / na - (total - sa) / len(xb))
        observed = abs(float(xa.mean() - xb.mean()))
    tol = 1e-9 * max(1.0, observed)  # float noise must not drop the observed labelling itself
    p = float((stats >= observed - tol).mean())
    p_min = float((stats >= stats.max() - tol).mean())
    return {"p": p, "p_min": p_min, "paired": paired, "exact": exact, "n_relabellings": int(len(stats)),
            "permutation_seed": None if exact else seed}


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
    sorted by (method, task, ratio); ``key`` names the method field of ``runs``."""
    groups: dict[tuple, list[tuple[int, float]]] = {}
    for r in runs:
        if r.get("score") is None:
            continue
        groups.setdefault((r[key], r["task"], float(r["ratio"])), []).append((int(r["seed"]), float(r["score"])))
    rows = []
    for (method, task, ratio), pairs in sorted(groups.items()):
        pairs.sort()
        scores = [s for _, s in pairs]
        mean, std = mean_std(scores)
        rows.append({key: method, "task": task, "ratio": ratio, "n_seeds": len(scores),
                     "seeds": [s for s, _ in pairs], "scores": scores, "mean": mean, "std": std})
    return rows


def format_markdown(rows: list[dict[str, Any]], key: str = "method") -> str:
    lines = ["| method | task | ratio | score (mean +/- std) | seeds |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[key]} | {r['task']} | {r['ratio']:g} | {r['mean']:.1f} +/- {r['std']:.1f} | "
                     f"{', '.join(map(str, r['seeds']))} |")
    return "\n".join(lines) + "\n"
