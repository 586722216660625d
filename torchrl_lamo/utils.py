"""The helpers a script or a user needs around the core parts, under public names.

The implementations live in the package's private ``_utils`` part (which every part may import);
this module is their public home, for examples, benchmarks and user code (``tests/test_layout.py``
fails if a file outside the package imports a private module). Names load on first use, so
``from torchrl_lamo.utils import cuda_present`` (what an example's ``--help`` path needs) pays for
no torch import.
"""

from __future__ import annotations

from ._utils.lazy import lazy_exports

_EXPORTS = {
    # runtime: versions, hardware, device, threads
    "cuda_present": "_utils.runtime",
    "versions": "_utils.runtime",
    "hardware": "_utils.runtime",
    "resolve_device": "_utils.runtime",
    "num_threads": "_utils.runtime",
    # a backbone's facts from its config alone (no weights)
    "LMInfo": "_utils.lm_info",
    "BackboneNotFound": "_utils.lm_info",
    "describe_backbone": "_utils.lm_info",
    "OFFLINE_NAMES": "_utils.lm_info",
    # torchrun process groups and per-rank values
    "DistInfo": "_utils.distributed",
    "init_distributed": "_utils.distributed",
    "per_rank": "_utils.distributed",
    "rank_seed": "_utils.distributed",
    # the seed plan
    "language_seed": "_utils.seeds",
    "heldout_seed": "_utils.seeds",
    "eval_episode_seed": "_utils.seeds",
    "behaviour_seed": "_utils.seeds",
    # torch.compile of a policy
    "COMPILE_MODES": "_utils.compile",
    "compile_policy": "_utils.compile",
    "uncompile_policy": "_utils.compile",
    # precision
    "PRECISION_CHOICES": "_utils.precision",
    "autocast": "_utils.precision",
    "cpu_bf16_support": "_utils.precision",
    "precision_name": "_utils.precision",
    "resolve_precision": "_utils.precision",
    # atomic, strict-JSON file writes
    "atomic_write_bytes": "_utils.io",
    "atomic_write_json": "_utils.io",
    "to_json": "_utils.io",
}

__all__ = list(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__package__, globals(), _EXPORTS)  # module names relative to torchrl_lamo
