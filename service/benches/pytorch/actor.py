"""The Adv-TransAC actor rebuilt in PyTorch from Picket's safetensors weights:
the golden check of Picket's model and the side-by-side timing against it.

Reads what `cargo run --release -p policy --example golden` wrote (a paper-size
checkpoint per temporal mode and a golden episode JSON with the inputs and
Picket's outputs per tick), then:

1. builds the identical model (fusion encoder over six modalities with
   attention-pooled set encoders and modality attention, pre-norm temporal transformers in the checkpoint's
   mode, adversary token encoder, low-rank hypernetwork, action head) as
   torch modules whose parameter names are the safetensors names, loaded
   with strict=True;
2. rebuilds the padded, normalized inputs from the raw features and the
   manifest's statistics and checks them against Picket's;
3. runs the episode and checks its actions against Picket's to 1e-4
   (intermediate tensors are compared too, to locate a disagreement);
4. times the paper's full-window forward for the same swarm (4 escorts,
   window 16) with 1 and 2 torch threads under torch.inference_mode(), and
   the same tick for 1 / 4 / 16 / 64 / 256 swarms in one batch, and prints
   the tables with Picket's timings from the same run.

Run through run.sh beside this file.
"""

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import nn

MASKED = -1.0e9
LN_EPS = 1e-5
TOLERANCE = 1e-4


# ---------------------------------------------------------------- the model


def activation(name):
    return {"relu": nn.ReLU(), "gelu": nn.GELU()}[name]


class Mlp(nn.Module):
    """fc2(act(fc1(x)))."""

    def __init__(self, i, h, o, act):
        super().__init__()
        self.fc1 = nn.Linear(i, h)
        self.fc2 = nn.Linear(h, o)
        self.act = activation(act)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class SetEncoder(nn.Module):
    """Per-element MLP, attention pooling (a learned score per element,
    softmax over the real elements, the weighted sum; the mean under the
    `mean_pooling` ablation), plus the learned `empty` vector for empty sets."""

    def __init__(self, features, d, act, mean_pooling=False):
        super().__init__()
        self.element = Mlp(features, d, d, act)
        self.score = nn.Linear(d, 1)
        self.empty = nn.Parameter(torch.zeros(d))
        self.mean_pooling = mean_pooling

    def forward(self, features, mask):  # [N, S, F], [N, S] -> [N, d]
        h = self.element(features)
        count = mask.sum(1, keepdim=True)
        if self.mean_pooling:
            weight = mask / count.clamp(min=1.0)
        else:
            score = self.score(h).squeeze(-1) + (1.0 - mask) * MASKED
            weight = torch.softmax(score, -1) * mask
        pooled = (h * weight.unsqueeze(-1)).sum(1)
        return pooled + (count == 0).to(pooled.dtype) * self.empty.unsqueeze(0)


SETS = ("radar", "optical", "friendly", "threats")
MODALITIES = ("ego",) + SETS + ("tactical",)


class Fusion(nn.Module):
    """e_m = Enc_m(o_m) over ego, radar, optical, friendly, threats (the
    swarm's fused attacker picture) and tactical (the doctrine's picture);
    alpha = softmax(W [e_1..e_6] + b); z = sum_m alpha_m e_m."""

    def __init__(self, d, act, sizes, ablation):
        super().__init__()
        mean = ablation.get("mean_pooling", False)
        self.ego = Mlp(sizes["ego"], d, d, act)
        for m in SETS:
            setattr(self, m, SetEncoder(sizes[m], d, act, mean))
        self.tactical = Mlp(sizes["tactical"], d, d, act)
        self.no_tactics = ablation.get("no_tactics", False)
        self.attention = nn.Linear(len(MODALITIES) * d, len(MODALITIES))

    def forward(self, x):
        tactical = torch.zeros_like(x["tactical"]) if self.no_tactics else x["tactical"]
        e = torch.stack(
            [self.ego(x["ego"])] + [getattr(self, m)(*x[m]) for m in SETS] + [self.tactical(tactical)],
            1,
        )  # [N, M, d]
        n, m, d = e.shape
        alpha = torch.softmax(self.attention(e.reshape(n, m * d)), -1)
        return (e * alpha.unsqueeze(-1)).sum(1), alpha


class Attention(nn.Module):
    """Fused QKV split as reshape (B, T, 3, H, dh)."""

    def __init__(self, d, heads):
        super().__init__()
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.heads = heads

    def forward(self, x, bias):  # [B, T, d], bias broadcastable to [B, H, T, T]
        b, t, d = x.shape
        dh = d // self.heads
        qkv = self.qkv(x).reshape(b, t, 3, self.heads, dh).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        scores = q @ k.transpose(-1, -2) * (1.0 / math.sqrt(dh)) + bias
        ctx = torch.softmax(scores, -1) @ v  # [B, H, T, dh]
        return self.out(ctx.transpose(1, 2).reshape(b, t, d))


class EncoderLayer(nn.Module):
    """Pre-norm: x += attn(ln1(x)); x += ff(ln2(x))."""

    def __init__(self, d, heads, d_ff, act):
        super().__init__()
        self.ln1 = nn.LayerNorm(d, eps=LN_EPS)
        self.attn = Attention(d, heads)
        self.ln2 = nn.LayerNorm(d, eps=LN_EPS)
        self.ff = Mlp(d, d_ff, d, act)

    def forward(self, x, bias):
        x = x + self.attn(self.ln1(x), bias)
        return x + self.ff(self.ln2(x))


def key_bias(valid):  # [B, T] 0/1 -> [B, 1, 1, T]
    return ((valid - 1.0) * -MASKED).reshape(valid.shape[0], 1, 1, valid.shape[1])


class Temporal(nn.Module):
    """Full window: learned `pos` (newest token last), bidirectional.
    Streaming: causal sliding-window attention with ALiBi biases."""

    def __init__(self, cfg, mode, act):
        super().__init__()
        self.mode = mode
        self.window = cfg["window"]
        self.heads = cfg["heads"]
        d = cfg["d_model"]
        if mode == "full_window":
            self.pos = nn.Parameter(torch.zeros(cfg["window"], d))
        self.layers = nn.ModuleList(
            EncoderLayer(d, cfg["heads"], cfg["d_ff"], act) for _ in range(cfg["layers"])
        )
        self.norm = nn.LayerNorm(d, eps=LN_EPS)
        self.register_buffer(
            "slopes",
            torch.tensor([2.0 ** (-8.0 * (h + 1) / cfg["heads"]) for h in range(cfg["heads"])]),
            persistent=False,
        )

    def forward_window(self, x, valid):  # [B, T, d], T <= window
        t = x.shape[1]
        h = x + self.pos[self.window - t :]
        bias = key_bias(valid)
        for layer in self.layers:
            h = layer(h, bias)
        return self.norm(h)

    def banded_bias(self, t):  # [1, H, T, T]
        i = torch.arange(t).unsqueeze(1)
        j = torch.arange(t).unsqueeze(0)
        age = (i - j).to(torch.float32)
        inside = (j <= i) & (j > i - self.window)
        alibi = -self.slopes.reshape(-1, 1, 1) * age
        return torch.where(inside, alibi, torch.full_like(alibi, MASKED)).unsqueeze(0)

    def forward_banded(self, x, valid):
        bias = self.banded_bias(x.shape[1]) + key_bias(valid)
        h = x
        for layer in self.layers:
            h = layer(h, bias)
        return self.norm(h)


class HyperNet(nn.Module):
    """Output layout per head layer, in order: A [out, r], B [in, r], bias [out]."""

    def __init__(self, cfg):
        super().__init__()
        r = cfg["hyper_rank"]
        self.shapes = [(cfg["actor"]["d_model"], cfg["head_hidden"]), (cfg["head_hidden"], 4)]
        self.rank = r
        outputs = sum(r * (i + o) + o for i, o in self.shapes)
        self.mlp = Mlp(cfg["opponent"]["d_model"], cfg["hyper_hidden"], outputs, cfg["activation"])

    def forward(self, z_adv):  # [S, d_opp]
        out = self.mlp(z_adv)
        s, r, at, deltas = out.shape[0], self.rank, 0, []
        for i, o in self.shapes:
            a = out[:, at : at + o * r].reshape(s, o, r)
            at += o * r
            b = out[:, at : at + i * r].reshape(s, i, r)
            at += i * r
            bias = out[:, at : at + o]
            at += o
            deltas.append((a, b, bias))
        return deltas


def apply_delta(x, delta):  # x [N, in] -> (x B) A^T + bias, [N, out]
    a, b, bias = delta
    return (x.unsqueeze(1) @ b @ a.transpose(-1, -2)).squeeze(1) + bias


class Head(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.fc1 = nn.Linear(cfg["actor"]["d_model"], cfg["head_hidden"])
        self.fc2 = nn.Linear(cfg["head_hidden"], 4)
        self.act = activation(cfg["activation"])
        self.scale = cfg["hyper_scale"]

    def forward(self, h, deltas):  # [N, d], per-row deltas -> [N, 4]
        y1 = self.act(self.fc1(h) + self.scale * apply_delta(h, deltas[0]))
        return self.fc2(y1) + self.scale * apply_delta(y1, deltas[1])


class AdvTransAC(nn.Module):
    """Parameter names equal Picket's safetensors names."""

    def __init__(self, cfg, sizes):
        super().__init__()
        act, mode = cfg["activation"], cfg["temporal"]
        ablation = cfg.get("ablation", {})
        self.fusion = Fusion(cfg["actor"]["d_model"], act, sizes, ablation)
        self.actor = Temporal(cfg["actor"], mode, act)
        self.head = Head(cfg)
        self.opponent_tokens = SetEncoder(
            sizes["adversary"], cfg["opponent"]["d_model"], act, ablation.get("mean_pooling", False)
        )
        self.opponent = Temporal(cfg["opponent"], mode, act)
        self.hyper = HyperNet(cfg)

    def act(self, h, z_adv):  # one swarm: [E, d], [1, d_opp] -> head outputs [E, 4]
        deltas = [tuple(t.expand(h.shape[0], *t.shape[1:]) for t in d) for d in self.hyper(z_adv)]
        return self.head(h, deltas)


# ---------------------------------------------------------------- inputs


def tensor(x):
    return torch.tensor(x, dtype=torch.float32)


def pad_set(rows, stats, width):
    """Picket's SetBatch: pad to the longest row (at least 1), standardize real elements."""
    longest = max([len(r) for r in rows] + [1])
    feats = torch.zeros(len(rows), longest, width)
    mask = torch.zeros(len(rows), longest)
    mean, std = tensor(stats["mean"]), tensor(stats["std"])
    for i, row in enumerate(rows):
        if row:
            feats[i, : len(row)] = (tensor(row) - mean) / std
            mask[i, : len(row)] = 1.0
    return feats, mask


def own_inputs(step, norm, sizes):
    esc = step["raw"]["escorts"]
    fusion = {}
    for m in ("ego", "tactical"):
        fusion[m] = (tensor([e[m] for e in esc]) - tensor(norm[m]["mean"])) / tensor(norm[m]["std"])
    for m in SETS:
        fusion[m] = pad_set([e[m] for e in esc], norm[m], sizes[m])
    adversary = pad_set([step["raw"]["adversary"]], norm["adversary"], sizes["adversary"])
    return fusion, adversary


def picket_inputs(step):
    f = step["fusion_input"]
    fusion = {"ego": tensor(f["ego"]), "tactical": tensor(f["tactical"])}
    for m in SETS:
        fusion[m] = (tensor(f[m]["features"]), tensor(f[m]["mask"]))
    a = step["adversary_input"]
    return fusion, (tensor(a["features"]), tensor(a["mask"]))


def max_diff(a, b):
    return (a - b).abs().max().item()


# ---------------------------------------------------------------- the check


def check(golden_path):
    doc = json.loads(Path(golden_path).read_text())
    cfg, norm, mode = doc["config"], doc["normalization"], doc["temporal"]
    sizes = {m: len(norm[m]["mean"]) for m in MODALITIES + ("adversary",)}
    model = AdvTransAC(cfg, sizes)
    weights = load_file(str(Path(doc["checkpoint"]) / "weights.safetensors"))
    model.load_state_dict(weights, strict=True)
    model.eval()
    steps = doc["steps"]
    wa, wo = cfg["actor"]["window"], cfg["opponent"]["window"]
    diffs = {k: 0.0 for k in ("inputs", "fused", "alpha", "adversary_token", "hidden", "z_adv", "head", "actions")}
    with torch.inference_mode():
        zs, toks = [], []
        for step in steps:
            fusion, adversary = own_inputs(step, norm, sizes)
            pf, pa = picket_inputs(step)
            d = max(max_diff(fusion["ego"], pf["ego"]), max_diff(fusion["tactical"], pf["tactical"]))
            for m in SETS:
                assert fusion[m][0].shape == pf[m][0].shape, (m, fusion[m][0].shape, pf[m][0].shape)
                d = max(d, max_diff(fusion[m][0], pf[m][0]), max_diff(fusion[m][1], pf[m][1]))
            d = max(d, max_diff(adversary[0], pa[0]), max_diff(adversary[1], pa[1]))
            diffs["inputs"] = max(diffs["inputs"], d)
            z, alpha = model.fusion(fusion)
            tok = model.opponent_tokens(*adversary)
            diffs["fused"] = max(diffs["fused"], max_diff(z, tensor(step["fused"])))
            diffs["alpha"] = max(diffs["alpha"], max_diff(alpha, tensor(step["alpha"])))
            diffs["adversary_token"] = max(diffs["adversary_token"], max_diff(tok, tensor(step["adversary_token"])))
            zs.append(z)
            toks.append(tok)
        z_all = torch.stack(zs, 1)  # [E, T, d]
        tok_all = torch.stack(toks, 1)  # [1, T, d_opp]
        if mode == "streaming":
            actor_out = model.actor.forward_banded(z_all, torch.ones(z_all.shape[:2]))
            opp_out = model.opponent.forward_banded(tok_all, torch.ones(tok_all.shape[:2]))
        for i, step in enumerate(steps):
            na, no = min(i + 1, wa), min(i + 1, wo)
            if mode == "full_window":
                x = z_all[:, i + 1 - na : i + 1]
                h = model.actor.forward_window(x, torch.ones(x.shape[:2]))[:, -1]
                xo = tok_all[:, i + 1 - no : i + 1]
                z_adv = model.opponent.forward_window(xo, torch.ones(xo.shape[:2])).mean(1)
            else:
                h = actor_out[:, i]
                z_adv = opp_out[:, i + 1 - no : i + 1].mean(1)
            out = model.act(h, z_adv)
            actions = torch.tanh(out[:, :2])
            diffs["hidden"] = max(diffs["hidden"], max_diff(h, tensor(step["hidden"])))
            diffs["z_adv"] = max(diffs["z_adv"], max_diff(z_adv, tensor(step["z_adv"])))
            diffs["head"] = max(diffs["head"], max_diff(out, tensor(step["head"])))
            diffs["actions"] = max(diffs["actions"], max_diff(actions, tensor(step["actions"])))
    return doc, model, diffs


# ---------------------------------------------------------------- timing


SWARM_COUNTS = (1, 4, 16, 64, 256)


def time_us(fn, reps):
    for _ in range(max(3, reps // 10)):
        fn()
    us = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        us.append((time.perf_counter() - start) * 1e6)
    return statistics.median(us)


def torch_encoder(temporal):
    """The same full-window transformer as nn.TransformerEncoder (norm_first),
    so PyTorch's fused inference fast path is timed as well. The fused QKV
    layout (3, H, dh) is MultiheadAttention's in_proj layout."""
    first = temporal.layers[0]
    d = first.ln1.normalized_shape[0]
    layer = nn.TransformerEncoderLayer(
        d, temporal.heads, first.ff.fc1.out_features, dropout=0.0,
        activation="relu", batch_first=True, norm_first=True, layer_norm_eps=LN_EPS,
    )
    enc = nn.TransformerEncoder(layer, len(temporal.layers), norm=nn.LayerNorm(d, eps=LN_EPS), enable_nested_tensor=False)
    with torch.no_grad():
        for ours, theirs in zip(temporal.layers, enc.layers):
            theirs.self_attn.in_proj_weight.copy_(ours.attn.qkv.weight)
            theirs.self_attn.in_proj_bias.copy_(ours.attn.qkv.bias)
            theirs.self_attn.out_proj.weight.copy_(ours.attn.out.weight)
            theirs.self_attn.out_proj.bias.copy_(ours.attn.out.bias)
            theirs.linear1.load_state_dict(ours.ff.fc1.state_dict())
            theirs.linear2.load_state_dict(ours.ff.fc2.state_dict())
            theirs.norm1.load_state_dict(ours.ln1.state_dict())
            theirs.norm2.load_state_dict(ours.ln2.state_dict())
        enc.norm.load_state_dict(temporal.norm.state_dict())
    enc.eval()
    pos = temporal.pos
    return lambda x: enc(x + pos[temporal.window - x.shape[1] :])


def timings(doc, model, reps):
    """The full-window forward for the episode's last tick, window full."""
    cfg, norm = doc["config"], doc["normalization"]
    sizes = {m: len(norm[m]["mean"]) for m in MODALITIES + ("adversary",)}
    steps = doc["steps"]
    wa, wo = cfg["actor"]["window"], cfg["opponent"]["window"]
    out = {}
    with torch.inference_mode():
        zs = [model.fusion(own_inputs(s, norm, sizes)[0])[0] for s in steps]
        toks = [model.opponent_tokens(*own_inputs(s, norm, sizes)[1]) for s in steps]
        z_all, tok_all = torch.stack(zs, 1), torch.stack(toks, 1)
        x = z_all[:, -wa:].contiguous()  # [4, 16, 256]
        valid = torch.ones(x.shape[:2])
        fast = torch_encoder(model.actor)
        fast_diff = max_diff(fast(x)[:, -1], model.actor.forward_window(x, valid)[:, -1])
        fusion_in, adversary_in = own_inputs(steps[-1], norm, sizes)
        z_prev, tok_prev = z_all[:, -wa:-1].contiguous(), tok_all[:, -wo:-1].contiguous()
        valid_o = torch.ones(1, wo)

        def tick():
            z, _ = model.fusion(fusion_in)
            h = model.actor.forward_window(torch.cat([z_prev, z.unsqueeze(1)], 1), valid)[:, -1]
            tok = model.opponent_tokens(*adversary_in)
            o = model.opponent.forward_window(torch.cat([tok_prev, tok.unsqueeze(1)], 1), valid_o)
            return model.act(h, o.mean(1))

        def tick_n(n):
            """The same tick for n swarms in one batch (swarm-major rows)."""
            tile = lambda t: t.repeat(n, *([1] * (t.dim() - 1)))
            f_n = {m: tuple(tile(t) for t in v) if isinstance(v, tuple) else tile(v) for m, v in fusion_in.items()}
            a_n = tuple(tile(t) for t in adversary_in)
            zp, tp = tile(z_prev), tile(tok_prev)
            v_a, v_o = torch.ones(zp.shape[0], wa), torch.ones(n, wo)
            escorts = z_prev.shape[0]

            def run():
                z, _ = model.fusion(f_n)
                h = model.actor.forward_window(torch.cat([zp, z.unsqueeze(1)], 1), v_a)[:, -1]
                tok = model.opponent_tokens(*a_n)
                o = model.opponent.forward_window(torch.cat([tp, tok.unsqueeze(1)], 1), v_o).mean(1)
                deltas = [tuple(t.repeat_interleave(escorts, 0) for t in d) for d in model.hyper(o)]
                return model.head(h, deltas)

            if n == 1:
                assert max_diff(run(), tick()) < 1e-5
            return run

        for threads in (1, 2):
            torch.set_num_threads(threads)
            out[threads] = {
                "actor_window": time_us(lambda: model.actor.forward_window(x, valid), reps),
                "actor_window_fastpath": time_us(lambda: fast(x), reps),
                "tick_forward": time_us(tick, reps),
            }
            for n in SWARM_COUNTS:
                out[threads][f"tick_forward_x{n}"] = time_us(tick_n(n), max(20, reps // n))
    return out, fast_diff


# ---------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--golden", nargs="+", required=True, help="golden-*.json files to check (Picket at 1 thread)")
    ap.add_argument("--picket-2t", help="golden-full_window.json written with 2 candle threads (timings only)")
    ap.add_argument("--reps", type=int, default=300)
    args = ap.parse_args()

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads available by default")
    failed = False
    full = None
    for path in args.golden:
        doc, model, diffs = check(path)
        mode = doc["temporal"]
        line = ", ".join(f"{k} {v:.2e}" for k, v in diffs.items())
        ok = diffs["actions"] <= TOLERANCE
        print(f"{mode:11} max abs diff vs Picket over {doc['ticks']} ticks x {doc['escorts']} escorts: {line}")
        print(f"{mode:11} actions {'OK' if ok else 'FAIL'} (tolerance {TOLERANCE:g})")
        failed |= not ok
        if mode == "full_window":
            full = (doc, model)
    if failed:
        print("GOLDEN CHECK FAILED: PyTorch and Picket disagree beyond the tolerance", file=sys.stderr)
        return 1
    if full is None:
        print("no full-window golden file: nothing to time")
        return 0

    doc, model = full
    torch_t, fast_diff = timings(doc, model, args.reps)
    print(f"nn.TransformerEncoder (fast path) vs this actor on the timed window: max abs diff {fast_diff:.2e}")
    picket = {1: doc["timing_us"]}
    if args.picket_2t:
        picket[2] = json.loads(Path(args.picket_2t).read_text())["timing_us"]
    stream = {}
    for path in args.golden:
        d = json.loads(Path(path).read_text())
        if d["temporal"] == "streaming":
            stream[1] = d["timing_us"]["act_batch_warm"]["median"]
    if args.picket_2t:
        p2s = Path(args.picket_2t).with_name("golden-streaming.json")
        if p2s.exists():
            stream[2] = json.loads(p2s.read_text())["timing_us"]["act_batch_warm"]["median"]

    print()
    print(f"Full-window forward, paper size, 4 escorts, actor window {doc['config']['actor']['window']},"
          f" opponent window {doc['config']['opponent']['window']}; median us over {args.reps} reps")
    print(f"{'what':58} {'thr':>3} {'PyTorch':>9} {'Picket':>9} {'PyT/Picket':>10}")
    rows = [
        ("actor transformer [4,16,256] (same ops)", "actor_window", "actor_window"),
        ("actor transformer, PyTorch nn.TransformerEncoder", "actor_window_fastpath", "actor_window"),
        ("whole tick: fusion+actor+opponent+hyper+head", "tick_forward", "tick_forward"),
    ]
    for threads in (1, 2):
        for label, tk, pk in rows:
            pt = torch_t[threads][tk]
            pc = picket.get(threads, {}).get(pk, {}).get("median")
            ratio = f"{pt / pc:10.2f}" if pc else f"{'-':>10}"
            pcs = f"{pc:9.0f}" if pc else f"{'-':>9}"
            print(f"{label:58} {threads:>3} {pt:9.0f} {pcs} {ratio}")
        pc = picket.get(threads, {}).get("act_batch_warm", {}).get("median")
        if pc:
            print(f"{'Picket act_batch, full-window, warm (serving path)':58} {threads:>3} {'':>9} {pc:9.0f}"
                  f" {torch_t[threads]['tick_forward'] / pc:10.2f}")
        if threads in stream:
            pc = stream[threads]
            print(f"{'Picket act_batch, streaming, warm (serving path)':58} {threads:>3} {'':>9} {pc:9.0f}"
                  f" {torch_t[threads]['tick_forward'] / pc:10.2f}")
    print("PyT/Picket > 1: Picket faster. Serving-path rows compare PyTorch's whole full-window tick.")

    streaming = next((json.loads(Path(p).read_text()) for p in args.golden
                      if json.loads(Path(p).read_text())["temporal"] == "streaming"), None)
    if streaming is None:
        return 0
    print()
    print("Fleet sizes: n swarms of 4 escorts in one batch, medians in ms. PyTorch: the whole full-window")
    print("tick (eager, inference_mode); Picket: act_batch on warm streaming swarms (the packed path, one")
    print("thread, observing the tick included), as one engine worker runs a batch.")
    print(f"{'swarms':>6} {'PyTorch 1 thr':>13} {'PyTorch 2 thr':>13} {'Picket':>9} {'PyT1/Picket':>11}"
          f" {'PyT2/Picket':>11} {'Picket swarm-ticks/s':>20}")
    for n in SWARM_COUNTS:
        pc = streaming["timing_us"].get(f"act_batch_warm_x{n}", {}).get("median")
        p1, p2 = torch_t[1][f"tick_forward_x{n}"], torch_t[2][f"tick_forward_x{n}"]
        if pc:
            print(f"{n:>6} {p1 / 1e3:13.2f} {p2 / 1e3:13.2f} {pc / 1e3:9.2f} {p1 / pc:11.2f} {p2 / pc:11.2f}"
                  f" {n / (pc / 1e6):20.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
