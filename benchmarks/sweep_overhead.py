"""What running a cell through ``--engine ray`` costs beyond ``--engine local``, per trial.

The same grid runs through both engines, one cell at a time (``max_concurrent 1``, so the
difference is the engine's own work, not parallelism), at two grid sizes: the per-trial
overhead is the slope of ``wall_ray - wall_local`` over the number of trials, the per-sweep
overhead (Tune's experiment set-up and end) its intercept. Starting and stopping the local
Ray instance are timed apart (once per sweep; a cluster is already up). Two kinds of cell:

* ``trivial``: this file run as the cell's script (``--cell``: writes a finished results.json at
  once), so the wall is almost all engine: process start-up, Tune's trial bookkeeping;
* ``smoke``: ``examples/offline_lamo.py --preset smoke`` on a tiny generated dataset (a real cell, ~10 s).

    python benchmarks/sweep_overhead.py                      # -> benchmarks/results/sweep_overhead.json (~3 min)
    python benchmarks/sweep_overhead.py --trivial 2,4 --smoke ""
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _cell(argv: list[str]) -> None:
    """The trivial cell: parse the example flags the sweep passes and write a finished results.json."""
    p = argparse.ArgumentParser(allow_abbrev=False)
    for flag in ("--preset", "--env", "--ratio", "--seed", "--out", "--resume"):
        p.add_argument(flag)
    args, _ = p.parse_known_args(argv)
    from torchrl_lamo.utils import atomic_write_json

    out = Path(args.out or args.resume)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "results.json", {"finished": True, "score": 0.0, "config": {"seed": int(args.seed)}})


def _grid(kind: str, n: int, out: Path):
    from torchrl_lamo.sweep import Grid

    if kind == "trivial":
        methods = {"noop": {"script": str(Path(__file__).resolve()), "args": ["--cell"]}}
        args = []
    else:
        methods = ["lamo"]
        args = ["--generate-transitions", "2000"]
    return Grid.from_dict(dict(name=f"overhead-{kind}", root=str(ROOT), out=str(out), preset="smoke",
                               method_table=str(ROOT / "benchmarks" / "grids" / "methods.yaml"),
                               tasks=["hopper"], ratios=[1], seeds=list(range(n)), methods=methods, args=args,
                               session_args=["--threads", "1", "--no-progress"] if kind == "smoke" else [],
                               retries=0), source="benchmarks/sweep_overhead.py")


def _time(grid, engine: str, **kw) -> tuple[float, dict]:
    from torchrl_lamo.sweep import run_sweep

    t0 = time.perf_counter()
    s = run_sweep(grid, engine=engine, max_concurrent=1, **kw)
    wall = time.perf_counter() - t0
    assert all(c["status"] == "finished" for c in s["cells"]), [c["status"] for c in s["cells"]]
    return wall, s


def measure(kind: str, sizes: list[int], tmp: Path) -> dict:
    """Both engines at each grid size; the per-trial cost is the slope of wall over trials
    (least squares), the per-sweep cost (Tune's experiment set-up and end) the intercept."""
    import ray

    from torchrl_lamo.sweep.engines import connect_ray

    if kind == "smoke":  # the dataset once, outside the timed sweeps
        _time(_grid(kind, 1, tmp / f"{kind}-warm"), "local")
    rows = []
    t0 = time.perf_counter()
    connect_ray(num_cpus=2)
    ray_start = time.perf_counter() - t0
    try:
        for n in sizes:
            row = {"trials": n}
            for engine in ("local", "ray"):
                wall, s = _time(_grid(kind, n, tmp / f"{kind}-{engine}-{n}"), engine)
                row[f"{engine}_wall_s"] = wall
                row[f"{engine}_attempt_wall_s"] = sum(r["wall_s"] for c in s["cells"] for r in c["attempt_records"])
            row["ray_minus_local_per_trial_s"] = (row["ray_wall_s"] - row["local_wall_s"]) / n
            rows.append(row)
            print(f"[sweep_overhead] {kind} x{n}: local {row['local_wall_s']:.1f} s, ray {row['ray_wall_s']:.1f} s "
                  f"({row['ray_minus_local_per_trial_s']:.2f} s per trial, fixed costs included)", flush=True)
    finally:
        t0 = time.perf_counter()
        ray.shutdown()
        ray_stop = time.perf_counter() - t0
    out = {"kind": kind, "sizes": rows, "ray_start_s": ray_start, "ray_shutdown_s": ray_stop}
    if len(sizes) > 1:
        xs = [r["trials"] for r in rows]
        ys = [r["ray_wall_s"] - r["local_wall_s"] for r in rows]
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
        out.update(ray_overhead_per_trial_s=slope, ray_overhead_per_sweep_s=my - slope * mx)
        print(f"[sweep_overhead] {kind}: Ray costs {slope:.2f} s per trial + {my - slope * mx:.1f} s per sweep "
              f"(+ {ray_start:.1f} s to start a local instance, {ray_stop:.1f} s to stop it)", flush=True)
    return out


def main(argv=None) -> dict:
    if argv is None and "--cell" in sys.argv[1:]:
        return _cell(sys.argv[1:])
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trivial", default="2,16", help="grid sizes of trivial cells (empty: skip)")
    p.add_argument("--smoke", default="1,3", help="grid sizes of smoke cells (empty: skip)")
    p.add_argument("--out", default=str(RESULTS / "sweep_overhead.json"))
    args = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import _common as C  # torch: not for the trivial cell
    import ray
    import torch

    result = {"benchmark": "sweep_overhead", "command": C.command_line(),
              "machine": C.machine_info(torch.device("cpu")),
              "ray": ray.__version__, "rows": []}
    with tempfile.TemporaryDirectory(prefix="sweep-overhead-") as tmp:
        tmp = Path(tmp)
        os.environ["MINARI_DATASETS_PATH"] = str(tmp / "minari")
        os.environ["TORCHRL_LAMO_CACHE"] = str(tmp / "cache")
        for kind, sizes in (("trivial", args.trivial), ("smoke", args.smoke)):
            sizes = [int(x) for x in sizes.split(",") if x.strip()]
            if sizes:
                result["rows"].append(measure(kind, sizes, tmp))
    result["loadavg_end"] = list(os.getloadavg())
    C.write_json(Path(args.out), result)
    print(json.dumps(result["rows"], indent=1))
    return result


if __name__ == "__main__":
    main()
