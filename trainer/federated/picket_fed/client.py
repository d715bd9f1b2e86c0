"""The boat's ClientApp: a thin bridge, no learning in Python. Each train
message's global weights go to a file in the boat's exchange directory; the
round is asked of the boat's learner (`trainer edge`) over its Unix socket,
one JSON line each way; the update file's arrays go back with the boat's
example count (FedAvg's weight) and what the round measured.

The SuperNode's node config says where the boat is:
`boat` (its name), `socket` (the learner's socket), `exchange` (a directory
for the round's files; each update sent is kept there as
`update-RRRR.npz` with `reply-RRRR.json`, what the test checks the
aggregate against), and `keep-rounds` (how many rounds' files the
exchange directory keeps, 8 unless set: older ones are removed after each
round, so a long run does not fill the boat's disk)."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

app = ClientApp()


def ask(path: str, request: dict, timeout: float | None = None) -> dict:
    """One request line to the learner's socket, one reply line back."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(path)
        s.sendall((json.dumps(request) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                raise ConnectionError(f"the boat's learner at {path} closed the socket without a reply")
            buf += chunk
    return json.loads(buf)


KEEP_ROUNDS = 8


def prune(exchange: Path, newest: int, keep: int) -> list[Path]:
    """Removes the exchange files (`update-RRRR.npz`, `reply-RRRR.json`,
    `global-RRRR.npz`) of rounds before the newest `keep` (up to round
    `newest`); returns what it removed."""
    removed = []
    for path in sorted(exchange.glob("*-[0-9][0-9][0-9][0-9].*")):
        stem, _, rnd = path.stem.rpartition("-")
        if stem in ("update", "reply", "global") and rnd.isdigit() and int(rnd) <= newest - keep:
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


@app.train()
def train(msg: Message, context: Context) -> Message:
    node = context.node_config
    config = msg.content["config"]
    rnd = int(config["server-round"])
    exchange = Path(str(node["exchange"]))
    exchange.mkdir(parents=True, exist_ok=True)
    arrays = msg.content["arrays"]
    # The whole weights (`flat`), or a delta on the round `base-round`'s.
    base = int(config.get("base-round", 0))
    global_path = exchange / f"global-{rnd:04d}.npz"
    np.savez(global_path, **{k: arrays[k].numpy() for k in arrays.keys()})
    update_path = exchange / f"update-{rnd:04d}.npz"
    reply = ask(
        str(node["socket"]),
        {
            "round": rnd,
            "global": str(global_path),
            "base_round": base if base > 0 else None,
            "out": str(update_path),
            "updates": int(config["local-updates"]),
            "compression": str(config["compression"]),
            "proximal_mu": float(config.get("proximal-mu", 0.0)),
        },
    )
    global_path.unlink(missing_ok=True)
    if not reply.get("ok"):
        # Flower turns this into an error reply the shore logs.
        raise RuntimeError(f"boat {node.get('boat')}: {reply.get('error')}")
    (exchange / f"reply-{rnd:04d}.json").write_text(json.dumps(reply))
    prune(exchange, rnd, max(1, int(node.get("keep-rounds", KEEP_ROUNDS))))
    with np.load(update_path) as u:
        update = ArrayRecord({k: Array(u[k]) for k in u.files})
    metrics = MetricRecord(
        {
            "num-examples": int(reply["examples"]),
            "round": rnd,
            "updates": int(reply["updates"]),
            "total-updates": int(reply["total_updates"]),
            "payload-bytes": int(reply["payload_bytes"]),
            "update-norm": float(reply["update_norm"]),
            "seconds": float(reply["seconds"]),
        }
    )
    info = ConfigRecord({"boat": str(node.get("boat", "")), "compression": str(reply["compression"])})
    return Message(RecordDict({"arrays": update, "metrics": metrics, "boat": info}), reply_to=msg)
