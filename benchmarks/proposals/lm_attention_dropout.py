"""Measurement for the core: cost of attention dropout on LaMo's *language* path on CPU.

With ``attn_pdrop > 0`` in training, PyTorch's CPU ``scaled_dot_product_attention`` falls
back to its math path (the flash kernel takes no dropout), materialising the
``[B, heads, T, T]`` probabilities and a dropout mask per layer: for the paper's language
batch (2 x 1024 tokens, GPT-2 small) that is 25M elements per layer through ``bernoulli_``,
``mul``, a safe softmax and two ``bmm``. This times the language loss forward+backward
alone with attention dropout 0.1 (as now, and as in the reference code) and 0.0, in CPU
seconds (robust to other processes on a shared machine), one thread, twice each.

    python benchmarks/proposals/lm_attention_dropout.py [--threads 1]
"""
import json
import sys
import time

import torch

if __name__ == "__main__":
    threads = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 1
    torch.set_num_threads(threads)
    from torchrl_lamo import LaMoActor

    actor = LaMoActor.from_pretrained("gpt2", obs_dim=11, act_dim=3, pretrained=False, seed=0)
    actor.train()
    bb = actor.backbone
    ids = torch.randint(0, 50257, (2, 1024), generator=torch.Generator().manual_seed(0))
    res = {}
    for p in (0.1, 0.0, 0.1, 0.0):
        for m in bb.lm.modules():
            if type(m).__name__ == "GPT2Attention":
                m.attn_dropout.p = p
        t0, c0 = time.perf_counter(), time.process_time()
        bb.language_loss(ids).backward()
        res.setdefault(str(p), []).append({"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0})
        actor.zero_grad(set_to_none=True)
        print(p, res[str(p)][-1], flush=True)
    print(json.dumps({"threads": threads, "attn_dropout": res}))
