"""A content fingerprint of the data a run trains on.

:func:`data_fingerprint` hashes what a :class:`~torchrl_lamo.datasets.LaMoReplayBuffer` holds
after ratio subsampling and preprocessing: every array of its kept transitions (normalised
observations, actions, scaled returns-to-go, timesteps), the kept episodes' ids and lengths,
and the normalisation statistics. Two buffers with the same fingerprint feed a model the same
numbers, whatever the dataset's id or path; a dataset regenerated or replaced under the same id,
another ratio, seed, return scale or sampling scheme all give another fingerprint (the
``lamo-mujoco`` scheme adds nothing to the hash: the fingerprints of runs made before the schemes
existed, all of which sampled that way, stay valid; a run on Atari made then does not resume under
``lamo-atari``, it stops with :class:`~torchrl_lamo.trainer.data.DataChangedError`).

Atari's :class:`~torchrl_lamo.datasets.FrameReplayBuffer` keeps its frames memory-mapped (gigabytes):
its transitions are hashed whole, its frames at up to :data:`FRAME_SAMPLES` evenly spaced indices
(with their count and shape), so the cost stays bounded.

Cost: one pass of SHA-256 over the kept arrays, for 50K MuJoCo transitions
(~3.5 MB: 3-30 ms on a busy 2-core machine) and 0.15-0.2 s for 1M.
"""
from __future__ import annotations

import hashlib

import numpy as np
import torch

__all__ = ["data_fingerprint", "FRAME_SAMPLES", "FINGERPRINT_VERSION"]

FINGERPRINT_VERSION = "1"
FRAME_SAMPLES = 4096


def _update(h, name: str, value) -> None:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        value = value.as_tensor() if hasattr(value, "as_tensor") else value
        arr = np.ascontiguousarray(value.numpy())
    elif isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
    else:
        arr = np.ascontiguousarray(np.asarray(value))
    h.update(f"{name}:{arr.dtype.str}:{arr.shape};".encode())
    h.update(memoryview(arr).cast("B"))


def data_fingerprint(buffer) -> str:
    """A 32-hex-digit fingerprint of ``buffer``'s kept, preprocessed data (see the module docstring)."""
    h = hashlib.sha256()  # SHA-NI on most x86 CPUs: ~2x faster than blake2b here
    h.update(f"torchrl_lamo data fingerprint v{FINGERPRINT_VERSION};".encode())
    td = buffer.storage_data
    for key in sorted(td.keys(include_nested=True, leaves_only=True), key=str):
        _update(h, str(key), td.get(key))
    _update(h, "kept_episode_ids", np.asarray(buffer.kept_episode_ids, dtype=np.int64))
    _update(h, "episode_lengths", buffer.episode_lengths)
    _update(h, "obs_loc", torch.as_tensor(buffer.obs_loc))
    _update(h, "obs_scale", torch.as_tensor(buffer.obs_scale))
    h.update(f"return_scale:{float(buffer.return_scale)!r};".encode())
    sampling = getattr(buffer, "sampling", "lamo-mujoco")
    if sampling != "lamo-mujoco":  # the scheme every fingerprint before the schemes had: those stay valid
        h.update(f"sampling:{sampling};".encode())
    frames = getattr(buffer, "_frames_np", None)
    if frames is not None:
        n = int(frames.shape[0])
        idx = np.unique(np.linspace(0, max(n - 1, 0), num=min(n, FRAME_SAMPLES)).round().astype(np.int64))
        _update(h, "frames_sampled", np.asarray(frames[idx]))
        h.update(f"frames:{n}:{tuple(frames.shape[1:])};".encode())
    return h.hexdigest()[:32]
