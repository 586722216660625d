# Longer online fine-tuning on this CPU (issue 27, item 4: "the score after N online env steps for an N
# that fits this CPU, say 20K-50K"): the three methods of online_cpu.yaml on Walker2d medium at ratio 1
# (the whole generated 1M-transition dataset: where the 5K-step grid showed both LaMo models improving
# online), 200 offline steps (the cpu preset), then 20,000 online env steps (2 batched envs, 500 frames
# per rollout, 20 updates each), scored every 2,500 online env steps on one return target with 5
# episodes (3 swung by 20-40 points between neighbouring evaluations on the 5K grid).
# One task and ratio only: the 36 cells of both tasks and ratios at this length are ~10 h here.
#   python -m torchrl_lamo.datasets generate walker2d-medium
#   python -m torchrl_lamo.sweep benchmarks/grids/online_cpu_20k.yaml --max-concurrent 2
#   python benchmarks/online_curves.py --grid benchmarks/grids/online_cpu_20k.yaml \
#       --out-prefix benchmarks/results/online_cpu_20k
name: online_cpu_20k
out: runs/sweeps/online_cpu_20k
records: benchmarks/results/cells/online_cpu_20k   # finished cells, committed (docs/sweeps.md)
method_table: methods.yaml   # names -> scripts, relative to this folder
preset: cpu
tasks: [walker2d]
ratios: [1]
seeds: [0, 1, 2]
args: [--generate-transitions, "1000000", --online-env-steps, "20000", --online-eval-every, "2500",
       --targets, paper-min, --eval-episodes, "5"]
methods:
  online-lamo: {}
  online-lamo-no-pretrain: {}
  online-torchrl-odt: {}
session_args: [--no-progress]
retries: 1
