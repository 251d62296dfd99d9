#!/usr/bin/env bash
# A/B of two (or more) builds of the `stages` benchmark, alternated call by call so that this
# machine's drift hits every build alike. Build each side with
#   cargo bench -p skillrl --bench stages --no-run
# and copy the executable it names (target/release/deps/stages-*) away before the next build.
# Usage: scripts/bench/ab.sh ROUNDS "BIN_A BIN_B" STAGE...   (REPS, WARMUP: per call, 5 and 1)
# Prints one line per build, stage and round: the median of REPS calls, in ms.
set -euo pipefail
rounds=$1; bins=$2; shift 2
args=(); for s in "$@"; do args+=(--stage "$s"); done
for _ in $(seq "$rounds"); do
    for b in $bins; do
        RAYON_NUM_THREADS=2 "$b" "${args[@]}" --reps "${REPS:-5}" --warmup "${WARMUP:-1}" 2>/dev/null \
            | python3 -c '
import json, sys
for line in sys.stdin:
    if line.startswith("{"):
        row = json.loads(line)
        print(sys.argv[1], row["stage"], round(row["median_ms"], 1))' "$(basename "$b")"
    done
done
