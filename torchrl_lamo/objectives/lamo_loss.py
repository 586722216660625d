"""LaMoLoss: masked action MSE plus the auxiliary language-modelling term."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from .._utils.distributed import data_parallel_world, valid_share
from ..modules.actor import LaMoActor, find_lamo_network

__all__ = ["LaMoLoss"]


class LaMoLoss(LossModule):
    """LaMo's objective as a TorchRL :class:`~torchrl.objectives.LossModule`.

    ``loss_action`` is the MSE between the actor's predicted and the dataset's
    actions over valid (unpadded) steps; for a discrete actor (``action_space="discrete"``)
    it is the cross-entropy of the predicted logits against the dataset's action indices
    over valid steps. ``loss_language`` is ``lm_weight`` times the
    next-token cross-entropy of a token batch sent through the *same* adapted LM
    blocks with the LM's own (frozen) token embedding and head. The total loss is the
    sum of the ``loss_*`` entries; ``language_ce`` (unweighted, detached) is logged
    beside them and must not be summed.

    Data-parallel (DDP / FSDP under ``torchrun``): each rank's masked terms divide by its share
    of the valid steps of all ranks (see :attr:`sync_valid_count`), not by its own count, so
    the averaged gradient is the one-process gradient of the global batch, padding included.
    A rank's own ``loss_action`` is then its contribution, not its batch's mean; the mean of
    the ranks' values (what the trainer logs) is the global batch's masked mean.

    Args:
        actor_network: the actor being trained: a :class:`LaMoActor`, or any TensorDict module
            that writes the prediction key (``action_pred``; ``loss.set_keys(action_pred=...)``), e.g.
            a :class:`~torchrl_lamo.LaMoNetwork` in a ``TensorDictModule`` or a stochastic one in
            its ``ProbabilisticActor`` (trained on its deterministic action). The language term
            needs a LaMo network inside it (its backbone); the alignment term a :class:`LaMoActor`.
        action_space: ``"continuous"`` (masked MSE) or ``"discrete"`` (masked cross-entropy);
            default: the LaMo network's config, else ``"continuous"``.
        lm_weight: lambda, the language-term weight (paper: 0, 0.1 or 1). With 0 no
            language forward runs at all.
        language_batches: an iterable of ``LongTensor [n, T]`` token blocks (for
            example :class:`torchrl_lamo.datasets.LanguageCorpus` batches); one batch is
            drawn per call unless the input holds the ``language_input_ids`` key.

    The language batch can travel with the RL batch under the ``language_input_ids`` key:
    as a plain entry of a tensordict without batch dims (what ``@dispatch`` builds from
    keyword tensors), or as non-tensor data of a ``[B, K]`` segment batch
    (``batch.set_non_tensor("language_input_ids", ids)``), since its shape ``[n, T]`` is not
    the segment batch's. Called with keyword tensors, the loss returns the tuple
    ``(loss_action, loss_language, language_ce)``:

    >>> loss_action, loss_language, ce = loss(return_to_go=rtg, observation=obs, action=act,
    ...                                       timestep=t, mask=mask)  # doctest: +SKIP
        lm_chunk_size: tokens per logits chunk in the language loss (memory knob).
        alignment_weight: weight of Wiki-RL's embedding-alignment term ``loss_alignment``
            (0: off; Wiki-RL: 0.1), ``-mean max_j cos(token_i, alignment_centers_j)`` over the
            valid RL tokens (:mod:`torchrl_lamo.objectives.alignment`), times
            ``alignment_scale`` (a plain attribute the script anneals, 1.0 by default).
        alignment_centers: ``[M, H]`` centroids of the LM's word embeddings
            (:func:`~torchrl_lamo.objectives.alignment.token_table_centroids`).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(...)``).

        Attributes:
            action_target: dataset action ``[*B, K, act_dim]``. Default ``"action"``.
            action_pred: the actor's prediction. Default ``"action_pred"``.
            mask: valid-step mask ``[*B, K]``. Default ``"mask"``.
            language_input_ids: token blocks ``[n, T]`` of the language term.
                Default ``"language_input_ids"``.
        """

        action_target: NestedKey = "action"
        action_pred: NestedKey = "action_pred"
        mask: NestedKey = "mask"
        language_input_ids: NestedKey = "language_input_ids"

    default_keys = _AcceptedKeys()
    tensor_keys: _AcceptedKeys

    #: Whether the masked means divide by this rank's share of the valid steps of all ranks
    #: (:func:`~torchrl_lamo._utils.distributed.valid_share`, one all-reduce of one number)
    #: instead of by its own count, so that DDP's (or FSDP's) average of the ranks' gradients
    #: is the one-process gradient of the global batch's masked mean. ``None`` (default): when
    #: a process group of several ranks is initialised and gradients are on (a training step,
    #: run by every rank); ``False``: never (each rank's own masked mean); ``True``: always.
    sync_valid_count: bool | None = None

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        *,
        lm_weight: float = 0.0,
        language_batches: Iterable[torch.Tensor] | None = None,
        lm_chunk_size: int = 1024,
        alignment_weight: float = 0.0,
        alignment_centers: torch.Tensor | None = None,
        action_space: str | None = None,
    ):
        super().__init__()
        if not (isinstance(actor_network, torch.nn.Module) and hasattr(actor_network, "in_keys")
                and hasattr(actor_network, "out_keys")):
            raise TypeError(f"LaMoLoss needs a LaMoActor or another TensorDict module (in_keys/out_keys) writing the "
                            f"prediction, got {type(actor_network).__name__}; wrap a tensor module in "
                            "tensordict.nn.TensorDictModule.")
        network = find_lamo_network(actor_network)
        if action_space is None:
            action_space = network.config.action_space if network is not None else "continuous"
        if action_space not in ("continuous", "discrete"):
            raise ValueError(f"action_space must be 'continuous' or 'discrete', got {action_space!r}.")
        self.action_space = action_space
        if lm_weight > 0 and network is None:
            raise ValueError("lm_weight > 0 needs a LaMo network inside actor_network (the language term runs "
                             "through its backbone).")
        if alignment_weight > 0 and not isinstance(actor_network, LaMoActor):
            raise ValueError("alignment_weight > 0 needs a LaMoActor as actor_network (the term reads its tokens).")
        if lm_weight < 0:
            raise ValueError(f"lm_weight must be >= 0, got {lm_weight}.")
        # A plain submodule (not functionalised): the LM's tied weights and peft layers
        # must stay exactly as Hugging Face built them.
        self.actor_network = actor_network
        self.lm_weight = float(lm_weight)
        if alignment_weight < 0:
            raise ValueError(f"alignment_weight must be >= 0, got {alignment_weight}.")
        if alignment_weight > 0 and alignment_centers is None:
            raise ValueError("alignment_weight > 0 needs alignment_centers (token_table_centroids(...)).")
        self.alignment_weight, self.alignment_scale = float(alignment_weight), 1.0
        self.register_buffer("alignment_centers", None if alignment_centers is None
                             else alignment_centers.detach().float().clone(), persistent=False)
        self.lm_chunk_size = lm_chunk_size
        self._language_iter: Iterator[torch.Tensor] | None = None
        if language_batches is not None:
            self.set_language_batches(language_batches)

    def set_language_batches(self, language_batches: Iterable[torch.Tensor]) -> None:
        self._language_iter = iter(language_batches)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        # The actor reads the action slot of its input; renaming the target renames that too.
        keys = set(self.actor_network.in_keys)
        keys.update([self.tensor_keys.action_target, self.tensor_keys.mask])
        if self.lm_weight > 0:
            keys.add(self.tensor_keys.language_input_ids)
        return sorted(keys, key=str)

    @property
    def out_keys(self):
        keys = ["loss_action", "loss_language", "language_ce"]
        return keys + ["loss_alignment"] if self.alignment_weight > 0 else keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        tokens = None
        if self.alignment_weight > 0:  # the tensor forward, which also hands back the RL tokens
            k = self.actor_network.keys
            pred, tokens = self.actor_network.predict(
                tensordict.get(k["return_to_go"]), tensordict.get(k["observation"]), tensordict.get(k["action"]),
                tensordict.get(k["timestep"]), tensordict.get(k["mask"], None), return_tokens=True)
        else:
            # Predict only on a shallow copy so the caller's batch is not mutated.
            written = self.actor_network(tensordict.copy())
            if self.tensor_keys.action_pred not in written.keys(include_nested=True):
                raise KeyError(f"LaMoLoss: the actor wrote no {self.tensor_keys.action_pred!r} (its out_keys: "
                               f"{list(self.actor_network.out_keys)}); set loss.set_keys(action_pred=...) to its key.")
            pred = written.get(self.tensor_keys.action_pred)
        # The loss is fp32 even under bf16 autocast (CPU autocast leaves a hand-written MSE in bf16).
        pred = pred.float()
        target = tensordict.get(self.tensor_keys.action_target)
        mask = tensordict.get(self.tensor_keys.mask, None)
        if mask is None:
            mask = torch.ones(pred.shape[:-1], dtype=torch.bool, device=pred.device)
        mask = mask.to(pred.device).bool()
        n_valid = mask.sum()
        share = self._valid_share(n_valid)  # None on one process: each mean over this batch alone
        if self.action_space == "discrete":
            loss_action = _masked_cross_entropy(pred, target, mask, share)
        else:
            err = (pred - target.float()).pow(2).sum(-1)
            total = torch.where(mask, err, torch.zeros_like(err)).sum()
            if share is None:
                loss_action = total / (n_valid.clamp_min(1) * pred.shape[-1])
            else:
                loss_action = total / (share.to(total.dtype) * pred.shape[-1])
        out = TensorDict(loss_action=loss_action, batch_size=[])

        if self.lm_weight > 0:
            ids = self._language_batch(tensordict)
            ids = ids.to(pred.device, non_blocking=True)
            ce = find_lamo_network(self.actor_network).backbone.language_loss(ids, chunk_size=self.lm_chunk_size)
            out.set("loss_language", self.lm_weight * ce)
            out.set("language_ce", ce.detach())
        else:
            zero = loss_action.new_zeros(())
            out.set("loss_language", zero)
            out.set("language_ce", zero)
        if tokens is not None:
            from .alignment import alignment_loss

            token_mask = mask.reshape(-1, mask.shape[-1]).repeat_interleave(3, dim=1)
            align = alignment_loss(tokens, self.alignment_centers, token_mask)
            if share is not None:  # from this rank's mean (over 3 n_valid tokens) to its share of the global one
                align = align * (n_valid.clamp_min(1).to(align.dtype) / share.to(align.dtype))
            out.set("loss_alignment", self.alignment_weight * self.alignment_scale * align)
        return out

    def _valid_share(self, n_valid: torch.Tensor) -> torch.Tensor | None:
        # The language term needs none: every rank sends lm_batch_size / N unpadded blocks of
        # the same length, so the ranks' token counts are equal and the mean of their means is
        # the global mean.
        sync = self.sync_valid_count
        if sync is None:
            sync = torch.is_grad_enabled() and data_parallel_world() > 1
        return valid_share(n_valid) if sync else None

    def _language_batch(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.language_input_ids
        if key in tensordict.keys(include_nested=True):
            ids = tensordict.get_non_tensor(key) if tensordict.is_non_tensor(key) else tensordict.get(key)
            return torch.as_tensor(ids)
        if self._language_iter is None:
            raise RuntimeError(
                f"lm_weight > 0 but no language data: put token blocks under {key!r} in the input, or pass "
                "language_batches=... to LaMoLoss (or call set_language_batches(...))."
            )
        try:
            return next(self._language_iter)
        except StopIteration as err:
            raise RuntimeError("The language batch iterator is exhausted; give LaMoLoss an endless iterator.") from err


def _masked_cross_entropy(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                          share: torch.Tensor | None = None) -> torch.Tensor:
    """Mean CE over valid steps; ``target`` holds indices ``[*B, K]`` / ``[*B, K, 1]`` or one-hot ``[*B, K, A]``.
    ``share``: the divisor instead of the valid count (this rank's share of all ranks' count)."""
    if target.shape == logits.shape and target.shape[-1] > 1:
        target = target.argmax(-1)
    elif target.dim() == logits.dim():
        target = target.squeeze(-1)
    target = target.long()
    ce = torch.nn.functional.cross_entropy(logits.flatten(0, -2), target.flatten().clamp_min(0), reduction="none")
    ce = ce.reshape(mask.shape)
    total = torch.where(mask, ce, torch.zeros_like(ce)).sum()
    return total / (mask.sum().clamp_min(1) if share is None else share.to(total.dtype))
