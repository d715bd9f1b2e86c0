//! Per-swarm model state and the batched act step: the part of a policy
//! service session that belongs to the model.
//!
//! A [`SwarmState`] keeps the raw (version-independent) features of the last
//! [`Policy::history_needed`] ticks and a cache that belongs to exactly one
//! [`Policy`] instance: for streaming, every layer's keys and values of the
//! last `window - 1` tokens; for full window, the fused embeddings of the
//! window. A tick whose cache is current computes only the newest token
//! ("warm"); a tick whose cache is missing or from other weights rebuilds it
//! from the raw history with the current weights in one banded forward
//! ("cold"), so no forward ever mixes two versions and the result equals the
//! warm path's.

use std::collections::VecDeque;

use candle_core::{Tensor, D};
use domain::{Action, SwarmTick};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::attention::{AttentionWeights, Recorder};
use crate::cache::{Cache, CachePrecision, Ring, RowCache};
use crate::config::ActionHead;
use crate::config::TemporalMode;
use crate::encoding::{
    EscortFeatures, FusionInput, SetBatch, TickEncoder, TickFeatures, ADVERSARY_FEATURES,
    EGO_FEATURES, FRIENDLY_FEATURES, OPTICAL_FEATURES, RADAR_FEATURES, TACTICAL_FEATURES,
    THREAT_FEATURES,
};
use crate::model::Policy;
use crate::nn::{KeyValues, Pass};
use crate::packed::{PackedPolicy, Span, Step};
use crate::temporal::TemporalEncoder;
use crate::{Error, Result};

/// How actions are drawn from the policy's distribution.
pub enum ActionMode<'a> {
    /// `tanh(mean)`: the same observation history gives the same action.
    Deterministic,
    /// `tanh(mean + std * eps)`, `eps` from the given generator.
    Sampled(&'a mut dyn rand::RngCore),
    /// `tanh(mean + noise * eps)`: a deterministic policy exploring with a
    /// fixed Gaussian noise before the squash (MADDPG's exploration; the
    /// head's deviations are not read).
    Noisy(&'a mut dyn rand::RngCore, f32),
    /// With probability `epsilon` an action drawn uniformly (over the
    /// square `[-1, 1]^2`, or over a discrete head's grid), else the
    /// deterministic one: a value-based learner's exploration (QMIX's).
    EpsilonGreedy(&'a mut dyn rand::RngCore, f32),
}

/// Per swarm of a batch, its escorts' attention when it asked for it.
pub type Attended = Vec<Option<Vec<AttentionWeights>>>;

/// The model-side state of one swarm episode.
#[derive(Debug, Clone)]
pub struct SwarmState {
    pub(crate) raw: VecDeque<TickFeatures>,
    capacity: usize,
    pub(crate) pushed: u64,
    encoder: TickEncoder,
    pub(crate) escorts: usize,
    actor_window: usize,
    /// Ticks whose escort features are kept ([`Policy::escort_history_needed`]);
    /// older ticks keep only their adversary features, which the opponent
    /// encoder reaches further back for.
    pub(crate) escort_history: usize,
    pub(crate) cache: Option<Cache>,
}

impl SwarmState {
    /// Empty state for a swarm of `escorts` escorts served by `policy`'s
    /// architecture (a later version with another architecture is refused
    /// by the service's reload validation, not here).
    pub fn new(policy: &Policy, escorts: usize) -> Self {
        let capacity = policy.history_needed();
        Self {
            raw: VecDeque::with_capacity(capacity + 1),
            capacity,
            pushed: 0,
            encoder: TickEncoder::new(&policy.config().tactics),
            escorts,
            actor_window: policy.config().actor.window,
            escort_history: policy.escort_history_needed(),
            cache: None,
        }
    }

    /// Appends one tick's observation (already validated by the caller: same
    /// escort count as at creation).
    pub fn observe(&mut self, tick: &SwarmTick) -> Result<()> {
        if tick.escorts.len() != self.escorts {
            return Err(Error::Shape(format!(
                "tick has {} escorts, the swarm state was made for {}",
                tick.escorts.len(),
                self.escorts
            )));
        }
        let features = self.encoder.encode(tick);
        if self.raw.len() == self.capacity {
            self.raw.pop_front();
        }
        self.raw.push_back(features);
        // The tick that just left the actor's reach keeps its adversary
        // features only (most of a tick's bytes are its escorts').
        if let Some(old) = self.raw.len().checked_sub(self.escort_history + 1) {
            self.raw[old].escorts = Vec::new();
        }
        self.pushed += 1;
        Ok(())
    }

    /// How the tactical modality of the next ticks assigns escorts to
    /// threats ([`TickEncoder::set_tasking`]): a planner's plan for the
    /// swarm, held until set again; the doctrine's own rule by default.
    /// Ticks already observed keep the picture they were encoded with.
    pub fn set_tasking(&mut self, tasking: domain::tactics::Tasking) {
        self.encoder.set_tasking(tasking);
    }

    /// Ticks of context the actor's window holds now (1 ..= window).
    pub fn window_fill(&self) -> usize {
        (self.pushed as usize).min(self.actor_window)
    }

    /// Ticks observed in this episode.
    pub fn ticks(&self) -> u64 {
        self.pushed
    }

    /// Approximate heap bytes held (raw history and cache), for session accounting.
    pub fn approx_bytes(&self) -> usize {
        let raw: usize = self
            .raw
            .iter()
            .map(|t| {
                t.adversary.len() * 28
                    + t.escorts
                        .iter()
                        .map(|e| {
                            (EGO_FEATURES + TACTICAL_FEATURES) * 4
                                + e.radar.len() * RADAR_FEATURES * 4
                                + e.optical.len() * OPTICAL_FEATURES * 4
                                + e.friendly.len() * FRIENDLY_FEATURES * 4
                                + e.threats.len() * THREAT_FEATURES * 4
                        })
                        .sum::<usize>()
            })
            .sum();
        let ring = Ring::bytes;
        let row = |c: &RowCache| match c {
            RowCache::Full { inputs } => ring(inputs),
            RowCache::Streaming {
                keys,
                values,
                outputs,
            } => keys.iter().chain(values).map(ring).sum::<usize>() + ring(outputs),
        };
        let cache = self.cache.as_ref().map_or(0, |c| {
            c.escorts.iter().map(row).sum::<usize>() + row(&c.adversary)
        });
        raw + cache
    }

    /// Refuses an actor that reaches `reach` ticks back when this swarm
    /// kept escort features for fewer of the ticks it holds.
    fn check_reach(&self, reach: usize) -> Result<()> {
        let t = self.raw.len();
        if reach.min(t) > self.escort_history.min(t) {
            return Err(Error::Shape(format!(
                "the actor reaches {reach} ticks back, the swarm kept escort features for {}",
                self.escort_history
            )));
        }
        Ok(())
    }

    pub(crate) fn is_warm(&self, policy: &Policy) -> bool {
        self.lag(policy) == Some(1)
    }

    /// Ticks observed since the cache was last brought up to date, when
    /// the cache belongs to `policy` (`None`: no cache, or another
    /// version's).
    pub(crate) fn lag(&self, policy: &Policy) -> Option<u64> {
        self.cache
            .as_ref()
            .filter(|c| c.instance == policy.instance())
            .map(|c| self.pushed - c.consumed)
    }
}

/// Left-pads each row's ring into `[rows, n, d]` plus validity `[rows, n]`.
fn pad_rings(rings: &[&Ring], d: usize, device: &candle_core::Device) -> Result<(Tensor, Tensor)> {
    let n = rings.iter().map(|r| r.len()).max().unwrap_or(0);
    let mut data = vec![0f32; rings.len() * n * d];
    let mut valid = vec![0f32; rings.len() * n];
    for (i, ring) in rings.iter().enumerate() {
        let pad = n - ring.len();
        for j in 0..ring.len() {
            let at = (i * n + pad + j) * d;
            ring.read(j, &mut data[at..at + d]);
            valid[i * n + pad + j] = 1.0;
        }
    }
    Ok((
        Tensor::from_vec(data, (rings.len(), n, d), device)?,
        Tensor::from_vec(valid, (rings.len(), n), device)?,
    ))
}

/// Per row, per time step, a `d`-wide vector.
type RowSteps = Vec<Vec<Vec<f32>>>;

/// `[B, H, T, dh]` -> per row, per time step, a `d`-wide vector.
fn kv_rows(t: &Tensor) -> Result<RowSteps> {
    let (b, h, steps, dh) = t.dims4()?;
    let flat = t
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, steps, h * dh))?;
    Ok(flat.to_vec3::<f32>()?)
}

/// `[rows, n, d]` keys or values into `[rows, H, n, dh]`.
fn to_heads(t: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, d) = t.dims3()?;
    Ok(t.reshape((b, n, heads, d / heads))?
        .transpose(1, 2)?
        .contiguous()?)
}

/// The warm step of one temporal encoder for `rows` cache rows and their
/// newest inputs `x: [rows, d]`. Returns the pooled output per row: the
/// newest token (`mean == false`) or the mean over the window.
fn warm_step(
    enc: &TemporalEncoder,
    caches: &mut [&mut RowCache],
    x: &Tensor,
    mean: bool,
) -> Result<Tensor> {
    let d = enc.config().d_model;
    let device = x.device();
    match enc.mode() {
        TemporalMode::FullWindow => {
            // The caches were taken out of their sessions, and `act_batch`
            // drops them on error: they are updated in place, no staging copy.
            let rows = x.to_vec2::<f32>()?;
            let mut refs: Vec<&Ring> = Vec::with_capacity(caches.len());
            for (c, row) in caches.iter_mut().zip(rows) {
                let RowCache::Full { inputs } = &mut **c else {
                    return Err(Error::Shape("cache mode differs from the model's".into()));
                };
                inputs.push(&row);
            }
            for c in caches.iter() {
                if let RowCache::Full { inputs } = &**c {
                    refs.push(inputs);
                }
            }
            let (window, valid) = pad_rings(&refs, d, device)?;
            let out = enc.forward_window(&window, &valid, Pass::Inference)?;
            pool(&out, &valid, mean)
        }
        TemporalMode::Streaming => {
            let layers = enc.config().layers;
            let heads = enc.config().heads;
            let mut past = Vec::with_capacity(layers);
            let mut past_valid = None;
            for l in 0..layers {
                let mut ks = Vec::with_capacity(caches.len());
                let mut vs = Vec::with_capacity(caches.len());
                for c in caches.iter() {
                    let RowCache::Streaming { keys, values, .. } = &**c else {
                        return Err(Error::Shape("cache mode differs from the model's".into()));
                    };
                    ks.push(&keys[l]);
                    vs.push(&values[l]);
                }
                let (k, valid) = pad_rings(&ks, d, device)?;
                let (v, _) = pad_rings(&vs, d, device)?;
                if valid.dim(1)? > 0 {
                    past.push(KeyValues {
                        k: to_heads(&k, heads)?,
                        v: to_heads(&v, heads)?,
                    });
                    past_valid = Some(valid);
                }
            }
            let (out, news) = enc.step(&x.unsqueeze(1)?, &past, past_valid.as_ref())?;
            let out = out.squeeze(1)?; // [rows, d]
            let out_rows = out.to_vec2::<f32>()?;
            let news: Vec<(RowSteps, RowSteps)> = news
                .iter()
                .map(|kv| Ok((kv_rows(&kv.k)?, kv_rows(&kv.v)?)))
                .collect::<Result<_>>()?;
            for (r, c) in caches.iter_mut().enumerate() {
                let RowCache::Streaming {
                    keys,
                    values,
                    outputs,
                } = &mut **c
                else {
                    unreachable!("checked above");
                };
                for (l, (k, v)) in news.iter().enumerate() {
                    keys[l].push(&k[r][0]);
                    values[l].push(&v[r][0]);
                }
                outputs.push(&out_rows[r]);
            }
            if mean {
                let refs: Vec<&Ring> = caches
                    .iter()
                    .map(|c| match &**c {
                        RowCache::Streaming { outputs, .. } => outputs,
                        RowCache::Full { inputs } => inputs,
                    })
                    .collect();
                let (outs, valid) = pad_rings(&refs, d, device)?;
                pool(&outs, &valid, true)
            } else {
                Ok(out)
            }
        }
    }
}

/// `[rows, T, d]` outputs with validity `[rows, T]` -> `[rows, d]`: the last
/// position, or the mean over valid positions.
fn pool(out: &Tensor, valid: &Tensor, mean: bool) -> Result<Tensor> {
    let (_, t, _) = out.dims3()?;
    if mean {
        let m = valid.unsqueeze(D::Minus1)?;
        let sum = out.broadcast_mul(&m)?.sum(1)?;
        Ok(sum.broadcast_div(&valid.sum_keepdim(1)?.clamp(1.0, f64::MAX)?)?)
    } else {
        Ok(out.narrow(1, t - 1, 1)?.squeeze(1)?)
    }
}

/// The cold path of one temporal encoder: `x: [rows, T, d]` is the whole raw
/// history's inputs. Returns the pooled output `[rows, d]` and fresh caches.
fn cold_rebuild(
    enc: &TemporalEncoder,
    x: &Tensor,
    mean: bool,
    precision: CachePrecision,
) -> Result<(Tensor, Vec<RowCache>)> {
    let (rows, t, d) = x.dims3()?;
    let w = enc.config().window;
    let device = x.device();
    match enc.mode() {
        TemporalMode::FullWindow => {
            let n = t.min(w);
            let window = x.narrow(1, t - n, n)?.contiguous()?;
            let valid = Tensor::ones((rows, n), candle_core::DType::F32, device)?;
            let out = enc.forward_window(&window, &valid, Pass::Inference)?;
            let pooled = pool(&out, &valid, mean)?;
            let caches = window
                .to_vec3::<f32>()?
                .into_iter()
                .map(|row| {
                    let mut inputs = Ring::new(w, d);
                    row.iter().for_each(|v| inputs.push(v));
                    RowCache::Full { inputs }
                })
                .collect();
            Ok((pooled, caches))
        }
        TemporalMode::Streaming => {
            let valid = Tensor::ones((rows, t), candle_core::DType::F32, device)?;
            let (out, kvs) = enc.forward_banded(x, &valid, Pass::Inference)?;
            let n = t.min(w);
            let last = out.narrow(1, t - n, n)?.contiguous()?; // [rows, n, d]
            let pooled = pool(&last, &valid.narrow(1, t - n, n)?, mean)?;
            let keep = t.min(w - 1);
            let layer_rows: Vec<(RowSteps, RowSteps)> = kvs
                .iter()
                .map(|kv| {
                    Ok((
                        kv_rows(&kv.k.narrow(2, t - keep, keep)?)?,
                        kv_rows(&kv.v.narrow(2, t - keep, keep)?)?,
                    ))
                })
                .collect::<Result<_>>()?;
            let outs = last.to_vec3::<f32>()?;
            let caches = (0..rows)
                .map(|r| {
                    let mut keys: Vec<Ring> = Vec::new();
                    let mut values: Vec<Ring> = Vec::new();
                    for (k, v) in &layer_rows {
                        let mut kr = Ring::with_precision(w - 1, d, precision);
                        let mut vr = Ring::with_precision(w - 1, d, precision);
                        k[r].iter().for_each(|e| kr.push(e));
                        v[r].iter().for_each(|e| vr.push(e));
                        keys.push(kr);
                        values.push(vr);
                    }
                    // Only a mean over the window reads past outputs.
                    let mut outputs = Ring::with_precision(if mean { w } else { 0 }, d, precision);
                    outs[r].iter().for_each(|e| outputs.push(e));
                    debug_assert!(outs[r].iter().all(|e| e.len() == d));
                    RowCache::Streaming {
                        keys,
                        values,
                        outputs,
                    }
                })
                .collect();
            Ok((pooled, caches))
        }
    }
}

/// Fused embeddings of the given escort-tick rows, `[rows, d]`.
fn fuse(policy: &Policy, rows: &[&crate::encoding::EscortFeatures]) -> Result<Tensor> {
    let input = FusionInput::new(rows, policy.normalization(), policy.device())?;
    Ok(policy.fusion.forward(&input)?.0)
}

/// Adversary token embeddings, one per tick, `[ticks, d_opp]`.
fn adversary_tokens(policy: &Policy, ticks: &[&TickFeatures]) -> Result<Tensor> {
    let sets: Vec<&[[f32; crate::encoding::ADVERSARY_FEATURES]]> =
        ticks.iter().map(|t| &t.adversary[..]).collect();
    let batch = SetBatch::new(&sets, &policy.normalization().adversary, policy.device())?;
    policy.adversary_tokens.forward(&batch)
}

impl Policy {
    /// Acts for a batch of swarms whose newest tick has just been observed.
    /// Returns one action list per swarm, escorts in observation order. On
    /// error every swarm's cache is dropped (the next tick rebuilds it) and
    /// nothing is half-updated.
    ///
    /// A streaming inference policy runs the packed path
    /// ([`crate::packed`]): one pass for every swarm, warm or cold. Otherwise
    /// (full window, training kernels, or [`Policy::unpacked`]) candle runs
    /// it: one forward for all warm swarms, one per cold swarm. Both read
    /// and write the same caches.
    pub fn act_batch(
        &self,
        swarms: &mut [&mut SwarmState],
        mode: ActionMode<'_>,
    ) -> Result<Vec<Vec<Action>>> {
        Ok(self.act(swarms, mode, &[])?.0)
    }

    /// [`Policy::act_batch`], and for each swarm whose `asked` entry is
    /// true its escorts' attention on this tick (escorts in observation
    /// order; `None` for the others). The packed path records it from the
    /// weights it computes to act; candle's recomputes it per asking swarm
    /// with [`Policy::attention_reference`].
    pub fn act_batch_attending(
        &self,
        swarms: &mut [&mut SwarmState],
        mode: ActionMode<'_>,
        asked: &[bool],
    ) -> Result<(Vec<Vec<Action>>, Attended)> {
        if asked.len() != swarms.len() {
            return Err(Error::Shape(format!(
                "{} attention requests for {} swarms",
                asked.len(),
                swarms.len()
            )));
        }
        let (actions, mut attention) = self.act(swarms, mode, asked)?;
        attention.resize(swarms.len(), None);
        Ok((actions, attention))
    }

    /// The escorts' attention on the swarm's newest tick, recomputed from
    /// its raw history through candle (independent of its cache): the
    /// fusion's modality weights and each set's pooling weights on the
    /// tick, and the actor's last layer over the window the tick attends
    /// (the banded recompute when streaming). The reference the packed
    /// path's recording equals (`tests/attention.rs`).
    pub fn attention_reference(&self, swarm: &SwarmState) -> Result<Vec<AttentionWeights>> {
        let Some(newest) = swarm.raw.back() else {
            return Err(Error::Shape(
                "a swarm with no observation attends to nothing".into(),
            ));
        };
        let rows: Vec<&EscortFeatures> = newest.escorts.iter().collect();
        let input = FusionInput::new(&rows, self.normalization(), self.device())?;
        let alpha = self.fusion.forward(&input)?.1.to_vec2::<f32>()?;
        let f = &self.fusion;
        let pools = [
            (&f.radar, &input.radar),
            (&f.optical, &input.optical),
            (&f.friendly, &input.friendly),
            (&f.threats, &input.threats),
        ];
        let mut weights = Vec::with_capacity(pools.len());
        for (encoder, set) in pools {
            weights.push(encoder.weights(set)?.to_vec2::<f32>()?);
        }
        let temporal = if self.config().ablation.no_temporal {
            vec![Vec::new(); rows.len()]
        } else {
            let t = swarm.raw.len();
            let window = self.config().actor.window;
            let reach = match self.temporal() {
                TemporalMode::Streaming => self.escort_history_needed(),
                TemporalMode::FullWindow => window,
            };
            swarm.check_reach(reach)?;
            let ta = t.min(reach);
            let history: Vec<&EscortFeatures> = (0..swarm.escorts)
                .flat_map(|e| swarm.raw.range(t - ta..).map(move |tick| &tick.escorts[e]))
                .collect();
            let z = fuse(self, &history)?.reshape((swarm.escorts, ta, ()))?;
            let valid = Tensor::ones((swarm.escorts, ta), candle_core::DType::F32, self.device())?;
            let keys = ta.min(window);
            self.actor
                .last_attention(&z, &valid)?
                .narrow(2, ta - 1, 1)?
                .squeeze(2)?
                .narrow(2, ta - keys, keys)?
                .to_vec3::<f32>()?
        };
        Ok(rows
            .iter()
            .zip(alpha)
            .zip(temporal)
            .enumerate()
            .map(|(e, ((row, alpha), temporal))| {
                let lens = [
                    row.radar.len(),
                    row.optical.len(),
                    row.friendly.len(),
                    row.threats.len(),
                ];
                AttentionWeights {
                    modalities: alpha.try_into().expect("one weight per modality"),
                    entities: std::array::from_fn(|k| weights[k][e][..lens[k]].to_vec()),
                    temporal,
                }
            })
            .collect())
    }

    /// The act step; the attention of the swarms `asked` marks (empty when
    /// none is asked).
    fn act(
        &self,
        swarms: &mut [&mut SwarmState],
        mode: ActionMode<'_>,
        asked: &[bool],
    ) -> Result<(Vec<Vec<Action>>, Attended)> {
        if let Some(s) = swarms.iter().find(|s| s.raw.is_empty()) {
            return Err(Error::Shape(format!(
                "a swarm of {} escorts has no observation to act on",
                s.escorts
            )));
        }
        let asked = if asked.iter().any(|a| *a) { asked } else { &[] };
        let result = match self.packed() {
            Some(packed) => self.act_packed(packed, swarms, mode, asked),
            None => self.act_batch_inner(swarms, mode).and_then(|actions| {
                let attention = asked
                    .iter()
                    .zip(swarms.iter())
                    .map(|(&a, s)| a.then(|| self.attention_reference(s)).transpose())
                    .collect::<Result<_>>()?;
                Ok((actions, attention))
            }),
        };
        if result.is_err() {
            for s in swarms.iter_mut() {
                s.cache = None;
            }
        }
        result
    }

    /// The packed path: per swarm, what its cache rows need (one new tick
    /// when warm, the ticks missed when a few behind, the history when
    /// cold), gathered into one [`Step`] for every swarm.
    fn act_packed(
        &self,
        packed: &PackedPolicy,
        swarms: &mut [&mut SwarmState],
        mode: ActionMode<'_>,
        asked: &[bool],
    ) -> Result<(Vec<Vec<Action>>, Attended)> {
        let cfg = self.config();
        let (actor_history, opponent_history) = (packed.actor_history(), packed.opponent_history());
        let count = swarms.len();
        // Per swarm: ticks its actor and adversary rows bring.
        let mut plan: Vec<(usize, usize)> = Vec::with_capacity(count);
        for swarm in swarms.iter_mut() {
            let t = swarm.raw.len();
            swarm.check_reach(actor_history)?;
            // Warm (one new tick), or behind by a few ticks the service
            // skipped: those ticks are replayed against the cache, k warm
            // steps in one pass, instead of a rebuild.
            if let Some(lag) = swarm.lag(self) {
                let lag = lag as usize;
                if (1..actor_history.min(t + 1)).contains(&lag) {
                    plan.push((lag, lag));
                    continue;
                }
            }
            plan.push((t.min(actor_history), t.min(opponent_history)));
            let (a, o) = (&cfg.actor, &cfg.opponent);
            let precision = self.cache_precision();
            swarm.cache = Some(Cache {
                instance: self.instance(),
                consumed: swarm.pushed,
                escorts: (0..swarm.escorts)
                    .map(|_| RowCache::streaming(a.layers, a.window, a.d_model, false, precision))
                    .collect(),
                adversary: RowCache::streaming(o.layers, o.window, o.d_model, true, precision),
            });
        }

        // Tokens, escort-major within each swarm, oldest tick first.
        let rows: usize = swarms.iter().map(|s| s.escorts).sum();
        let tokens: usize = swarms.iter().zip(&plan).map(|(s, p)| s.escorts * p.0).sum();
        let adversary: usize = plan.iter().map(|p| p.1).sum();
        let mut actor_tokens: Vec<&EscortFeatures> = Vec::with_capacity(tokens);
        let mut adversary_sets: Vec<&[[f32; ADVERSARY_FEATURES]]> = Vec::with_capacity(adversary);
        let mut actor_spans = Vec::with_capacity(rows);
        let mut adversary_spans = Vec::with_capacity(count);
        let mut actor_rows: Vec<&mut RowCache> = Vec::with_capacity(rows);
        let mut adversary_rows: Vec<&mut RowCache> = Vec::with_capacity(count);
        let mut owners = Vec::with_capacity(rows);
        for (k, (swarm, &(na, no))) in swarms.iter_mut().zip(&plan).enumerate() {
            let SwarmState {
                raw,
                cache,
                escorts,
                ..
            } = &mut **swarm;
            let t = raw.len();
            for e in 0..*escorts {
                actor_spans.push(Span {
                    start: actor_tokens.len(),
                    len: na,
                });
                actor_tokens.extend(raw.range(t - na..).map(|tick| &tick.escorts[e]));
                owners.push(k);
            }
            adversary_spans.push(Span {
                start: adversary_sets.len(),
                len: no,
            });
            adversary_sets.extend(raw.range(t - no..).map(|tick| &tick.adversary[..]));
            let cache = cache.as_mut().expect("every swarm has a cache now");
            actor_rows.extend(cache.escorts.iter_mut());
            adversary_rows.push(&mut cache.adversary);
        }
        let mut recorder = (!asked.is_empty()).then(|| {
            let newest = actor_spans.iter().zip(&owners);
            Recorder::new(
                actor_tokens.len(),
                newest.map(|(span, &k)| (span.start + span.len - 1, asked[k])),
            )
        });
        let out = packed.step(Step {
            actor_tokens: &actor_tokens,
            actor_spans: &actor_spans,
            actor_rows: &mut actor_rows,
            adversary_sets: &adversary_sets,
            adversary_spans: &adversary_spans,
            adversary_rows: &mut adversary_rows,
            owners: &owners,
            normalization: self.normalization(),
            attention: recorder.as_mut(),
        })?;
        drop((actor_rows, adversary_rows, actor_tokens, adversary_sets));
        for swarm in swarms.iter_mut() {
            let pushed = swarm.pushed;
            if let Some(c) = swarm.cache.as_mut() {
                c.consumed = pushed;
            }
        }
        let attention = match recorder {
            None => Vec::new(),
            Some(r) => {
                let mut rows = r.rows.into_iter();
                swarms
                    .iter()
                    .map(|s| rows.by_ref().take(s.escorts).collect())
                    .collect()
            }
        };
        let actions = per_swarm(sample_actions(&out, cfg.action_head, mode), swarms);
        Ok((actions, attention))
    }

    fn act_batch_inner(
        &self,
        swarms: &mut [&mut SwarmState],
        mode: ActionMode<'_>,
    ) -> Result<Vec<Vec<Action>>> {
        let warm: Vec<usize> = (0..swarms.len())
            .filter(|&i| swarms[i].is_warm(self))
            .collect();
        // Per swarm: hidden states [escorts, d] and z_adv [1, d_opp].
        let mut hidden: Vec<Option<(Tensor, Tensor)>> = vec![None; swarms.len()];

        if !warm.is_empty() {
            let rows: Vec<&crate::encoding::EscortFeatures> = warm
                .iter()
                .flat_map(|&i| {
                    swarms[i]
                        .raw
                        .back()
                        .map(|t| t.escorts.iter())
                        .into_iter()
                        .flatten()
                })
                .collect();
            let z = fuse(self, &rows)?; // [R, d]
            let ticks: Vec<&TickFeatures> =
                warm.iter().filter_map(|&i| swarms[i].raw.back()).collect();
            let tokens = adversary_tokens(self, &ticks)?; // [S, d_opp]

            // Taken, not cloned: on error `act_batch` drops every cache anyway.
            let mut caches: Vec<(Vec<RowCache>, RowCache)> = warm
                .iter()
                .map(|&i| {
                    let c = swarms[i].cache.as_mut().expect("warm swarms have a cache");
                    let placeholder = RowCache::Full {
                        inputs: Ring::default(),
                    };
                    (
                        std::mem::take(&mut c.escorts),
                        std::mem::replace(&mut c.adversary, placeholder),
                    )
                })
                .collect();
            let h = {
                let mut refs: Vec<&mut RowCache> =
                    caches.iter_mut().flat_map(|(e, _)| e.iter_mut()).collect();
                self.actor_hidden(warm_step(&self.actor, &mut refs, &z, false)?, &z)
            };
            let z_adv = {
                let mut refs: Vec<&mut RowCache> = caches.iter_mut().map(|(_, a)| a).collect();
                warm_step(&self.opponent, &mut refs, &tokens, true)?
            };
            let mut at = 0;
            for (k, &i) in warm.iter().enumerate() {
                let e = swarms[i].escorts;
                hidden[i] = Some((h.narrow(0, at, e)?, z_adv.narrow(0, k, 1)?));
                at += e;
            }
            for (&i, (escorts, adversary)) in warm.iter().zip(caches) {
                let cache = swarms[i].cache.as_mut().expect("warm swarms have a cache");
                cache.escorts = escorts;
                cache.adversary = adversary;
                cache.consumed += 1;
            }
        }

        for i in 0..swarms.len() {
            if hidden[i].is_some() {
                continue;
            }
            let s = &mut *swarms[i];
            let t = s.raw.len();
            // The actor's reach (older ticks cannot change its output or
            // its cached keys and values); escort-major rows: escort e,
            // ticks t - ta..t.
            s.check_reach(self.escort_history_needed())?;
            let ta = t.min(self.escort_history_needed());
            let rows: Vec<&crate::encoding::EscortFeatures> = (0..s.escorts)
                .flat_map(|e| s.raw.range(t - ta..).map(move |tick| &tick.escorts[e]))
                .collect();
            let z = fuse(self, &rows)?.reshape((s.escorts, ta, ()))?;
            let ticks: Vec<&TickFeatures> = s.raw.iter().collect();
            let tokens = adversary_tokens(self, &ticks)?.unsqueeze(0)?; // [1, t, d_opp]
            let precision = self.cache_precision();
            let (h, escorts) = cold_rebuild(&self.actor, &z, false, precision)?;
            let h = self.actor_hidden(h, &z.narrow(1, ta - 1, 1)?.squeeze(1)?);
            let (z_adv, mut adversary) = cold_rebuild(&self.opponent, &tokens, true, precision)?;
            hidden[i] = Some((h, z_adv));
            s.cache = Some(Cache {
                instance: self.instance(),
                consumed: s.pushed,
                escorts,
                adversary: adversary.pop().expect("one adversary row"),
            });
        }

        let mut hs = Vec::with_capacity(swarms.len());
        let mut zs = Vec::with_capacity(swarms.len());
        let mut owner = Vec::new();
        for (i, hz) in hidden.into_iter().enumerate() {
            let (h, z) = hz.expect("every swarm computed");
            owner.extend(std::iter::repeat_n(i as u32, swarms[i].escorts));
            hs.push(h);
            zs.push(z);
        }
        let h = Tensor::cat(&hs, 0)?; // [R, d]
        let z_adv = Tensor::cat(&zs, 0)?; // [S, d_opp]
        let owner = Tensor::from_vec(owner, h.dim(0)?, self.device())?;
        let deltas = self.hyper.forward(&z_adv)?;
        let deltas = [deltas[0].select(&owner)?, deltas[1].select(&owner)?];
        let out = self
            .head
            .forward(&h, &deltas)?
            .flatten_all()?
            .to_vec1::<f32>()?; // [R * outputs]
        let head = self.config().action_head;
        Ok(per_swarm(sample_actions(&out, head, mode), swarms))
    }
}

/// Splits one action per escort row, swarms one after another, into one
/// list per swarm.
fn per_swarm(actions: Vec<Action>, swarms: &[&mut SwarmState]) -> Vec<Vec<Action>> {
    let mut rest = actions.into_iter();
    swarms
        .iter()
        .map(|s| rest.by_ref().take(s.escorts).collect())
        .collect()
}

/// Turns head outputs, rows one after another, into actions in `[-1, 1]`.
/// A Gaussian head's row is `[mean_thrust, mean_rudder, log_std_thrust,
/// log_std_rudder]` (means before the tanh); a discrete head's is one value
/// per grid action, and the action is the grid point of the largest
/// (`Sampled` draws from the softmax of the values, `Noisy` takes the
/// largest after adding the noise to each).
pub fn sample_actions(out: &[f32], head: ActionHead, mode: ActionMode<'_>) -> Vec<Action> {
    let width = head.outputs();
    debug_assert!(out.len().is_multiple_of(width));
    let rows = out.chunks_exact(width);
    if !head.is_gaussian() {
        let grid = |i: usize| {
            let (thrust, rudder) = head.grid_action(i).expect("an index inside the grid");
            Action { thrust, rudder }
        };
        return match mode {
            ActionMode::Deterministic => rows.map(|q| grid(argmax(q))).collect(),
            ActionMode::Sampled(rng) => rows
                .map(|q| {
                    let top = q[argmax(q)];
                    let w: Vec<f32> = q.iter().map(|v| (v - top).exp()).collect();
                    let mut u = rng.random::<f32>() * w.iter().sum::<f32>();
                    let pick = w
                        .iter()
                        .position(|wi| {
                            u -= wi;
                            u <= 0.0
                        })
                        .unwrap_or(width - 1);
                    grid(pick)
                })
                .collect(),
            ActionMode::Noisy(rng, noise) => rows
                .map(|q| {
                    let noisy: Vec<f32> = q
                        .iter()
                        .map(|v| v + noise * rng.sample::<f32, _>(StandardNormal))
                        .collect();
                    grid(argmax(&noisy))
                })
                .collect(),
            ActionMode::EpsilonGreedy(rng, epsilon) => rows
                .map(|q| {
                    if rng.random::<f32>() < epsilon {
                        grid(rng.random_range(0..width))
                    } else {
                        grid(argmax(q))
                    }
                })
                .collect(),
        };
    }
    match mode {
        ActionMode::Deterministic => rows
            .map(|r| Action {
                thrust: r[0].tanh(),
                rudder: r[1].tanh(),
            })
            .collect(),
        ActionMode::Sampled(rng) => rows
            .map(|r| {
                let mut draw = |mean: f32, log_std: f32| {
                    let eps: f32 = rng.sample(StandardNormal);
                    (mean + log_std.clamp(-5.0, 1.0).exp() * eps).tanh()
                };
                Action {
                    thrust: draw(r[0], r[2]),
                    rudder: draw(r[1], r[3]),
                }
            })
            .collect(),
        ActionMode::Noisy(rng, noise) => rows
            .map(|r| {
                let mut draw = |mean: f32| {
                    let eps: f32 = rng.sample(StandardNormal);
                    (mean + noise * eps).tanh()
                };
                Action {
                    thrust: draw(r[0]),
                    rudder: draw(r[1]),
                }
            })
            .collect(),
        ActionMode::EpsilonGreedy(rng, epsilon) => rows
            .map(|r| {
                if rng.random::<f32>() < epsilon {
                    Action {
                        thrust: rng.random_range(-1.0..=1.0),
                        rudder: rng.random_range(-1.0..=1.0),
                    }
                } else {
                    Action {
                        thrust: r[0].tanh(),
                        rudder: r[1].tanh(),
                    }
                }
            })
            .collect(),
    }
}

/// The index of the largest value (the first of equals).
fn argmax(values: &[f32]) -> usize {
    values
        .iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &v)| {
            if v > best.1 {
                (i, v)
            } else {
                best
            }
        })
        .0
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// `Noisy` explores around the deterministic action with its own
    /// deviation, whatever the head's; `Sampled` reads the head's.
    #[test]
    fn noisy_actions_spread_by_the_given_noise_not_the_heads_deviation() {
        // Mean 0.3 for both outputs, log deviations of the floor (-5).
        let row = [0.3f32, 0.3, -5.0, -5.0];
        let out: Vec<f32> = row.iter().copied().cycle().take(4 * 2000).collect();
        let spread = |actions: &[Action]| {
            let u: Vec<f64> = actions
                .iter()
                .map(|a| f64::from(a.thrust).atanh() - 0.3)
                .collect();
            (u.iter().map(|x| x * x).sum::<f64>() / u.len() as f64).sqrt()
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let g = ActionHead::Gaussian;
        let noisy = sample_actions(&out, g, ActionMode::Noisy(&mut rng, 0.2));
        let sampled = sample_actions(&out, g, ActionMode::Sampled(&mut rng));
        let fixed = sample_actions(&out, g, ActionMode::Deterministic);
        assert!((spread(&noisy) - 0.2).abs() < 0.02, "{}", spread(&noisy));
        assert!(spread(&sampled) < 0.02, "{}", spread(&sampled));
        assert!(fixed
            .iter()
            .all(|a| (a.thrust - 0.3f32.tanh()).abs() < 1e-6));
    }

    /// A discrete head acts at its largest value; with `epsilon` it draws
    /// uniformly over the grid that often, and only grid actions.
    #[test]
    fn a_discrete_head_acts_at_its_largest_value_or_explores_the_grid() {
        let head = ActionHead::Discrete {
            thrust_levels: 3,
            rudder_levels: 3,
        };
        // The largest of 9 values is index 5: thrust 0, rudder 1.
        let row = [0.0f32, 0.1, 0.2, 0.3, 0.4, 2.0, 0.5, 0.6, 0.7];
        let out: Vec<f32> = row.iter().copied().cycle().take(9 * 4000).collect();
        let fixed = sample_actions(&out, head, ActionMode::Deterministic);
        assert!(fixed.iter().all(|a| a.thrust == 0.0 && a.rudder == 1.0));
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let explored = sample_actions(&out, head, ActionMode::EpsilonGreedy(&mut rng, 0.3));
        let off = explored
            .iter()
            .filter(|a| !(a.thrust == 0.0 && a.rudder == 1.0))
            .count() as f64
            / explored.len() as f64;
        // 0.3 of draws are uniform, 8 in 9 of those land off the best.
        assert!((off - 0.3 * 8.0 / 9.0).abs() < 0.03, "{off}");
        assert!(explored.iter().all(|a| head
            .grid_index(a.thrust, a.rudder)
            .and_then(|i| head.grid_action(i))
            == Some((a.thrust, a.rudder))));
        let greedy = sample_actions(&out, head, ActionMode::EpsilonGreedy(&mut rng, 0.0));
        assert_eq!(greedy, fixed);
    }
}
