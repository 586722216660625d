"""One run over several processes (``torchrun``): who this process is, and the few collectives
the trainer needs.

``torchrun --nproc_per_node N script.py ...`` starts N copies of a script with ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK`` and a rendezvous address in their environment;
:func:`init_distributed` reads them and joins the process group (NCCL on CUDA, gloo on CPU).
Without them (a plain ``python script.py``) it returns a one-process :class:`DistInfo` and
touches nothing, so every helper here is a no-op on one process.

The plan a distributed run follows (``OfflineSession`` / ``OfflineTrainer``):

* the data: rank 0 loads (or generates) the dataset first, then the first rank of each other
  node, then the rest (:meth:`DistInfo.node_first`: one writer per node, whether or not the
  nodes share a file system); before training every rank's data fingerprint is compared with
  rank 0's (:meth:`DistInfo.check_same_data`);
* the global batch is ``--batch-size``; each rank samples ``batch_size / N`` segments from the
  same kept trajectories with its own stream (:func:`rank_seed`), and
  ``DistributedDataParallel`` averages the gradients, so N ranks train like one process with
  the global batch (up to the order of float sums). A masked loss divides each rank's sum by
  its share of all ranks' valid count (:func:`valid_share`), so padding does not up-weight the
  rank with fewer valid steps;
* evaluation episodes are split across ranks and gathered; the round's rows are the same on
  every rank;
* only rank 0 writes (run folder, results, logs, checkpoints); a checkpoint holds every rank's
  sampler and RNG state, so a distributed run resumes exactly on the same number of ranks, and
  on one process from rank 0's streams.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    import torch

__all__ = ["DistInfo", "init_distributed", "rank_seed", "per_rank", "RANK_SEED_BASE", "data_parallel_world",
           "valid_share", "kept_data_fingerprint"]

T = TypeVar("T")

# Seeds of ranks > 0 (rank 0 keeps the run's seed, so one process is unchanged): far above every
# other stream of the seed plan (torchrl_lamo/_utils/seeds.py; confirmation seeds start at 10^12).
RANK_SEED_BASE = 10**13


def rank_seed(seed: int, rank: int) -> int:
    """Training seed of ``rank`` in a distributed run: ``seed`` on rank 0, else
    ``10^13 + 10^7 * seed + rank`` (disjoint from all other streams for seed, rank < 10^6)."""
    return int(seed) if int(rank) == 0 else RANK_SEED_BASE + 10**7 * int(seed) + int(rank)


@dataclasses.dataclass(frozen=True)
class DistInfo:
    """This process's place in the run: ``rank`` of ``world_size`` (``local_rank`` on its node)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # ------------------------------------------------------------------ collectives (no-ops on one process)
    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            dist.barrier()

    def all_gather_object(self, obj: T) -> list[T]:
        """``obj`` of every rank, in rank order (``[obj]`` on one process)."""
        if not self.enabled:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def broadcast_object(self, obj: T) -> T:
        """Rank 0's ``obj`` on every rank."""
        if not self.enabled:
            return obj
        import torch.distributed as dist

        box = [obj if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def any(self, flag: bool) -> bool:
        """True on every rank if ``flag`` is true on any rank (an all-reduce of one number)."""
        if not self.enabled:
            return bool(flag)
        import torch
        import torch.distributed as dist

        t = torch.tensor([1.0 if flag else 0.0], device=self._device())
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def max_int(self, value: int) -> int:
        """The largest ``value`` over the ranks."""
        if not self.enabled:
            return int(value)
        import torch
        import torch.distributed as dist

        t = torch.tensor([float(value)], dtype=torch.float64, device=self._device())
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return int(t.item())

    def mean_floats(self, values: dict[str, float]) -> dict[str, float]:
        """Mean over the ranks of each entry (same keys on every rank)."""
        if not self.enabled or not values:
            return dict(values)
        import torch
        import torch.distributed as dist

        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self._device())
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return {k: float(v) / self.world_size for k, v in zip(keys, t.tolist())}

    def main_first(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on rank 0, then on the other ranks (e.g. a dataset rank 0 may have to
        generate). An exception on rank 0 is raised on every rank as a ``UsageError`` with its
        message, so no rank waits forever for a rank that failed."""
        if not self.enabled:
            return fn()
        from .errors import UsageError

        result, message, error = None, None, None
        if self.is_main:
            try:
                result = fn()
            except Exception as err:  # noqa: BLE001 - re-raised below, on every rank
                message = f"{err}"
                error = err
        message = self.broadcast_object(message)
        if message is not None:
            if self.is_main:
                raise error
            raise UsageError(f"rank {self.rank}: rank 0 failed: {message.splitlines()[0] if message else ''}")
        return result if self.is_main else fn()

    def node_first(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on rank 0, then on the first rank of each other node (``LOCAL_RANK`` 0),
        then on every other rank: one rank of a node at a time makes what the node's disk lacks
        (a dataset to generate, a cache to build) and the node's other ranks then read it.

        On a shared file system the first ranks of the other nodes find rank 0's copy; without
        one, each node generates its own (compare what they hold with :meth:`check_same_data`).
        An exception on any rank is raised on every rank, as a ``UsageError`` naming the rank
        and host that failed, so no rank waits forever for one that failed."""
        if not self.enabled:
            return fn()
        from .errors import UsageError

        stage = 0 if self.is_main else 1 if self.local_rank == 0 else 2
        result = None
        for turn in range(3):
            message, error = None, None
            if stage == turn:
                try:
                    result = fn()
                except Exception as err:  # noqa: BLE001 - re-raised below, on every rank
                    message, error = f"{err}" or type(err).__name__, err
            failed = [(r, host, m) for r, (host, m) in enumerate(self.all_gather_object((_host(), message)))
                      if m is not None]
            if error is not None:
                raise error
            if failed:
                r, host, m = failed[0]
                raise UsageError(f"rank {self.rank}: rank {r} ({host}) failed: {m.splitlines()[0]}")
        return result

    def check_same_data(self, fingerprint: str, what: str) -> None:
        """Every rank compares the fingerprint of the data it holds with rank 0's (an all-gather
        of one short string). A mismatch (nodes without a shared file system holding different
        copies of ``what``) is a ``UsageError`` on every rank naming the ranks, hosts and both
        fingerprints, before any training step."""
        if not self.enabled:
            return
        from .errors import UsageError

        held = self.all_gather_object((_host(), str(fingerprint)))
        host0, fp0 = held[0]
        groups: dict[str, list[str]] = {}
        for r, (h, f) in enumerate(held):
            if f != fp0:
                groups.setdefault(f, []).append(f"{r} ({h})")
        if groups:
            others = "; ".join(f"rank{'s' if len(rs) > 1 else ''} {', '.join(rs)}: {f[:16]}" for f, rs in groups.items())
            raise UsageError(
                f"the ranks do not hold the same data for {what}: rank 0 ({host0}): fingerprint {fp0[:16]}; "
                f"{others}. Give every node the same copy (generate or download it on one node and copy it to "
                "the others, or put MINARI_DATASETS_PATH on a shared file system).")

    def _device(self):
        import torch

        if self.backend == "nccl":
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")

    def destroy(self) -> None:
        """Leave the process group (end of run)."""
        if self.enabled:
            import torch.distributed as dist

            if dist.is_initialized():
                # Every rank leaves together: a rank that tears down its gloo group while a peer
                # is still inside a collective (or gone) blocks in the group's destructor.
                dist.barrier()
                dist.destroy_process_group()


def _host() -> str:
    import socket

    return socket.gethostname()


def kept_data_fingerprint(buffer) -> str:
    """A content hash of a replay buffer's kept, preprocessed data (its ``storage_data`` and
    normalisation statistics), for :meth:`DistInfo.check_same_data` when the loader recorded
    no fingerprint."""
    import hashlib

    import numpy as np
    import torch

    h = hashlib.sha256()
    td = buffer.storage_data
    parts = [(str(k), td.get(k)) for k in sorted(td.keys(include_nested=True, leaves_only=True), key=str)]
    parts += [("obs_loc", torch.as_tensor(buffer.obs_loc)), ("obs_scale", torch.as_tensor(buffer.obs_scale))]
    for name, value in parts:
        arr = np.ascontiguousarray(torch.as_tensor(value).detach().cpu().numpy())
        h.update(f"{name}:{arr.dtype.str}:{arr.shape};".encode())
        h.update(memoryview(arr).cast("B"))
    h.update(f"return_scale:{float(buffer.return_scale)!r}".encode())
    return h.hexdigest()[:32]


def per_rank(total: int, info: DistInfo, flag: str) -> int:
    """``total / world_size`` for a quantity split across ranks (a usage error if it does not split)."""
    from .errors import UsageError

    if total % info.world_size:
        raise UsageError(f"{flag} {total} does not split over {info.world_size} processes; "
                         f"use a multiple of {info.world_size}.")
    return total // info.world_size


def data_parallel_world() -> int:
    """World size of the default process group (1 when none is initialised)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return 1
    return int(dist.get_world_size())


def valid_share(count: torch.Tensor) -> torch.Tensor:
    """This rank's share of the global count of valid elements: ``max(sum over ranks of
    count, 1) / world_size`` (one all-reduce of one number).

    A masked loss ``sum over this rank's valid elements / valid_share(n_valid)`` on every rank,
    averaged by DDP (or FSDP) over the ranks, is the one-process masked mean of the global
    batch, and so is its gradient: each rank weighs in with its own number of valid elements
    instead of one equal vote per rank. Without a process group of several ranks it is
    ``max(count, 1)``."""
    import torch
    import torch.distributed as dist

    world = data_parallel_world()
    total = count.detach().to(torch.float64).reshape(1).clone()
    if world > 1:
        dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return (total.clamp_min(1) / world).reshape(())


def init_distributed(device_type: str, timeout_minutes: float | None = None) -> DistInfo:
    """Join the process group ``torchrun`` set up (``WORLD_SIZE > 1``), else a one-process run.

    ``device_type``: ``"cuda"`` picks NCCL and the GPU ``LOCAL_RANK``; anything else gloo.
    ``timeout_minutes`` (default ``$TORCHRL_LAMO_DIST_TIMEOUT_MIN`` or 60): how long a collective
    waits for a slow rank, e.g. rank 0 generating a missing dataset while the others wait."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch
    import torch.distributed as dist

    from .parent_watch import die_with_launcher

    die_with_launcher()  # torchrun starts workers in sessions of their own: a kill -9 of it reaches none
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        minutes = float(timeout_minutes or os.environ.get("TORCHRL_LAMO_DIST_TIMEOUT_MIN", 60))
        dist.init_process_group(backend, timeout=datetime.timedelta(minutes=minutes))
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local, backend=backend)
