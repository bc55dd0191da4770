"""Compare two progress.csv files cell for cell, skipping timing columns
(`*_seconds`, `updates_per_second`); print one line per file pair and the
first differing cells. Exit status 1 if any cell or the header differs."""
import csv
import sys

a, b = sys.argv[1], sys.argv[2]
ra, rb = list(csv.reader(open(a))), list(csv.reader(open(b)))
timing = lambda h: h.endswith("_seconds") or h == "updates_per_second"
bad = []
if ra[0] != rb[0]:
    bad.append(f"header differs: {sorted(set(ra[0]) ^ set(rb[0]))}")
if len(ra) != len(rb):
    bad.append(f"{len(ra) - 1} vs {len(rb) - 1} rows")
compared = 0
for i, (x, y) in enumerate(zip(ra[1:], rb[1:])):
    for h, u, v in zip(ra[0], x, y):
        if timing(h):
            continue
        compared += 1
        if u != v:
            bad.append(f"episode {i} {h}: {u} vs {v}")
algo = a.split("/")[-2]
print(f"{algo}: {len(ra) - 1} episodes, {compared} cells compared, {'identical' if not bad else 'DIFFERENT'}")
for line in bad[:5]:
    print("  " + line)
sys.exit(1 if bad else 0)
