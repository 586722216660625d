"""Now integrated as ``_FrozenHeadCrossEntropy`` in ``torchrl_lamo/backbones.py`` (used by
``language_loss`` whenever the head is frozen); measured with this script on a quiet
2-core CPU: head fwd+bwd 3.31 s -> 2.02 s at GPT-2 size (2 x 1024 tokens).

Original proposal for the core (``torchrl_lamo/backbones.py``, ``LanguageBackbone.language_loss``):
a fused chunked cross-entropy for a *frozen* LM head that computes the gradient with
respect to the hidden states during the forward pass, chunk by chunk.

Today the language term runs each logits chunk inside activation checkpointing:
forward (``2 n d V``), recomputation in backward (``2 n d V``) and the input gradient
(``2 n d V``) -- three head-sized matmuls. With the head frozen (LoRA and frozen modes:
GPT-2's tied ``wte``/``lm_head``), ``d loss / d logits = softmax - onehot`` is known in the
forward pass, so ``dH = (softmax - onehot) @ W`` can be formed right there and saved
(``[n, d]``, the size of the hidden states): two head matmuls, no recomputation, and no
``[n, V]`` tensor kept for backward (same memory bound as now). In ``full`` mode (head
trains) the current checkpointed path stays.

For GPT-2 small with the paper's language batch (2 x 1024 tokens), the head is
``2 * 2046 * 768 * 50257 = 158 GFLOP`` per matmul: this saves 158 GFLOP of the 2.80
TFLOP executed per LaMo step (5.6%), plus one fp32 softmax pass over ``[2046, 50257]``.

``python benchmarks/proposals/fused_frozen_head_ce.py`` checks loss and gradient
equality against the current code on a tiny model and times the head-only part at GPT-2
size (current vs fused) on this machine.
"""

from __future__ import annotations

import sys
import time

import torch
import torch.nn.functional as F


# The integrated implementation, measured against the checkpointed path it replaces.
from torchrl_lamo.backbones import _FrozenHeadCrossEntropy as FrozenHeadCE  # noqa: E402


def fused_ce_sum(head: torch.nn.Linear, hidden, labels, chunk_size: int = 1024):
    """Drop-in for the chunk loop of ``language_loss`` when ``head.weight`` is frozen."""
    if head.weight.requires_grad or (head.bias is not None and head.bias.requires_grad):
        raise ValueError("fused_ce_sum needs a frozen head; use the checkpointed path when it trains.")
    return FrozenHeadCE.apply(hidden, head.weight, head.bias, labels, chunk_size)


def _current_ce_sum(head, hidden, labels, chunk_size=1024):
    from torch.utils.checkpoint import checkpoint

    from torchrl_lamo.backbones import _chunk_ce_sum

    total = hidden.new_zeros((), dtype=torch.float32)
    for s in range(0, hidden.shape[0], chunk_size):
        total = total + checkpoint(_chunk_ce_sum, head, hidden[s : s + chunk_size], labels[s : s + chunk_size],
                                   use_reentrant=False)
    return total


def check_equal() -> float:
    torch.manual_seed(0)
    head = torch.nn.Linear(32, 500, bias=False).requires_grad_(False)
    h = torch.randn(70, 32, requires_grad=True)
    y = torch.randint(0, 500, (70,))
    y[5] = -100
    a = _current_ce_sum(head, h, y, 16)
    (ga,) = torch.autograd.grad(a * 0.3, h)
    b = fused_ce_sum(head, h, y, 16)
    (gb,) = torch.autograd.grad(b * 0.3, h)
    assert torch.allclose(a, b, rtol=1e-5, atol=1e-4), (a, b)
    assert torch.allclose(ga, gb, rtol=1e-4, atol=1e-6), (ga - gb).abs().max()
    return float((ga - gb).abs().max())


def time_head(n=2046, d=768, V=50257, reps=2) -> dict:
    torch.manual_seed(0)
    head = torch.nn.Linear(d, V, bias=False).requires_grad_(False)
    y = torch.randint(0, V, (n,))
    out = {}
    for name, fn in (("current_checkpointed", _current_ce_sum), ("fused_frozen_head", fused_ce_sum)):
        best = best_cpu = float("inf")
        for _ in range(reps):
            h = torch.randn(n, d, requires_grad=True)
            t0, c0 = time.perf_counter(), time.process_time()
            fn(head, h, y).backward()
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        out[name] = best
        out[name + "_cpu_s"] = best_cpu
    out["head_matmul_gflop"] = 2 * n * d * V / 1e9
    out["saved_fraction_wall"] = 1 - out["fused_frozen_head"] / out["current_checkpointed"]
    out["saved_fraction_cpu"] = 1 - out["fused_frozen_head_cpu_s"] / out["current_checkpointed_cpu_s"]
    out["torch_threads"] = torch.get_num_threads()
    return out


if __name__ == "__main__":
    if "--threads" in sys.argv:
        torch.set_num_threads(int(sys.argv[sys.argv.index("--threads") + 1]))
    print("max |grad diff| vs current:", check_equal())
    if "--no-time" not in sys.argv:
        print(time_head())
