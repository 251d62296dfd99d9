#!/usr/bin/env bash
# The issue-5 measurement of the skill VAE's budget under LDCQ on maze2d: the cpu preset's run
# with the plain Q stage (VAE 5,000 steps; configs/study/plain-q.toml), then the same run with its VAE trained on to each budget of BUDGETS in turn
# (configs/study/vae-<budget>.toml; 4x is 20,000 steps), each continuing the previous one's VAE
# from its last step. For every VAE: LDCQ and LDCP (same VAE and prior) evaluated for 100
# episodes (seed 100), and the Q stage (support sets + Q-learning) again for each Q seed of QSEEDS,
# since the Q seed alone moves a score by tens of points (QSEEDS="" for none). With QSTEPS=N, the
# run's own Q stage is also trained on to N updates (runs/qsteps/) and evaluated.
# Usage: [BUDGETS="4x"] [QSEEDS="10 20"] [QSTEPS=40000] scripts/experiments/vae_budget.sh [SEED] [TASK]
# Prints a line per evaluation (score, success, arrival-credited); the whole record is kept as
# <run>/score-<algo>.json and the runs stay in runs/.
set -euo pipefail
seed=${1:-0}; task=${2:-maze2d-large-v1}; budgets=${BUDGETS:-4x}; qseeds=${QSEEDS-10}
# SKILLRL_BIN: a copy of the binary, so that rebuilding during the batch cannot change it.
bin=${SKILLRL_BIN:-target/release/skillrl}

score() { # RUNDIR ALGO: the 100-episode evaluation of ALGO on RUNDIR's stages, once
  local file=$1/score-$2.json
  [ -f "$file" ] || $bin eval --task "$task" --policy "$2:$1" --episodes 100 --seed 100 --json > "$file"
  python3 -c 'import json, sys
r = json.load(open(sys.argv[1]))
r = r[0] if isinstance(r, list) else r
print(sys.argv[2], "normalized %.1f ± %.1f  success %d%%  arrival-credited %.1f" % (r["normalized_mean"],
      r["normalized_stderr"], round(100 * r["success_rate"]), r["arrival_normalized_mean"]))' "$file" "$1 $2:"
}

q_variant() { # RUNDIR OUT KEY VALUE [STAGE...]: a run directory OUT for RUNDIR's Q stage with the
  # [q] section's KEY set to VALUE, reusing RUNDIR's VAE, prior and the STAGEs named (read-only
  # links); returns false if OUT was made before
  local run=$1 out=$2 key=$3 value=$4; shift 4
  [ ! -e "$out" ] || return 1
  mkdir -p "$out"
  cp -al "$run/vae" "$run/prior" "$out/"
  for stage in "$@"; do cp -al "$run/$stage" "$out/"; done
  # The run's resolved config as a --config file (its sections, not the run's identity above
  # them), with the one value changed.
  awk -v key="$key" -v value="$value" '/^\[/ { section = $0 } section == "" { next }
    section == "[q]" && $1 == key { $0 = key " = " value } 1' "$run/config.toml" > "$out/q.toml"
}

train_q() { # OUT: trains (or resumes) the Q stage of a q_variant directory, then evaluates it
  $bin train ldcq --dataset "data/$task.hdf5" --config "$1/q.toml" --out "$1"
  score "$1" ldcq
}

measure() { # RUNDIR: LDCQ and LDCP on its VAE and prior, then LDCQ with each other Q seed
  score "$1" ldcq
  score "$1" ldcp
  local out
  for q in $qseeds; do
    out=runs/qseed/$(basename "$1")-q$q
    q_variant "$1" "$out" seed "$q" || true
    train_q "$out"
  done
  if [ -n "${QSTEPS:-}" ]; then
    out=runs/qsteps/$(basename "$1")-q$QSTEPS
    # More updates continue the run's Q stage on its support sets (a copy of the stage: training
    # rewrites its checkpoints).
    if q_variant "$1" "$out" steps "$QSTEPS" support; then cp -a "$1/q" "$out/q"; fi
    train_q "$out"
  fi
}

prev=runs/ldcq-$task-cpu-s$seed
$bin run ldcq --task "$task" --preset cpu --seed "$seed" --config configs/study/plain-q.toml --out "$prev"
measure "$prev"
for budget in $budgets; do
  run=runs/ldcq-$task-cpu-vae-$budget-s$seed
  # A copy of the previous VAE's stage directory (not a link: training rewrites its checkpoints).
  if [ ! -e "$run" ]; then mkdir -p "$run"; cp -a "$prev/vae" "$run/vae"; fi
  $bin run ldcq --task "$task" --preset cpu --seed "$seed" --config configs/study/vae-"$budget".toml --out "$run"
  measure "$run"
  prev=$run
done
