"""Checks a federated test run's files (trainer/federated/tests/run.sh):

- every round 1-4 is in rounds.jsonl exactly once and applied; round 2
  without boat 3 (its SuperNode killed), round 3 with it again; the run
  resumed after round 3;
- each round's global weights are the round's broadcast plus the
  example-weighted mean of the accepted boats' updates, decoded from the
  update files the boats kept (exchange/update-RRRR.npz, reply-RRRR.json);
- each broadcast is the last one plus the encoded change towards the last
  global weights;
- each boat's relay counted at least what was sent and received as
  payload, and at most that plus Flower's own requests (an allowance of
  64 KiB plus 4 KiB per second of the round)."""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from picket_fed import codec  # noqa: E402

work = Path(sys.argv[1])
rounds = work / "shore" / "rounds"
records = [json.loads(line) for line in (work / "shore" / "rounds.jsonl").read_text().splitlines()]
failures = []


def check(ok, what):
    print(("ok   " if ok else "FAIL ") + what)
    if not ok:
        failures.append(what)


def npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


check([r["round"] for r in records] == [1, 2, 3, 4], f"rounds 1-4 each once: {[r['round'] for r in records]}")
check(all(r["applied"] for r in records), "every round applied")
boats = {r["round"]: sorted(a["boat"] for a in r["accepted"]) for r in records}
check(boats.get(2) == ["b1", "b2"], f"round 2 without boat 3: {boats.get(2)}")
check("b3" in boats.get(3, []), f"boat 3 back in round 3: {boats.get(3)}")
check("resuming after round 3" in (work / "shore" / "run.log").read_text(), "the run resumed after round 3")

for r in records:
    n = r["round"]
    here, before = rounds / f"round-{n:04d}", rounds / f"round-{n - 1:04d}"
    like = npz(before / "global.npz")
    broadcast = npz(here / "broadcast.npz")["flat"]
    prev = npz(before / "broadcast.npz")["flat"]
    expected = prev + codec.decode(codec.encode(r["down_compression"], codec.flatten(like) - prev, like), like)
    check(np.array_equal(broadcast, expected), f"round {n}: the broadcast is the last plus the encoded change")
    total, mean = 0, np.zeros_like(broadcast, dtype=np.float64)
    for a in r["accepted"]:
        ex = work / f"boat-{a['boat'][1:]}" / "exchange"
        reply = json.loads((ex / f"reply-{n:04d}.json").read_text())
        check(reply["examples"] == a["examples"], f"round {n}: {a['boat']}'s example count")
        mean += reply["examples"] * codec.decode(npz(ex / f"update-{n:04d}.npz"), like).astype(np.float64)
        total += reply["examples"]
    got = codec.flatten(npz(here / "global.npz"))
    want = (broadcast + mean / total).astype(np.float32)
    err = float(np.abs(got - want).max())
    check(err < 1e-6, f"round {n}: the global weights are the broadcast plus the weighted mean update (max error {err:.2e})")
    moved = float(np.abs(got - codec.flatten(like)).max())
    check(moved > 0, f"round {n}: the global weights moved ({moved:.2e})")

    sent = {x["node"]: x for x in r["sent"]}
    for a in r["accepted"]:
        wire = r["wire_bytes"].get(a["boat"])
        if wire is None:
            check(False, f"round {n}: no relay count for {a['boat']}")
            continue
        allowance = 64 * 1024 + 4 * 1024 * r["seconds"]
        down, up = sent[a["node"]]["payload_bytes"], a["payload_bytes"]
        check(down <= wire["down"] <= down + allowance,
              f"round {n}: {a['boat']} down {wire['down']} B for a {sent[a['node']]['kind']} of {down} B")
        check(up <= wire["up"] <= up + allowance, f"round {n}: {a['boat']} up {wire['up']} B for an update of {up} B")

if failures:
    sys.exit(f"{len(failures)} checks failed")
