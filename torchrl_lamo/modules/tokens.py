"""The parts that turn a timestep into LM tokens and a hidden state back into an action.

A :class:`~torchrl_lamo.LaMoActor` has one module of each kind, chosen by its config
(:func:`make_state_encoder`, :func:`make_action_embedding`, :func:`make_action_head`) or
passed in by the user:

* state encoders ``[N, *obs_shape] -> [N, hidden]``: LaMo's residual MLP (vectors; the
  paper), a linear map (the original DT), or the DQN-style CNN for stacked frames (LaMo's
  Atari encoder: 3 conv layers, 32/64/64 channels, kernels 8/4/3, strides 4/2/1);
* action embeddings: the same MLP/linear maps for continuous actions, an ``nn.Embedding``
  for discrete ones (an action index per step);
* action heads ``[..., hidden] -> [..., act_dim]``: LaMo's MLP head (no squashing), the
  original DT's linear + tanh, or logits over ``act_dim`` discrete actions.

Each pairs with a loss: continuous heads with the masked MSE, the logits head with the
masked cross-entropy (:class:`~torchrl_lamo.LaMoLoss` picks by ``config.action_space``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["ResidualMLPEmbedding", "MLPActionHead", "AtariCNNEncoder", "DiscreteActionEmbedding",
           "make_state_encoder", "make_action_embedding", "make_action_head", "STATE_ENCODERS"]

STATE_ENCODERS = ("mlp", "linear", "cnn")


class ResidualMLPEmbedding(nn.Module):
    """LaMo's MLP embedding: ``y = fc2(GELU(fc1 x)) + fc1 x`` (both of width ``hidden``)."""

    def __init__(self, in_features: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.fc1(x)
        return self.fc2(self.act(h)) + h


class MLPActionHead(nn.Module):
    """LaMo's action head: ``fc2(GELU(fc1 h))``, no output squashing."""

    def __init__(self, hidden: int, act_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(hidden, hidden)
        self.fc2 = nn.Linear(hidden, act_dim)
        self.act = nn.GELU()

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(h)))


class AtariCNNEncoder(nn.Module):
    """Stacked frames ``[N, C, H, W]`` (uint8 or float) -> ``[N, hidden]``: the DQN torso of
    LaMo's Atari model (conv 32/8/4, 64/4/2, 64/3/1, ReLU), then a linear map and tanh."""

    def __init__(self, obs_shape: tuple[int, int, int], hidden: int):
        super().__init__()
        c, h, w = obs_shape
        self.convs = nn.Sequential(
            nn.Conv2d(c, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.convs(torch.zeros(1, c, h, w)).shape[-1]
        self.proj = nn.Sequential(nn.Linear(n_flat, hidden), nn.Tanh())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not x.is_floating_point():
            x = x.float() / 255.0  # raw frames; float frames are taken as already scaled
        return self.proj(self.convs(x))


class DiscreteActionEmbedding(nn.Embedding):
    """An embedding of action indices ``[...]`` or ``[..., 1]`` (int) -> ``[..., hidden]``."""

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        if a.is_floating_point():
            a = a.round()
        a = a.long()
        if a.dim() >= 1 and a.shape[-1] == 1:
            a = a.squeeze(-1)
        return super().forward(a.clamp(0, self.num_embeddings - 1))


def make_state_encoder(kind: str, obs_shape: tuple[int, ...], hidden: int) -> nn.Module:
    if kind == "mlp":
        return ResidualMLPEmbedding(math.prod(obs_shape), hidden)
    if kind == "linear":
        return nn.Linear(math.prod(obs_shape), hidden)
    if kind == "cnn":
        if len(obs_shape) != 3:
            raise ValueError(f"state_encoder='cnn' needs obs_shape (C, H, W), got {obs_shape}.")
        return AtariCNNEncoder(obs_shape, hidden)  # type: ignore[arg-type]
    raise ValueError(f"Unknown state_encoder {kind!r}; choose one of {', '.join(STATE_ENCODERS)}.")


def make_action_embedding(action_space: str, act_dim: int, hidden: int, mlp: bool) -> nn.Module:
    if action_space == "discrete":
        return DiscreteActionEmbedding(act_dim, hidden)
    return ResidualMLPEmbedding(act_dim, hidden) if mlp else nn.Linear(act_dim, hidden)


def make_action_head(action_space: str, act_dim: int, hidden: int, mlp: bool) -> nn.Module:
    if action_space == "discrete":
        return MLPActionHead(hidden, act_dim) if mlp else nn.Linear(hidden, act_dim)  # logits
    return MLPActionHead(hidden, act_dim) if mlp else nn.Sequential(nn.Linear(hidden, act_dim), nn.Tanh())
