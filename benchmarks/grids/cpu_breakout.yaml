# Breakout at the cpu preset (issue 13, docs/atari.md): ratio 1 of a 50K-transition breakout-medium
# generated from the RAM controller (its card: torchrl_lamo/datasets/policies/breakout-medium.json),
# 3 seeds, LaMo against the paper's DT (discrete head, random small GPT-2) and BC on the same frames
# and evaluator. TorchRL's DT is not a row: its DecisionTransformer takes vector observations and its
# DTLoss/OnlineDTLoss regress continuous actions (no discrete head), so it cannot run Atari as is.
#
# Budget: the Atari cpu preset (1,500 steps, K=8, batch 16, one evaluation of 3 episodes per target at
# the end, capped at 2,500 agent steps); LaMo ~11.5 min a run on a 2-core Xeon (load 4-6), ~16 min on a
# loaded AMD EPYC. BC takes the same step and evaluation budget (offline_bc.py's Atari presets).
#
#   python -m torchrl_lamo.sweep benchmarks/grids/cpu_breakout.yaml
#   python benchmarks/scores.py --grid benchmarks/grids/cpu_breakout.yaml --collect \
#       --out-prefix benchmarks/results/scores_cpu_breakout
name: cpu_breakout
out: runs/sweeps/cpu_breakout
records: benchmarks/results/cells/cpu_breakout
preset: cpu
tasks: [breakout]
ratios: [1]
seeds: [0, 1, 2]
method_table: methods.yaml   # names -> scripts, relative to this folder
methods: [lamo, dt-paper, bc]
session_args: [--no-progress]
retries: 1
