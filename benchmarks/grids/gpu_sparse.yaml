# The paper's claim for the language term on its sparse-reward tasks, on one GPU: LaMo with the
# term (lambda 0.1, two 1,024-token blocks a step, the paper preset) against LaMo without it
# (lambda 0), the paper's DT and BC, on Reacher2d and Kitchen-partial at ratio 1, 3 seeds.
#
# Why a GPU: at the cpu preset the term cost score on both tasks (Reacher2d -11.8, Kitchen -12.5,
# benchmarks/results/scores_cpu_{reacher2d,kitchen}.md) on one 256-token block a step and a tenth
# of the steps; the paper's gain is at its budget, whose LM head over the vocabulary does not fit
# this project's 2-core CPUs (~10 s a step). This grid runs the paper preset (GPT-2 small with
# LoRA; GPT-2 medium where the paper used it) cut to 20,000 steps (the paper: 37,500 Reacher2d,
# 100,000 Kitchen), evaluated every 2,500 (20 episodes per target, the paper's targets), four runs
# sharing the GPU. Not run yet (no GPU lent): benchmarks/gpu_check.sh times the paper-preset step
# first; lower --steps if a run does not fit the slot.
#
# Data: Reacher2d is generated from the committed behaviour policy by its first cell (1M
# transitions, ~2.5 min); Kitchen-partial reads the D4RL port from Minari or, offline, the
# scripted data (python -m torchrl_lamo.datasets generate kitchen-partial, docs/kitchen.md).
# GPT-2 comes from the hub or an HF_HOME holding a copy.
#   python -m torchrl_lamo.sweep benchmarks/grids/gpu_sparse.yaml --engine ray --num-gpus 1 --num-cpus 16
#   python benchmarks/scores.py --grid benchmarks/grids/gpu_sparse.yaml --collect \
#       --out-prefix benchmarks/results/scores_gpu_sparse
name: gpu_sparse
out: runs/sweeps/gpu_sparse
records: benchmarks/results/cells/gpu_sparse
preset: paper
tasks: [reacher2d, kitchen-partial]
ratios: [1]
seeds: [0, 1, 2]
method_table: methods.yaml   # names -> scripts, relative to this folder
methods:
  lamo: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  lamo-lm0: {args: [--steps, "20000", --eval-every, "2500"],
             resources: {cpus: 4, gpus: 0.25}}
  dt-paper: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  bc: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
session_args: [--device, cuda, --no-progress]
retries: 1
