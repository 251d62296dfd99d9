#!/usr/bin/env bash
# BC and skill-BC on maze2d-{umaze,medium,large}-v1: datasets by D4RL's procedure, 3 seeds,
# 100 evaluation episodes each. Prints one JSON line per (algo, task, seed) to results/baselines.jsonl.
#   usage: scripts/experiments/baselines_maze2d.sh [bc|skill-bc ...]   (default: both)
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release -q -p skillrl-cli
bin=target/release/skillrl
algos=("${@:-bc skill-bc}")
mkdir -p data runs results
for task in maze2d-umaze-v1 maze2d-medium-v1 maze2d-large-v1; do
  [ -f "data/$task.hdf5" ] || "$bin" data gen "$task" --out "data/$task.hdf5"
  for algo in ${algos[@]}; do
    for seed in 0 1 2; do
      out="runs/$algo-$task-s$seed"
      case "$algo" in
        bc) "$bin" train bc --dataset "data/$task.hdf5" --config configs/bc-maze2d.toml --seed "$seed" --out "$out" ;;
        skill-bc) "$bin" train vae --dataset "data/$task.hdf5" --config configs/skill-bc-maze2d.toml --seed "$seed" --out "$out" ;;
      esac
      "$bin" eval --policy "$out" --episodes 100 --seed "$seed" --json | tee -a results/baselines.jsonl
    done
  done
done
