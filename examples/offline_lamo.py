"""LaMo: offline RL with a LoRA-adapted pre-trained language model (ICLR 2024), one file.

Trains a :class:`torchrl_lamo.LaMoActor` (Decision Transformer on a pre-trained LM, LoRA
on Q/K/V, MLP embeddings) with :class:`torchrl_lamo.LaMoLoss` (action MSE + lambda x
next-token CE) on a ratio-subsampled D4RL-style dataset, and evaluates it the paper's
way (every ``eval_every`` steps, ``eval_episodes`` per target return, all episodes of a
round stepped together in one batched TorchRL env). Outputs in ``--out``:
``results.json``, ``config.yaml``, ``curve.png``, ``logs/`` and a checkpoint of the
trainable weights.

    python examples/offline_lamo.py --preset cpu                  # < 10 min on 2 CPU cores
    python examples/offline_lamo.py --preset paper --env walker2d --ratio 0.01 --seed 0
    python examples/offline_lamo.py --resume runs/lamo-hopper-r1-s0      # continue a stopped run
    python examples/offline_lamo.py --config runs/lamo-hopper-r1-s0/config.yaml --out runs/again

The paper's ablations are one flag away (on any preset), e.g. the paper's DT baseline (a small
random GPT-2 trained fully) and "LaMo w/o pre-training":
    python examples/offline_lamo.py --preset paper --ablation dt-paper
    python examples/offline_lamo.py --preset cpu --ablation no-pretrain
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning. On a shared or
# small CPU, spinning threads wait for descheduled siblings in every parallel region
# (measured 10.0 s -> 1.2 s per cpu-preset step on 2 busy cores; benchmarks/README.md).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dataclasses import dataclass, field  # noqa: E402
from typing import Literal  # noqa: E402

from torchrl_lamo.utils import cuda_present  # noqa: E402
from torchrl_lamo.trainer.config import (BaseConfig, UsageError, cli, paper_backbone, paper_task_row,  # noqa: E402
                                         parse_config)


@dataclass
class Config(BaseConfig):
    # model
    backbone: str = field(default="gpt2", metadata={"help": "LM backbone: hub id, local dir, .gguf or built-in name"})
    pretrained: bool = field(default=True, metadata={"help": "load the LM's pre-trained weights"})
    n_layers: int | None = field(default=None, metadata={"help": "keep only the first N LM blocks"})
    finetune: Literal["lora", "full", "frozen"] = field(default="lora", metadata={"help": "what of the LM trains"})
    lora_rank: int = field(default=16, metadata={"help": "LoRA rank for each of Q, K, V"})
    lora_alpha: float = field(default=32.0, metadata={"help": "LoRA alpha"})
    lora_dropout: float = field(default=0.1, metadata={"help": "LoRA dropout"})
    mlp_embedding: bool = field(default=True, metadata={"help": "residual-MLP embeddings and MLP head"})
    adam_eps: float = field(default=1e-6, metadata={"help": "AdamW eps"})
    # language loss
    lm_weight: float = field(default=0.1, metadata={"help": "lambda of the language loss (0: none)"})
    lm_batch_size: int = field(default=2, metadata={"help": "token blocks per step"})
    lm_block_len: int = field(default=1024, metadata={"help": "tokens per block"})
    lm_source: Literal["auto", "wikitext", "python-docs", "pydoc"] = field(
        default="auto", metadata={"help": "language corpus (auto: WikiText-103 where reachable)"})
    lm_max_blocks: int | None = field(default=None, metadata={"help": "use only the first N corpus blocks"})
    lm_heldout_blocks: int = field(default=0, metadata={
        "help": "hold out the corpus's last N blocks (never trained on) and report the LM's CE on them at each "
                "evaluation: its language ability (0: off)"})
    lm_attn_dropout: bool = field(default=True, metadata={
        "help": "attention dropout on the language batch as in training (paper); off: faster on CPU"})
    alignment_weight: float = field(default=0.0, metadata={
        "help": "Wiki-RL's embedding-alignment term: pull the RL tokens towards k-means centroids of the LM's word "
                "embeddings (0: off; the wiki-rl ablation: 0.1)"})
    alignment_clusters: int = field(default=1000, metadata={"help": "k-means centroids of the alignment term"})
    alignment_anneal_steps: int = field(default=5000, metadata={
        "help": "the alignment weight decays (sigmoid) to ~0 over this many steps, half at the middle (Wiki-RL)"})
    eval_action: Literal["sample", "argmax"] = field(default="sample", metadata={
        "help": "discrete actions (Atari) in evaluation: a sample of the logits' softmax (DT's protocol) or their "
                "argmax (LaMo's released code; the paper preset on Atari); ignored for continuous actions"})
    ablation: str | None = field(default=None, metadata={
        "help": "one of the paper's ablations on top of the preset: " + ", ".join(
            ["no-pretrain", "full", "frozen", "linear", "lm0", "lm1", "dt-paper", "wiki-rl"])})

    def validate(self) -> None:
        super().validate()
        if self.lm_heldout_blocks < 0:
            raise UsageError(f"--lm-heldout-blocks {self.lm_heldout_blocks}: must be >= 0.")
        for name in ("lora_rank", "lm_batch_size", "lm_block_len"):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be >= 1.")
        if self.n_layers is not None and self.n_layers < 1:
            raise UsageError(f"--n-layers {self.n_layers}: must be >= 1 (or omitted for all blocks).")
        if self.alignment_weight < 0:
            raise UsageError(f"--alignment-weight {self.alignment_weight}: must be >= 0 (Wiki-RL uses 0.1).")
        if self.alignment_clusters < 1 or self.alignment_anneal_steps < 1:
            raise UsageError("--alignment-clusters and --alignment-anneal-steps must be >= 1.")
        if self.lm_weight < 0:
            raise UsageError(f"--lm-weight {self.lm_weight}: must be >= 0 (the paper uses 0, 0.1, 1).")
        if not 0 <= self.lora_dropout < 1:
            raise UsageError(f"--lora-dropout {self.lora_dropout}: must be in [0, 1).")
        if self.lora_alpha <= 0:
            raise UsageError(f"--lora-alpha {self.lora_alpha}: must be > 0 (the paper uses 32).")
        if self.lm_max_blocks is not None and self.lm_max_blocks < 1:
            raise UsageError(f"--lm-max-blocks {self.lm_max_blocks}: must be >= 1 (or omitted for all blocks).")
        self._check_backbone()

    def _check_backbone(self) -> None:
        """What the LM's config alone tells (no weights are read): the name resolves, it has the
        blocks, positions and tokenizer this config asks of it."""
        lm = _lm_info(self.backbone)
        if lm.random_only and self.pretrained:
            raise UsageError(f"--backbone {self.backbone} is a random architecture without pre-trained weights; add "
                             "--no-pretrained, or choose a pre-trained LM such as smollm2-135m (offline) or gpt2.")
        if self.n_layers is not None and self.n_layers > lm.n_layers:
            raise UsageError(f"--n-layers {self.n_layers}: the backbone {self.backbone} has only {lm.n_layers} blocks; "
                             f"use --n-layers {lm.n_layers} or less (or omit it for all).")
        kind = "its learned position table" if lm.learned_positions else "its rotary positions were trained"
        if lm.positions and 3 * self.context_len > lm.positions:
            raise UsageError(f"--context-len {self.context_len}: 3 x K = {3 * self.context_len} tokens, but "
                             f"{self.backbone} takes at most {lm.positions} positions ({kind} up to that); use "
                             f"--context-len {lm.positions // 3} or less.")
        if self.lm_weight > 0 or self.lm_heldout_blocks > 0:
            if lm.random_only:
                raise UsageError(f"--lm-weight {self.lm_weight} / --lm-heldout-blocks {self.lm_heldout_blocks} need the "
                                 f"backbone's tokenizer, and {self.backbone} is a random test architecture without one. "
                                 "Use --lm-weight 0 --lm-heldout-blocks 0 with this backbone.")
            if lm.positions and self.lm_block_len > lm.positions:
                raise UsageError(f"--lm-block-len {self.lm_block_len}: {self.backbone} takes at most {lm.positions} "
                                 f"positions ({kind} up to that); use --lm-block-len {lm.positions} or less.")
        if self.alignment_weight > 0 and lm.vocab_size and self.alignment_clusters > lm.vocab_size:
            raise UsageError(f"--alignment-clusters {self.alignment_clusters}: {self.backbone} has only {lm.vocab_size} "
                             "token embeddings; use fewer centroids.")

    def train_memory(self, task):
        # The activations kept for backward: at least ~12 x width values per token and block
        # (attention input/output, the MLP's 4 x width, norms), 2 bytes each (bf16 at least).
        lm = _lm_info(self.backbone)
        blocks = self.n_layers or lm.n_layers
        per_token = lm.width * (12 * blocks + 8) * 2
        needs = [("batch_size", self.batch_size, self.segment_bytes(task) + 3 * self.context_len * per_token)]
        if self.lm_weight > 0 or self.lm_heldout_blocks > 0:
            needs.append(("lm_batch_size", self.lm_batch_size, self.lm_block_len * per_token))
        return needs


def _lm_info(name: str):
    """The backbone's facts from its config (cached: validation asks several times)."""
    from torchrl_lamo.utils import BackboneNotFound, OFFLINE_NAMES, describe_backbone

    if name not in _LM_INFO:
        try:
            _LM_INFO[name] = describe_backbone(name)
        except BackboneNotFound as err:
            raise UsageError(f"--backbone {name}: {err}. Give a Hugging Face hub id, a local model folder, a .gguf "
                             f"file, or one of the names that work offline: {', '.join(OFFLINE_NAMES)}.") from None
    return _LM_INFO[name]


_LM_INFO: dict = {}


PRESETS = {
    # The paper's settings (GPT-2 small; needs the Hugging Face hub or a local copy of gpt2), with the
    # task's own row of the paper's table (lr, weight decay, K, steps, batch, LoRA rank): Walker2d's
    # weight decay is 1e-4, the other MuJoCo tasks' 1e-5. GPT-2 medium where the paper used it (Kitchen
    # complete at ratio 0.3, partial at 1).
    "paper": lambda env, ratio=None: dict(
        backbone=paper_backbone(env, ratio), pretrained=True, finetune="lora", warmup_steps=2500, grad_clip=0.25, eval_every=2500,
        eval_episodes=20, targets="paper", lm_weight=0.1, lm_batch_size=2, lm_block_len=1024, lm_heldout_blocks=8,
        **paper_task_row(env, "lr", "weight_decay", "context_len", "steps", "batch_size", "lora_rank")),
    # < 10 min on 2 CPU cores, dataset generation included: the offline SmolLM2-135M (first 2 of its
    # 30 blocks, LoRA), short contexts and batches, a larger learning rate for the short budget, and
    # no language term (lambda = 0 is one of the paper's settings; on this CPU the term costs more
    # than the RL step, see docs/training.md). fp32 keeps the README's measured figures; --precision auto
    # takes bf16 on CPUs with AMX (~1.7x per step, benchmarks/README.md). A 50K-transition hopper-medium
    # (its own Minari id, torchrl_lamo/hopper/medium-50k-seed0-v0) is generated if none is found.
    "cpu": dict(precision="fp32", backbone="smollm2-135m", pretrained=True, n_layers=2, finetune="lora", context_len=10, batch_size=16,
                lr=3e-4, steps=400, warmup_steps=50, eval_every=200, eval_episodes=5, targets="paper-ends",
                lm_weight=0.0, generate_transitions=50_000, log_every=10),
    # Seconds: a tiny random GPT-2, a few steps, short episodes (tests).
    "smoke": dict(precision="fp32", backbone="gpt2-tiny", pretrained=False, finetune="lora", context_len=5, batch_size=8, steps=6,
                  warmup_steps=2, eval_every=3, eval_episodes=2, targets="paper-ends", eval_max_steps=30,
                  lm_weight=0.0, log_every=1),
}


class _ByTask(dict):
    """A preset (its MuJoCo values, readable as a dict) with overrides for the Atari and the Kitchen
    tasks: parse_config calls it with --env. docs/atari.md, docs/kitchen.md."""

    def __init__(self, base, atari: dict, kitchen: dict | None = None):
        super().__init__(base if isinstance(base, dict) else {})
        self.base, self.atari, self.kitchen = base, atari, kitchen or {}

    def __call__(self, env: str, ratio: float | None = None) -> dict:
        from torchrl_lamo.envs.tasks import get_task

        values = self.base(env, ratio) if callable(self.base) and not isinstance(self.base, dict) else dict(self)
        try:
            task = get_task(env)
        except ValueError:
            return values  # validation reports the unknown env
        return {**values, **(self.atari if task.is_atari else self.kitchen if task.is_kitchen else {})}


# Atari (breakout, qbert, pong): the paper preset's row already holds the game's lr, weight decay, K=30,
# steps, batch 128 and LoRA rank 32; evaluation plays full games (27,000 agent steps at most). The cpu
# preset: the first 2 SmolLM2 blocks and the DQN CNN, short contexts, 1,500 steps (400 do not beat random:
# docs/atari.md), 50K generated transitions, one evaluation capped at 2,500 steps (a policy that never
# serves would otherwise run 27,000).
# LaMo's own Atari code also clips gradients at 1.0 and runs LoRA at rank 32 (the row), alpha 32 and no
# LoRA dropout. Its minGPT token-count warm-up + cosine schedule is not reproduced (docs/atari.md says why).
PRESETS["paper"] = _ByTask(PRESETS["paper"], atari=dict(eval_max_steps=27_000, eval_action="argmax", grad_clip=1.0,
                                                        lora_alpha=32.0, lora_dropout=0.0))
# Kitchen (cpu preset): 2,000 steps evaluated every 250; at the MuJoCo 400 steps no method completed a
# subtask on the scripted kitchen-partial (benchmarks/grids/cpu_kitchen.yaml, docs/kitchen.md).
KITCHEN_CPU = dict(steps=2000, eval_every=250)
PRESETS["cpu"] = _ByTask(PRESETS["cpu"], atari=dict(
    context_len=8, batch_size=16, lr=1e-3, weight_decay=1e-2, lora_rank=32, steps=1500, warmup_steps=50,
    eval_every=1500, eval_episodes=3, eval_max_steps=2500, generate_transitions=50_000), kitchen=KITCHEN_CPU)
PRESETS["smoke"] = _ByTask(PRESETS["smoke"], atari=dict(eval_max_steps=30))

# The paper's ablations, each one flag away from LaMo at any budget (--preset X --ablation Y).
ABLATIONS = {
    "no-pretrain": dict(pretrained=False),  # "LaMo w/o pre-training": same architecture, random init
    "full": dict(finetune="full"),          # full fine-tuning instead of LoRA
    "frozen": dict(finetune="frozen"),      # LM frozen, only embeddings and head train
    "linear": dict(mlp_embedding=False),    # linear embeddings and linear + tanh head (the original DT's)
    "lm0": dict(lm_weight=0.0),             # no language term
    "lm1": dict(lm_weight=1.0),             # language term weight 1
    # The paper's DT: the original DT's 3-layer width-128 GPT-2, random init, trained fully.
    "dt-paper": dict(backbone="dt-paper", pretrained=False, finetune="full", mlp_embedding=False, lm_weight=0.0,
                     n_layers=3, eval_action="sample"),  # DT's Atari evaluation samples
    # Wiki-RL (Reid et al. 2022), the paper's other LM baseline: the pre-trained LM fully fine-tuned,
    # linear embeddings, the language term (their co_lambda 0.1) and their embedding-alignment term
    # (weight 0.1, 1000 centroids, annealed over 5000 steps). Differences: docs/baselines.md.
    "wiki-rl": dict(pretrained=True, finetune="full", mlp_embedding=False, lm_weight=0.1, alignment_weight=0.1),
}


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu", ablations=ABLATIONS)
    # Heavy imports after the config is checked: --help and bad flags answer in about a second.
    import torch

    from torchrl_lamo import LaMoActor, LaMoConfig, LaMoLoss
    from torchrl_lamo.utils import per_rank
    from torchrl_lamo.objectives.alignment import alignment_anneal
    from torchrl_lamo.utils import language_seed
    from torchrl_lamo.trainer.loop import GeneratorState
    from torchrl_lamo.trainer.optim import make_optimizer, warmup_constant
    from torchrl_lamo.trainer.session import OfflineSession

    s = OfflineSession(cfg, "lamo", f"LaMo ({cfg.ablation})" if cfg.ablation else "LaMo",
                       out_prefix=f"lamo-{cfg.ablation}" if cfg.ablation else None, data_parallel=True).start()
    data, device = s.data, s.device

    # ---- model: the LaMo actor on the LM backbone, and its loss
    # The data's shape picks the token modules: stacked frames (Atari) take the CNN encoder and a
    # head over the discrete actions, and, as in the reference Atari code, a timestep table sized
    # by the data's largest timestep.
    frames = len(data.obs_shape) == 3
    data_kwargs = ({"obs_shape": data.obs_shape, "state_encoder": "cnn"} if frames else {}) | (
        {"action_space": "discrete"} if data.num_actions is not None else {})
    actor = LaMoActor(LaMoConfig(
        obs_dim=data.obs_dim, act_dim=data.act_dim, **data_kwargs,
        backbone=cfg.backbone, pretrained=cfg.pretrained,
        n_layers=cfg.n_layers, finetune=cfg.finetune, lora_rank=cfg.lora_rank, lora_alpha=cfg.lora_alpha,
        lora_dropout=cfg.lora_dropout, mlp_embedding=cfg.mlp_embedding,
        max_ep_len=data.max_timestep + 1 if frames else s.task.max_ep_len,
        seed=cfg.seed, language_attn_dropout=cfg.lm_attn_dropout)).to(device)
    if s.autocast_dtype == torch.bfloat16:  # frozen LM weights stored in bf16 once (autocast re-cast them per call)
        actor.cast_frozen_(torch.bfloat16)
    params = actor.parameter_counts()
    s.print(f"params: total {params['total']:,}, trainable {params['trainable']:,} "
          f"(backbone {params['backbone_trainable']:,} of {params['backbone_total']:,})")
    lamo_loss = LaMoLoss(actor, lm_weight=cfg.lm_weight, alignment_weight=cfg.alignment_weight,
                         alignment_centers=_alignment_centers(actor, cfg))
    loss_module = s.distribute(lamo_loss, actor)  # DDP (or --fsdp) under torchrun

    # ---- language stream of the auxiliary loss (seeded per rank, checkpointed with the run)
    corpus, lang_gen = _language_corpus(cfg), torch.Generator().manual_seed(language_seed(s.seed))
    lm_batch = per_rank(cfg.lm_batch_size, s.dist, "--lm-batch-size") if corpus is not None else 0

    # ---- optimiser: one AdamW group, linear warm-up then constant
    optimizer = make_optimizer(actor.parameters(), cfg.lr, cfg.weight_decay, cfg.adam_eps)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)
    trainer = s.trainer(actor, optimizer, scheduler, params=params, stateful={"language_rng": GeneratorState(lang_gen)},
                        extra_header={"corpus": corpus.info() if corpus is not None else None,
                                      # bf16-stored frozen weights: the held-out CE runs in bf16 too
                                      "heldout_language_ce_dtype": str(actor.backbone.frozen_dtype or torch.float32)},
                        trainable_state=actor.trainable_state_dict,
                        load_trainable_state=actor.load_trainable_state_dict,
                        extra_evaluate=_heldout_language_ce(actor, corpus, cfg.lm_batch_size, device))

    # ---- the loop
    for step in trainer.steps():
        if cfg.alignment_weight > 0:  # Wiki-RL's schedule of its alignment term
            lamo_loss.alignment_scale = alignment_anneal(step, cfg.alignment_anneal_steps)
        batch = data.sample().to(device)
        if corpus is not None:
            batch.set_non_tensor("language_input_ids", corpus.sample(lm_batch, lang_gen))
        with trainer.autocast():
            out = loss_module(batch)
        trainer.update({k: out[k] for k in lamo_loss.out_keys})
    return s.report(trainer.finish())


def _alignment_centers(actor, cfg: Config):
    """Centroids of the LM's word embeddings for the alignment term (cached; a property of the LM,
    so seed 0 whatever the run's seed)."""
    if cfg.alignment_weight == 0:
        return None
    from torchrl_lamo.objectives.alignment import token_table_centroids

    table = actor.backbone.lm.get_input_embeddings().weight
    if cfg.alignment_clusters > table.shape[0]:
        raise UsageError(f"--alignment-clusters {cfg.alignment_clusters}: the LM has only {table.shape[0]} "
                         "token embeddings; use fewer centroids.")
    return token_table_centroids(table, cfg.alignment_clusters, seed=0)


def _heldout_language_ce(actor, corpus, batch_size: int, device):
    """At each evaluation: the LM's next-token CE on the held-out blocks (eval mode, no grad)."""
    if corpus is None or len(corpus.heldout) == 0:
        return None
    import torch

    def evaluate() -> dict[str, float]:
        was_training = actor.training
        actor.eval()
        total, n = 0.0, 0
        try:
            with torch.no_grad():
                for i in range(0, len(corpus.heldout), batch_size):
                    ids = corpus.heldout[i:i + batch_size].to(device)
                    total += float(actor.backbone.language_loss(ids)) * len(ids)
                    n += len(ids)
        finally:
            actor.train(was_training)
        return {"heldout_language_ce": total / n}

    return evaluate


def _language_corpus(cfg: Config):
    if cfg.lm_weight == 0 and cfg.lm_heldout_blocks == 0:
        return None  # no language forward at all (the reference code runs it even at lambda 0)
    from torchrl_lamo import load_tokenizer
    from torchrl_lamo.datasets import LanguageCorpus

    try:
        tokenizer = load_tokenizer(cfg.backbone)
    except ValueError as err:
        raise UsageError(f"--lm-weight {cfg.lm_weight} / --lm-heldout-blocks {cfg.lm_heldout_blocks} need the "
                         f"backbone's tokenizer: {err} Use --lm-weight 0 --lm-heldout-blocks 0 with this backbone.") \
            from None
    try:
        corpus = LanguageCorpus(tokenizer, source=cfg.lm_source, block_len=cfg.lm_block_len,
                                max_blocks=cfg.lm_max_blocks, heldout_blocks=cfg.lm_heldout_blocks)
    except ValueError as err:
        raise UsageError(f"--lm-heldout-blocks {cfg.lm_heldout_blocks}: {err}") from None
    print(f"language corpus: {corpus.source}, {len(corpus)} blocks of {cfg.lm_block_len} tokens")
    return corpus


if __name__ == "__main__":
    cli(main)
