"""The official LaMo code's training step beside this library's, timed in one run.

Two worker processes, each alive for the whole run, step in turn (never at the same time),
interleaved official, ours, official, ours, ... so both see the same background load:

* the **official** worker (``benchmarks/_official_worker.py``) runs under ``--official-python``
  (a throwaway venv with the official code's own pins, outside this repository) and imports
  the official modules from ``--official-dir`` (a checkout of the official LaMo repository,
  never copied into this one). It times three steps of the model ``experiment-d4rl/run.sh``
  trains (GPT-2-small shape with LoRA, MLP embeddings, random weights):

  - ``no_lm``: its step without the language forward;
  - ``runsh``: ``SequenceTrainer.train_step`` as ``run.sh`` runs it (lambda 0: it still
    computes the language forward on a [2, 1024] token batch and drops it);
  - ``lm``: the same with the language term trained (``co_training``, lambda 0.1);

* **our** worker (this file, ``--_ours-worker``) times ``train_speed.py``'s rows
  ``lamo-gpt2`` (lambda 0: no language forward at all) and ``lamo-gpt2-lm`` (lambda 0.1, the
  same [2, 1024] token batch) through its ``_Row``, in fp32 and bf16 autocast (bf16 where the
  CPU has native bf16; ``--ours-precisions`` can add ``bf16-stored``).

Same Hopper shapes (obs 11, act 3), batch 64 x K 20, the same synthetic batch values and
token ids, AdamW (lr 1e-4, wd 1e-5, eps 1e-6), grad-norm clip 0.25, ``--threads`` torch
threads and ``OMP_WAIT_POLICY=PASSIVE`` in both workers. ``--warmup`` untimed rounds (the
first counts forward model FLOP by hooks), then ``--steps`` timed rounds; medians of wall
time and of each worker's CPU time (``time.process_time``) per step, ratios official / ours,
and the load average (per step and at start / end) go to
``benchmarks/results/official_speed_cpu.{json,md}``.

    python benchmarks/official_speed.py --official-dir /work/official-lamo \\
        --official-python /work/official-venv/bin/python          # ~15 min on a loaded 2-core CPU

``benchmarks/README.md`` ("Official code comparison") has the commands that build the venv.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

OFFICIAL_VARIANTS = ("no_lm", "runsh", "lm")
OFFICIAL_LABELS = {
    "no_lm": "official step without the language forward",
    "runsh": "official step as run.sh runs it (language forward computed, weight 0)",
    "lm": "official step with the language term (co_training, lambda 0.1)",
}
OURS_ROWS = {"lm0": "lamo-gpt2", "lm": "lamo-gpt2-lm"}
#: ratio name -> (official variant, our row key, target speed-up)
COMPARISONS = {
    "lambda0_vs_official_no_lm": ("no_lm", "lm0", 4.0),
    "lambda0_vs_official_runsh": ("runsh", "lm0", 4.0),
    "lm_vs_official_lm": ("lm", "lm", 3.0),
}


def _worker_env(threads: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(OMP_NUM_THREADS=str(threads), OMP_WAIT_POLICY="PASSIVE", MKL_NUM_THREADS=str(threads),
               HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    return env


# --------------------------------------------------------------------------- argument checks
def check_paths(args) -> dict:
    """One-line ``SystemExit`` when ``--official-dir`` or ``--official-python`` is wrong."""
    from _official_worker import _d4rl_dir  # stdlib-only at import

    d4rl = _d4rl_dir(args.official_dir)
    py = Path(args.official_python).expanduser()
    if not py.is_file() or not os.access(py, os.X_OK):
        raise SystemExit(f"--official-python {args.official_python}: not an executable file "
                         "(give the official venv's python, e.g. /work/official-venv/bin/python)")
    probe = "import torch, transformers, loralib; print(torch.__version__, transformers.__version__)"
    try:
        proc = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, timeout=300,
                              env=_worker_env(args.threads), cwd=tempfile.gettempdir())
    except (OSError, subprocess.TimeoutExpired) as err:
        raise SystemExit(f"--official-python {args.official_python}: cannot run it ({type(err).__name__}: {err})") \
            from None
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"--official-python {args.official_python}: cannot import torch, transformers and loralib "
                         f"({last}); build the venv as benchmarks/README.md says")
    commit = None
    try:
        commit = subprocess.run(["git", "-C", str(d4rl), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=30).stdout.strip() or None
    except (OSError, subprocess.TimeoutExpired):
        pass
    return {"d4rl_dir": str(d4rl), "python": str(py), "probe": proc.stdout.strip(), "commit": commit}


# --------------------------------------------------------------------------- workers (driver side)
class Worker:
    """A worker process answering one JSON command per line with one ``@@R@@`` JSON line."""

    def __init__(self, name: str, cmd: list[str], env: dict, log_dir: Path):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                     text=True, env=env, cwd=tempfile.gettempdir(), bufsize=1)
        self.ready = self._read()

    def _read(self) -> dict:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                self.proc.wait(timeout=30)
                raise RuntimeError(f"{self.name} worker exited {self.proc.returncode}: {self.log_tail()}")
            if line.startswith("@@R@@"):
                out = json.loads(line[5:])
                if "error" in out:
                    raise RuntimeError(f"{self.name} worker: {out['error']}")
                return out

    def call(self, **cmd) -> dict:
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def log_tail(self, n: int = 1500) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")[-n:].strip()

    def close(self):
        try:
            if self.proc.poll() is None:
                self.call(cmd="quit")
            self.proc.wait(timeout=60)
        except Exception:  # noqa: BLE001
            if self.proc.poll() is None:
                self.proc.kill()
        self._log.close()


def _official_cmd(args, paths: dict) -> list[str]:
    cmd = [paths["python"], str(HERE / "_official_worker.py"), "--official-dir", paths["d4rl_dir"],
           "--threads", str(args.threads), "--batch", str(args.batch), "--context", str(args.context),
           "--lm-batch", str(args.lm_batch), "--lm-len", str(args.lm_len)]
    return cmd + (["--tiny"] if args.tiny else [])


def _ours_cmd(args, precisions: list[str]) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_ours-worker", "--official-dir", "-",
           "--official-python", "-", "--threads", str(args.threads), "--batch", str(args.batch),
           "--context", str(args.context), "--lm-batch", str(args.lm_batch), "--lm-len", str(args.lm_len),
           "--ours-precisions", ",".join(precisions)]
    return cmd + (["--tiny"] if args.tiny else [])


# --------------------------------------------------------------------------- our worker
class OursStep:
    """``train_speed._Row`` for ``lamo-gpt2`` / ``lamo-gpt2-lm``, stepped at a given precision."""

    def __init__(self, args, precisions: list[str]):
        import torch

        import _common as C
        import train_speed as ts

        self.C, self.torch = C, torch
        row_args = argparse.Namespace(tiny=args.tiny, batch=args.batch, context=args.context,
                                      lm_batch=args.lm_batch, lm_len=args.lm_len, adamw="default")
        dev = torch.device("cpu")
        self.rows = {}
        for key, name in OURS_ROWS.items():
            if any(p != C.BF16_STORED for p in precisions):
                self.rows[(key, "plain")] = ts._Row(name, row_args, dev)
            if C.BF16_STORED in precisions:
                self.rows[(key, "stored")] = ts._Row(name, row_args, dev, cast_frozen=True)

    def _row(self, key: str, precision: str):
        return self.rows[(key, "stored" if precision == self.C.BF16_STORED else "plain")]

    def info(self) -> dict:
        import resource

        from torchrl_lamo.utils import versions

        out = {"python": sys.version.split()[0], "executable": sys.executable, "versions": versions(),
               "torch_threads": self.torch.get_num_threads(), "rows": {}}
        for (key, kind), r in self.rows.items():
            out["rows"][f"{key}/{kind}"] = {"row": r.name, "spec": r.extra, "params": r.params,
                                            "build_s": r.build_s}
        out["max_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return out

    def step(self, row: str, precision: str, count: bool = False) -> dict:
        r = self._row(row, precision)
        flop = None
        t0, c0 = time.perf_counter(), time.process_time()
        if count:
            r.counter.reset()
            with r.counter.active():
                loss = r.forward(precision)
            r.backward_step(loss)
        else:
            loss = r.forward(precision)
            r.backward_step(loss)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if count:
            s = r.counter.summary()
            flop = {"forward_matmul": s["forward_matmul"], "attention_forward": s["attention_forward"],
                    "forward_total": s["forward_matmul"] + s["attention_forward"], "model_flop_total": s["total"]}
        return {"row": row, "precision": precision, "wall_s": wall, "cpu_s": cpu, "loss": float(loss.detach()),
                "forward_flop": flop, "loadavg": list(os.getloadavg())}


def _serve_ours(args) -> None:
    from _official_worker import serve  # stdlib-only at import: the one worker protocol

    serve(args.threads, lambda: OursStep(args, [p for p in args.ours_precisions.split(",") if p]),
          lambda worker, cmd: worker.step(cmd["row"], cmd["precision"], count=cmd.get("count", False)))


# --------------------------------------------------------------------------- schedule and summary
def schedule(official: list[str], ours: list[tuple[str, str]]) -> list[tuple]:
    """One round: official and our steps alternating (official first), the longer list's rest last."""
    out = []
    for i in range(max(len(official), len(ours))):
        if i < len(official):
            out.append(("official", official[i]))
        if i < len(ours):
            out.append(("ours", ours[i]))
    return out


def _label(item: tuple) -> str:
    return f"official/{item[1]}" if item[0] == "official" else f"ours/{item[1][0]}/{item[1][1]}"


def summarise(records: list[dict], threads: int) -> dict:
    rows = {}
    for rec in records:
        rows.setdefault(rec["label"], []).append(rec)
    out = {}
    for label, recs in rows.items():
        walls = [r["wall_s"] for r in recs]
        cpus = [r["cpu_s"] for r in recs]
        wall, cpu = statistics.median(walls), statistics.median(cpus)
        out[label] = {"step_s": wall, "step_times_s": walls, "cpu_s_per_step": cpu, "step_cpu_times_s": cpus,
                      "cpu_share": cpu / (wall * threads), "steps_per_s": 1.0 / wall,
                      "loadavg_1min_mean": statistics.fmean(r["loadavg"][0] for r in recs),
                      "losses": [r["loss"] for r in recs]}
    return out


def ratios(rows: dict, precisions: list[str]) -> dict:
    out = {}
    for name, (off, ours_key, target) in COMPARISONS.items():
        o = rows.get(f"official/{off}")
        if o is None:
            continue
        for p in precisions:
            u = rows.get(f"ours/{ours_key}/{p}")
            if u is None:
                continue
            r = o["step_s"] / u["step_s"]
            out[f"{name}/{p}"] = {"official": f"official/{off}", "ours": f"ours/{ours_key}/{p}",
                                  "speedup": r, "cpu_time_speedup": o["cpu_s_per_step"] / u["cpu_s_per_step"],
                                  "target": target, "meets_target": r >= target}
    return out


def write_markdown(result: dict, path: Path) -> None:
    m = result["machine"]
    off = result["official"]
    lines = [
        "# The official LaMo code's training step beside ours",
        "",
        f"- date: {m['date_utc']}; {m['cpu_model']}, {m['cpu_cores']} cores; {result['args']['threads']} torch threads "
        f"and OMP_WAIT_POLICY=PASSIVE in both workers",
        f"- ours: python {result['ours_worker']['python']}, " + ", ".join(
            f"{k} {v}" for k, v in result["ours_worker"]["versions"].items() if k in
            ("torch", "transformers", "peft", "torchrl", "tensordict", "torchrl_lamo")),
        f"- official: commit {off.get('commit')}, python {off['worker']['python']}, " + ", ".join(
            f"{k} {v}" for k, v in off["worker"]["versions"].items()) + " (a venv outside the repository)",
        f"- command: `{result['command']}`",
        f"- load average at start {[round(x, 2) for x in m['loadavg_start']]}, at end "
        f"{[round(x, 2) for x in result['loadavg_end']]}; mean 1-min load over the timed steps "
        f"{result['loadavg_1min_mean_timed']:.2f}",
        f"- batch {result['args']['batch']} x K={result['args']['context']} (Hopper: obs 11, act 3), language batch "
        f"[{result['args']['lm_batch']}, {result['args']['lm_len']}]; {result['args']['warmup']} untimed warm-up "
        f"round(s), then {result['args']['steps']} timed rounds, each round: "
        + ", ".join(result["round_order"]),
        f"- trainable parameters: official {off['worker']['params']['trainable']:,}, ours "
        f"{result['ours_worker']['rows']['lm0/plain']['params']['trainable']:,}"
        if "lm0/plain" in result["ours_worker"]["rows"] else "",
        "",
        "| step | precision | median s/step | timed steps (s) | CPU-s/step | CPU share | forward model FLOP | loss |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, d in result["rows"].items():
        prec = "fp32" if label.startswith("official/") else label.rsplit("/", 1)[1]
        desc = OFFICIAL_LABELS.get(label.split("/")[1], label) if label.startswith("official/") else (
            f"ours: {OURS_ROWS[label.split('/')[1]]} ({'lambda 0, no language forward' if '/lm0/' in label else 'lambda 0.1, language term'})")
        flop = result["forward_flop"].get(label)
        lines.append(f"| {desc} | {prec} | {d['step_s']:.3g} | {', '.join(f'{t:.3g}' for t in d['step_times_s'])} | "
                     f"{d['cpu_s_per_step']:.3g} | {100 * d['cpu_share']:.0f}% | "
                     f"{_fmt_flop(flop)} | {d['losses'][-1]:.4g} |")
    rss = [f"official worker {off['worker']['max_rss_bytes'] / 2**30:.1f} GiB (one model)",
           f"ours {result['ours_worker']['max_rss_bytes'] / 2**30:.1f} GiB (one model per row)"]
    lines += ["", "Peak RSS of the worker processes: " + ", ".join(rss) + "."]
    if not any(p.startswith("bf16") for p in result.get("ours_precisions", [])):
        lines += ["", f"bf16 not run: this CPU has no native bf16 ({m.get('cpu_bf16')}); "
                  "`--ours-precisions fp32,bf16` forces it (emulated, not representative)."]
    lines += ["", "| comparison | official / ours (wall) | official / ours (CPU time) | target | met |",
              "|---|---|---|---|---|"]
    for name, r in result["ratios"].items():
        lines.append(f"| {r['official']} vs {r['ours']} | {r['speedup']:.2f}x | {r['cpu_time_speedup']:.2f}x | "
                     f">= {r['target']:g}x | {'yes' if r['meets_target'] else 'no'} |")
    lines += ["", "What differs between the two steps (both fp32 unless marked, same shapes, data and optimiser):", ""]
    lines += [f"- {d}" for d in result["differences"]]
    lines.append("")
    path.write_text("\n".join(x for x in lines if x is not None))


def _fmt_flop(f):
    if not f:
        return "-"
    import _common as C

    return C.fmt_flops(f["forward_total"])


DIFFERENCES = [
    "official: transformers 4.31 GPT-2 code copied into the official repository (eager attention: matmul, "
    "additive mask, softmax, dropout); ours: transformers 5 GPT-2 with SDPA attention and peft LoRA",
    "official LoRA: loralib MergedLinear on the fused QKV (rank 16 per Q/K/V, alpha 32, dropout 0.1); ours: "
    "peft LoRA on the same fused QKV, the same rank, alpha and dropout",
    "official language term: full [2, 1024, 50257] logits kept for backward, then cross-entropy; ours (frozen "
    "head under LoRA): the head fused with the cross-entropy in 1,024-token chunks, its input gradient formed "
    "in the forward (two head matmuls per chunk, no logits kept, nothing recomputed)",
    "official as run.sh: the language forward runs every step even at lambda 0 (no backward through it); "
    "ours at lambda 0 skips it",
    "official is fp32 only on CPU (its fp16 flag is a CUDA autocast in a trainer the DT does not use); ours also "
    "in bf16 autocast (fp32 master weights, gradients and AdamW)",
    "data sampling is not timed on either side (a fixed synthetic batch; the official get_batch builds numpy "
    "batches per step, our sampler has its own benchmark)",
    "weights are random on both sides (GPT-2-small shape): no download offline; the same FLOP as pre-trained",
    "trainable parameters: the same set (LoRA A/B and the fused-QKV biases: 912,384 in the LM; embeddings, "
    "timestep table, action head); the official count also has predict_state and predict_return (9,228), "
    "which get no gradient (AdamW skips them)",
    "forward model FLOP (hooks on the matmul modules, first warm-up step): ours misses its LM head "
    "(2 x 1024 x 768 x 50257 x 2 = 158 GFLOP), computed inside a custom autograd function "
    "(the fused frozen-head cross-entropy) rather than a module call; the official LoRA A/B run as "
    "functional linear/conv1d and are missed on that side (a few GFLOP)",
]


# --------------------------------------------------------------------------- driver
def main(argv=None) -> dict | None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--official-dir", required=True, help="checkout of the official LaMo repository (or its "
                                                         "experiment-d4rl folder), outside this repository")
    p.add_argument("--official-python", required=True, help="python of the venv with the official code's pins")
    p.add_argument("--steps", type=int, default=2, help="timed rounds (each step of each implementation once)")
    p.add_argument("--warmup", type=int, default=1, help="untimed rounds first (the first also counts FLOP)")
    p.add_argument("--threads", type=int, default=2, help="torch threads in both workers")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--context", type=int, default=20)
    p.add_argument("--lm-batch", type=int, default=2)
    p.add_argument("--lm-len", type=int, default=1024)
    p.add_argument("--official-variants", default=",".join(OFFICIAL_VARIANTS),
                   help=f"comma list of {', '.join(OFFICIAL_VARIANTS)}")
    p.add_argument("--ours-precisions", default=None,
                   help="comma list of fp32, bf16, bf16-stored (default: fp32,bf16 where the CPU has native bf16, "
                        "else fp32)")
    p.add_argument("--tiny", action="store_true", help="tiny shapes on both sides (smoke runs)")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/official_speed_cpu.json)")
    p.add_argument("--_ours-worker", dest="ours_worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.ours_worker:
        _serve_ours(args)
        return None

    variants = [v.strip() for v in args.official_variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in OFFICIAL_VARIANTS]
    if bad or not variants:
        raise SystemExit(f"--official-variants {args.official_variants}: choose from {', '.join(OFFICIAL_VARIANTS)}")
    paths = check_paths(args)

    import torch

    import _common as C

    torch.set_num_threads(args.threads)
    cpu = torch.device("cpu")
    if args.ours_precisions:
        precs = [x.strip() for x in args.ours_precisions.split(",") if x.strip()]
        if any(x not in ("fp32", "bf16", C.BF16_STORED) for x in precs):
            raise SystemExit(f"--ours-precisions {args.ours_precisions}: choose from fp32, bf16, {C.BF16_STORED}")
    else:
        precs = C.precisions_to_run(None, cpu)
    out_path = Path(args.out) if args.out else C.RESULTS / "official_speed_cpu.json"
    env = _worker_env(args.threads)
    log_dir = Path(tempfile.mkdtemp(prefix="official_speed_"))
    print(f"[official_speed] official code {paths['d4rl_dir']} (commit {paths['commit']}), python {paths['python']} "
          f"({paths['probe']}); worker logs in {log_dir}", flush=True)
    ours_items = [(key, pr) for key in OURS_ROWS for pr in precs]
    order = schedule(variants, ours_items)
    result = {
        "benchmark": "official_speed",
        "command": C.command_line(),
        "args": {k: v for k, v in vars(args).items() if k != "ours_worker"},
        "machine": C.machine_info(cpu),
        "worker_env": {k: env[k] for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MKL_NUM_THREADS")},
        "official": {"dir": paths["d4rl_dir"], "python": paths["python"], "commit": paths["commit"]},
        "ours_precisions": precs,
        "round_order": [_label(x) for x in order],
        "differences": DIFFERENCES,
        "records": [],
    }
    workers = {}
    try:
        t0 = time.perf_counter()
        workers["official"] = Worker("official", _official_cmd(args, paths), env, log_dir)
        workers["ours"] = Worker("ours", _ours_cmd(args, precs), env, log_dir)
        print(f"[official_speed] workers ready in {time.perf_counter() - t0:.0f} s; rounds: "
              + ", ".join(result["round_order"]), flush=True)
        flops = {}
        for rnd in range(args.warmup + args.steps):
            timed = rnd >= args.warmup
            for item in order:
                count = rnd == 0 and not timed
                if item[0] == "official":
                    rec = workers["official"].call(cmd="step", variant=item[1], count=count)
                else:
                    rec = workers["ours"].call(cmd="step", row=item[1][0], precision=item[1][1], count=count)
                label = _label(item)
                if rec.get("forward_flop"):
                    flops[label] = rec["forward_flop"]
                rec.update(label=label, round=rnd, timed=timed)
                result["records"].append(rec)
                print(f"  {'timed ' if timed else 'warm-up'} round {rnd}: {label}: {rec['wall_s']:.2f} s "
                      f"(CPU {rec['cpu_s']:.1f} s, load {rec['loadavg'][0]:.2f})", flush=True)
        result["official"]["worker"] = workers["official"].call(cmd="info")
        result["ours_worker"] = workers["ours"].call(cmd="info")
    finally:
        for w in workers.values():
            w.close()
    timed_recs = [r for r in result["records"] if r["timed"]]
    result["rows"] = summarise(timed_recs, args.threads)
    result["forward_flop"] = flops
    result["ratios"] = ratios(result["rows"], precs)
    result["loadavg_1min_mean_timed"] = statistics.fmean(r["loadavg"][0] for r in timed_recs)
    result["loadavg_end"] = list(os.getloadavg())
    C.write_json(out_path, result)
    write_markdown(result, out_path.with_suffix(".md"))
    for label, d in result["rows"].items():
        print(f"  {label}: {d['step_s']:.2f} s/step (CPU {d['cpu_s_per_step']:.1f} s)")
    for name, r in result["ratios"].items():
        print(f"  {name}: {r['speedup']:.2f}x (CPU time {r['cpu_time_speedup']:.2f}x; target {r['target']:g}x)")
    print(f"[official_speed] wrote {out_path} and {out_path.with_suffix('.md')}")
    return result


if __name__ == "__main__":
    main()
