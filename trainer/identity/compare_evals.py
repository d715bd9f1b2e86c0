#!/usr/bin/env python3
"""Compare two identity runs' eval.jsonl per preset (elapsed_s dropped).

    python3 trainer/identity/compare_evals.py BEFORE AFTER [PRESET ...]

Prints each preset's evaluated update counts before and after, and whether
the after file is the before file less its repeated lines (an evaluation
written twice at one update count, as runs before the one driver did).
"""
import json
import sys


def rows(path):
    out = []
    with open(path) as f:
        for line in f:
            if line.strip():
                d = json.loads(line)
                d.pop("elapsed_s", None)
                out.append(d)
    return out


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    before, after = sys.argv[1], sys.argv[2]
    presets = sys.argv[3:] or ["cpu", "cpu-rl", "mappo", "gnn-ac", "maddpg", "qmix", "dagger", "paper"]
    for preset in presets:
        try:
            x = rows(f"{before}/{preset}/eval.jsonl")
            y = rows(f"{after}/{preset}/eval.jsonl")
        except FileNotFoundError as e:
            print(f"{preset}: {e}")
            continue
        dedup = [r for i, r in enumerate(x) if i == 0 or r != x[i - 1]]
        print(preset, "before", [r["update"] for r in x], "after", [r["update"] for r in y],
              "identical:", x == y, "after == before less repeats:", dedup == y)


if __name__ == "__main__":
    main()
