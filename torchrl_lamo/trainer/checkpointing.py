"""A run's checkpoint: what it holds, and its write and load through the :class:`RunDir`
(atomic files there: the weights as safetensors, the rest as one state file).

A checkpoint holds the trainable weights, the optimiser and LR schedule, every rank's random
streams (the ``stateful`` objects and the RNG), the loop's :class:`TrainState` and which steps
ran on how many processes. Rank 0 alone writes; it gathers the other ranks' streams first.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from typing import Any

import torch

from .._utils.distributed import DistInfo
from .._utils.rng import rng_state, set_rng_state
from ..modules.sharding import full_tensors, like_parameters, shard_optimizer_state_like_parameters
from .run_dir import RunDir

__all__ = ["CheckpointContents", "Checkpointer", "GeneratorState", "TrainState", "world_segments"]


@dataclasses.dataclass
class TrainState:
    """What the loop carries across checkpoints."""

    step: int = 0
    wall_time_s: float = 0.0
    samples: int = 0
    eval_time_s: float = 0.0
    evals: list = dataclasses.field(default_factory=list)
    train_log: list = dataclasses.field(default_factory=list)
    extra_evals: list = dataclasses.field(default_factory=list)
    # Which steps ran on how many processes, up to ``step``: [{from_step, to_step, world_size}].
    world_segments: list = dataclasses.field(default_factory=list)


class GeneratorState:
    """``state_dict``/``load_state_dict`` for a ``torch.Generator`` (checkpointed with the run)."""

    def __init__(self, generator: torch.Generator):
        self.generator = generator

    def state_dict(self) -> dict:
        return {"state": self.generator.get_state()}

    def load_state_dict(self, sd: dict) -> None:
        self.generator.set_state(sd["state"])


@dataclasses.dataclass
class CheckpointContents:
    """What a checkpoint stores besides the optimiser and the LR schedule.

    Args:
        stateful: objects with ``state_dict``/``load_state_dict`` (the segment sampler, a
            language-stream generator, ...), saved per rank.
        trainable_state: ``() -> dict`` of the model's weights to save (default: the
            parameters that require grad).
        load_trainable_state: ``(dict) -> None`` (default: ``load_state_dict(strict=False)``).
    """

    stateful: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    trainable_state: Callable[[], dict] | None = None
    load_trainable_state: Callable[[dict], None] | None = None


def world_segments(saved: list[dict], segment_start: int, step: int, world_size: int) -> list[dict]:
    """The ``saved`` segments, then this invocation's steps (from ``segment_start`` to ``step``)
    on ``world_size`` processes, merged into the last segment when that ran on as many."""
    segments = [dict(s) for s in saved]
    if step > segment_start:
        last = segments[-1] if segments else None
        if last and last["world_size"] == world_size and last["to_step"] == segment_start and not last.get("assumed"):
            last["to_step"] = step
        else:
            segments.append({"from_step": segment_start, "to_step": step, "world_size": world_size})
    return segments


class Checkpointer:
    """Writes and loads the checkpoint of one run (``run`` is ``None`` on ranks > 0).
    ``step`` is the step of the checkpoint on disk (``None``: none yet)."""

    def __init__(self, run: RunDir | None, dist: DistInfo, model: torch.nn.Module, optimizer, scheduler,
                 contents: CheckpointContents, name: str):
        self.run, self.dist, self.model, self.optimizer, self.scheduler = run, dist, model, optimizer, scheduler
        self.name, self.stateful = name, dict(contents.stateful)
        self._trainable_state = contents.trainable_state or self._default_trainable_state
        self._load_trainable_state = (contents.load_trainable_state
                                      or (lambda sd: model.load_state_dict(sd, strict=False)))
        self.step: int | None = None

    def gather(self) -> tuple[list[dict], dict, dict]:
        """``(streams of every rank, weights, optimiser state)``: collectives, on every rank."""
        # Every rank's own streams (its segment sampler, language stream, dropout RNG) go to rank 0.
        streams = self.dist.all_gather_object(
            {"stateful": {k: v.state_dict() for k, v in self.stateful.items()}, "rng": rng_state()})
        # Whole tensors (FSDP shards are gathered, a collective on every rank): a sharded run's
        # checkpoint is the same file as a replicated one's, and resumes either way.
        weights, optimizer_state = full_tensors((self._trainable_state(), self.optimizer.state_dict()))
        return streams, weights, optimizer_state

    def write(self, step: int, train_state_json: str, streams: list[dict], weights: dict, optimizer_state: dict,
              logger_json: str | None) -> None:
        """Rank 0: the checkpoint of ``step`` (from :meth:`gather`), written atomically."""
        state = {
            "step": step,
            "optimizer": optimizer_state,
            "scheduler": self.scheduler.state_dict(),
            **streams[0],  # rank 0's, where a one-process run keeps its own
            "train_state_json": train_state_json,
            "world_size": self.dist.world_size,
        }
        if self.dist.enabled:
            state["rank_streams"] = streams[1:]
        if logger_json is not None:
            state["logger_json"] = logger_json
        self.run.save_checkpoint(weights, state, {"format": "torchrl_lamo trainable weights", "name": self.name})
        self.step = step

    def load(self) -> TrainState:
        """Every rank: the weights, optimiser, schedule, this rank's streams and RNG from the
        checkpoint (rank 0 reads the files, then shares them), and the loop's saved state."""
        # The other ranks may not even see the folder.
        weights, saved = self.dist.broadcast_object(self.run.load_checkpoint() if self.dist.is_main else None)
        self._load_trainable_state(like_parameters(self.model, weights))
        self.optimizer.load_state_dict(saved["optimizer"])
        shard_optimizer_state_like_parameters(self.optimizer)
        self.scheduler.load_state_dict(saved["scheduler"])
        streams = {"stateful": saved["stateful"], "rng": saved["rng"]}
        saved_world = int(saved.get("world_size", 1))
        if self.dist.rank > 0:
            ranks = saved.get("rank_streams") or []
            streams = ranks[self.dist.rank - 1] if self.dist.rank - 1 < len(ranks) else None
        if saved_world != self.dist.world_size and self.dist.is_main:
            print(f"[{self.name}] resuming a {saved_world}-process checkpoint on {self.dist.world_size} "
                  f"process(es): the global batch is the same, but ranks without a saved stream start "
                  "theirs from their seed, so the run is not bit-identical to an unbroken one.", flush=True)
        if streams is not None:
            for k, v in self.stateful.items():
                v.load_state_dict(streams["stateful"][k])
            set_rng_state(streams["rng"])
        state = TrainState(**json.loads(saved["train_state_json"]))
        self.step = state.step
        if not state.world_segments and state.step > 0:
            # A checkpoint from before segments were kept records only its writer's world size.
            state.world_segments = [{"from_step": 0, "to_step": state.step, "world_size": saved_world,
                                     "assumed": True}]
        return state

    def _default_trainable_state(self) -> dict:
        names = {n for n, p in self.model.named_parameters() if p.requires_grad}
        return {n: t for n, t in self.model.state_dict().items() if n in names}
