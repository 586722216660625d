#!/bin/bash
# Smoke-scale check of the three online policies (docs/online.md, "Baselines"): one seed, Hopper medium as
# generated (20K transitions), 60 offline steps then 1,000 online env steps, and collection speed with one
# env against four batched. It shows that the three run under one protocol; it is too short to rank them.
#   bash benchmarks/online_policies_smoke.sh [OUT]     (about 15 min on a 2-core AMD EPYC)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/online_policies_smoke}
mkdir -p "$OUT"
COMMON="--preset cpu --env hopper --seed 0 --threads 1 --no-progress --generate-transitions 20000 --offline-steps 60
 --eval-every 60 --online-env-steps 1000 --num-envs 2 --frames-per-rollout 500 --updates-per-rollout 10
 --online-eval-every 500 --eval-episodes 2"
run() { name=$1; shift; /usr/bin/time -f "$name wall %e s" python examples/online_lamo.py $COMMON --out "$OUT/$name" "$@" \
          > "$OUT/$name.log" 2>&1; tail -1 "$OUT/$name.log"; }
run lamo
run lamo-no-pretrain --ablation no-pretrain
run torchrl-odt --policy torchrl-odt
SPEED="--preset cpu --env hopper --seed 0 --threads 1 --no-progress --generate-transitions 20000 --offline-steps 0
 --online-env-steps 800 --frames-per-rollout 400 --updates-per-rollout 1 --online-eval-every 800 --eval-episodes 1
 --targets 3600"
for n in 1 4; do
  /usr/bin/time -f "envs$n wall %e s" python examples/online_lamo.py $SPEED --num-envs $n --out "$OUT/speed-envs$n" \
    > "$OUT/speed-envs$n.log" 2>&1; tail -1 "$OUT/speed-envs$n.log"
done
