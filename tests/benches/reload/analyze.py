#!/usr/bin/env python3
"""Lines up sim-client load's per-call samples with the reload windows.

A swap window runs from the start of a LoadWeights call (the load, hash and
warm-up compete for the CPU) to SETTLE_S after it returned (every swarm's
next tick rebuilds its attention cache with the new weights). Prints calls,
failures, deadline misses and latency percentiles (measured, not corrected)
inside and outside the windows. Usage: analyze.py OUT_DIR [SETTLE_S] [DEADLINE_MS]
"""
import csv
import math
import sys

out = sys.argv[1]
settle_us = float(sys.argv[2] if len(sys.argv) > 2 else 2.0) * 1e6
deadline_us = float(sys.argv[3] if len(sys.argv) > 3 else 200) * 1e3

windows = []
loads = []
with open(f"{out}/reloads.txt") as f:
    for line in f:
        kv = dict(p.split("=", 1) for p in line.split() if "=" in p)
        if "start_unix_us" in kv:
            s, e = int(kv["start_unix_us"]), int(kv["end_unix_us"])
            windows.append((s, e + settle_us))
            loads.append((kv["version"], float(kv["load_ms"]), float(kv["warmup_ms"]), (e - s) / 1e3))


def inside(t):
    return any(s <= t <= e for s, e in windows)


groups = {"steady": [], "swap windows": []}
outcomes = {"steady": {}, "swap windows": {}}
with open(f"{out}/samples.csv") as f:
    for row in csv.DictReader(f):
        g = "swap windows" if inside(int(row["start_unix_us"])) else "steady"
        groups[g].append(int(row["latency_us"]))
        o = row["outcome"]
        outcomes[g][o] = outcomes[g].get(o, 0) + 1


def pct(xs, q):
    if not xs:
        return float("nan")
    return xs[min(len(xs) - 1, max(0, math.ceil(q * len(xs)) - 1))] / 1e3


print(f"reloads: {len(loads)}; call time ms (load+hash+checks / warm-up / whole call):")
for v, l, w, c in loads:
    print(f"  {v}: {l:.0f} / {w:.0f} / {c:.0f}")
print(f"swap window = LoadWeights call + {settle_us / 1e6:.1f} s; "
      f"{sum(e - s for s, e in windows) / 1e6:.1f} s of windows in all")
print()
print("| calls | n | failed | > 200 ms | p50 ms | p90 ms | p99 ms | p99.9 ms | max ms | modes |")
print("|---|---|---|---|---|---|---|---|---|---|")
p99 = {}
for g, xs in groups.items():
    xs.sort()
    failed = sum(n for o, n in outcomes[g].items() if o.startswith("error"))
    miss = sum(1 for x in xs if x > deadline_us)
    modes = ", ".join(f"{o} {n}" for o, n in sorted(outcomes[g].items()))
    p99[g] = pct(xs, 0.99)
    print(f"| {g} | {len(xs)} | {failed} | {miss} | {pct(xs, .5):.2f} | {pct(xs, .9):.2f} | "
          f"{pct(xs, .99):.2f} | {pct(xs, .999):.2f} | {xs[-1] / 1e3 if xs else float('nan'):.2f} | {modes} |")
print()
print(f"p99 inside swap windows / steady p99 = {p99['swap windows'] / p99['steady']:.2f}")
