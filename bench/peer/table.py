"""Reads the JSON lines of `stages.rs` (side "ours") and `peer.py` (side "peer") from the files
given (or stdin) and prints the markdown table of scripts/bench/peer.sh: per stage the two
medians, their ratio, the FLOPs per call and the achieved GFLOP/s of each side.

Stdlib only, so any python3 runs it."""

import fileinput
import json


def main():
    rows = {}
    for line in fileinput.input():
        line = line.strip()
        if line.startswith("{"):
            r = json.loads(line)
            rows.setdefault(r["stage"], {})[r["side"]] = r
    print("| stage | ours (ms) | peer (ms) | ours/peer | GFLOP per call | ours GFLOP/s | peer GFLOP/s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    mismatches = []
    for stage, sides in rows.items():
        ours, peer = sides.get("ours"), sides.get("peer")
        if ours is None or peer is None:
            ms = ["–" if side is None else "%.1f" % side["median_ms"] for side in (ours, peer)]
            print(f"| {stage} | {ms[0]} | {ms[1]} | – | – | – | – |")
            continue
        if ours["flops"] != peer["flops"]:
            mismatches.append(f"{stage}: ours {ours['flops']}, peer {peer['flops']}")
        gflop = ours["flops"] / 1e9
        print(
            f"| {stage} | {ours['median_ms']:.1f} | {peer['median_ms']:.1f} | "
            f"{ours['median_ms'] / peer['median_ms']:.2f}× | {gflop:.3f} | "
            f"{gflop / ours['median_ms'] * 1e3:.1f} | {peer['flops'] / 1e9 / peer['median_ms'] * 1e3:.1f} |"
        )
    for m in mismatches:
        print(f"\nFLOP counts differ, {m} (the GFLOP column is ours)")


if __name__ == "__main__":
    main()
