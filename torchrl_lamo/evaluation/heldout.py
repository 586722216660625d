"""The action loss of any action-predicting TensorDict policy on held-out segments.

:func:`heldout_action_loss` runs ``policy`` on each ``[b, K]`` batch (e.g.
:meth:`LaMoReplayBuffer.heldout_batches <torchrl_lamo.datasets.LaMoReplayBuffer.heldout_batches>`)
and compares what it writes under ``action_pred`` with the dataset's ``action``:

* continuous actions: the squared error averaged over the action dimensions (the training MSE of
  :class:`~torchrl_lamo.LaMoLoss` and of the BC baseline);
* discrete actions (``action_pred`` holds logits): the cross-entropy of the dataset's action.

The mean is over every valid (``mask``) step of all batches together, padding never counted: one
number per call, whatever the batch split. The policy runs under ``torch.no_grad``, in eval mode
(dropout off) and TorchRL's deterministic exploration (a stochastic actor gives its
deterministic action, what the evaluator plays); its train/eval mode is restored after. No
random number is drawn, so a run's training stream (and its exact resume) is unchanged.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["heldout_action_loss", "HELDOUT_KEYS"]

#: The keys :func:`heldout_action_loss` returns (each evaluation row of a run carries them).
HELDOUT_KEYS = ("heldout_action_loss", "heldout_positions")


def heldout_action_loss(policy: torch.nn.Module | TensorDictModuleBase, batches: Iterable[TensorDictBase], *,
                        discrete: bool = False, action_key="action", pred_key="action_pred", mask_key="mask",
                        device: torch.device | str | None = None,
                        autocast_dtype: torch.dtype | None = None) -> dict[str, float | int | None]:
    """``{"heldout_action_loss": mean error over valid steps (None when there are none),
    "heldout_positions": their count}`` of ``policy`` on ``batches`` (see the module docstring).

    ``action_key`` / ``pred_key`` / ``mask_key``: the dataset action, the policy's output and the
    valid-step mask (a batch without the mask counts every step); ``device``: where the batches
    go (default: where they are); ``autocast_dtype``: the forward's autocast (the error is fp32)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    was_training = policy.training
    policy.eval()
    total, count = torch.zeros((), dtype=torch.float64), 0
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for td in batches:
                td = td.to(device) if device is not None else td
                dev = td.device if td.device is not None else torch.device("cpu")
                cast = (torch.autocast(dev.type, dtype=autocast_dtype) if autocast_dtype is not None
                        else contextlib.nullcontext())
                with cast:
                    pred = policy(td.copy()).get(pred_key)
                mask = td.get(mask_key, None)
                mask = torch.ones(td.batch_size, dtype=torch.bool, device=pred.device) if mask is None else mask.bool()
                err = _errors(pred.float(), td.get(action_key), mask.shape, discrete)
                total += err.masked_select(mask.to(err.device)).double().sum().cpu()
                count += int(mask.sum())
    finally:
        policy.train(was_training)
    return {"heldout_action_loss": float(total / count) if count else None, "heldout_positions": count}


def _errors(pred: torch.Tensor, target: torch.Tensor, shape: torch.Size, discrete: bool) -> torch.Tensor:
    """The per-step error ``[*shape]``: MSE over the action dims, or the cross-entropy of the
    action index (``target`` of indices ``shape`` / ``[*shape, 1]``, or one-hot like ``pred``)."""
    if not discrete:
        return (pred - target.to(pred.device).float()).pow(2).mean(-1)
    target = target.to(pred.device)
    if target.shape == pred.shape and pred.shape[-1] > 1:  # one-hot
        target = target.argmax(-1)
    target = target.reshape(shape).long()
    return torch.nn.functional.cross_entropy(pred.reshape(-1, pred.shape[-1]), target.reshape(-1),
                                             reduction="none").view(shape)
