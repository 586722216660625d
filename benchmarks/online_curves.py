"""Online fine-tuning table of a grid (issue 27, item 4): per method and task, the score after the
offline phase (online env step 0), the final score (the run's ``score``: the paper's protocol, the
mean of the evaluations in the last window of the run, ``score_detail.window_start_step`` on), the
gain between them, the last evaluation alone, and the score curve over online env steps; each as the mean over seeds with rliable's
stratified bootstrap interval, and LaMo minus each other method paired by seed (exact permutation
test, Holm over the table's family). The question it answers: does the pre-trained LM fine-tune
faster online than the same model from random weights, and than TorchRL's online DT?

Statistics are ``benchmarks/heldout_curves.py``'s (``summarise``): with n seeds the smallest exact
two-sided p is 2 / 2^n (0.25 at 3 seeds), so at 3 seeds the intervals and per-seed values are the
evidence, never a test.

    python -m torchrl_lamo.sweep benchmarks/grids/online_cpu.yaml --max-concurrent 2
    python benchmarks/online_curves.py        # -> benchmarks/results/online_cpu.{json,md,png}
"""

from __future__ import annotations

import argparse
import io
import math
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from heldout_curves import BOOTSTRAP, _fmt, load_records, publish, summarise  # noqa: E402

from torchrl_lamo.sweep.table import holm  # noqa: E402
from torchrl_lamo.utils import atomic_write_bytes  # noqa: E402

REFERENCE = "online-lamo"
LABELS = {"online-lamo": "LaMo", "online-lamo-no-pretrain": "LaMo w/o pre-training",
          "online-torchrl-odt": "TorchRL online DT"}


def score_curve(results: dict[str, Any]) -> dict[int, float]:
    """``{online_env_steps: score}`` of one online run's ``results.json`` (step 0: the offline
    phase's final policy); a non-finite score is left out."""
    out: dict[int, float] = {}
    for row in (results.get("online") or {}).get("scores") or []:
        v = row.get("score")
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[int(row["online_env_steps"])] = float(v)
    return out


def tables(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Curves, offline / final / gain summaries and the collection speed of every method and task."""
    curves: dict[tuple[str, str], dict[int, dict[int, float]]] = {}
    scores: dict[tuple[str, str], dict[int, dict[int, float]]] = {}
    speed: dict[tuple[str, str], list[float]] = {}
    for rec in records:
        curve = score_curve(rec["results"])
        if curve:
            curves.setdefault((rec["method"], rec["task"]), {})[int(rec["seed"])] = curve
            score = rec["results"].get("score")
            if isinstance(score, (int, float)) and math.isfinite(score) and 0 in curve:
                scores.setdefault((rec["method"], rec["task"]), {})[int(rec["seed"])] = {0: float(score),
                                                                                         1: float(score) - curve[0]}
        sps = (rec["results"].get("online") or {}).get("env_steps_per_s")
        if isinstance(sps, (int, float)):
            speed.setdefault((rec["method"], rec["task"]), []).append(float(sps))

    def at(pick) -> dict[tuple[str, str], dict[int, dict[int, float]]]:
        return {k: {sd: {0: v} for sd, c in by_seed.items() if (v := pick(c)) is not None}
                for k, by_seed in curves.items()}

    def of_score(i: int) -> dict[tuple[str, str], dict[int, dict[int, float]]]:
        return {k: {sd: {0: v[i]} for sd, v in by_seed.items()} for k, by_seed in scores.items()}

    offline = at(lambda c: c.get(0))
    last = at(lambda c: c[max(c)] if max(c) > 0 else None)
    out = {"curves": summarise(curves, reference=REFERENCE, labels=LABELS),
           "last": summarise(last, reference=REFERENCE, labels=LABELS)}
    family = []
    for name, part in (("offline", offline), ("final", of_score(0)), ("gain", of_score(1))):
        out[name] = summarise(part, reference=REFERENCE, labels=LABELS)
        family += [c for t in out[name]["tasks"].values() for c in t["comparisons"]] if name != "offline" else []
    # One family: the final-score and gain comparisons of every task (the offline row is context).
    for c, q in zip(family, holm([c["p"] for c in family])):
        c.update(p_holm=q, holm_family=sum(x["p"] is not None for x in family))
    out["env_steps_per_s"] = {f"{m}/{t}": sum(v) / len(v) for (m, t), v in speed.items()}
    out["final_online_env_steps"] = {f"{m}/{t}": sorted({max(c) for c in by_seed.values()})
                                     for (m, t), by_seed in curves.items()}
    out["eval_episodes"] = sorted({int(e) for r in records
                                   if isinstance(e := (r["results"].get("config") or {}).get("eval_episodes"), int)})
    return out


def _cell(f: dict[str, Any]) -> str:
    return f"{_fmt(f.get('value'), '.1f')} [{_fmt(f.get('low'), '.1f')}, {_fmt(f.get('high'), '.1f')}]"


def write_markdown(summary: dict[str, Any], path: Path, note: str) -> None:
    lines = ["# Online fine-tuning: score after the offline phase and after N online env steps", "", note, "",
             f"D4RL-normalised score, mean over seeds [{100 * BOOTSTRAP['level']:g}% bootstrap interval] (rliable, "
             f"{BOOTSTRAP['reps']:,} resamples, seed {BOOTSTRAP['seed']}). Final: the run's `score`, the mean of "
             "its evaluations in the last window (the paper's protocol, as every offline table); gain = final minus "
             "offline, per seed; last evaluation: the one at the last online step alone "
             f"({' or '.join(map(str, summary.get('eval_episodes') or ['?']))} episodes, noisier).", ""]
    for task, t in summary["curves"]["tasks"].items():
        lines += [f"## {task}", "", "| method | offline (online step 0) | final (last-window mean) | gain | "
                  "last evaluation | online env steps | collection env steps/s | final per seed |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in t["methods"]:
            off, fin, gain, last = (summary[k]["tasks"].get(task, {}).get("final", {}).get(m, {})
                                    for k in ("offline", "final", "gain", "last"))
            per = ", ".join(f"{s}: {v:.1f}" for s, v in fin.get("by_seed", {}).items())
            steps = ", ".join(str(s) for s in summary["final_online_env_steps"].get(f"{m}/{task}", []))
            sps = summary["env_steps_per_s"].get(f"{m}/{task}")
            lines.append(f"| {LABELS.get(m, m)} | {_cell(off)} | {_cell(fin)} | {_cell(gain)} | {_cell(last)} | "
                         f"{steps} | {_fmt(sps, '.1f')} | {per} |")
        steps = sorted({st for c in t["curves"].values() for st in c})
        lines += ["", "Curve (mean over the seeds that reached each online env step):", "",
                  "| method | " + " | ".join(str(st) for st in steps) + " |", "|---" * (len(steps) + 1) + "|"]
        for m in t["methods"]:
            c = t["curves"][m]
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(_fmt(c[st]["value"], ".1f") if st in c else "-"
                                                              for st in steps) + " |")
        for name in ("final", "gain"):
            comps = summary[name]["tasks"].get(task, {}).get("comparisons", [])
            if comps:
                lines += ["", f"| LaMo minus ({name}) | mean difference [interval] | pairs | p (exact) | p Holm | "
                          "smallest p possible |", "|---|---|---|---|---|---|"]
                for c in comps:
                    lines.append(f"| {LABELS.get(c['other'], c['other'])} | {_fmt(c['diff'], '.1f')} "
                                 f"[{_fmt(c['diff_low'], '.1f')}, {_fmt(c['diff_high'], '.1f')}] | {c['n_pairs']} | "
                                 f"{_fmt(c['p'], '.3f')} | {_fmt(c.get('p_holm'), '.3f')} | {_fmt(c['p_min'], '.3f')} |")
        lines.append("")
    lines += ["Tests: two-sided exact paired permutation test over the seeds both methods hold "
              "(`scipy.stats.permutation_test`), Holm-corrected over the final and gain comparisons of every task. "
              "The smallest p that n pairs allow is 2 / 2^n (0.25 at 3 seeds).", ""]
    atomic_write_bytes(path, "\n".join(lines).encode())


def plot(summary: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(summary["curves"]["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for m, curve in summary["curves"]["tasks"][task]["curves"].items():
            steps = sorted(curve)
            ax.plot(steps, [curve[s]["value"] for s in steps], marker="o", ms=3, label=LABELS.get(m, m))
            ax.fill_between(steps, [curve[s]["low"] for s in steps], [curve[s]["high"] for s in steps], alpha=0.2)
        ax.set(title=task, xlabel="online env steps (0: after the offline phase)", ylabel="normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("--grid", type=Path, default=ROOT / "benchmarks" / "grids" / "online_cpu.yaml")
    p.add_argument("--run-folders", action="store_true", help="read the run folders' results.json, not the records")
    p.add_argument("--debug", action="store_true", help="show the traceback of a usage error")
    p.add_argument("--out-prefix", type=Path, default=ROOT / "benchmarks" / "results" / "online_cpu")
    args = p.parse_args(argv)
    recs, missing = load_records(args.grid, args.run_folders)
    if not recs:
        print(f"error: no finished cell of {args.grid}; run the sweep first (its docstring).", file=sys.stderr)
        return 2
    publish(tables(recs), args, recs, missing, write_markdown, plot)
    return 0


if __name__ == "__main__":
    from torchrl_lamo.trainer.config import cli

    cli(lambda argv: sys.exit(main(argv)))  # a usage error (e.g. a bad --grid) is one line and exit 2
