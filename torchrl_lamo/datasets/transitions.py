"""A transition view of a :class:`~torchrl_lamo.datasets.LaMoReplayBuffer`'s kept trajectories,
for the value-based baselines (IQL, CQL, TD3+BC: ``examples/offline_{iql,cql,td3bc}.py``)::

    from torchrl_lamo.datasets import LaMoReplayBuffer, TransitionSampler
    rb = LaMoReplayBuffer("hopper-medium", ratio=0.01, seed=0)
    ts = TransitionSampler(rb, batch_size=256)
    batch = ts.sample()   # TensorDict, batch_size=[256]

A batch holds, for transitions drawn uniformly (with replacement) over the buffer's kept
transitions, with a seeded generator of its own:

* ``"observation"``            float32 [B, obs_dim], normalised with the buffer's ``obs_loc`` / ``obs_scale``;
* ``"action"``                 float32 [B, act_dim];
* ``("next", "observation")``  float32 [B, obs_dim], ``s_{t+1}`` normalised the same way (the dataset's
  own final observation at an episode end, time-limit ends included);
* ``("next", "reward")``       float32 [B, 1], ``r_t`` times ``reward_scale``;
* ``("next", "terminated")``, ``("next", "truncated")``, ``("next", "done")`` bool [B, 1], the dataset's flags;
* ``"done"``, ``"terminated"`` bool [B, 1], all False (the state at ``s_t``, TorchRL's layout).

Every field comes from the loader's TensorDict (:func:`~torchrl_lamo.datasets.load_minari_tensordict`)
at the rows of the kept episodes, in the buffer's order; the buffer's own observations and
actions are checked against them when the sampler is built, so the two can never be misaligned.
``state_dict`` / ``load_state_dict`` hold the generator (exact resume).
"""
from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDict

from .buffer import LaMoReplayBuffer
from .episodes import episode_column, keep_episodes

__all__ = ["TransitionSampler", "kept_transition_index", "return_range_reward_scale"]


def kept_transition_index(data: TensorDict, buffer: LaMoReplayBuffer) -> torch.Tensor:
    """Rows of the loader TensorDict ``data`` holding the buffer's kept transitions, in the
    order of ``buffer.storage_data`` (LongTensor [buffer.num_transitions])."""
    return keep_episodes(episode_column(data), ids=buffer.kept_episode_ids).index


def return_range_reward_scale(buffer: LaMoReplayBuffer, max_episode_steps: int = 1000) -> float:
    """CORL's ``modify_reward`` for MuJoCo (``normalize_reward: true``):
    ``max_episode_steps / (max_return - min_return)`` over the kept episodes (1.0 when they
    all have the same return, e.g. a single kept episode)."""
    r = buffer.episode_returns
    span = float(r.max() - r.min()) if r.numel() else 0.0
    return float(max_episode_steps) / span if span > 0 else 1.0


class TransitionSampler:
    """Uniform, seeded sampler of single transitions over a buffer's kept trajectories.

    Args:
        buffer: the :class:`LaMoReplayBuffer` whose kept episodes (and normalisation) to use.
        batch_size: transitions per :meth:`sample` (default: the buffer's).
        seed: seed of this sampler's generator (default: the buffer's seed).
        dataset: the loader TensorDict, dataset name, Minari id or path the buffer was built
            from (default: the buffer's ``resolved`` dataset; required for a buffer built from a TensorDict).
        reward_scale: rewards are multiplied by it (see :func:`return_range_reward_scale`).
        device: where the transitions live and batches are returned.

    Attributes: ``num_transitions``, ``dataset_index`` (rows of the loader TensorDict, [N]),
    ``storage`` (the kept transitions, TensorDict [N]), ``generator``.
    """

    def __init__(self, buffer: LaMoReplayBuffer, batch_size: int | None = None, seed: int | None = None, *,
                 dataset: str | os.PathLike | TensorDict | None = None, reward_scale: float = 1.0,
                 device: str | torch.device = "cpu"):
        data = dataset
        if data is None:
            if buffer.source == "tensordict":
                raise ValueError("this buffer was built from a TensorDict: pass it as dataset=")
            data = buffer.resolved  # the files the buffer read, not its name looked up again
        if not isinstance(data, TensorDict):
            from .loader import load_minari_tensordict
            from .resolve import resolve_dataset

            data = load_minari_tensordict(resolve_dataset(data, allow_download=False))
        self.batch_size = int(batch_size or buffer.batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.seed = int(buffer.seed if seed is None else seed)
        self.reward_scale = float(reward_scale)
        idx = kept_transition_index(data, buffer)
        if idx.numel() != buffer.num_transitions:
            raise ValueError(f"the dataset gives {idx.numel()} kept transitions, the buffer holds "
                             f"{buffer.num_transitions}: pass the dataset the buffer was built from")

        def rows(key, dtype):
            return torch.as_tensor(data[key][idx], dtype=dtype)

        act = rows("action", torch.float32)
        obs = rows("observation", torch.float32)
        if not (torch.equal(act, buffer.storage_data["action"])
                and torch.equal((obs - buffer.obs_loc) / buffer.obs_scale, buffer.storage_data["observation"])):
            raise ValueError("the dataset's rows differ from the buffer's kept transitions: pass the dataset "
                             "the buffer was built from")
        loc, scale = buffer.obs_loc, buffer.obs_scale
        n = idx.numel()
        false = torch.zeros(n, 1, dtype=torch.bool)
        nxt = {
            "observation": (rows(("next", "observation"), torch.float32) - loc) / scale,
            "reward": rows(("next", "reward"), torch.float32).reshape(n, 1) * self.reward_scale,
            "terminated": rows(("next", "terminated"), torch.bool).reshape(n, 1),
            "truncated": rows(("next", "truncated"), torch.bool).reshape(n, 1),
        }
        nxt["done"] = nxt["terminated"] | nxt["truncated"]
        self.device = torch.device(device)
        self.storage = TensorDict(
            {"observation": buffer.storage_data["observation"], "action": act, "done": false,
             "terminated": false.clone(), "next": nxt},
            batch_size=[n],
        ).to(self.device)
        self.dataset_index = idx
        self.obs_loc, self.obs_scale = loc, scale
        self.generator = torch.Generator().manual_seed(self.seed)

    @property
    def num_transitions(self) -> int:
        return int(self.storage.shape[0])

    def __len__(self) -> int:
        return self.num_transitions

    def sample(self, batch_size: int | None = None, return_info: bool = False):
        """A ``[B]`` TensorDict of transitions (keys in the module docstring); with
        ``return_info=True`` also ``{"index": [B] into storage, "dataset_index": [B] loader rows}``."""
        index = torch.randint(self.num_transitions, (int(batch_size or self.batch_size),), generator=self.generator)
        flat = index.to(self.device)
        td = self.storage.apply(lambda t: t.index_select(0, flat), batch_size=[flat.numel()])
        if return_info:
            return td, {"index": index, "dataset_index": self.dataset_index[index]}
        return td

    def __iter__(self):
        while True:
            yield self.sample()

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state(), "seed": self.seed, "num_transitions": self.num_transitions}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if int(state_dict.get("num_transitions", self.num_transitions)) != self.num_transitions:
            raise ValueError(f"the saved sampler drew from {state_dict['num_transitions']} transitions, this one "
                             f"holds {self.num_transitions}: not the same data")
        self.generator.set_state(state_dict["generator"])

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(transitions={self.num_transitions}, B={self.batch_size}, seed={self.seed}, "
                f"reward_scale={self.reward_scale:g})")
