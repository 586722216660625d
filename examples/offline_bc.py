"""Baseline: behaviour cloning (an MLP on states) on the same data, sampler and evaluator as LaMo.

The policy is ``a = tanh(MLP(s))`` (two hidden layers of 256, ReLU, as CORL's BC),
trained with a masked MSE on the dataset's actions. Segments come from the same
ratio-subsampled buffer and sampler (with ``context_len=1`` each sample is one
transition drawn uniformly over the kept data); evaluation uses the same batched
evaluator (BC ignores the target return, so one target is enough). Results use the same ``results.json`` schema.

    python examples/offline_bc.py --preset cpu
    python examples/offline_bc.py --preset paper --env hopper --ratio 0.01 --seed 0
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
from types import SimpleNamespace

import torch
from torch import nn

from torchrl_lamo.evaluation import Evaluator, parse_targets
from torchrl_lamo.training import RunDir, hardware, load_offline_data, make_optimizer, parse_config
from torchrl_lamo.training import resolve_device, train, versions, warmup_constant


@dataclass
class Config:
    env: str = field(default="hopper", metadata={"help": "task: hopper, halfcheetah or walker2d"})
    dataset: str | None = field(default=None, metadata={"help": "dataset name/Minari id/path (default <env>-medium)"})
    ratio: float = field(default=1.0, metadata={"help": "fraction of whole trajectories kept, in (0, 1]"})
    seed: int = field(default=0, metadata={"help": "seed of subsampling, sampler, init and eval episodes"})
    generate_transitions: int | None = field(
        default=None, metadata={"help": "if the dataset is missing, generate it with this many transitions"})
    data_seed: int = field(default=0, metadata={"help": "seed of the dataset generation (when generating)"})
    hidden: int = field(default=256, metadata={"help": "MLP width"})
    depth: int = field(default=2, metadata={"help": "hidden layers"})
    context_len: int = field(default=1, metadata={"help": "segment length sampled (BC uses every valid step)"})
    steps: int = field(default=100_000, metadata={"help": "optimiser steps"})
    batch_size: int = field(default=256, metadata={"help": "segments per step"})
    lr: float = field(default=3e-4, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=0.0, metadata={"help": "AdamW weight decay"})
    adam_eps: float = field(default=1e-8, metadata={"help": "AdamW eps"})
    warmup_steps: int = field(default=1, metadata={"help": "linear warm-up steps, then constant"})
    grad_clip: float = field(default=0.0, metadata={"help": "global grad-norm clip (0: off)"})
    eval_every: int = field(default=2500, metadata={"help": "evaluate every N steps (and at the end)"})
    eval_episodes: int = field(default=20, metadata={"help": "episodes per target return"})
    targets: str = field(default="paper", metadata={"help": "comma-separated raw target returns, or 'paper' / 'paper-ends' / 'paper-min' (the task's paper targets)"})
    eval_max_steps: int = field(default=1000, metadata={"help": "maximum episode length in evaluation"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    threads: int | None = field(default=None, metadata={"help": "torch CPU threads"})
    out: str | None = field(default=None, metadata={"help": "output folder (default runs/bc-<env>-r<ratio>-s<seed>)"})
    resume: str | None = field(default=None, metadata={"help": "continue the stopped run in this folder"})
    overwrite: bool = field(default=False, metadata={"help": "replace a finished run in --out"})
    checkpoint_every: int | None = field(default=None, metadata={"help": "checkpoint every N steps (default eval_every)"})
    log_every: int = field(default=10, metadata={"help": "log losses every N steps"})
    stop_after: int | None = field(default=None, metadata={"help": "stop with a checkpoint after N steps (as Ctrl-C)"})
    progress: bool = field(default=True, metadata={"help": "show the tqdm progress bar"})
    preset: str | None = None


PRESETS = {
    "paper": dict(steps=100_000, eval_every=2500, eval_episodes=20, targets="paper"),
    # Same data, number of steps and evaluation as offline_lamo.py --preset cpu (BC ignores the target).
    "cpu": dict(steps=400, eval_every=200, eval_episodes=5, targets="paper-min", generate_transitions=50_000),
    "smoke": dict(hidden=32, batch_size=16, steps=6, eval_every=3, eval_episodes=2, targets="paper-min",
                  eval_max_steps=30, log_every=1),
}


class BCPolicy(nn.Module):
    """``tanh(MLP(s))``; ``predict`` has the evaluator's signature and uses only the states."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int):
        super().__init__()
        layers, d = [], obs_dim
        for _ in range(depth):
            layers += [nn.Linear(d, hidden), nn.ReLU()]
            d = hidden
        self.net = nn.Sequential(*layers, nn.Linear(d, act_dim), nn.Tanh())
        self.config = SimpleNamespace(obs_dim=obs_dim, act_dim=act_dim)

    def predict(self, return_to_go, observation, action, timestep, mask=None):
        return self.net(observation)


def main(argv=None) -> dict:
    cfg, preset, _ = parse_config(
        Config, PRESETS, argv, description=__doc__.split("\n")[0],
        default_preset="cpu" if not torch.cuda.is_available() else "paper")
    t_start = time.perf_counter()
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.dataset = cfg.dataset or f"{cfg.env}-medium"
    cfg.out = cfg.resume or cfg.out or f"runs/bc-{cfg.env}-r{cfg.ratio:g}-s{cfg.seed}"
    from torchrl_lamo.tasks import get_task

    task = get_task(cfg.env)
    targets = parse_targets(cfg.targets, task)
    run = RunDir(cfg.out, overwrite=cfg.overwrite, resume=bool(cfg.resume))
    torch.manual_seed(cfg.seed)

    rb, task, generated, gen_time = load_offline_data(
        cfg.dataset, cfg.env, ratio=cfg.ratio, seed=cfg.seed, context_len=cfg.context_len,
        batch_size=cfg.batch_size, generate_transitions=cfg.generate_transitions, data_seed=cfg.data_seed,
        progress=cfg.progress)
    print(rb)

    policy = BCPolicy(rb.obs_dim, rb.act_dim, cfg.hidden, cfg.depth).to(device)
    n_params = sum(p.numel() for p in policy.parameters())
    params = {"total": n_params, "trainable": n_params, "backbone_trainable": 0, "backbone_total": 0}

    def loss_fn(step: int) -> dict:
        batch = rb.sample().to(device)
        err = (policy.predict(None, batch["observation"], None, None) - batch["action"]).pow(2).mean(-1)
        mask = batch["mask"]
        return {"loss_action": (err * mask).sum() / mask.sum().clamp_min(1)}

    optimizer = make_optimizer(policy.parameters(), cfg.lr, cfg.weight_decay, cfg.adam_eps)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)
    evaluator = Evaluator(task, targets=targets, episodes=cfg.eval_episodes, context_len=1,
                          obs_loc=rb.obs_loc, obs_scale=rb.obs_scale, return_scale=rb.return_scale,
                          max_episode_steps=cfg.eval_max_steps, seed=cfg.seed, device=device)

    def header() -> dict:
        return {
            "algorithm": "bc",
            "config": {**dataclasses.asdict(cfg), "name": f"BC {cfg.env} ratio {cfg.ratio:g} seed {cfg.seed}",
                       "resolved_device": str(device), "targets_parsed": targets, "task": task.name,
                       "env_id": task.env_id, "return_scale": rb.return_scale,
                       "seeds": {"train": cfg.seed, "data_generation": cfg.data_seed,
                                 "eval_episode_seed_rule": "1e6*(seed+1) + round*episodes + j"},
                       "versions": versions(), "hardware": hardware()},
            "dataset": {**rb.info(), "generated_this_run": generated, "generation_time_s": gen_time},
            "params": params,
            "script_wall_time_s": time.perf_counter() - t_start,
        }

    results = train(
        run=run, model=policy, optimizer=optimizer, scheduler=scheduler, loss_fn=loss_fn,
        evaluate_fn=lambda step, r: evaluator.evaluate(policy, round_index=r),
        trainable_state=policy.state_dict, load_trainable_state=lambda sd: policy.load_state_dict(sd),
        extra_state=lambda: {"sampler": rb.state_dict()},
        load_extra_state=lambda s: rb.load_state_dict(s["sampler"]),
        results_header=header, steps=cfg.steps, eval_every=cfg.eval_every, batch_size=cfg.batch_size,
        grad_clip=cfg.grad_clip, checkpoint_every=cfg.checkpoint_every, log_every=cfg.log_every,
        resume=bool(cfg.resume), stop_after=cfg.stop_after, device=device, progress=cfg.progress,
        name=f"bc-{cfg.env}")
    evaluator.close()
    if results["finished"]:
        d = results["score_detail"]
        print(f"score {results['score']:.1f} | wall {time.perf_counter() - t_start:.0f} s | {run.path}")
    return results


if __name__ == "__main__":
    main()
