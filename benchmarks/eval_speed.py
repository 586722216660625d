"""Evaluation speed: one full evaluation round batched (ours) vs one episode at a time
at batch 1 (the reference protocol), same actor, same episodes, same run.

* **batched**: :class:`torchrl_lamo.evaluation.Evaluator` -- a ``SerialEnv`` of
  ``episodes x targets`` Hopper envs (default 20 x 4 = 80), one actor call on the
  whole batch per env step, TorchRL transforms for the rolling context / return-to-go.
* **sequential**: a plain gymnasium loop, one episode after the other, one actor call
  at batch 1 per env step over the same K-step context (the reference code's protocol).
  Sequential batch-1 calls are expensive (GPT-2 small on this CPU: ~0.25 s each), so only
  the first ``--seq-episodes`` episodes (spread over the targets) are run; the sequential
  rate is their env steps / wall time, and the round's sequential time is extrapolated as
  (env steps of the batched round) / (sequential rate). The script says so in its output.

Both use the same actor (GPT-2-small shape by default, random init since GPT-2 weights
are not reachable offline; the FLOP are those of GPT-2 small), in eval mode, the same
episode seeds and target returns, episodes capped at ``--max-steps``. Env steps count
real steps only (an episode stops at its first ``done``); in the batched round the actor
still runs on the whole batch until the last episode ends, and that waste is reported
(``batch_utilisation``).

Model FLOP per actor call = forward matmuls + attention (``benchmarks/_common.py``),
counted by hooks on one call at each batch size; FLOP/s is reported over the actor's
own time and over the whole wall time (which also holds the env steps), against the
matmul peak measured in the same run on the batched call's own GEMM shapes.

Precision (``--precision``, as in ``train_speed.py``): by default, on a CPU with native
bf16 (AMX-BF16 / AVX512-BF16) the whole comparison runs in fp32 **and** in bf16 autocast:
the two batched rounds back to back, the sequential episodes interleaved (episode 1 fp32,
episode 1 bf16, episode 2 fp32, ...), and each precision is reported against the matmul
peak of its own precision (both peaks measured before and after). Elsewhere one precision
(CPU: fp32, CUDA: bf16). ``by_precision`` in the JSON holds each one; the top-level
``batched`` / ``sequential`` / ``speedup`` repeat the first (fp32 when both run).
Wherever bf16 runs (and the LM is frozen: LoRA / frozen), ``bf16-stored`` runs too: a copy of the
actor with its frozen LM weights stored in bf16 once (``LaMoActor.cast_frozen_``, what
``examples/offline_lamo.py`` trains and evaluates with in bf16; autocast alone re-casts them at
every call); ``--stored-bf16 only`` runs it instead of bf16, ``off`` leaves it out. ``--compile`` compiles every actor
(``compile_policy``; ``--compile-mode reduce-overhead`` captures CUDA graphs on a GPU); the
untimed warm-up calls include the compile, whose time is reported.

    python benchmarks/eval_speed.py                       # CPU: GPT-2 small, 25-step cap, ~6-9 min
    python benchmarks/eval_speed.py --device cuda --max-steps 1000 --seq-episodes 4
    python benchmarks/eval_speed.py --backbone gpt2-tiny --episodes 2 --targets 3600,1800 --max-steps 5 --seq-episodes 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from torchrl_lamo.utils import PRECISION_CHOICES, autocast as autocast_ctx  # noqa: E402


class _TimedPredict:
    """Wraps ``actor.predict`` to accumulate the time spent in actor calls."""

    def __init__(self, actor, device):
        self.actor, self.device = actor, device
        self.inner = actor.predict
        self.seconds, self.cpu_seconds, self.calls, self.rows = 0.0, 0.0, 0, 0
        actor.predict = self

    def __call__(self, *args, **kwargs):
        C.sync(self.device)
        t0, c0 = time.perf_counter(), time.process_time()
        out = self.inner(*args, **kwargs)
        C.sync(self.device)
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.process_time() - c0
        self.calls += 1
        self.rows += int(np.prod(args[1].shape[:-2])) if len(args) > 1 else 0
        return out

    def reset(self):
        self.seconds, self.cpu_seconds, self.calls, self.rows = 0.0, 0.0, 0, 0

    def restore(self):
        self.actor.predict = self.inner


def _forward_flop(actor, batch: int, K: int, device) -> tuple[float, list]:
    """Model FLOP of one actor call at ``batch`` and its GEMMs (for the model-shape peak)."""
    cfg = actor.config
    counter = C.ModelFlopCounter(actor)
    bb = actor.backbone
    lmcfg = bb.lm.config
    n_heads = lmcfg.num_attention_heads
    head_dim = getattr(lmcfg, "head_dim", None) or lmcfg.hidden_size // n_heads
    counter.watch_decoder(bb.decoder, bb.num_layers, n_heads * head_dim)
    with torch.no_grad(), counter.active():
        actor.predict(
            torch.zeros(batch, K, 1, device=device), torch.zeros(batch, K, cfg.obs_dim, device=device),
            torch.zeros(batch, K, cfg.act_dim, device=device), torch.zeros(batch, K, dtype=torch.long, device=device),
            torch.ones(batch, K, dtype=torch.bool, device=device),
        )
    counter.remove()
    return counter.total, counter.gemm_list()


def sequential_episode(actor, env, seed: int, target: float, K: int, scale: float, max_steps: int, device,
                       low: torch.Tensor, high: torch.Tensor, autocast) -> tuple[float, int]:
    """One episode at batch 1: rolling K-step context, one actor call per env step."""
    cfg = actor.config
    obs_ctx = torch.zeros(1, K, cfg.obs_dim, device=device)
    act_ctx = torch.zeros(1, K, cfg.act_dim, device=device)
    rtg_ctx = torch.zeros(1, K, 1, device=device)
    t_ctx = torch.zeros(1, K, dtype=torch.long, device=device)
    m_ctx = torch.zeros(1, K, dtype=torch.bool, device=device)
    obs, _ = env.reset(seed=int(seed))
    ret, steps = 0.0, 0
    while steps < max_steps:
        o = torch.as_tensor(obs, dtype=torch.float32, device=device)
        obs_ctx = torch.cat([obs_ctx[:, 1:], o.view(1, 1, -1)], 1)
        act_ctx = torch.cat([act_ctx[:, 1:], torch.zeros(1, 1, cfg.act_dim, device=device)], 1)
        rtg_ctx = torch.cat([rtg_ctx[:, 1:], torch.full((1, 1, 1), (target - ret) / scale, device=device)], 1)
        t_ctx = torch.cat([t_ctx[:, 1:], torch.full((1, 1), steps, dtype=torch.long, device=device)], 1)
        m_ctx = torch.cat([m_ctx[:, 1:], torch.ones(1, 1, dtype=torch.bool, device=device)], 1)
        with torch.no_grad(), autocast():
            pred = actor.predict(rtg_ctx, obs_ctx, act_ctx, t_ctx, m_ctx)
        a = pred[0, -1].float().clamp(low.to(device), high.to(device))
        act_ctx[0, -1] = a
        obs, r, term, trunc, _ = env.step(a.cpu().numpy().astype(np.float64))
        ret += float(r)
        steps += 1
        if term or trunc:
            break
    return ret, steps


def _batched_round(ev, actor, seeds, timer, n_envs: int, flop_batched: float) -> tuple[dict, list, list]:
    timer.reset()
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    res = ev.evaluate(actor, round_index=0, seeds=seeds)
    wall = time.perf_counter() - t0
    calls, actor_s, actor_cpu = timer.calls, timer.seconds, timer.cpu_seconds
    lengths = [e["length"] for r in res for e in r["episodes"]]
    returns = [e["return"] for r in res for e in r["episodes"]]
    env_steps = int(sum(lengths))
    d = {
        "n_envs": n_envs, "wall_s": wall, "env_steps": env_steps, "actor_calls": calls,
        "actor_s": actor_s, "actor_cpu_s": actor_cpu, "env_and_overhead_s": wall - actor_s,
        "env_steps_per_s": env_steps / wall,
        "batch_utilisation": env_steps / max(1, calls * n_envs),
        "model_flop": calls * flop_batched,
        "model_flops_wall": calls * flop_batched / wall,
        "model_flops_actor": calls * flop_batched / max(actor_s, 1e-9),
        "mean_length": float(np.mean(lengths)), "max_length": int(max(lengths)),
        "mean_return": float(np.mean(returns)),
        "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
    }
    return d, returns, lengths


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--backbone", default="gpt2", help="backbone name (random init unless --pretrained)")
    p.add_argument("--pretrained", action="store_true")
    p.add_argument("--finetune", default="lora")
    p.add_argument("--task", default="hopper")
    p.add_argument("--episodes", type=int, default=20, help="episodes per target return")
    p.add_argument("--targets", default="3600,2600,2200,1800")
    p.add_argument("--max-steps", type=int, default=None, help="episode cap (default 25 on CPU, 1000 on CUDA)")
    p.add_argument("--seq-episodes", type=int, default=None,
                   help="sequential episodes actually run (default 4 on CPU, 8 on CUDA; 0 = all)")
    p.add_argument("--context", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", choices=PRECISION_CHOICES, default=None,
                   help="run only this precision (default: fp32 and bf16 on a CPU with native bf16, "
                        "fp32 on other CPUs, bf16 on CUDA)")
    p.add_argument("--fp32", action="store_true", help="same as --precision fp32 (kept for old commands)")
    p.add_argument("--stored-bf16", choices=C.STORED_BF16_CHOICES, default="add",
                   help="the bf16-stored actor (frozen LM weights stored in bf16): beside bf16 (add), instead of it "
                        "(only) or not (off)")
    p.add_argument("--compile", action="store_true", help="torch.compile the actors (compile_policy)")
    p.add_argument("--compile-mode", default="default",
                   help="torch.compile mode; reduce-overhead = CUDA-graph capture on a GPU")
    p.add_argument("--compile-backend", default="inductor")
    p.add_argument("--peak-shapes", choices=("model", "square"), default="model",
                   help="matmul peak on the batched call's own GEMM shapes (default) or a square --peak-size product")
    p.add_argument("--peak-size", type=int, default=None)
    p.add_argument("--peak-seconds", type=float, default=2.0)
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/eval_speed_<device>.json)")
    p.add_argument("--check-args", action="store_true", help="check the arguments, run nothing")
    args = p.parse_args(argv)
    if args.check_args:
        from torchrl_lamo.envs import get_task

        get_task(args.task)
        [float(t) for t in args.targets.split(",")]
        return {"check_args": True, "args": vars(args)}

    from torchrl_lamo import LaMoActor
    from torchrl_lamo.envs import get_task
    from torchrl_lamo.evaluation import Evaluator, episode_seeds

    device = torch.device(args.device)
    cpu = device.type == "cpu"
    try:
        precs = ["fp32"] if args.fp32 else C.precisions_to_run(args.precision, device)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    max_steps = args.max_steps or (25 if cpu else 1000)
    seq_n = args.seq_episodes if args.seq_episodes is not None else (4 if cpu else 8)
    task = get_task(args.task)
    targets = [float(t) for t in args.targets.split(",")]
    out_path = Path(args.out) if args.out else C.RESULTS / f"eval_speed_{device.type}.json"
    result = {"benchmark": "eval_speed", "command": C.command_line(), "args": vars(args),
              "machine": C.machine_info(device), "max_steps": max_steps, "precisions": precs}

    env0 = gym.make(task.env_id)
    obs_dim, act_dim = env0.observation_space.shape[0], env0.action_space.shape[0]
    low = torch.as_tensor(env0.action_space.low, dtype=torch.float32)
    high = torch.as_tensor(env0.action_space.high, dtype=torch.float32)
    torch.manual_seed(args.seed)
    actor = LaMoActor.from_pretrained(args.backbone, obs_dim=obs_dim, act_dim=act_dim, pretrained=args.pretrained,
                                      finetune=args.finetune, seed=args.seed, max_ep_len=task.max_ep_len).to(device)
    actor.eval()
    K = args.context
    n_envs = len(targets) * args.episodes
    flop_batched, gemms_batched = _forward_flop(actor, n_envs, K, device)
    flop_one, _ = _forward_flop(actor, 1, K, device)
    gemms = gemms_batched if args.peak_shapes == "model" else None
    precs = C.with_stored_bf16(precs, args.finetune in ("lora", "frozen"), args.stored_bf16)
    result["precisions"] = precs
    actors = {prec: actor for prec in precs}
    if C.BF16_STORED in precs:
        import copy

        actors[C.BF16_STORED] = (copy.deepcopy(actor) if len(precs) > 1 else actor).cast_frozen_(torch.bfloat16)
    compile_info = {"enabled": False}
    if args.compile:
        from torchrl_lamo.utils import compile_policy

        for a in dict.fromkeys(actors.values()):
            compile_info = dict(compile_policy(a, mode=args.compile_mode, backend=args.compile_backend))
    warm_s = {}
    for prec in precs:  # untimed calls per precision and batch size (oneDNN primitives, bf16 reorders, compile)
        for n in (n_envs, 1):
            for _ in range(3 if args.compile else 1):  # compiled: the graph, then CUDA-graph recording
                t0 = time.perf_counter()
                with torch.no_grad(), autocast_ctx(C.precision_dtype(prec), device):
                    actors[prec].predict(torch.zeros(n, K, 1, device=device), torch.zeros(n, K, obs_dim, device=device),
                                         torch.zeros(n, K, act_dim, device=device),
                                         torch.zeros(n, K, dtype=torch.long, device=device),
                                         torch.ones(n, K, dtype=torch.bool, device=device))
                C.sync(device)
                warm_s.setdefault(f"{prec}/batch{n}", []).append(time.perf_counter() - t0)
    result["actor"] = {"backbone": args.backbone, "pretrained": args.pretrained, "params": actor.parameter_counts(),
                       "context_len": K, "tokens_per_call_per_env": 3 * K,
                       "model_flop_per_call": {"batched": flop_batched, "batch1": flop_one}}
    result["compile"] = {**compile_info, "warmup_call_s": warm_s} if args.compile else compile_info

    # ---------------------------------------------------------------- batched rounds, one per precision
    ev = Evaluator(task, targets=targets, episodes=args.episodes, context_len=K, max_episode_steps=max_steps,
                   seed=args.seed, device=device, autocast_dtype=None)
    seeds = episode_seeds(args.seed, 0, args.episodes)
    ev._seed_table[:] = [int(s) for s in seeds] * len(targets)
    _, env = ev._policy_and_env(actor)
    env.reset()  # start the sub-envs before timing
    peaks_before = C.measure_peaks(device, precs, gemms, args.peak_size, args.peak_seconds)
    timers = {id(a): _TimedPredict(a, device) for a in dict.fromkeys(actors.values())}
    batched, b_returns, b_lengths = {}, {}, {}
    for prec in precs:
        ev.autocast_dtype = C.precision_dtype(prec)
        batched[prec], b_returns[prec], b_lengths[prec] = _batched_round(ev, actors[prec], seeds,
                                                                         timers[id(actors[prec])], n_envs, flop_batched)
        b = batched[prec]
        print(f"[eval_speed] batched {prec}: {b['env_steps']} env steps in {b['wall_s']:.1f} s "
              f"({b['env_steps_per_s']:.1f}/s), {b['actor_calls']} actor calls at batch {n_envs}, "
              f"actor {b['actor_s']:.1f} s", flush=True)
    ev.close()

    # ---------------------------------------------------------------- sequential (reference protocol)
    # Episode i of the batched layout: target i // episodes, seed seeds[i % episodes].
    order = list(range(n_envs))
    if seq_n and seq_n < n_envs:
        # spread over the targets: first the first episode of each target, then the second ...
        order = sorted(order, key=lambda i: (i % args.episodes, i // args.episodes))[:seq_n]
    env1 = gym.make(task.env_id)
    acc = {prec: {"wall_s": 0.0, "actor_calls": 0, "actor_s": 0.0, "actor_cpu_s": 0.0, "episodes": []} for prec in precs}
    load0 = os.getloadavg()
    for i in order:
        tgt, sd = targets[i // args.episodes], seeds[i % args.episodes]
        for prec in precs:  # interleaved: the same episode in each precision, back to back
            dtype = C.precision_dtype(prec)
            timer = timers[id(actors[prec])]
            timer.reset()
            t0 = time.perf_counter()
            r, n = sequential_episode(actors[prec], env1, sd, tgt, K, ev.return_scale, max_steps, device, low, high,
                                      lambda: autocast_ctx(dtype, device))
            a = acc[prec]
            a["wall_s"] += time.perf_counter() - t0
            a["actor_calls"] += timer.calls
            a["actor_s"] += timer.seconds
            a["actor_cpu_s"] += timer.cpu_seconds
            a["episodes"].append({"index": i, "target": tgt, "seed": sd, "return": r, "length": n,
                                  "batched_return": b_returns[prec][i], "batched_length": b_lengths[prec][i]})
    load1 = os.getloadavg()
    for timer in timers.values():
        timer.restore()
    peaks_after = C.measure_peaks(device, precs, gemms, args.peak_size, args.peak_seconds)
    extrapolated = len(order) < n_envs

    by = {}
    for prec in precs:
        a, b = acc[prec], batched[prec]
        seq_steps = sum(e["length"] for e in a["episodes"])
        seq_rate = seq_steps / a["wall_s"]
        seq = {
            "episodes_run": len(order), "episodes_in_round": n_envs, "extrapolated": extrapolated,
            "wall_s": a["wall_s"], "env_steps": seq_steps, "actor_calls": a["actor_calls"], "actor_s": a["actor_s"],
            "actor_cpu_s": a["actor_cpu_s"],
            "env_steps_per_s": seq_rate,
            "round_wall_s_estimate": b["env_steps"] / seq_rate,
            "model_flops_wall": a["actor_calls"] * flop_one / a["wall_s"],
            "model_flops_actor": a["actor_calls"] * flop_one / max(a["actor_s"], 1e-9),
            "ms_per_actor_call": 1000 * a["actor_s"] / max(1, a["actor_calls"]),
            "episodes": a["episodes"],
            "max_abs_return_diff_vs_batched": max(abs(e["return"] - e["batched_return"]) for e in a["episodes"]),
            "lengths_equal_batched": all(e["length"] == e["batched_length"] for e in a["episodes"]),
            "loadavg_before": list(load0), "loadavg_after": list(load1),
        }
        pb, pa = peaks_before[prec], peaks_after[prec]
        peak = max(pb["peak_flops"], pa["peak_flops"])
        peak_cpu = max(pb["peak_flops_per_cpu_s"], pa["peak_flops_per_cpu_s"])
        for d, per_call in ((b, flop_batched), (seq, flop_one)):
            d["fraction_of_peak_wall"] = d["model_flops_wall"] / peak
            d["fraction_of_peak_actor"] = d["model_flops_actor"] / peak
            if cpu:  # contention-adjusted: FLOP per CPU-second of the actor calls vs the matmul's
                d["fraction_of_peak_actor_cpu_time"] = (d["actor_calls"] * per_call / max(d["actor_cpu_s"], 1e-9)
                                                        / peak_cpu)
        entry = {"precision": prec, "batched": b, "sequential": seq, "matmul_peak_before": pb,
                 "matmul_peak_after": pa, "matmul_peak_flops": peak, "speedup": b["env_steps_per_s"] / seq_rate}
        if cpu:
            # the same ratio in CPU time: what the speedup would be if both modes got the same core share
            entry["speedup_cpu_time_actor"] = ((b["actor_calls"] * flop_batched / max(b["actor_cpu_s"], 1e-9))
                                               / (seq["actor_calls"] * flop_one / max(seq["actor_cpu_s"], 1e-9)))
        by[prec] = entry
    result.update({k: v for k, v in by[precs[0]].items() if k != "precision"})  # first precision at the top level
    result["by_precision"] = by
    if "fp32" in by and "bf16" in by:
        f, h = by["fp32"], by["bf16"]
        result["bf16_vs_fp32"] = {
            "batched_env_steps_speedup": h["batched"]["env_steps_per_s"] / f["batched"]["env_steps_per_s"],
            "batched_actor_speedup": f["batched"]["actor_s"] / max(h["batched"]["actor_s"], 1e-9),
            "batch1_call_speedup": f["sequential"]["ms_per_actor_call"] / max(h["sequential"]["ms_per_actor_call"], 1e-9),
            "matmul_peak_ratio": h["matmul_peak_flops"] / f["matmul_peak_flops"],
            "max_abs_batched_return_diff": max(abs(x - y) for x, y in zip(b_returns["fp32"], b_returns["bf16"])),
        }
    if C.BF16_STORED in by and "bf16" in by:
        h, st = by["bf16"], by[C.BF16_STORED]
        result["bf16_stored"] = {
            "vs_bf16_batched_actor_speedup": h["batched"]["actor_s"] / max(st["batched"]["actor_s"], 1e-9),
            "vs_bf16_batch1_call_speedup": h["sequential"]["ms_per_actor_call"]
            / max(st["sequential"]["ms_per_actor_call"], 1e-9),
            **({"vs_fp32_batched_actor_speedup": by["fp32"]["batched"]["actor_s"] / max(st["batched"]["actor_s"], 1e-9)}
               if "fp32" in by else {}),
            # the same bf16 operands: the episodes should be the same as autocast alone
            "max_abs_batched_return_diff_vs_bf16": max(abs(x - y) for x, y in zip(b_returns["bf16"],
                                                                                  b_returns[C.BF16_STORED])),
        }
    result["note"] = (("sequential rate measured on %d of %d episodes and extrapolated to the round" % (len(order), n_envs))
                      if extrapolated else "all episodes run sequentially")
    result["loadavg_end"] = list(os.getloadavg())
    for prec, e in by.items():
        b, seq = e["batched"], e["sequential"]
        print(f"[eval_speed] {prec} sequential: {seq['env_steps']} env steps in {seq['wall_s']:.1f} s "
              f"({seq['env_steps_per_s']:.2f}/s, {seq['ms_per_actor_call']:.1f} ms/call) on {len(order)} episodes; "
              f"speedup {e['speedup']:.2f}x; batched actor at {100 * b['fraction_of_peak_actor']:.1f}% of the {prec} peak "
              f"{C.fmt_flops(e['matmul_peak_flops'])}FLOP/s ({100 * b['fraction_of_peak_wall']:.1f}% over the wall), "
              f"batch-1 actor at {100 * seq['fraction_of_peak_actor']:.1f}%", flush=True)
    if "bf16_vs_fp32" in result:
        v = result["bf16_vs_fp32"]
        print(f"[eval_speed] bf16 vs fp32: batched actor {v['batched_actor_speedup']:.2f}x, batch-1 call "
              f"{v['batch1_call_speedup']:.2f}x, matmul peak {v['matmul_peak_ratio']:.2f}x", flush=True)
    if "bf16_stored" in result:
        v = result["bf16_stored"]
        print(f"[eval_speed] bf16-stored vs bf16: batched actor {v['vs_bf16_batched_actor_speedup']:.2f}x, batch-1 call "
              f"{v['vs_bf16_batch1_call_speedup']:.2f}x; returns max |diff| {v['max_abs_batched_return_diff_vs_bf16']:.3g}",
              flush=True)
    C.write_json(out_path, result)
    write_markdown(result, out_path.with_suffix(".md"))
    print(f"[eval_speed] wrote {out_path}")
    return result


def write_markdown(r: dict, path: Path) -> None:
    m = r["machine"]
    b0 = r["batched"]
    lines = [
        "# Evaluation speed",
        "",
        f"- date: {m['date_utc']}; device: {m['device']} ({m.get('gpu') or m['cpu_model']}, {m['cpu_cores']} cores)",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
        f"- command: `{r['command']}`",
        f"- load average at start {m['loadavg_start']}, at end {r['loadavg_end']}",
        f"- CPU bf16 features: {m.get('cpu_bf16')}",
        f"- actor: {r['actor']['backbone']} (pretrained={r['actor']['pretrained']}), K={r['actor']['context_len']}; "
        f"{b0['n_envs']} episodes ({r['args']['episodes']} x {len(r['args']['targets'].split(','))} targets), "
        f"cap {r['max_steps']} steps; {r['note']}",
        f"- precisions {r.get('precisions', ['fp32'])}; each against the matmul peak of its own precision, measured on "
        f"the batched call's GEMM shapes (`--peak-shapes {r['args'].get('peak_shapes', 'square')}`)",
        "",
        "| mode | precision | env steps | wall (s) | env steps/s | actor calls | ms/call | actor share of wall | "
        "model FLOP/s (actor) | matmul peak (own precision) | % of peak (actor) | % of peak (wall) | "
        "% of peak (actor, CPU-time adjusted) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    by = r.get("by_precision") or {"fp32": r}
    for name, key in (("batched (ours)", "batched"), ("sequential batch 1 (reference)", "sequential")):
        for prec, e in by.items():
            d = e[key]
            lines.append(
                f"| {name} | {prec} | {d['env_steps']} | {d['wall_s']:.2f} | {d['env_steps_per_s']:.2f} | "
                f"{d['actor_calls']} | {1000 * d['actor_s'] / max(1, d['actor_calls']):.1f} | "
                f"{100 * d['actor_s'] / d['wall_s']:.0f}% | {C.fmt_flops(d['model_flops_actor'])} | "
                f"{C.fmt_flops(e['matmul_peak_flops'])} | {100 * d['fraction_of_peak_actor']:.1f}% | "
                f"{100 * d['fraction_of_peak_wall']:.1f}% | "
                + (f"{100 * d['fraction_of_peak_actor_cpu_time']:.1f}% |" if "fraction_of_peak_actor_cpu_time" in d
                   else "- |")
            )
    lines.append("")
    for prec, e in by.items():
        b, s = e["batched"], e["sequential"]
        lines.append(
            f"- **{prec}: speedup (env steps/s, batched / sequential) {e['speedup']:.2f}x**"
            + (f" ({e['speedup_cpu_time_actor']:.2f}x in actor FLOP per CPU-second)" if "speedup_cpu_time_actor" in e
               else "")
            + f"; matmul peak {C.fmt_flops(e['matmul_peak_flops'])}FLOP/s ({e['matmul_peak_before']['dtype']}); "
            f"batch utilisation {100 * b['batch_utilisation']:.0f}%; sequential vs batched returns max |diff| "
            f"{s['max_abs_return_diff_vs_batched']:.3g}, lengths equal: {s['lengths_equal_batched']}."
        )
    if "bf16_vs_fp32" in r:
        v = r["bf16_vs_fp32"]
        lines.append(f"- bf16 vs fp32: batched actor time {v['batched_actor_speedup']:.2f}x faster, batch-1 call "
                     f"{v['batch1_call_speedup']:.2f}x, matmul peak {v['matmul_peak_ratio']:.2f}x; batched returns "
                     f"max |fp32 - bf16| {v['max_abs_batched_return_diff']:.3g}.")
    if "bf16_stored" in r:
        v = r["bf16_stored"]
        lines.append(f"- bf16-stored (frozen LM weights stored in bf16) vs bf16 autocast alone: batched actor time "
                     f"{v['vs_bf16_batched_actor_speedup']:.2f}x faster, batch-1 call {v['vs_bf16_batch1_call_speedup']:.2f}x"
                     + (f"; vs fp32 batched actor {v['vs_fp32_batched_actor_speedup']:.2f}x"
                        if "vs_fp32_batched_actor_speedup" in v else "")
                     + f"; batched returns max |diff| vs bf16 {v['max_abs_batched_return_diff_vs_bf16']:.3g}.")
    comp = r.get("compile") or {}
    if comp.get("enabled"):
        lines.append(f"- compiled ({comp.get('target')}, mode {comp.get('mode')}, backend {comp.get('backend')}); "
                     "warm-up calls (s, the first includes the compile): "
                     + "; ".join(f"{k}: " + ", ".join(f"{t:.3g}" for t in v) for k, v in comp["warmup_call_s"].items()))
    lines += ["", "Finished episodes still ride along in the batch until the last one ends (batch utilisation).", ""]
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    main()
