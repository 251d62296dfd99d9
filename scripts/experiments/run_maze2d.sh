#!/usr/bin/env bash
# The issue-3, 5 and 6 results: LDCQ, BCQ-H, LDCP, LDGC, BC, skill-BC, OPOSM and VQSkills (CEM and
# exhaustive search) with `skillrl run` on the maze2d tasks, each seed's runs sharing the stages
# they have in common (one VAE, one prior, one VQ model), then `skillrl report` over every
# finished run of the preset into docs/results/maze2d-<preset>.md (+ curves). Finished stages and
# evaluations are skipped, so adding an algorithm to ALGOS reruns only what it adds.
# Usage: [ALGOS=a,b,...] scripts/experiments/run_maze2d.sh PRESET "SEEDS" "TASKS"
#   e.g. scripts/experiments/run_maze2d.sh quick "0 1 2" "maze2d-umaze-v1 maze2d-medium-v1 maze2d-large-v1"
set -euo pipefail
preset=$1; seeds=$2; tasks=$3
# SKILLRL_BIN: a copy of the binary, so that rebuilding during a long batch cannot change it.
bin=${SKILLRL_BIN:-target/release/skillrl}
algos=${ALGOS:-ldcq,bcq-h,ldcp,ldgc,bc,skill-bc,oposm,vq-cem,vq-search}
for seed in $seeds; do
  for task in $tasks; do
    /usr/bin/time -f "$task seed $seed: %e s wall, %M KB max RSS" \
      $bin run "$algos" --task "$task" --preset "$preset" --seed "$seed"
  done
done
mkdir -p docs/results
$bin report runs/*-"$preset"-s* --out docs/results/maze2d-"$preset".md
# Each finished run's record outlives runs/ (see archive_runs.sh).
scripts/experiments/archive_runs.sh runs/*-"$preset"-s*
