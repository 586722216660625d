"""Evaluation round split over torchrun processes vs one process, same CPU cores, same episodes.

For each process count N in ``--procs`` (default 1 and 2), ``torchrun --nproc_per_node N`` runs
this file as a worker: every rank builds the same actor (the cpu preset's model by default:
the first 2 blocks of the offline SmolLM2-135M with LoRA, seed 0), an
:class:`~torchrl_lamo.evaluation.Evaluator` with ``rank``/``world_size`` (rank ``r`` steps
episodes ``r, r + N, ...``; the returns are gathered), runs one untimed warm-up round, then
``--rounds`` timed rounds. The cores are shared fairly: each of the N processes gets
``cores / N`` torch threads. The launches are interleaved (N=1, N=2, N=1, ...) ``--repeats``
times, and the speed-up is the median round time of N=1 over that of N. The returns of every
N must equal those of N=1 (same seeds, same model): the script checks it.

    python benchmarks/distributed_eval.py                    # ~3 min on 2 CPU cores
    python benchmarks/distributed_eval.py --procs 1,2,4 --device cuda   # one GPU per rank
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

RESULTS = Path(__file__).resolve().parent / "results" / "distributed_eval.json"


def worker(args) -> None:
    import torch

    from torchrl_lamo import LaMoActor, LaMoConfig
    from torchrl_lamo.utils import init_distributed
    from torchrl_lamo.envs.tasks import get_task
    from torchrl_lamo.evaluation import Evaluator

    device = torch.device(args.device)
    dist = init_distributed(device.type)
    if device.type == "cuda":
        device = torch.device("cuda", dist.local_rank)
    task = get_task(args.env)
    actor = LaMoActor(LaMoConfig(obs_dim=11 if args.env == "hopper" else 17, act_dim=3 if args.env == "hopper" else 6,
                                 backbone=args.backbone, pretrained=args.pretrained, n_layers=args.n_layers,
                                 max_ep_len=task.max_ep_len, seed=0)).to(device)
    targets = [float(t) for t in args.targets.split(",")]
    ev = Evaluator(task, targets=targets, episodes=args.episodes, context_len=args.context_len,
                   max_episode_steps=args.max_steps, seed=0, device=device, rank=dist.rank,
                   world_size=dist.world_size)
    ev.evaluate(actor, round_index=0)  # warm-up: env construction, first calls
    walls, returns, steps = [], None, 0
    for r in range(args.rounds):
        dist.barrier()
        t0 = time.perf_counter()
        rows = ev.evaluate(actor, round_index=1 + r)
        walls.append(dist.max_int(int((time.perf_counter() - t0) * 1e6)) / 1e6)
        returns = [[e["return"] for e in row["episodes"]] for row in rows]
        steps = sum(e["length"] for row in rows for e in row["episodes"])
    ev.close()
    if dist.is_main:
        Path(args.worker_out).write_text(json.dumps({"procs": dist.world_size, "threads": torch.get_num_threads(),
                                                     "round_walls_s": walls, "returns": returns,
                                                     "env_steps": steps}))
    dist.destroy()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    p.add_argument("--procs", default="1,2", help="comma-separated process counts")
    p.add_argument("--repeats", type=int, default=3, help="interleaved launches per process count")
    p.add_argument("--rounds", type=int, default=2, help="timed rounds per launch")
    p.add_argument("--env", default="hopper")
    p.add_argument("--backbone", default="smollm2-135m")
    p.add_argument("--pretrained", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--n-layers", type=int, default=2)
    p.add_argument("--context-len", type=int, default=10)
    p.add_argument("--episodes", type=int, default=10, help="episodes per target")
    p.add_argument("--targets", default="3600,1800")
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--device", default="cpu")
    p.add_argument("--cores", type=int, default=os.cpu_count(), help="CPU threads shared by the N processes")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker_out:
        return worker(args)

    import _common as C
    import torch

    procs = [int(x) for x in args.procs.split(",")]
    torchrun = shutil.which("torchrun")
    if torchrun is None:
        sys.exit("error: torchrun not found (it comes with torch); install torch in this environment.")
    runs: dict[int, list[dict]] = {n: [] for n in procs}
    load_before = os.getloadavg()  # other work on the machine skews both counts alike (interleaved)
    passthrough = ["--rounds", str(args.rounds), "--env", args.env, "--backbone", args.backbone,
                   "--pretrained" if args.pretrained else "--no-pretrained", "--n-layers", str(args.n_layers),
                   "--context-len", str(args.context_len), "--episodes", str(args.episodes), "--targets",
                   args.targets, "--max-steps", str(args.max_steps), "--device", args.device]
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for n in procs:
                out = Path(tmp) / f"n{n}-r{rep}.json"
                env = dict(os.environ, OMP_NUM_THREADS=str(max(1, args.cores // n)), OMP_WAIT_POLICY="PASSIVE")
                cmd = [torchrun, "--standalone", f"--nproc_per_node={n}", __file__, *passthrough,
                       "--worker-out", str(out)]
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
                if proc.returncode != 0:
                    sys.exit(f"error: the {n}-process run failed:\n{proc.stderr[-2000:]}")
                rec = json.loads(out.read_text())
                rec["launch_wall_s"] = time.perf_counter() - t0
                runs[n].append(rec)
                print(f"repeat {rep} procs {n}: rounds {['%.2f' % w for w in rec['round_walls_s']]} s", flush=True)
    base = runs[procs[0]][0]["returns"]
    same = {n: all(r["returns"] == base for r in rs) for n, rs in runs.items()}
    close = {n: all(abs(a - b) <= 1e-3 * max(1.0, abs(a)) for r in rs for ra, rb in zip(base, r["returns"])
                    for a, b in zip(ra, rb)) for n, rs in runs.items()}
    median = {n: statistics.median(w for r in rs for w in r["round_walls_s"]) for n, rs in runs.items()}
    result = {
        "what": "one evaluation round (all episodes x targets), split over N torchrun processes vs 1",
        "command": C.command_line(),
        "machine": C.machine_info(torch.device(args.device)),
        "settings": {k: v for k, v in vars(args).items() if k not in ("worker_out",)},
        "load_average_1_5_15min": {"before": load_before, "after": os.getloadavg()},
        "env_steps_per_round": runs[procs[0]][0]["env_steps"],
        "median_round_s": median,
        "speedup_vs_1": {n: median[procs[0]] / median[n] for n in procs},
        "returns_identical_to_1_process": same,
        "returns_within_1e-3": close,
        "runs": runs,
    }
    C.write_json(Path(args.out), result)
    for n in procs:
        print(f"procs {n}: median round {median[n]:.2f} s, speed-up x{median[procs[0]] / median[n]:.2f}, "
              f"returns identical: {same[n]}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
