#!/usr/bin/env python3
"""What the rollout planner's decisions hold for a learner.

Reads the label files `trainer plan-eval --labels` writes (one JSON line
per decision: each option's kind, features and mean rollout score over the
decision's shared futures) and prints, per file and pooled:

- how often the futures agree: the share of options whose every future
  ended the same way (all won or all lost; a win scores 1 less the damage
  term, a loss -0.5 or below), against what independent futures would give;
- how often the best option beats the doctrine's own by at least one
  future's outcome (1/3 with M = 3), and where the threats were then;
- per range band of the nearest threat, the planner's gain (the best
  option's mean above the doctrine's) and the best mean gain any one kind
  of plan has there: what a selector that reads only the range and the
  kind could get.

Usage: label_stats.py FILE.labels.jsonl [...]
"""

import collections
import json
import sys

# Feature layout of `trainer::plans::features` (FEATURES = 60): the
# nearest threat's range in km is the second feature of the first slot.
CONTEXT, KINDS = 5, 8
SLOT0 = CONTEXT + KINDS + 3
RANGE_KM = SLOT0 + 1


def kind(k):
    if k is None:
        return "doctrine"
    if isinstance(k, dict):
        return "second-rank%d" % k["second-on"]
    return k


def stats(name, labels):
    n = len(labels)
    agree = total = 0
    wins = []
    big = 0
    bands = collections.defaultdict(lambda: collections.defaultdict(list))
    for l in labels:
        m = l["means"]
        for x in m:
            total += 1
            # All futures won (score in (0.5, 1]) or all lost (<= -0.5).
            agree += x > 0.5 + 1e-9 or x <= -0.5 + 1e-9
            wins.append(x > 0.5 + 1e-9)
        if max(m) - m[0] >= 1 / 3 - 1e-9:
            big += 1
        r = l["features"][0][RANGE_KM]
        band = min(int(r / 0.5), 4)
        bands[band]["oracle"].append(max(m) - m[0])
        for k, x in zip(l["kinds"], m):
            bands[band][kind(k)].append(x - m[0])
    p = sum(wins) / max(len(wins), 1)
    independent = p**3 + (1 - p) ** 3
    print(f"## {name}\n")
    print(
        f"{n} decisions; futures agree on {100 * agree / max(total, 1):.1f}% of options "
        f"(independent futures at this win rate would agree on {100 * independent:.1f}%); "
        f"the best option beats the doctrine's own by at least one future's outcome "
        f"at {big} decisions ({100 * big / max(n, 1):.1f}%)\n"
    )
    print("| nearest threat | decisions | planner's gain | best kind, its mean gain |")
    print("|---|---|---|---|")
    for b in sorted(bands):
        row = bands[b]
        o = row["oracle"]
        kinds = [(k, sum(v) / len(v)) for k, v in row.items() if k not in ("oracle", "doctrine")]
        best = max(kinds, key=lambda kv: kv[1]) if kinds else ("-", 0.0)
        lo = b * 0.5
        hi = "" if b == 4 else f"{lo + 0.5:.1f}"
        print(
            f"| {lo:.1f}-{hi} km | {len(o)} | {sum(o) / len(o):+.4f} | {best[0]} {best[1]:+.4f} |"
        )
    print()


def main():
    pooled = []
    for path in sys.argv[1:]:
        labels = [json.loads(l) for l in open(path) if l.strip()]
        pooled.extend(labels)
        stats(path.split("/")[-1].replace(".labels.jsonl", ""), labels)
    if len(sys.argv) > 2:
        stats("pooled", pooled)


if __name__ == "__main__":
    main()
