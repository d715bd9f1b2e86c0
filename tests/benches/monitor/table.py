#!/usr/bin/env python3
"""The engage-threshold table from run.sh's eval JSON files.
Usage: table.py OUT_DIR "name=dir ..." "rate ..." """
import json
import sys

out, checkpoints, rates = sys.argv[1], sys.argv[2].split(), sys.argv[3].split()
print("| checkpoint | monitor setting | episodes | win rate [95% CI] | avg HVU damage [95% CI] | "
      "time in DEFENSIVE_OVERRIDE | FALLBACK answers | errors |")
print("|---|---|---|---|---|---|---|---|")
for pair in checkpoints:
    name = pair.split("=", 1)[0]
    for rate in rates:
        r = json.load(open(f"{out}/eval-{name}-{rate.replace('/', '_')}.json"))
        row = r["pooled"]
        w, d = row["win_rate"], row["avg_hvu_damage"]
        modes = r["modes"]
        answers = sum(modes.values())
        over = modes.get("DEFENSIVE_OVERRIDE", 0)
        errors = sum(r["errors"].values())
        print(f"| {name} | {rate} | {w['n']} | "
              f"{100 * w['value']:.1f}% [{100 * w['lo']:.1f}, {100 * w['hi']:.1f}] | "
              f"{d['value']:.1f} [{d['lo']:.1f}, {d['hi']:.1f}] | "
              f"{100 * over / max(answers, 1):.1f}% ({over} of {answers}) | {r['fallback']} | {errors} |")
