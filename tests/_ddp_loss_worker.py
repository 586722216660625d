"""The gradient of LaMoLoss on a padded batch, on one process (the whole batch) and under
``torchrun --nproc_per_node 2`` (each rank its half, DDP averaging the gradients).

The two halves hold different numbers of valid (unpadded) steps, so a per-rank masked mean
averaged over the ranks would weight rank 0's few steps more than one process does.
tests/test_distributed_loss.py compares the saved gradients and logged losses.

    python tests/_ddp_loss_worker.py OUT [sync]      # sync: auto (default) | off
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

B, K, OBS, ACT = 4, 6, 5, 3
# Valid (unpadded, right-aligned like the sampler's left padding) steps per segment: rank 0
# holds rows 0-1 (2 + 3 = 5 valid steps), rank 1 rows 2-3 (6 + 6 = 12).
VALID = (2, 3, 6, 6)
CASES = ("continuous", "discrete")


def batch(case: str):
    import torch
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(7)
    mask = torch.zeros(B, K, dtype=torch.bool)
    for i, n in enumerate(VALID):
        mask[i, K - n:] = True
    if case == "discrete":
        action = torch.randint(0, ACT, (B, K, 1), generator=g)
    else:
        action = torch.rand(B, K, ACT, generator=g) * 2 - 1
    td = TensorDict({
        "observation": torch.randn(B, K, OBS, generator=g),
        "action": action,
        "return_to_go": torch.rand(B, K, 1, generator=g),
        "timestep": torch.arange(K).expand(B, K).clone(),
        "mask": mask,
    }, batch_size=[B, K])
    pad = ~mask
    for key in ("observation", "action", "return_to_go", "timestep"):
        v = td[key]
        td[key] = v.masked_fill(pad.view(pad.shape + (1,) * (v.ndim - 2)), 0)
    return td


def build(case: str):
    import torch

    from torchrl_lamo import LaMoActor, LaMoConfig, LaMoLoss

    actor = LaMoActor(LaMoConfig(obs_dim=OBS, act_dim=ACT, backbone="gpt2-tiny", pretrained=False, lora_dropout=0.0,
                                 max_ep_len=1000, seed=0, action_space=case))
    for m in actor.modules():  # no dropout noise (it differs per rank)
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
    kw = {}
    if case == "continuous":  # the alignment term is a masked mean over the valid tokens too
        g = torch.Generator().manual_seed(3)
        kw = dict(alignment_weight=0.5, alignment_centers=torch.randn(4, actor.backbone.hidden_size, generator=g))
    return actor, LaMoLoss(actor, **kw)


def step(loss, td) -> dict:
    """One forward and backward; the gradients (by parameter name) and the loss values."""
    out = loss(td)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    module = getattr(loss, "module", loss)
    grads = {n: p.grad.detach().clone() for n, p in module.named_parameters() if p.grad is not None}
    return grads, {k: float(v) for k, v in out.items()}


def main(out: str, sync: str = "auto") -> None:
    import torch
    from safetensors.torch import save_file
    from torch.nn.parallel import DistributedDataParallel

    from torchrl_lamo._utils.distributed import init_distributed

    dist = init_distributed("cpu")
    torch.set_num_threads(1)
    record = {}
    for case in CASES:
        actor, loss = build(case)
        if sync == "off":  # the per-rank masked mean (what the loss did before it counted globally)
            loss.sync_valid_count = False
        td = batch(case)
        if dist.enabled:
            td = td[dist.rank * B // dist.world_size:(dist.rank + 1) * B // dist.world_size]
            loss = DistributedDataParallel(loss)
        grads, values = step(loss, td)
        # What the trainer logs: the mean over the ranks of each rank's value.
        record[case] = dist.mean_floats(values)
        if dist.is_main:
            save_file({k: v.contiguous() for k, v in grads.items()}, str(Path(out) / f"grads-{case}.safetensors"))
    if dist.is_main:
        (Path(out) / "losses.json").write_text(json.dumps(record))
    dist.destroy()


if __name__ == "__main__":
    main(*sys.argv[1:])
