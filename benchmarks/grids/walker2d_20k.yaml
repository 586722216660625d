# The Walker2d question (issue 28, item 4): at 2,000 steps LaMo is below LaMo w/o pre-training on
# Walker2d at ratio 0.01 (cpu_comparison.yaml: 32.3 +/- 6.6 vs 44.2 +/- 13.5; the paper: 74.5 for LaMo
# at 100K steps). Is that a budget effect? The same two methods, data and preset, 10x the steps:
# 20,000, evaluated every 2,000 (5 episodes per target, both paper extreme targets; score = the mean
# over the evaluations in the last 20%,
# step > 16K: those at 18K and 20K), with the held-out action loss (10 trajectories
# never trained on, 256 fixed segments) at every evaluation.
#
# Cost: ~2.1-2.4 h of script wall per cell on the 2-core AMD EPYC Zen 4 with two cells at once (measured:
# 7,435-8,605 s summed over a cell's attempts, in DIR.attempts.jsonl), ~7 h for the 6 cells. It runs
# in pieces: a sweep that is stopped (Ctrl-C, SIGTERM, --time-budget) checkpoints its cells, the next
# run of the same command resumes them, finished cells are committed as records.
#   python -m torchrl_lamo.datasets generate walker2d-medium
#   python -m torchrl_lamo.sweep benchmarks/grids/walker2d_20k.yaml --max-concurrent 2
#   python benchmarks/scores.py --grid benchmarks/grids/walker2d_20k.yaml --collect \
#       --out-prefix benchmarks/results/scores_walker2d_20k
#   python benchmarks/heldout_curves.py --grid benchmarks/grids/walker2d_20k.yaml \
#       --out-prefix benchmarks/results/heldout_walker2d_20k
name: walker2d_20k
out: runs/sweeps/walker2d_20k
records: benchmarks/results/cells/walker2d_20k   # finished cells, committed (docs/sweeps.md)
method_table: methods.yaml   # names -> scripts, relative to this folder
preset: cpu
tasks: [walker2d]
ratios: [0.01]
seeds: [0, 1, 2]
args: [--generate-transitions, "1000000", --steps, "20000", --eval-every, "2000", --heldout-episodes, "10",
       --heldout-segments, "256"]
methods:
  lamo: {}
  lamo-no-pretrain: {}
session_args: [--no-progress]
retries: 1
