"""Online fine-tuning parts (the Online Decision Transformer's, Zheng et al. 2022), used by
``examples/online_lamo.py``:

* :func:`relabel_return_to_go`: hindsight return-to-go of a collected trajectory (the return it
  actually achieved from each step on), as ODT relabels its online trajectories;
* :class:`TrajectoryReplayBuffer`: a ``torchrl.data.ReplayBuffer`` over whole trajectories
  (offline ones first, online ones added, oldest evicted; capacity in trajectories) that draws
  ``[B, K]`` segments the way the offline sampler does (trajectory by length, start uniform,
  left padding with a mask);
* :class:`MaskedOnlineDTLoss`: TorchRL's ``OnlineDTLoss`` (log-likelihood, entropy bonus with a
  learned temperature, target entropy ``-act_dim``) averaged over the real steps only, as ODT's
  own code does (TorchRL's averages the padding in);
* :func:`split_rollout` (in :mod:`.online_rollouts`, with the rest of the collection step): a
  collector batch ``[N, T]`` cut into trajectories at its done flags;
* :class:`OnlineSchedule`: the online script's evaluation schedule (end of the offline phase,
  then every so many online env steps), which :class:`OnlineTrainer` runs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from tensordict import TensorDict

from .loop import OfflineTrainer
from .online_rollouts import split_rollout
from .schedule import TrainSchedule

__all__ = ["relabel_return_to_go", "TrajectoryReplayBuffer", "MaskedOnlineDTLoss", "split_rollout",
           "OnlineSchedule", "OnlineTrainer", "TemperatureState", "TRAJECTORY_KEYS"]

# What a stored trajectory holds (length T each): normalised observations, actions, the
# return-to-go (scaled by the data's return_scale) and the timestep.
TRAJECTORY_KEYS = ("observation", "action", "return_to_go", "timestep")


def relabel_return_to_go(rewards: torch.Tensor) -> torch.Tensor:
    """``rtg[t] = sum_{t' >= t} rewards[t']`` (float64): the return the trajectory achieved from
    step ``t`` on, which ODT's hindsight relabelling puts in place of the target it was collected
    with."""
    r = torch.as_tensor(rewards).reshape(-1).double()
    return r.flip(0).cumsum(0).flip(0)


class TrajectoryReplayBuffer:
    """Whole trajectories in a ``torchrl.data.ReplayBuffer`` (``ListStorage`` of ``capacity``
    trajectories, ``RoundRobinWriter``: once full, each new trajectory replaces the oldest).

    Args:
        capacity: trajectories kept (ODT's ``replay_size``).
        context_len, batch_size: ``K`` and ``B`` of :meth:`sample`.
        return_scale: the return-to-go divisor of the offline data.
        max_ep_len: timesteps are clamped to ``max_ep_len - 1``.
        generator: the ``torch.Generator`` of every draw (checkpointed in :meth:`state_dict`).

    :meth:`add_offline` stores the offline trajectories first; when there are more than
    ``capacity``, the ``capacity`` of highest return are kept, lowest first, so the first online
    trajectories replace the worst offline ones (ODT's ``ReplayBuffer``).
    """

    def __init__(self, capacity: int, *, context_len: int, batch_size: int, return_scale: float,
                 max_ep_len: int, generator: torch.Generator):
        from torchrl.data import ListStorage, ReplayBuffer
        from torchrl.data.replay_buffers.writers import RoundRobinWriter

        if capacity < 1:
            raise ValueError(f"capacity must be >= 1 trajectory, got {capacity}.")
        self.capacity, self.K, self.batch_size = int(capacity), int(context_len), int(batch_size)
        self.return_scale, self.max_ep_len = float(return_scale), int(max_ep_len)
        self.generator = generator
        self.buffer = ReplayBuffer(storage=ListStorage(max_size=self.capacity), writer=RoundRobinWriter(),
                                   collate_fn=lambda x: x)
        self.online_added = 0
        self.online_returns: list[float] = []

    # ---------------------------------------------------------------- filling
    def __len__(self) -> int:
        return len(self.buffer)

    def add_offline(self, storage_data: TensorDict, episode_lengths: torch.Tensor,
                    episode_returns: torch.Tensor) -> int:
        """The offline data's trajectories (a :class:`~torchrl_lamo.datasets.LaMoReplayBuffer`'s
        ``storage_data``, its ``episode_lengths`` and ``episode_returns``); returns how many were kept."""
        lengths = torch.as_tensor(episode_lengths).long()
        starts = torch.cumsum(lengths, 0) - lengths
        order = torch.argsort(torch.as_tensor(episode_returns).double(), stable=True)
        order = order[-self.capacity:]  # the best `capacity`, lowest return first
        for i in order.tolist():
            s, n = int(starts[i]), int(lengths[i])
            self._write({k: storage_data[k][s:s + n].clone() for k in TRAJECTORY_KEYS})
        return len(order)

    def add_online(self, observation: torch.Tensor, action: torch.Tensor, reward: torch.Tensor,
                   timestep: torch.Tensor) -> None:
        """A collected trajectory (observations already normalised as the offline data's), its
        return-to-go relabelled with the rewards it received (hindsight)."""
        rtg = relabel_return_to_go(reward)
        self._write({"observation": observation.float().clone(), "action": action.float().clone(),
                     "return_to_go": (rtg / self.return_scale).float().unsqueeze(-1),
                     "timestep": timestep.long().reshape(-1).clamp(0, self.max_ep_len - 1).clone()})
        self.online_added += 1
        self.online_returns.append(float(rtg[0]) if rtg.numel() else 0.0)

    def _write(self, traj: dict[str, torch.Tensor]) -> None:
        self.buffer.add(traj)

    def trajectories(self) -> list[dict[str, torch.Tensor]]:
        """The stored trajectories in storage order."""
        storage = self.buffer.storage
        return [storage.get(i) for i in range(len(storage))]

    # ---------------------------------------------------------------- sampling
    def sample(self, batch_size: int | None = None) -> TensorDict:
        """``[B, K]`` segments (keys of :data:`TRAJECTORY_KEYS` and ``mask``): a trajectory drawn
        with probability proportional to its length, a start uniform in it, the segment
        ``s .. min(s + K, len) - 1`` left-padded with zeros to ``K`` (one uniform draw over all
        stored steps, as :class:`~torchrl_lamo.datasets.SegmentSampler`)."""
        B, K = int(batch_size or self.batch_size), self.K
        trajs = self.trajectories()
        if not trajs:
            raise RuntimeError("the trajectory buffer is empty.")
        lengths = torch.tensor([t["timestep"].shape[0] for t in trajs])
        ends = torch.cumsum(lengths, 0)
        u = torch.randint(int(ends[-1]), (B,), generator=self.generator)
        which = torch.searchsorted(ends, u, right=True)
        start = u - (ends - lengths)[which]
        first = trajs[0]
        out = {k: torch.zeros(B, K, *first[k].shape[1:], dtype=first[k].dtype) for k in TRAJECTORY_KEYS}
        mask = torch.zeros(B, K, dtype=torch.bool)
        for b, (i, s) in enumerate(zip(which.tolist(), start.tolist())):
            t = trajs[i]
            n = min(int(lengths[i]) - s, K)
            for k in TRAJECTORY_KEYS:
                out[k][b, K - n:] = t[k][s:s + n]
            mask[b, K - n:] = True
        return TensorDict({**out, "mask": mask}, batch_size=[B, K])

    # ---------------------------------------------------------------- checkpoint
    def state_dict(self) -> dict[str, Any]:
        """Plain tensors, lists and numbers (loads with ``torch.load(weights_only=True)``)."""
        return {"trajectories": [dict(t) for t in self.trajectories()],
                "cursor": int(self.buffer._writer._cursor), "generator": self.generator.get_state(),
                "online_added": self.online_added, "online_returns": list(self.online_returns)}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        from torchrl.data import ListStorage, ReplayBuffer
        from torchrl.data.replay_buffers.writers import RoundRobinWriter

        self.buffer = ReplayBuffer(storage=ListStorage(max_size=self.capacity), writer=RoundRobinWriter(),
                                   collate_fn=lambda x: x)
        for t in sd["trajectories"]:
            self._write(dict(t))
        self.buffer._writer._cursor = int(sd["cursor"])
        self.generator.set_state(sd["generator"])
        self.online_added = int(sd["online_added"])
        self.online_returns = [float(x) for x in sd["online_returns"]]


class MaskedOnlineDTLoss(torch.nn.Module):
    """TorchRL's ``OnlineDTLoss`` (``reduction="none"``) averaged over the real (``mask``) steps.

    ``loss_log_likelihood`` = -mean log pi(a|context), ``loss_entropy`` = -alpha x mean entropy
    (alpha detached), ``loss_alpha`` = alpha x (mean entropy - target entropy) (entropy detached),
    target entropy ``-act_dim``: ODT's objective. Target actions are clamped ``eps`` inside the
    bounds (``atanh`` of a bound is infinite; ODT clamps the same way)."""

    def __init__(self, actor, *, low: float = -1.0, high: float = 1.0, alpha_init: float = 0.1,
                 target_entropy: float | str = "auto", eps: float = 1e-6):
        super().__init__()
        from torchrl.objectives import OnlineDTLoss

        self.inner = OnlineDTLoss(actor, alpha_init=alpha_init, target_entropy=target_entropy, reduction="none",
                                  scalar_output_mode="exclude")
        self.low, self.high, self.eps = float(low), float(high), float(eps)

    @property
    def log_alpha(self) -> torch.nn.Parameter:
        return self.inner.log_alpha

    def forward(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        batch = batch.copy()
        batch.set("action", batch.get("action").clamp(self.low + self.eps, self.high - self.eps))
        out = self.inner(batch)
        mask = batch.get("mask").float()
        n = mask.sum().clamp(min=1.0)

        def mean(v):
            v = v.reshape(mask.shape)
            return (v * mask).sum() / n

        entropy = -mean(out.get("loss_entropy")) / self.inner.alpha.clamp(min=1e-30)
        return {"loss_log_likelihood": mean(out.get("loss_log_likelihood")),
                "loss_entropy": mean(out.get("loss_entropy")), "loss_alpha": mean(out.get("loss_alpha")),
                "entropy": entropy.detach(), "alpha": self.inner.alpha.detach()}


class TemperatureState:
    """The learned temperature (``log_alpha``) and its optimiser, for the trainer's checkpoint."""

    def __init__(self, log_alpha: torch.nn.Parameter, optimizer: torch.optim.Optimizer):
        self.log_alpha, self.optimizer = log_alpha, optimizer

    def state_dict(self) -> dict:
        return {"log_alpha": self.log_alpha.detach().clone(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, sd: dict) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(sd["log_alpha"])
        self.optimizer.load_state_dict(sd["optimizer"])


@dataclasses.dataclass(frozen=True, kw_only=True)
class OnlineSchedule(TrainSchedule):
    """:class:`TrainSchedule` whose evaluations fall at the end of the offline phase (step
    ``offline_steps``, step 0 when the policy comes from a run folder), every ``eval_every``
    offline steps before it, then every ``online_eval_steps`` optimiser steps of the online phase
    (a fixed number of online env steps) and at the last step."""

    offline_steps: int
    online_eval_steps: int

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "offline_steps", int(self.offline_steps))
        object.__setattr__(self, "online_eval_steps", int(self.online_eval_steps))

    def is_eval_step(self, step: int) -> bool:
        off = self.offline_steps
        if step == off or step == self.steps:
            return True
        if step < off:
            return step > 0 and step % self.eval_every == 0
        return (step - off) % self.online_eval_steps == 0

    def eval_round(self, step: int) -> int:
        """The ordinal of the evaluation at ``step`` (its episodes' seeds): offline-phase rounds
        first, then 1 + the online round."""
        off = self.offline_steps
        if step <= off:
            return step // self.eval_every if step < off else off // self.eval_every + 1
        return off // self.eval_every + 1 + math.ceil((step - off) / self.online_eval_steps)


class OnlineTrainer(OfflineTrainer):
    """:class:`OfflineTrainer` on an :class:`OnlineSchedule` (its ``schedule``)."""

    def eval_round(self, step: int) -> int:
        return self.schedule.eval_round(step)
