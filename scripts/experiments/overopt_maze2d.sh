#!/usr/bin/env bash
# Thesis Table 3.2 on maze2d-large-v1 with `skillrl study overopt`: OPOSM and VQSkills with
# k = 1, 4, 8, 32 and 128 codes, each model trained once (or reused from an earlier `skillrl run`)
# and evaluated on the same 50 episodes with CEM 100x10 (the thesis' planner) and 10000x1000
# (over-optimised); the table goes to docs/results/overopt-maze2d-large-v1-<preset>-s<seed>-<long>.md,
# its records beside it (.json).
#
# Usage: scripts/experiments/overopt_maze2d.sh [PRESET] [SEED]       (default: cpu 0)
#        LONG=1000x100 scripts/experiments/overopt_maze2d.sh cpu 0   a long budget a CPU can afford
#
# Stop and rerun it freely: finished stages and finished cells (eval-cem-<budget>.json in each run
# directory) are reused, an interrupted stage resumes; the short column of every model is done
# before the first long cell, and the table is rewritten after every cell.
#
# What it costs on 2 CPU cores. Not measured at full scale; a sample timed with the release binary
# of `skillrl run` (the same training and evaluation code), cpu preset, a 50,000-row maze2d-large
# dataset, 2 episodes, on cores shared with other jobs (load average about 4), so treat the numbers
# as upper bounds to within 2x:
#   training   OPOSM's VAE: 100 steps in 17.6 s, so its 5000 steps take about 15 min. A VQ model at
#              the library's default size (hidden 256, 2 GRU layers, batch 128, 10,000 steps):
#              40 steps in 114 s, so up to 8 h per k. Measured later, at full scale: with the cpu
#              preset's [vq] section (hidden 128, 1 layer, batch 64, 5,000 steps) a VQ model took
#              428-516 s and OPOSM's VAE 405-488 s on maze2d-large-v1 (run_maze2d.sh, seeds 0-2).
#   planning   OPOSM CEM, 2 episodes of 800 steps (80 replans): 100x10 11.4 s, 1000x10 64.6 s,
#              100x100 161 s, 10000x1 175 s, i.e. 40-110 µs per candidate and iteration.
#              VQ-CEM: 100x10 on 10 episodes took 145 s against OPOSM's 46 s, about 3x.
#   per cell   (50 episodes x population x iterations x 80 replans candidates):
#              CEM 100x10       OPOSM 3-7 min,    VQ 8-22 min each
#              CEM 1000x100     OPOSM 4-12 h,     VQ 13-37 h each   (LONG=1000x100: 3-8 days in all)
#              CEM 10000x1000   OPOSM 19-51 days, VQ 2-5 months each
#   The thesis' long budget is out of reach on a CPU (one to two years for the six long cells).
#   At the cpu preset the five VQ models take about 40 min (about 8 min each, see above) and the
#   short column about half an hour more (100 episodes of 100x10 took 396-431 s for OPOSM and
#   437-614 s for VQ-CEM in run_maze2d.sh).
set -euo pipefail
preset=${1:-cpu}
seed=${2:-0}
long=${LONG:-10000x1000}
# SKILLRL_BIN: a copy of the binary, so that rebuilding during the study cannot change it.
bin=${SKILLRL_BIN:-target/release/skillrl}
mkdir -p docs/results
/usr/bin/time -f "overopt $preset seed $seed long $long: %e s wall, %M KB max RSS" \
  "$bin" study overopt --task maze2d-large-v1 --preset "$preset" --seed "$seed" \
  --codes 1,4,8,32,128 --short 100x10 --long "$long" --episodes 50 \
  --out "docs/results/overopt-maze2d-large-v1-$preset-s$seed-$long.md"
