"""Compare two finished run folders of the same command: is the behaviour kept, and what did the wall
time do?

A redesign or a speed-up must give the same losses, evaluation episodes and score as before, up to
float rounding where the arithmetic changed (fused AdamW, LoRA merged for evaluation), and a ratio of
wall times measured in one run (both runs side by side, one thread each):

    git worktree add --detach ../before <old commit>
    (cd ../before && PYTHONPATH=$PWD python examples/offline_lamo.py --preset cpu --threads 1 --out /tmp/before) &
    python examples/offline_lamo.py --preset cpu --threads 1 --out /tmp/after; wait
    python benchmarks/compare_runs.py /tmp/before /tmp/after --before-label <old commit> --out benchmarks/results/NAME

writes ``NAME.json`` and ``NAME.md``. Exit status 1 when the behaviour differs beyond ``--rtol``
(another number of logged steps, evaluations or episodes, an episode of another length, or a loss,
return or score further apart than the tolerance).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from _common import machine_info


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def _episodes(results: dict) -> list[dict]:
    return [ep for row in results.get("evals", []) for ep in row.get("episodes", [])]


def compare(before: dict, after: dict, rtol: float) -> dict:
    """The per-quantity differences of two ``results.json`` and whether all are within ``rtol``."""
    problems: list[str] = []
    lb, la = before.get("train_log", []), after.get("train_log", [])
    if [r["step"] for r in lb] != [r["step"] for r in la]:
        problems.append(f"logged steps differ ({len(lb)} vs {len(la)} rows)")
    loss_rel = max((_rel(x["loss_action"], y["loss_action"]) for x, y in zip(lb, la)), default=0.0)
    eb, ea = _episodes(before), _episodes(after)
    if len(before.get("evals", [])) != len(after.get("evals", [])) or len(eb) != len(ea):
        problems.append(f"evaluations differ ({len(eb)} vs {len(ea)} episodes)")
    lengths_equal = all(x["length"] == y["length"] for x, y in zip(eb, ea))
    if not lengths_equal:
        problems.append("an evaluation episode has another length")
    return_rel = max((_rel(x["return"], y["return"]) for x, y in zip(eb, ea)), default=0.0)
    score_rel = _rel(before["score"], after["score"])
    for name, value in (("action loss", loss_rel), ("episode return", return_rel), ("score", score_rel)):
        if value > rtol:
            problems.append(f"{name} differs by {value:.2e} (relative) > --rtol {rtol:g}")
    tb, ta = before.get("train", {}), after.get("train", {})
    walls = {
        "script": (before.get("script_wall_time_s"), after.get("script_wall_time_s")),
        "training": (tb.get("wall_time_s"), ta.get("wall_time_s")),
        "evaluation": (tb.get("eval_time_s"), ta.get("eval_time_s")),
    }
    return {
        "same_behaviour": not problems,
        "problems": problems,
        "logged_steps": len(la),
        "episodes": len(ea),
        "episode_lengths_equal": lengths_equal,
        "max_rel_diff": {"loss_action": loss_rel, "episode_return": return_rel, "score": score_rel},
        "score": {"before": before["score"], "after": after["score"]},
        "wall_time_s": {k: {"before": b, "after": a, "speedup": (b / a) if a and b else None}
                        for k, (b, a) in walls.items()},
        "optimizer_after": after.get("optimizer"),
        "lora_merged_after": sorted({row.get("lora_merged") for row in after.get("evals", [])}, key=str),
    }


def markdown(result: dict, before_label: str, after_label: str, command: str) -> str:
    d, m = result["max_rel_diff"], result["machine"]
    lines = [
        f"# Same command, before ({before_label}) and after ({after_label})",
        "",
        f"Measured on {m.get('cpu_model', '?')} ({m.get('cpu_cores', '?')} cores), both runs at once, one thread each.",
        f"Runs: `{command}`. Made by `benchmarks/compare_runs.py` (its docstring has the commands).",
        "",
        f"- behaviour kept: **{'yes' if result['same_behaviour'] else 'NO'}**"
        + ("" if result["same_behaviour"] else f" ({'; '.join(result['problems'])})"),
        f"- {result['logged_steps']} logged losses, largest relative difference {d['loss_action']:.1e}",
        f"- {result['episodes']} evaluation episodes, lengths {'all equal' if result['episode_lengths_equal'] else 'DIFFER'}, "
        f"returns within {d['episode_return']:.1e} (relative)",
        f"- score {result['score']['before']:.4f} before, {result['score']['after']:.4f} after "
        f"(relative difference {d['score']:.1e})",
        "",
        "| wall time | before (s) | after (s) | before / after |",
        "|---|---|---|---|",
    ]
    for name, w in result["wall_time_s"].items():
        ratio = f"{w['speedup']:.3f}x" if w["speedup"] else "-"
        lines.append(f"| {name} | {w['before'] or 0:.1f} | {w['after'] or 0:.1f} | {ratio} |")
    lines += ["", "Differences within float rounding come from arithmetic that changed on purpose "
              f"(after: optimizer {result['optimizer_after']}, LoRA merged for evaluation "
              f"{result['lora_merged_after']}). One pair of runs: the wall-time ratio is one sample on a "
              "noisy 2-core machine, not an interval.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("before", type=Path, help="run folder of the old code")
    p.add_argument("after", type=Path, help="run folder of the new code")
    p.add_argument("--before-label", default="before", help="what the old code is (a commit)")
    p.add_argument("--after-label", default="after", help="what the new code is (a commit)")
    p.add_argument("--command", default="python examples/offline_lamo.py --preset cpu --threads 1",
                   help="the command both runs ran (written in the table)")
    p.add_argument("--rtol", type=float, default=1e-5, help="largest relative difference that counts as the same")
    p.add_argument("--out", type=Path, help="write OUT.json and OUT.md (default: print the table)")
    args = p.parse_args(argv)
    if not (args.rtol >= 0 and args.rtol < float("inf")):  # NaN would make every comparison pass
        print(f"error: --rtol {args.rtol}: must be a finite number >= 0, e.g. 1e-5", file=sys.stderr)
        return 2
    runs = []
    for folder in (args.before, args.after):
        path = folder / "results.json"
        try:
            runs.append(json.loads(path.read_text()))
        except (OSError, ValueError) as err:
            print(f"error: {path}: {err}; pass a finished run folder", file=sys.stderr)
            return 2
        if not runs[-1].get("finished"):
            print(f"error: {path} is not a finished run; let it finish (or --resume it) first", file=sys.stderr)
            return 2
    result = compare(*runs, rtol=args.rtol)
    result.update(before=args.before_label, after=args.after_label, command=args.command, rtol=args.rtol,
                  machine=machine_info(torch.device("cpu")))
    md = markdown(result, args.before_label, args.after_label, args.command)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        for suffix, text in ((".json", json.dumps(result, indent=2) + "\n"), (".md", md)):
            tmp = args.out.with_name(args.out.name + suffix + ".tmp")
            tmp.write_text(text)
            tmp.replace(args.out.with_name(args.out.name + suffix))
    print(md)
    return 0 if result["same_behaviour"] else 1


if __name__ == "__main__":
    sys.exit(main())
