"""LaMoActor: a Decision Transformer whose transformer is a pre-trained LM.

Per timestep three tokens are fed, interleaved as (return-to-go, state, action);
the action of step ``t`` is read from the hidden state at the *state* token of
step ``t``, so it sees R_0..R_t, s_0..s_t and a_0..a_{t-1} only.

Two ways to hold the same network (same parameter names, same checkpoints):

* :class:`LaMoNetwork`, a plain ``nn.Module`` (tensors in, tensors out), to wrap in TorchRL's
  ``TensorDictModule`` / ``ProbabilisticActor`` as TorchRL's own ``DTActor`` /
  ``OnlineDTActor`` are (see ``docs/training.md``, "Composing with TorchRL");
* :class:`LaMoActor`, the same network as a TensorDict module with its keys set (what the
  trainer, the evaluator and :class:`~torchrl_lamo.LaMoLoss` use by default).

With ``LaMoConfig(stochastic=True)`` the network also has a log-std head and returns
``(loc, scale)``, the parameters of TorchRL's ``TanhNormal`` (Online Decision Transformer);
:func:`make_probabilistic_actor` puts it in a ``ProbabilisticActor``.

Long because the config, the network and its TensorDict wrapper share one parameter layout and one
checkpoint format and are read together; the run-folder reader at the end (``read_run``, ~90 lines,
what :meth:`LaMoActor.from_run` calls) is the part that could move out.
"""

from __future__ import annotations

import contextlib
import json
import math
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from .backbones import BackboneConfig, LanguageBackbone, load_backbone
from .tokens import (
    STATE_ENCODERS,
    MLPActionHead,
    ResidualMLPEmbedding,
    make_action_embedding,
    make_action_head,
    make_state_encoder,
)

__all__ = ["LaMoConfig", "LaMoNetwork", "LaMoActor", "ResidualMLPEmbedding", "MLPActionHead",
           "make_probabilistic_actor", "find_lamo_network", "read_run"]


@dataclass
class LaMoConfig:
    """Everything that defines a :class:`LaMoActor` (defaults follow the paper).

    Attributes:
        obs_dim, act_dim: observation size (its product for images) and action size (the
            number of actions for ``action_space="discrete"``).
        backbone: backbone name (see :class:`~torchrl_lamo.backbones.BackboneConfig`).
        pretrained: load pre-trained LM weights (``False``: random init, the ablation).
        n_layers: keep only the first ``n_layers`` LM blocks (``None``: all).
        finetune: ``"lora"`` (paper), ``"full"`` or ``"frozen"``.
        lora_rank, lora_alpha, lora_dropout: LoRA on each of Q, K, V.
        mlp_embedding: residual-MLP token embeddings and MLP head (paper); ``False``
            gives the linear embeddings and linear + tanh head of the original DT.
        max_ep_len: size of the timestep embedding table.
        obs_shape: shape of one observation (default ``(obs_dim,)``; ``(C, H, W)`` for frames).
        state_encoder: ``"auto"`` (``"mlp"`` with ``mlp_embedding``, else ``"linear"``),
            ``"mlp"``, ``"linear"`` or ``"cnn"`` (stacked frames); see :mod:`.tokens`.
        action_space: ``"continuous"`` (an action vector, MSE loss) or ``"discrete"``
            (an action index, logits head, cross-entropy loss).
        seed: seed for every random initialisation in the actor.
        language_attn_dropout: keep attention dropout on the language-loss batch (paper,
            default); ``False`` runs that batch without it (see
            :attr:`~torchrl_lamo.backbones.BackboneConfig.language_attn_dropout`).
        stochastic: continuous actions only: add a log-std head (built after every other part,
            so a seed gives the deterministic actor's weights for those parts) and return the
            ``(loc, scale)`` of a ``TanhNormal`` instead of an action (the Online Decision
            Transformer's policy). The mean head then has no output squashing (the
            distribution's tanh squashes). ``False``: the paper's deterministic actor.
        log_std_min, log_std_max: the range the log-std is mapped into (``tanh`` then affine,
            as TorchRL's ``OnlineDTActor``; ODT: -5 and 2).
    """

    obs_dim: int
    act_dim: int
    backbone: str = "gpt2"
    pretrained: bool = True
    n_layers: int | None = None
    finetune: str = "lora"
    lora_rank: int = 16
    lora_alpha: float = 32.0
    lora_dropout: float = 0.1
    mlp_embedding: bool = True
    max_ep_len: int = 1000
    seed: int | None = None
    lora_target_modules: tuple[str, ...] | None = field(default=None)
    obs_shape: tuple[int, ...] | None = None
    state_encoder: str = "auto"
    action_space: str = "continuous"
    language_attn_dropout: bool = True
    stochastic: bool = False
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    def __post_init__(self):
        if self.obs_shape is None:
            self.obs_shape = (self.obs_dim,)
        self.obs_shape = tuple(int(d) for d in self.obs_shape)
        if math.prod(self.obs_shape) != self.obs_dim:
            raise ValueError(f"LaMoConfig.obs_shape {self.obs_shape} does not hold obs_dim={self.obs_dim} values.")
        if self.state_encoder == "auto":
            self.state_encoder = "mlp" if self.mlp_embedding else "linear"
        if self.state_encoder not in STATE_ENCODERS:
            raise ValueError(f"Unknown state_encoder {self.state_encoder!r}; choose one of {STATE_ENCODERS}.")
        if self.action_space not in ("continuous", "discrete"):
            raise ValueError(f"Unknown action_space {self.action_space!r}; choose 'continuous' or 'discrete'.")
        for name in ("obs_dim", "act_dim", "max_ep_len"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LaMoConfig.{name} must be a positive integer, got {value!r}.")
        if self.finetune not in ("lora", "full", "frozen"):
            raise ValueError(f"Unknown finetune mode {self.finetune!r}; choose one of 'lora', 'full', 'frozen'.")
        if self.finetune != "lora" and self.lora_target_modules is not None:
            raise ValueError("lora_target_modules is only meaningful with finetune='lora'.")
        if self.stochastic and self.action_space == "discrete":
            raise ValueError("stochastic=True is for continuous actions; a discrete actor's logits already "
                             "define its distribution (use action_space='continuous' or stochastic=False).")
        if not (math.isfinite(self.log_std_min) and math.isfinite(self.log_std_max)
                and self.log_std_min < self.log_std_max):
            raise ValueError(f"LaMoConfig needs finite log_std_min < log_std_max, got {self.log_std_min!r}, "
                             f"{self.log_std_max!r}.")

    def to_dict(self) -> dict:
        return asdict(self)


# A backbone holds its LoRA adapters in place: two networks on one backbone object would train
# (and save) the same adapters while each believes it owns them. Each backbone records the
# network that adapted it; a second network on it is refused.
_BACKBONE_OWNERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _backbone_owner(backbone: nn.Module) -> nn.Module | None:
    ref = _BACKBONE_OWNERS.get(backbone)
    owner = ref() if ref is not None else None
    return owner if owner is not None and getattr(owner, "backbone", None) is backbone else None


class LaMoNetwork(nn.Module):
    """The LaMo network as a plain ``nn.Module``: tensors in, tensors out.

    ``forward(return_to_go, observation, action, timestep, mask=None)`` with the shapes of
    :class:`LaMoActor` returns ``action_pred`` ``[*B, K, act_dim]``, or ``(loc, scale)``
    (both ``[*B, K, act_dim]``) with ``LaMoConfig(stochastic=True)``. Wrap it as TorchRL wraps
    its ``DTActor`` / ``OnlineDTActor``::

        net = LaMoNetwork(LaMoConfig(obs_dim=11, act_dim=3, stochastic=True))
        module = TensorDictModule(net, in_keys=["return_to_go", "observation", "action", "timestep", "mask"],
                                  out_keys=["loc", "scale"])
        policy = ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                                    distribution_class=TanhNormal)

    Arguments as :class:`LaMoActor` (without the key names). The parameter names are the
    actor's, so a :class:`LaMoActor` checkpoint loads into a network and back.

    The backbone passed in is adapted in place (LoRA injected, weights frozen); one that
    another network or actor already uses is refused, since both would silently train the same
    adapters: load a fresh one (:func:`~torchrl_lamo.load_backbone`) for each.
    """

    def __init__(self, config: LaMoConfig, backbone: LanguageBackbone | None = None, *,
                 state_encoder: nn.Module | None = None, action_embedding: nn.Module | None = None,
                 action_head: nn.Module | None = None):
        super().__init__()
        self.config = config
        if backbone is None:
            backbone = load_backbone(
                BackboneConfig(
                    name=config.backbone, pretrained=config.pretrained, n_layers=config.n_layers, seed=config.seed
                )
            )
        elif _backbone_owner(backbone) is not None:
            raise ValueError("this backbone is already used by another LaMo actor (both would train the same "
                             "LoRA weights); load a fresh one with load_backbone(...) for each actor.")
        self.backbone = backbone
        backbone.language_attn_dropout = config.language_attn_dropout
        backbone.set_finetune_mode(
            config.finetune,
            lora_rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
            lora_dropout=config.lora_dropout,
            target_modules=config.lora_target_modules,
            seed=config.seed,
        )
        _BACKBONE_OWNERS[backbone] = weakref.ref(self)
        hidden = backbone.hidden_size
        gen_ctx = torch.random.fork_rng(devices=[]) if config.seed is not None else contextlib.nullcontext()
        with gen_ctx:
            if config.seed is not None:
                torch.manual_seed(config.seed + 1)
            # Built in this order whatever the choices, so a seed gives the same weights as before.
            mlp = config.mlp_embedding
            self.embed_return = ResidualMLPEmbedding(1, hidden) if mlp else nn.Linear(1, hidden)
            self.embed_state = state_encoder or make_state_encoder(config.state_encoder, config.obs_shape, hidden)
            self.embed_action = action_embedding or make_action_embedding(config.action_space, config.act_dim,
                                                                          hidden, mlp)
            if action_head is None and config.stochastic and not mlp:
                action_head = nn.Linear(hidden, config.act_dim)  # the mean of a TanhNormal: no tanh of its own
            self.action_head = action_head or make_action_head(config.action_space, config.act_dim, hidden, mlp)
            self.embed_ln = nn.LayerNorm(hidden)
            # Replaces the LM's own position table; nn.Embedding's default N(0, 1) init.
            self.embed_timestep = nn.Embedding(config.max_ep_len, hidden)
            if config.stochastic:
                self.action_log_std = MLPActionHead(hidden, config.act_dim) if mlp else nn.Linear(hidden, config.act_dim)

    def __setstate__(self, state):
        # copy.deepcopy / pickle: the copy owns the copied backbone.
        super().__setstate__(state)
        backbone = self.__dict__.get("_modules", {}).get("backbone")
        if backbone is not None:
            _BACKBONE_OWNERS[backbone] = weakref.ref(self)

    # ---------------------------------------------------------------- forward
    def forward(self, return_to_go: torch.Tensor, observation: torch.Tensor, action: torch.Tensor,
                timestep: torch.Tensor, mask: torch.Tensor | None = None):
        """``action_pred`` ``[*B, K, act_dim]``, or ``(loc, scale)`` for a stochastic config."""
        if self.config.stochastic:
            return self.distribution_params(return_to_go, observation, action, timestep, mask)
        return self.predict(return_to_go, observation, action, timestep, mask)

    def predict(
        self,
        return_to_go: torch.Tensor,
        observation: torch.Tensor,
        action: torch.Tensor,
        timestep: torch.Tensor,
        mask: torch.Tensor | None = None,
        return_tokens: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Tensor-level forward; shapes as in the :class:`LaMoActor` docstring. A stochastic
        network returns its mean head here (``loc``, before the distribution's tanh).

        ``return_tokens=True`` also returns the token embeddings the LM reads ``[B, 3K, H]``
        (after the embedding LayerNorm, before the timestep embedding; what Wiki-RL's
        alignment term in :class:`~torchrl_lamo.LaMoLoss` pulls towards the LM's word embeddings)."""
        h, mask, shape, normed = self._state_hidden(return_to_go, observation, action, timestep, mask)
        pred = self.action_head(h)
        # Padded steps carry no information; give them a defined value.
        pred = pred.masked_fill(~mask[..., None], 0.0).reshape(shape)
        return (pred, normed) if return_tokens else pred

    def distribution_params(self, return_to_go: torch.Tensor, observation: torch.Tensor, action: torch.Tensor,
                            timestep: torch.Tensor, mask: torch.Tensor | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` ``[*B, K, act_dim]`` of a stochastic network (a ``TanhNormal``'s
        parameters; padded steps: loc 0, scale 1)."""
        if not self.config.stochastic:
            raise RuntimeError("distribution_params needs a stochastic network: LaMoConfig(stochastic=True).")
        h, mask, shape, _ = self._state_hidden(return_to_go, observation, action, timestep, mask)
        cfg = self.config
        loc = self.action_head(h).masked_fill(~mask[..., None], 0.0)
        # As TorchRL's OnlineDTActor: tanh into [-1, 1], then affinely into [log_std_min, log_std_max].
        log_std = torch.tanh(self.action_log_std(h))
        log_std = cfg.log_std_min + 0.5 * (cfg.log_std_max - cfg.log_std_min) * (log_std + 1.0)
        scale = log_std.exp().masked_fill(~mask[..., None], 1.0)
        return loc.reshape(shape), scale.reshape(shape)

    def _state_hidden(self, return_to_go, observation, action, timestep, mask):
        """The LM's hidden state at each step's state token ``[B, K, H]``, the mask ``[B, K]``,
        the output shape ``[*B, K, act_dim]`` and the normed tokens."""
        cfg = self.config
        n_obs = len(cfg.obs_shape)
        if tuple(observation.shape[-n_obs:]) != cfg.obs_shape or observation.dim() < n_obs + 1:
            raise ValueError(f"observation has shape {tuple(observation.shape)}; the actor expects [*B, K, "
                             f"{', '.join(map(str, cfg.obs_shape))}] (obs_dim={cfg.obs_dim}, obs_shape={cfg.obs_shape}).")
        discrete = cfg.action_space == "discrete"
        if not discrete and action.shape[-1] != cfg.act_dim:
            raise ValueError(f"action has last dim {action.shape[-1]}, the actor expects act_dim={cfg.act_dim}.")
        if return_to_go.shape[-1] != 1 or return_to_go.dim() != observation.dim() - n_obs + 1:
            raise ValueError(f"return_to_go must be [*B, K, 1], got {tuple(return_to_go.shape)}.")
        lead = observation.shape[:-(n_obs + 1)]
        K = observation.shape[-(n_obs + 1)]
        obs = observation.reshape(-1, K, *cfg.obs_shape)
        B = obs.shape[0]
        if discrete and cfg.act_dim > 1 and action.dim() == observation.dim() - n_obs + 1 \
                and action.shape[-1] == cfg.act_dim:
            action = action.argmax(-1)  # one-hot actions (TorchRL's OneHot spec) -> indices
        act = action.reshape(B, K) if discrete else action.reshape(B, K, cfg.act_dim).to(obs.dtype)
        rtg_dtype = obs.dtype if obs.is_floating_point() else torch.float32
        rtg = return_to_go.reshape(B, K, 1).to(rtg_dtype)
        t = timestep.reshape(B, K).long().clamp(0, cfg.max_ep_len - 1)
        if mask is None:
            mask = torch.ones(B, K, dtype=torch.bool, device=obs.device)
        mask = mask.reshape(B, K).bool()

        state = self.embed_state(obs.flatten(0, 1) if n_obs > 1 else obs)  # encoders see [N, *obs_shape]
        state = state.reshape(B, K, -1)
        tokens = torch.stack([self.embed_return(rtg), state, self.embed_action(act)], dim=2)
        hidden = tokens.shape[-1]
        normed = self.embed_ln(tokens.reshape(B, 3 * K, hidden))
        # The timestep embedding is added after the LayerNorm, as in LaMo's code.
        tokens = normed + self.embed_timestep(t).repeat_interleave(3, dim=1)
        attn = mask.repeat_interleave(3, dim=1).long()
        h = self.backbone.forward_embeds(tokens, attn).reshape(B, K, 3, hidden)
        return h[:, :, 1], mask, (*lead, K, cfg.act_dim), normed

    # ---------------------------------------------------------------- bookkeeping
    def parameter_counts(self) -> dict[str, int]:
        """``total``, ``trainable`` and ``backbone_trainable`` parameter counts."""
        params = list(self.parameters())
        return {
            "total": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad),
            "backbone_trainable": sum(p.numel() for p in self.backbone.parameters() if p.requires_grad),
            "backbone_total": sum(p.numel() for p in self.backbone.parameters()),
        }

    def cast_frozen_(self, dtype: torch.dtype | None = torch.bfloat16):
        """Store the LM's frozen matmul weights in ``dtype`` once (bf16 autocast training with
        ``finetune="lora"`` or ``"frozen"``; ``None`` and ``finetune="full"``: nothing changes).

        Autocast would cast those same weights to bf16 at every call; stored in bf16 they are
        cast once. Trainable parameters (LoRA, the token embeddings and the action head), the
        LM's token embedding / head, positions and norms stay fp32, and so do the optimiser and
        the loss. See :meth:`~torchrl_lamo.modules.backbones.LanguageBackbone.cast_frozen_`.
        Returns ``self``.
        """
        self.backbone.cast_frozen_(dtype)
        return self

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Only the weights that train (a few MB): what a checkpoint needs."""
        names = {n for n, p in self.named_parameters() if p.requires_grad}
        return {n: t for n, t in self.state_dict().items() if n in names}

    def load_trainable_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        expected = {n for n, p in self.named_parameters() if p.requires_grad}
        missing, unexpected = expected - set(state), set(state) - expected
        if missing or unexpected:
            raise KeyError(
                f"Checkpoint does not match this actor: missing {sorted(missing)[:5]}, unexpected "
                f"{sorted(unexpected)[:5]}. Was it saved with the same backbone, finetune mode and dims?"
            )
        self.load_state_dict(state, strict=False)


class LaMoActor(TensorDictModuleBase, LaMoNetwork):
    """Decision-Transformer actor on a pre-trained language model: a :class:`LaMoNetwork`
    that reads and writes a tensordict.

    Reads, over a context of ``K`` steps (batch ``[*B, K]``):

    * ``return_to_go`` ``[*B, K, 1]`` (already divided by the task's scale),
    * ``observation`` ``[*B, K, obs_dim]`` (normalised),
    * ``action`` ``[*B, K, act_dim]`` (the action slot of the last step may hold anything),
    * ``timestep`` ``[*B, K]`` (int), and
    * ``mask`` ``[*B, K]`` (bool, ``False`` on left padding; optional, default all valid);

    and writes ``action_pred`` ``[*B, K, act_dim]``: the action predicted at every step (with
    ``LaMoConfig(stochastic=True)``: ``loc`` and ``scale``, the parameters of a ``TanhNormal``;
    see :func:`make_probabilistic_actor`).
    Key names are set with ``in_keys``/``out_keys`` style arguments or :meth:`set_keys`.

    Args:
        config: a :class:`LaMoConfig`.
        backbone: an already-loaded :class:`LanguageBackbone` (otherwise loaded from ``config``);
            it is adapted in place, so one that another actor uses is refused.
        state_encoder, action_embedding, action_head: modules that replace the ones the
            config would build (``[N, *obs_shape] -> [N, hidden]``, actions -> ``[..., hidden]``,
            ``[..., hidden] -> [..., act_dim]``); see :mod:`torchrl_lamo.modules.tokens`.

    With ``action_space="discrete"`` the ``action`` input holds action indices ``[*B, K]``
    (or ``[*B, K, 1]``, or one-hot ``[*B, K, act_dim]``) and ``action_pred`` holds logits
    ``[*B, K, act_dim]``.

    A trained actor is rebuilt from its run folder with :meth:`from_run`.
    """

    default_keys = dict(
        return_to_go="return_to_go",
        observation="observation",
        action="action",
        timestep="timestep",
        mask="mask",
        action_pred="action_pred",
        loc="loc",
        scale="scale",
    )

    def __init__(self, config: LaMoConfig, backbone: LanguageBackbone | None = None, *,
                 state_encoder: nn.Module | None = None, action_embedding: nn.Module | None = None,
                 action_head: nn.Module | None = None, **keys: NestedKey):
        LaMoNetwork.__init__(self, config, backbone, state_encoder=state_encoder,
                             action_embedding=action_embedding, action_head=action_head)
        self._keys = dict(self.default_keys)
        self.set_keys(**keys)

    @classmethod
    def from_pretrained(cls, backbone: str = "gpt2", *, obs_dim: int | None = None, act_dim: int | None = None,
                        **kwargs) -> LaMoActor:
        """Build an actor on backbone ``backbone``; ``kwargs`` go to :class:`LaMoConfig` or are key names.

        The LM is pre-trained, the actor is not: to load a trained actor, use :meth:`from_run`."""
        if _is_run_folder(backbone):
            raise ValueError(f"{backbone} is a training run folder, not a language model; rebuild its trained "
                             f"actor with LaMoActor.from_run({str(backbone)!r}).")
        if obs_dim is None or act_dim is None:
            raise TypeError("LaMoActor.from_pretrained needs obs_dim=... and act_dim=... (the task's sizes).")
        keys = {k: kwargs.pop(k) for k in list(kwargs) if k in cls.default_keys}
        return cls(LaMoConfig(obs_dim=obs_dim, act_dim=act_dim, backbone=backbone, **kwargs), **keys)

    @classmethod
    def from_run(cls, run_dir, *, device: torch.device | str = "cpu", **keys: NestedKey) -> LaMoActor:
        """The trained actor of a run folder of ``examples/offline_lamo.py``, in eval mode.

        Reads the run's config (``results.json``, else ``config.yaml``) and its trainable weights
        (``checkpoint.safetensors``; safetensors only, nothing is unpickled), rebuilds the
        backbone as the run did (same name, layers and seed: a ``pretrained=False`` run's frozen
        weights come from its seed) and loads the weights. The sizes (observation, actions,
        timestep table, state encoder) are read from the checkpoint's tensors. The frozen LM
        weights are fp32 (a bf16 run stored them in bf16; call :meth:`cast_frozen_` for that).
        The result is the actor the run's last checkpoint evaluated; the evaluation inputs
        (``obs_loc``/``obs_scale``, ``return_scale``, context length) are in ``results.json``
        under ``dataset`` (see :class:`~torchrl_lamo.LaMoInferenceWrapper`).
        """
        config, weights = read_run(run_dir)
        actor = cls(config, **keys)
        actor.load_trainable_state_dict(weights)
        return actor.to(device).eval()

    # ---------------------------------------------------------------- keys
    def set_keys(self, **keys: NestedKey) -> LaMoActor:
        for k, v in keys.items():
            if k not in self.default_keys:
                raise KeyError(f"Unknown key {k!r}; settable keys are {sorted(self.default_keys)}.")
            self._keys[k] = v
        k = self._keys
        self.in_keys = [k["return_to_go"], k["observation"], k["action"], k["timestep"], k["mask"]]
        self.out_keys = [k["loc"], k["scale"]] if self.config.stochastic else [k["action_pred"]]
        return self

    @property
    def keys(self) -> dict:
        return dict(self._keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._keys
        args = (tensordict.get(k["return_to_go"]), tensordict.get(k["observation"]), tensordict.get(k["action"]),
                tensordict.get(k["timestep"]), tensordict.get(k["mask"], None))
        if self.config.stochastic:
            loc, scale = self.distribution_params(*args)
            tensordict.set(k["loc"], loc)
            tensordict.set(k["scale"], scale)
        else:
            tensordict.set(k["action_pred"], self.predict(*args))
        return tensordict


def find_lamo_network(module: nn.Module) -> LaMoNetwork | None:
    """The :class:`LaMoNetwork` (or :class:`LaMoActor`) inside ``module`` (itself included), or ``None``."""
    return next((m for m in module.modules() if isinstance(m, LaMoNetwork)), None)


def make_probabilistic_actor(actor: LaMoActor | LaMoNetwork, *, spec=None, low=-1.0, high=1.0,
                             action_key: NestedKey = "action_pred", return_log_prob: bool = False,
                             upscale: float = 5.0):
    """A TorchRL ``ProbabilisticActor`` with a ``TanhNormal`` on a stochastic LaMo network (ODT's
    policy, as TorchRL's ``online_dt.py`` builds it around ``OnlineDTActor``).

    ``actor``: a :class:`LaMoActor` with ``LaMoConfig(stochastic=True)`` (its ``loc``/``scale``
    keys are used), or a bare :class:`LaMoNetwork` (wrapped in a ``TensorDictModule`` on the
    default keys). ``spec``: the action spec (its bounds replace ``low``/``high`` when it has
    them); ``action_key``: where the action goes (``"action_pred"``: what
    :class:`~torchrl_lamo.LaMoInferenceWrapper` and :class:`~torchrl_lamo.LaMoLoss` read).
    Under ``ExplorationType.RANDOM`` it samples; under ``DETERMINISTIC`` it gives the
    distribution's deterministic sample.
    """
    from tensordict.nn import TensorDictModule
    from torchrl.modules import ProbabilisticActor, TanhNormal

    net = find_lamo_network(actor)
    if net is None or not net.config.stochastic:
        raise ValueError("make_probabilistic_actor needs a stochastic LaMo network: build it with "
                         "LaMoConfig(stochastic=True).")
    if isinstance(actor, LaMoActor):
        module, param_keys = actor, [actor.keys["loc"], actor.keys["scale"]]
    else:
        d = LaMoActor.default_keys
        param_keys = [d["loc"], d["scale"]]
        module = TensorDictModule(actor, in_keys=[d["return_to_go"], d["observation"], d["action"], d["timestep"],
                                                  d["mask"]], out_keys=param_keys)
    space = getattr(spec, "space", None)
    if space is not None and getattr(space, "low", None) is not None:
        low, high = space.low, space.high
    return ProbabilisticActor(
        module, in_keys=param_keys, out_keys=[action_key], spec=spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high, "tanh_loc": False, "upscale": upscale},
        return_log_prob=return_log_prob,
    )


# ---------------------------------------------------------------- run folders
_RUN_FILES = ("results.json", "config.yaml", "checkpoint.safetensors", "checkpoint_state.pt")


def _is_run_folder(path) -> bool:
    try:
        p = Path(path)
        return p.is_dir() and not (p / "config.json").exists() and any((p / f).exists() for f in _RUN_FILES)
    except (TypeError, OSError):
        return False


def read_run(run_dir) -> tuple[LaMoConfig, dict[str, torch.Tensor]]:
    """The actor config and the trainable weights of a run folder (what :meth:`LaMoActor.from_run`
    builds from; ``examples/online_lamo.py --init-from`` changes the config before building)."""
    run_dir = Path(run_dir)
    cfg, weights = _read_run(run_dir)
    return _config_from_run(run_dir, cfg, weights), weights


def _read_run(run_dir: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """The run's config (a dict) and its trainable weights; one-line errors that name the file."""
    if not run_dir.is_dir():
        raise FileNotFoundError(f"LaMoActor.from_run: {run_dir} is not a folder; pass the --out folder of a "
                                "run of offline_lamo.py.")
    results, cfg = run_dir / "results.json", None
    algorithm = None
    if results.exists():
        try:
            data = json.loads(results.read_text())
            cfg, algorithm = data.get("config"), data.get("algorithm")
        except (OSError, ValueError, AttributeError) as err:
            raise ValueError(f"LaMoActor.from_run: {results} cannot be read ({err}).") from None
    if cfg is None:
        yaml_path = run_dir / "config.yaml"
        if not yaml_path.exists():
            raise FileNotFoundError(f"LaMoActor.from_run: {run_dir} has neither results.json nor config.yaml; pass "
                                    "the --out folder of a run of offline_lamo.py.")
        import yaml

        try:
            cfg = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
        except (OSError, ValueError, yaml.YAMLError) as err:
            raise ValueError(f"LaMoActor.from_run: {yaml_path} cannot be read ({err}).") from None
    if not isinstance(cfg, dict):
        raise ValueError(f"LaMoActor.from_run: the config of {run_dir} is not a mapping.")
    if algorithm is not None and algorithm != "lamo":
        raise ValueError(f"LaMoActor.from_run: {run_dir} is a run of another script (algorithm {algorithm!r}); "
                         "from_run rebuilds runs of offline_lamo.py only.")
    if algorithm is None and "backbone" not in cfg:
        raise ValueError(f"LaMoActor.from_run: {run_dir} is not a LaMo run (its config names no backbone); "
                         "from_run rebuilds runs of offline_lamo.py only.")
    weights_path = run_dir / "checkpoint.safetensors"
    if not weights_path.exists():
        raise FileNotFoundError(f"LaMoActor.from_run: {weights_path} is missing (the run saved no checkpoint yet).")
    from safetensors.torch import load_file

    try:
        weights = load_file(str(weights_path))
    except Exception as err:  # noqa: BLE001 - any unreadable file means the same to the caller
        raise ValueError(f"LaMoActor.from_run: {weights_path} cannot be read ({err}).") from None
    return cfg, weights


def _config_from_run(run_dir: Path, cfg: dict, weights: dict[str, torch.Tensor]) -> LaMoConfig:
    """The :class:`LaMoConfig` the run trained: LM choices from its config, sizes from its tensors."""
    try:
        max_ep_len = weights["embed_timestep.weight"].shape[0]
        extra: dict = {}
        if "embed_action.weight" in weights and "embed_action.bias" not in weights:  # an nn.Embedding
            act_dim, extra["action_space"] = weights["embed_action.weight"].shape[0], "discrete"
        elif "embed_action.fc1.weight" in weights:
            act_dim = weights["embed_action.fc1.weight"].shape[1]
        else:
            act_dim = weights["embed_action.weight"].shape[1]
        if "embed_state.fc1.weight" in weights:
            obs_dim, extra["state_encoder"] = weights["embed_state.fc1.weight"].shape[1], "mlp"
        elif "embed_state.weight" in weights:
            obs_dim, extra["state_encoder"] = weights["embed_state.weight"].shape[1], "linear"
        elif "embed_state.convs.0.weight" in weights:
            # The project's frame stacks are square 84x84 (DQN preprocessing); checked by the load below.
            shape = (weights["embed_state.convs.0.weight"].shape[1], 84, 84)
            obs_dim, extra["state_encoder"], extra["obs_shape"] = math.prod(shape), "cnn", shape
        else:
            raise KeyError("embed_state")
        return LaMoConfig(
            obs_dim=int(obs_dim), act_dim=int(act_dim), backbone=cfg["backbone"], pretrained=bool(cfg["pretrained"]),
            n_layers=cfg.get("n_layers"), finetune=cfg["finetune"], lora_rank=int(cfg["lora_rank"]),
            lora_alpha=float(cfg["lora_alpha"]), lora_dropout=float(cfg["lora_dropout"]),
            mlp_embedding=bool(cfg["mlp_embedding"]), max_ep_len=int(max_ep_len), seed=cfg.get("seed"),
            language_attn_dropout=bool(cfg.get("lm_attn_dropout", True)), **extra)
    except KeyError as err:
        raise ValueError(f"LaMoActor.from_run: {run_dir} does not hold a LaMo run's config and checkpoint "
                         f"(no {err.args[0]!r}); from_run rebuilds runs of offline_lamo.py only.") from None
