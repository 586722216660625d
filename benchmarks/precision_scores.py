"""The cpu preset of ``examples/offline_lamo.py`` in fp32 and in bf16 autocast, same seeds:
is bf16 as good (scores within the seed spread) and how much faster (script wall time)?

    python benchmarks/precision_scores.py                 # seeds 0,1,2; runs under runs/precision/
    python benchmarks/precision_scores.py --seeds 0,1,2,3,4

Resumable: a finished run is read back, an unfinished one is resumed, so the script can be
stopped and started again. Writes ``benchmarks/results/precision_cpu.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

import _common as C  # noqa: E402

from torchrl_lamo.utils import atomic_write_bytes  # noqa: E402

ROOT = C.ROOT
PRECISIONS = ("fp32", "bf16")


def run_one(precision: str, seed: int, runs: Path) -> dict:
    out = runs / f"{precision}-s{seed}"
    res = out / "results.json"
    if res.exists() and json.loads(res.read_text()).get("finished"):
        return json.loads(res.read_text())
    script = str(ROOT / "examples" / "offline_lamo.py")
    if (out / "checkpoint_state.pt").exists():  # a stopped run continues with its own config
        cmd = [sys.executable, script, "--resume", str(out), "--no-progress"]
    else:
        cmd = [sys.executable, script, "--preset", "cpu", "--seed", str(seed), "--precision", precision,
               "--no-progress", "--out", str(out), "--overwrite"]
    print("[precision_scores]", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads(res.read_text())


def main() -> None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--runs-dir", default=str(ROOT / "runs" / "precision"))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "precision_cpu"))
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = Path(args.runs_dir)
    rows = {pr: [run_one(pr, s, runs) for s in seeds] for pr in PRECISIONS}
    summary = {}
    for pr, rs in rows.items():
        scores = [r["score"] for r in rs]
        walls = [r["train"]["wall_time_s"] for r in rs]
        summary[pr] = {"scores": scores, "mean": statistics.mean(scores),
                       "std": statistics.stdev(scores) if len(scores) > 1 else 0.0,
                       "train_wall_s": walls, "train_wall_mean_s": statistics.mean(walls),
                       "eval_s_mean": statistics.mean(r["train"]["eval_time_s"] for r in rs)}
    speed = summary["fp32"]["train_wall_mean_s"] / summary["bf16"]["train_wall_mean_s"]
    diff = summary["bf16"]["mean"] - summary["fp32"]["mean"]
    spread = max(summary["fp32"]["std"], summary["bf16"]["std"])
    result = {"benchmark": "precision_scores", "command": C.command_line(), "seeds": seeds,
              "machine": C.machine_info(C.torch.device("cpu")), "summary": summary,
              "bf16_training_speedup": speed, "bf16_minus_fp32": diff,
              "within_seed_spread": abs(diff) <= spread}
    C.write_json(Path(args.out + ".json"), result)
    lines = ["# cpu preset: fp32 vs bf16 autocast", "", f"- command: `{result['command']}`",
             f"- seeds {seeds}; {result['machine']['cpu_model']}, {result['machine']['cpu_cores']} cores, "
             f"bf16: {result['machine']['cpu_bf16']}", "",
             "| precision | score mean +/- std | per seed | training wall (mean) | evaluation (mean) |",
             "|---|---|---|---|---|"]
    for pr, s in summary.items():
        lines.append(f"| {pr} | {s['mean']:.1f} +/- {s['std']:.1f} | {', '.join(f'{x:.1f}' for x in s['scores'])} "
                     f"| {s['train_wall_mean_s']:.0f} s | {s['eval_s_mean']:.0f} s |")
    lines += ["", f"bf16 trains {speed:.2f}x faster; bf16 - fp32 = {diff:+.1f} points, "
              + ("within" if result["within_seed_spread"] else "outside") + f" the seed spread ({spread:.1f})."]
    atomic_write_bytes(args.out + ".md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
