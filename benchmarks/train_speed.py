"""Training speed of LaMo and its baselines: steps/s, samples/s, peak memory and
model FLOP/s as a fraction of the dense-matmul peak measured in the same run.

Rows (``--rows``, comma-separated, default: all but ``lamo-smollm2-lm``):

=================  ===========================================================================
lamo-gpt2-lm       LaMo, GPT-2-small shape (random init: no GPT-2 weights offline; same FLOP),
                   LoRA, MLP embeddings, language term lambda=0.1 on a [2, 1024] token batch
lamo-gpt2          the same without the language term (lambda=0: no language forward at all)
lamo-smollm2       LaMo on the pre-trained SmolLM2-135M (30 blocks, width 576), lambda=0
lamo-smollm2-lm    the same with the language term (lambda=0.1, [2, 1024] tokens)
lamo-smollm2-shape SmolLM2-135M's architecture with random weights (no GGUF file needed: the GPU
                   machine cannot receive it), lambda=0; the same FLOP as lamo-smollm2
lamo-smollm2-shape-lm  the same with the language term
dt-paper           the paper's DT: 3-layer width-128 GPT-2, full finetune, linear embeddings
torchrl-dt         TorchRL's DTActor at its example's size (width 128, 3 blocks, 1 head, MLP 512,
                   ReLU; TorchRL's sota-implementations config and ``examples/offline_dt.py``)
                   in a ProbabilisticActor with a TanhDelta head, + DTLoss (l2)
torchrl-dt-default the same at ``DecisionTransformer.DTConfig()``'s defaults (256, 4 blocks, 4 heads, 1024)
=================  ===========================================================================

Every row trains on the same synthetic batch (Hopper sizes: obs 11, act 3; B x K
segments with some left padding). Data sampling is not timed (the segment sampler
has its own benchmark in the datasets issue). A step = zero_grad, forward, backward,
global grad-norm clip 0.25 and AdamW (lr 1e-4, wd 1e-5, eps 1e-6), as in the paper.

Each row runs in its own subprocess (clean peak-RSS per row), measures the matmul
peaks right before and after its timed steps, and is reported also as a ratio to the
reference row (``--reference``) of the same run. FLOP conventions: see ``benchmarks/_common.py``.

Precision (``--precision``): by default, on a CPU with native bf16 (AMX-BF16 or
AVX512-BF16) every row runs **both** fp32 and bf16 autocast in the same worker, their
timed steps interleaved (fp32, bf16, fp32, bf16, ...) so both see the same load, and each
is reported against the matmul peak *of its own precision*, measured on the row's own
GEMM shapes (``--peak-shapes model``) right beside it. Without native bf16 the CPU runs
fp32 only; CUDA runs bf16 autocast only (the former default). ``--precision
auto|fp32|bf16`` runs that one precision (``bf16`` where it is not native: an error).
Master weights, gradients and AdamW stay fp32; the loss terms are ``.float()``-ed.
In the JSON, ``by_precision`` holds each precision's figures; the row's top-level timing
fields repeat the first precision's (fp32 when both run), as older readers expect.
Wherever bf16 runs, LaMo rows with a frozen LM (LoRA / frozen) also run ``bf16-stored``: a
second copy of the row (same seed and weights) whose frozen LM matmul weights are stored in
bf16 once (``LaMoActor.cast_frozen_``, what ``examples/offline_lamo.py`` does in bf16),
interleaved with the others (fp32, bf16, bf16-stored, fp32, ...), against the bf16 peak;
``--stored-bf16 only`` runs it instead of bf16, ``off`` leaves it out. ``bf16_stored`` in the JSON holds its ratios.

    python benchmarks/train_speed.py                        # CPU, default rows, fp32 + bf16, ~10-14 min
    python benchmarks/train_speed.py --device cuda --steps 20 --warmup 3
    python benchmarks/train_speed.py --tiny --steps 1 --in-process --out /tmp/t.json  # seconds
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from torchrl_lamo.utils import PRECISION_CHOICES, autocast  # noqa: E402

ALL_ROWS = ["lamo-gpt2-lm", "lamo-gpt2", "lamo-smollm2", "lamo-smollm2-lm", "lamo-smollm2-shape",
            "lamo-smollm2-shape-lm", "dt-paper", "torchrl-dt", "torchrl-dt-default"]
DEFAULT_ROWS = ["lamo-gpt2-lm", "lamo-gpt2", "lamo-smollm2", "dt-paper", "torchrl-dt"]
OBS_DIM, ACT_DIM = 11, 3  # Hopper


# --------------------------------------------------------------------------- rows
def _row_spec(name: str, tiny: bool) -> dict:
    gpt2 = "gpt2-tiny" if tiny else "gpt2"
    smol = "llama-tiny" if tiny else "smollm2-135m"
    shape = "llama-tiny" if tiny else None  # the SmolLM2 config directory, made only when asked for
    if not tiny and name.startswith("lamo-smollm2-shape"):
        shape = C.smollm2_shape_dir()
    specs = {
        "lamo-gpt2-lm": dict(kind="lamo", backbone=gpt2, pretrained=False, finetune="lora", mlp=True, lm=0.1),
        "lamo-gpt2": dict(kind="lamo", backbone=gpt2, pretrained=False, finetune="lora", mlp=True, lm=0.0),
        "lamo-smollm2": dict(kind="lamo", backbone=smol, pretrained=not tiny, finetune="lora", mlp=True, lm=0.0),
        "lamo-smollm2-lm": dict(kind="lamo", backbone=smol, pretrained=not tiny, finetune="lora", mlp=True, lm=0.1),
        "lamo-smollm2-shape": dict(kind="lamo", backbone=shape, pretrained=False, finetune="lora", mlp=True, lm=0.0),
        "lamo-smollm2-shape-lm": dict(kind="lamo", backbone=shape, pretrained=False, finetune="lora", mlp=True,
                                      lm=0.1),
        "dt-paper": dict(kind="lamo", backbone="gpt2-tiny" if tiny else "dt-paper", pretrained=False,
                         finetune="full", mlp=False, lm=0.0),
        "torchrl-dt": dict(kind="torchrl-dt", lm=0.0, size="example"),
        "torchrl-dt-default": dict(kind="torchrl-dt", lm=0.0, size="default"),
    }
    if name not in specs:
        raise SystemExit(f"unknown row {name!r}; known rows: {', '.join(ALL_ROWS)}")
    return specs[name]


def _synthetic_batch(B: int, K: int, device, seed: int = 0):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K, dtype=torch.bool)
    # A few left-padded segments, as the sampler produces near episode starts.
    for i in range(min(B, max(1, B // 8))):
        mask[i, : int(torch.randint(1, K, (1,), generator=g))] = False
    t0 = torch.randint(0, 900, (B, 1), generator=g)
    td = TensorDict(
        observation=torch.randn(B, K, OBS_DIM, generator=g),
        action=torch.rand(B, K, ACT_DIM, generator=g) * 2 - 1,
        return_to_go=torch.rand(B, K, 1, generator=g) * 3.6,
        timestep=(t0 + torch.arange(K)).clamp_max(999),
        mask=mask,
        batch_size=[B, K],
    )
    return td.to(device)


class _Row:
    """A model + loss + optimiser with ``forward()`` (loss) and ``backward_step(loss)``."""

    def __init__(self, name: str, args, device, cast_frozen: bool = False):
        self.name = name
        self.spec = spec = _row_spec(name, args.tiny)
        self.device = device
        t0 = time.perf_counter()
        seed = 0
        torch.manual_seed(seed)
        if spec["kind"] == "lamo":
            from torchrl_lamo import LaMoActor, LaMoLoss

            self.actor = LaMoActor.from_pretrained(
                spec["backbone"], obs_dim=OBS_DIM, act_dim=ACT_DIM, pretrained=spec["pretrained"],
                finetune=spec["finetune"], mlp_embedding=spec["mlp"], seed=seed,
            ).to(device)
            if cast_frozen:  # as examples/offline_lamo.py does when it trains in bf16
                self.actor.cast_frozen_(torch.bfloat16)
            bb = self.actor.backbone
            lmcfg = bb.lm.config
            self.vocab = lmcfg.vocab_size
            max_pos = getattr(lmcfg, "n_positions", None) or getattr(lmcfg, "max_position_embeddings", 1024)
            self.lm_len = min(args.lm_len, max_pos)
            lm_batches = None
            if spec["lm"]:  # one fixed token batch, drawn by the loss at every step
                g = torch.Generator().manual_seed(1)
                ids = torch.randint(0, self.vocab, (args.lm_batch, self.lm_len), generator=g).to(device)
                lm_batches = itertools.repeat(ids)
            self.loss = LaMoLoss(self.actor, lm_weight=spec["lm"], language_batches=lm_batches)
            self.counter = C.ModelFlopCounter(self.actor)
            n_heads = lmcfg.num_attention_heads
            head_dim = getattr(lmcfg, "head_dim", None) or lmcfg.hidden_size // n_heads
            self.counter.watch_decoder(bb.decoder, bb.num_layers, n_heads * head_dim)
            self.params = self.actor.parameter_counts()
            self.extra = {"backbone": "smollm2-135m shape (random weights)" if name.startswith("lamo-smollm2-shape")
                          and not args.tiny else spec["backbone"], "finetune": spec["finetune"], "mlp_embedding": spec["mlp"],
                          "lm_weight": spec["lm"], "lm_batch": [args.lm_batch, self.lm_len] if spec["lm"] else None,
                          "n_layers": bb.num_layers, "hidden": bb.hidden_size}
            self.trainable = [p for p in self.actor.parameters() if p.requires_grad]
            self.module = self.actor
        else:
            from tensordict.nn import TensorDictModule
            from torchrl.data import Bounded
            from torchrl.modules import DecisionTransformer, DTActor, ProbabilisticActor, TanhDelta
            from torchrl.objectives import DTLoss

            cfg = DecisionTransformer.DTConfig()
            if spec["size"] == "example":
                cfg.n_embd, cfg.n_layer, cfg.n_head, cfg.n_inner = 128, 3, 1, 512
            if args.tiny:
                cfg.n_embd, cfg.n_layer, cfg.n_head, cfg.n_inner = 32, 1, 2, 64
            net = DTActor(OBS_DIM, ACT_DIM, transformer_config=cfg).to(device)
            box = Bounded(low=-torch.ones(ACT_DIM), high=torch.ones(ACT_DIM), shape=(ACT_DIM,))
            self.actor = ProbabilisticActor(
                TensorDictModule(net, in_keys=["observation", "action", "return_to_go"], out_keys=["param"]),
                in_keys=["param"], out_keys=["action_pred"], spec=box, distribution_class=TanhDelta,
                distribution_kwargs={"low": box.space.low, "high": box.space.high}, return_log_prob=False,
                cache_dist=False).to(device)
            self.loss = DTLoss(self.actor, loss_function="l2")
            self.loss.set_keys(action_pred="action_pred", action_target="action")
            self.counter = C.ModelFlopCounter(self.actor)  # DTLoss keeps its actor unregistered
            # the GPT2Model inside DTActor's DecisionTransformer
            self.counter.watch_decoder(net.transformer.transformer, cfg.n_layer, cfg.n_embd)
            n_params = sum(p.numel() for p in self.loss.parameters())
            self.params = {"total": n_params, "trainable": n_params, "backbone_trainable": None}
            self.extra = {"config": {k: getattr(cfg, k) for k in ("n_embd", "n_layer", "n_head", "n_inner", "activation")},
                          "lm_weight": 0.0, "note": "no attention mask, learned positions over 3K tokens (TorchRL's design)"}
            self.trainable = [p for p in self.loss.parameters() if p.requires_grad]
            self.module = self.loss
        self.build_s = time.perf_counter() - t0
        self.opt = _adamw(self.trainable, args.adamw)
        self.batch = _synthetic_batch(args.batch, args.context, device)
        self.module.train()

    def forward(self, precision: str = "fp32"):
        # Under autocast the matmuls run in bf16 on fp32 master weights; the loss terms are
        # made fp32 here (LaMoLoss's hand-written MSE stays bf16 under CPU autocast).
        with autocast(C.precision_dtype(precision), self.device):
            if self.spec["kind"] == "lamo":
                out = self.loss(self.batch)
                return out["loss_action"].float() + out["loss_language"].float()
            return self.loss(self.batch)["loss"].float()

    def backward_step(self, loss):
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.trainable, 0.25)
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)

    def step(self, precision: str = "fp32"):
        self.backward_step(self.forward(precision))


def _adamw(params, impl: str = "default") -> torch.optim.AdamW:
    """The paper's AdamW (lr 1e-4, wd 1e-5, eps 1e-6): torch's default implementation (foreach on
    CUDA, a per-parameter loop on CPU), ``foreach`` or ``fused`` (CUDA, and CPU since torch 2.4)."""
    kw = {"default": {}, "foreach": {"foreach": True}, "fused": {"fused": True}}[impl]
    return torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-5, eps=1e-6, **kw)


def _adamw_step_times(row: _Row, device, reps: int) -> dict:
    """Median seconds of one ``optimizer.step()`` over the row's trainable parameters (grads in
    place from a last step), per implementation, interleaved; on copies, so the row is untouched."""
    params = [p.detach().clone().requires_grad_(True) for p in row.trainable]
    g = torch.Generator(device="cpu").manual_seed(0)
    for p in params:
        p.grad = torch.randn(p.shape, generator=g).to(p.device, p.dtype)
    opts, out = {}, {}
    for impl in ("default", "foreach", "fused"):
        try:
            opts[impl] = _adamw(params, impl)
            opts[impl].step()  # state and kernels
        except (RuntimeError, ValueError) as err:
            out[impl] = f"unavailable: {type(err).__name__}: {str(err).splitlines()[0][:120]}"
    times = {k: [] for k in opts}
    for _ in range(reps):
        for impl, opt in opts.items():
            C.sync(device)
            t0 = time.perf_counter()
            opt.step()
            C.sync(device)
            times[impl].append(time.perf_counter() - t0)
    out.update({k: statistics.median(v) for k, v in times.items()})
    out["n_params"] = sum(p.numel() for p in params)
    return out


def _compile_rows(rows: dict, args) -> dict:
    """``torch.compile`` each distinct LaMo row module (``compile_policy``: ``LaMoActor.predict``
    as one graph; the language path stays eager); other rows stay eager."""
    from torchrl_lamo.utils import compile_policy

    info = {}
    for r in dict.fromkeys(rows.values()):
        if r.spec["kind"] == "lamo":
            info = dict(compile_policy(r.actor, mode=args.compile_mode, backend=args.compile_backend))
        else:
            info = {"enabled": False, "reason": "--compile applies to the LaMo rows only"}
    return info


def _precisions(args, device) -> list[str]:
    if args.fp32:
        return ["fp32"]
    return C.precisions_to_run(args.precision, device)


def run_row(name: str, args) -> dict:
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    precs = _precisions(args, device)
    mon = C.RSSMonitor() if device.type == "cpu" else None
    row = _Row(name, args, device)
    # bf16-stored: a second copy of the row (same seed, same weights) with its frozen LM weights stored in
    # bf16, stepped in turn with the others; LoRA / frozen LaMo rows only (full finetune has none frozen).
    precs = C.with_stored_bf16(precs, row.spec.get("finetune") in ("lora", "frozen"), args.stored_bf16)
    rows = {p: row for p in precs}
    if C.BF16_STORED in precs:
        if "bf16" in precs or "fp32" in precs:
            rows[C.BF16_STORED] = _Row(name, args, device, cast_frozen=True)
        else:  # bf16-stored alone: the one row is cast (its FLOP are counted on it)
            row.actor.cast_frozen_(torch.bfloat16)
    if mon:
        mon.reset()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    # Warm-up step 1 (first precision): model FLOP and the GEMM shapes by hooks (forward
    # only; backward outside the counter), executed FLOP by a dispatch mode over the whole step.
    def counted_step():
        with row.counter.active():
            loss = row.forward(precs[0])
        row.backward_step(loss)

    t0 = time.perf_counter()
    if args.no_flop_counter:
        counted_step()
        executed = None
    else:
        executed = C.executed_flops(counted_step)
    C.sync(device)
    first_step_s = time.perf_counter() - t0
    model_flop = row.counter.summary()
    gemms = row.counter.gemm_list() if args.peak_shapes == "model" else None
    row.counter.remove()
    # Compiled after the counted (eager) step: the hooks and the dispatch mode stay out of the graphs.
    compile_info = _compile_rows(rows, args) if args.compile else {"enabled": False}
    first_compiled_s = {}
    for p in precs:  # every precision gets >= 1 untimed step (autocast caches, oneDNN primitives, compile)
        n_warm = max(1, args.warmup) if (p != precs[0] or args.compile) else max(0, args.warmup - 1)
        for i in range(n_warm):
            t0 = time.perf_counter()
            rows[p].step(p)
            if i == 0 and args.compile:
                C.sync(device)
                first_compiled_s[p] = time.perf_counter() - t0  # compile (fwd + bwd graphs) + one step
    C.sync(device)

    peaks_before = C.measure_peaks(device, precs, gemms, args.peak_size, args.peak_seconds)
    load_before = os.getloadavg()
    times = {p: [] for p in precs}
    cpu_times = {p: [] for p in precs}
    step_mem = {p: 0 for p in precs}
    rss_high = mon.peak if mon else 0
    for _ in range(args.steps):
        for p in precs:  # interleaved: fp32, bf16, fp32, bf16, ...
            if mon:
                rss_high = max(rss_high, mon.peak)
                mon.reset()
            else:
                torch.cuda.reset_peak_memory_stats(device)
            t0, c0 = time.perf_counter(), time.process_time()
            rows[p].step(p)
            C.sync(device)
            times[p].append(time.perf_counter() - t0)
            cpu_times[p].append(time.process_time() - c0)
            step_mem[p] = max(step_mem[p], mon.peak if mon else torch.cuda.max_memory_allocated(device))
    load_after = os.getloadavg()
    peaks_after = C.measure_peaks(device, precs, gemms, args.peak_size, args.peak_seconds)
    adamw_steps = _adamw_step_times(row, device, args.adamw_reps) if args.adamw_reps else None

    B, K = args.batch, args.context
    per = {}
    for p in precs:
        pb, pa = peaks_before[p], peaks_after[p]
        peak = max(pb["peak_flops"], pa["peak_flops"])
        step_s = statistics.median(times[p])
        achieved = model_flop["total"] / step_s
        d = {
            "precision": p,
            "autocast_dtype": str(C.precision_dtype(p)).replace("torch.", "") if C.precision_dtype(p) else None,
            "step_times_s": times[p],
            "step_s": step_s,
            "steps_per_s": 1.0 / step_s,
            "samples_per_s": B / step_s,
            "achieved_model_flops": achieved,
            "matmul_peak_before": pb,
            "matmul_peak_after": pa,
            "matmul_peak_flops": peak,
            "fraction_of_peak": achieved / peak,
            "step_cpu_times_s": cpu_times[p],
            "step_peak_memory_bytes": step_mem[p],
        }
        if args.compile:
            d["first_compiled_step_s"] = first_compiled_s.get(p)
            d["compile_s_estimate"] = (first_compiled_s[p] - step_s) if p in first_compiled_s else None
        if device.type == "cpu":
            cpu_step = statistics.median(cpu_times[p])
            peak_cpu = max(pb["peak_flops_per_cpu_s"], pa["peak_flops_per_cpu_s"])
            d["model_flop_per_cpu_s"] = model_flop["total"] / cpu_step
            d["fraction_of_peak_cpu_time"] = d["model_flop_per_cpu_s"] / peak_cpu
            d["cpu_share"] = cpu_step / (step_s * torch.get_num_threads())
        per[p] = d
    spec = dict(row.extra)
    if C.BF16_STORED in precs:  # how many frozen LM weights the bf16-stored copy holds in bf16
        spec["frozen_weights_cast_to_bf16"] = sum(p.numel() for p in rows[C.BF16_STORED].actor.backbone._cast_params)
    out = {
        "row": name,
        "spec": spec,
        "params": row.params,
        "batch": B,
        "context_len": K,
        "tokens_per_step_rl": B * 3 * K,
        "build_s": round(row.build_s, 3),
        "first_step_s": first_step_s,
        "first_step_precision": precs[0],
        "model_flop_per_step": model_flop,
        "executed_flop_per_step": executed,
        "recompute_overhead": (executed / model_flop["total"] - 1.0) if executed else None,
        "peak_shapes": args.peak_shapes,
        "torch_threads": torch.get_num_threads(),
        "loadavg_before": list(load_before),
        "loadavg_after": list(load_after),
        "compile": compile_info,
        "adamw": args.adamw,
        "adamw_step_s": adamw_steps,
        "precisions": precs,
        "precision_note": ("bf16-stored: bf16 autocast with the LM's frozen matmul weights stored in bf16 "
                           "(LaMoActor.cast_frozen_, as examples/offline_lamo.py trains in bf16); bf16: autocast "
                           "alone on fp32 weights") if C.BF16_STORED in precs else None,
        "by_precision": per,
    }
    out.update(per[precs[0]])  # the first precision's figures at the top level (older readers)
    if "fp32" in per and "bf16" in per:
        f, b = per["fp32"], per["bf16"]
        out["bf16_vs_fp32"] = {
            "step_speedup": f["step_s"] / b["step_s"],
            "matmul_peak_ratio": b["matmul_peak_flops"] / f["matmul_peak_flops"],
            **({"cpu_time_speedup": statistics.median(f["step_cpu_times_s"]) / statistics.median(b["step_cpu_times_s"])}
               if device.type == "cpu" else {}),
        }
    if C.BF16_STORED in per and len(per) > 1:
        f, b, st = per.get("fp32"), per.get("bf16"), per[C.BF16_STORED]
        out["bf16_stored"] = {
            **({"vs_bf16_step_speedup": b["step_s"] / st["step_s"]} if b else {}),
            **({"vs_fp32_step_speedup": f["step_s"] / st["step_s"]} if f else {}),
            **({"vs_bf16_cpu_time_speedup": statistics.median(b["step_cpu_times_s"])
                / statistics.median(st["step_cpu_times_s"])} if b and device.type == "cpu" else {}),
        }
    if mon:
        out["memory"] = mon.stop()
        out["memory"]["rss_peak_bytes"] = max(rss_high, out["memory"]["rss_peak_bytes"])
        out["peak_memory_bytes"] = out["memory"]["rss_peak_bytes"]
        out["memory_kind"] = ("process RSS high-water (sampled every 20 ms, includes the model and torch runtime"
                              + (", over all interleaved precisions; by_precision has each one's timed-step high-water"
                                 if len(precs) > 1 else "") + ")")
    else:
        out["peak_memory_bytes"] = max(step_mem.values())
        out["memory_kind"] = "torch.cuda.max_memory_allocated over the timed steps (by_precision: each precision's)"
    return out


# --------------------------------------------------------------------------- driver
def _worker_args(args, row: str) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", row, "--device", args.device,
           "--steps", str(args.steps), "--warmup", str(args.warmup), "--batch", str(args.batch),
           "--context", str(args.context), "--lm-batch", str(args.lm_batch), "--lm-len", str(args.lm_len),
           "--peak-seconds", str(args.peak_seconds), "--peak-shapes", args.peak_shapes,
           "--adamw", args.adamw, "--adamw-reps", str(args.adamw_reps),
           "--compile-mode", args.compile_mode, "--compile-backend", args.compile_backend]
    if args.precision:
        cmd += ["--precision", args.precision]
    if args.peak_size:
        cmd += ["--peak-size", str(args.peak_size)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    cmd += ["--stored-bf16", args.stored_bf16]
    for flag in ("tiny", "fp32", "no_flop_counter", "compile"):
        if getattr(args, flag):
            cmd.append("--" + flag.replace("_", "-"))
    return cmd


def write_markdown(result: dict, path: Path) -> None:
    m = result["machine"]
    lines = [
        "# Training speed",
        "",
        f"- date: {m['date_utc']}; device: {m['device']} ({m.get('gpu') or m['cpu_model']}, {m['cpu_cores']} cores, "
        f"{m['torch_threads']} torch threads)",
        f"- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
        f"- command: `{result['command']}`",
        f"- load average at start {m['loadavg_start']}, at end {result.get('loadavg_end')}",
        f"- CPU bf16 features: {m.get('cpu_bf16')}",
        f"- batch {result['args']['batch']} x K={result['args']['context']}; {result['args']['steps']} timed steps "
        f"after {result['args']['warmup']} warm-up; precisions {result.get('precisions')} (timed steps interleaved); "
        f"reference row `{result['reference']}`",
        f"- matmul peak: per precision, on the row's own GEMM shapes (`--peak-shapes {result['args']['peak_shapes']}`), "
        "best of before/after the row; each row is a fraction of the peak of its own precision",
        "",
        "| row | precision | s/step | steps/s | samples/s | model FLOP/step | executed FLOP/step | model FLOP/s | "
        "matmul peak (own precision) | % of peak | % of peak (CPU-time adjusted) | speedup vs fp32 | time vs ref | "
        "peak mem (GiB) | trainable params |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        if "error" in r:
            lines.append(f"| {r['row']} | failed: {r['error'][:80]} |" + " |" * 13)
            continue
        for p, d in r.get("by_precision", {r.get("precision", "fp32"): r}).items():
            fp32 = r.get("by_precision", {}).get("fp32")
            speedup = f"{fp32['step_s'] / d['step_s']:.2f}x" if fp32 is not None and p != "fp32" else "-"
            mem = d.get("step_peak_memory_bytes") if len(r.get("precisions", [])) > 1 else r["peak_memory_bytes"]
            lines.append(
                f"| {r['row']} | {p} | {d['step_s']:.4g} | {d['steps_per_s']:.3g} | {d['samples_per_s']:.3g} | "
                f"{C.fmt_flops(r['model_flop_per_step']['total'])} | {C.fmt_flops(r['executed_flop_per_step'])} | "
                f"{C.fmt_flops(d['achieved_model_flops'])} | {C.fmt_flops(d['matmul_peak_flops'])} | "
                f"{100 * d['fraction_of_peak']:.1f}% | "
                + (f"{100 * d['fraction_of_peak_cpu_time']:.1f}% (CPU share {100 * d['cpu_share']:.0f}%)"
                   if "fraction_of_peak_cpu_time" in d else "-")
                + f" | {speedup} | {d.get('time_ratio_to_reference', float('nan')):.3g}x | "
                f"{(mem or 0) / 2**30:.2f} | {r['params']['trainable']:,} |"
            )
    notes = []
    for r in result["rows"]:
        if "error" in r:
            continue
        comp = r.get("compile") or {}
        if comp.get("enabled"):
            firsts = ", ".join(f"{p} {d['first_compiled_step_s']:.3g} s" for p, d in r["by_precision"].items()
                               if d.get("first_compiled_step_s") is not None)
            notes.append(f"- {r['row']}: compiled ({comp.get('target')}, mode {comp.get('mode')}, backend "
                         f"{comp.get('backend')}{', fallback: ' + str(comp['fallback_reason']) if comp.get('fallback_reason') else ''}); "
                         f"first compiled step (compile + one step): {firsts}")
        ad = r.get("adamw_step_s")
        if ad:
            parts = ", ".join(f"{k} {1000 * v:.3g} ms" if isinstance(v, float) else f"{k} {v}"
                              for k, v in ad.items() if k != "n_params")
            notes.append(f"- {r['row']}: optimizer.step() alone over {ad['n_params']:,} trainable parameters: {parts} "
                         f"(timed steps used `--adamw {r.get('adamw', 'default')}`)")
        if r.get("bf16_stored"):
            v = r["bf16_stored"]
            notes.append(f"- {r['row']}: bf16-stored (frozen LM weights stored in bf16) step speed-up: " + "; ".join(
                f"vs {name} {v[k]:.2f}x" for k, name in (("vs_bf16_step_speedup", "bf16 autocast alone"),
                                                         ("vs_fp32_step_speedup", "fp32")) if k in v))
    if notes:
        lines += [""] + notes
    lines += ["", "FLOP conventions: `benchmarks/_common.py` docstring; model FLOP excludes activation-checkpoint "
              "recomputation, executed FLOP (torch.utils.flop_counter formulas in a dispatch mode) includes it. "
              "With several precisions, peak mem is each one's timed-step RSS high-water (the process's, so it "
              "includes what the other precision left allocated).", ""]
    path.write_text("\n".join(lines))


def main(argv=None) -> dict | None:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", default=",".join(DEFAULT_ROWS), help=f"comma list of {ALL_ROWS} or 'all'")
    p.add_argument("--reference", default="lamo-gpt2", help="row the others are expressed against")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--steps", type=int, default=2, help="timed steps per row")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps (the first one also counts FLOP)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--context", type=int, default=20)
    p.add_argument("--lm-batch", type=int, default=2)
    p.add_argument("--lm-len", type=int, default=1024)
    p.add_argument("--peak-size", type=int, default=None, help="matmul size for the peak (2048 CPU / 8192 CUDA)")
    p.add_argument("--peak-seconds", type=float, default=2.0)
    p.add_argument("--precision", choices=PRECISION_CHOICES, default=None,
                   help="run only this precision (default: fp32 and bf16 interleaved on a CPU with native bf16, "
                        "fp32 on other CPUs, bf16 on CUDA)")
    p.add_argument("--fp32", action="store_true", help="same as --precision fp32 (kept for old commands)")
    p.add_argument("--peak-shapes", choices=("model", "square"), default="model",
                   help="matmul peak on the row's own GEMM shapes (default) or a square --peak-size product")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per row (default: torch's); 1 gives a contention-free per-core figure")
    p.add_argument("--no-flop-counter", action="store_true", help="skip the FlopCounterMode cross-check")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the LaMo rows (compile_policy: LaMoActor.predict, one graph) after the "
                        "counted eager step; the first compiled step per precision is reported (compile time)")
    p.add_argument("--compile-mode", default="default", help="torch.compile mode (e.g. reduce-overhead)")
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend (aot_eager: tests)")
    p.add_argument("--adamw", choices=("default", "foreach", "fused"), default="default",
                   help="AdamW implementation of the timed steps (default: torch's choice)")
    p.add_argument("--adamw-reps", type=int, default=10,
                   help="also time optimizer.step() alone per implementation (default/foreach/fused), "
                        "this many times each on copies of the row's parameters (0: skip)")
    p.add_argument("--stored-bf16", choices=C.STORED_BF16_CHOICES, default="add",
                   help="the bf16-stored variant (frozen LM weights stored in bf16) of the LoRA/frozen LaMo rows: "
                        "beside bf16 (add), instead of it (only) or not (off)")
    p.add_argument("--tiny", action="store_true", help="tiny models (tests): gpt2-tiny / llama-tiny")
    p.add_argument("--in-process", action="store_true", help="run rows in this process (memory less clean)")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/train_speed_<device>.json)")
    p.add_argument("--check-args", action="store_true",
                   help="check the arguments and the rows, run nothing (gpu_check.sh's commands are tested so)")
    p.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.check_args:
        rows = ALL_ROWS if args.rows == "all" else [r.strip() for r in args.rows.split(",") if r.strip()]
        for r in rows:
            _row_spec(r, args.tiny)
        if args.reference not in rows:
            raise SystemExit(f"--reference {args.reference} is not one of --rows {args.rows}")
        return {"check_args": True, "rows": rows, "args": vars(args)}

    if args._worker:
        res = run_row(args._worker, args)
        print("@@RESULT@@" + json.dumps(res))
        return None

    device = torch.device(args.device)
    try:
        precs = _precisions(args, device)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    rows = ALL_ROWS if args.rows == "all" else [r.strip() for r in args.rows.split(",") if r.strip()]
    for r in rows:
        _row_spec(r, args.tiny)
    out_path = Path(args.out) if args.out else C.RESULTS / f"train_speed_{device.type}.json"
    result = {
        "benchmark": "train_speed",
        "command": C.command_line(),
        "args": vars(args),
        "machine": C.machine_info(device),
        "reference": args.reference,
        "precisions": precs,
        "rows": [],
    }
    for name in rows:
        print(f"[train_speed] {name} ...", flush=True)
        t0 = time.perf_counter()
        try:
            if args.in_process:
                res = run_row(name, args)
            else:
                proc = subprocess.run(_worker_args(args, name), capture_output=True, text=True,
                                      env={**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"})
                lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("@@RESULT@@")]
                if proc.returncode != 0 or not lines:
                    raise RuntimeError(f"worker exited {proc.returncode}: {proc.stderr.strip()[-2000:]}")
                res = json.loads(lines[-1][len("@@RESULT@@"):])
        except Exception as err:  # noqa: BLE001 - one failing row must not lose the others
            res = {"row": name, "error": f"{type(err).__name__}: {err}"}
            print(f"  FAILED: {res['error'][-500:]}", flush=True)
        res["wall_s"] = time.perf_counter() - t0
        result["rows"].append(res)
        if "error" not in res:
            for p, d in res["by_precision"].items():
                print(f"  {p}: {d['step_s']:.3f} s/step, {d['samples_per_s']:.1f} samples/s, "
                      f"{C.fmt_flops(res['model_flop_per_step']['total'])}FLOP/step, "
                      f"{100 * d['fraction_of_peak']:.1f}% of the {p} peak {C.fmt_flops(d['matmul_peak_flops'])}FLOP/s"
                      + (f" ({100 * d['fraction_of_peak_cpu_time']:.1f}% CPU-time adjusted)"
                         if "fraction_of_peak_cpu_time" in d else ""), flush=True)
            if "bf16_vs_fp32" in res:
                v = res["bf16_vs_fp32"]
                print(f"  bf16 vs fp32: step {v['step_speedup']:.2f}x faster, matmul peak {v['matmul_peak_ratio']:.2f}x",
                      flush=True)
            if (res.get("compile") or {}).get("enabled"):
                print("  compiled: first step " + ", ".join(
                    f"{p} {d['first_compiled_step_s']:.2f} s" for p, d in res["by_precision"].items()
                    if d.get("first_compiled_step_s") is not None), flush=True)
            if "bf16_stored" in res:
                v = res["bf16_stored"]
                print("  bf16-stored: " + ", ".join(f"{v[k]:.2f}x {name}" for k, name in (
                    ("vs_bf16_step_speedup", "bf16 (autocast alone)"), ("vs_fp32_step_speedup", "fp32")) if k in v),
                    flush=True)
        C.write_json(out_path, result)  # partial results survive an interruption
    ref = next((r for r in result["rows"] if r["row"] == args.reference and "error" not in r), None)
    for r in result["rows"]:
        if ref is None or "error" in r:
            continue
        for p, d in r["by_precision"].items():  # against the reference row at the same precision
            rd = ref["by_precision"].get(p)
            if rd is None:
                continue
            d["time_ratio_to_reference"] = d["step_s"] / rd["step_s"]
            d["samples_per_s_ratio_to_reference"] = d["samples_per_s"] / rd["samples_per_s"]
            d["fraction_of_peak_ratio_to_reference"] = d["fraction_of_peak"] / rd["fraction_of_peak"]
        first = r["by_precision"][r["precisions"][0]]
        for k in ("time_ratio_to_reference", "samples_per_s_ratio_to_reference", "fraction_of_peak_ratio_to_reference"):
            if k in first:
                r[k] = first[k]
    result["loadavg_end"] = list(os.getloadavg())
    C.write_json(out_path, result)
    write_markdown(result, out_path.with_suffix(".md"))
    print(f"[train_speed] wrote {out_path} and {out_path.with_suffix('.md')}")
    return result


if __name__ == "__main__":
    main()
