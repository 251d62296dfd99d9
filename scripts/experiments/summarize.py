"""Aggregate `skillrl eval --json` lines (one per seed) into a markdown table: mean ± stderr over seeds."""
import json
import statistics
import sys
from collections import defaultdict

rows = defaultdict(list)
for line in open(sys.argv[1] if len(sys.argv) > 1 else "results/baselines.jsonl"):
    line = line.strip()
    if line.startswith("{"):
        r = json.loads(line)
        rows[(r["policy"], r["task"])].append(r)

print("| algorithm | task | seeds | normalized (mean ± stderr over seeds) | success rate | eval wall s/seed |")
print("|---|---|---|---|---|---|")
for (policy, task), rs in sorted(rows.items()):
    scores = [r["normalized_mean"] for r in rs]
    se = statistics.stdev(scores) / len(scores) ** 0.5 if len(scores) > 1 else 0.0
    success = statistics.mean(r["success_rate"] for r in rs)
    wall = statistics.mean(r["wall_seconds"] for r in rs)
    print(f"| {policy} | {task} | {len(rs)} | {statistics.mean(scores):.1f} ± {se:.1f} | {success:.2f} | {wall:.1f} |")
