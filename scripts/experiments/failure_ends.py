#!/usr/bin/env python3
"""Where a maze2d policy's failed episodes end: the maze cell of each one's last position.

    scripts/experiments/failure_ends.py EVAL.json [EVAL.json...]

Each file is the output of `skillrl eval --json` (one policy or a list). For each it prints the
score, the number of episodes that never reached the goal, and the cells they ended in, most
common first; with several files, also the cells over all of them. A cell (i, j) is the one whose
walls would sit there in the simulator: wall (i, j) is centred at (i - 0.2, j - 0.2)
(`WALL_OFFSET` in crates/skillrl/src/env/maze2d/physics.rs), so position x lies in cell
floor(x + 0.7). Cells where many failures end are where the policy gets stuck.
"""

import collections
import json
import math
import sys

WALL_OFFSET = 0.2


def cell(obs):
    return tuple(math.floor(x + 0.5 + WALL_OFFSET) for x in obs[:2])


def reports(path):
    with open(path) as f:
        data = json.load(f)
    return data if isinstance(data, list) else [data]


def main(paths):
    if not paths:
        sys.exit(__doc__)
    total, failures = collections.Counter(), 0
    for path in paths:
        for r in reports(path):
            ends = [cell(e["end"]) for e in r["per_episode"] if not e["success"]]
            counts = collections.Counter(ends)
            total.update(counts)
            failures += len(ends)
            top = ", ".join(f"{c}: {n}" for c, n in counts.most_common(5))
            print(f"{path} {r['policy']}: normalized {r['normalized_mean']:.1f}, "
                  f"{len(ends)} of {r['episodes']} failed, ending in {top or 'no cell'}")
    if len(paths) > 1:
        top = ", ".join(f"{c}: {n} ({100 * n / failures:.0f}%)" for c, n in total.most_common(8))
        print(f"all: {failures} failed episodes, ending in {top}")


if __name__ == "__main__":
    main(sys.argv[1:])
