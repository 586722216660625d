"""Held-out action loss curves of a grid (issue 28, item 2): per method and task, the
``heldout_action_loss`` of every evaluation round (MSE of the predicted action on trajectories
never trained on; docs/training.md) as a curve over steps, the final-step loss per method, and
LaMo minus each other method paired by seed.

Statistics are the project's (``torchrl_lamo.sweep.table``): the mean over seeds with rliable's
stratified bootstrap interval (percentile, seeded), the exact paired permutation test
(``scipy.stats.permutation_test``, all sign flips) and Holm's correction over the family of
final-step comparisons (every other method x every task). With n seeds the smallest two-sided
exact p is 2 / 2^n (0.25 at 3 seeds): no test separates anything at that n, whatever the losses.

Reads the grid's committed records (``records:`` of the grid file; a stale one, i.e. one the
grid would run again, is left out and listed), or the run folders' ``results.json`` with
``--run-folders``. Writes ``<out-prefix>.{json,md,png}``.

    python benchmarks/heldout_curves.py                  # heldout_ablation_short -> results/heldout_short.*
    python benchmarks/heldout_curves.py --grid benchmarks/grids/heldout_ablation.yaml --out-prefix benchmarks/results/heldout
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_lamo.sweep.table import aggregate_intervals, holm, paired_permutation_test  # noqa: E402
from torchrl_lamo.utils import atomic_write_bytes, atomic_write_json  # noqa: E402

REFERENCE = "lamo"
LABELS = {"lamo": "LaMo", "lamo-no-pretrain": "LaMo w/o pre-training", "lamo-full": "LaMo, full fine-tuning",
          "dt-paper": "DT (paper's)"}
BOOTSTRAP = dict(reps=5_000, level=0.95, seed=0)


def heldout_curve(results: dict[str, Any]) -> dict[int, float]:
    """``{step: heldout_action_loss}`` of one run's ``results.json`` (every target's row of a round
    carries the same value; a round whose loss is null or not finite is left out)."""
    out: dict[int, float] = {}
    for row in results.get("evals") or []:
        v = row.get("heldout_action_loss")
        if isinstance(v, (int, float)) and math.isfinite(v):
            out.setdefault(int(row["step"]), float(v))
    return out


def curves_from_records(records: list[dict[str, Any]]) -> dict[tuple[str, str], dict[int, dict[int, float]]]:
    """``{(method, task): {seed: {step: loss}}}`` of records shaped like the sweep's (``method``,
    ``task``, ``seed``, ``results``); a run that logged no held-out loss is left out."""
    out: dict[tuple[str, str], dict[int, dict[int, float]]] = {}
    for rec in records:
        curve = heldout_curve(rec["results"])
        if curve:
            out.setdefault((rec["method"], rec["task"]), {})[int(rec["seed"])] = curve
    return out


def _intervals(values: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Mean over seeds with rliable's bootstrap interval, for each key of ``values`` at once."""
    agg = aggregate_intervals({k: v for k, v in values.items() if v}, **BOOTSTRAP)
    return {k: {**agg[k]["mean"], "n": len(values[k])} for k in agg}


def _paired_curves(curves, task, reference, present, steps) -> dict[str, dict[int, dict[str, Any]]]:
    """Per other method and step: ``reference`` minus it on each seed both logged, and the mean of
    those differences with its interval. The seeds differ by more than the methods (each holds out
    its own trajectories), so these, not the two mean curves, show what pre-training changes."""
    if (reference, task) not in curves:
        return {}
    ref, out = curves[(reference, task)], {}
    for m in present:
        if m == reference:
            continue
        other, rows = curves[(m, task)], {}
        for s in steps:
            by_seed = {sd: ref[sd][s] - other[sd][s] for sd in sorted(set(ref) & set(other))
                       if s in ref[sd] and s in other[sd]}
            if by_seed:
                rows[s] = {**_intervals({"d": list(by_seed.values())})["d"], "by_seed": by_seed}
        out[m] = rows
    return out


def summarise(curves: dict[tuple[str, str], dict[int, dict[int, float]]], *, reference: str = REFERENCE,
              labels: dict[str, str] = LABELS) -> dict[str, Any]:
    """Curves (per step: mean and interval over the seeds that reached it), the final-step value
    (the last step every seed of the method logged) and the paired ``reference``-minus-X
    comparisons. Any ``{(method, task): {seed: {step: value}}}`` curves (benchmarks/online_curves.py
    passes scores over online env steps); methods are ordered as ``labels``."""
    tasks = sorted({t for _, t in curves})
    methods = [m for m in labels if any((m, t) in curves for t in tasks)]
    methods += sorted({m for m, _ in curves} - set(methods))
    out: dict[str, Any] = {"bootstrap": {"library": "rliable", "statistic": "mean over seeds", **BOOTSTRAP},
                           "tasks": {}}
    family = []
    for task in tasks:
        present = [m for m in methods if (m, task) in curves]
        steps = sorted({s for m in present for c in curves[(m, task)].values() for s in c})
        per_step = {}
        for s in steps:
            vals = {m: [c[s] for c in curves[(m, task)].values() if s in c] for m in present}
            per_step[s] = _intervals(vals)
        finals = {}
        for m in present:
            common = set.intersection(*(set(c) for c in curves[(m, task)].values()))
            step = max(common) if common else None
            finals[m] = {"step": step, "by_seed": {sd: c[step] for sd, c in sorted(curves[(m, task)].items())}
                         if step is not None else {}}
        fi = _intervals({m: list(f["by_seed"].values()) for m, f in finals.items()})
        for m in finals:
            finals[m].update(fi.get(m, {}))
        comps = []
        if reference in finals:
            for m in present:
                if m == reference or finals[m]["step"] != finals[reference]["step"]:
                    continue
                a, b = finals[reference]["by_seed"], finals[m]["by_seed"]
                test = paired_permutation_test(a, b)
                diffs = [a[s] - b[s] for s in test["seeds"]]
                ci = _intervals({"d": diffs})["d"] if diffs else {}
                comps.append({"other": m, "step": finals[m]["step"], **test,
                              "diff": sum(diffs) / len(diffs) if diffs else None,  # also for one pair (no test)
                              "diff_low": ci.get("low"), "diff_high": ci.get("high")})
                family.append(comps[-1])
        out["tasks"][task] = {"methods": present, "curves": {m: {s: per_step[s][m] for s in steps if m in per_step[s]}
                                                             for m in present},
                              "final": finals, "comparisons": comps,
                              "paired_curves": _paired_curves(curves, task, reference, present, steps)}
    for c, q in zip(family, holm([c["p"] for c in family])):
        c.update(p_holm=q, holm_family=sum(x["p"] is not None for x in family))
    return out


def _fmt(x: float | None, f: str = ".4f") -> str:
    return "-" if x is None else format(x, f)


def write_markdown(summary: dict[str, Any], path: Path, note: str) -> None:
    lines = ["# Held-out action loss (MSE on never-trained trajectories)", "", note, "",
             f"Mean over seeds [{100 * BOOTSTRAP['level']:g}% bootstrap interval] (rliable, "
             f"{BOOTSTRAP['reps']:,} resamples, seed {BOOTSTRAP['seed']}); lower is better.", ""]
    for task, t in summary["tasks"].items():
        lines += [f"## {task}", "", "| method | step | held-out MSE | seeds | per seed |", "|---|---|---|---|---|"]
        for m in t["methods"]:
            f = t["final"][m]
            per = ", ".join(f"{s}: {v:.4f}" for s, v in f["by_seed"].items())
            lines.append(f"| {LABELS.get(m, m)} | {f['step']} | {_fmt(f.get('value'))} "
                         f"[{_fmt(f.get('low'))}, {_fmt(f.get('high'))}] | {f.get('n', 0)} | {per} |")
        steps = sorted({st for c in t["curves"].values() for st in c})
        lines += ["", "Curve (mean over the seeds that reached each step; intervals in the JSON and the plot):", "",
                  "| method | " + " | ".join(f"step {st}" for st in steps) + " |", "|---" * (len(steps) + 1) + "|"]
        for m in t["methods"]:
            c = t["curves"][m]
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(_fmt(c[st]["value"]) if st in c else "-"
                                                              for st in steps) + " |")
        for m, rows in t.get("paired_curves", {}).items():
            if rows:
                lines += ["", f"LaMo minus {LABELS.get(m, m)}, paired by seed (mean [interval]; "
                          "below 0: LaMo's error is lower):", "",
                          "| step | " + " | ".join(str(st) for st in rows) + " |", "|---" * (len(rows) + 1) + "|",
                          "| difference | " + " | ".join(f"{_fmt(r['value'])} [{_fmt(r['low'])}, {_fmt(r['high'])}]"
                                                        for r in rows.values()) + " |",
                          "| seeds below 0 | " + " | ".join(f"{sum(v < 0 for v in r['by_seed'].values())} of "
                                                           f"{len(r['by_seed'])}" for r in rows.values()) + " |"]
        if t["comparisons"]:
            lines += ["", "| LaMo minus | mean difference [interval] | pairs | p (exact) | p Holm | smallest p possible |",
                      "|---|---|---|---|---|---|"]
            for c in t["comparisons"]:
                lines.append(f"| {LABELS.get(c['other'], c['other'])} | {_fmt(c['diff'])} [{_fmt(c['diff_low'])}, "
                             f"{_fmt(c['diff_high'])}] | {c['n_pairs']} | {_fmt(c['p'], '.3f')} | "
                             f"{_fmt(c.get('p_holm'), '.3f')} | {_fmt(c['p_min'], '.3f')} |")
        lines.append("")
    comps = [c for t in summary["tasks"].values() for c in t["comparisons"]]
    # Holm multiplies the smallest p by the number of comparisons, so this is the floor after correction.
    holm_floor = min([min(1.0, len(comps) * c["p_min"]) for c in comps], default=1.0)
    verdict = ("so no comparison here can reach p < 0.05 after Holm, whatever the losses; the intervals and "
               "per-seed values are the evidence" if holm_floor >= 0.05 else "so a comparison can pass 0.05 here")
    lines += ["Tests: two-sided exact paired permutation test of the mean difference over the seeds both methods "
              "hold (`scipy.stats.permutation_test`, every sign flip), Holm-corrected over every comparison of "
              f"both tables. The smallest p that n pairs allow is 2 / 2^n (0.25 at 3 seeds, 0.031 at 6); over "
              f"{len(comps)} comparisons the smallest Holm p is {holm_floor:.3f}, {verdict}.", ""]
    atomic_write_bytes(path, "\n".join(lines).encode())


def plot(summary: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    tasks = list(summary["tasks"])
    paired = any(summary["tasks"][t].get("paired_curves") for t in tasks)
    fig, axes = plt.subplots(1 + paired, len(tasks), figsize=(5.5 * len(tasks), 4 + 3.5 * paired), squeeze=False,
                             layout="constrained")
    for ax, task in zip(axes[0], tasks):
        for m, curve in summary["tasks"][task]["curves"].items():
            steps = sorted(curve)
            ax.plot(steps, [curve[s]["value"] for s in steps], marker="o", ms=3, label=LABELS.get(m, m))
            ax.fill_between(steps, [curve[s]["low"] for s in steps], [curve[s]["high"] for s in steps], alpha=0.2)
        ax.set(title=task, xlabel="training step", ylabel="held-out action MSE (log scale)", yscale="log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%.2f"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%.2f"))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    for ax, task in zip(axes[1] if paired else (), tasks):
        for k, (m, rows) in enumerate(summary["tasks"][task].get("paired_curves", {}).items()):
            steps, color = sorted(rows), f"C{summary['tasks'][task]['methods'].index(m)}"
            ax.plot(steps, [rows[s]["value"] for s in steps], marker="o", ms=3, color=color,
                    label=f"LaMo minus {LABELS.get(m, m)}")
            ax.fill_between(steps, [rows[s]["low"] for s in steps], [rows[s]["high"] for s in steps],
                            alpha=0.2, color=color)
            for j, sd in enumerate(sorted({sd for r in rows.values() for sd in r["by_seed"]})):
                pts = [(s, rows[s]["by_seed"][sd]) for s in steps if sd in rows[s]["by_seed"]]
                ax.plot(*zip(*pts), lw=0.7, alpha=0.5, color=color, label="one seed" if k == j == 0 else None)
        ax.axhline(0, color="k", lw=0.8)
        ax.set(title=f"{task}: paired by seed (below 0: LaMo lower)", xlabel="training step",
               ylabel="difference in held-out MSE")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def task_label(grid, cell) -> str:
    """The group a cell's curve joins: its task, and its ratio where the grid has several (the
    tables key seeds by task, so two ratios' runs of one seed must never share a group)."""
    return cell.task if len(grid.ratios) == 1 else f"{cell.task} (ratio {cell.ratio:g})"


def load_records(grid_path: Path, run_folders: bool) -> tuple[list[dict[str, Any]], list[str]]:
    """The finished cells of the grid (records matching the grid now, or run folders' results),
    and one line per cell left out."""
    from torchrl_lamo.sweep.grid import load_grid
    from torchrl_lamo.sweep.records import read_record
    from torchrl_lamo.sweep.cell import read_results

    grid = load_grid(grid_path)
    recs, missing = [], []
    for cell in grid.cells():
        res = read_results(grid.run_dir(cell)) if run_folders else (read_record(grid, cell) or {}).get("results")
        if res is not None and res.get("finished"):
            recs.append({"method": cell.method, "task": task_label(grid, cell), "seed": cell.seed, "ratio": cell.ratio,
                         "results": res})
        else:
            missing.append(cell.label())
    return recs, missing


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("--grid", type=Path, default=ROOT / "benchmarks" / "grids" / "heldout_ablation_short.yaml")
    p.add_argument("--run-folders", action="store_true", help="read the run folders' results.json, not the records")
    p.add_argument("--debug", action="store_true", help="show the traceback of a usage error")
    p.add_argument("--out-prefix", type=Path, default=ROOT / "benchmarks" / "results" / "heldout_short")
    args = p.parse_args(argv)
    recs, missing = load_records(args.grid, args.run_folders)
    if not recs:
        print(f"error: no finished cell of {args.grid} holds a held-out loss; run the sweep first.", file=sys.stderr)
        return 2
    publish(summarise(curves_from_records(recs)), args, recs, missing, write_markdown, plot)
    return 0


def publish(summary: dict[str, Any], args, recs: list, missing: list[str], markdown, plotter) -> None:
    """Where the summary came from (grid, cells read and missing), then ``<out-prefix>.{json,md,png}``
    written atomically by ``markdown`` and ``plotter`` (this script's, or benchmarks/online_curves.py's)."""
    ratios = sorted({r["ratio"] for r in recs})
    grid = args.grid.resolve()
    grid = grid.relative_to(ROOT) if grid.is_relative_to(ROOT) else grid  # a user's grid may live anywhere
    summary.update(grid=str(grid), cells_read=len(recs), cells_missing=missing,
                   source="run folders" if args.run_folders else "records", ratios=ratios)
    # A one-ratio grid's groups are named by task alone: the ratio is said here instead.
    at = f"ratio {ratios[0]:g}" if len(ratios) == 1 else "ratios " + ", ".join(f"{r:g}" for r in ratios)
    note = (f"Grid `{summary['grid']}` ({at}), {len(recs)} finished cells ({summary['source']})"
            + (f"; not finished or stale: {', '.join(missing)}" if missing else "") + ".")
    summary["note"] = note
    atomic_write_json(args.out_prefix.with_suffix(".json"), json.loads(json.dumps(summary, default=str)))
    markdown(summary, args.out_prefix.with_suffix(".md"), note)
    plotter(summary, args.out_prefix.with_suffix(".png"), f"{summary['grid']} ({at}): mean over seeds, 95% bootstrap interval")
    print(f"wrote {args.out_prefix}.{{json,md,png}} ({len(recs)} cells, {len(missing)} missing)")


if __name__ == "__main__":
    from torchrl_lamo.trainer.config import cli

    cli(lambda argv: sys.exit(main(argv)))  # a usage error (e.g. a bad --grid) is one line and exit 2
