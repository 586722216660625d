"""Before / after the CPU speed-ups of issue 26, in one interleaved run (fp32, CPU).

"before" has every switch off (torch's default AdamW, peft's in-place LoRA add, unmerged LoRA in
evaluation); "after" has the switches given here on (all by default):

--fused-adamw / --no-fused-adamw            ``make_optimizer(fused=None)``: one fused AdamW kernel
--out-of-place-lora / --no-out-of-place-lora ``result + delta`` in the GPT-2 block-diagonal LoRA
--merge-lora-eval / --no-merge-lora-eval    ``merged_lora``: adapters folded into the frozen weights

Rows (the shapes of benchmarks/profile_step.py):

gpt2       LaMo fp32 training step, GPT-2-small shape (random weights), B 64, K 20, lambda 0
smol       the cpu preset's step: SmolLM2-135M (pre-trained GGUF), first 2 blocks, LoRA, B 16, K 10
eval-smol  the evaluator's batched actor call at the cpu preset's batch (10 envs, K 10), no grad
eval-gpt2  the same call on the GPT-2-shape actor
c_attn     one GPT-2-small LoRA ``c_attn`` layer alone, forward + backward on [64, 60, 768] (the
           out-of-place add isolated: the step's other work hides a ~2% change in 2 GPT-2 steps)

Two copies of each row, built from the same seed, step in turn (A, B, A, B, ...); each timed step
is reseeded so both copies draw the same dropout masks, and their losses are recorded side by side
(equal to float tolerance). Each row's share of the fp32 matmul peak per CPU-second uses the peak of
its own GEMMs measured in the same run (``_common.matmul_peak``), as the other benchmarks do.

    nice -n 10 python benchmarks/cpu_speedups.py --threads 1 --out benchmarks/results/cpu_speedups.json
    python benchmarks/cpu_speedups.py --rows smol,eval-smol --reps 3        # a quick look
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402
import profile_step as P  # noqa: E402  (its rows, inputs and FLOP counting)

ROWS = ("gpt2", "smol", "eval-smol", "eval-gpt2", "c_attn")
SHAPES = {"gpt2": (64, 20), "smol": (16, 10), "eval-smol": (10, 10), "eval-gpt2": (10, 10), "c_attn": (64, 20)}


def _train_pair(which: str, args) -> tuple:
    """Two copies of a training row: flags off (before) and the chosen flags on (after)."""
    from torchrl_lamo.modules.backbones.kernels import use_out_of_place_lora_add
    from torchrl_lamo.trainer.optim import make_optimizer

    B, K = SHAPES[which]
    rows = {}
    for tag, on in (("before", False), ("after", True)):
        row = P.Row(which, B, K, seed=0)
        use_out_of_place_lora_add(row.actor.backbone.lm, out_of_place=on and args.out_of_place_lora)
        # the paper's AdamW (train_speed's settings), fused or torch's default
        row.opt = make_optimizer(row.trainable, 1e-4, 1e-5, 1e-6, fused=None if on and args.fused_adamw else False)
        rows[tag] = row
    return rows["before"], rows["after"]


def train_row(which: str, args) -> dict:
    from torchrl_lamo.trainer.optim import optimizer_record

    before, after = _train_pair(which, args)
    flop, gemms = before.count_flops()  # a forward + backward: the warm-up of "before"
    after.count_flops()
    reps = args.gpt2_reps if which == "gpt2" else args.reps
    for _ in range(0 if which == "gpt2" else args.warmup):
        before.step(), after.step()
    times = {"before": {"wall": [], "cpu": []}, "after": {"wall": [], "cpu": []}}
    losses = {"before": [], "after": []}
    for i in range(reps):
        for tag, row in (("before", before), ("after", after)):
            torch.manual_seed(1000 + i)  # the same dropout masks in both copies
            t0, c0 = time.perf_counter(), time.process_time()
            loss = row.step()
            times[tag]["wall"].append(time.perf_counter() - t0)
            times[tag]["cpu"].append(time.process_time() - c0)
            losses[tag].append(float(loss))
    peak = C.matmul_peak(torch.device("cpu"), precision="fp32", gemms=gemms, seconds=args.peak_seconds)
    out = _summary(times, flop["total"], peak)
    out.update({"batch": before.B, "context_len": before.K, "backbone": before.spec, "losses": losses,
                "max_rel_loss_diff": max(abs(a - b) / max(abs(b), 1e-12)
                                         for a, b in zip(losses["after"], losses["before"])),
                "optimizer": {"before": optimizer_record(before.opt), "after": optimizer_record(after.opt)},
                "model_flop_per_step": flop["total"]})
    return out


def eval_row(which: str, args) -> dict:
    from torchrl_lamo.modules.backbones.lora import merged_lora

    B, K = SHAPES[which]
    actor = P.Row(which.split("-")[1], 2, 2, seed=0).actor.eval()
    g = torch.Generator().manual_seed(3)  # zero-B adapters at init: make the merge a real change
    with torch.no_grad():
        for n, p in actor.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=g) * 0.02)
    before, after = actor, copy.deepcopy(actor)
    x = P.eval_inputs(B, K)
    flop, gemms = P._forward_flop(before, B, K)
    before.eval(), after.eval()
    reps = args.reps * 3
    times = {"before": {"wall": [], "cpu": []}, "after": {"wall": [], "cpu": []}}
    with torch.no_grad(), ExitStack() as stack:
        t0, c0 = time.perf_counter(), time.process_time()
        merged = stack.enter_context(merged_lora(after)) if args.merge_lora_eval else False
        merge_cost = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
        a_before, a_after = before.predict(*x), after.predict(*x)
        for _ in range(args.warmup):
            before.predict(*x), after.predict(*x)
        for _ in range(reps):
            for tag, m in (("before", before), ("after", after)):
                t0, c0 = time.perf_counter(), time.process_time()
                m.predict(*x)
                times[tag]["wall"].append(time.perf_counter() - t0)
                times[tag]["cpu"].append(time.process_time() - c0)
    peak = C.matmul_peak(torch.device("cpu"), precision="fp32", gemms=gemms, seconds=args.peak_seconds)
    out = _summary(times, flop["total"], peak)
    out.update({"batch": B, "context_len": K, "lora_merged": bool(merged), "merge_and_restore_once": merge_cost,
                "max_abs_action_diff": float((a_after - a_before).abs().max()),
                "max_abs_action": float(a_before.abs().max()), "model_flop_per_call": flop["total"]})
    return out


def layer_row(args) -> dict:
    """One GPT-2-small fused-QKV LoRA layer, forward + backward, peft's add vs the out-of-place one."""
    from torchrl_lamo.modules.backbones import load_backbone
    from torchrl_lamo.modules.backbones.kernels import use_out_of_place_lora_add

    B, K = SHAPES["c_attn"]
    layers = {}
    for tag, on in (("before", False), ("after", True)):
        bb = load_backbone("gpt2", pretrained=False, n_layers=1, seed=0)
        bb.set_finetune_mode("lora", lora_rank=16, lora_alpha=32, lora_dropout=0.1)
        use_out_of_place_lora_add(bb.lm, out_of_place=on and args.out_of_place_lora)
        layers[tag] = bb.lm.transformer.h[0].attn.c_attn.train()
    x = torch.randn(B, 3 * K, 768, generator=torch.Generator().manual_seed(0))
    grad_out = torch.randn(B, 3 * K, 3 * 768, generator=torch.Generator().manual_seed(1))

    def step(layer):
        xi = x.clone().requires_grad_(True)
        layer(xi).backward(grad_out)
        g = xi.grad
        layer.zero_grad(set_to_none=True)
        return g

    times = {"before": {"wall": [], "cpu": []}, "after": {"wall": [], "cpu": []}}
    grads = {}
    for i in range(args.warmup + args.reps * 5):
        for tag, layer in layers.items():
            torch.manual_seed(i)
            t0, c0 = time.perf_counter(), time.process_time()
            grads[tag] = step(layer)
            if i >= args.warmup:
                times[tag]["wall"].append(time.perf_counter() - t0)
                times[tag]["cpu"].append(time.process_time() - c0)
    med = {k: {"wall_s": statistics.median(v["wall"]), "cpu_s": statistics.median(v["cpu"])} for k, v in times.items()}
    return {"batch": B, "context_len": K, "times": times, "median": med,
            "speedup_wall": med["before"]["wall_s"] / med["after"]["wall_s"],
            "speedup_cpu": med["before"]["cpu_s"] / med["after"]["cpu_s"],
            "max_abs_input_grad_diff": float((grads["after"] - grads["before"]).abs().max())}


def _summary(times: dict, flop: float, peak: dict) -> dict:
    med = {k: {"wall_s": statistics.median(v["wall"]), "cpu_s": statistics.median(v["cpu"])} for k, v in times.items()}
    per_cpu = peak["peak_flops_per_cpu_s"]
    return {
        "times": times, "median": med,
        "speedup_wall": med["before"]["wall_s"] / med["after"]["wall_s"],
        "speedup_cpu": med["before"]["cpu_s"] / med["after"]["cpu_s"],
        "share_of_fp32_peak_per_cpu_s": {k: flop / v["cpu_s"] / per_cpu for k, v in med.items()},
        "matmul_peak_fp32": {k: v for k, v in peak.items() if k != "top_gemms"},
    }


def write_markdown(r: dict, path: Path) -> None:
    m = r["machine"]
    lines = [
        "# CPU speed-ups of issue 26: before (switches off) vs after (switches on), fp32", "",
        f"Command: `{r['command']}`  ", f"CPU: {m['cpu_model']}, {m['cpu_cores']} cores, torch threads {r['threads']}, "
        f"torch {m['versions']['torch']}; load average {m['loadavg_start'][0]:.1f} at start, "
        f"{r.get('loadavg_end', [float('nan')])[0]:.1f} at end (a shared machine: trust per-CPU-s over wall).  ",
        *[f"Rows added by `{a['command']}` (load average {a['machine']['loadavg_start'][0]:.1f} at its start).  "
          for a in r.get("added_runs", [])],
        f"After = {', '.join(k for k, v in r['switches'].items() if v) or 'nothing'}.", "",
        "| row | before s (wall / CPU) | after s (wall / CPU) | speed-up wall / CPU | share of fp32 peak per CPU-s, "
        "before -> after | exactness |",
        "|---|---|---|---|---|---|",
    ]
    for name, x in r["rows"].items():
        b, a = x["median"]["before"], x["median"]["after"]
        sh = x.get("share_of_fp32_peak_per_cpu_s")
        share = f"{100 * sh['before']:.1f}% -> {100 * sh['after']:.1f}%" if sh else "-"
        exact = (f"max rel loss diff {x['max_rel_loss_diff']:.1e}" if "max_rel_loss_diff" in x
                 else f"max abs input-grad diff {x['max_abs_input_grad_diff']:.1e}" if "max_abs_input_grad_diff" in x
                 else f"max abs action diff {x['max_abs_action_diff']:.1e} (|a| up to {x['max_abs_action']:.2f})")
        lines.append(f"| {name} (B {x['batch']}, K {x['context_len']}) | {b['wall_s']:.3f} / {b['cpu_s']:.3f} | "
                     f"{a['wall_s']:.3f} / {a['cpu_s']:.3f} | {x['speedup_wall']:.3f}x / {x['speedup_cpu']:.3f}x | "
                     f"{share} | {exact} |")
    lines += ["", "Medians over the interleaved repetitions (each row's `times` in the JSON). Rows `eval-*` time one "
              "`predict` call; the merge and restore, once per evaluation round, is `merge_and_restore_once`."]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of {', '.join(ROWS)}")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, default=6, help="interleaved steps of each copy (eval rows: 3x this)")
    p.add_argument("--gpt2-reps", type=int, default=2, help="interleaved GPT-2-shape steps of each copy")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps of each copy (not the GPT-2 row)")
    p.add_argument("--peak-seconds", type=float, default=2.0)
    for flag, what in (("fused-adamw", "fused AdamW"), ("out-of-place-lora", "out-of-place LoRA add"),
                       ("merge-lora-eval", "LoRA merged in the eval rows")):
        p.add_argument(f"--{flag}", action=argparse.BooleanOptionalAction, default=True, help=f"after: {what}")
    p.add_argument("--out", default=str(C.RESULTS / "cpu_speedups.json"))
    p.add_argument("--merge-into", action="store_true", help="add the rows to the existing --out file")
    args = p.parse_args(argv)
    rows = [x for x in args.rows.split(",") if x]
    bad = [x for x in rows if x not in ROWS]
    if bad:
        p.error(f"--rows: unknown {', '.join(bad)}; choose from {', '.join(ROWS)}")
    torch.set_num_threads(args.threads)
    r = {"benchmark": "cpu_speedups", "command": C.command_line(), "args": vars(args),
         "machine": C.machine_info(torch.device("cpu")), "threads": torch.get_num_threads(),
         "switches": {"fused_adamw": args.fused_adamw, "out_of_place_lora": args.out_of_place_lora,
                      "merge_lora_eval": args.merge_lora_eval}, "rows": {}}
    out = Path(args.out)
    if args.merge_into:  # add rows to an earlier run's file (its own command and machine kept beside them)
        earlier = json.loads(out.read_text())
        earlier.setdefault("added_runs", []).append({k: r[k] for k in ("command", "machine", "threads", "switches")})
        r = {**earlier, "rows": earlier["rows"]}
    for name in rows:
        r["rows"][name] = (layer_row(args) if name == "c_attn" else eval_row(name, args) if name.startswith("eval")
                           else train_row(name, args))
        r["loadavg_end"] = list(os.getloadavg())
        C.write_json(out, r)
        write_markdown(r, out.with_suffix(".md"))
        x = r["rows"][name]
        print(f"[cpu_speedups] {name}: {x['speedup_wall']:.3f}x wall, {x['speedup_cpu']:.3f}x CPU", flush=True)
    print(f"[cpu_speedups] wrote {out} and {out.with_suffix('.md')}")
    return r


if __name__ == "__main__":
    main()
