"""Losses (TorchRL ``LossModule``s) and the chunked LM cross-entropy they build on."""

from ..functional.chunked_ce import FrozenHeadCrossEntropy, chunked_cross_entropy_sum
from .lamo_loss import LaMoLoss

__all__ = ["FrozenHeadCrossEntropy", "LaMoLoss", "chunked_cross_entropy_sum"]
