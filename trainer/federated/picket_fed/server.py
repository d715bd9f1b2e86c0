"""The shore's ServerApp: rounds of federated training over the boats.

Each round: wait for the boats to join (`boats`, up to `join-wait-s`), send
the weights with the round's settings to the boats Flower's own FedAvg (or
FedProx when `proximal-mu` > 0, which sends the boats its mu) samples:
whole, or to a boat that learned from the last round's weights only the
change since, encoded as `down-compression` says. What the boats are sent
(the broadcast) moves towards the global weights by that encoded change
each round, so what one round's encoding leaves out goes in a later one
(error feedback on the shore's side); the boats learn from it, and the new
global weights are the broadcast plus the boats' mean update. Take the
replies
within `round-timeout-s`, refuse what cannot be applied
(an error reply, a stale round, an update of the wrong shape or encoding,
a value that is not finite; the reason logged, the round goes on without
it), and when at least `min-train-nodes` updates were accepted apply their
example-weighted mean to the global weights. The round is then written as
one directory, atomically (`rounds/round-RRRR/`: `global.npz`, the servable
checkpoint `trainer import-weights` makes of it, its evaluation on fixed
seeds by `trainer eval`, and `round.json`), and its checkpoint is pushed
into a running picket-service (`picket-service admin upload`) when
`push-admin` names one and the evaluation is no worse than the last pushed.

A restarted run (after the SuperLink or this ServerApp died) starts from
the newest round directory: no round's aggregate is lost (it was written
before the next round began) or applied twice (a round is applied only as
the step from its predecessor's directory to its own). Boats asked a round
they have done already send their stored update again."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MessageType, RecordDict
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg, FedProx

from picket_fed import codec

app = ServerApp()


def say(*parts) -> None:
    print("picket-fed:", *parts, flush=True)


def relay_totals(relay_dir: str) -> dict[str, dict[str, int]]:
    """Bytes each boat's relay has forwarded so far, by boat."""
    out: dict[str, dict[str, int]] = {}
    if not relay_dir:
        return out
    for p in sorted(Path(relay_dir).glob("*.json")):
        try:
            s = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        out[str(s["boat"])] = {"up": int(s["up"]), "down": int(s["down"])}
    return out


def latest_round(rounds: Path) -> int | None:
    done = [int(p.name.split("-")[1]) for p in rounds.glob("round-*") if (p / "round.json").exists()]
    return max(done) if done else None


def load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k].astype(np.float32) for k in z.files}


def evaluate(cfg, checkpoint: Path, out: Path) -> dict | None:
    """Pooled win rate of the checkpoint over every opponent (`trainer eval`)."""
    episodes = int(cfg["eval-episodes"])
    if episodes <= 0:
        return None
    subprocess.run(
        [
            str(cfg["trainer"]), "eval", "--checkpoint", str(checkpoint), "--episodes", str(episodes),
            "--seed", str(cfg["eval-seed"]), "--controllers", "policy", "--scenario", str(cfg["eval-scenario"]),
            "--json", str(out),
        ],
        check=True, stdout=subprocess.DEVNULL,
    )
    cells = [c for c in json.loads(out.read_text())["cells"] if c["opponent"] != "overall"]
    n = sum(c["metrics"]["episodes"] for c in cells)
    wins = sum(c["metrics"]["win_rate"]["value"] * c["metrics"]["episodes"] for c in cells)
    return {"win_rate": wins / n, "episodes": n,
            "by_opponent": {c["opponent"]: c["metrics"]["win_rate"]["value"] for c in cells}}


def write_round(cfg, rounds: Path, rnd: int, weights: dict[str, np.ndarray], broadcast: np.ndarray,
                record: dict) -> Path:
    """The round's directory, written whole and renamed into place: the
    global weights, what the boats were sent (`broadcast.npz`, flat), the
    checkpoint, its evaluation and the round's record."""
    final = rounds / f"round-{rnd:04d}"
    tmp = rounds / f".round-{rnd:04d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    np.savez(tmp / "global.npz", **weights)
    np.savez(tmp / "broadcast.npz", flat=broadcast)
    subprocess.run(
        [
            str(cfg["trainer"]), "import-weights", "--like", str(cfg["init"]), "--weights", str(tmp / "global.npz"),
            "--version", f"{cfg['version-prefix']}-r{rnd:04d}", "--step", str(record["boat_updates"]),
            "--out", str(tmp / "checkpoint"),
        ],
        check=True, stdout=subprocess.DEVNULL,
    )
    record["eval"] = evaluate(cfg, tmp / "checkpoint", tmp / "eval.json")
    (tmp / "round.json").write_text(json.dumps(record, indent=2))
    os.replace(tmp, final)
    return final


def push(cfg, checkpoint: Path) -> str | None:
    if not str(cfg["push-admin"]):
        return None
    r = subprocess.run(
        [str(cfg["picket-service"]), "admin", "--server", str(cfg["push-admin"]), "upload", str(checkpoint)],
        capture_output=True, text=True,
    )
    if r.returncode != 0:
        say("push failed:", r.stderr.strip()[-400:])
        return None
    say("pushed:", r.stdout.strip())
    return r.stdout.strip()


def messages_for(strategy, grid, rnd: int, config: dict, whole: dict, delta: dict | None,
                 holders: set[int], ttl: float) -> list[Message]:
    """The round's train messages: Flower's sampling (FedAvg's or FedProx's
    `configure_train`), then per boat the whole weights, or only the delta
    on the last round's to a boat that holds them. Each lives as long as
    the round waits (`ttl`): a boat whose link comes back later is not
    handed a round that is over."""
    sampled = strategy.configure_train(rnd, ArrayRecord({"flat": Array(whole["flat"])}),
                                       ConfigRecord(config), grid)
    out = []
    for m in sampled:
        node = m.metadata.dst_node_id
        if delta is not None and node in holders:
            content = RecordDict({
                "arrays": ArrayRecord({k: Array(v) for k, v in delta.items()}),
                "config": ConfigRecord({**config, "server-round": rnd, "base-round": rnd - 1}),
            })
        else:
            content = m.content
        out.append(Message(content, dst_node_id=node, message_type=MessageType.TRAIN, ttl=ttl))
    return out


@app.main()
def main(grid: Grid, context: Context) -> None:
    cfg = context.run_config
    work = Path(str(cfg["work-dir"]))
    rounds = work / "rounds"
    rounds.mkdir(parents=True, exist_ok=True)
    history = work / "rounds.jsonl"
    last = latest_round(rounds)
    if last is None:
        (rounds / ".initial.npz").unlink(missing_ok=True)
        subprocess.run(
            [str(cfg["trainer"]), "export-weights", "--checkpoint", str(cfg["init"]), "--out", str(rounds / ".initial.npz")],
            check=True, stdout=subprocess.DEVNULL,
        )
        weights = load_npz(rounds / ".initial.npz")
        record = {"round": 0, "boat_updates": 0, "accepted": [], "refused": []}
        write_round(cfg, rounds, 0, weights, codec.flatten(weights), record)
        last = 0
        say("round 0: the initial checkpoint", cfg["init"], "eval", record["eval"])
    else:
        say(f"resuming after round {last} ({rounds / f'round-{last:04d}'})")
    here = rounds / f"round-{last:04d}"
    weights = load_npz(here / "global.npz")
    # What the boats were sent last (the weights they learned from), flat.
    with np.load(here / "broadcast.npz") as z:
        broadcast = z["flat"].astype(np.float32)
    state = json.loads((here / "round.json").read_text())
    best_pushed = state.get("best_pushed", -1.0)
    # Nodes that learned from the last round's broadcast (none after a restart).
    holders: set[int] = set()
    mu = float(cfg["proximal-mu"])
    kind = FedProx if mu > 0 else FedAvg
    extra = {"proximal_mu": mu} if mu > 0 else {}
    strategy = kind(
        fraction_train=1.0, fraction_evaluate=0.0, min_train_nodes=int(cfg["min-train-nodes"]),
        min_available_nodes=int(cfg["min-train-nodes"]), **extra,
    )
    k = int(cfg["local-updates"])
    down = str(cfg["down-compression"])
    for rnd in range(last + 1, int(cfg["num-rounds"]) + 1):
        deadline = time.time() + float(cfg["join-wait-s"])
        while len(list(grid.get_node_ids())) < int(cfg["boats"]) and time.time() < deadline:
            time.sleep(0.5)
        t0 = time.time()
        before = relay_totals(str(cfg["relay-dir"]))
        target = codec.flatten(weights)
        if down == "none":
            delta, broadcast = None, target
        else:
            delta = codec.encode(down, target - broadcast, weights)
            broadcast = broadcast + codec.decode(delta, weights)
        config = {"local-updates": k, "compression": str(cfg["compression"]), "proximal-mu": mu}
        messages = messages_for(strategy, grid, rnd, config, {"flat": broadcast}, delta, holders,
                                float(cfg["round-timeout-s"]))
        sent = [{"node": m.metadata.dst_node_id,
                 "kind": "delta" if "base-round" in m.content["config"] else "whole",
                 "payload_bytes": sum(int(m.content["arrays"][key].numpy().nbytes)
                                      for key in m.content["arrays"].keys())}
                for m in messages]
        sent_delta = sum(1 for x in sent if x["kind"] == "delta")
        say(f"round {rnd}: asked {len(messages)} boats ({sent_delta} sent a delta)")
        (work / "current-round").write_text(str(rnd))
        replies = list(grid.send_and_receive(messages, timeout=float(cfg["round-timeout-s"])))
        accepted, refused = [], []
        for m in replies:
            node = m.metadata.src_node_id
            if m.has_error():
                refused.append({"node": node, "reason": f"error reply: {m.error.reason}"})
                continue
            boat = str(m.content["boat"]["boat"]) if "boat" in m.content else "?"
            metrics = m.content["metrics"]
            try:
                arrays = m.content["arrays"]
                n, update = codec.judge(dict(metrics), {key: arrays[key].numpy() for key in arrays.keys()},
                                        rnd, weights)
            except (codec.Refused, KeyError) as e:
                refused.append({"node": node, "boat": boat, "reason": str(e)})
                continue
            accepted.append({"node": node, "boat": boat, "examples": n, "update": update,
                             "payload_bytes": int(metrics["payload-bytes"]),
                             "total_updates": int(metrics["total-updates"])})
        for r in refused:
            say(f"round {rnd}: refused the update of node {r['node']}: {r['reason']}")
        after = relay_totals(str(cfg["relay-dir"]))
        wire = {b: {d: after[b][d] - before.get(b, {}).get(d, 0) for d in ("up", "down")} for b in after}
        applied = len(accepted) >= int(cfg["min-train-nodes"])
        if applied:
            total = sum(a["examples"] for a in accepted)
            mean = sum(a["update"] * (a["examples"] / total) for a in accepted)
            # The boats learned from the broadcast; the new global weights
            # are it plus their example-weighted mean update.
            weights = codec.unflatten(broadcast + mean.astype(np.float32), weights)
            holders = {a["node"] for a in accepted}
        else:
            say(f"round {rnd}: {len(accepted)} updates accepted, fewer than min-train-nodes; the global weights stay")
            holders = set()
        record = {
            "round": rnd, "applied": applied, "asked": len(messages), "sent": sent,
            "accepted": [{k2: v for k2, v in a.items() if k2 != "update"} for a in accepted],
            "refused": refused, "wire_bytes": wire, "seconds": time.time() - t0,
            "boat_updates": state.get("boat_updates", 0) + (k if applied else 0),
            "compression": str(cfg["compression"]), "down_compression": down, "local_updates": k,
            "proximal_mu": mu, "best_pushed": best_pushed,
        }
        final = write_round(cfg, rounds, rnd, weights, broadcast, record)
        ev = record["eval"]
        if ev is not None and ev["win_rate"] >= best_pushed and push(cfg, final / "checkpoint"):
            best_pushed = ev["win_rate"]
            record["pushed"] = True
            record["best_pushed"] = best_pushed
            (final / "round.json").write_text(json.dumps(record, indent=2))
        with history.open("a") as f:
            f.write(json.dumps(record) + "\n")
        state = record
        say(f"round {rnd}: accepted {len(accepted)}, refused {len(refused)}, applied {applied}, "
            f"eval {None if ev is None else round(ev['win_rate'], 4)}, wire {wire}, {record['seconds']:.1f} s")
    say("done")
