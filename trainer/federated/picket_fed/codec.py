"""The shore's half of `trainer/src/edge/codec.rs`: a boat's update arrives
as a few named arrays in the flat layout of the policy's tensors (sorted by
name); decode them back into one flat float32 vector, refusing anything
that does not fit the layout."""

from __future__ import annotations

import numpy as np


class Refused(ValueError):
    """An update the shore will not apply, with the reason."""


def layout(weights: dict[str, np.ndarray]) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes in the boats' order (sorted by name)."""
    return [(name, tuple(weights[name].shape)) for name in sorted(weights)]


def flatten(weights: dict[str, np.ndarray]) -> np.ndarray:
    """The weights as one float32 vector in layout order."""
    return np.concatenate(
        [weights[name].astype(np.float32).ravel() for name, _ in layout(weights)]
    )


def unflatten(flat: np.ndarray, like: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A flat vector back into tensors shaped as `like`'s."""
    out, at = {}, 0
    for name, shape in layout(like):
        n = int(np.prod(shape))
        out[name] = flat[at : at + n].reshape(shape).astype(np.float32)
        at += n
    return out


def sizes(like: dict[str, np.ndarray]) -> list[int]:
    return [int(np.prod(shape)) for _, shape in layout(like)]


def encode(compression: str, v: np.ndarray, like: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """`v` (flat) encoded as `trainer/src/edge/codec.rs` encodes a boat's
    update: the shore sends a boat that holds the last round's weights only
    what changed since, encoded the same way."""
    v = v.astype(np.float32)
    if compression == "none":
        return {"delta": v}
    if compression == "int8":
        per = sizes(like)
        q = np.empty(v.size, dtype=np.uint8)
        scale = np.empty(len(per), dtype=np.float32)
        at = 0
        for j, n in enumerate(per):
            part = v[at : at + n]
            s = np.float32(np.abs(part).max() / 127.0) if n else np.float32(0.0)
            scale[j] = s
            levels = np.clip(np.round(part / s), -127, 127) if s > 0 else np.zeros(n)
            q[at : at + n] = (levels + 128).astype(np.uint8)
            at += n
        return {"q": q, "scale": scale}
    if compression.startswith("topk:"):
        fraction = float(compression[5:])
        if not 0 < fraction <= 1:
            raise ValueError(f"{compression}: the fraction must be in (0, 1]")
        k = min(max(int(np.ceil(v.size * fraction)), 1), v.size)
        idx = np.sort(np.argpartition(-np.abs(v), k - 1)[:k]).astype(np.uint32)
        return {"idx": idx, "val": v[idx.astype(np.int64)]}
    raise ValueError(f"unknown compression {compression!r}: none, int8 or topk:FRACTION")


def decode(arrays: dict[str, np.ndarray], like: dict[str, np.ndarray]) -> np.ndarray:
    """The flat update an encoded reply holds (`delta`; `q` + `scale`;
    `idx` + `val`), for a global shaped as `like`."""
    per = sizes(like)
    n = sum(per)
    keys = set(arrays)
    if keys == {"delta"}:
        d = np.asarray(arrays["delta"])
        if d.dtype != np.float32 or d.shape != (n,):
            raise Refused(f"delta is {d.dtype}{list(d.shape)}, the layout needs float32[{n}]")
        out = d.astype(np.float32)
    elif keys == {"q", "scale"}:
        q, scale = np.asarray(arrays["q"]), np.asarray(arrays["scale"])
        if q.dtype != np.uint8 or q.shape != (n,):
            raise Refused(f"q is {q.dtype}{list(q.shape)}, the layout needs uint8[{n}]")
        if scale.dtype != np.float32 or scale.shape != (len(per),):
            raise Refused(f"scale is {scale.dtype}{list(scale.shape)}, the layout needs float32[{len(per)}]")
        out = (q.astype(np.float32) - 128.0) * np.repeat(scale, per)
    elif keys == {"idx", "val"}:
        idx, val = np.asarray(arrays["idx"]), np.asarray(arrays["val"])
        if idx.dtype != np.uint32 or val.dtype != np.float32 or idx.shape != val.shape or idx.ndim != 1:
            raise Refused(f"idx {idx.dtype}{list(idx.shape)} and val {val.dtype}{list(val.shape)} are not uint32[k] and float32[k]")
        if idx.size and int(idx.max()) >= n:
            raise Refused(f"index {int(idx.max())} is past the layout's {n} entries")
        out = np.zeros(n, dtype=np.float32)
        out[idx.astype(np.int64)] = val
    else:
        raise Refused(f"arrays {sorted(keys)} are no known encoding (delta; q, scale; idx, val)")
    if not np.all(np.isfinite(out)):
        raise Refused("the update holds a value that is not finite")
    return out


def judge(metrics: dict, arrays: dict[str, np.ndarray], rnd: int, like: dict[str, np.ndarray]) -> tuple[int, np.ndarray]:
    """A boat's reply to round `rnd` as (example count, flat update), or
    `Refused` with the reason: a reply of another round (stale), no
    positive example count, an update that does not fit the layout of
    `like` (another architecture, another shape), an unknown encoding, a
    value that is not finite."""
    try:
        got = int(metrics["round"])
        n = int(metrics["num-examples"])
    except (KeyError, TypeError, ValueError) as e:
        raise Refused(f"the reply's metrics lack round or num-examples ({e})") from e
    if got != rnd:
        raise Refused(f"stale: an update of round {got} in round {rnd}")
    if n <= 0:
        raise Refused(f"num-examples {n} is not a positive count")
    return n, decode(arrays, like)
