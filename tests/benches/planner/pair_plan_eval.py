"""Pairs the planner's plays of two `trainer plan-eval` directories, run on
the same scenario, seed and opponents with two planner settings, episode by
episode: per opponent and pooled, the doctrine's win rate (the same in
both, checked), each planner's with its Wilson 95% interval, and the second
against the first (rescued / broken, McNemar's exact test); then how often
the second's identification named each of its models.

    python3 tests/benches/planner/pair_plan_eval.py FIRST_DIR SECOND_DIR
"""

import json
import sys
from pathlib import Path

from compare import mcnemar, pct


def plays(d):
    """Every opponent's episodes of one plan-eval directory, by seed."""
    return {
        f.stem: {e["seed"]: e for e in json.loads(f.read_text())["episodes"]}
        for f in sorted(Path(d).glob("*.json"))
    }


def won(episode, who):
    return episode[who]["summary"]["outcome"] == "Success"


def main():
    first, second = (plays(d) for d in sys.argv[1:3])
    names = [Path(d).name for d in sys.argv[1:3]]
    print(f"| cell | episodes | doctrine | {names[0]} | {names[1]} | rescued / broken | McNemar p |")
    print("|---|---|---|---|---|---|---|")
    pooled = [0, 0, 0, 0, 0, 0]
    named = {}
    for cell in sorted(set(first) & set(second)):
        a, b = first[cell], second[cell]
        seeds = sorted(set(a) & set(b))
        if any(won(a[s], "doctrine") != won(b[s], "doctrine") for s in seeds):
            sys.exit(f"{cell}: the doctrine's plays differ, not the same episodes")
        row = [
            len(seeds),
            sum(won(a[s], "doctrine") for s in seeds),
            sum(won(a[s], "planner") for s in seeds),
            sum(won(b[s], "planner") for s in seeds),
            sum(won(b[s], "planner") and not won(a[s], "planner") for s in seeds),
            sum(won(a[s], "planner") and not won(b[s], "planner") for s in seeds),
        ]
        pooled = [p + r for p, r in zip(pooled, row)]
        for s in seeds:
            for model, k in b[s]["planner"].get("identified", {}).items():
                named[model] = named.get(model, 0) + k
        print_row(cell, row)
    if not pooled[0]:
        sys.exit("no episode in both directories")
    print_row("pooled", pooled)
    print()
    print("identified by the second:", ", ".join(f"{m} {k}" for m, k in sorted(named.items(), key=lambda kv: -kv[1])))


def print_row(name, row):
    n, doctrine, a, b, rescued, broken = row
    print(f"| {name} | {n} | {pct(doctrine, n)} | {pct(a, n)} | {pct(b, n)} | {rescued} / {broken} | {mcnemar(rescued, broken):.3g} |")


if __name__ == "__main__":
    main()
