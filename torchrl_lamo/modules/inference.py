"""Running a return-conditioned actor as a policy on TorchRL environments.

The actor is any TensorDict module that reads a ``[*B, K]`` context (``return_to_go``,
``observation``, ``action``, ``timestep``, ``mask``; it may ignore some) and writes
``action_pred`` ``[*B, K, act_dim]``: a :class:`~torchrl_lamo.LaMoActor`, a
:class:`~torchrl_lamo.LaMoNetwork` in a ``TensorDictModule``, a stochastic LaMo actor in its
``ProbabilisticActor`` (:func:`~torchrl_lamo.make_probabilistic_actor`), TorchRL's ``DTActor``
in its ``ProbabilisticActor``, or a BC network in a ``TensorDictModule``. No adapter is needed.

Exploration follows TorchRL's ``set_exploration_type``: under ``ExplorationType.RANDOM`` (what
a collector sets by default) a stochastic actor samples its action; under ``DETERMINISTIC``
(and when nothing is set, which is how the evaluator runs) it gives its deterministic action.
A deterministic actor gives the same action in every mode. Gradients follow the caller's
grad mode (run rollouts under ``torch.no_grad()``, as collectors and the evaluator do); only
the context carried from step to step is always detached, so no graph spans two steps.

The policy keeps a rolling context of the last ``K`` steps per environment. The
context lives *in the tensordict* (under ``"lamo_context"``), declared to the env by
a :class:`~torchrl.envs.TensorDictPrimer`, the way TorchRL carries recurrent state:
the policy writes the updated context to ``("next", "lamo_context")``, ``step_mdp``
moves it to the root, and an env reset zeroes it (mask all ``False``) for exactly the
envs that reset. So any batch of envs, partial resets included, works with
``env.rollout`` and with collectors.

Return-to-go bookkeeping uses TorchRL's own transforms: :class:`RewardSum` gives the
reward collected so far in the episode, :class:`StepCounter` the timestep, and the
policy computes ``(target_return - episode_reward) / return_scale``, i.e. the target
decremented by every reward received, per env.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.envs.transforms import (
    Compose,
    DoubleToFloat,
    ObservationNorm,
    RewardSum,
    StepCounter,
    TensorDictPrimer,
)

__all__ = ["LaMoInferenceWrapper"]


class LaMoInferenceWrapper(TensorDictModuleBase):
    """Policy wrapper that turns a return-conditioned actor into an env-stepping policy.

    Args:
        actor: the trained actor (a TensorDict module; see the module docstring).
        context_len: ``K``, the number of past steps the actor sees.
        target_return: desired episode return in raw reward units; a float, or a
            tensor broadcastable to the env batch (one target per env).
        return_scale: the scale that return-to-go was divided by at training time.
        action_low, action_high: optional bounds the predicted action is clamped to.
        obs_shape: shape of one observation in the context (``(4, 84, 84)`` for stacked frames;
            default: the actor config's, else ``(obs_dim,)``).
        sample_seeds: discrete actions only: sample each env's action from the softmax of its
            logits (the Decision Transformer's Atari evaluation) instead of the argmax (LaMo's),
            env ``i`` from its own ``torch.Generator`` seeded with ``sample_seeds[i]`` (so an
            env's actions do not depend on the batch it runs in); see :meth:`set_sample_seeds`.
        observation_key, action_key, episode_reward_key, step_count_key, context_key:
            tensordict keys.

    Use :meth:`env_transforms` to get the transforms the environment needs.
    """

    def __init__(
        self,
        actor,
        *,
        context_len: int,
        target_return: float | torch.Tensor,
        return_scale: float,
        action_low: float | torch.Tensor | None = None,
        action_high: float | torch.Tensor | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        episode_reward_key: NestedKey = "episode_reward",
        step_count_key: NestedKey = "step_count",
        context_key: str = "lamo_context",
        obs_dim: int | None = None,
        act_dim: int | None = None,
        action_pred_key: NestedKey = "action_pred",
        discrete: bool | None = None,
        one_hot: bool = True,
        observation_clip: float | None = 1e4,
        obs_shape: tuple[int, ...] | None = None,
        sample_seeds=None,
    ):
        super().__init__()
        if context_len < 1:
            raise ValueError(f"context_len must be >= 1, got {context_len}.")
        if return_scale <= 0:
            raise ValueError(f"return_scale must be > 0, got {return_scale}.")
        self.actor = actor
        cfg = getattr(actor, "config", None)
        if cfg is None and isinstance(actor, torch.nn.Module):  # a LaMoNetwork inside TorchRL wrappers
            from .actor import find_lamo_network

            net = find_lamo_network(actor)
            cfg = net.config if net is not None else None
        if cfg is None and (obs_dim is None or act_dim is None):
            raise ValueError("LaMoInferenceWrapper: pass obs_dim=... and act_dim=... for an actor without a LaMo "
                             "config.")
        self.obs_dim = int(obs_dim if obs_dim is not None else cfg.obs_dim)
        # Frames keep their shape in the context ([K, C, H, W]); vectors are [K, obs_dim].
        shape = obs_shape if obs_shape is not None else getattr(cfg, "obs_shape", None) if obs_dim is None else None
        self.obs_shape = tuple(shape) if shape else (self.obs_dim,)
        self.act_dim = int(act_dim if act_dim is not None else cfg.act_dim)
        self.action_pred_key = action_pred_key
        self.discrete = bool(discrete if discrete is not None else getattr(cfg, "action_space", "") == "discrete")
        self.one_hot = bool(one_hot)
        self.observation_clip = None if observation_clip is None else float(observation_clip)
        self.set_sample_seeds(sample_seeds)
        self.context_len = int(context_len)
        self.return_scale = float(return_scale)
        self.set_target_return(target_return)
        self.action_low = None if action_low is None else torch.as_tensor(action_low, dtype=torch.float32)
        self.action_high = None if action_high is None else torch.as_tensor(action_high, dtype=torch.float32)
        self.observation_key = observation_key
        self.action_key = action_key
        self.episode_reward_key = episode_reward_key
        self.step_count_key = step_count_key
        self.context_key = context_key
        self.in_keys = [observation_key, episode_reward_key, step_count_key, context_key]
        self.out_keys = [action_key, ("next", context_key)]

    def set_sample_seeds(self, seeds) -> None:
        """Sample discrete actions, env ``i`` from a generator seeded with ``seeds[i]`` (``None``: argmax)."""
        self.sample_generators = None if seeds is None else [torch.Generator().manual_seed(int(s)) for s in seeds]

    def set_target_return(self, target_return: float | torch.Tensor) -> None:
        """Change the target (e.g. one per env for a batched evaluation)."""
        target = torch.as_tensor(target_return, dtype=torch.float32)
        if target.dim() >= 1 and target.shape[-1] != 1:
            target = target.unsqueeze(-1)
        self.target_return = target

    # ------------------------------------------------------------------ env side
    def context_spec(self) -> Composite:
        """Spec of the per-env context the env must carry (batch dims added by the env)."""
        K = self.context_len
        return Composite(
            {
                self.context_key: Composite(
                    observation=Unbounded(shape=(K, *self.obs_shape), dtype=torch.float32),
                    action=Unbounded(shape=(K,), dtype=torch.int64) if self.discrete
                    else Unbounded(shape=(K, self.act_dim), dtype=torch.float32),
                    return_to_go=Unbounded(shape=(K, 1), dtype=torch.float32),
                    timestep=Unbounded(shape=(K,), dtype=torch.int64),
                    mask=Unbounded(shape=(K,), dtype=torch.bool),
                    shape=(),
                )
            }
        )

    def primer(self) -> TensorDictPrimer:
        """A :class:`TensorDictPrimer` that declares the context and zeroes it on reset."""
        return TensorDictPrimer(self.context_spec(), default_value=0, expand_specs=True)

    def env_transforms(
        self,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        max_steps: int | None = None,
        double_to_float: bool = True,
    ) -> Compose:
        """Transforms for a TorchRL env: float obs, optional normalisation, step counter,
        episode-reward sum (for the return-to-go) and the context primer."""
        transforms = []
        if double_to_float:
            transforms.append(DoubleToFloat())
        if obs_loc is not None or obs_scale is not None:
            if obs_loc is None or obs_scale is None:
                raise ValueError("Pass both obs_loc and obs_scale (the dataset's mean and std), or neither.")
            # ObservationNorm computes (obs - loc) / scale with standard_normal=True.
            transforms.append(
                ObservationNorm(
                    loc=torch.as_tensor(obs_loc, dtype=torch.float32),
                    scale=torch.as_tensor(obs_scale, dtype=torch.float32),
                    in_keys=[self.observation_key],
                    standard_normal=True,
                )
            )
        transforms.append(StepCounter(max_steps=max_steps, step_count_key=self.step_count_key))
        transforms.append(RewardSum(in_keys=["reward"], out_keys=[self.episode_reward_key]))
        transforms.append(self.primer())
        return Compose(*transforms)

    # ------------------------------------------------------------------ policy
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():  # the carried context never holds a graph
            new_ctx = self._next_context(tensordict)
        # The ambient exploration type, deterministic when none is set (as before for evaluation).
        mode = exploration_type()
        with set_exploration_type(mode if mode is not None else ExplorationType.DETERMINISTIC):
            # The actor reads a copy: it must not write its prediction into the carried context.
            pred = self.actor(new_ctx.clone(False)).get(self.action_pred_key)
        return self._write_action(tensordict, new_ctx, pred)

    def _next_context(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The context with this step pushed in (its action slot 0 until the action is chosen)."""
        ctx = tensordict.get(self.context_key)
        obs = tensordict.get(self.observation_key)
        device = obs.device
        batch_shape = ctx.batch_size
        steps = tensordict.get(self.step_count_key).reshape(batch_shape).long()
        ep_reward = tensordict.get(self.episode_reward_key).reshape(*batch_shape, 1)
        target = self.target_return.to(device)
        rtg = (target - ep_reward) / self.return_scale

        nb = len(ctx.batch_size)
        if self.observation_clip is not None and obs.is_floating_point():
            c = self.observation_clip
            obs = torch.nan_to_num(obs, nan=0.0, posinf=c, neginf=-c).clamp(-c, c)
        new_ctx = TensorDict(
            observation=_push(ctx.get("observation"), obs, nb),
            action=_push(ctx.get("action"), torch.zeros((*batch_shape, *(() if self.discrete else (self.act_dim,))),
                                                        device=device), nb),
            return_to_go=_push(ctx.get("return_to_go"), rtg.to(torch.float32), nb),
            timestep=_push(ctx.get("timestep"), steps, nb),
            mask=_push(ctx.get("mask"), torch.ones(batch_shape, dtype=torch.bool, device=device), nb),
            batch_size=ctx.batch_size,
        )
        return new_ctx

    def _write_action(self, tensordict: TensorDictBase, new_ctx: TensorDictBase, pred: torch.Tensor
                      ) -> TensorDictBase:
        device = new_ctx.get("observation").device
        action = pred[..., -1, :].to(torch.float32)
        if self.discrete:
            if self.sample_generators is None:
                index = action.argmax(-1)
            else:
                probs = torch.softmax(action.reshape(-1, self.act_dim).float().cpu(), -1)
                if probs.shape[0] != len(self.sample_generators):
                    raise ValueError(f"{len(self.sample_generators)} sample seeds for {probs.shape[0]} envs.")
                index = torch.cat([torch.multinomial(p, 1, generator=g) for p, g in zip(probs, self.sample_generators)])
                index = index.reshape(action.shape[:-1]).to(device)
            new_ctx.get("action")[..., -1] = index.detach()
            action = torch.nn.functional.one_hot(index, self.act_dim).to(torch.float32) if self.one_hot else index
            tensordict.set(self.action_key, action)
            tensordict.set(("next", self.context_key), new_ctx)
            return tensordict
        if self.action_low is not None or self.action_high is not None:
            low = None if self.action_low is None else self.action_low.to(device)
            high = None if self.action_high is None else self.action_high.to(device)
            action = action.clamp(low, high)
        new_ctx.get("action")[..., -1, :] = action.detach()
        tensordict.set(self.action_key, action)
        tensordict.set(("next", self.context_key), new_ctx)
        return tensordict


def _push(old: torch.Tensor, new: torch.Tensor, batch_ndim: int) -> torch.Tensor:
    """Drop the oldest step of ``old`` ``[*B, K, *F]`` and append ``new`` ``[*B, *F]``."""
    k = old.shape[batch_ndim]
    return torch.cat([old.narrow(batch_ndim, 1, k - 1), new.unsqueeze(batch_ndim).to(old.dtype)], dim=batch_ndim)
