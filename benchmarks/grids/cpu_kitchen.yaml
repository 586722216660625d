# Franka Kitchen partial at the cpu preset (issue 14, docs/kitchen.md): ratio 1 of a 50K-transition
# kitchen-partial generated here by the scripted controller (not D4RL's data: a score on it is not
# comparable with the paper's Kitchen table, only between the methods), 3 seeds, LaMo with and
# without the language term, the paper's DT and BC on the same data and evaluator.
#
# The language term runs on one 256-token block a step (the paper: two of 1,024): with the paper's
# batch a step took ~10 s here (400 steps ~65 min a run on one thread), with this one ~1-2 s.
#
# Budget: every method its cpu preset (K=10, 5 episodes per target, targets 5 and 4 raw subtasks,
# 280-step episodes) at 2,000 steps, evaluated every 250 (the score: the evaluations in the last 20%).
# At the preset's 400 steps no method completed a subtask at the last evaluation (LaMo, the DT and
# BC all scored 0.0 on seed 0; one episode in five completed one at step 200), so 400 steps cannot
# tell the methods apart here. Generate the data once first (~4 min):
#   python -m torchrl_lamo.datasets generate kitchen-partial --transitions 50000
#   python -m torchrl_lamo.sweep benchmarks/grids/cpu_kitchen.yaml --max-concurrent 2
#   python benchmarks/scores.py --grid benchmarks/grids/cpu_kitchen.yaml --collect \
#       --out-prefix benchmarks/results/scores_cpu_kitchen
name: cpu_kitchen
out: runs/sweeps/cpu_kitchen
records: benchmarks/results/cells/cpu_kitchen
preset: cpu
tasks: [kitchen-partial]
ratios: [1]
seeds: [0, 1, 2]
method_table: methods.yaml   # names -> scripts, relative to this folder
methods:
  lamo: {args: [--steps, "2000", --eval-every, "250"]}
  lamo-lm0.1: {args: [--lm-batch-size, "1", --lm-block-len, "256",
                                                       --steps, "2000", --eval-every, "250"]}
  dt-paper: {args: [--steps, "2000", --eval-every, "250"]}
  bc: {args: [--steps, "2000", --eval-every, "250"]}
session_args: [--no-progress]
retries: 1
