"""LaMo fine-tuned online (the Online Decision Transformer's recipe) on TorchRL collectors, one file.

Offline phase: the policy of an offline LaMo run folder (``--init-from DIR``, a run of
``examples/offline_lamo.py``), or ``--offline-steps N`` of ODT's pre-training here on the same
data. Online phase: a stochastic LaMo actor (``TanhNormal``, ODT's log-std head) explores in a
TorchRL ``Collector`` over a batched ``SerialEnv`` of the task, conditioned on ODT's fixed
optimistic online return target; each rollout's trajectories enter a trajectory replay buffer
(``torchrl.data.ReplayBuffer``: the offline trajectories first, online ones relabelled with the
returns they achieved, oldest evicted) and ``--updates-per-rollout`` updates of TorchRL's
``OnlineDTLoss`` (log-likelihood plus a learned temperature times the entropy, target entropy
-act_dim; averaged over real steps) follow; the language term is optional (``--lm-weight``).
Evaluation is the offline scripts' (deterministic action, the same episodes' seeds rule) at the
end of the offline phase and every ``--online-eval-every`` online env steps. docs/online.md.
The parts are the library's: the buffer, loss and trainer (``torchrl_lamo.trainer.online``), the
collection step and its record (``trainer.online_rollouts``), the run folder (``trainer.init_from``)
and TorchRL's ODT (``torchrl_lamo.make_torchrl_odt_actor``); this file is the config and the loop.

Baselines on the same data, budget and loop (``results.json``'s ``policy`` names what ran):
``--ablation no-pretrain`` is LaMo w/o pre-training (the same LM architecture and LoRA
settings, random init, as ``offline_lamo.py --ablation no-pretrain``); ``--policy torchrl-odt``
is TorchRL's own ``OnlineDTActor`` in its ``ProbabilisticActor(TanhNormal)`` (TorchRL's
``online_dt.py``), pre-trained here with the same loss (``--offline-steps``), then fine-tuned.

    python examples/online_lamo.py --preset smoke --generate-transitions 5000 --out runs/odt-smoke
    python examples/online_lamo.py --preset cpu --init-from runs/lamo-hopper-r1-s0
    python examples/online_lamo.py --preset paper --env hopper --seed 0
    python examples/online_lamo.py --resume runs/online-lamo-hopper-r1-s0      # continue a stopped run
    python examples/online_lamo.py --preset cpu --ablation no-pretrain         # LaMo w/o pre-training
    python examples/online_lamo.py --preset cpu --policy torchrl-odt           # TorchRL's online DT
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning (see offline_lamo.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import math  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Literal  # noqa: E402

from torchrl_lamo.utils import cuda_present  # noqa: E402
from torchrl_lamo.trainer.config import BaseConfig, UsageError, cli, parse_config  # noqa: E402


@dataclass
class Config(BaseConfig):
    policy: Literal["lamo", "torchrl-odt"] = field(default="lamo", metadata={
        "help": "lamo: the LaMo actor of the model flags below (with --ablation no-pretrain: w/o pre-training); "
                "torchrl-odt: TorchRL's OnlineDTActor (the --odt-* flags), TorchRL's online_dt.py baseline"})
    ablation: str | None = field(default=None, metadata={
        "help": "no-pretrain: LaMo w/o pre-training (random init, same architecture and LoRA), as offline_lamo.py's"})
    # where the offline policy comes from
    init_from: str | None = field(default=None, metadata={
        "help": "an offline LaMo run folder (examples/offline_lamo.py --out) to fine-tune; its model settings are "
                "used (the flags below describe the model only when training offline here)"})
    offline_steps: int | None = field(default=None, metadata={
        "help": "ODT pre-training steps on the offline data before the online phase (default: the preset's; "
                "0 with --init-from)"})
    steps: int | None = field(default=None, metadata={
        "help": "derived: offline steps + online updates (set --offline-steps, --online-env-steps, "
                "--frames-per-rollout, --updates-per-rollout instead)"})
    eval_every: int = field(default=2500, metadata={"help": "offline phase: evaluate every N steps (and at its end)"})
    # model (when training offline here)
    backbone: str = field(default="gpt2", metadata={"help": "LM backbone (offline_lamo.py's choices)"})
    pretrained: bool = field(default=True, metadata={"help": "load the LM's pre-trained weights"})
    n_layers: int | None = field(default=None, metadata={"help": "keep only the first N LM blocks"})
    finetune: Literal["lora", "full", "frozen"] = field(default="lora", metadata={"help": "what of the LM trains"})
    lora_rank: int = field(default=16, metadata={"help": "LoRA rank for each of Q, K, V"})
    lora_alpha: float = field(default=32.0, metadata={"help": "LoRA alpha"})
    lora_dropout: float = field(default=0.1, metadata={"help": "LoRA dropout"})
    mlp_embedding: bool = field(default=True, metadata={"help": "residual-MLP embeddings and MLP head"})
    adam_eps: float = field(default=1e-6, metadata={"help": "AdamW eps"})
    # --policy torchrl-odt: OnlineDTActor's GPT-2 (defaults: TorchRL's odt_config.yaml, ODT's paper)
    odt_n_embd: int = field(default=512, metadata={"help": "torchrl-odt: GPT-2 width"})
    odt_n_layer: int = field(default=4, metadata={"help": "torchrl-odt: GPT-2 blocks"})
    odt_n_head: int = field(default=4, metadata={"help": "torchrl-odt: attention heads"})
    odt_n_inner: int = field(default=2048, metadata={"help": "torchrl-odt: MLP width"})
    odt_dropout: float = field(default=0.1, metadata={"help": "torchrl-odt: residual and attention dropout"})
    # ODT's online phase
    online_env_steps: int = field(default=200_000, metadata={"help": "online env steps to collect (all envs)"})
    num_envs: int = field(default=1, metadata={"help": "envs stepped together by the collector (a SerialEnv)"})
    frames_per_rollout: int = field(default=1000, metadata={
        "help": "env steps per rollout (all envs); the envs reset at each rollout"})
    updates_per_rollout: int = field(default=300, metadata={"help": "optimiser steps after each rollout (ODT: 300)"})
    online_eval_every: int = field(default=10_000, metadata={
        "help": "evaluate every N online env steps (a multiple of --frames-per-rollout) and at the end"})
    online_target: float | None = field(default=None, metadata={
        "help": "return target of the exploration rollouts (default: 2 x the highest evaluation target, ODT's)"})
    online_max_episode_steps: int | None = field(default=None, metadata={
        "help": "episode cap of the exploration envs (default: the task's horizon)"})
    buffer_capacity: int = field(default=1000, metadata={"help": "trajectories in the replay buffer (ODT: 1000)"})
    alpha_init: float = field(default=0.1, metadata={"help": "initial entropy temperature (ODT: 0.1)"})
    alpha_lr: float = field(default=1e-4, metadata={"help": "Adam lr of the temperature (ODT: 1e-4)"})
    eval_context_len: int | None = field(default=None, metadata={
        "help": "K of the evaluation policy (default --context-len; ODT evaluates with 5)"})
    # language term (optional; ODT has none)
    lm_weight: float = field(default=0.0, metadata={"help": "lambda of LaMo's language loss (0: none)"})
    lm_batch_size: int = field(default=2, metadata={"help": "token blocks per step"})
    lm_block_len: int = field(default=1024, metadata={"help": "tokens per block"})
    lm_source: Literal["auto", "wikitext", "python-docs", "pydoc"] = field(
        default="auto", metadata={"help": "language corpus"})

    def validate(self) -> None:
        if self.init_from and self.offline_steps:
            raise UsageError(f"--init-from and --offline-steps {self.offline_steps}: the offline phase is either the "
                             "run folder's or trained here; pass one of them.")
        if self.offline_steps is None:
            self.offline_steps = 0 if self.init_from else OFFLINE_STEPS.get(self.preset or "paper", 0)
        for name in ("online_env_steps", "num_envs", "frames_per_rollout", "updates_per_rollout",
                     "online_eval_every", "buffer_capacity"):
            if getattr(self, name) is None or int(getattr(self, name)) < 1:
                raise UsageError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be >= 1.")
        if self.offline_steps is None or int(self.offline_steps) < 0:
            raise UsageError(f"--offline-steps {self.offline_steps}: must be >= 0.")
        from torchrl_lamo.trainer.online_rollouts import OnlinePlan

        plan = OnlinePlan.from_config(self)
        plan.check()  # whole rollouts, split over the envs; evaluations between them
        derived = plan.total_steps
        if self.steps is not None and int(self.steps) != derived:
            raise UsageError(f"--steps {self.steps}: the total is derived here ({derived} = --offline-steps + "
                             "rollouts x --updates-per-rollout); set those instead and leave --steps out.")
        self.steps = derived
        super().validate()
        for name in ("online_target",):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise UsageError(f"--online-target {v}: must be a finite return.")
        if self.alpha_init <= 0 or self.alpha_lr <= 0:
            raise UsageError("--alpha-init and --alpha-lr must be > 0 (ODT: 0.1 and 1e-4).")
        if self.lm_weight < 0:
            raise UsageError(f"--lm-weight {self.lm_weight}: must be >= 0.")
        for name in ("eval_context_len", "online_max_episode_steps", "n_layers"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise UsageError(f"--{name.replace('_', '-')} {v}: must be >= 1 (or omitted).")
        from torchrl_lamo.envs.tasks import get_task

        task = get_task(self.env)
        if task.is_atari or task.is_kitchen:
            raise UsageError(f"--env {self.env}: online fine-tuning is for the continuous MuJoCo tasks (hopper, "
                             "walker2d, halfcheetah, ...).")
        if self.policy == "torchrl-odt":
            self._check_odt()
        if self.init_from:  # a run of offline_lamo.py on this data; the config takes its dataset
            from torchrl_lamo.trainer.init_from import check_offline_run

            check_offline_run(self)

    def _check_odt(self) -> None:
        """TorchRL's ODT is its own model: LaMo's run folders, ablations and language term do not apply."""
        if self.init_from:
            raise UsageError(f"--policy torchrl-odt --init-from {self.init_from}: a run folder holds a LaMo actor; "
                             "TorchRL's ODT is pre-trained here (--offline-steps N, as its online_dt.py does).")
        if self.ablation:
            raise UsageError(f"--policy torchrl-odt --ablation {self.ablation}: the ablations are LaMo's "
                             "(TorchRL's ODT is always a random-init GPT-2); drop --ablation.")
        if self.lm_weight > 0:
            raise UsageError(f"--policy torchrl-odt --lm-weight {self.lm_weight}: TorchRL's ODT has no language "
                             "model; use --lm-weight 0.")
        for name in ("odt_n_embd", "odt_n_layer", "odt_n_head", "odt_n_inner"):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be >= 1.")
        if self.odt_n_embd % self.odt_n_head:
            raise UsageError(f"--odt-n-embd {self.odt_n_embd} does not split into --odt-n-head {self.odt_n_head} "
                             "heads; use a multiple of the head count.")
        if not 0 <= self.odt_dropout < 1:
            raise UsageError(f"--odt-dropout {self.odt_dropout}: must be in [0, 1).")
        k = max(self.context_len, self.eval_context_len or 0)
        if 3 * k > ODT_POSITIONS:
            raise UsageError(f"--context-len {k}: 3 x K = {3 * k} tokens, but TorchRL's ODT has a learned table of "
                             f"{ODT_POSITIONS} positions; use --context-len {ODT_POSITIONS // 3} or less.")


# TorchRL's ODT's learned position table (its odt_config.yaml's n_positions, over 3 tokens a step): the
# validation's bound on K and the model's size (importing the model's module would load torch).
ODT_POSITIONS = 1024

# The paper's ablation that has an online counterpart (offline_lamo.py's ABLATIONS["no-pretrain"]).
ABLATIONS = {"no-pretrain": dict(pretrained=False)}

# Each preset's offline pre-training steps when no --init-from is given (with it: 0, the run
# folder's training is the offline phase).
OFFLINE_STEPS = {"paper": 10_000, "cpu": 200, "smoke": 4}

PRESETS = {
    # ODT's settings (Zheng et al. 2022, and TorchRL's odt_config.yaml: K 20, evaluation K 5, batch 256,
    # lr 1e-4, weight decay 5e-4, warm-up 10,000, clip 0.25, 10,000 pre-training steps, 300 updates per
    # collected episode, 1,000 trajectories kept, alpha 0.1, 200K online steps, online target 2x) on the
    # paper's LaMo model (GPT-2, LoRA rank 16). ODT's optimiser is LAMB; this uses AdamW.
    "paper": dict(backbone="gpt2", pretrained=True, finetune="lora", context_len=20, eval_context_len=5,
                  batch_size=256, lr=1e-4, weight_decay=5e-4, warmup_steps=10_000, grad_clip=0.25,
                  eval_every=5000, online_env_steps=200_000, num_envs=1,
                  frames_per_rollout=1000, updates_per_rollout=300, online_eval_every=10_000,
                  buffer_capacity=1000, alpha_init=0.1, eval_episodes=10, targets="paper-ends", lm_weight=0.0),
    # A few thousand online env steps in ~10 min on 2 CPU cores (offline_lamo.py's cpu model and data).
    "cpu": dict(precision="fp32", backbone="smollm2-135m", pretrained=True, n_layers=2, finetune="lora",
                context_len=10, batch_size=16, lr=3e-4, warmup_steps=50, eval_every=200,
                online_env_steps=3000, num_envs=2, frames_per_rollout=500, updates_per_rollout=20,
                online_eval_every=1000, buffer_capacity=1000, eval_episodes=3, targets="paper-ends",
                lm_weight=0.0, generate_transitions=50_000, log_every=10),
    # Seconds: a tiny random GPT-2, a few steps, short episodes (tests).
    "smoke": dict(precision="fp32", backbone="gpt2-tiny", pretrained=False, finetune="lora", context_len=5,
                  batch_size=8, warmup_steps=2, eval_every=4, online_env_steps=120, num_envs=2,
                  frames_per_rollout=40, updates_per_rollout=2, online_eval_every=80, online_max_episode_steps=15,
                  buffer_capacity=50, eval_episodes=2, targets="paper-ends", eval_max_steps=30, lm_weight=0.0,
                  log_every=1, odt_n_embd=32, odt_n_layer=1, odt_n_head=1, odt_n_inner=64),
}


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu", ablations=ABLATIONS)
    import torch
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    from torchrl_lamo import LaMoActor, LaMoInferenceWrapper, make_probabilistic_actor, make_torchrl_odt_actor
    from torchrl_lamo.modules.torchrl_odt import torchrl_odt_parameter_counts
    from torchrl_lamo.trainer.init_from import stochastic_actor_from_run
    from torchrl_lamo.trainer.loop import GeneratorState, StepOptions
    from torchrl_lamo.trainer.online import MaskedOnlineDTLoss, OnlineSchedule, OnlineTrainer, TemperatureState, \
        TrajectoryReplayBuffer
    from torchrl_lamo.trainer.online_rollouts import OnlinePlan, OnlineState, collect_rollout, make_online_env, \
        online_phases, online_return_target
    from torchrl_lamo.trainer.optim import make_optimizer, warmup_constant
    from torchrl_lamo.trainer.session import OfflineSession

    name = policy_name(cfg)
    algorithm, title = ("online-torchrl-odt", "TorchRL online DT") if name == "torchrl-odt" else \
        ("online-lamo", "Online LaMo (ODT)" if name == "lamo" else "Online LaMo w/o pre-training (ODT)")
    s = OfflineSession(cfg, algorithm, title, out_prefix=f"online-{name}").start()
    data, device, task = s.data, s.device, s.task
    plan = OnlinePlan.from_config(cfg)

    # ---- the stochastic policy (a ProbabilisticActor writing "action_pred"): TorchRL's OnlineDTActor,
    # or LaMo from the run folder or fresh; everything below is the same for all of them
    init_info = None
    if cfg.policy == "torchrl-odt":
        policy = model = make_torchrl_odt_actor(
            data.obs_dim, data.act_dim, n_embd=cfg.odt_n_embd, n_layer=cfg.odt_n_layer, n_head=cfg.odt_n_head,
            n_inner=cfg.odt_n_inner, dropout=cfg.odt_dropout, n_positions=ODT_POSITIONS, seed=cfg.seed)
        params = torchrl_odt_parameter_counts(model)
    else:
        if cfg.init_from:  # the run's weights, a fresh log-std head
            model, init_info = stochastic_actor_from_run(cfg.init_from, data.obs_dim, data.act_dim)
        else:
            model = LaMoActor(_lamo_config(cfg, data, task))
        policy, params = make_probabilistic_actor(model, low=-1.0, high=1.0), model.parameter_counts()
    model, policy = model.to(device), policy.to(device)
    s.print(f"policy {name}: params total {params['total']:,}, trainable {params['trainable']:,}")
    loss = MaskedOnlineDTLoss(policy, alpha_init=cfg.alpha_init, target_entropy=-float(data.act_dim))
    alpha_opt = torch.optim.Adam([loss.log_alpha], lr=cfg.alpha_lr, betas=(0.9, 0.999))
    corpus, lang_gen = _language_corpus(cfg), torch.Generator().manual_seed(cfg.seed + 7)

    # ---- trajectory buffer: the offline trajectories first
    buffer = TrajectoryReplayBuffer(cfg.buffer_capacity, context_len=cfg.context_len, batch_size=cfg.batch_size,
                                    return_scale=data.return_scale, max_ep_len=data.max_ep_len,
                                    generator=torch.Generator().manual_seed(cfg.seed + 1))
    kept = buffer.add_offline(data.storage_data, data.episode_lengths, data.episode_returns)
    s.print(f"replay buffer: {kept} offline trajectories of {data.num_trajectories} (capacity {cfg.buffer_capacity})")

    # ---- exploration: a Collector over a SerialEnv, ODT's fixed online target
    online_target = online_return_target(s.targets, cfg.online_target)
    explorer = LaMoInferenceWrapper(policy, context_len=cfg.context_len, target_return=online_target,
                                    return_scale=data.return_scale, action_low=-1.0, action_high=1.0,
                                    obs_dim=data.obs_dim, act_dim=data.act_dim)
    env = make_online_env(task.env_id, cfg.num_envs, explorer, data, cfg.online_max_episode_steps or task.max_ep_len)
    collector = Collector(env, explorer, frames_per_batch=cfg.frames_per_rollout, total_frames=-1,
                          reset_at_each_iter=True, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)  # the wrapper's env_transforms are all it needs
    online = OnlineState()

    # ---- the trainer: ODT's schedule (end of the offline phase, then every so many env steps)
    optimizer = make_optimizer(model.parameters(), cfg.lr, cfg.weight_decay, cfg.adam_eps)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)
    evaluator = s.evaluator(context_len=cfg.eval_context_len)
    trainer: OnlineTrainer | None = None

    def header():
        evals = trainer.state.evals if trainer is not None else []
        phases = online_phases(evals, plan, online, buffer, target_return=online_target, init_info=init_info)
        return s.header(params, {"policy": name, "init_from": init_info, **phases})

    schedule = OnlineSchedule.from_config(cfg, offline_steps=plan.offline_steps,
                                          online_eval_steps=plan.online_eval_steps)
    checkpoint = s.checkpoint_contents({"buffer": buffer, "temperature": TemperatureState(loss.log_alpha, alpha_opt),
                                        "online": online, "language_rng": GeneratorState(lang_gen)},
                                       getattr(model, "trainable_state_dict", None),
                                       getattr(model, "load_trainable_state_dict", None))
    trainer = OnlineTrainer(
        run=s.run, model=model, optimizer=optimizer, scheduler=scheduler, header=header, schedule=schedule,
        evaluate=lambda round_index: evaluator.evaluate(policy, round_index=round_index),
        options=StepOptions(batch_size=cfg.batch_size, grad_clip=cfg.grad_clip,
                            autocast_dtype=s.autocast_dtype, device=device),
        checkpoint=checkpoint, logger=s.logger, dist=s.dist, run_path=s.run_path, progress=cfg.progress, name=s.name)
    if cfg.resume:
        trainer.resume()

    try:
        for step in trainer.steps():
            if step >= plan.offline_steps:  # online phase: a rollout before each updates_per_rollout updates
                rollout = plan.rollout_at(step)
                if rollout is not None:
                    collect_rollout(collector, env, model, buffer, online, seed=cfg.seed, rollout=rollout)
                batch = buffer.sample().to(device)
            else:  # offline phase: ODT's pre-training on the offline segments
                batch = data.sample().to(device)
            with trainer.autocast():
                out = loss(batch)
                terms = {"loss_log_likelihood": out["loss_log_likelihood"], "loss_entropy": out["loss_entropy"]}
                if corpus is not None and cfg.lm_weight > 0:
                    ids = corpus.sample(cfg.lm_batch_size, lang_gen).to(device)
                    terms["loss_language"] = cfg.lm_weight * model.backbone.language_loss(ids)
            # The temperature's own step (ODT: Adam, outside the policy's gradient clipping).
            alpha_opt.zero_grad(set_to_none=True)
            out["loss_alpha"].backward()
            alpha_opt.step()
            trainer.update({**terms, "entropy": out["entropy"], "alpha": out["alpha"]})
    finally:
        collector.shutdown()
    return s.report(trainer.finish())


def policy_name(cfg: Config) -> str:
    """What runs, for the record: ``torchrl-odt``, ``lamo`` (the LM's pre-trained weights loaded) or
    ``lamo-no-pretrain`` (a random-init LM); with ``--init-from``, the run folder's actor decides."""
    if cfg.policy == "torchrl-odt":
        return "torchrl-odt"
    from torchrl_lamo.trainer.init_from import run_pretrained

    pretrained = run_pretrained(cfg.init_from) if cfg.init_from else cfg.pretrained
    return "lamo" if pretrained else "lamo-no-pretrain"


def _lamo_config(cfg: Config, data, task):
    """A fresh stochastic LaMo actor's config, from the model flags."""
    from torchrl_lamo import LaMoConfig

    return LaMoConfig(obs_dim=data.obs_dim, act_dim=data.act_dim, backbone=cfg.backbone, pretrained=cfg.pretrained,
                      n_layers=cfg.n_layers, finetune=cfg.finetune, lora_rank=cfg.lora_rank, lora_alpha=cfg.lora_alpha,
                      lora_dropout=cfg.lora_dropout, mlp_embedding=cfg.mlp_embedding, max_ep_len=task.max_ep_len,
                      seed=cfg.seed, stochastic=True)


def _language_corpus(cfg: Config):
    if cfg.lm_weight == 0:
        return None
    from torchrl_lamo import load_tokenizer
    from torchrl_lamo.datasets import LanguageCorpus

    try:
        tokenizer = load_tokenizer(cfg.backbone)
    except ValueError as err:
        raise UsageError(f"--lm-weight {cfg.lm_weight} needs the backbone's tokenizer: {err}") from None
    return LanguageCorpus(tokenizer, source=cfg.lm_source, block_len=cfg.lm_block_len)


if __name__ == "__main__":
    cli(main)
