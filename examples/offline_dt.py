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
segment, padding included. The evaluator runs the ``ProbabilisticActor`` directly (in
deterministic mode). Results use the same ``results.json`` schema as LaMo.

    python examples/offline_dt.py --preset cpu
    python examples/offline_dt.py --preset paper --env hopper --ratio 0.01 --seed 0
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning (see offline_lamo.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from dataclasses import dataclass, field  # noqa: E402

from torchrl_lamo.utils import cuda_present  # noqa: E402
from torchrl_lamo.trainer.config import BaseConfig, UsageError, cli, parse_config  # noqa: E402


@dataclass
class Config(BaseConfig):
    # model (TorchRL DT example defaults)
    n_embd: int = field(default=128, metadata={"help": "GPT-2 width"})
    n_layer: int = field(default=3, metadata={"help": "GPT-2 blocks"})
    n_head: int = field(default=1, metadata={"help": "attention heads"})
    n_inner: int = field(default=512, metadata={"help": "MLP width"})
    dropout: float = field(default=0.1, metadata={"help": "residual and attention dropout"})
    # optimisation (TorchRL DT example: Adam)
    weight_decay: float = field(default=5e-4, metadata={"help": "Adam weight decay"})
    warmup_steps: int = field(default=10_000, metadata={"help": "linear warm-up steps, then constant"})

    def validate(self) -> None:
        super().validate()
        for name in ("n_embd", "n_layer", "n_head", "n_inner"):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be >= 1.")
        if self.n_embd % self.n_head:
            raise UsageError(f"--n-embd {self.n_embd} does not split into --n-head {self.n_head} heads; use a "
                             "multiple of the head count.")
        if not 0 <= self.dropout < 1:
            raise UsageError(f"--dropout {self.dropout}: must be in [0, 1).")
        if 3 * self.context_len > DT_POSITIONS:
            raise UsageError(f"--context-len {self.context_len}: 3 x K = {3 * self.context_len} tokens, but TorchRL's DT "
                             f"has a learned table of {DT_POSITIONS} positions; use --context-len "
                             f"{DT_POSITIONS // 3} or less.")

    def train_memory(self, task):
        # activations kept for backward: at least ~12 x width values per token and block, 2 bytes each
        per_token = self.n_embd * (12 * self.n_layer + 8) * 2
        return [("batch_size", self.batch_size, self.segment_bytes(task) + 3 * self.context_len * per_token)]


DT_POSITIONS = 1024  # the GPT-2 n_positions of the model built in main()


PRESETS = {
    "paper": dict(steps=100_000, eval_every=2500, eval_episodes=20, targets="paper", batch_size=64, context_len=20),
    # Same data, budget and evaluation as offline_lamo.py --preset cpu.
    "cpu": dict(precision="fp32", steps=400, warmup_steps=50, lr=3e-4, batch_size=16, context_len=10, eval_every=200, eval_episodes=5,
                targets="paper-ends", generate_transitions=50_000),
    "smoke": dict(precision="fp32", n_embd=32, n_layer=1, n_head=1, n_inner=64, context_len=5, batch_size=8, steps=6, warmup_steps=2,
                  eval_every=3, eval_episodes=2, targets="paper-ends", eval_max_steps=30, log_every=1),
}


def main(argv=None) -> dict:
    cfg = parse_config(Config, PRESETS, argv, description=__doc__.split("\n")[0],
                       default_preset=lambda: "paper" if cuda_present() else "cpu")
    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded
    from torchrl.modules import DTActor, ProbabilisticActor, TanhDelta
    from torchrl.objectives import DTLoss

    from torchrl_lamo.trainer.optim import warmup_constant
    from torchrl_lamo.trainer.session import OfflineSession

    s = OfflineSession(cfg, "torchrl-dt", "TorchRL DT", out_prefix="dt", data_parallel=True).start()
    data, device = s.data, s.device

    # ---- model: TorchRL's DTActor in a ProbabilisticActor with a TanhDelta head (as TorchRL's example)
    transformer = dict(n_embd=cfg.n_embd, n_layer=cfg.n_layer, n_head=cfg.n_head, n_inner=cfg.n_inner,
                       activation="relu", n_positions=DT_POSITIONS, resid_pdrop=cfg.dropout, attn_pdrop=cfg.dropout)
    net = DTActor(state_dim=data.obs_dim, action_dim=data.act_dim, transformer_config=transformer)
    spec = Bounded(low=-torch.ones(data.act_dim), high=torch.ones(data.act_dim), shape=(data.act_dim,))
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation", "action", "return_to_go"], out_keys=["param"]),
        in_keys=["param"], out_keys=["action_pred"], spec=spec, distribution_class=TanhDelta,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high}, return_log_prob=False,
        cache_dist=False).to(device)
    loss_module = DTLoss(actor, loss_function="l2")
    loss_module.set_keys(action_target="action", action_pred="action_pred")
    train_loss = s.distribute(loss_module)  # DistributedDataParallel under torchrun, else loss_module
    n_params = sum(p.numel() for p in actor.parameters())
    n_gpt = sum(p.numel() for p in net.transformer.transformer.parameters())
    params = {"total": n_params, "trainable": n_params, "backbone_trainable": n_gpt, "backbone_total": n_gpt}
    s.print(f"params: total {n_params:,} (all trainable)")

    # ---- optimiser: TorchRL's example (Adam on the loss module's functional params)
    optimizer = torch.optim.Adam(loss_module.actor_network_params.flatten_keys().values(), lr=cfg.lr,
                                 weight_decay=cfg.weight_decay, eps=1e-8)
    scheduler = warmup_constant(optimizer, cfg.warmup_steps)
    trainer = s.trainer(actor, optimizer, scheduler, params=params, trainable_state=actor.state_dict,
                        load_trainable_state=actor.load_state_dict)

    # ---- the loop
    for _ in trainer.steps():
        with trainer.autocast():
            out = train_loss(data.sample().to(device))
        trainer.update({"loss_action": out["loss"]})
    return s.report(trainer.finish())


if __name__ == "__main__":
    cli(main)
