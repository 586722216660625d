# Does pre-training lower the held-out action error where the score does not separate? (issue 28, item 2)
# LaMo, LaMo w/o pre-training, LaMo with full fine-tuning and the paper's DT on Hopper and Walker2d at
# ratio 0.01, 6 seeds: every evaluation row's heldout_action_loss (MSE of the predicted action on 10
# trajectories never trained on, 256 fixed segments; docs/training.md) gives one loss curve per cell.
# Same budget and data as cpu_comparison.yaml (its lamo / lamo-no-pretrain / dt-paper cells predate the
# held-out loss, so they are run again here, under this grid's own out and records): 2,000 steps
# evaluated every 250, the canonical generated medium-v0 (1M transitions; ratio 0.01 keeps ~20 Hopper /
# ~11 Walker2d trajectories and leaves ~2,000 / ~1,100 to hold out from). Generate it once first:
#   python -m torchrl_lamo.datasets generate hopper-medium
#   python -m torchrl_lamo.datasets generate walker2d-medium
#
# Cost (2-core AMD EPYC Zen 4, two cells at once, one thread each; seed 0, 2026-12-24): the sweep's
# attempt time per cell 740 / 727 s (Hopper / Walker2d) for lamo, 715 / 800 s for lamo-no-pretrain, 850 /
# 915 s for lamo-full, 107 / 97 s for dt-paper: ~4,950 s a seed summed, ~41 min a seed with two at once,
# ~4 h for the 48 cells. (cpu_comparison's records, on a machine that was busier, gave ~1,180 / ~890 s
# for lamo; seeds 3-5, on a noisier host, took up to 1,150 s a cell.) All 48 cells are recorded (2026-12-24;
# result in docs/results.md). Run it in pieces; each run resumes the checkpointed cells:
#   python -m torchrl_lamo.sweep benchmarks/grids/heldout_ablation.yaml --max-concurrent 2 --time-budget 3000
name: heldout_ablation
out: runs/sweeps/heldout_ablation
records: benchmarks/results/cells/heldout_ablation   # finished cells, committed (docs/sweeps.md)
method_table: methods.yaml   # names -> scripts, relative to this folder
preset: cpu
tasks: [hopper, walker2d]
ratios: [0.01]
seeds: [0, 1, 2, 3, 4, 5]
args: [--generate-transitions, "1000000", --steps, "2000", --eval-every, "250", --heldout-episodes, "10",
       --heldout-segments, "256"]
methods:
  lamo: {}
  lamo-no-pretrain: {}
  lamo-full: {script: ../../examples/offline_lamo.py, args: [--ablation, full]}
  dt-paper: {}
session_args: [--no-progress]
retries: 1
