# The comparison grid of cpu_comparison.yaml on one GPU (issue 12): the same cells plus ratio 0.005,
# the paper preset (GPT-2 small with LoRA and the language term for LaMo; CORL's settings for the
# value-based baselines), four runs at once on the GPU (Ray shares it: gpus 0.25 each), each run
# cut to a budget that fits a short accelerator slot. Records are committed, so the grid can run
# in pieces over several slots or machines (docs/sweeps.md).
#
# Budget per run: LaMo-family, both DTs and BC 20,000 steps (the paper: 100,000), evaluated every
# 2,500 (20 episodes per target, the paper's four targets), score = the mean over the evaluations
# in the last 20%; IQL, CQL, TD3+BC 100,000 steps (CORL: 1,000,000), evaluated every 10,000. Not
# measured here (no GPU was lent): benchmarks/gpu_check.sh times a step and 4 concurrent smoke runs;
# lower --steps below if a run does not fit the slot.
#
# GPT-2 comes from the Hugging Face hub (or HF_HOME holding a copy): set env: below on a machine
# without the hub. Generate the canonical datasets first (python -m torchrl_lamo.datasets generate
# hopper-medium; ... walker2d-medium), then:
#   python -m torchrl_lamo.sweep benchmarks/grids/gpu_comparison.yaml --engine ray --num-gpus 1 --num-cpus 16
#   python benchmarks/scores.py --grid benchmarks/grids/gpu_comparison.yaml --collect \
#       --out-prefix benchmarks/results/scores_gpu_comparison
name: gpu_comparison
out: runs/sweeps/gpu_comparison
records: benchmarks/results/cells/gpu_comparison
preset: paper
tasks: [hopper, walker2d]
ratios: [0.005, 0.01]
seeds: [0, 1, 2, 3, 4]
args: [--generate-transitions, "1000000"]
method_table: methods.yaml   # names -> scripts, relative to this folder
methods:
  lamo: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  lamo-no-pretrain: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  dt-paper: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  torchrl-dt: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  bc: {args: [--steps, "20000", --eval-every, "2500"], resources: {cpus: 4, gpus: 0.25}}
  iql: {args: [--steps, "100000", --eval-every, "10000"], resources: {cpus: 4, gpus: 0.25}}
  cql: {args: [--steps, "100000", --eval-every, "10000"], resources: {cpus: 4, gpus: 0.25}}
  td3bc: {args: [--steps, "100000", --eval-every, "10000"], resources: {cpus: 4, gpus: 0.25}}
session_args: [--device, cuda, --no-progress]
retries: 1
