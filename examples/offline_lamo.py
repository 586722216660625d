"""LaMo: offline RL with a LoRA-adapted pre-trained language model (ICLR 2024), one file.

Trains a :class:`torchrl_lamo.LaMoActor` (Decision Transformer on a pre-trained LM, LoRA
on Q/K/V, MLP embeddings) with :class:`torchrl_lamo.LaMoLoss` (action MSE + lambda x
next-token CE) on a ratio-subsampled D4RL-style dataset, and evaluates it the paper's
way (every ``eval_every`` steps, ``eval_episodes`` per target return, all episodes of a
round stepped together in one batched TorchRL env). Outputs in ``--out``:
``results.json``, ``curve.png`` and a checkpoint of the trainable weights.

    python examples/offline_lamo.py --preset cpu                  # < 10 min on 2 CPU cores
    python examples/offline_lamo.py --preset paper --env hopper --ratio 0.01 --seed 0
    python examples/offline_lamo.py --resume runs/lamo-hopper     # continue a stopped run

The paper's DT baseline is this script on a small random GPT-2 trained fully:
    python examples/offline_lamo.py --preset paper --backbone dt-paper --no-pretrained \
        --finetune full --no-mlp-embedding --lm-weight 0
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning. On a shared or
# small CPU, spinning threads wait for descheduled siblings in every parallel region
# (measured 10.0 s -> 1.2 s per cpu-preset step on 2 busy cores; benchmarks/README.md).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses  # noqa: E402
import time
from dataclasses import dataclass, field

import torch

from torchrl_lamo import LaMoActor, LaMoConfig, LaMoLoss, load_tokenizer
from torchrl_lamo.evaluation import Evaluator, parse_targets
from torchrl_lamo.training import RunDir, hardware, load_offline_data, make_optimizer, parse_config
from torchrl_lamo.training import resolve_device, train, versions, warmup_constant


@dataclass
class Config:
    # task and data
    env: str = field(default="hopper", metadata={"help": "task: hopper, halfcheetah or walker2d"})
    dataset: str | None = field(default=None, metadata={"help": "dataset name/Minari id/path (default <env>-medium)"})
    ratio: float = field(default=1.0, metadata={"help": "fraction of whole trajectories kept, in (0, 1]"})
    seed: int = field(default=0, metadata={"help": "seed of subsampling, sampler, init, dropout and eval episodes"})
    generate_transitions: int | None = field(
        default=None, metadata={"help": "if the dataset is missing, generate it with this many transitions"})
    data_seed: int = field(default=0, metadata={"help": "seed of the dataset generation (when generating)"})
    # model
    backbone: str = field(default="gpt2", metadata={"help": "LM backbone: hub id, local dir, .gguf or built-in name"})
    pretrained: bool = field(default=True, metadata={"help": "load the LM's pre-trained weights"})
    n_layers: int | None = field(default=None, metadata={"help": "keep only the first N LM blocks"})
    finetune: str = field(default="lora", metadata={"help": "lora, full or frozen"})
    lora_rank: int = field(default=16, metadata={"help": "LoRA rank for each of Q, K, V"})
    lora_alpha: float = field(default=32.0, metadata={"help": "LoRA alpha"})
    lora_dropout: float = field(default=0.1, metadata={"help": "LoRA dropout"})
    mlp_embedding: bool = field(default=True, metadata={"help": "residual-MLP embeddings and MLP head"})
    context_len: int = field(default=20, metadata={"help": "K, steps of context"})
    # optimisation
    steps: int = field(default=100_000, metadata={"help": "optimiser steps"})
    batch_size: int = field(default=64, metadata={"help": "segments per step"})
    lr: float = field(default=1e-4, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=1e-5, metadata={"help": "AdamW weight decay"})
    adam_eps: float = field(default=1e-6, metadata={"help": "AdamW eps"})
    warmup_steps: int = field(default=2500, metadata={"help": "linear warm-up steps, then constant"})
    grad_clip: float = field(default=0.25, metadata={"help": "global grad-norm clip"})
    # language loss
    lm_weight: float = field(default=0.1, metadata={"help": "lambda of the language loss (0: none)"})
    lm_batch_size: int = field(default=2, metadata={"help": "token blocks per step"})
    lm_block_len: int = field(default=1024, metadata={"help": "tokens per block"})
    lm_source: str = field(default="auto", metadata={"help": "corpus: auto, wikitext, python-docs, pydoc"})
    lm_max_blocks: int | None = field(default=None, metadata={"help": "use only the first N corpus blocks"})
    # evaluation
    eval_every: int = field(default=2500, metadata={"help": "evaluate every N steps (and at the end)"})
    eval_episodes: int = field(default=20, metadata={"help": "episodes per target return"})
    targets: str = field(default="paper", metadata={"help": "comma-separated raw target returns, or 'paper' / 'paper-ends' / 'paper-min' (the task's paper targets)"})
    eval_max_steps: int = field(default=1000, metadata={"help": "maximum episode length in evaluation"})
    # run
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    threads: int | None = field(default=None, metadata={"help": "torch CPU threads"})
    out: str | None = field(default=None, metadata={"help": "output folder (default runs/lamo-<env>-r<ratio>-s<seed>)"})
    resume: str | None = field(default=None, metadata={"help": "continue the stopped run in this folder"})
    overwrite: bool = field(default=False, metadata={"help": "replace a finished run in --out"})
    checkpoint_every: int | None = field(default=None, metadata={"help": "checkpoint every N steps (default eval_every)"})
    log_every: int = field(default=10, metadata={"help": "log losses every N steps"})
    stop_after: int | None = field(default=None, metadata={"help": "stop with a checkpoint after N steps (as Ctrl-C)"})
    progress: bool = field(default=True, metadata={"help": "show the tqdm progress bar"})
    preset: str | None = None


PRESETS = {
    # The paper's MuJoCo settings (GPT-2 small; needs the Hugging Face hub or a local copy of gpt2).
    "paper": dict(backbone="gpt2", pretrained=True, finetune="lora", context_len=20, batch_size=64, lr=1e-4,
                  weight_decay=1e-5, warmup_steps=2500, grad_clip=0.25, steps=100_000, eval_every=2500,
                  eval_episodes=20, targets="paper", lm_weight=0.1, lm_batch_size=2, lm_block_len=1024),
    # < 10 min on 2 CPU cores, dataset generation included: the offline SmolLM2-135M (first 2 of its
    # 30 blocks, LoRA), short contexts and batches, a larger learning rate for the short budget, and
    # no language term (lambda = 0 is one of the paper's settings; on this CPU the term costs more
    # than the RL step, see docs/training.md). A 50K-transition hopper-medium
    # (its own Minari id, torchrl_lamo/hopper/medium-50k-seed0-v0) is generated if none is found.
    "cpu": dict(backbone="smollm2-135m", pretrained=True, n_layers=2, finetune="lora", context_len=10, batch_size=16,
                lr=3e-4, steps=400, warmup_steps=50, eval_every=200, eval_episodes=5, targets="paper-ends",
                lm_weight=0.0, generate_transitions=50_000, log_every=10),
    # Seconds: a tiny random GPT-2, a few steps, short episodes (tests).
    "smoke": dict(backbone="gpt2-tiny", pretrained=False, finetune="lora", context_len=5, batch_size=8, steps=6,
                  warmup_steps=2, eval_every=3, eval_episodes=2, targets="paper-ends", eval_max_steps=30,
                  lm_weight=0.0, log_every=1),
}


def main(argv=None) -> dict:
    cfg, preset, _ = parse_config(
        Config, PRESETS, argv, description=__doc__.split("\n")[0],
        default_preset="cpu" if not torch.cuda.is_available() else "paper",
    )
    t_start = time.perf_counter()
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.finetune not in ("lora", "full", "frozen"):
        raise SystemExit(f"error: --finetune {cfg.finetune!r}: choose lora, full or frozen.")
    cfg.dataset = cfg.dataset or f"{cfg.env}-medium"
    cfg.out = cfg.resume or cfg.out or f"runs/lamo-{cfg.env}-r{cfg.ratio:g}-s{cfg.seed}"
    from torchrl_lamo.tasks import get_task

    task = get_task(cfg.env)  # unknown env -> a clear error listing the known ones
    targets = parse_targets(cfg.targets, task)
    run = RunDir(cfg.out, overwrite=cfg.overwrite, resume=bool(cfg.resume))
    torch.manual_seed(cfg.seed)

    # ---- data: ratio-subsampled trajectories, K-step segments (generated here if missing)
    rb, task, generated, gen_time = load_offline_data(
        cfg.dataset, cfg.env, ratio=cfg.ratio, seed=cfg.seed, context_len=cfg.context_len,
        batch_size=cfg.batch_size, generate_transitions=cfg.generate_transitions, data_seed=cfg.data_seed,
        progress=cfg.progress)
    print(rb)

    # ---- model: LaMo actor on the LM backbone, and its loss
    actor = LaMoActor(LaMoConfig(
        obs_dim=rb.obs_dim, act_dim=rb.act_dim, backbone=cfg.backbone, pretrained=cfg.pretrained,
        n_layers=cfg.n_layers, finetune=cfg.finetune, lora_rank=cfg.lora_rank, lora_alpha=cfg.lora_alpha,
        lora_dropout=cfg.lora_dropout, mlp_embedding=cfg.mlp_embedding, max_ep_len=task.max_ep_len,
        seed=cfg.seed)).to(device)
    params = actor.parameter_counts()
    print(f"params: total {params['total']:,}, trainable {params['trainable']:,} "
          f"(backbone {params['backbone_trainable']:,} of {params['backbone_total']:,})")
    loss_module = LaMoLoss(actor, lm_weight=cfg.lm_weight)

    # ---- language stream for the auxiliary loss (seeded, resumable)
    corpus, lang_gen = None, torch.Generator().manual_seed(cfg.seed + 12345)
    if cfg.lm_weight > 0:
        from torchrl_lamo.datasets import LanguageCorpus

        try:
            tokenizer = load_tokenizer(cfg.backbone)
        except ValueError as err:
            raise SystemExit(f"error: --lm-weight {cfg.lm_weight} needs the backbone's tokenizer: {err} "
                             "Use --lm-weight 0 with this backbone.") from err
        corpus = LanguageCorpus(tokenizer, source=cfg.lm_source, block_len=cfg.lm_block_len,
                                max_blocks=cfg.lm_max_blocks)
        print(f"language corpus: {corpus.source}, {len(corpus)} blocks of {cfg.lm_block_len} tokens")

    def loss_fn(step: int) -> dict:
        batch = rb.sample().to(device)
        ids = corpus.sample(cfg.lm_batch_size, lang_gen) if corpus is not None else None
        out = loss_module(batch, language_input_ids=ids)
        return {k: out[k] for k in ("loss_action", "loss_language", "language_ce")}

    # ---- optimiser: one AdamW group, linear warm-up then constant
    optimizer = make_optimizer(actor.parameters(), cfg.lr, cfg.weight_decay, cfg.adam_eps)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)

    # ---- evaluation: all targets x episodes in one batched TorchRL env
    evaluator = Evaluator(task, targets=targets, episodes=cfg.eval_episodes, context_len=cfg.context_len,
                          obs_loc=rb.obs_loc, obs_scale=rb.obs_scale, return_scale=rb.return_scale,
                          max_episode_steps=cfg.eval_max_steps, seed=cfg.seed, device=device,
                          autocast_dtype=torch.bfloat16 if device.type == "cuda" else None)

    def header() -> dict:
        return {
            "algorithm": "lamo",
            "config": {**dataclasses.asdict(cfg), "name": f"LaMo {cfg.env} ratio {cfg.ratio:g} seed {cfg.seed}",
                       "resolved_device": str(device), "targets_parsed": targets, "task": task.name,
                       "env_id": task.env_id, "return_scale": rb.return_scale,
                       "seeds": {"train": cfg.seed, "data_generation": cfg.data_seed,
                                 "eval_episode_seed_rule": "1e6*(seed+1) + round*episodes + j"},
                       "versions": versions(), "hardware": hardware()},
            "dataset": {**rb.info(), "generated_this_run": generated, "generation_time_s": gen_time},
            "params": {k: params[k] for k in ("total", "trainable", "backbone_trainable", "backbone_total")},
            "script_wall_time_s": time.perf_counter() - t_start,
        }

    results = train(
        run=run, model=actor, optimizer=optimizer, scheduler=scheduler, loss_fn=loss_fn,
        evaluate_fn=lambda step, r: evaluator.evaluate(actor, round_index=r),
        trainable_state=actor.trainable_state_dict, load_trainable_state=actor.load_trainable_state_dict,
        extra_state=lambda: {"sampler": rb.state_dict(), "language_rng": lang_gen.get_state()},
        load_extra_state=lambda s: (rb.load_state_dict(s["sampler"]), lang_gen.set_state(s["language_rng"])),
        results_header=header, steps=cfg.steps, eval_every=cfg.eval_every, batch_size=cfg.batch_size,
        grad_clip=cfg.grad_clip, checkpoint_every=cfg.checkpoint_every, log_every=cfg.log_every,
        resume=bool(cfg.resume), stop_after=cfg.stop_after, device=device, progress=cfg.progress,
        name=f"lamo-{cfg.env}")
    evaluator.close()
    d = results["score_detail"]
    if results["finished"]:
        print(f"score {results['score']:.1f} (best target {d['best_target']:g}; per target "
              + ", ".join(f"{k}: {v:.1f}" for k, v in d["per_target"].items())
              + f") | wall {time.perf_counter() - t_start:.0f} s | {run.path}")
    return results


if __name__ == "__main__":
    main()
