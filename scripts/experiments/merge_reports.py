"""Merge `skillrl report` tables: the rows of NEW replace the rows of OLD with the same task,
algorithm and config, and OLD's other rows stay (those of runs whose directories were lost, say).
Prints the merged table, sorted as `skillrl report` sorts it, then NEW's text below its table.
Usage: python3 scripts/experiments/merge_reports.py OLD.md NEW.md > MERGED.md"""
import sys


def table(path):
    """The header lines, the rows keyed by (task, algorithm, config), and the text after."""
    lines = open(path).read().splitlines()
    rows = [l for l in lines if l.startswith("| ") and not l.startswith("| task ")]
    header = [l for l in lines if l.startswith("| task ") or l.startswith("|---")][:2]
    after = lines[max(i for i, l in enumerate(lines) if l.startswith("|")) + 1:]
    keyed = {tuple(c.strip() for c in r.strip("|").split("|")[:3]): r for r in rows}
    return header, keyed, after


old_header, old_rows, _ = table(sys.argv[1])
new_header, new_rows, after = table(sys.argv[2])
if old_header != new_header:
    sys.exit(f"the two tables have different columns:\n{old_header[0]}\n{new_header[0]}")
merged = {**old_rows, **new_rows}
print("\n".join(new_header + [merged[k] for k in sorted(merged)] + after))
