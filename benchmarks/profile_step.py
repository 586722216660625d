"""Where the fp32 CPU step goes (issue 26, steps 1-3, measurements only; no library change).

Parts (``--parts``, comma-separated; default all):

profile   torch.profiler (CPU, record_shapes, with_flops, no stack) over ``--*-steps`` steps after
          warm-up, per op (self CPU time) and per module, for
            gpt2   LaMo fp32 training step, GPT-2-small shape (``gpt2``, pretrained=False), B 64, K 20, lambda 0
            smol   the cpu preset's step: SmolLM2-135M (pre-trained GGUF), first 2 blocks, LoRA, B 16, K 10
            eval   the evaluator's batched actor call at the cpu preset's batch: 2 targets x 5 episodes
                   = 10 envs, K 10, eval mode, no grad (the smol actor)
          Scopes (``record_function``) are opened by this script only: around forward / backward / clip /
          optimizer / zero_grad in its own step function, and by forward pre/post hooks on the modules
          (embeddings, each block's norms, attention, MLP, activations, dropouts, the LoRA A/B/dropout,
          the head). Backward ops are attributed to the forward module through the autograd node's
          sequence number. Every op's self time goes into one class (see ``_classify``); the time of a
          step not inside any op is "Python / untraced".
adamw     default vs foreach vs fused AdamW, ``optimizer.step()`` alone on copies of each row's trainable
          parameters (grads set), interleaved; and their parameters after 3 steps vs default's.
compile   the cpu-preset step eager vs ``compile_policy`` (LaMoActor.predict, fullgraph, inductor),
          two copies of the row stepped in turn; graph breaks by ``torch._dynamo.explain``; one
          profiled compiled step, classified like the eager one.
threads   the cpu-preset step and the batched eval call at 1 vs 2 torch threads, interleaved.
eval      one evaluation round at the cpu preset (Evaluator, 2 targets x 5 episodes, K 10): actor time vs
          the gymnasium ``step`` vs TorchRL's env plumbing vs the rest (policy wrapper, transforms, rollout).
merge     LoRA merged into the frozen weights (peft's ``LoraLayer.merge()`` on a copy of the eval actor)
          vs unmerged: batched actor call time interleaved, and the max abs difference of the actions.

Every ratio is from one interleaved run (A, B, A, B, ...), wall and process-CPU time beside each
other (the machine is shared: load average at start and end is recorded).

    python benchmarks/profile_step.py --threads 1 --out benchmarks/results/profile_step_cpu.json
    python benchmarks/profile_step.py --threads 1 --parts profile --targets smol,eval --gpt2-steps 1   # quicker
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile, record_function

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402
import train_speed as T  # noqa: E402  (its synthetic batch, AdamW settings)

OBS_DIM, ACT_DIM = T.OBS_DIM, T.ACT_DIM
MATMUL_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::addbmm", "aten::_mkl_linear",
              "mkldnn::_linear_pointwise", "aten::mkldnn_linear", "aten::_addmm_activation"}
ATTN_OPS = ("scaled_dot_product", "softmax", "flash_attention", "_efficient_attention")
DROPOUT_OPS = ("dropout", "bernoulli")
NORM_OPS = ("layer_norm", "rms_norm", "batch_norm")
ACT_OPS = ("gelu", "silu", "tanh_backward", "relu", "threshold_backward", "sigmoid")
EMBED_OPS = ("aten::embedding", "embedding_dense_backward", "embedding_backward")
COPY_OPS = {"aten::copy_", "aten::_to_copy", "aten::to", "aten::contiguous", "aten::clone", "aten::cat",
            "aten::stack", "aten::repeat_interleave", "aten::index", "aten::index_select", "aten::index_add_",
            "aten::index_put_", "aten::_index_put_impl_", "aten::repeat", "aten::masked_select", "aten::gather",
            "aten::scatter", "aten::scatter_add_", "aten::empty_like", "aten::empty", "aten::empty_strided",
            "aten::zeros", "aten::zeros_like", "aten::ones_like", "aten::fill_", "aten::zero_", "aten::resize_",
            "aten::new_zeros", "aten::new_empty", "aten::new_empty_strided", "aten::full", "aten::ones",
            "aten::constant_pad_nd", "aten::pad", "aten::narrow_copy", "aten::_unsafe_index", "aten::arange",
            "aten::lift_fresh", "aten::item", "aten::_local_scalar_dense", "aten::flip", "aten::tril", "aten::triu"}
VIEW_OPS = {"aten::view", "aten::reshape", "aten::t", "aten::transpose", "aten::permute", "aten::as_strided",
            "aten::unsqueeze", "aten::squeeze", "aten::slice", "aten::select", "aten::split", "aten::chunk",
            "aten::unbind", "aten::_unsafe_view", "aten::flatten", "aten::narrow", "aten::expand",
            "aten::expand_as", "aten::detach", "aten::detach_", "aten::alias", "aten::numpy_T", "aten::matmul",
            "aten::linear", "aten::unflatten", "aten::view_as", "aten::_reshape_alias", "aten::split_with_sizes",
            "aten::unsafe_split", "aten::movedim", "aten::swapaxes", "aten::squeeze_", "aten::unsqueeze_",
            "aten::result_type", "aten::is_nonzero", "aten::dropout", "aten::einsum", "aten::type_as"}

CLASSES = ["matmul (dense GEMMs)", "LoRA extra matmuls", "attention (sdpa/softmax/mask/RoPE)", "dropout masks",
           "LayerNorm/RMSNorm", "GELU/SiLU", "embeddings and heads (non-matmul)", "LoRA elementwise (scale, add)",
           "AdamW (optimizer.step + zero_grad)", "grad-norm clip", "copies/contiguous/casts/allocs",
           "views/dispatch wrappers (linear, matmul, view, t)", "autograd overhead (engine, nodes, AccumulateGrad)",
           "other elementwise (residual add, MSE, mul)", "Python / untraced"]


# --------------------------------------------------------------------------- rows
class Row:
    """A LaMo actor + LaMoLoss(lambda 0) + AdamW (the paper's settings) on a synthetic Hopper batch."""

    def __init__(self, which: str, B: int, K: int, adamw: str = "default", seed: int = 0):
        from torchrl_lamo import LaMoActor, LaMoLoss

        spec = {"gpt2": dict(backbone="gpt2", pretrained=False, n_layers=None),
                "smol": dict(backbone="smollm2-135m", pretrained=True, n_layers=2)}[which]
        self.which, self.spec, self.B, self.K = which, spec, B, K
        torch.manual_seed(seed)
        self.actor = LaMoActor.from_pretrained(spec["backbone"], obs_dim=OBS_DIM, act_dim=ACT_DIM,
                                               pretrained=spec["pretrained"], n_layers=spec["n_layers"],
                                               finetune="lora", mlp_embedding=True, seed=seed)
        self.loss = LaMoLoss(self.actor, lm_weight=0.0)
        self.trainable = [p for p in self.actor.parameters() if p.requires_grad]
        self.opt = T._adamw(self.trainable, adamw)
        self.batch = T._synthetic_batch(B, K, "cpu")
        self.actor.train()

    def count_flops(self) -> tuple[dict, list]:
        bb = self.actor.backbone
        lmcfg = bb.lm.config
        counter = C.ModelFlopCounter(self.actor)
        n_heads = lmcfg.num_attention_heads
        head_dim = getattr(lmcfg, "head_dim", None) or lmcfg.hidden_size // n_heads
        counter.watch_decoder(bb.decoder, bb.num_layers, n_heads * head_dim)
        with counter.active():
            loss = self.loss(self.batch)["loss_action"].float()
        loss.backward()
        self.opt.zero_grad(set_to_none=True)
        out = counter.summary(), counter.gemm_list()
        counter.remove()
        return out

    def step(self):
        with record_function("phase::forward"):
            out = self.loss(self.batch)
            loss = out["loss_action"].float() + out["loss_language"].float()
        with record_function("phase::backward"):
            loss.backward()
        with record_function("phase::clip"):
            torch.nn.utils.clip_grad_norm_(self.trainable, 0.25)
        with record_function("phase::optimizer"):
            self.opt.step()
        with record_function("phase::zero_grad"):
            self.opt.zero_grad(set_to_none=True)
        return loss.detach()


def eval_inputs(B: int, K: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(B, K, 1, generator=g) * 3.6, torch.randn(B, K, OBS_DIM, generator=g),
            torch.rand(B, K, ACT_DIM, generator=g) * 2 - 1, torch.arange(K).repeat(B, 1),
            torch.ones(B, K, dtype=torch.bool))


# --------------------------------------------------------------------------- module scopes
def _module_kind(name: str, m: nn.Module) -> str | None:
    cls = type(m).__name__
    last = name.rsplit(".", 1)[-1]
    if ".lora_A." in name + "." or ".lora_B." in name + "." or name.endswith(("lora_A.default", "lora_B.default")):
        return "lora"
    if ".lora_dropout." in name + ".":
        return "dropout"
    if hasattr(m, "lora_A") and hasattr(m, "merge"):
        return "lora_wrapped"
    if isinstance(m, nn.Dropout):
        return "dropout"
    if "Norm" in cls:
        return "norm"
    if "Rotary" in cls:
        return "attention"
    if cls.endswith("Attention"):
        return "attention"
    if "GELU" in cls or "SiLU" in cls or cls in ("GELUTanh", "NewGELUActivation", "PytorchGELUTanh"):
        return "act"
    if last.startswith("embed_"):
        return "embeddings"
    if last == "action_head":
        return "head"
    if cls.endswith("MLP"):
        return "mlp"
    if isinstance(m, nn.Linear) or (cls == "Conv1D"):
        return "linear"
    if cls.endswith(("Block", "DecoderLayer")):
        return "block"
    return None


class ModuleScopes:
    """Forward pre/post hooks that open a ``record_function("mod::<kind>")`` around each module's forward."""

    def __init__(self, actor: nn.Module):
        self.handles = []
        for name, m in actor.named_modules():
            kind = _module_kind(name, m)
            if kind is None:
                continue
            stack = []

            def pre(mod, args, _k=kind, _s=stack):
                rf = record_function(f"mod::{_k}")
                rf.__enter__()
                _s.append(rf)

            def post(mod, args, out, _s=stack):
                if _s:
                    _s.pop().__exit__(None, None, None)

            self.handles += [m.register_forward_pre_hook(pre), m.register_forward_hook(post)]

    def remove(self):
        for h in self.handles:
            h.remove()


# --------------------------------------------------------------------------- classification
def _scopes_of(e) -> tuple[str | None, str | None]:
    """(innermost mod:: scope, phase::) of an event, by its CPU parents."""
    mod = phase = None
    p = e.cpu_parent
    while p is not None:
        if mod is None and p.name.startswith("mod::"):
            mod = p.name[5:]
        if phase is None and p.name.startswith("phase::"):
            phase = p.name[7:]
        p = p.cpu_parent
    return mod, phase


def _classify(op: str, mod: str | None, phase: str | None) -> str:
    if phase in ("optimizer", "zero_grad"):
        return "AdamW (optimizer.step + zero_grad)"
    if phase == "clip":
        return "grad-norm clip"
    if op in MATMUL_OPS:
        return "LoRA extra matmuls" if mod == "lora" else "matmul (dense GEMMs)"
    if op.startswith("autograd::") or op.endswith(("Backward0", "Backward1")) or "AccumulateGrad" in op \
            or op.startswith("torch::autograd"):
        return "autograd overhead (engine, nodes, AccumulateGrad)"
    low = op.lower()
    if any(s in low for s in ATTN_OPS):
        return "attention (sdpa/softmax/mask/RoPE)"
    if any(s in low for s in DROPOUT_OPS) and op != "aten::dropout":
        return "dropout masks"
    if any(s in low for s in NORM_OPS):
        return "LayerNorm/RMSNorm"
    if any(s in low for s in ACT_OPS):
        return "GELU/SiLU"
    if any(s in op for s in EMBED_OPS):
        return "embeddings and heads (non-matmul)"
    if op in COPY_OPS:
        return "copies/contiguous/casts/allocs"
    if op in VIEW_OPS:
        return "views/dispatch wrappers (linear, matmul, view, t)"
    by_mod = {"dropout": "dropout masks", "norm": "LayerNorm/RMSNorm", "act": "GELU/SiLU",
              "attention": "attention (sdpa/softmax/mask/RoPE)", "embeddings": "embeddings and heads (non-matmul)",
              "head": "embeddings and heads (non-matmul)", "lora": "LoRA elementwise (scale, add)",
              "lora_wrapped": "LoRA elementwise (scale, add)"}
    if mod in by_mod:
        return by_mod[mod]
    if mod is None and phase == "forward":  # decoder-level glue outside the blocks: mask building, RoPE tables
        if op in ("aten::where", "aten::masked_fill", "aten::logical_and", "aten::__and__", "aten::bitwise_and",
                  "aten::le", "aten::lt", "aten::ge", "aten::gt", "aten::eq", "aten::any", "aten::all"):
            return "attention (sdpa/softmax/mask/RoPE)"
    return "other elementwise (residual add, MSE, mul)"


def analyse(prof, span_name: str, wall_s: list[float], cpu_s: list[float]) -> dict:
    """Per-op table, per-class and per-module split of the profiled spans named ``span_name``."""
    events = prof.events()
    # forward op seq number -> its module scope (for the backward attribution)
    seq_mod: dict[int, str | None] = {}
    scope_cache = {}
    for e in events:
        if e.name.startswith(("mod::", "phase::")) or e.name == span_name:
            continue
        mod, phase = _scopes_of(e)
        scope_cache[id(e)] = (mod, phase)
        if phase in ("forward", None) and e.sequence_nr is not None and e.sequence_nr >= 0 and mod is not None:
            seq_mod.setdefault(e.sequence_nr, mod)
    spans = [e for e in events if e.name == span_name]
    span_us = sum(e.cpu_time_total for e in spans)
    cls_us = defaultdict(float)
    mod_us = defaultdict(float)
    op_us = defaultdict(float)
    phase_us = defaultdict(float)
    flops_mm, mm_us = 0.0, 0.0
    for e in events:
        if id(e) not in scope_cache:
            continue
        mod, phase = scope_cache[id(e)]
        if phase == "backward":
            # the autograd node this op runs under
            p, node = e, None
            while p is not None:
                if p.name.startswith("autograd::engine::evaluate_function"):
                    node = p
                    break
                p = p.cpu_parent
            if node is not None and node.sequence_nr is not None:
                mod = seq_mod.get(node.sequence_nr, mod)
        if not any(s.time_range.start <= e.time_range.start <= s.time_range.end for s in spans):
            continue
        us = e.self_cpu_time_total
        c = _classify(e.name, mod, phase)
        cls_us[c] += us
        key = f"{phase or 'call'}/{mod or 'glue'}"
        mod_us[key] += us
        op_us[(e.name, c)] += us
        phase_us[phase or "call"] += us
        if e.name in MATMUL_OPS:
            flops_mm += float(e.flops or 0)
            mm_us += us
    traced = sum(cls_us.values())
    cls_us["Python / untraced"] = max(0.0, span_us - traced)
    total = span_us or 1.0
    ops = sorted(op_us.items(), key=lambda kv: -kv[1])
    return {
        "profiled_span_s": span_us / 1e6,
        "profiled_spans": len(spans),
        "unprofiled_wall_s_median": statistics.median(wall_s) if wall_s else None,
        "unprofiled_cpu_s_median": statistics.median(cpu_s) if cpu_s else None,
        "classes": {c: {"s": cls_us.get(c, 0.0) / 1e6 / max(1, len(spans)), "share": cls_us.get(c, 0.0) / total}
                    for c in CLASSES},
        "phases": {k: v / total for k, v in sorted(phase_us.items(), key=lambda kv: -kv[1])},
        "modules": {k: v / total for k, v in sorted(mod_us.items(), key=lambda kv: -kv[1])[:30]},
        "ops": [{"op": k[0], "self_s_per_span": v / 1e6 / max(1, len(spans)), "share": v / total, "class": k[1]}
                for k, v in ops[:40]],
        "matmul_kernel_flops": flops_mm / max(1, len(spans)),
        "matmul_kernel_rate": flops_mm / (mm_us / 1e6) if mm_us else None,
    }


def _prof():
    return profile(activities=[ProfilerActivity.CPU], record_shapes=True, with_flops=True, with_stack=False)


def _timed(fn, n: int):
    wall, cpu = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return wall, cpu


def profile_train(row: Row, steps: int, warmup: int, timed: int, peak_seconds: float, tag: str) -> dict:
    load0 = os.getloadavg()
    model_flop, gemms = row.count_flops()
    for _ in range(warmup):
        row.step()
    wall, cpu = _timed(row.step, timed)
    peak = C.matmul_peak(torch.device("cpu"), precision="fp32", gemms=gemms, seconds=peak_seconds)
    scopes = ModuleScopes(row.actor)
    try:
        with _prof() as prof:
            for _ in range(steps):
                with record_function("span::step"):
                    row.step()
    finally:
        scopes.remove()
    res = analyse(prof, "span::step", wall, cpu)
    step_s = statistics.median(wall)
    step_cpu = statistics.median(cpu)
    res.update({
        "what": tag, "batch": row.B, "context_len": row.K, "backbone": row.spec,
        "params": row.actor.parameter_counts(), "model_flop_per_step": model_flop,
        "matmul_peak_fp32": {k: v for k, v in peak.items() if k != "top_gemms"},
        "achieved_model_flops_wall": model_flop["total"] / step_s,
        "achieved_model_flops_per_cpu_s": model_flop["total"] / step_cpu,
        "fraction_of_peak_wall": model_flop["total"] / step_s / peak["peak_flops"],
        "fraction_of_peak_cpu_time": model_flop["total"] / step_cpu / peak["peak_flops_per_cpu_s"],
        "matmul_kernel_fraction_of_peak": (res["matmul_kernel_rate"] or 0) / peak["peak_flops"],
        "unprofiled_wall_s": wall, "unprofiled_cpu_s": cpu,
        "profiled_steps": steps, "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
        "op_table": prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=60),
    })
    return res


def _forward_flop(actor, B, K):
    bb = actor.backbone
    lmcfg = bb.lm.config
    counter = C.ModelFlopCounter(actor)
    n_heads = lmcfg.num_attention_heads
    head_dim = getattr(lmcfg, "head_dim", None) or lmcfg.hidden_size // n_heads
    counter.watch_decoder(bb.decoder, bb.num_layers, n_heads * head_dim)
    with torch.no_grad(), counter.active():
        actor.predict(*eval_inputs(B, K))
    counter.remove()
    return counter.summary(), counter.gemm_list()


def profile_eval(actor, B: int, K: int, calls: int, timed: int, peak_seconds: float) -> dict:
    load0 = os.getloadavg()
    actor.eval()
    x = eval_inputs(B, K)
    flop, gemms = _forward_flop(actor, B, K)

    def call():
        with torch.no_grad(), record_function("span::call"):
            actor.predict(*x)

    for _ in range(3):
        call()
    wall, cpu = _timed(call, timed)
    peak = C.matmul_peak(torch.device("cpu"), precision="fp32", gemms=gemms, seconds=peak_seconds)
    scopes = ModuleScopes(actor)
    try:
        with _prof() as prof:
            for _ in range(calls):
                call()
    finally:
        scopes.remove()
    res = analyse(prof, "span::call", wall, cpu)
    s, c = statistics.median(wall), statistics.median(cpu)
    res.update({
        "what": f"batched actor call, {B} envs x K {K}, eval mode, no grad", "batch": B, "context_len": K,
        "model_flop_per_call": flop, "matmul_peak_fp32": {k: v for k, v in peak.items() if k != "top_gemms"},
        "achieved_model_flops_wall": flop["total"] / s, "achieved_model_flops_per_cpu_s": flop["total"] / c,
        "fraction_of_peak_wall": flop["total"] / s / peak["peak_flops"],
        "fraction_of_peak_cpu_time": flop["total"] / c / peak["peak_flops_per_cpu_s"],
        "matmul_kernel_fraction_of_peak": (res["matmul_kernel_rate"] or 0) / peak["peak_flops"],
        "unprofiled_wall_s": wall, "unprofiled_cpu_s": cpu, "profiled_calls": calls,
        "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
        "op_table": prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=60),
    })
    actor.train()
    return res


# --------------------------------------------------------------------------- part 2: ratios
def _interleave(fns: dict, reps: int) -> dict:
    t = {k: {"wall": [], "cpu": []} for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            t[k]["wall"].append(time.perf_counter() - t0)
            t[k]["cpu"].append(time.process_time() - c0)
    return {k: {"wall_s_median": statistics.median(v["wall"]), "cpu_s_median": statistics.median(v["cpu"]),
                "wall_s": v["wall"], "cpu_s": v["cpu"]} for k, v in t.items()}


def _ratios(times: dict, base: str) -> dict:
    b = times[base]
    return {k: {"speedup_wall": b["wall_s_median"] / v["wall_s_median"],
                "speedup_cpu": b["cpu_s_median"] / v["cpu_s_median"]} for k, v in times.items() if k != base}


def adamw_part(row: Row, reps: int) -> dict:
    src = [p.detach().clone() for p in row.trainable]
    g = torch.Generator().manual_seed(0)
    grads = [torch.randn(p.shape, generator=g) * 1e-3 for p in src]
    sets, opts = {}, {}
    for impl in ("default", "foreach", "fused"):
        ps = [p.clone().requires_grad_(True) for p in src]
        for p, gr in zip(ps, grads):
            p.grad = gr.clone()
        sets[impl] = ps
        opts[impl] = T._adamw(ps, impl)
    for _ in range(3):  # state, and the exactness check: 3 identical steps from the same start
        for o in opts.values():
            o.step()
    diff = {impl: max(float((a - b).detach().abs().max()) for a, b in zip(sets["default"], sets[impl])) for impl in sets}
    times = _interleave({impl: o.step for impl, o in opts.items()}, reps)
    return {"n_params": sum(p.numel() for p in src), "n_tensors": len(src), "times": times,
            "vs_default": _ratios(times, "default"), "max_abs_param_diff_after_3_steps_vs_default": diff}


def _explain(actor, B, K, train=True) -> dict:
    import torch._dynamo

    torch._dynamo.reset()
    fn = type(actor).predict.__get__(actor)
    x = eval_inputs(B, K)
    actor.train(train)
    ex = torch._dynamo.explain(fn)(*x)
    torch._dynamo.reset()
    return {"graph_count": ex.graph_count, "graph_break_count": ex.graph_break_count, "op_count": ex.op_count,
            "break_reasons": [str(getattr(r, "reason", r))[:300] for r in ex.break_reasons][:10]}


def compile_part(B, K, reps: int, profile_steps: int, explain_gpt2: bool) -> dict:
    from torchrl_lamo.utils import compile_policy

    out = {"explain_smol_train": _explain(Row("smol", B, K).actor, B, K, True)}
    if explain_gpt2:
        out["explain_gpt2_train"] = _explain(Row("gpt2", 4, 20).actor, 4, 20, True)
    eager, comp = Row("smol", B, K), Row("smol", B, K)
    info = compile_policy(comp.actor, mode="default", backend="inductor")
    eager.step()
    t0 = time.perf_counter()
    comp.step()
    out["first_compiled_step_s"] = time.perf_counter() - t0
    comp.step()
    eager.step()
    out["info"] = dict(info)
    times = _interleave({"eager": eager.step, "compiled": comp.step}, reps)
    out["times"] = times
    out["compiled_vs_eager"] = _ratios(times, "eager")["compiled"]
    with _prof() as prof:
        for _ in range(profile_steps):
            with record_function("span::step"):
                comp.step()
    a = analyse(prof, "span::step", times["compiled"]["wall_s"], times["compiled"]["cpu_s"])
    a["op_table"] = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=60)
    out["compiled_profile"] = a
    # losses of the two copies on the same batch after the same steps (dropout RNG differs: inductor's stream)
    return out


def threads_part(row: Row, actor_eval, B_eval, K_eval, reps: int) -> dict:
    x = eval_inputs(B_eval, K_eval)

    def with_threads(n, fn):
        def f():
            torch.set_num_threads(n)
            fn()
        return f

    def ev():
        with torch.no_grad():
            actor_eval.predict(*x)

    actor_eval.eval()
    base = torch.get_num_threads()
    train = _interleave({"1": with_threads(1, row.step), "2": with_threads(2, row.step)}, reps)
    evals = _interleave({"1": with_threads(1, ev), "2": with_threads(2, ev)}, reps * 5)
    torch.set_num_threads(base)
    actor_eval.train()
    return {"train_step": train, "train_2_vs_1": _ratios(train, "1")["2"], "eval_call": evals,
            "eval_2_vs_1": _ratios(evals, "1")["2"]}


def eval_round_part(actor, episodes: int, K: int, max_steps: int) -> dict:
    from torchrl.envs import SerialEnv

    from torchrl_lamo.evaluation import Evaluator, episode_seeds
    from torchrl_lamo.evaluation import evaluator as evmod

    acc = defaultdict(float)
    cnt = defaultdict(int)
    inner_predict = actor.predict

    def timed_predict(*a, **k):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = inner_predict(*a, **k)
        acc["model_wall"] += time.perf_counter() - t0
        acc["model_cpu"] += time.thread_time() - c0
        cnt["calls"] += 1
        return out

    orig_gym_step = evmod.SeededReset.step
    orig_serial_step = SerialEnv._step

    def gym_step(self, action):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = orig_gym_step(self, action)
        acc["gym_wall"] += time.perf_counter() - t0
        acc["gym_cpu"] += time.thread_time() - c0
        cnt["gym_steps"] += 1
        return out

    def serial_step(self, td):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = orig_serial_step(self, td)
        acc["serial_wall"] += time.perf_counter() - t0
        acc["serial_cpu"] += time.thread_time() - c0
        return out

    ev = Evaluator("hopper", targets="paper-ends", episodes=episodes, context_len=K, max_episode_steps=max_steps,
                   seed=0)
    seeds = episode_seeds(0, 0, episodes)
    ev._seed_table[:] = [int(s) for s in seeds] * len(ev.targets)
    _, env = ev._policy_and_env(actor)
    env.reset()
    ev.evaluate(actor, round_index=0, seeds=seeds)  # warm-up round (untimed)
    actor.predict = timed_predict
    evmod.SeededReset.step = gym_step
    SerialEnv._step = serial_step
    try:
        acc.clear()
        cnt.clear()
        load0 = os.getloadavg()
        t0, c0 = time.perf_counter(), time.thread_time()
        res = ev.evaluate(actor, round_index=0, seeds=seeds)
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    finally:
        del actor.predict
        evmod.SeededReset.step = orig_gym_step
        SerialEnv._step = orig_serial_step
        ev.close()
    lengths = [e["length"] for r in res for e in r["episodes"]]
    plumbing_w = acc["serial_wall"] - acc["gym_wall"]
    plumbing_c = acc["serial_cpu"] - acc["gym_cpu"]
    rest_w = wall - acc["model_wall"] - acc["serial_wall"]
    rest_c = cpu - acc["model_cpu"] - acc["serial_cpu"]
    return {
        "targets": ev.targets, "episodes_per_target": episodes, "n_envs": ev.n_envs, "context_len": K,
        "max_episode_steps": max_steps, "episode_lengths": lengths, "env_steps": sum(lengths),
        "actor_calls": cnt["calls"], "gym_steps": cnt["gym_steps"], "round_wall_s": wall, "round_cpu_s": cpu,
        "wall": {"model": acc["model_wall"], "gym_step": acc["gym_wall"], "torchrl_env_plumbing": plumbing_w,
                 "policy_wrapper_transforms_rollout": rest_w},
        "cpu": {"model": acc["model_cpu"], "gym_step": acc["gym_cpu"], "torchrl_env_plumbing": plumbing_c,
                "policy_wrapper_transforms_rollout": rest_c},
        "share_wall": {k: v / wall for k, v in {"model": acc["model_wall"], "gym_step": acc["gym_wall"],
                                                 "torchrl_env_plumbing": plumbing_w,
                                                 "policy_wrapper_transforms_rollout": rest_w}.items()},
        "per_actor_call_s": acc["model_wall"] / max(1, cnt["calls"]),
        "per_env_step_s_overhead": (plumbing_w + rest_w) / max(1, cnt["calls"]),
        "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
    }


def merge_part(actor, B, K, reps: int) -> dict:
    actor.eval()
    merged = copy.deepcopy(actor)
    # trainable LoRA weights are zero-B at init: give the adapters non-zero values so the merge is a real change
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for (n, p), (n2, p2) in zip(actor.named_parameters(), merged.named_parameters()):
            if "lora_B" in n:
                v = torch.randn(p.shape, generator=g) * 0.02
                p.copy_(v)
                p2.copy_(v)
    n_merged = 0
    for m in merged.modules():
        if hasattr(m, "lora_A") and hasattr(m, "merge"):
            m.merge()
            n_merged += 1
    merged.eval()
    x = eval_inputs(B, K)
    with torch.no_grad():
        a, b = actor.predict(*x), merged.predict(*x)
    diff = float((a - b).abs().max())

    def run(m):
        def f():
            with torch.no_grad():
                m.predict(*x)
        return f

    for _ in range(3):
        run(actor)()
        run(merged)()
    times = _interleave({"unmerged": run(actor), "merged": run(merged)}, reps)
    actor.train()
    return {"batch": B, "context_len": K, "lora_layers_merged": n_merged, "max_abs_action_diff": diff,
            "max_abs_action": float(a.abs().max()), "times": times,
            "merged_vs_unmerged": _ratios(times, "unmerged")["merged"]}


# --------------------------------------------------------------------------- output
def _pct(x):
    return f"{100 * x:.1f}%"


def write_markdown(r: dict, path: Path) -> None:
    m = r["machine"]
    L = [f"# Profile of the fp32 CPU step ({m['date_utc']})", "",
         f"Command: `{r['command']}`", "",
         f"CPU: {m['cpu_model']} ({m['cpu_cores']} cores; `lscpu` flags include AVX-512 F/BW/VL/VNNI and "
         f"**avx512_bf16** -- not AVX2-only as issue 26 assumed; no AMX), torch {m['versions'].get('torch')}, "
         f"torch threads {r['threads']} (the other core runs a test suite), load average at start "
         f"{', '.join(f'{x:.2f}' for x in m['loadavg_start'])}, at end {', '.join(f'{x:.2f}' for x in r['loadavg_end'])}. "
         "Times: wall and thread/process CPU time; ratios from interleaved runs (A, B, A, B, ...).", ""]
    prof = r.get("profile", {})
    if prof:
        keys = list(prof)
        L += ["## Where the step goes (share of the profiled step, self CPU time per class)", "",
              "| class | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        for c in CLASSES:
            L.append(f"| {c} | " + " | ".join(_pct(prof[k]["classes"][c]["share"]) for k in keys) + " |")
        L.append("| **non-matmul total** | " + " | ".join(
            _pct(1 - prof[k]["classes"]["matmul (dense GEMMs)"]["share"]) for k in keys) + " |")
        L += ["", "| figure | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        rows = [
            ("what", lambda p: p["what"]),
            ("unprofiled s/step (wall, median)", lambda p: f"{p['unprofiled_wall_s_median']:.3f}"),
            ("unprofiled CPU s/step (thread time)", lambda p: f"{p['unprofiled_cpu_s_median']:.3f}"),
            ("profiled s/step (with scopes)", lambda p: f"{p['profiled_span_s'] / max(1, p['profiled_spans']):.3f}"),
            ("model FLOP", lambda p: C.fmt_flops(p.get("model_flop_per_step", p.get("model_flop_per_call", {})).get("total"))),
            ("fp32 matmul peak (own GEMMs), wall / per CPU-s",
             lambda p: f"{p['matmul_peak_fp32']['peak_flops'] / 1e9:.1f} / {p['matmul_peak_fp32']['peak_flops_per_cpu_s'] / 1e9:.1f} GFLOP/s"),
            ("achieved model GFLOP/s, wall / per CPU-s",
             lambda p: f"{p['achieved_model_flops_wall'] / 1e9:.1f} / {p['achieved_model_flops_per_cpu_s'] / 1e9:.1f}"),
            ("fraction of peak, wall / per CPU-s",
             lambda p: f"{_pct(p['fraction_of_peak_wall'])} / {_pct(p['fraction_of_peak_cpu_time'])}"),
            ("rate inside the matmul kernels (profiler FLOP / their self time) vs peak",
             lambda p: f"{(p['matmul_kernel_rate'] or 0) / 1e9:.1f} GFLOP/s ({_pct(p['matmul_kernel_fraction_of_peak'])})"),
            ("load before / after", lambda p: f"{p['loadavg_before'][0]:.2f} / {p['loadavg_after'][0]:.2f}"),
        ]
        for name, f in rows:
            L.append(f"| {name} | " + " | ".join(str(f(prof[k])) for k in keys) + " |")
        for k in keys:
            p = prof[k]
            L += ["", f"### {k}: phases and modules (share of the profiled span)", "",
                  "phases: " + ", ".join(f"{n} {_pct(v)}" for n, v in p["phases"].items()), "",
                  "| phase/module scope | share |", "|---|---|"]
            L += [f"| {n} | {_pct(v)} |" for n, v in list(p["modules"].items())[:16]]
            L += ["", "| op (self CPU) | class | share | s per step |", "|---|---|---|---|"]
            L += [f"| `{o['op']}` | {o['class']} | {_pct(o['share'])} | {o['self_s_per_span']:.4f} |" for o in p["ops"][:20]]
    a = r.get("adamw")
    if a:
        L += ["", "## AdamW: default (per-parameter loop) vs foreach vs fused, `optimizer.step()` alone, interleaved", "",
              "| row | params (tensors) | default s | foreach (x) wall / CPU | fused (x) wall / CPU | max abs param diff after 3 steps (foreach, fused) |",
              "|---|---|---|---|---|---|"]
        for k, v in a.items():
            t, rr, d = v["times"], v["vs_default"], v["max_abs_param_diff_after_3_steps_vs_default"]
            L.append(f"| {k} | {v['n_params']:,} ({v['n_tensors']}) | {t['default']['wall_s_median'] * 1e3:.2f} ms | "
                     f"{rr['foreach']['speedup_wall']:.2f}x / {rr['foreach']['speedup_cpu']:.2f}x | "
                     f"{rr['fused']['speedup_wall']:.2f}x / {rr['fused']['speedup_cpu']:.2f}x | {d['foreach']:.2g}, {d['fused']:.2g} |")
    c = r.get("compile")
    if c:
        cv = c["compiled_vs_eager"]
        L += ["", "## torch.compile (inductor, `compile_policy`: LaMoActor.predict fullgraph) vs eager, cpu-preset step, fp32", "",
              f"- eager {c['times']['eager']['wall_s_median']:.3f} s/step, compiled {c['times']['compiled']['wall_s_median']:.3f} s/step: "
              f"compiled is **{cv['speedup_wall']:.2f}x** wall, {cv['speedup_cpu']:.2f}x CPU time (>1 = faster); first compiled step "
              f"{c['first_compiled_step_s']:.1f} s; target {c['info'].get('target')}, fallback {c['info'].get('fallback_reason')}.",
              f"- `torch._dynamo.explain` of `predict` (train mode): smol {c['explain_smol_train']['graph_count']} graph(s), "
              f"{c['explain_smol_train']['graph_break_count']} break(s) {c['explain_smol_train']['break_reasons']}"
              + (f"; GPT-2: {c['explain_gpt2_train']['graph_count']} graph(s), {c['explain_gpt2_train']['graph_break_count']} break(s) "
                 f"{c['explain_gpt2_train']['break_reasons']}" if "explain_gpt2_train" in c else ""), "",
              "| class | eager | compiled |", "|---|---|---|"]
        cp = c["compiled_profile"]["classes"]
        ep = prof.get("smol", {}).get("classes", {})
        for cl in CLASSES:
            L.append(f"| {cl} | {_pct(ep[cl]['share']) if ep else '-'} | {_pct(cp[cl]['share'])} |")
        L += ["", "Compiled step, top ops (self CPU):", "", "| op | share |", "|---|---|"]
        L += [f"| `{o['op'][:80]}` | {_pct(o['share'])} |" for o in c["compiled_profile"]["ops"][:12]]
    th = r.get("threads_1_vs_2")
    if th:
        L += ["", "## Threads 1 vs 2 (interleaved; the other core is busy with a test suite)", "",
              f"- cpu-preset train step: 1 thread {th['train_step']['1']['wall_s_median']:.3f} s, 2 threads "
              f"{th['train_step']['2']['wall_s_median']:.3f} s: 2 threads {th['train_2_vs_1']['speedup_wall']:.2f}x wall, "
              f"{th['train_2_vs_1']['speedup_cpu']:.2f}x process CPU time",
              f"- batched eval call: 1 thread {th['eval_call']['1']['wall_s_median'] * 1e3:.1f} ms, 2 threads "
              f"{th['eval_call']['2']['wall_s_median'] * 1e3:.1f} ms: {th['eval_2_vs_1']['speedup_wall']:.2f}x wall, "
              f"{th['eval_2_vs_1']['speedup_cpu']:.2f}x CPU"]
    e = r.get("eval_round")
    if e:
        L += ["", f"## One evaluation round at the cpu preset ({e['n_envs']} envs, K {e['context_len']}, cap {e['max_episode_steps']} steps)", "",
              f"{e['env_steps']} env steps, {e['actor_calls']} actor calls, round {e['round_wall_s']:.2f} s wall / {e['round_cpu_s']:.2f} s CPU.", "",
              "| part | wall s | share | CPU s |", "|---|---|---|---|"]
        for k in ("model", "gym_step", "torchrl_env_plumbing", "policy_wrapper_transforms_rollout"):
            L.append(f"| {k} | {e['wall'][k]:.3f} | {_pct(e['share_wall'][k])} | {e['cpu'][k]:.3f} |")
        L += ["", f"Per actor call: {e['per_actor_call_s'] * 1e3:.1f} ms model, {e['per_env_step_s_overhead'] * 1e3:.1f} ms "
              "env plumbing + wrapper/transforms/rollout (gym step excluded)."]
    mg = r.get("merge")
    if mg:
        L += ["", "## LoRA merged into the frozen weights for evaluation (batched actor call)", ""]
        for k, v in mg.items():
            mv = v["merged_vs_unmerged"]
            L.append(f"- {k} (B {v['batch']}, K {v['context_len']}, {v['lora_layers_merged']} LoRA layers): unmerged "
                     f"{v['times']['unmerged']['wall_s_median'] * 1e3:.1f} ms, merged {v['times']['merged']['wall_s_median'] * 1e3:.1f} ms: "
                     f"**{mv['speedup_wall']:.2f}x** wall, {mv['speedup_cpu']:.2f}x CPU; max |action diff| {v['max_abs_action_diff']:.2g} "
                     f"(actions up to {v['max_abs_action']:.2g})")
    path.write_text("\n".join(L) + "\n")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", default="profile,adamw,compile,threads,eval,merge")
    p.add_argument("--targets", default="gpt2,smol,eval", help="profile targets")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--gpt2-steps", type=int, default=2, help="profiled GPT-2-shape steps")
    p.add_argument("--gpt2-timed", type=int, default=2, help="unprofiled timed GPT-2-shape steps")
    p.add_argument("--smol-steps", type=int, default=5)
    p.add_argument("--eval-calls", type=int, default=20)
    p.add_argument("--reps", type=int, default=10, help="interleaved repetitions of the ratio parts")
    p.add_argument("--peak-seconds", type=float, default=2.0)
    p.add_argument("--eval-max-steps", type=int, default=1000)
    p.add_argument("--explain-gpt2", action="store_true", help="also dynamo-explain the GPT-2-shape predict")
    p.add_argument("--out", default=str(C.RESULTS / "profile_step_cpu.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    parts = set(args.parts.split(","))
    targets = args.targets.split(",")
    dev = torch.device("cpu")
    r = {"benchmark": "profile_step", "command": C.command_line(), "args": vars(args), "machine": C.machine_info(dev),
         "threads": torch.get_num_threads()}
    out = Path(args.out)

    def save():
        r["loadavg_end"] = list(os.getloadavg())
        C.write_json(out, r)
        write_markdown(r, out.with_suffix(".md"))

    smol = Row("smol", 16, 10)
    eval_actor = copy.deepcopy(smol.actor)
    if "profile" in parts:
        r["profile"] = {}
        if "gpt2" in targets:
            g = Row("gpt2", 64, 20)
            r["profile"]["gpt2"] = profile_train(g, args.gpt2_steps, 1, args.gpt2_timed, args.peak_seconds,
                                                 "LaMo fp32 train step, GPT-2-small shape, B 64, K 20, lambda 0")
            if "adamw" in parts:
                r.setdefault("adamw", {})["gpt2"] = adamw_part(g, args.reps)
            del g
            save()
        if "smol" in targets:
            r["profile"]["smol"] = profile_train(smol, args.smol_steps, 2, args.reps, args.peak_seconds,
                                                 "cpu preset train step: SmolLM2-135M 2 blocks, B 16, K 10, lambda 0")
            save()
        if "eval" in targets:
            r["profile"]["eval"] = profile_eval(eval_actor, 10, 10, args.eval_calls, args.reps * 3, args.peak_seconds)
            save()
    if "adamw" in parts:
        r.setdefault("adamw", {})["smol"] = adamw_part(smol, args.reps * 3)
        save()
    if "merge" in parts:
        r["merge"] = {"cpu-preset actor (SmolLM2 2 blocks)": merge_part(copy.deepcopy(eval_actor), 10, 10, args.reps * 3)}
        save()
    if "threads" in parts:
        r["threads_1_vs_2"] = threads_part(smol, eval_actor, 10, 10, args.reps)
        torch.set_num_threads(args.threads)
        save()
    if "eval" in parts:
        r["eval_round"] = eval_round_part(eval_actor, 5, 10, args.eval_max_steps)
        save()
    if "compile" in parts:
        r["compile"] = compile_part(16, 10, args.reps, 2, args.explain_gpt2)
        save()
    save()
    print(f"[profile_step] wrote {out} and {out.with_suffix('.md')}")
    return r


if __name__ == "__main__":
    main()
