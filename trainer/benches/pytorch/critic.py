"""The PyTorch twin of trainer/benches/critic_step.rs: the same critic update
steps with the same shapes, timed the same way (forward, squared-error loss,
backward, one Adam step; median of N steps after warm-up).

(a) the CPU preset's twin centralized critics (GAT over 4 escort nodes and up
    to 6 attacker nodes per tick, a 1-layer d64 causal ALiBi transformer with
    window 8 over 8 segments of 47 ticks, Q head 72 -> 128 -> 1, ReLU), with
    target critics for the bootstrap value, as `Learner::update` does it;
(b) a 2-layer d128 4-head causal transformer (pre-norm, FF 512) over 56
    tokens at batch 256 with a Q head 136 -> 256 -> 1, GELU (erf) or ReLU.

Inputs are synthetic, seeded, of the real shapes. Layer norm, softmax and
GELU are PyTorch's own kernels (what a PyTorch user would write). Run through
run.sh beside this file; it prints one row per step in the bench's table
format.
"""

import argparse
import math
import statistics
import time

import torch
from torch import nn

MASKED = -1.0e9


def act(name):
    return {"relu": nn.ReLU(), "gelu": nn.GELU()}[name]


class Mlp(nn.Module):
    def __init__(self, i, h, o, a):
        super().__init__()
        self.fc1, self.fc2, self.act = nn.Linear(i, h), nn.Linear(h, o), act(a)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class EncoderLayer(nn.Module):
    """Pre-norm: x += attn(ln1(x)); x += ff(ln2(x)), fused QKV, additive bias."""

    def __init__(self, d, heads, ff, a):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.out = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.ff = Mlp(d, ff, d, a)
        self.heads = heads

    def forward(self, x, bias):
        b, t, d = x.shape
        h, dh = self.heads, d // self.heads
        qkv = self.qkv(self.ln1(x)).reshape(b, t, 3, h, dh).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        scores = q @ k.transpose(-1, -2) / math.sqrt(dh) + bias
        ctx = (scores.softmax(-1) @ v).transpose(1, 2).reshape(b, t, d)
        x = x + self.out(ctx)
        return x + self.ff(self.ln2(x))


class Gat(nn.Module):
    """h' = h + elu(sum_j alpha_ij W h_j), masked softmax over valid nodes."""

    def __init__(self, d, heads):
        super().__init__()
        dh = d // heads
        self.w = nn.Linear(d, d)
        bound = 1 / math.sqrt(dh)
        self.a_src = nn.Parameter(torch.empty(heads, dh).uniform_(-bound, bound))
        self.a_dst = nn.Parameter(torch.empty(heads, dh).uniform_(-bound, bound))
        self.heads = heads

    def forward(self, x, mask):
        g, n, d = x.shape
        h, dh = self.heads, d // self.heads
        wh = self.w(x).reshape(g, n, h, dh).transpose(1, 2)  # [G, H, n, dh]
        src = (wh * self.a_src.reshape(1, h, 1, dh)).sum(-1)
        dst = (wh * self.a_dst.reshape(1, h, 1, dh)).sum(-1)
        scores = nn.functional.leaky_relu(dst.unsqueeze(3) + src.unsqueeze(2), 0.2)
        bias = ((mask - 1.0) * -MASKED).reshape(g, 1, 1, n)
        alpha = (scores + bias).softmax(-1)
        out = (alpha @ wh).transpose(1, 2).reshape(g, n, d)
        return x + nn.functional.elu(out)


def alibi_bias(heads, t, window):
    slopes = [2 ** (-8 * (h + 1) / heads) for h in range(heads)]
    bias = torch.full((1, heads, t, t), MASKED)
    for h, s in enumerate(slopes):
        for i in range(t):
            for j in range(max(0, i + 1 - window), i + 1):
                bias[0, h, i, j] = -s * (i - j)
    return bias


class PresetCritic(nn.Module):
    """trainer::critic::Critic at the cpu preset."""

    def __init__(self, d_actor=64, d=64, escorts=4, adv=7, heads=4, ff=128, window=8, q_hidden=128):
        super().__init__()
        self.escort_in = nn.Linear(d_actor, d)
        self.attacker_in = Mlp(adv, d, d, "relu")
        self.gat = nn.ModuleList([Gat(d, heads)])
        self.layers = nn.ModuleList([EncoderLayer(d, heads, ff, "relu")])
        self.norm = nn.LayerNorm(d)
        self.q = Mlp(d + 2 * escorts, q_hidden, 1, "relu")
        self.heads, self.window = heads, window

    def state(self, hidden, att_features, att_mask, valid, band):
        b, e, t, _ = hidden.shape
        esc = self.escort_in(hidden.transpose(1, 2)).reshape(b * t, e, -1)
        nodes = torch.cat([esc, self.attacker_in(att_features)], 1)
        mask = torch.cat([torch.ones(b * t, e), att_mask], 1)
        for layer in self.gat:
            nodes = layer(nodes, mask)
        pooled = (nodes * mask.unsqueeze(-1)).sum(1) / mask.sum(1, keepdim=True)
        h = pooled.reshape(b, t, -1)
        bias = band + ((valid - 1.0) * -MASKED).reshape(b, 1, 1, t)
        for layer in self.layers:
            h = layer(h, bias)
        return self.norm(h)

    def qv(self, s, a):
        return self.q(torch.cat([s, a], -1)).squeeze(-1)


def preset_step(gen):
    b, e, t, d_actor, max_att, loss_ticks = 8, 4, 47, 64, 6, 32
    critics = [PresetCritic() for _ in range(2)]
    targets = [PresetCritic() for _ in range(2)]
    for c, tg in zip(critics, targets):
        tg.load_state_dict(c.state_dict())
        tg.requires_grad_(False)
    opt = torch.optim.Adam([p for c in critics for p in c.parameters()], lr=3e-4)
    lens = [t - 9 * (i + 1) if i < 2 else t for i in range(b)]
    valid = torch.zeros(b, t)
    loss_mask = torch.zeros(b, t)
    for i, n in enumerate(lens):
        valid[i, t - n:] = 1
        loss_mask[i, t - min(loss_ticks, n - 1) - 1 : t - 1] = 1
    count = loss_mask.sum()
    counts = torch.randint(1, max_att + 1, (b * t,), generator=gen)
    att_mask = (torch.arange(max_att).unsqueeze(0) < counts.unsqueeze(1)).float()
    att = (torch.rand(b * t, max_att, 7, generator=gen) * 2 - 1) * att_mask.unsqueeze(-1)
    hidden = torch.rand(b, e, t, d_actor, generator=gen) * 2 - 1
    actions = torch.rand(b, t, 2 * e, generator=gen) * 2 - 1
    next_actions = torch.rand(b, t, 2 * e, generator=gen) * 2 - 1
    rewards = torch.rand(b, t, generator=gen) * 2 - 1
    band = alibi_bias(4, t, 8)

    def step():
        with torch.no_grad():
            q_next = torch.minimum(
                *[tg.qv(tg.state(hidden, att, att_mask, valid, band), next_actions) for tg in targets]
            )
            shifted = torch.cat([q_next[:, 1:], torch.zeros(b, 1)], 1)
            y = rewards + 0.99 * shifted
        loss = 0
        for c in critics:
            q = c.qv(c.state(hidden, att, att_mask, valid, band), actions)
            loss = loss + (((q - y) ** 2) * loss_mask).sum() / count
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for c in critics for p in c.parameters()], 10.0)
        opt.step()
        return loss.item()

    return step


def transformer_step(gen, activation):
    bsz, t, feat, acts, d, heads, ff, layers, q_hidden = 256, 56, 32, 8, 128, 4, 512, 2, 256
    embed = nn.Linear(feat, d)
    enc = nn.ModuleList([EncoderLayer(d, heads, ff, activation) for _ in range(layers)])
    norm = nn.LayerNorm(d)
    q = Mlp(d + acts, q_hidden, 1, activation)
    params = [p for m in (embed, enc, norm, q) for p in m.parameters()]
    opt = torch.optim.Adam(params, lr=3e-4)
    tokens = torch.rand(bsz, t, feat, generator=gen) * 2 - 1
    actions = torch.rand(bsz, t, acts, generator=gen) * 2 - 1
    targets = torch.rand(bsz, t, generator=gen) * 2 - 1
    bias = torch.triu(torch.full((t, t), MASKED), 1).reshape(1, 1, t, t)

    def step():
        h = embed(tokens)
        for layer in enc:
            h = layer(h, bias)
        s = norm(h)
        out = q(torch.cat([s, actions], -1)).squeeze(-1)
        loss = ((out - targets) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    return step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--only", choices=["a", "b", "b-relu"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(7)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("| side | step | reps | median ms | min ms | max ms |\n|---|---|---|---|---|---|")
    rows = [
        ("a", "a cpu-preset twin critics", 2, args.reps, lambda: preset_step(gen)),
        ("b", "b 2L d128 56tok b256 gelu", 1, -(-args.reps // 2), lambda: transformer_step(gen, "gelu")),
        ("b-relu", "b 2L d128 56tok b256 relu", 1, -(-args.reps // 2), lambda: transformer_step(gen, "relu")),
    ]
    for key, label, warm, reps, make in rows:
        if args.only and args.only != key:
            continue
        step = make()
        for _ in range(warm):
            step()
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            loss = step()
            times.append((time.perf_counter() - t0) * 1e3)
        assert math.isfinite(loss), f"{label}: loss {loss}"
        print(f"| pytorch | {label} | {reps} | {statistics.median(times):.1f} | {min(times):.1f} | {max(times):.1f} |")


if __name__ == "__main__":
    main()
