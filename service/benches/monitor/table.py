#!/usr/bin/env python3
"""The monitor on/off table from run.sh's eval JSON files. Usage: table.py OUT_DIR"""
import json
import sys

out = sys.argv[1]
print("| opponent | monitor | episodes | win rate [95% CI] | avg HVU damage [95% CI] | time in DEFENSIVE_OVERRIDE | FALLBACK answers | errors |")
print("|---|---|---|---|---|---|---|---|")
for opp in ["pack", "decoy-flank"]:
    for m in ["on", "off"]:
        r = json.load(open(f"{out}/eval-{opp}-{m}.json"))
        row = r["rows"][0]["metrics"]
        w, d = row["win_rate"], row["avg_hvu_damage"]
        modes = r["modes"]
        answers = sum(modes.values())
        over = modes.get("DEFENSIVE_OVERRIDE", 0)
        errors = sum(r["errors"].values())
        print(f"| {opp} | {m} | {r['episodes_per_opponent']} | "
              f"{100 * w['value']:.1f}% [{100 * w['lo']:.1f}, {100 * w['hi']:.1f}] | "
              f"{d['value']:.1f} [{d['lo']:.1f}, {d['hi']:.1f}] | "
              f"{100 * over / max(answers, 1):.1f}% ({over} of {answers}) | {r['fallback']} | {errors} |")
