"""Reading offline data for LaMo: name resolution, verified Minari loading, ratio
subsampling, DT segment sampling and the language corpus of the auxiliary loss.

This part only reads: making data (behaviour policies, controllers, generation) is
:mod:`torchrl_lamo.data_making`, the part above it. The making names below stay importable
from here for existing code; they resolve on first use and none of the reading modules
imports them.

Public names:

* :class:`LaMoReplayBuffer`: the ratio-subsampled dataset with
  ``.sample() -> TensorDict[B, K]`` (``observation``, ``action``, ``return_to_go``,
  ``timestep``, ``mask``);
* :class:`SegmentSampler`: the vectorised K-step segment sampler of the MuJoCo scheme (a TorchRL ``Sampler``);
  :class:`FullWindowSampler`: full K-step windows, the Atari scheme;
* :class:`FrameReplayBuffer`: the same for Atari frame datasets (single uint8 frames, memory-mapped,
  4-frame stacks built at sampling time); :func:`make_replay_buffer` picks the right buffer;
  :func:`load_dqn_replay` / :meth:`FrameReplayBuffer.from_dqn_replay` read DQN-replay files through
  TorchRL's ``AtariDQNExperienceReplay`` (local files only);
* :data:`SAMPLING_SCHEMES`: the named ratio/segment sampling schemes (``lamo-mujoco``, ``lamo-atari``),
  each task's in ``Task.sampling``;
* :class:`TransitionSampler`: single transitions (``observation``, ``action``, ``next``) of the
  buffer's kept trajectories, for the value-based baselines;
* :func:`load_minari_tensordict`: verified Minari -> memory-mapped TensorDict loader;
* :func:`resolve_dataset`, :func:`generated_dataset_id`;
* :func:`data_fingerprint`: a content hash of a buffer's kept data (pinned by a run, checked on resume);
* errors: :class:`DatasetNotFoundError`, :class:`UnknownDatasetError`,
  :class:`DatasetCorruptError`, :class:`InvalidDataError`;
* from :mod:`torchrl_lamo.data_making`: :func:`ensure_dataset`, :func:`generate_dataset`,
  :func:`train_policy`, :func:`load_policy`, :func:`evaluate_policy` (imported on first use of
  these names, not by ``import torchrl_lamo.datasets``);
* :class:`LanguageCorpus`, :func:`smollm2_tokenizer`.

Command line: ``python -m torchrl_lamo.datasets {generate,train-policy,info} ...``.
"""
import importlib

from .._utils.lazy import lazy_exports

# Every name loads its module on first use: `python -m torchrl_lamo.datasets` starts (and takes
# Ctrl-C as one line) before torch, torchrl and minari are imported, and `import
# torchrl_lamo.datasets.errors` stays light.
_EXPORTS = {
    "SAMPLING_SCHEMES": "buffer", "FullWindowSampler": "buffer", "LaMoReplayBuffer": "buffer",
    "SegmentSampler": "buffer", "subsample_episodes": "buffer",
    "LanguageCorpus": "corpus", "smollm2_tokenizer": "corpus",
    "DatasetCorruptError": "errors", "DatasetNotFoundError": "errors", "InvalidDataError": "errors",
    "UnknownDatasetError": "errors",
    "data_fingerprint": "fingerprint",
    "FrameReplayBuffer": "frame_buffer", "load_dqn_replay": "frame_buffer", "load_frame_dataset": "frame_buffer",
    "make_replay_buffer": "frame_buffer",
    "load_minari_tensordict": "loader",
    "ResolvedDataset": "resolve", "generated_dataset_id": "resolve", "minari_root": "resolve",
    "resolve_dataset": "resolve",
    "TransitionSampler": "transitions",
}

# Names of the making part that code imports from here. A name, not an import: the reading
# modules never import torchrl_lamo.data_making (tests/test_layout.py), and this map resolves
# on first use, so `import torchrl_lamo.datasets` loads no generator and no SAC code.
_FROM_DATA_MAKING = frozenset({
    "BatchedPolicy", "ensure_dataset", "evaluate_policy", "generate_dataset", "load_policy", "load_policy_card",
    "policy_path", "train_policy",
})

_reading_getattr, _reading_dir = lazy_exports(__name__, globals(), _EXPORTS)


def __getattr__(name: str):
    if name in _FROM_DATA_MAKING:
        value = getattr(importlib.import_module("torchrl_lamo.data_making"), name)
        globals()[name] = value
        return value
    return _reading_getattr(name)


def __dir__():
    return sorted(set(_reading_dir()) | _FROM_DATA_MAKING)


__all__ = [
    "BatchedPolicy",
    "DatasetCorruptError",
    "DatasetNotFoundError",
    "FrameReplayBuffer",
    "FullWindowSampler",
    "InvalidDataError",
    "LaMoReplayBuffer",
    "LanguageCorpus",
    "ResolvedDataset",
    "SAMPLING_SCHEMES",
    "SegmentSampler",
    "TransitionSampler",
    "UnknownDatasetError",
    "data_fingerprint",
    "ensure_dataset",
    "evaluate_policy",
    "generate_dataset",
    "generated_dataset_id",
    "load_dqn_replay",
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
