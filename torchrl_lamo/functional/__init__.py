"""Stateless tensor functions that a model part and a loss both need (below ``modules`` and ``objectives``)."""

from .chunked_ce import FrozenHeadCrossEntropy, chunked_cross_entropy_sum

__all__ = ["FrozenHeadCrossEntropy", "chunked_cross_entropy_sum"]
