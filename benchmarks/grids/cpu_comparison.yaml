# The paper's comparison at a longer CPU budget (issue 12): Hopper and Walker2d at ratio 0.01,
# 6 seeds (a 6th after the first 5: an exact paired permutation test on 5 seeds cannot go below
# p = 0.0625, on 6 it can reach 0.031), LaMo against its ablation without pre-training, both DTs, the value-based baselines and BC,
# on the same ratio-subsampled hopper/walker2d-medium data and the same evaluator. The data is the
# canonical generated medium-v0 (1M transitions, ~2,000 Hopper / ~1,100 Walker2d episodes), so ratio
# 0.01 keeps ~20 / ~11 trajectories as in the paper (a 50K dataset kept one, and the grid then
# measured which trajectory a seed drew). Generate it once first (about 4 minutes each):
#   python -m torchrl_lamo.datasets generate hopper-medium
#   python -m torchrl_lamo.datasets generate walker2d-medium
#
# Budget per run (2-core Xeon, measured on the 400-step cpu preset: LaMo trains at 0.2-0.4 s/step):
#   LaMo-family and both DTs, BC: 2,000 steps, evaluated every 250 (5 episodes per target, both paper
#   extreme targets), score = mean over the evaluations in the last 20% (steps 1,750 and 2,000);
#   LaMo ~10 minutes a run including its evaluations (Xeon; 19-23 min on the 2-core AMD EPYC with two
#   cells at once);
#   IQL and TD3+BC: their cpu preset's 5,000 steps; CQL: its cpu preset's 1,000 (cheap networks,
#   their usual larger step counts would still be cheap; CQL's sampled actions cost ~10x IQL's).
#
# Resumable in chunks over several sessions and machines: every finished cell is skipped on a re-run,
# a cut one resumes from its checkpoint, and each finished cell's results are copied to `records`
# (tracked in git), so a fresh checkout skips them too. Each run takes one thread; two at once on
# 2 cores (~5 h in all for the 96 cells on the 2-core AMD EPYC: 9.8 h of summed script wall time):
#   python -m torchrl_lamo.sweep benchmarks/grids/cpu_comparison.yaml --max-concurrent 2 --time-budget 3000
#   python benchmarks/scores.py --grid benchmarks/grids/cpu_comparison.yaml --collect \
#       --out-prefix benchmarks/results/scores   # the table, 95% bootstrap intervals of LaMo minus each
name: cpu_comparison
out: runs/sweeps/cpu_comparison
records: benchmarks/results/cells/cpu_comparison   # finished cells, committed (docs/sweeps.md)
preset: cpu
tasks: [hopper, walker2d]
ratios: [0.01]
seeds: [0, 1, 2, 3, 4, 5]
args: [--generate-transitions, "1000000"]   # the canonical medium-v0 (the cpu preset's default is a 50K one)
method_table: methods.yaml   # names -> scripts, relative to this folder
methods:
  lamo: {args: [--steps, "2000", --eval-every, "250"]}
  lamo-no-pretrain: {args: [--steps, "2000", --eval-every, "250"]}
  dt-paper: {args: [--steps, "2000", --eval-every, "250"]}
  torchrl-dt: {args: [--steps, "2000", --eval-every, "250"]}
  bc: {args: [--steps, "2000", --eval-every, "250"]}
  iql: {}
  cql: {}
  td3bc: {}
session_args: [--no-progress]
retries: 1
