"""Baseline: TorchRL's own Decision Transformer on the same data, sampler and evaluator as LaMo.

The model is ``torchrl.modules.DTActor`` (a randomly initialised GPT-2 inside
``torchrl.modules.DecisionTransformer``) at the size of TorchRL's DT example
(``sota-implementations/decision_transformer/dt_config.yaml``: 3 layers, width 128,
1 head, inner 512, ReLU, dropout 0.1), wrapped like the example in a
``ProbabilisticActor`` with a ``TanhDelta`` head, trained with
``torchrl.objectives.DTLoss`` (``l2``) and the example's optimiser (Adam, lr 1e-4,
weight decay 5e-4, eps 1e-8, linear warm-up over 10,000 steps, grad-norm clip 0.25).
As shipped by TorchRL it has no timestep embedding (learned positions over the 3K
tokens instead), no attention mask, and DTLoss averages over every position of the
segment, padding included. Results use the same ``results.json`` schema as LaMo.

    python examples/offline_dt.py --preset cpu
    python examples/offline_dt.py --preset paper --env hopper --ratio 0.01 --seed 0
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
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import DTActor, ProbabilisticActor, TanhDelta
from torchrl.objectives import DTLoss

from torchrl_lamo.evaluation import Evaluator, parse_targets
from torchrl_lamo.training import RunDir, hardware, load_offline_data, parse_config, resolve_device, train
from torchrl_lamo.training import versions, warmup_constant


@dataclass
class Config:
    env: str = field(default="hopper", metadata={"help": "task: hopper, halfcheetah or walker2d"})
    dataset: str | None = field(default=None, metadata={"help": "dataset name/Minari id/path (default <env>-medium)"})
    ratio: float = field(default=1.0, metadata={"help": "fraction of whole trajectories kept, in (0, 1]"})
    seed: int = field(default=0, metadata={"help": "seed of subsampling, sampler, init, dropout and eval episodes"})
    generate_transitions: int | None = field(
        default=None, metadata={"help": "if the dataset is missing, generate it with this many transitions"})
    data_seed: int = field(default=0, metadata={"help": "seed of the dataset generation (when generating)"})
    # model (TorchRL DT example defaults)
    n_embd: int = field(default=128, metadata={"help": "GPT-2 width"})
    n_layer: int = field(default=3, metadata={"help": "GPT-2 blocks"})
    n_head: int = field(default=1, metadata={"help": "attention heads"})
    n_inner: int = field(default=512, metadata={"help": "MLP width"})
    dropout: float = field(default=0.1, metadata={"help": "residual and attention dropout"})
    context_len: int = field(default=20, metadata={"help": "K, steps of context"})
    # optimisation (TorchRL DT example)
    steps: int = field(default=100_000, metadata={"help": "optimiser steps"})
    batch_size: int = field(default=64, metadata={"help": "segments per step"})
    lr: float = field(default=1e-4, metadata={"help": "Adam learning rate"})
    weight_decay: float = field(default=5e-4, metadata={"help": "Adam weight decay"})
    warmup_steps: int = field(default=10_000, metadata={"help": "linear warm-up steps, then constant"})
    grad_clip: float = field(default=0.25, metadata={"help": "global grad-norm clip"})
    # evaluation
    eval_every: int = field(default=2500, metadata={"help": "evaluate every N steps (and at the end)"})
    eval_episodes: int = field(default=20, metadata={"help": "episodes per target return"})
    targets: str = field(default="paper", metadata={"help": "comma-separated raw target returns, or 'paper' / 'paper-ends' / 'paper-min' (the task's paper targets)"})
    eval_max_steps: int = field(default=1000, metadata={"help": "maximum episode length in evaluation"})
    # run
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    threads: int | None = field(default=None, metadata={"help": "torch CPU threads"})
    out: str | None = field(default=None, metadata={"help": "output folder (default runs/dt-<env>-r<ratio>-s<seed>)"})
    resume: str | None = field(default=None, metadata={"help": "continue the stopped run in this folder"})
    overwrite: bool = field(default=False, metadata={"help": "replace a finished run in --out"})
    checkpoint_every: int | None = field(default=None, metadata={"help": "checkpoint every N steps (default eval_every)"})
    log_every: int = field(default=10, metadata={"help": "log losses every N steps"})
    stop_after: int | None = field(default=None, metadata={"help": "stop with a checkpoint after N steps (as Ctrl-C)"})
    progress: bool = field(default=True, metadata={"help": "show the tqdm progress bar"})
    preset: str | None = None


PRESETS = {
    "paper": dict(steps=100_000, eval_every=2500, eval_episodes=20, targets="paper", batch_size=64, context_len=20),
    # Same data, budget and evaluation as offline_lamo.py --preset cpu.
    "cpu": dict(steps=400, warmup_steps=50, lr=3e-4, batch_size=16, context_len=10, eval_every=200, eval_episodes=5,
                targets="paper-ends", generate_transitions=50_000),
    "smoke": dict(n_embd=32, n_layer=1, n_head=1, n_inner=64, context_len=5, batch_size=8, steps=6, warmup_steps=2,
                  eval_every=3, eval_episodes=2, targets="paper-ends", eval_max_steps=30, log_every=1),
}


class DTPolicy(torch.nn.Module):
    """Adapter: the evaluator's ``predict(rtg, obs, act, t, mask)`` on TorchRL's DT actor
    (deterministic TanhDelta mode; TorchRL's DT ignores timesteps and masks)."""

    def __init__(self, actor: ProbabilisticActor, obs_dim: int, act_dim: int):
        super().__init__()
        self.actor = actor
        self.config = SimpleNamespace(obs_dim=obs_dim, act_dim=act_dim)

    def predict(self, return_to_go, observation, action, timestep, mask=None):
        td = TensorDict(observation=observation, action=action, return_to_go=return_to_go,
                        batch_size=observation.shape[:-1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(td).get("action_pred")


def main(argv=None) -> dict:
    cfg, preset, _ = parse_config(
        Config, PRESETS, argv, description=__doc__.split("\n")[0],
        default_preset="cpu" if not torch.cuda.is_available() else "paper")
    t_start = time.perf_counter()
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.dataset = cfg.dataset or f"{cfg.env}-medium"
    cfg.out = cfg.resume or cfg.out or f"runs/dt-{cfg.env}-r{cfg.ratio:g}-s{cfg.seed}"
    from torchrl_lamo.tasks import get_task

    task = get_task(cfg.env)
    targets = parse_targets(cfg.targets, task)
    run = RunDir(cfg.out, overwrite=cfg.overwrite, resume=bool(cfg.resume))
    torch.manual_seed(cfg.seed)

    # ---- data: the same ratio-subsampled buffer and segment sampler as LaMo
    rb, task, generated, gen_time = load_offline_data(
        cfg.dataset, cfg.env, ratio=cfg.ratio, seed=cfg.seed, context_len=cfg.context_len,
        batch_size=cfg.batch_size, generate_transitions=cfg.generate_transitions, data_seed=cfg.data_seed,
        progress=cfg.progress)
    print(rb)

    # ---- model: TorchRL's DTActor in a ProbabilisticActor with a TanhDelta head (as TorchRL's example)
    transformer = dict(n_embd=cfg.n_embd, n_layer=cfg.n_layer, n_head=cfg.n_head, n_inner=cfg.n_inner,
                       activation="relu", n_positions=1024, resid_pdrop=cfg.dropout, attn_pdrop=cfg.dropout)
    net = DTActor(state_dim=rb.obs_dim, action_dim=rb.act_dim, transformer_config=transformer)
    spec = Bounded(low=-torch.ones(rb.act_dim), high=torch.ones(rb.act_dim), shape=(rb.act_dim,))
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation", "action", "return_to_go"], out_keys=["param"]),
        in_keys=["param"], out_keys=["action_pred"], spec=spec, distribution_class=TanhDelta,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high}, return_log_prob=False,
        cache_dist=False).to(device)
    loss_module = DTLoss(actor, loss_function="l2")
    loss_module.set_keys(action_target="action", action_pred="action_pred")
    n_params = sum(p.numel() for p in actor.parameters())
    params = {"total": n_params, "trainable": n_params, "backbone_trainable": sum(
        p.numel() for p in net.transformer.transformer.parameters()),
        "backbone_total": sum(p.numel() for p in net.transformer.transformer.parameters())}
    print(f"params: total {n_params:,} (all trainable)")

    def loss_fn(step: int) -> dict:
        out = loss_module(rb.sample().to(device))
        return {"loss_action": out["loss"]}

    # ---- optimiser: TorchRL's example (Adam on the loss module's functional params)
    optimizer = torch.optim.Adam(loss_module.actor_network_params.flatten_keys().values(), lr=cfg.lr,
                                 weight_decay=cfg.weight_decay, eps=1e-8)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)

    evaluator = Evaluator(task, targets=targets, episodes=cfg.eval_episodes, context_len=cfg.context_len,
                          obs_loc=rb.obs_loc, obs_scale=rb.obs_scale, return_scale=rb.return_scale,
                          max_episode_steps=cfg.eval_max_steps, seed=cfg.seed, device=device,
                          autocast_dtype=torch.bfloat16 if device.type == "cuda" else None)
    policy = DTPolicy(actor, rb.obs_dim, rb.act_dim)

    def header() -> dict:
        return {
            "algorithm": "torchrl-dt",
            "config": {**dataclasses.asdict(cfg), "name": f"TorchRL DT {cfg.env} ratio {cfg.ratio:g} seed {cfg.seed}",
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
        run=run, model=actor, optimizer=optimizer, scheduler=scheduler, loss_fn=loss_fn,
        evaluate_fn=lambda step, r: evaluator.evaluate(policy, round_index=r),
        trainable_state=actor.state_dict, load_trainable_state=lambda sd: actor.load_state_dict(sd),
        extra_state=lambda: {"sampler": rb.state_dict()},
        load_extra_state=lambda s: rb.load_state_dict(s["sampler"]),
        results_header=header, steps=cfg.steps, eval_every=cfg.eval_every, batch_size=cfg.batch_size,
        grad_clip=cfg.grad_clip, checkpoint_every=cfg.checkpoint_every, log_every=cfg.log_every,
        resume=bool(cfg.resume), stop_after=cfg.stop_after, device=device, progress=cfg.progress,
        name=f"dt-{cfg.env}")
    evaluator.close()
    if results["finished"]:
        d = results["score_detail"]
        print(f"score {results['score']:.1f} (best target {d['best_target']:g}) | "
              f"wall {time.perf_counter() - t_start:.0f} s | {run.path}")
    return results


if __name__ == "__main__":
    main()
