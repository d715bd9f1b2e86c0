"""Pairs the evaluations tests/benches/planner/run.sh wrote in one or more
directories (each `sim-client eval --json` with its `episodes`; several
directories are one run's episode ranges, `FIRST`, merged), episode by
episode on the same seeds: per opponent and pooled, each controller's win
rate with its Wilson 95% interval; the served checkpoint following the
planner on board against it alone, for each planner that ran (the one
identifying the raid over the library of attacker models,
`served-planner-library`, as `--planner` ships, and the one over the rule
tactics alone, `served-planner`, `--planner-rule-models`), and the two
planners against each other where both ran (rescued / broken, McNemar's
exact test);
obstacle contacts per episode; the share of served ticks the safety
monitor or an operator answered (DEFENSIVE_OVERRIDE), split between won
and lost episodes, and FALLBACK answers.

    python3 tests/benches/planner/compare.py DIR [DIR...]
"""

import json
import math
import sys
from pathlib import Path

COLUMNS = [
    ("default", "default doctrine"),
    ("tuned", "tuned doctrine"),
    ("charted", "charted doctrine"),
    ("served", "served alone"),
    ("served-planner", "**served + planner, rule tactics**"),
    ("served-planner-library", "**served + planner, library of models**"),
]

# (base, changed, what the change is): rescued / broken of `changed` against
# `base`, on the episodes both played.
PAIRS = [
    ("served", "served-planner", "rule-tactics planner vs alone"),
    ("served", "served-planner-library", "library planner vs alone"),
    ("served-planner", "served-planner-library", "library vs rule tactics"),
]


def wilson(k, n, z=1.959964):
    if n == 0:
        return (0.0, 0.0, 0.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (p, c - h, c + h)


def mcnemar(b, c):
    """Two-sided exact McNemar p on b and c discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def pct(k, n):
    p, lo, hi = wilson(k, n)
    return f"{100 * p:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def won(e):
    return e["summary"]["outcome"] == "Success"


def main():
    runs = {}
    for d in map(Path, sys.argv[1:]):
        for name, _ in COLUMNS:
            f = d / f"{name}.json"
            if f.exists():
                eps = runs.setdefault(name, {})
                for e in json.loads(f.read_text())["episodes"]:
                    key = (e["opponent"], e["k"])
                    assert key not in eps, f"{name}: {key} twice (overlapping directories)"
                    eps[key] = e
    # Only the episodes every controller played are compared (an arm run
    # in one directory only, such as a later-added one, narrows the rows).
    keys = sorted(set.intersection(*(set(v) for v in runs.values())))
    if not keys:
        counts = ", ".join(f"{n} {len(v)}" for n, v in runs.items())
        sys.exit(f"no episode was played by every controller (episodes per controller: {counts})")
    for name, eps in runs.items():
        seeds = {k: e["summary"]["seed"] for k, e in eps.items()}
        for other in runs.values():
            assert all(other[k]["summary"]["seed"] == seeds[k] for k in keys), "not the same episodes"
    opponents = sorted({o for o, _ in keys}, key=lambda o: [o for o, _ in keys].index(o))
    present = [(n, label) for n, label in COLUMNS if n in runs]
    paired = [(a, b, what) for a, b, what in PAIRS if a in runs and b in runs]
    head = "| opponent | episodes | " + " | ".join(label for _, label in present) + " |"
    for _, _, what in paired:
        head += f" rescued / broken ({what}) | McNemar p |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for group in opponents + ["pooled"]:
        ks = [k for k in keys if group == "pooled" or k[0] == group]
        cells = [pct(sum(won(runs[n][k]) for k in ks), len(ks)) for n, _ in present]
        row = f"| {group} | {len(ks)} | " + " | ".join(cells) + " |"
        for base, changed, _ in paired:
            a, b = runs[base], runs[changed]
            rescued = sum(won(b[k]) and not won(a[k]) for k in ks)
            broken = sum(won(a[k]) and not won(b[k]) for k in ks)
            row += f" {rescued} / {broken} | {mcnemar(rescued, broken):.3g} |"
        print(row)
    print()
    for n, label in present:
        eps = [runs[n][k] for k in keys]
        contacts = sum(e["summary"]["obstacle_contacts"] for e in eps) / len(eps)
        modes = {}
        for e in eps:
            for m, c in e["modes"].items():
                modes[m] = modes.get(m, 0) + c
        answers = sum(modes.values())
        line = f"- {label.strip('*')}: obstacle contacts {contacts:.2f} per episode"
        if n.startswith("served"):
            override = modes.get("DEFENSIVE_OVERRIDE", 0)
            # Where the overrides fall: in lost episodes the HVU is under
            # fire, which only winning more removes; in won ones they are
            # the leading trigger's and the short firefights' a plan may avoid.
            in_lost = sum(e["modes"].get("DEFENSIVE_OVERRIDE", 0) for e in eps if not won(e))
            line += (
                f"; DEFENSIVE_OVERRIDE {override} of {answers} answers "
                f"({100 * override / max(answers, 1):.2f}%: "
                f"{100 * (override - in_lost) / max(answers, 1):.2f}% in won episodes, "
                f"{100 * in_lost / max(answers, 1):.2f}% in lost ones), "
                f"FALLBACK {modes.get('FALLBACK', 0)}"
            )
        print(line)


if __name__ == "__main__":
    main()
