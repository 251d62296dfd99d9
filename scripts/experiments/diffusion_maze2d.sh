#!/usr/bin/env bash
# Skill-BC, LDCP, LDGC and OPOSM on maze2d with the quick CPU budget (configs/cpu-maze2d.toml):
# VAE, state-conditioned prior, goal-conditioned prior (hindsight goals), then 100-episode
# evaluations, appending JSON lines to results/diffusion.jsonl.
# Usage: scripts/experiments/diffusion_maze2d.sh TASK SEED [EPISODES]
set -euo pipefail
task=$1; seed=$2; episodes=${3:-100}
bin=target/release/skillrl
run=runs/cpu-$task-s$seed
mkdir -p results data
[ -f data/$task.hdf5 ] || $bin data gen $task
$bin train ldcp --dataset data/$task.hdf5 --config configs/cpu-maze2d.toml --seed $seed --out $run
$bin train prior --vae $run --goal hindsight
for policy in skill-bc ldcp ldgc; do
  $bin eval --policy $policy:$run --episodes $episodes --seed 100 --json >> results/diffusion.jsonl
done
