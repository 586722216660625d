"""Eager vs ``torch.compile`` (``--compile``) for one LaMo training step and one evaluation call.

The shape is the ``cpu`` preset's: SmolLM2-135M's architecture cut to its first 2 blocks
(random init: the speed is the same as with the pre-trained weights), LoRA rank 16 on
Q/K/V, MLP embeddings, batch 16, K 10 (30 tokens); the evaluation call is a no-grad
forward at batch ``--eval-batch`` (the episodes of one round). For each precision (fp32,
and bf16 where the CPU runs it natively): the step as the trainer runs it (autocast
forward + LaMoLoss, backward, grad clip, AdamW), eager and compiled with
:func:`torchrl_lamo.utils.compile_policy` (``LaMoActor.predict`` as one graph);
the compile time is the first compiled step (or call) minus an eager one. Inductor's
caches go to a fresh temporary folder, so the compile times are cold-cache ones. Also
records the compiled-vs-eager differences of the loss and of the gradients on the same
weights and batch (dropout off).

    python benchmarks/compile_speed.py --out benchmarks/results/compile_speed_cpu.json
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", tempfile.mkdtemp(prefix="compile_speed_inductor-"))

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

OBS, ACT = 11, 3


def _actor(args, dropout: float):
    from torchrl_lamo import LaMoActor, LaMoConfig

    return LaMoActor(LaMoConfig(obs_dim=OBS, act_dim=ACT, backbone=args.backbone, pretrained=False,
                                n_layers=args.n_layers, lora_rank=16, lora_dropout=dropout, max_ep_len=1000,
                                seed=0)).to(args.device)


def _batch(n: int, K: int, device, seed=0):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    return TensorDict(return_to_go=torch.randn(n, K, 1, generator=g), observation=torch.randn(n, K, OBS, generator=g),
                      action=torch.rand(n, K, ACT, generator=g) * 2 - 1,
                      timestep=torch.randint(0, 1000, (n, K), generator=g), mask=torch.ones(n, K, dtype=torch.bool),
                      batch_size=[n, K]).to(device)


def _timed(fn, device):
    C.sync(device)
    t = time.perf_counter()
    fn()
    C.sync(device)
    return time.perf_counter() - t


def run_precision(args, precision: str, compiled: bool) -> dict:
    from torchrl_lamo import LaMoLoss
    from torchrl_lamo.utils import compile_policy
    from torchrl_lamo.utils import autocast
    from torchrl_lamo.trainer.optim import make_optimizer

    device, dtype = torch.device(args.device), C.precision_dtype(precision)
    torch.manual_seed(0)
    actor = _actor(args, dropout=0.1)
    info = compile_policy(actor, mode=args.mode, backend=args.backend) if compiled else {"enabled": False}
    loss_module = LaMoLoss(actor, lm_weight=0.0)
    opt = make_optimizer(actor.parameters(), 3e-4, 1e-5, 1e-6)
    params = [p for p in actor.parameters() if p.requires_grad]
    batch = _batch(args.batch_size, args.context_len, device)

    def step():
        with autocast(dtype, device):
            loss = loss_module(batch.clone())["loss_action"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 0.25)
        opt.step()

    actor.train()
    first = _timed(step, device)
    for _ in range(args.warmup):
        step()
    times = [_timed(step, device) for _ in range(args.steps)]

    ev = _batch(args.eval_batch, args.context_len, device, seed=1)

    def call():
        with torch.no_grad(), autocast(dtype, device):
            actor(ev.clone())

    actor.eval()
    eval_first = _timed(call, device)
    for _ in range(args.warmup):
        call()
    eval_times = [_timed(call, device) for _ in range(args.eval_calls)]
    actor.train()
    times.sort(), eval_times.sort()
    return {"compiled": compiled, "compile": dict(info), "first_step_s": first, "step_s_median": times[len(times) // 2],
            "step_s_min": times[0], "step_s_all": times, "eval_first_call_s": eval_first,
            "eval_call_s_median": eval_times[len(eval_times) // 2], "eval_call_s_min": eval_times[0]}


def differences(args, precision: str) -> dict:
    """Compiled vs eager loss and gradients, same weights and batch, dropout off (eval mode)."""
    from torchrl_lamo import LaMoLoss
    from torchrl_lamo.utils import compile_policy
    from torchrl_lamo.utils import autocast

    device, dtype = torch.device(args.device), C.precision_dtype(precision)
    batch = _batch(args.batch_size, args.context_len, device)
    out = {}
    for name, comp in (("eager", False), ("compiled", True)):
        actor = _actor(args, dropout=0.0).eval()
        if comp:
            compile_policy(actor, mode=args.mode, backend=args.backend)
        with autocast(dtype, device):
            loss = LaMoLoss(actor, lm_weight=0.0)(batch.clone())["loss_action"]
        loss.backward()
        out[name] = (loss.detach().float(), {n: p.grad.float() for n, p in actor.named_parameters()
                                             if p.grad is not None})
    (le, ge), (lc, gc) = out["eager"], out["compiled"]
    rel = {n: float((gc[n] - ge[n]).norm() / ge[n].norm().clamp_min(1e-30)) for n in ge}
    worst = max(rel, key=rel.get)
    return {"loss_eager": float(le), "loss_compiled": float(lc), "loss_abs_diff": float((lc - le).abs()),
            "loss_rel_diff": float((lc - le).abs() / le.abs()), "same_grad_params": set(gc) == set(ge),
            "n_grad_params": len(ge), "grad_rel_l2_diff_max": rel[worst], "grad_rel_l2_diff_max_param": worst,
            "grad_rel_l2_diff_median": sorted(rel.values())[len(rel) // 2]}


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n")[0])
    p.add_argument("--backbone", default="smollm2-135m")
    p.add_argument("--n-layers", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--context-len", type=int, default=10)
    p.add_argument("--eval-batch", type=int, default=10)
    p.add_argument("--steps", type=int, default=8, help="timed steps per row")
    p.add_argument("--eval-calls", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--precision", default=None, help="fp32, bf16 or all (default: fp32, and bf16 where native)")
    p.add_argument("--mode", default="default")
    p.add_argument("--backend", default="inductor")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-diff", action="store_true", help="skip the compiled-vs-eager numerics check")
    p.add_argument("--out", default="benchmarks/results/compile_speed_cpu.json")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    precisions = C.precisions_to_run(args.precision, device)
    res = {"benchmark": "compile_speed", "command": C.command_line(), "machine": C.machine_info(device),
           "inductor_cache_dir": os.environ["TORCHINDUCTOR_CACHE_DIR"],
           "shape": {"backbone": args.backbone, "pretrained": False, "n_layers": args.n_layers, "lora_rank": 16,
                     "batch_size": args.batch_size, "context_len": args.context_len, "eval_batch": args.eval_batch},
           "compile": {"mode": args.mode, "backend": args.backend, "dynamic": False}, "rows": {}}
    for prec in precisions:
        row = {}
        for comp in (False, True):
            r = run_precision(args, prec, comp)
            row["compiled" if comp else "eager"] = r
            print(f"{prec} {'compiled' if comp else 'eager   '}: first step {r['first_step_s']:.2f} s, "
                  f"step {r['step_s_median']:.4f} s (median of {args.steps}), eval call {r['eval_call_s_median']:.4f} s "
                  f"(first {r['eval_first_call_s']:.2f} s)", flush=True)
        e, c = row["eager"], row["compiled"]
        row["speedup_step"] = e["step_s_median"] / c["step_s_median"]
        row["speedup_eval_call"] = e["eval_call_s_median"] / c["eval_call_s_median"]
        row["compile_time_train_s"] = c["first_step_s"] - e["step_s_median"]
        row["compile_time_eval_s"] = c["eval_first_call_s"] - e["eval_call_s_median"]
        row["break_even_steps"] = (row["compile_time_train_s"] / (e["step_s_median"] - c["step_s_median"])
                                   if e["step_s_median"] > c["step_s_median"] else None)
        if not args.no_diff:
            row["numerics"] = differences(args, prec)
            print(f"{prec} numerics: {row['numerics']}", flush=True)
        print(f"{prec}: step speed-up {row['speedup_step']:.2f}x, eval-call speed-up {row['speedup_eval_call']:.2f}x, "
              f"compile {row['compile_time_train_s']:.1f} s (train) + {row['compile_time_eval_s']:.1f} s (eval)",
              flush=True)
        res["rows"][prec] = row
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    C.write_json(Path(args.out), res)
    print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
