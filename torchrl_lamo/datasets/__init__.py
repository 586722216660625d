"""Offline data for LaMo: D4RL-style MuJoCo datasets, ratio subsampling, DT segment
sampling and the language corpus of the auxiliary loss.

Public names:

* :class:`LaMoReplayBuffer`: the ratio-subsampled dataset with
  ``.sample() -> TensorDict[B, K]`` (``observation``, ``action``, ``return_to_go``,
  ``timestep``, ``mask``);
* :class:`SegmentSampler`: the vectorised K-step segment sampler (a TorchRL ``Sampler``);
* :class:`FrameReplayBuffer`: the same for Atari frame datasets (single uint8 frames, memory-mapped,
  4-frame stacks built at sampling time); :func:`make_replay_buffer` picks the right buffer;
* :class:`TransitionSampler`: single transitions (``observation``, ``action``, ``next``) of the
  buffer's kept trajectories, for the value-based baselines;
* :func:`load_minari_tensordict`: verified Minari -> memory-mapped TensorDict loader;
* :func:`resolve_dataset`, :func:`ensure_dataset`, :func:`generated_dataset_id`;
* :func:`data_fingerprint`: a content hash of a buffer's kept data (pinned by a run, checked on resume);
* errors: :class:`DatasetNotFoundError`, :class:`UnknownDatasetError`,
  :class:`DatasetCorruptError`, :class:`InvalidDataError`;
* :func:`generate_dataset`, :func:`train_policy`, :func:`load_policy`, :func:`evaluate_policy`
  (the SAC behaviour module is imported on first use of these names, not by
  ``import torchrl_lamo.datasets``);
* :class:`LanguageCorpus`, :func:`smollm2_tokenizer`.

Command line: ``python -m torchrl_lamo.datasets {generate,train-policy,info} ...``.
"""
from .._utils.lazy import lazy_exports
from .buffer import LaMoReplayBuffer, SegmentSampler, subsample_episodes
from .corpus import LanguageCorpus, smollm2_tokenizer
from .errors import DatasetCorruptError, DatasetNotFoundError, InvalidDataError, UnknownDatasetError
from .fingerprint import data_fingerprint
from .frames import FrameReplayBuffer, load_frame_dataset, make_replay_buffer
from .generate import generate_dataset
from .loader import load_minari_tensordict
from .resolve import ResolvedDataset, ensure_dataset, generated_dataset_id, minari_root, resolve_dataset
from .transitions import TransitionSampler

_LAZY = {  # the SAC behaviour module (torchrl objectives/collectors) loads on first use
    "BatchedPolicy": "behavior",
    "evaluate_policy": "behavior",
    "load_policy": "behavior",
    "load_policy_card": "behavior",
    "policy_path": "behavior",
    "train_policy": "behavior",
}


__getattr__, __dir__ = lazy_exports(__name__, globals(), _LAZY)

__all__ = [
    "BatchedPolicy",
    "DatasetCorruptError",
    "DatasetNotFoundError",
    "FrameReplayBuffer",
    "InvalidDataError",
    "LaMoReplayBuffer",
    "LanguageCorpus",
    "ResolvedDataset",
    "SegmentSampler",
    "TransitionSampler",
    "UnknownDatasetError",
    "data_fingerprint",
    "ensure_dataset",
    "evaluate_policy",
    "generate_dataset",
    "generated_dataset_id",
    "load_frame_dataset",
    "load_minari_tensordict",
    "load_policy",
    "load_policy_card",
    "make_replay_buffer",
    "minari_root",
    "policy_path",
    "resolve_dataset",
    "smollm2_tokenizer",
    "subsample_episodes",
    "train_policy",
]
