"""Reads the JSON lines of `stages.rs` (side "ours") and `peer.py` (side "peer") from the files
given (or stdin) and prints the markdown table of scripts/bench/peer.sh: per stage the two
medians, their ratio, the FLOPs per call, the achieved GFLOP/s of each side and, when the input
has the `fma_peak` stage (this CPU's limit, measured by stages.rs alone), each side's share of it.

Stdlib only, so any python3 runs it."""

import fileinput
import json


def gflops(row):
    """A row's achieved rate: its FLOPs per call over its median call."""
    return row["flops"] / 1e9 / row["median_ms"] * 1e3


def main():
    rows = {}
    for line in fileinput.input():
        line = line.strip()
        if line.startswith("{"):
            r = json.loads(line)
            rows.setdefault(r["stage"], {})[r["side"]] = r
    peak = rows.pop("fma_peak", {}).get("ours")
    limit = None
    if peak is not None:
        limit = gflops(peak)
        print(
            f"This CPU's limit (`fma_peak`: multiply-adds in registers on {peak['threads']} threads): "
            f"{limit:.1f} GFLOP/s.\n"
        )
    share = "" if limit is None else " ours % of limit | peer % of limit |"
    print("| stage | ours (ms) | peer (ms) | ours/peer | GFLOP per call | ours GFLOP/s | peer GFLOP/s |" + share)
    print("|---|---:|---:|---:|---:|---:|---:|" + ("" if limit is None else "---:|---:|"))
    mismatches = []
    for stage, sides in rows.items():
        ours, peer = sides.get("ours"), sides.get("peer")
        if ours is None or peer is None:
            ms = ["–" if side is None else "%.1f" % side["median_ms"] for side in (ours, peer)]
            print(f"| {stage} | {ms[0]} | {ms[1]} | – | – | – | – |" + ("" if limit is None else " – | – |"))
            continue
        if ours["flops"] != peer["flops"]:
            mismatches.append(f"{stage}: ours {ours['flops']}, peer {peer['flops']}")
        rates = [gflops(ours), gflops(peer)]
        row = (
            f"| {stage} | {ours['median_ms']:.1f} | {peer['median_ms']:.1f} | "
            f"{ours['median_ms'] / peer['median_ms']:.2f}× | {ours['flops'] / 1e9:.3f} | "
            f"{rates[0]:.1f} | {rates[1]:.1f} |"
        )
        if limit is not None:
            row += "".join(f" {100 * r / limit:.0f}% |" for r in rates)
        print(row)
    for m in mismatches:
        print(f"\nFLOP counts differ, {m} (the GFLOP column is ours)")


if __name__ == "__main__":
    main()
