"""The up-front memory check: one training batch and one evaluation round must fit in the memory
that is free now (RAM, or the GPU's for the training batch of a CUDA run). A run that would not
fit is refused before any work, naming the flag and a value that fits, instead of an allocator
error minutes in. Every estimate is a lower bound, so a refusal is never a guess; when the free
memory cannot be asked, the check is skipped.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

from ..._utils.errors import UsageError
from .values import flag

__all__ = ["check_memory", "obs_act_bytes"]


def check_memory(cfg) -> None:
    """Refuse ``cfg`` (a :class:`~torchrl_lamo.trainer.config.BaseConfig`) when one training step
    (what its ``train_memory(task)`` lists) or one evaluation round needs more than is free."""
    from ...envs.tasks import get_task, parse_targets

    task = get_task(cfg.env)
    world = max(1, _env_int("WORLD_SIZE", 1))
    local = max(1, min(world, _env_int("LOCAL_WORLD_SIZE", world)))
    on_gpu = cfg.device.startswith("cuda") or (cfg.device == "auto" and _cuda_present())
    for name, value, per_unit in cfg.train_memory(task):
        # each process holds its share; on a CPU every process of this machine shares the RAM
        share = math.ceil(value / world) * (1 if on_gpu else local)
        _fits(name, value, share * per_unit, per_unit * share / value, "GPU" if on_gpu else "RAM",
              lambda: _free_gpu(cfg.device) if on_gpu else _free_ram(), "one training step")
    n_targets = len(parse_targets(cfg.targets, task))
    obs, act = obs_act_bytes(task)
    # per episode: the env instance (>= 1 MiB for MuJoCo / ALE) and its rollout (obs, next obs, action);
    # Atari's evaluator trims the frames out of the stored rollout (evaluation/evaluator.py), so there
    # only the live frame stacks count, not one per step.
    stored_obs = 0 if task.is_atari else 2 * obs
    per_episode = n_targets * (_ENV_BYTES + 2 * obs + cfg.eval_max_steps * (stored_obs + 2 * act + 16))
    share = math.ceil(cfg.eval_episodes * local / world)
    _fits("eval_episodes", cfg.eval_episodes, share * per_episode, per_episode * share / cfg.eval_episodes,
          "RAM", _free_ram, f"one evaluation round ({n_targets} targets x {cfg.eval_episodes} episodes of up to "
          f"{cfg.eval_max_steps} steps)")


_ENV_BYTES = 1 << 20
_GIB = 1 << 30


def obs_act_bytes(task) -> tuple[int, int]:
    """Bytes of one observation and one action as the trainers hold them (float32; Atari: stacked
    uint8 frames); unknown tasks count 4 bytes each (a lower bound)."""
    if task.is_atari:
        return 4 * 84 * 84, 4 * 18
    dims = {"Hopper-v5": (11, 3), "HalfCheetah-v5": (17, 6), "Walker2d-v5": (17, 6)}.get(task.env_id, (1, 1))
    return 4 * dims[0], 4 * dims[1]


def _env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(name, default))
    except ValueError:
        return default


def _cuda_present() -> bool:
    from ..._utils.runtime import cuda_present

    return cuda_present()


def _fits(name: str, value: int, need: float, per_unit: float, where: str, free: Callable[[], int | None],
          what: str) -> None:
    if need < _GIB:  # anything fits: ask the system nothing
        return
    avail = free()
    if avail is None or need <= avail:
        return
    fit = int(0.8 * avail // per_unit) if per_unit > 0 else 0
    advice = f"use {flag(name)} {fit} or less" if fit >= 1 else "not even a value of 1 fits; free memory first"
    raise UsageError(f"{flag(name)} {value}: {what} needs at least {need / _GIB:.1f} GiB of {where} and "
                     f"{avail / _GIB:.1f} GiB are free; {advice}.")


def _free_ram() -> int | None:
    """Bytes of RAM this process may still take: MemAvailable, capped by a cgroup (v2) limit."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            avail = min(avail, max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return avail


def _free_gpu(device: str) -> int | None:
    """Free bytes of this process's GPU (``cuda:N``, else the torchrun local rank's); ``None`` when
    it cannot be asked (the check is then skipped, never guessed)."""
    try:
        import torch

        if not torch.cuda.is_available():
            return None
        index = int(device.split(":", 1)[1]) if ":" in device else _env_int("LOCAL_RANK", 0)
        return int(torch.cuda.mem_get_info(index)[0])
    except Exception:  # noqa: BLE001 - no driver, bad index: resolve_device reports it later
        return None
