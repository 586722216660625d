"""Offline data for LaMo: D4RL-style MuJoCo datasets, ratio subsampling, DT segment
sampling and the language corpus of the auxiliary loss.

Public names:

* :class:`LaMoReplayBuffer` (alias :data:`TrajectoryDataset`): the ratio-subsampled
  dataset with ``.sample() -> TensorDict[B, K]`` (``observation``, ``action``,
  ``return_to_go``, ``timestep``, ``mask``);
* :class:`SegmentSampler`: the vectorised K-step segment sampler (a TorchRL ``Sampler``);
* :func:`load_minari_tensordict`: verified Minari -> memory-mapped TensorDict loader;
* :func:`resolve_dataset`, :class:`DatasetNotFoundError`, :class:`DatasetCorruptError`;
* :func:`generate_dataset`, :func:`train_policy`, :func:`load_policy`, :func:`evaluate_policy`;
* :class:`LanguageCorpus`, :func:`smollm2_tokenizer`.

Command line: ``python -m torchrl_lamo.datasets {generate,train-policy,info} ...``.
"""
from .behavior import BatchedPolicy, evaluate_policy, load_policy, policy_path, train_policy
from .buffer import LaMoReplayBuffer, SegmentSampler, subsample_episodes
from .corpus import LanguageCorpus, smollm2_tokenizer
from .generate import generate_dataset
from .loader import DatasetCorruptError, load_minari_tensordict
from .resolve import DatasetNotFoundError, ResolvedDataset, minari_root, resolve_dataset

TrajectoryDataset = LaMoReplayBuffer

__all__ = [
    "BatchedPolicy",
    "DatasetCorruptError",
    "DatasetNotFoundError",
    "LaMoReplayBuffer",
    "LanguageCorpus",
    "ResolvedDataset",
    "SegmentSampler",
    "TrajectoryDataset",
    "evaluate_policy",
    "generate_dataset",
    "load_minari_tensordict",
    "load_policy",
    "minari_root",
    "policy_path",
    "resolve_dataset",
    "smollm2_tokenizer",
    "subsample_episodes",
    "train_policy",
]
