# The method table of the grids in this folder (their `method_table: methods.yaml`): each name a
# grid may list without a spec, the script it runs (a path relative to this file, or `module:` for
# an installed one run as `python -m`) and that method's own flags. A grid's spec for a name here
# keeps these flags and appends its own (`dt-paper: {args: [--steps, "2000"]}` is still the paper's
# DT). A grid elsewhere reads this table by its path, or brings its own (docs/sweeps.md).
lamo: {script: ../../examples/offline_lamo.py}
dt-paper: {script: ../../examples/offline_lamo.py, args: [--ablation, dt-paper]}
lamo-no-pretrain: {script: ../../examples/offline_lamo.py, args: [--ablation, no-pretrain]}
wiki-rl: {script: ../../examples/offline_lamo.py, args: [--ablation, wiki-rl]}
lamo-lm0.1: {script: ../../examples/offline_lamo.py, args: [--lm-weight, "0.1"]}
lamo-lm0: {script: ../../examples/offline_lamo.py, args: [--lm-weight, "0"]}
torchrl-dt: {script: ../../examples/offline_dt.py}
bc: {script: ../../examples/offline_bc.py}
iql: {script: ../../examples/offline_iql.py}
cql: {script: ../../examples/offline_cql.py}
td3bc: {script: ../../examples/offline_td3bc.py}
# Online fine-tuning (examples/online_lamo.py, docs/online.md): offline pre-training, then ODT's online phase.
online-lamo: {script: ../../examples/online_lamo.py}
online-lamo-no-pretrain: {script: ../../examples/online_lamo.py, args: [--ablation, no-pretrain]}
online-torchrl-odt: {script: ../../examples/online_lamo.py, args: [--policy, torchrl-odt]}
