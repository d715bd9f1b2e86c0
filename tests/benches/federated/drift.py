"""How far apart the boats' updates point, per round, in federated runs
(the measure of client drift a non-iid split causes):

- cos: the mean cosine between every pair of boats' decoded updates that
  round (1: the boats agree; 0: unrelated directions);
- kept: |the example-weighted mean update| / the weighted mean of |each
  update|, the share of the boats' movement the average keeps (1: none
  cancelled).

    python3 tests/benches/federated/drift.py RUN [RUN ...]

RUN is a run directory of trainer/federated/run.sh (its shore/rounds and
each boat's exchange files). Needs numpy (the Flower venv has it)."""

import itertools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "trainer" / "federated"))
from picket_fed import codec  # noqa: E402


def npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def drift(run: Path):
    rows = []
    for line in (run / "shore" / "rounds.jsonl").read_text().splitlines():
        r = json.loads(line)
        n = r["round"]
        like = npz(run / "shore" / "rounds" / f"round-{n - 1:04d}" / "global.npz")
        ups, ws = [], []
        for a in r["accepted"]:
            ex = run / f"boat-{a['boat'][1:]}" / "exchange"
            ups.append(codec.decode(npz(ex / f"update-{n:04d}.npz"), like).astype(np.float64))
            ws.append(a["examples"])
        if len(ups) < 2:
            continue
        ws = np.array(ws, dtype=np.float64) / sum(ws)
        cos = [float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v))) for u, v in itertools.combinations(ups, 2)]
        mean = sum(w * u for w, u in zip(ws, ups))
        kept = float(np.linalg.norm(mean) / sum(w * np.linalg.norm(u) for w, u in zip(ws, ups)))
        rows.append((n, len(ups), float(np.mean(cos)), kept, float(np.mean([np.linalg.norm(u) for u in ups]))))
    return rows


print("| run | round | boats | cos | kept | mean \\|update\\| |")
print("|---|---|---|---|---|---|")
for arg in sys.argv[1:]:
    run = Path(arg)
    name = f"{run.parent.name}/{run.name}"
    rows = drift(run)
    for n, b, cos, kept, norm in rows:
        print(f"| {name} | {n} | {b} | {cos:.3f} | {kept:.3f} | {norm:.3f} |")
    if rows:
        print(f"| {name} | mean | | {np.mean([r[2] for r in rows]):.3f} | {np.mean([r[3] for r in rows]):.3f} | {np.mean([r[4] for r in rows]):.3f} |")
