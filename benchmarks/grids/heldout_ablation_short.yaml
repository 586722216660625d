# The held-out action loss ablation of heldout_ablation.yaml, cut to what fits one session (issue 28,
# item 2): LaMo, LaMo w/o pre-training, LaMo with full fine-tuning and the paper's DT on Hopper and
# Walker2d at ratio 0.01, 3 seeds, 300 steps evaluated every 50 (6 held-out points per curve; the
# trainer does not evaluate at step 0). Reduced because the full grid (6 seeds x 2,000 steps) is ~6 h
# with two cells at once; this one asks only whether the early held-out curves already differ. The
# held-out loss is the signal here, so the environment evaluation is as cheap as the flags allow
# (--eval-episodes 1 on the one --targets paper-min return; episodes keep their full 1,000-step cap,
# so the logged returns are honest but one episode each: not a score). Same data and held-out set as
# the full grid: the canonical generated medium-v0 (1M transitions), 10 held-out trajectories, 256
# fixed segments. Generate the data once first:
#   python -m torchrl_lamo.datasets generate hopper-medium
#   python -m torchrl_lamo.datasets generate walker2d-medium
#   python -m torchrl_lamo.sweep benchmarks/grids/heldout_ablation_short.yaml --max-concurrent 2 --time-budget 3000
#   python benchmarks/heldout_curves.py   # benchmarks/results/heldout_short.{md,json,png}
# Cost (2-core AMD EPYC Zen 4, two cells at once, one thread each; measured 2026-12-20, the first half
# beside another session's tests at load 4-6): median script wall time per cell 184 s (lamo), 223 s
# (lamo-no-pretrain), 248 s (lamo-full), 48 s (dt-paper); 24 cells, 4,422 s summed, 42 min of sweep wall
# time (Hopper 25 min under load, Walker2d 17 min). Each cell's wall time is in its record.
name: heldout_ablation_short
out: runs/sweeps/heldout_ablation_short
records: benchmarks/results/cells/heldout_ablation_short   # finished cells, committed (docs/sweeps.md)
method_table: methods.yaml   # names -> scripts, relative to this folder
preset: cpu
tasks: [hopper, walker2d]
ratios: [0.01]
seeds: [0, 1, 2]
args: [--generate-transitions, "1000000", --steps, "300", --eval-every, "50", --heldout-episodes, "10",
       --heldout-segments, "256", --eval-episodes, "1", --targets, paper-min]
methods:
  lamo: {}
  lamo-no-pretrain: {}
  lamo-full: {script: ../../examples/offline_lamo.py, args: [--ablation, full]}
  dt-paper: {}
session_args: [--no-progress]
retries: 1
