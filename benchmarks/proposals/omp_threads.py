"""The cpu preset's LaMo training step (SmolLM2-135M first 2 blocks, LoRA, B 16, K 10, lambda 0)
timed with different torch thread counts, to show the cost of spinning OpenMP threads on a
shared CPU. Run it twice to compare the wait policy:

    python benchmarks/proposals/omp_threads.py 2,1,2,1
    OMP_WAIT_POLICY=PASSIVE python benchmarks/proposals/omp_threads.py 2,2
"""
import time, torch, sys, json
from tensordict import TensorDict
from torchrl_lamo import LaMoActor, LaMoLoss
a = LaMoActor.from_pretrained("smollm2-135m", obs_dim=11, act_dim=3, n_layers=2, seed=0)
loss = LaMoLoss(a, lm_weight=0.0)
opt = torch.optim.AdamW([p for p in a.parameters() if p.requires_grad], lr=3e-4)
B, K = 16, 10
td = TensorDict(observation=torch.randn(B,K,11), action=torch.rand(B,K,3), return_to_go=torch.rand(B,K,1),
                timestep=torch.arange(K).expand(B,K), mask=torch.ones(B,K,dtype=torch.bool), batch_size=[B,K])
out = {}
for th in [int(x) for x in (sys.argv[1] if len(sys.argv) > 1 else "2,1,2,1").split(",")]:
    torch.set_num_threads(th)
    loss(td)["loss_action"].backward(); opt.step(); opt.zero_grad()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(5):
        loss(td)["loss_action"].backward(); torch.nn.utils.clip_grad_norm_(a.parameters(), 0.25); opt.step(); opt.zero_grad()
    out.setdefault(th, []).append(((time.perf_counter()-t0)/5, (time.process_time()-c0)/5))
    print(th, out[th][-1], flush=True)
print(json.dumps(out))
