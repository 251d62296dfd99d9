#!/usr/bin/env bash
# The issue-3 measurement of the skill VAE's encoder depth: 1 (the preset), 2 (the thesis) and 4
# (the reference code) stacked bidirectional GRU layers, everything else the preset's, each
# evaluated as skill-BC (prior mean decoded by the policy; the stage that reads the VAE alone),
# then `skillrl report` over the runs into docs/results/encoder-layers.md and their records into
# docs/results/runs/. The VAE's validation loss is the last `val` line of each run's
# vae/metrics.jsonl.
# Usage: scripts/experiments/encoder_layers.sh [PRESET] ["SEEDS"] [TASK]
set -euo pipefail
preset=${1:-quick}; seeds=${2:-0 1 2}; task=${3:-maze2d-umaze-v1}
bin=${SKILLRL_BIN:-target/release/skillrl}
for seed in $seeds; do
  $bin run skill-bc --task "$task" --preset "$preset" --seed "$seed"
  for layers in 2 4; do
    $bin run skill-bc --task "$task" --preset "$preset" --seed "$seed" \
      --config configs/study/encoder-$layers-layers.toml \
      --out runs/skill-bc-"$task"-"$preset"-encoder-$layers-layers-s"$seed"
  done
done
mkdir -p docs/results
$bin report runs/skill-bc-"$task"-"$preset"-s* runs/skill-bc-"$task"-"$preset"-encoder-*-s* \
  --out docs/results/encoder-layers.md
scripts/experiments/archive_runs.sh runs/skill-bc-"$task"-"$preset"-s* runs/skill-bc-"$task"-"$preset"-encoder-*-s*
