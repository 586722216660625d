"""One training run of a tiny LaMo actor on a fixed global batch, the same script on one process
(``python tests/_ddp_worker.py OUT``) and under ``torchrun --nproc_per_node N`` (each rank
trains on its share of the global batch, DDP averages the gradients). tests/test_distributed.py
compares the two: the parameters, the evaluation rows, and which process wrote files.

Dropout is off and every segment is fully valid, so the mean of the ranks' mean losses is the
global batch's mean loss: the two runs agree to float tolerance.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def main(out: str, strategy: str = "ddp") -> None:
    import torch
    from safetensors.torch import save_file
    from tensordict import TensorDict

    from torchrl_lamo import LaMoActor, LaMoConfig, LaMoLoss
    from torchrl_lamo._utils.distributed import init_distributed
    from torchrl_lamo.evaluation import Evaluator
    from torchrl_lamo.trainer.loop import CheckpointContents, OfflineTrainer, StepOptions, TrainSchedule
    from torchrl_lamo.trainer.optim import make_optimizer, warmup_constant
    from torchrl_lamo.trainer.run_dir import RunDir

    written: list[str] = []
    real_replace = os.replace

    def recording_replace(src, dst, *a, **k):  # every atomic write of the package ends here
        written.append(str(dst))
        return real_replace(src, dst, *a, **k)

    os.replace = recording_replace
    dist = init_distributed("cpu")
    torch.set_num_threads(1)
    B, K, obs_dim, act_dim = 8, 4, 11, 3
    g = torch.Generator().manual_seed(1)
    batch = TensorDict({
        "observation": torch.randn(B, K, obs_dim, generator=g),
        "action": torch.rand(B, K, act_dim, generator=g) * 2 - 1,
        "return_to_go": torch.rand(B, K, 1, generator=g),
        "timestep": torch.arange(K).expand(B, K).clone(),
        "mask": torch.ones(B, K, dtype=torch.bool),
    }, batch_size=[B, K])
    shard = batch[dist.rank * B // dist.world_size:(dist.rank + 1) * B // dist.world_size]

    actor = LaMoActor(LaMoConfig(obs_dim=obs_dim, act_dim=act_dim, backbone="gpt2-tiny", pretrained=False,
                                 lora_dropout=0.0, max_ep_len=1000, seed=0))
    for m in actor.modules():  # exact comparison: no dropout noise, which differs per rank
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
    loss = LaMoLoss(actor)
    if dist.enabled and strategy == "ddp":
        from torch.nn.parallel import DistributedDataParallel

        loss = DistributedDataParallel(loss)
    elif dist.enabled:  # FSDP2: the actor sharded in place, gradients reduce-scattered by FSDP
        from torch.distributed.device_mesh import init_device_mesh

        from torchrl_lamo.modules.sharding import fully_shard_actor

        fully_shard_actor(actor, mesh=init_device_mesh("cpu", (dist.world_size,)))
    split = strategy == "ddp"  # a sharded actor's every forward is a collective: all ranks run all
    optimizer = make_optimizer(actor.parameters(), 1e-2, 1e-4, 1e-6)
    scheduler = warmup_constant(optimizer, 1)
    evaluator = Evaluator("hopper", targets=[3600.0, 1800.0], episodes=3, context_len=K, max_episode_steps=15,
                          seed=0, rank=dist.rank if split else 0, world_size=dist.world_size if split else 1)
    run = RunDir(out) if dist.is_main else None
    trainer = OfflineTrainer(run=run, run_path=Path(out), model=actor, optimizer=optimizer, scheduler=scheduler,
                             evaluate=lambda r: evaluator.evaluate(actor, round_index=r), header=lambda: {},
                             schedule=TrainSchedule(steps=3, eval_every=3, log_every=1),
                             options=StepOptions(batch_size=B), progress=False, dist=dist,
                             checkpoint=CheckpointContents(trainable_state=actor.trainable_state_dict,
                                                           load_trainable_state=actor.load_trainable_state_dict))
    for _ in trainer.steps():
        trainer.update(loss(shard))
    results = trainer.finish()
    evaluator.close()
    os.replace = real_replace
    record = {"rank": dist.rank, "world_size": dist.world_size, "written": written,
              "run_is_none": trainer.run is None, "logger_is_none": trainer.logger is None}
    # Reports outside the run folder (test bookkeeping), one per rank, written by plain means.
    report_dir = Path(out).parent / f"{Path(out).name}-reports"
    report_dir.mkdir(exist_ok=True)
    from torchrl_lamo.modules.sharding import full_tensors

    params = full_tensors(actor.trainable_state_dict())  # a collective under FSDP
    if dist.is_main:
        save_file({k: v.contiguous() for k, v in params.items()}, str(report_dir / "params.safetensors"))
        record["evals"] = results["evals"]
        record["train_log"] = results["train_log"]
    (report_dir / f"rank{dist.rank}.json").write_text(json.dumps(record))
    if run is not None:
        run.close()
    del loss, trainer  # the DDP reducer holds the process group: release it before leaving the group
    dist.destroy()


if __name__ == "__main__":
    main(*sys.argv[1:])
