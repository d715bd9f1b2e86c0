//! The packed inference path: the streaming policy's act step on raw `f32`
//! slices, the way the service and the trainer's rollouts run it.
//!
//! [`PackedPolicy`] copies a [`Policy`](crate::Policy)'s weights once, when
//! the policy is built, into contiguous `[in, out]` matrices
//! ([`crate::matrix::Matrix`]). A batch of swarms then goes through each
//! layer as one matrix product over all of its rows (every
//! escort-tick of every swarm), with layer norm, softmax and the activation
//! done in place on buffers that live with the worker thread and only grow.
//! Attention reads each row's keys and values straight from its cache
//! ring and the new token's keys and values are written into the ring in
//! place, so a warm tick builds no tensor and copies no history.
//!
//! The same pass serves a cold swarm (no cache, or one from other weights):
//! its rows carry the whole needed history as new tokens instead of one, so
//! the rebuild is one batched, banded pass through each layer rather than a
//! tick-by-tick replay. A swarm whose cache is a few ticks behind (the
//! service skipped ticks it had no time for) catches up the same way: the
//! missed ticks are its new tokens, against the cache it has. The actor's rebuild starts at its receptive field
//! ([`crate::config::TransformerConfig::receptive_field`]): older ticks cannot
//! change its output or its cached keys and values.
//!
//! The candle networks in [`crate::model`] stay the reference and the
//! training path: `tests/packed.rs` pins this path to them at every tick of
//! an episode, in both action modes, with both paths sharing one cache, and
//! across a weight swap. Only [`TemporalMode::Streaming`] is packed; a
//! full-window policy acts through candle.
//!
//! Products go through [`crate::matrix`], one thread per call (the service
//! runs one call per inference worker): `f32` weights through the `gemm`
//! crate (what candle's CPU backend calls, here with its AVX-512 kernels
//! on), or, as a load option ([`WeightPrecision`]), `bf16` or `int8`
//! weights in column panels that a tick reads in half or a quarter of the
//! bytes.

use std::cell::RefCell;

use candle_core::{DType, Tensor};

use crate::attention::Recorder;
use crate::cache::RowCache;
use crate::config::{Activation, ModelConfig, TemporalMode, MODALITIES};
use crate::encoding::{
    EscortFeatures, FeatureStats, Normalization, ADVERSARY_FEATURES, EGO_FEATURES,
    TACTICAL_FEATURES,
};
use crate::matrix::{Matrix, WeightPrecision};
use crate::nn::{LayerNorm, Linear, Mlp};
use crate::temporal::TemporalEncoder;
use crate::{Error, Result};

fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

/// A linear layer `y = x W + b`, `W: [in, out]` stored at the policy's
/// [`WeightPrecision`].
#[derive(Clone)]
struct Dense {
    weight: Matrix,
    bias: Vec<f32>,
}

impl std::fmt::Debug for Dense {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Dense({:?})", self.weight)
    }
}

impl Dense {
    fn pack(l: &Linear, precision: WeightPrecision) -> Result<Self> {
        let (input, output) = l.weight_t.dims2()?;
        Ok(Self {
            weight: Matrix::pack(values(&l.weight_t)?, input, output, precision),
            bias: values(&l.bias)?,
        })
    }

    fn input(&self) -> usize {
        self.weight.input()
    }

    fn output(&self) -> usize {
        self.weight.output()
    }

    /// Reads one value per cache line of the weights (see [`PackedPolicy::prefetch`]).
    fn touch(&self) -> f32 {
        self.weight.touch() + self.bias.iter().step_by(64 / 4).sum::<f32>()
    }

    fn bytes(&self) -> usize {
        self.weight.bytes() + 4 * self.bias.len()
    }

    /// `y[rows, out] = x[rows, in] W + b`.
    fn forward(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        for row in y[..rows * self.output()].chunks_exact_mut(self.output()) {
            row.copy_from_slice(&self.bias);
        }
        self.weight.product_add(x, rows, y);
    }

    /// `y[rows, out] += x[rows, in] W + b` (a residual connection).
    fn forward_add(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        for row in y[..rows * self.output()].chunks_exact_mut(self.output()) {
            row.iter_mut().zip(&self.bias).for_each(|(v, b)| *v += b);
        }
        self.weight.product_add(x, rows, y);
    }
}

/// Layer norm with learned scale and shift, computed as candle's CPU kernel does.
#[derive(Clone)]
struct Norm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl std::fmt::Debug for Norm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Norm({})", self.weight.len())
    }
}

impl Norm {
    fn pack(n: &LayerNorm) -> Result<Self> {
        Ok(Self {
            weight: values(&n.weight)?,
            bias: values(&n.bias)?,
        })
    }

    /// Row by row, `x: [rows, d]` into `y`.
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        let d = self.weight.len();
        let eps = crate::nn::trainable::LN_EPS as f32;
        for (src, dst) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let (sum, sum2) = src
                .iter()
                .fold((0f32, 0f32), |(s, s2), &v| (s + v, s2 + v * v));
            let mean = sum / d as f32;
            let var = sum2 / d as f32 - mean * mean;
            let inv_std = (var + eps).sqrt().recip();
            for (((o, &v), &w), &b) in dst.iter_mut().zip(src).zip(&self.weight).zip(&self.bias) {
                *o = (v - mean) * inv_std * w + b;
            }
        }
    }
}

fn activate(x: &mut [f32], activation: Activation) {
    match activation {
        Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Gelu => x.iter_mut().for_each(|v| {
            *v = (candle_core::cpu::erf::erf_f32(*v * std::f32::consts::FRAC_1_SQRT_2) + 1.0)
                * 0.5
                * *v
        }),
    }
}

/// Softmax of `x` in place (max subtracted first, as candle does).
fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    x.iter_mut().for_each(|v| *v /= sum);
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `buf[..n]`, grown (never shrunk) to fit: steady-state calls allocate nothing.
fn grown(buf: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if buf.len() < n {
        buf.resize(n, 0.0);
    }
    &mut buf[..n]
}

/// `fc2(act(fc1(x)))`.
#[derive(Debug, Clone)]
struct Perceptron {
    fc1: Dense,
    fc2: Dense,
    activation: Activation,
}

impl Perceptron {
    fn pack(m: &Mlp, precision: WeightPrecision) -> Result<Self> {
        Ok(Self {
            fc1: Dense::pack(&m.fc1, precision)?,
            fc2: Dense::pack(&m.fc2, precision)?,
            activation: m.activation,
        })
    }

    fn each(&self, f: &mut dyn FnMut(&Dense)) {
        f(&self.fc1);
        f(&self.fc2);
    }

    fn forward(&self, x: &[f32], rows: usize, hidden: &mut Vec<f32>, y: &mut [f32]) {
        let hidden = grown(hidden, rows * self.fc1.output());
        self.fc1.forward(x, rows, hidden);
        activate(hidden, self.activation);
        self.fc2.forward(hidden, rows, y);
    }
}

/// Buffers of one inference thread, grown to the largest batch seen.
#[derive(Debug, Default)]
struct Scratch {
    features: Vec<f32>,
    elements: Vec<f32>,
    hidden: Vec<f32>,
    wide: Vec<f32>,
    scores: Vec<f32>,
    modalities: Vec<f32>,
    logits: Vec<f32>,
    actor_x: Vec<f32>,
    opponent_x: Vec<f32>,
    normed: Vec<f32>,
    qkv: Vec<f32>,
    context: Vec<f32>,
    outputs: Vec<f32>,
    attention: Vec<f32>,
    /// One head's key or value, converted from an `f16` cache.
    cached: Vec<f32>,
    h: Vec<f32>,
    z_adv: Vec<f32>,
    deltas: Vec<f32>,
    head_hidden: Vec<f32>,
    head_out: Vec<f32>,
    offsets: Vec<usize>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Attention-pooled set encoder (see [`SetEncoder`](crate::model::SetEncoder)).
#[derive(Clone)]
struct SetPool {
    element: Perceptron,
    score: Dense,
    empty: Vec<f32>,
    mean: bool,
}

impl std::fmt::Debug for SetPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SetPool({:?})", self.element)
    }
}

impl SetPool {
    fn pack(set: &SetParts<'_>, precision: WeightPrecision) -> Result<Self> {
        Ok(Self {
            element: Perceptron::pack(set.element, precision)?,
            score: Dense::pack(set.score, precision)?,
            empty: values(set.empty)?,
            mean: set.mean,
        })
    }

    fn each(&self, f: &mut dyn FnMut(&Dense)) {
        self.element.each(f);
        f(&self.score);
    }

    /// One pooled `d`-wide row of `out` per set.
    fn forward<'a, const F: usize>(
        &self,
        sets: impl Iterator<Item = &'a [[f32; F]]> + Clone,
        stats: &FeatureStats,
        out: &mut [f32],
        s: &mut Scratch,
    ) {
        let d = self.empty.len();
        s.offsets.clear();
        s.offsets.push(0);
        let mut total = 0;
        for set in sets.clone() {
            total += set.len();
            s.offsets.push(total);
        }
        let features = grown(&mut s.features, total * F);
        for (dst, el) in features.chunks_exact_mut(F).zip(sets.flatten()) {
            dst.copy_from_slice(el);
            stats.apply(dst);
        }
        let elements = grown(&mut s.elements, total * d);
        self.element
            .forward(features, total, &mut s.hidden, elements);
        let scores = grown(&mut s.scores, total);
        self.score.forward(elements, total, scores);
        for (row, pooled) in out.chunks_exact_mut(d).enumerate() {
            let (lo, hi) = (s.offsets[row], s.offsets[row + 1]);
            if lo == hi {
                pooled.copy_from_slice(&self.empty);
                continue;
            }
            if self.mean {
                scores[lo..hi].fill(1.0 / (hi - lo) as f32);
            } else {
                softmax(&mut scores[lo..hi]);
            }
            pooled.fill(0.0);
            for (w, el) in scores[lo..hi]
                .iter()
                .zip(elements[lo * d..hi * d].chunks_exact(d))
            {
                pooled.iter_mut().zip(el).for_each(|(p, v)| *p += w * v);
            }
        }
    }
}

/// Fixed-width features, standardized, one row each.
fn fixed<'a, const F: usize>(
    rows: impl Iterator<Item = &'a [f32; F]>,
    stats: &FeatureStats,
    out: &mut [f32],
) {
    for (dst, row) in out.chunks_exact_mut(F).zip(rows) {
        dst.copy_from_slice(row);
        stats.apply(dst);
    }
}

/// The fusion encoder (see [`FusionEncoder`](crate::model::FusionEncoder)).
#[derive(Debug, Clone)]
struct Fusion {
    ego: Perceptron,
    radar: SetPool,
    optical: SetPool,
    friendly: SetPool,
    threats: SetPool,
    tactical: Perceptron,
    no_tactics: bool,
    /// The modality attention, or the concatenation's projection.
    attention: Dense,
    /// The modalities are concatenated and projected (an ablation).
    concat: bool,
}

impl Fusion {
    fn pack(p: &Parts<'_>, precision: WeightPrecision) -> Result<Self> {
        Ok(Self {
            ego: Perceptron::pack(p.ego, precision)?,
            radar: SetPool::pack(&p.radar, precision)?,
            optical: SetPool::pack(&p.optical, precision)?,
            friendly: SetPool::pack(&p.friendly, precision)?,
            threats: SetPool::pack(&p.threats, precision)?,
            tactical: Perceptron::pack(p.tactical, precision)?,
            no_tactics: p.no_tactics,
            attention: Dense::pack(p.attention, precision)?,
            concat: p.concat,
        })
    }

    fn each(&self, f: &mut dyn FnMut(&Dense)) {
        self.ego.each(f);
        for set in [&self.radar, &self.optical, &self.friendly, &self.threats] {
            set.each(f);
        }
        self.tactical.each(f);
        f(&self.attention);
    }

    /// Fused embeddings of `rows` into `z: [rows, d]`; with a recorder,
    /// the modality and pooling weights of its recording rows' newest tokens.
    fn forward(
        &self,
        rows: &[&EscortFeatures],
        norm: &Normalization,
        z: &mut [f32],
        s: &mut Scratch,
        mut attention: Option<&mut Recorder>,
    ) {
        let n = rows.len();
        let d = self.ego.fc2.output();
        const M: usize = MODALITIES;
        // [n, M, d]: ego, radar, optical, friendly, threats, tactical.
        let mut modalities = std::mem::take(&mut s.modalities);
        let e = grown(&mut modalities, n * M * d);
        let mut wide = std::mem::take(&mut s.wide);
        let one = grown(&mut wide, n * d);
        for m in 0..M {
            match m {
                0 => {
                    let input = grown(&mut s.features, n * EGO_FEATURES);
                    fixed(rows.iter().map(|r| &r.ego), &norm.ego, input);
                    self.ego.forward(input, n, &mut s.hidden, one);
                }
                1 => self
                    .radar
                    .forward(rows.iter().map(|r| &r.radar[..]), &norm.radar, one, s),
                2 => {
                    self.optical
                        .forward(rows.iter().map(|r| &r.optical[..]), &norm.optical, one, s)
                }
                3 => self.friendly.forward(
                    rows.iter().map(|r| &r.friendly[..]),
                    &norm.friendly,
                    one,
                    s,
                ),
                4 => {
                    self.threats
                        .forward(rows.iter().map(|r| &r.threats[..]), &norm.threats, one, s)
                }
                _ => {
                    let input = grown(&mut s.features, n * TACTICAL_FEATURES);
                    if self.no_tactics {
                        input.fill(0.0);
                    } else {
                        fixed(rows.iter().map(|r| &r.tactical), &norm.tactical, input);
                    }
                    self.tactical.forward(input, n, &mut s.hidden, one);
                }
            }
            for (row, src) in one.chunks_exact(d).enumerate() {
                e[(row * M + m) * d..(row * M + m + 1) * d].copy_from_slice(src);
            }
            // A set modality leaves its pooling weights in `s.scores`,
            // token `t`'s elements at `s.offsets[t]..s.offsets[t + 1]`.
            if let (1..=4, Some(rec)) = (m, attention.as_deref_mut()) {
                for token in 0..n {
                    if let Some(a) = rec.row_of(token) {
                        let (lo, hi) = (s.offsets[token], s.offsets[token + 1]);
                        a.entities[m - 1] = s.scores[lo..hi].to_vec();
                    }
                }
            }
        }
        if self.concat {
            self.attention.forward(e, n, z);
            if let Some(rec) = attention {
                for token in 0..n {
                    if let Some(a) = rec.row_of(token) {
                        a.modalities = [1.0 / M as f32; M];
                    }
                }
            }
            s.modalities = modalities;
            s.wide = wide;
            return;
        }
        let logits = grown(&mut s.logits, n * M);
        self.attention.forward(e, n, logits);
        for (row, (alpha, out)) in logits
            .chunks_exact_mut(M)
            .zip(z.chunks_exact_mut(d))
            .enumerate()
        {
            softmax(alpha);
            if let Some(a) = attention.as_deref_mut().and_then(|r| r.row_of(row)) {
                a.modalities.copy_from_slice(alpha);
            }
            out.fill(0.0);
            for (m, a) in alpha.iter().enumerate() {
                let em = &e[(row * M + m) * d..(row * M + m + 1) * d];
                out.iter_mut().zip(em).for_each(|(o, v)| *o += a * v);
            }
        }
        s.modalities = modalities;
        s.wide = wide;
    }
}

/// One pre-norm encoder layer.
#[derive(Debug, Clone)]
struct Layer {
    ln1: Norm,
    qkv: Dense,
    out: Dense,
    ln2: Norm,
    ff: Perceptron,
}

/// A streaming temporal encoder (see [`TemporalEncoder`]).
#[derive(Debug, Clone)]
struct Encoder {
    layers: Vec<Layer>,
    norm: Norm,
    d: usize,
    heads: usize,
    window: usize,
    slopes: Vec<f32>,
}

/// One cache row's new tokens: `len` rows of the token matrix from `start`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Span {
    pub(crate) start: usize,
    pub(crate) len: usize,
}

impl Encoder {
    fn pack(enc: &TemporalEncoder, precision: WeightPrecision) -> Result<Self> {
        let cfg = enc.config();
        Ok(Self {
            layers: enc
                .layers
                .iter()
                .map(|l| {
                    Ok(Layer {
                        ln1: Norm::pack(&l.ln1)?,
                        qkv: Dense::pack(&l.attn.qkv, precision)?,
                        out: Dense::pack(&l.attn.out, precision)?,
                        ln2: Norm::pack(&l.ln2)?,
                        ff: Perceptron::pack(&l.ff, precision)?,
                    })
                })
                .collect::<Result<_>>()?,
            norm: Norm::pack(&enc.norm)?,
            d: cfg.d_model,
            heads: cfg.heads,
            window: cfg.window,
            slopes: enc.slopes.clone(),
        })
    }

    fn each(&self, f: &mut dyn FnMut(&Dense)) {
        for l in &self.layers {
            f(&l.qkv);
            f(&l.out);
            l.ff.each(f);
        }
    }

    /// The causal sliding-window model over new tokens `x: [tokens, d]`
    /// (overwritten), row `r`'s tokens at `spans[r]` following the tokens
    /// its cache `rows[r]` holds. Writes the final outputs `[tokens, d]`
    /// into `s.outputs` and appends every new token's keys, values and
    /// output to its row's rings. With a recorder, the last layer's
    /// weights of each recording row's newest token, per head.
    fn forward(
        &self,
        x: &mut [f32],
        spans: &[Span],
        rows: &mut [&mut RowCache],
        s: &mut Scratch,
        mut attention: Option<&mut Recorder>,
    ) -> Result<()> {
        let d = self.d;
        let n = x.len() / d;
        let hd = d / self.heads;
        let scale = 1.0 / (hd as f32).sqrt();
        for (l, layer) in self.layers.iter().enumerate() {
            let normed = grown(&mut s.normed, n * d);
            layer.ln1.forward(x, normed);
            let qkv = grown(&mut s.qkv, n * 3 * d);
            layer.qkv.forward(normed, n, qkv);
            let context = grown(&mut s.context, n * d);
            let buf = grown(&mut s.cached, hd);
            let last_layer = l + 1 == self.layers.len();
            for (r, (span, row)) in spans.iter().zip(rows.iter_mut()).enumerate() {
                let RowCache::Streaming { keys, values, .. } = &mut **row else {
                    return Err(Error::Shape("cache mode differs from the model's".into()));
                };
                let (keys, values) = (&mut keys[l], &mut values[l]);
                let cached = keys.len();
                let mut recording = match (&mut attention, last_layer) {
                    (Some(rec), true) => rec.row(r),
                    _ => None,
                };
                for i in 0..span.len {
                    let token = span.start + i;
                    // Token i sees the last window - 1 tokens before it
                    // (cached ones first, then this span's) and itself.
                    let before = cached + i;
                    let from = before.saturating_sub(self.window - 1);
                    let scores = grown(&mut s.attention, before - from + 1);
                    for h in 0..self.heads {
                        let head = h * hd..(h + 1) * hd;
                        let q = &qkv[token * 3 * d..][head.clone()];
                        for (j, p) in (from..=before).enumerate() {
                            let key = if p < cached {
                                keys.part(p, head.clone(), buf)
                            } else {
                                let t = span.start + p - cached;
                                &qkv[t * 3 * d + d..][head.clone()]
                            };
                            let age = (before - p) as f32;
                            scores[j] = dot(q, key) * scale + -self.slopes[h] * age;
                        }
                        softmax(scores);
                        if i + 1 == span.len {
                            if let Some(a) = recording.as_deref_mut() {
                                a.temporal.push(scores.to_vec());
                            }
                        }
                        let ctx = &mut context[token * d..][head.clone()];
                        ctx.fill(0.0);
                        for (j, p) in (from..=before).enumerate() {
                            let value = if p < cached {
                                values.part(p, head.clone(), buf)
                            } else {
                                let t = span.start + p - cached;
                                &qkv[t * 3 * d + 2 * d..][head.clone()]
                            };
                            let w = scores[j];
                            ctx.iter_mut().zip(value).for_each(|(c, v)| *c += w * v);
                        }
                    }
                }
                for t in span.start..span.start + span.len {
                    keys.push(&qkv[t * 3 * d + d..t * 3 * d + 2 * d]);
                    values.push(&qkv[t * 3 * d + 2 * d..t * 3 * d + 3 * d]);
                }
            }
            layer.out.forward_add(context, n, x);
            layer.ln2.forward(x, normed);
            let hidden = grown(&mut s.hidden, n * layer.ff.fc1.output());
            layer.ff.fc1.forward(normed, n, hidden);
            activate(hidden, layer.ff.activation);
            layer.ff.fc2.forward_add(hidden, n, x);
        }
        let outputs = grown(&mut s.outputs, n * d);
        self.norm.forward(x, outputs);
        for (span, row) in spans.iter().zip(rows.iter_mut()) {
            if let RowCache::Streaming { outputs: ring, .. } = &mut **row {
                for t in span.start..span.start + span.len {
                    ring.push(&outputs[t * d..(t + 1) * d]);
                }
            }
        }
        Ok(())
    }
}

/// The hypernetwork and the action head it modulates.
#[derive(Debug, Clone)]
struct Head {
    hyper: Perceptron,
    fc1: Dense,
    fc2: Dense,
    rank: usize,
    scale: f32,
    activation: Activation,
}

impl Head {
    fn pack(p: &Parts<'_>, cfg: &ModelConfig, precision: WeightPrecision) -> Result<Self> {
        Ok(Self {
            hyper: Perceptron::pack(p.hyper, precision)?,
            fc1: Dense::pack(p.head_fc1, precision)?,
            fc2: Dense::pack(p.head_fc2, precision)?,
            rank: cfg.hyper_rank,
            scale: cfg.effective_hyper_scale(),
            activation: cfg.activation,
        })
    }

    fn each(&self, f: &mut dyn FnMut(&Dense)) {
        // Without the opponent encoder the hypernetwork is never run.
        if self.scale != 0.0 {
            self.hyper.each(f);
        }
        f(&self.fc1);
        f(&self.fc2);
    }

    /// `y[row] += scale * ((x[row] B) A^T + b)` with row `row`'s swarm's
    /// low-rank delta read from `deltas` at `offset` (`A: [out, r]`, `B: [in, r]`).
    fn add_delta(
        &self,
        layer: &Dense,
        x: &[f32],
        y: &mut [f32],
        owners: &[usize],
        deltas: &[f32],
        offset: usize,
    ) {
        let (i, o, r) = (layer.input(), layer.output(), self.rank);
        let stride = self.hyper.fc2.output();
        for ((x, y), &swarm) in x.chunks_exact(i).zip(y.chunks_exact_mut(o)).zip(owners) {
            let delta = &deltas[swarm * stride + offset..];
            let (a, rest) = delta.split_at(o * r);
            let (b, bias) = rest.split_at(i * r);
            let mut xb = [0f32; 16];
            let xb = &mut xb[..r];
            for (xi, brow) in x.iter().zip(b.chunks_exact(r)) {
                xb.iter_mut()
                    .zip(brow)
                    .for_each(|(acc, bv)| *acc += xi * bv);
            }
            for ((yo, arow), bo) in y.iter_mut().zip(a.chunks_exact(r)).zip(&bias[..o]) {
                *yo += self.scale * (dot(xb, arow) + bo);
            }
        }
    }

    /// Head outputs `[rows, outputs]` into `s.head_out` for hidden
    /// states `h: [rows, d]`, row `row` belonging to swarm `owners[row]`
    /// whose opponent embedding is row `owners[row]` of `z_adv`.
    fn forward(&self, h: &[f32], z_adv: &[f32], swarms: usize, owners: &[usize], s: &mut Scratch) {
        let rows = owners.len();
        // A zero scale (no opponent encoder) leaves the head its own
        // weights: the hypernetwork is not run.
        let modulated = self.scale != 0.0;
        let deltas = grown(&mut s.deltas, swarms * self.hyper.fc2.output());
        if modulated {
            self.hyper.forward(z_adv, swarms, &mut s.hidden, deltas);
        }
        let first = self.rank * (self.fc1.input() + self.fc1.output()) + self.fc1.output();
        let y1 = grown(&mut s.head_hidden, rows * self.fc1.output());
        self.fc1.forward(h, rows, y1);
        if modulated {
            self.add_delta(&self.fc1, h, y1, owners, deltas, 0);
        }
        activate(y1, self.activation);
        let y2 = grown(&mut s.head_out, rows * self.fc2.output());
        self.fc2.forward(y1, rows, y2);
        if modulated {
            self.add_delta(&self.fc2, y1, y2, owners, deltas, first);
        }
    }
}

/// One set encoder's weights, as the model holds them.
pub(crate) struct SetParts<'a> {
    pub(crate) element: &'a Mlp,
    pub(crate) score: &'a Linear,
    pub(crate) empty: &'a Tensor,
    /// Mean pooling instead of attention (an ablation).
    pub(crate) mean: bool,
}

/// The networks of a policy, as the model holds them: what
/// [`PackedPolicy::pack`] copies (the model builds it, so this module does
/// not import the model).
pub(crate) struct Parts<'a> {
    pub(crate) ego: &'a Mlp,
    pub(crate) radar: SetParts<'a>,
    pub(crate) optical: SetParts<'a>,
    pub(crate) friendly: SetParts<'a>,
    pub(crate) threats: SetParts<'a>,
    pub(crate) tactical: &'a Mlp,
    /// The tactical encoder sees zeros (an ablation).
    pub(crate) no_tactics: bool,
    /// The modality attention, or with `concat` the concatenation's projection.
    pub(crate) attention: &'a Linear,
    /// The modalities are concatenated and projected (an ablation).
    pub(crate) concat: bool,
    pub(crate) actor: &'a TemporalEncoder,
    pub(crate) adversary_tokens: SetParts<'a>,
    pub(crate) opponent: &'a TemporalEncoder,
    pub(crate) hyper: &'a Mlp,
    pub(crate) head_fc1: &'a Linear,
    pub(crate) head_fc2: &'a Linear,
}

/// One act step's rows, gathered by [`crate::state`] from the swarms of a
/// batch: the actor's new tokens (escort-ticks, each cache row's `Span`
/// of them) and the adversary stream's, the cache rows they follow, and
/// the swarm of each escort row.
pub(crate) struct Step<'t, 'c> {
    pub(crate) actor_tokens: &'t [&'t EscortFeatures],
    pub(crate) actor_spans: &'t [Span],
    pub(crate) actor_rows: &'t mut [&'c mut RowCache],
    pub(crate) adversary_sets: &'t [&'t [[f32; ADVERSARY_FEATURES]]],
    pub(crate) adversary_spans: &'t [Span],
    pub(crate) adversary_rows: &'t mut [&'c mut RowCache],
    pub(crate) owners: &'t [usize],
    pub(crate) normalization: &'t Normalization,
    /// Records the attention of the rows whose swarm asked for it.
    pub(crate) attention: Option<&'t mut Recorder>,
}

/// A streaming policy's weights packed for inference; built by
/// `Policy::new` and used by `Policy::act_batch`.
#[derive(Debug, Clone)]
pub struct PackedPolicy {
    fusion: Fusion,
    actor: Encoder,
    adversary_tokens: SetPool,
    opponent: Encoder,
    head: Head,
    /// Ticks a cold actor row replays (its receptive field; the current
    /// tick alone without the temporal transformer).
    actor_history: usize,
    /// Ticks a cold adversary row replays (receptive field plus the mean's window).
    opponent_history: usize,
    /// The head reads the current tick's fused embedding, not the
    /// actor's output (an ablation): the actor's transformer is not run.
    no_temporal: bool,
    /// The head keeps its own weights (an ablation): the opponent encoder
    /// and the hypernetwork are not run.
    no_opponent: bool,
    precision: WeightPrecision,
}

impl PackedPolicy {
    /// Packs the networks of a policy of architecture `cfg`; `None` for a
    /// full-window one.
    pub(crate) fn pack(
        cfg: &ModelConfig,
        parts: &Parts<'_>,
        precision: WeightPrecision,
    ) -> Result<Option<Self>> {
        if cfg.temporal != TemporalMode::Streaming {
            return Ok(None);
        }
        if cfg.hyper_rank > 16 {
            return Err(Error::Config(format!(
                "the packed head supports hyper_rank up to 16, got {}",
                cfg.hyper_rank
            )));
        }
        let o = &cfg.opponent;
        Ok(Some(Self {
            fusion: Fusion::pack(parts, precision)?,
            actor: Encoder::pack(parts.actor, precision)?,
            adversary_tokens: SetPool::pack(&parts.adversary_tokens, precision)?,
            opponent: Encoder::pack(parts.opponent, precision)?,
            head: Head::pack(parts, cfg, precision)?,
            precision,
            actor_history: if cfg.ablation.no_temporal {
                1
            } else {
                cfg.actor.receptive_field(cfg.temporal)
            },
            opponent_history: o.receptive_field(cfg.temporal) + o.window - 1,
            no_temporal: cfg.ablation.no_temporal,
            no_opponent: cfg.effective_hyper_scale() == 0.0,
        }))
    }

    /// Ticks a cold actor row replays: the actor's receptive field.
    pub(crate) fn actor_history(&self) -> usize {
        self.actor_history
    }

    /// Ticks a cold adversary row replays.
    pub(crate) fn opponent_history(&self) -> usize {
        self.opponent_history
    }

    /// Reads the weights once, one value per cache line, so that a tick
    /// arriving next finds them in the core's caches: the service's
    /// inference worker calls it shortly before a swarm's expected tick
    /// when it has been idle (at 5 Hz the weights leave the caches between
    /// ticks). Returns a value only so the reads cannot be optimized away.
    pub fn prefetch(&self) -> f32 {
        let mut sum = 0.0;
        self.each(&mut |l| sum += l.touch());
        sum
    }

    /// Bytes of weights and biases one act step reads (at one swarm, what
    /// bounds its time: the products read every weight once).
    pub fn weight_bytes(&self) -> usize {
        let mut bytes = 0;
        self.each(&mut |l| bytes += l.bytes());
        bytes
    }

    /// How the weights are stored.
    pub fn precision(&self) -> WeightPrecision {
        self.precision
    }

    /// Every linear layer an act step reads (an ablation's dead parts
    /// are neither run nor prefetched).
    fn each(&self, f: &mut dyn FnMut(&Dense)) {
        self.fusion.each(f);
        if !self.no_temporal {
            self.actor.each(f);
        }
        if !self.no_opponent {
            self.adversary_tokens.each(f);
            self.opponent.each(f);
        }
        self.head.each(f);
    }

    /// The act step over `step`'s rows: fusion and the actor over the new
    /// escort-ticks, the opponent encoder over the new adversary ticks (every
    /// new token's keys, values and output appended to its cache row), the
    /// hypernetwork and the head. Returns the head's outputs,
    /// the head's outputs per escort row, rows in `step`'s order.
    pub(crate) fn step(&self, step: Step<'_, '_>) -> Result<Vec<f32>> {
        SCRATCH.with_borrow_mut(|s| self.step_with(step, s))
    }

    /// Each swarm's opponent embedding `z_adv` into `s.z_adv`: the opponent
    /// encoder over its new adversary tokens, then the mean over the
    /// window of its outputs.
    fn opponent_embeddings(&self, step: &mut Step<'_, '_>, s: &mut Scratch) -> Result<()> {
        let (norm, swarms) = (step.normalization, step.adversary_spans.len());
        let dz = self.opponent.d;
        let mut x = std::mem::take(&mut s.opponent_x);
        let xo = grown(&mut x, step.adversary_sets.len() * dz);
        self.adversary_tokens
            .forward(step.adversary_sets.iter().copied(), &norm.adversary, xo, s);
        self.opponent
            .forward(xo, step.adversary_spans, step.adversary_rows, s, None)?;
        s.opponent_x = x;
        let z_adv = grown(&mut s.z_adv, swarms * dz);
        for (dst, row) in z_adv.chunks_exact_mut(dz).zip(step.adversary_rows.iter()) {
            let RowCache::Streaming { outputs, .. } = &**row else {
                return Err(Error::Shape("cache mode differs from the model's".into()));
            };
            dst.fill(0.0);
            let buf = grown(&mut s.cached, dz);
            for i in 0..outputs.len() {
                let v = outputs.part(i, 0..dz, buf);
                dst.iter_mut().zip(v).for_each(|(a, b)| *a += b);
            }
            let window = outputs.len().max(1) as f32;
            dst.iter_mut().for_each(|a| *a /= window);
        }
        Ok(())
    }

    fn step_with(&self, mut step: Step<'_, '_>, s: &mut Scratch) -> Result<Vec<f32>> {
        let norm = step.normalization;
        let swarms = step.adversary_spans.len();
        // The actor over its new tokens; each row's newest output.
        let d = self.actor.d;
        let mut x = std::mem::take(&mut s.actor_x);
        let xa = grown(&mut x, step.actor_tokens.len() * d);
        self.fusion.forward(
            step.actor_tokens,
            norm,
            xa,
            s,
            step.attention.as_deref_mut(),
        );
        // Each row's newest token: the fused embedding itself without the
        // temporal transformer (read before the actor overwrites `xa` with
        // its residual stream), else the actor's output.
        let newest = |h: &mut [f32], from: &[f32]| {
            for (dst, span) in h.chunks_exact_mut(d).zip(step.actor_spans) {
                let last = span.start + span.len - 1;
                dst.copy_from_slice(&from[last * d..(last + 1) * d]);
            }
        };
        if self.no_temporal {
            newest(grown(&mut s.h, step.actor_spans.len() * d), xa);
        } else {
            self.actor.forward(
                xa,
                step.actor_spans,
                step.actor_rows,
                s,
                step.attention.as_deref_mut(),
            )?;
            newest(grown(&mut s.h, step.actor_spans.len() * d), &s.outputs);
        }
        s.actor_x = x;

        // The opponent encoder; each swarm's mean over its window of
        // outputs (not run without it: the head then reads no z_adv).
        if !self.no_opponent {
            self.opponent_embeddings(&mut step, s)?;
        }

        let (h, z_adv) = (std::mem::take(&mut s.h), std::mem::take(&mut s.z_adv));
        self.head.forward(&h, &z_adv, swarms, step.owners, s);
        (s.h, s.z_adv) = (h, z_adv);
        Ok(s.head_out[..step.owners.len() * self.head.fc2.output()].to_vec())
    }
}
