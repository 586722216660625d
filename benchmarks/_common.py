"""Shared pieces of the benchmark scripts: machine facts, the dense-matmul peak,
analytic model-FLOP counting, memory high-water marks and result files.

FLOP conventions (used by every script, written down in the README):

* one multiply-add = 2 FLOP; a matmul ``[n, k] @ [k, m]`` costs ``2 n k m``;
* **model FLOP** of a training step = what the step must compute, counted per
  matmul from the calls actually made in a forward pass (forward hooks on every
  ``nn.Linear`` / GPT-2 ``Conv1D`` / peft block-diagonal LoRA layer):

  - forward: ``2 n k m``;
  - backward, input gradient ``dX = dY W^T``: ``2 n k m``, only when the layer's
    input requires grad (so not for the first layer fed by a frozen token table);
  - backward, weight gradient ``dW = X^T dY``: ``2 n k m``, only when the weight is
    trainable. With LoRA, the frozen backbone matrices need ``dX`` but no ``dW``:
    a LoRA step is ~2x the forward, a full-finetune step ~3x;
  - attention scores and values, per layer and sequence: ``4 T^2 d`` forward
    (``Q K^T`` and ``P V`` over all ``T x T`` pairs: the SDPA kernel is given an
    explicit padding mask and computes the full square, so the causal half is not
    subtracted), ``8 T^2 d`` backward;
  - element-wise work (LayerNorm, GELU, softmax, dropout, the optimiser) is not counted.

  Activation-checkpoint recomputation (the chunked LM head of the language loss)
  is *not* model FLOP; it is reported separately as ``executed`` FLOP, counted with
  ``torch.utils.flop_counter``'s formulas over one whole step (forward,
  recomputation and backward as really dispatched).

* **matmul peak**: best of a few large square matmuls (fp32 on CPU, bf16 on CUDA)
  timed in the same process, right before and right after the row it normalises
  (the larger of the two is used).
* **contention-adjusted fraction (CPU)**: on a shared CPU the wall-clock fraction is
  biased low (the best peak sample catches a quiet moment, a 30-s step cannot). So
  each row also reports model FLOP per second of the process's *CPU time*
  (``time.process_time``, all threads) divided by the matmul's FLOP per CPU-second.
  OpenMP threads that spin at barriers while a sibling is descheduled still count as
  CPU time, so this figure is, if anything, still pessimistic.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import resource
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


# --------------------------------------------------------------------------- machine
def _lscpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except Exception:  # noqa: BLE001 - best effort only
        pass
    return platform.processor() or "unknown"


def _versions() -> dict:
    out = {"python": platform.python_version(), "torch": torch.__version__}
    for mod in ("torchrl", "tensordict", "transformers", "peft", "gymnasium", "mujoco"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            out[mod] = None
    return out


def machine_info(device: torch.device) -> dict:
    info = {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "hostname": platform.node(),
        "cpu_model": _lscpu_model(),
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "versions": _versions(),
        "device": str(device),
        "loadavg_start": list(os.getloadavg()),
        "threading_env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MKL_NUM_THREADS",
                                                         "GOMP_SPINCOUNT", "KMP_BLOCKTIME")},
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
        info["gpu_memory_gib"] = round(torch.cuda.get_device_properties(device).total_memory / 2**30, 1)
    return info


def command_line() -> str:
    return " ".join([Path(sys.executable).name, *sys.argv])


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# --------------------------------------------------------------------------- peak
def matmul_peak(device: torch.device, size: int | None = None, seconds: float = 2.0) -> dict:
    """Dense matmul throughput: best of repeated ``size x size`` products.

    fp32 on CPU, bf16 on CUDA. ``size`` defaults to 2048 (CPU) / 8192 (CUDA).
    """
    dtype = torch.float32 if device.type == "cpu" else torch.bfloat16
    n = size or (2048 if device.type == "cpu" else 8192)
    g = torch.Generator(device="cpu").manual_seed(0)
    a = torch.randn(n, n, generator=g).to(device=device, dtype=dtype)
    b = torch.randn(n, n, generator=g).to(device=device, dtype=dtype)
    c = torch.empty(n, n, device=device, dtype=dtype)
    torch.mm(a, b, out=c)  # warm-up
    sync(device)
    flop = 2.0 * n**3
    best, times, cpu_times = float("inf"), [], []
    reps = 1 if device.type == "cpu" else 20
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(times) < 3:
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            torch.mm(a, b, out=c)
        sync(device)
        dt = (time.perf_counter() - t0) / reps
        cpu_times.append((time.process_time() - c0) / reps)
        times.append(dt)
        best = min(best, dt)
        if len(times) >= 200:
            break
    times.sort()
    return {
        "dtype": str(dtype).replace("torch.", ""),
        "size": n,
        "peak_flops": flop / best,
        "median_flops": flop / times[len(times) // 2],
        "samples": len(times),
        # FLOP per second of this process's CPU time (all its threads): robust to other
        # processes time-slicing the cores; compare with a step's FLOP per CPU-second.
        "peak_flops_per_cpu_s": flop / max(min(cpu_times), 1e-9),
        "loadavg": list(os.getloadavg()),
    }


# --------------------------------------------------------------------------- FLOP counting
def _is_conv1d(m: nn.Module) -> bool:
    return type(m).__name__ == "Conv1D" and hasattr(m, "nf")


def _is_blockdiag(m: nn.Module) -> bool:
    # peft's BlockDiagonalLinear and subclasses (e.g. torchrl_lamo's dense variant, which
    # runs it as one dense matmul: model FLOP counts only the block-diagonal part).
    return any(c.__name__ == "BlockDiagonalLinear" for c in type(m).__mro__)


class ModelFlopCounter:
    """Counts model FLOP of the forward passes made while :meth:`active` is on.

    ``fwd`` / ``bwd_input`` / ``bwd_weight`` are summed from the matmul layers' calls,
    attention is added per call of a registered attention-bearing decoder (see
    :meth:`watch_decoder`). Hook-based, so it counts what the code actually calls
    (e.g. the chunked LM head, LoRA A and B, the block-diagonal LoRA-B).
    """

    def __init__(self, *modules: nn.Module):
        self.fwd = self.bwd_input = self.bwd_weight = 0.0
        self.attn_fwd = self.attn_bwd = 0.0
        self.by_kind: dict[str, float] = {}
        self._on = False
        self._handles = []
        seen = set()
        for root in modules:
            for m in root.modules():
                if id(m) in seen:
                    continue
                seen.add(id(m))
                if isinstance(m, nn.Linear) or _is_conv1d(m) or _is_blockdiag(m):
                    self._handles.append(m.register_forward_hook(self._linear_hook))

    def watch_decoder(self, decoder: nn.Module, n_layers: int, attn_width: int, name: str = "attention") -> None:
        """Add ``4 T^2 d`` forward / ``8 T^2 d`` backward per layer for each call of ``decoder``."""

        def hook(module, args, kwargs, output):
            if not self._on:
                return
            x = kwargs.get("inputs_embeds")
            if x is None:
                x = kwargs.get("input_ids", args[0] if args else None)
            B, T = x.shape[0], x.shape[1]
            f = 4.0 * B * T * T * attn_width * n_layers
            self.attn_fwd += f
            grad = torch.is_grad_enabled()
            if grad:
                self.attn_bwd += 2 * f
            self.by_kind[name] = self.by_kind.get(name, 0.0) + f * (3 if grad else 1)

        self._handles.append(decoder.register_forward_hook(hook, with_kwargs=True))

    def _linear_hook(self, module, args, output):
        if not self._on:
            return
        x = args[0]
        n = x.numel() // x.shape[-1]
        if _is_conv1d(module):
            k, m = module.weight.shape  # Conv1D stores [in, out]
            w = module.weight
        elif _is_blockdiag(module):
            k, m = module.in_features, module.out_features
            k = k // module.nblocks  # each output only sees its block of the input
            w = module.weight
        else:
            k, m = module.in_features, module.out_features
            w = module.weight
        f = 2.0 * n * k * m
        self.fwd += f
        total = f
        if torch.is_grad_enabled():
            if x.requires_grad:
                self.bwd_input += f
                total += f
            if w.requires_grad:
                self.bwd_weight += f
                total += f
        kind = type(module).__name__
        self.by_kind[kind] = self.by_kind.get(kind, 0.0) + total

    @contextmanager
    def active(self):
        self._on = True
        try:
            yield self
        finally:
            self._on = False

    def reset(self):
        self.fwd = self.bwd_input = self.bwd_weight = self.attn_fwd = self.attn_bwd = 0.0
        self.by_kind = {}

    @property
    def total(self) -> float:
        return self.fwd + self.bwd_input + self.bwd_weight + self.attn_fwd + self.attn_bwd

    def summary(self) -> dict:
        return {
            "total": self.total,
            "forward_matmul": self.fwd,
            "backward_input_grad": self.bwd_input,
            "backward_weight_grad": self.bwd_weight,
            "attention_forward": self.attn_fwd,
            "attention_backward": self.attn_bwd,
            "by_kind": dict(self.by_kind),
        }

    def remove(self):
        for h in self._handles:
            h.remove()
        self._handles = []


def _sdpa_cpu_flops(q_shape, k_shape, v_shape, backward: bool) -> float:
    b, h, L, e = q_shape
    s, ev = k_shape[-2], v_shape[-1]
    f = 2.0 * b * h * L * s * e + 2.0 * b * h * L * s * ev
    return 2 * f if backward else f


def executed_flops(fn) -> float:
    """FLOP of the matmuls ``fn()`` really dispatches (forward, recomputation, backward).

    Uses the formulas of ``torch.utils.flop_counter`` (mm, addmm, bmm, SDPA kernels) in a
    plain ``TorchDispatchMode`` (``FlopCounterMode``'s module tracker trips over
    TensorDict modules), and adds the CPU flash-attention kernels it does not know.
    """
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import flop_registry

    aten = torch.ops.aten
    cpu_fwd = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    cpu_bwd = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None)

    class _Count(TorchDispatchMode):
        total = 0.0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            packet = func._overloadpacket
            if packet in flop_registry:
                _Count.total += float(flop_registry[packet](*args, **kwargs, out_val=out))
            elif cpu_fwd is not None and packet == cpu_fwd:
                _Count.total += _sdpa_cpu_flops(args[0].shape, args[1].shape, args[2].shape, False)
            elif cpu_bwd is not None and packet == cpu_bwd:
                # (grad_out, query, key, value, ...)
                _Count.total += _sdpa_cpu_flops(args[1].shape, args[2].shape, args[3].shape, True)
            return out

    with _Count():
        fn()
    return _Count.total


# --------------------------------------------------------------------------- memory
def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class RSSMonitor:
    """High-water mark of this process's resident set, sampled every ``interval`` s
    (a daemon thread), plus the kernel's own ``ru_maxrss`` for the whole process."""

    def __init__(self, interval: float = 0.02):
        self.interval = interval
        self.peak = _rss_bytes()
        self.baseline = self.peak
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, _rss_bytes())

    def reset(self):
        self.baseline = self.peak = _rss_bytes()

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join(timeout=1)
        self.peak = max(self.peak, _rss_bytes())
        return {
            "rss_peak_bytes": self.peak,
            "rss_before_bytes": self.baseline,
            "ru_maxrss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        }


# --------------------------------------------------------------------------- output
def write_json(path: Path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(o):
    if isinstance(o, (torch.Tensor,)):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def fmt_flops(x: float | None) -> str:
    if x is None:
        return "-"
    for unit, div in (("T", 1e12), ("G", 1e9), ("M", 1e6)):
        if abs(x) >= div:
            return f"{x / div:.3g} {unit}"
    return f"{x:.3g} "
