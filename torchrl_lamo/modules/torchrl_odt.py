"""TorchRL's own online Decision Transformer, built as TorchRL's ``online_dt.py`` builds it, so
that it runs in this package's online loop as the baseline beside a LaMo actor.

TorchRL's ``make_odt_model`` (``sota-implementations/decision_transformer/utils.py``) wraps
``OnlineDTActor`` (a GPT-2 of its own, random init, learned positions, no timestep embedding or
attention mask) in a ``TensorDictModule`` writing ``loc``/``scale``, in a ``ProbabilisticActor``
with a ``TanhNormal`` (``tanh_loc=False``, ``upscale=5``) on [-1, 1]. The one difference is
where the weights come from: a ``seed`` of their own, drawn apart from the global stream (as a
LaMo actor's from ``LaMoConfig.seed``), so building the model leaves the run's RNG untouched.
"""

from __future__ import annotations

import torch

__all__ = ["ODT_POSITIONS", "make_torchrl_odt_actor", "torchrl_odt_parameter_counts"]

# The GPT-2 n_positions of TorchRL's odt_config.yaml: a learned table over the 3K tokens of a
# context of K steps, so K is at most ODT_POSITIONS // 3.
ODT_POSITIONS = 1024


def make_torchrl_odt_actor(obs_dim: int, act_dim: int, *, n_embd: int = 512, n_layer: int = 4, n_head: int = 4,
                           n_inner: int = 2048, dropout: float = 0.1, n_positions: int = ODT_POSITIONS,
                           seed: int = 0):
    """A ``ProbabilisticActor`` (observation, action, return_to_go -> ``action_pred``) around
    TorchRL's ``OnlineDTActor``; the defaults are TorchRL's ``odt_config.yaml`` (ODT's paper).
    ``dropout`` is the residual and attention dropout, ``n_positions`` the length of the learned
    position table (3 tokens a step), ``seed`` draws the initial weights."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import OnlineDTActor, ProbabilisticActor, TanhNormal

    transformer = dict(n_embd=n_embd, n_layer=n_layer, n_head=n_head, n_inner=n_inner, activation="relu",
                       n_positions=n_positions, resid_pdrop=dropout, attn_pdrop=dropout)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = OnlineDTActor(state_dim=obs_dim, action_dim=act_dim, transformer_config=transformer)
    module = TensorDictModule(net, in_keys=["observation", "action", "return_to_go"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action_pred"],
                              distribution_class=TanhNormal,
                              distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False, "upscale": 5.0},
                              cache_dist=False, return_log_prob=False)


def torchrl_odt_parameter_counts(policy) -> dict[str, int]:
    """The parameter counts of :func:`make_torchrl_odt_actor`'s policy in the keys of
    ``LaMoActor.parameter_counts()`` (everything trains; the "backbone" is its GPT-2)."""
    from torchrl.modules import OnlineDTActor

    net = next(m for m in policy.modules() if isinstance(m, OnlineDTActor))
    n = sum(p.numel() for p in net.parameters())
    n_gpt = sum(p.numel() for p in net.transformer.transformer.parameters())
    return {"total": n, "trainable": n, "backbone_trainable": n_gpt, "backbone_total": n_gpt}
