"""Losses (TorchRL ``LossModule``s)."""

from .lamo_loss import LaMoLoss

__all__ = ["LaMoLoss"]
