"""Pairs plan-eval --policy runs of different checkpoints on the same
episodes (seed, scenario, opponents): per checkpoint, the actor alone and
the actor + planner, with Wilson intervals, over the episodes all runs
share; then each ablation against the full model (rescued / broken,
McNemar), alone and with the planner.

    python3 tests/benches/planner/pair_checkpoints.py FULL_DIR NAME=DIR ...
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from compare import mcnemar, pct

def plays(d):
    return {f.stem: {e["seed"]: e for e in json.loads(f.read_text())["episodes"]}
            for f in sorted(Path(d).glob("4v3-*.json"))}

def won(e, who):
    return e[who]["summary"]["outcome"] == "Success"

runs = [("full", sys.argv[1])] + [tuple(a.split("=", 1)) for a in sys.argv[2:]]
data = {n: plays(d) for n, d in runs}
cells = sorted(set.intersection(*(set(p) for p in data.values())))
seeds = {c: sorted(set.intersection(*(set(data[n][c]) for n in data))) for c in cells}
total = sum(len(s) for s in seeds.values())
print(f"{total} episodes shared ({', '.join(f'{c[4:]} {len(seeds[c])}' for c in cells)})\n")
print("| checkpoint | actor alone | actor + planner | obstacle contacts (alone, + planner) |")
print("|---|---|---|---|")
for n, _ in runs:
    a = [won(data[n][c][s], "doctrine") for c in cells for s in seeds[c]]
    p = [won(data[n][c][s], "planner") for c in cells for s in seeds[c]]
    oa = sum(data[n][c][s]["doctrine"]["summary"]["obstacle_contacts"] for c in cells for s in seeds[c]) / total
    op = sum(data[n][c][s]["planner"]["summary"]["obstacle_contacts"] for c in cells for s in seeds[c]) / total
    print(f"| {n} | {pct(sum(a), len(a))} | {pct(sum(p), len(p))} | {oa:.2f}, {op:.2f} |")
print()
print("| ablation against the full model | alone: rescued / broken | McNemar p | + planner: rescued / broken | McNemar p |")
print("|---|---|---|---|---|")
for n, _ in runs[1:]:
    row = [n]
    for who in ("doctrine", "planner"):
        r = sum(1 for c in cells for s in seeds[c] if won(data[n][c][s], who) and not won(data["full"][c][s], who))
        b = sum(1 for c in cells for s in seeds[c] if not won(data[n][c][s], who) and won(data["full"][c][s], who))
        row += [f"{r} / {b}", f"{mcnemar(r, b):.3g}"]
    print("| " + " | ".join(row) + " |")
