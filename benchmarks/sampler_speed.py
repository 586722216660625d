"""Benchmark: time to draw one 64 x 20 segment batch from a 1M-step dataset.

    python benchmarks/sampler_speed.py [--dataset hopper-medium] [--threads 1] [--repeats 500]

It times a 1,000,000-transition dataset in the loader's layout (1000
Hopper-shaped episodes of 1000 steps, obs 11, act 3) and, when it is available
locally, the real ``hopper-medium`` dataset (or ``--dataset NAME``). Writes
``benchmarks/results/sampler_speed.json`` (atomic write).
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_lamo.utils import atomic_write_json
from torchrl_lamo.datasets import LaMoReplayBuffer


def million_step_td(n_episodes=1000, ep_len=1000, obs_dim=11, act_dim=3, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    n = n_episodes * ep_len
    ep = torch.arange(n_episodes).repeat_interleave(ep_len)
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim, generator=g),
            "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
            "episode": ep,
            "step": torch.arange(n) % ep_len,
            "next": {"reward": torch.rand(n, 1, generator=g) * 3},
        },
        batch_size=[n],
    )


def bench(rb: LaMoReplayBuffer, repeats: int) -> dict:
    for _ in range(20):
        rb.sample()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rb.sample()
        times.append(time.perf_counter() - t0)
    times.sort()
    return {
        "median_ms": statistics.median(times) * 1e3,
        "mean_ms": statistics.fmean(times) * 1e3,
        "p95_ms": times[int(0.95 * len(times))] * 1e3,
        "min_ms": times[0] * 1e3,
        "batches_per_s": 1.0 / statistics.fmean(times),
    }


def main():
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default=None)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=500)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "sampler_speed.json"))
    args = ap.parse_args()
    buffers = [("1000 x 1000-step episodes (obs 11, act 3), loader layout",
                LaMoReplayBuffer(million_step_td(), ratio=1.0, seed=0, context_len=20, batch_size=64))]
    names = [args.dataset] if args.dataset else ["hopper-medium"]
    for name in names:
        try:
            rb = LaMoReplayBuffer(name, ratio=1.0, seed=0, context_len=20, batch_size=64, allow_download=False)
            buffers.append((rb.dataset_id, rb))
        except Exception as err:  # the real dataset is optional here
            print(f"skipping {name}: {err}")
    rows = []
    for source, rb in buffers:
        for t in args.threads:
            torch.set_num_threads(t)
            r = {"dataset": source, "num_transitions": rb.num_transitions,
                 "num_trajectories": rb.num_trajectories, "threads": t, **bench(rb, args.repeats)}
            rows.append(r)
            print(f"{source}: threads={t}: median {r['median_ms']:.3f} ms, p95 {r['p95_ms']:.3f} ms per 64x20 batch")
    result = {
        "benchmark": "LaMoReplayBuffer.sample(), B=64, K=20",
        "target_ms": 5.0,
        "results": rows,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor()},
        "versions": {"torch": torch.__version__, "python": platform.python_version()},
        "note": "the other core may be busy (SAC training ran alongside when these figures were taken)",
    }
    out = Path(args.out)
    atomic_write_json(out, result)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
