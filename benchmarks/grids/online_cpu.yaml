# Online fine-tuning on this CPU (issue 27, item 4): LaMo, LaMo w/o pre-training and TorchRL's own
# online DT (OnlineDTActor + OnlineDTLoss), each pre-trained offline for the cpu preset's 200 steps on
# Hopper (and Walker2d) medium at ratio 0.01 of the canonical generated 1M-transition dataset (~10K transitions kept:
# the paper's low-data regime) and at ratio 1 (all of it), then fine-tuned online for 5,000 env steps (2 batched envs, 500 frames
# per rollout, 20 updates each), scored every 1,000 online env steps on one return target (3 episodes).
# The issue asks for 20-50K online steps; one cell at that length is ~1 h here, so this grid is what fits
# one session, and it says how the first 5K steps go, not where fine-tuning ends. Ratio-1 cells
# (2-core AMD EPYC Zen 4, two at once, 2026-12-21): median script wall 340 s (LaMo), 410 s (w/o
# pre-training), 455 s (TorchRL's ODT); each cell's time is in its record. Generate the data once:
#   python -m torchrl_lamo.datasets generate hopper-medium
#   python -m torchrl_lamo.datasets generate walker2d-medium
#   python -m torchrl_lamo.sweep benchmarks/grids/online_cpu.yaml --max-concurrent 2
#   python benchmarks/online_curves.py   # benchmarks/results/online_cpu.{md,json,png}
name: online_cpu
out: runs/sweeps/online_cpu
records: benchmarks/results/cells/online_cpu   # finished cells, committed (docs/sweeps.md)
method_table: methods.yaml   # names -> scripts, relative to this folder
preset: cpu
tasks: [hopper, walker2d]
ratios: [0.01, 1]   # 1: the whole 1M-transition dataset (the issue's second regime)
seeds: [0, 1, 2]
args: [--generate-transitions, "1000000", --online-env-steps, "5000", --online-eval-every, "1000",
       --targets, paper-min, --eval-episodes, "3"]
methods:
  online-lamo: {}
  online-lamo-no-pretrain: {}
  online-torchrl-odt: {}
session_args: [--no-progress]
retries: 1
