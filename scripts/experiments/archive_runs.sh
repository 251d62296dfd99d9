#!/usr/bin/env bash
# Copies the record of each finished run (config.toml, eval.json, timings.json: about 12 KB) into
# docs/results/runs/<run name>/, so that the results tables can be rebuilt with `skillrl report`
# after `runs/` (git-ignored, gigabytes of checkpoints) is gone: `skillrl report
# docs/results/runs/*-cpu-s* --out …`. The learning curves need the stages' metrics and are not
# rebuilt from an archive.
# Usage: scripts/experiments/archive_runs.sh RUNDIR...
set -euo pipefail
for dir in "$@"; do
  [ -f "$dir/eval.json" ] || { echo "skipping $dir: no eval.json (not evaluated yet)" >&2; continue; }
  dest=docs/results/runs/$(basename "$dir")
  mkdir -p "$dest"
  cp "$dir/config.toml" "$dir/eval.json" "$dir/timings.json" "$dest/"
done
