"""Two "nodes" without a shared file system, simulated under one ``torchrun --nproc_per_node 3``:
rank 0 is node a, ranks 1 and 2 are node b (local ranks 0 and 1), each node with its own folder.

Phase 1 makes a missing "dataset" the way Minari does (exclusive create: a second writer at the
same time fails) through ``DistInfo.<ORDER>`` (``node_first`` or the old ``main_first``).
Phase 2 fails on node b's first rank: every rank must stop with the failing rank's message.

    torchrun --standalone --nproc_per_node 3 tests/_node_worker.py ROOT ORDER
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

NODE = {0: ("a", 0), 1: ("b", 0), 2: ("b", 1)}  # rank -> (node, local rank)


def main(root: str, order: str) -> None:
    import torch.distributed as dist

    from torchrl_lamo._utils.distributed import DistInfo

    dist.init_process_group("gloo")
    rank = dist.get_rank()
    node, local = NODE[rank]
    info = DistInfo(rank=rank, world_size=dist.get_world_size(), local_rank=local, backend="gloo")
    folder = Path(root) / f"node-{node}"
    folder.mkdir(parents=True, exist_ok=True)
    report: dict = {"rank": rank}

    def ensure():
        data = folder / "data"
        if not data.exists():
            (folder / f"generated-by-{rank}").touch()
            time.sleep(1.0)  # generation takes a while: a second writer of the node gets here too
            fd = os.open(data, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # FileExistsError for the second
            os.write(fd, b"hopper")
            os.close(fd)
        return data.read_text()

    def fail_on_node_b_first():
        if rank == 1:
            raise RuntimeError("no dataset here\nsecond line")
        return "ok"

    run = getattr(info, order)
    for name, fn in (("phase1", ensure), ("phase2", fail_on_node_b_first)):
        try:
            report[name] = run(fn)
        except Exception as err:  # noqa: BLE001 - recorded for the test
            report[name] = f"{type(err).__name__}: {err}"
    (Path(root) / f"rank{rank}.json").write_text(json.dumps(report))
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:])
