"""What the held-out action loss costs a run, and how long a cell of the held-out ablation grid takes.

For each method of ``benchmarks/grids/heldout_ablation.yaml`` (LaMo, LaMo w/o pre-training, LaMo with
full fine-tuning, the paper's DT), the actor of ``examples/offline_lamo.py --preset cpu --ablation X``
on Hopper's dimensions, one thread (what each sweep cell gets), random data of the batch's shape:

* ``step_s``: median time of one training step (LaMoLoss forward, backward, AdamW), batch 16 x K 10;
* ``heldout_s``: median time of one held-out evaluation (``heldout_action_loss`` on 256 segments, in
  batches of 16: the grid's ``--heldout-segments 256``);
* ``heldout_share``: ``heldout_s / (250 * step_s)``, the cost of one held-out evaluation against the
  250 training steps between two evaluations (``--eval-every 250``).

Measured in one process, methods interleaved, so ratios between rows are comparable; absolute
times depend on the machine's load (written beside them).

    python benchmarks/heldout_cost.py            # -> benchmarks/results/heldout_cost_cpu.json
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import command_line, machine_info, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
METHODS = {"lamo": [], "lamo-no-pretrain": ["--ablation", "no-pretrain"], "lamo-full": ["--ablation", "full"],
           "dt-paper": ["--ablation", "dt-paper"]}


def _example():
    import importlib.util

    spec = importlib.util.spec_from_file_location("offline_lamo", ROOT / "examples" / "offline_lamo.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _build(mod, flags: list[str]):
    from torchrl_lamo import LaMoActor, LaMoConfig, LaMoLoss
    from torchrl_lamo.trainer.config import parse_config
    from torchrl_lamo.trainer.optim import make_optimizer

    cfg = parse_config(mod.Config, mod.PRESETS, ["--preset", "cpu", "--env", "hopper", *flags],
                       ablations=mod.ABLATIONS)
    actor = LaMoActor(LaMoConfig(obs_dim=11, act_dim=3, backbone=cfg.backbone, pretrained=cfg.pretrained,
                                 n_layers=cfg.n_layers, finetune=cfg.finetune, lora_rank=cfg.lora_rank,
                                 lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                                 mlp_embedding=cfg.mlp_embedding, max_ep_len=1000, seed=0))
    return cfg, actor, LaMoLoss(actor, lm_weight=0.0), make_optimizer(actor.parameters(), cfg.lr, cfg.weight_decay,
                                                                      cfg.adam_eps)


def _batch(B: int, K: int, g: torch.Generator) -> TensorDict:
    mask = torch.ones(B, K, dtype=torch.bool)
    mask[0, :K // 2] = False
    return TensorDict({"observation": torch.randn(B, K, 11, generator=g), "action": torch.rand(B, K, 3, generator=g) * 2 - 1,
                       "return_to_go": torch.rand(B, K, 1, generator=g), "timestep": torch.arange(K).expand(B, K).clone(),
                       "mask": mask}, batch_size=[B, K])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("--steps", type=int, default=15, help="timed training steps per method (after 3 warm-up)")
    p.add_argument("--repeats", type=int, default=3, help="timed held-out evaluations per method")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "heldout_cost_cpu.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    from torchrl_lamo.evaluation import heldout_action_loss

    mod, g = _example(), torch.Generator().manual_seed(0)
    rows = {}
    for name, flags in METHODS.items():
        cfg, actor, loss, opt = _build(mod, flags)
        B, K = cfg.batch_size, cfg.context_len
        heldout = [_batch(B, K, g) for _ in range(256 // B)]
        times = []
        for i in range(3 + args.steps):
            batch = _batch(B, K, g)
            t0 = time.perf_counter()
            total = loss(batch)["loss_action"]
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            if i >= 3:
                times.append(time.perf_counter() - t0)
        held = []
        for _ in range(1 + args.repeats):
            t0 = time.perf_counter()
            heldout_action_loss(actor, heldout)
            held.append(time.perf_counter() - t0)
        step_s, heldout_s = statistics.median(times), statistics.median(held[1:])
        rows[name] = {"flags": flags, "batch": B, "context_len": K, "step_s": step_s, "heldout_s": heldout_s,
                      "heldout_share": heldout_s / (250 * step_s),
                      "trainable_params": sum(p.numel() for p in actor.parameters() if p.requires_grad)}
        print(f"{name:17s} step {step_s * 1e3:7.1f} ms  held-out eval {heldout_s:6.2f} s  "
              f"= {100 * rows[name]['heldout_share']:.1f}% of 250 steps", flush=True)
    write_json(Path(args.out), {"command": command_line(), "machine": machine_info(torch.device("cpu")),
                                "load_avg_at_end": list(os.getloadavg()), "threads": 1, "rows": rows})


if __name__ == "__main__":
    main()
