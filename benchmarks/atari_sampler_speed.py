"""Benchmark: time to draw one 64 x 30 segment batch with 4-frame stacks from a frame dataset.

    python benchmarks/atari_sampler_speed.py [--transitions 300000] [--dataset breakout-medium] [--threads 1 2]

The batch is what the Atari trainer consumes: ``observation`` uint8 [64, 30, 4, 84, 84]
(54 MB, stacked at sampling time from single frames), ``action``, ``return_to_go``,
``timestep``, ``mask``. It times a synthetic dataset of ``--transitions`` random grey frames in
1,500-step episodes, memory-mapped from a file on disk (page-cached after the first pass, as in
training), and, when it is available locally, a generated dataset (``--dataset``, default the
50K ``torchrl_lamo/breakout/medium-50k-seed0-v0`` of the cpu preset). Writes
``benchmarks/results/atari_sampler_speed.json`` (atomic write).
"""
from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_lamo.utils import atomic_write_json
from torchrl_lamo.datasets.frame_buffer import FrameDataset, FrameReplayBuffer


def synthetic(folder: Path, transitions: int, ep_len: int = 1500, seed: int = 0) -> FrameDataset:
    n_eps = -(-transitions // ep_len)
    lengths = np.full(n_eps, ep_len)
    lengths[-1] = transitions - ep_len * (n_eps - 1)
    n_frames = int(lengths.sum() + n_eps)
    frames = np.lib.format.open_memmap(folder / "frames.npy", mode="w+", dtype=np.uint8, shape=(n_frames, 84, 84))
    rng = np.random.default_rng(seed)
    for i in range(0, n_frames, 50_000):  # real bytes on disk (a sparse file would read as free zeros)
        frames[i:i + 50_000] = rng.integers(0, 256, size=frames[i:i + 50_000].shape, dtype=np.uint8)
    frames.flush()
    first = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
    fi = np.concatenate([f + np.arange(n) for f, n in zip(first, lengths)])
    ff = np.repeat(first, lengths)
    ep = np.repeat(np.arange(n_eps), lengths)
    step = np.concatenate([np.arange(n) for n in lengths])
    n = int(lengths.sum())
    td = TensorDict({"frame_index": torch.from_numpy(fi), "first_frame": torch.from_numpy(ff),
                     "action": torch.from_numpy(rng.integers(0, 4, n)), "episode": torch.from_numpy(ep),
                     "step": torch.from_numpy(step), "next": {"reward": torch.rand(n, 1)}}, batch_size=[n])
    mm = torch.from_numpy(np.load(folder / "frames.npy", mmap_mode="r+"))
    return FrameDataset(mm, td, 4, f"synthetic-{n}")


def bench(rb: FrameReplayBuffer, repeats: int) -> dict:
    for _ in range(10):
        rb.sample()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rb.sample()
        times.append(time.perf_counter() - t0)
    times.sort()
    return {"median_ms": statistics.median(times) * 1e3, "mean_ms": statistics.fmean(times) * 1e3,
            "p95_ms": times[int(0.95 * len(times))] * 1e3, "min_ms": times[0] * 1e3}


def main():
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--transitions", type=int, default=300_000)
    ap.add_argument("--dataset", default="torchrl_lamo/breakout/medium-50k-seed0-v0")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "atari_sampler_speed.json"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="atari-sampler-") as tmp:
        t0 = time.perf_counter()
        fd = synthetic(Path(tmp), args.transitions)
        print(f"synthetic {args.transitions} transitions written in {time.perf_counter() - t0:.1f} s")
        buffers = [(fd.dataset_id, FrameReplayBuffer(fd, context_len=30, batch_size=64, seed=0))]
        try:
            buffers.append((args.dataset, FrameReplayBuffer(args.dataset, context_len=30, batch_size=64, seed=0,
                                                            allow_download=False)))
        except Exception as err:  # the generated dataset is optional
            print(f"skipping {args.dataset}: {err}")
        for name, rb in buffers:
            for t in args.threads:
                torch.set_num_threads(t)
                r = {"dataset": name, "num_transitions": rb.num_transitions, "batch": "64 x 30 x 4 x 84 x 84 uint8",
                     "threads": t, **bench(rb, args.repeats)}
                rows.append(r)
                print(f"{name:45s} threads={t}: median {r['median_ms']:.1f} ms, p95 {r['p95_ms']:.1f} ms")
        del buffers, fd
    atomic_write_json(args.out, {"rows": rows, "machine": platform.processor() or platform.machine(),
                                 "date": time.strftime("%Y-%m-%d"), "note": "shared 2-core CPU, other jobs running"})


if __name__ == "__main__":
    main()
