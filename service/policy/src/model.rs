//! The Adv-TransAC networks (paper 3.4.1-3.4.2): masked set encoders per
//! modality, the modality-attention fusion, the shared transformer actor with
//! its action head, the opponent encoder and the hypernetwork that adds
//! `scale * delta` to the head's two layers.
//!
//! Weights belong to the caller: the service builds [`Policy`] from
//! memory-mapped safetensors, the trainer from a `VarMap`, both through
//! [`Policy::new`].

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use candle_core::{Device, Tensor, D};
use candle_nn::VarBuilder;

use crate::cache::CachePrecision;
use crate::config::{ModelConfig, TemporalMode};
use crate::encoding::{
    FusionInput, Normalization, SetBatch, ADVERSARY_FEATURES, EGO_FEATURES, FRIENDLY_FEATURES,
    OPTICAL_FEATURES, RADAR_FEATURES, TACTICAL_FEATURES, THREAT_FEATURES,
};
use crate::matrix::WeightPrecision;
use crate::nn::{softmax, Kernels, Linear, Mlp};
use crate::packed::{PackedPolicy, Parts, SetParts};
use crate::temporal::TemporalEncoder;
use crate::Result;

/// Encodes a variable-size set: a per-element MLP, then attention pooling
/// (a learned score per element, softmax over the set's real elements, the
/// weighted sum), plus a learned `empty` embedding for rows whose set is
/// empty (an empty set is information, not a zero vector). Pooling lets the
/// encoder pick out the element that matters (the closest threat, the
/// friend on a collision course) where a mean blurs it with the rest; it is
/// invariant to the order of the elements. With
/// [`Ablation::mean_pooling`](crate::Ablation) the weights are uniform (the
/// mean), the score unused.
#[derive(Debug, Clone)]
pub struct SetEncoder {
    pub(crate) element: Mlp,
    pub(crate) score: Linear,
    pub(crate) empty: Tensor,
    pub(crate) mean: bool,
    pub(crate) kernels: Kernels,
}

impl SetEncoder {
    /// Elements of `features` values into `d` wide embeddings.
    pub fn new(
        features: usize,
        d: usize,
        cfg: &ModelConfig,
        vb: VarBuilder,
        kernels: Kernels,
    ) -> Result<Self> {
        Ok(Self {
            element: Mlp::new(features, d, d, cfg.activation, vb.pp("element"), kernels)?,
            score: Linear::new(d, 1, vb.pp("score"), kernels)?,
            mean: cfg.ablation.mean_pooling,
            kernels,
            empty: vb.get_with_hints(
                d,
                "empty",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
        })
    }

    /// `set.features: [N, S, F]`, `set.mask: [N, S]` -> `[N, d]`.
    pub fn forward(&self, set: &SetBatch) -> Result<Tensor> {
        let h = self.element.forward(&set.features)?; // [N, S, d]
        let weight = self.pooling(&h, set)?.unsqueeze(D::Minus1)?; // [N, S, 1]
        let count = set.mask.sum_keepdim(1)?; // [N, 1]
        let is_empty = count.eq(0.0)?.to_dtype(h.dtype())?; // [N, 1]
        let empty = is_empty.broadcast_mul(&self.empty.unsqueeze(0)?)?;
        let pooled = h.broadcast_mul(&weight)?.sum(1)?; // [N, d]
        Ok(pooled.broadcast_add(&empty)?)
    }

    /// The pooling weights `[N, S]` over each row's elements: they sum to 1
    /// over a row's real elements, padding and empty rows get 0. What the
    /// service reports as entity attention ([`crate::attention`]).
    pub fn weights(&self, set: &SetBatch) -> Result<Tensor> {
        self.pooling(&self.element.forward(&set.features)?, set)
    }

    /// The pooling weights for element embeddings `h: [N, S, d]`.
    fn pooling(&self, h: &Tensor, set: &SetBatch) -> Result<Tensor> {
        if self.mean {
            let count = set.mask.sum_keepdim(1)?; // [N, 1]
            return Ok(set.mask.broadcast_div(&count.clamp(1.0, f64::INFINITY)?)?);
        }
        let score = self.score.forward(h)?.squeeze(D::Minus1)?; // [N, S]
                                                                // Padding scores MASKED, so it gets exactly zero weight after the softmax.
        let pad = ((set.mask.neg()? + 1.0)? * f64::from(crate::nn::MASKED))?; // [N, S]: 0 or MASKED
        let weight = softmax(&(score + pad)?, self.kernels)?; // [N, S]
        Ok((weight * &set.mask)?) // 0 for empty rows
    }
}

/// The multi-modal fusion encoder: `e_m = Enc_m(o_m)`,
/// `alpha = softmax(W [e_1..e_M] + b)`, `z = sum_m alpha_m e_m`.
#[derive(Debug, Clone)]
pub struct FusionEncoder {
    pub(crate) ego: Mlp,
    pub(crate) radar: SetEncoder,
    pub(crate) optical: SetEncoder,
    pub(crate) friendly: SetEncoder,
    pub(crate) threats: SetEncoder,
    pub(crate) tactical: Mlp,
    /// The modality attention `[M*d -> M]` (weights `attention`), or with
    /// [`Ablation::no_fusion`](crate::Ablation) the concatenation's
    /// projection `[M*d -> d]` (weights `concat`).
    pub(crate) attention: Linear,
    /// [`Ablation::no_fusion`](crate::Ablation): `z = W [e_1..e_M] + b`.
    pub(crate) concat: bool,
    /// [`Ablation::no_tactics`](crate::Ablation): the tactical encoder sees zeros.
    pub(crate) no_tactics: bool,
    pub(crate) kernels: Kernels,
}

pub use crate::config::MODALITIES;

impl FusionEncoder {
    /// Builds the encoders; weights `ego`, `radar`, `optical`, `friendly`,
    /// `threats`, `tactical`, `attention`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        let d = cfg.actor.d_model;
        Ok(Self {
            ego: Mlp::new(EGO_FEATURES, d, d, cfg.activation, vb.pp("ego"), kernels)?,
            radar: SetEncoder::new(RADAR_FEATURES, d, cfg, vb.pp("radar"), kernels)?,
            optical: SetEncoder::new(OPTICAL_FEATURES, d, cfg, vb.pp("optical"), kernels)?,
            friendly: SetEncoder::new(FRIENDLY_FEATURES, d, cfg, vb.pp("friendly"), kernels)?,
            threats: SetEncoder::new(THREAT_FEATURES, d, cfg, vb.pp("threats"), kernels)?,
            tactical: Mlp::new(
                TACTICAL_FEATURES,
                d,
                d,
                cfg.activation,
                vb.pp("tactical"),
                kernels,
            )?,
            attention: if cfg.ablation.no_fusion {
                Linear::new(MODALITIES * d, d, vb.pp("concat"), kernels)?
            } else {
                Linear::new(MODALITIES * d, MODALITIES, vb.pp("attention"), kernels)?
            },
            concat: cfg.ablation.no_fusion,
            no_tactics: cfg.ablation.no_tactics,
            kernels,
        })
    }

    /// Fused embeddings `[N, d]` and modality weights `[N, MODALITIES]`
    /// (uniform when the modalities are concatenated).
    pub fn forward(&self, input: &FusionInput) -> Result<(Tensor, Tensor)> {
        let tactical = if self.no_tactics {
            input.tactical.zeros_like()?
        } else {
            input.tactical.clone()
        };
        let e = Tensor::stack(
            &[
                self.ego.forward(&input.ego)?,
                self.radar.forward(&input.radar)?,
                self.optical.forward(&input.optical)?,
                self.friendly.forward(&input.friendly)?,
                self.threats.forward(&input.threats)?,
                self.tactical.forward(&tactical)?,
            ],
            1,
        )?; // [N, M, d]
        let (n, m, d) = e.dims3()?;
        if self.concat {
            let z = self.attention.forward(&e.reshape((n, m * d))?)?;
            let alpha = Tensor::full(1.0 / m as f32, (n, m), e.device())?;
            return Ok((z, alpha));
        }
        let alpha = softmax(
            &self.attention.forward(&e.reshape((n, m * d))?)?,
            self.kernels,
        )?; // [N, M]
        let z = e.broadcast_mul(&alpha.unsqueeze(D::Minus1)?)?.sum(1)?; // [N, d]
        Ok((z, alpha))
    }
}

/// Low-rank additive deltas for one linear layer, per row:
/// `delta_W = A B^T` (`A: [N, out, r]`, `B: [N, in, r]`), `delta_b: [N, out]`.
#[derive(Debug, Clone)]
pub struct LayerDelta {
    a: Tensor,
    b: Tensor,
    bias: Tensor,
}

impl LayerDelta {
    /// Keeps the rows at `index` (e.g. one row per escort from per-swarm deltas).
    pub fn select(&self, index: &Tensor) -> Result<Self> {
        Ok(Self {
            a: self.a.index_select(index, 0)?,
            b: self.b.index_select(index, 0)?,
            bias: self.bias.index_select(index, 0)?,
        })
    }

    /// `x [N, in]` through the delta alone: `(x B) A^T + delta_b` -> `[N, out]`.
    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let xb = x.unsqueeze(1)?.matmul(&self.b)?; // [N, 1, r]
        let y = xb.matmul(&self.a.t()?)?.squeeze(1)?; // [N, out]
        Ok((y + &self.bias)?)
    }
}

/// The hypernetwork (meta-policy regulator): `delta_theta = HyperNet(z_adv)`
/// for the action head's two layers.
#[derive(Debug, Clone)]
pub struct HyperNet {
    pub(crate) mlp: Mlp,
    pub(crate) shapes: [(usize, usize); 2],
    pub(crate) rank: usize,
}

impl HyperNet {
    fn new(cfg: &ModelConfig, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        let shapes = [
            (cfg.actor.d_model, cfg.head_hidden),
            (cfg.head_hidden, cfg.action_head.outputs()),
        ];
        let r = cfg.hyper_rank;
        let outputs: usize = shapes.iter().map(|(i, o)| r * (i + o) + o).sum();
        Ok(Self {
            mlp: Mlp::new(
                cfg.opponent.d_model,
                cfg.hyper_hidden,
                outputs,
                cfg.activation,
                vb.pp("mlp"),
                kernels,
            )?,
            shapes,
            rank: r,
        })
    }

    /// `z_adv: [S, d_opp]` -> deltas of head layers 1 and 2, per row of `z_adv`.
    pub fn forward(&self, z_adv: &Tensor) -> Result<[LayerDelta; 2]> {
        let out = self.mlp.forward(z_adv)?; // [S, outputs]
        let s = out.dim(0)?;
        let r = self.rank;
        let mut at = 0;
        let mut take = |len: usize| -> Result<Tensor> {
            let t = out.narrow(1, at, len)?.contiguous()?;
            at += len;
            Ok(t)
        };
        let mut layer = |(i, o): (usize, usize)| -> Result<LayerDelta> {
            Ok(LayerDelta {
                a: take(o * r)?.reshape((s, o, r))?,
                b: take(i * r)?.reshape((s, i, r))?,
                bias: take(o)?,
            })
        };
        Ok([layer(self.shapes[0])?, layer(self.shapes[1])?])
    }
}

pub use crate::config::ACTION_OUTPUTS;

/// The actor's MLP head: `fc2(act(fc1(h)))`, each layer with its
/// hypernetwork delta (scaled by zero under
/// [`Ablation::no_opponent`](crate::Ablation)).
#[derive(Debug, Clone)]
pub struct ActionHead {
    pub(crate) fc1: Linear,
    pub(crate) fc2: Linear,
    pub(crate) scale: f64,
    pub(crate) cfg: ModelConfig,
}

impl ActionHead {
    fn new(cfg: &ModelConfig, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(cfg.actor.d_model, cfg.head_hidden, vb.pp("fc1"), kernels)?,
            fc2: Linear::new(
                cfg.head_hidden,
                cfg.action_head.outputs(),
                vb.pp("fc2"),
                kernels,
            )?,
            scale: f64::from(cfg.effective_hyper_scale()),
            cfg: cfg.clone(),
        })
    }

    /// `h: [N, d]` with per-row deltas -> `[N, outputs]` (the config's
    /// [`ActionHead::outputs`](crate::config::ActionHead::outputs)).
    pub fn forward(&self, h: &Tensor, delta: &[LayerDelta; 2]) -> Result<Tensor> {
        let y1 = (self.fc1.forward(h)? + (delta[0].apply(h)? * self.scale)?)?;
        let y1 = crate::nn::activate(&y1, self.cfg.activation)?;
        Ok((self.fc2.forward(&y1)? + (delta[1].apply(&y1)? * self.scale)?)?)
    }
}

static NEXT_INSTANCE: AtomicU64 = AtomicU64::new(1);

/// The whole Adv-TransAC policy: everything the service needs for `Act` and
/// the trainer needs for the actor side of learning.
#[derive(Debug, Clone)]
pub struct Policy {
    cfg: ModelConfig,
    /// Fusion encoder (weights `fusion.*`).
    pub fusion: FusionEncoder,
    /// The actor's temporal transformer (weights `actor.*`).
    pub actor: TemporalEncoder,
    /// The action head (weights `head.*`).
    pub head: ActionHead,
    /// Adversary token set encoder (weights `opponent_tokens.*`).
    pub adversary_tokens: SetEncoder,
    /// The opponent encoder's transformer (weights `opponent.*`).
    pub opponent: TemporalEncoder,
    /// The hypernetwork (weights `hyper.*`).
    pub hyper: HyperNet,
    normalization: Normalization,
    device: Device,
    instance: u64,
    /// The same weights packed for the act step (inference kernels, streaming).
    packed: Option<Arc<PackedPolicy>>,
    /// How the swarm caches this policy makes store their vectors.
    cache_precision: CachePrecision,
}

impl Policy {
    /// Builds the policy for inference (fused kernels), its weights also
    /// packed for the act step when it is a streaming policy.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let mut policy = Self::with_kernels(cfg, vb, Kernels::Fused)?;
        policy.packed =
            PackedPolicy::pack(cfg, &policy.parts(), WeightPrecision::F32)?.map(Arc::new);
        Ok(policy)
    }

    /// The networks, for [`PackedPolicy::pack`].
    fn parts(&self) -> Parts<'_> {
        fn set(s: &SetEncoder) -> SetParts<'_> {
            SetParts {
                element: &s.element,
                score: &s.score,
                empty: &s.empty,
                mean: s.mean,
            }
        }
        let f = &self.fusion;
        Parts {
            ego: &f.ego,
            radar: set(&f.radar),
            optical: set(&f.optical),
            friendly: set(&f.friendly),
            threats: set(&f.threats),
            tactical: &f.tactical,
            no_tactics: f.no_tactics,
            concat: f.concat,
            attention: &f.attention,
            actor: &self.actor,
            adversary_tokens: set(&self.adversary_tokens),
            opponent: &self.opponent,
            hyper: &self.hyper.mlp,
            head_fc1: &self.head.fc1,
            head_fc2: &self.head.fc2,
        }
    }

    /// Builds the policy with the given kernels; training needs [`Kernels::Composed`].
    pub fn with_kernels(cfg: &ModelConfig, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        cfg.validate()?;
        let device = vb.device().clone();
        Ok(Self {
            fusion: FusionEncoder::new(cfg, vb.pp("fusion"), kernels)?,
            actor: TemporalEncoder::new(
                &cfg.actor,
                cfg.temporal,
                cfg.activation,
                vb.pp("actor"),
                kernels,
            )?,
            head: ActionHead::new(cfg, vb.pp("head"), kernels)?,
            adversary_tokens: SetEncoder::new(
                ADVERSARY_FEATURES,
                cfg.opponent.d_model,
                cfg,
                vb.pp("opponent_tokens"),
                kernels,
            )?,
            opponent: TemporalEncoder::new(
                &cfg.opponent,
                cfg.temporal,
                cfg.activation,
                vb.pp("opponent"),
                kernels,
            )?,
            hyper: HyperNet::new(cfg, vb.pp("hyper"), kernels)?,
            cfg: cfg.clone(),
            normalization: Normalization::default(),
            device,
            instance: NEXT_INSTANCE.fetch_add(1, Ordering::Relaxed),
            packed: None,
            cache_precision: CachePrecision::F32,
        })
    }

    /// The same policy acting through candle only: the reference the packed
    /// path is checked against. It keeps the instance, so both read and
    /// write the same swarm caches.
    pub fn unpacked(mut self) -> Self {
        self.packed = None;
        self
    }

    /// The same weights making swarm caches that store their keys, values
    /// and outputs at `precision` (both act paths honour it). A new
    /// instance: caches made before belong to the old one and are rebuilt
    /// at their next tick, so a swarm never mixes two precisions.
    pub fn with_cache_precision(mut self, precision: CachePrecision) -> Self {
        if precision != self.cache_precision {
            self.cache_precision = precision;
            self.instance = NEXT_INSTANCE.fetch_add(1, Ordering::Relaxed);
        }
        self
    }

    /// How this policy's swarm caches store their vectors.
    pub fn cache_precision(&self) -> CachePrecision {
        self.cache_precision
    }

    /// The same weights with the packed act step's copy stored at
    /// `precision` (the candle networks, the reference and the training
    /// path, keep the checkpoint's `f32`). A new instance: caches made
    /// before hold keys and values of the other rounding and are rebuilt
    /// at their next tick. A full-window policy has no packed step and is
    /// returned as it is.
    pub fn with_weight_precision(mut self, precision: WeightPrecision) -> Result<Self> {
        if precision != self.weight_precision() {
            if let Some(packed) = PackedPolicy::pack(&self.cfg, &self.parts(), precision)? {
                self.packed = Some(Arc::new(packed));
                self.instance = NEXT_INSTANCE.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(self)
    }

    /// How the packed act step stores its weights (`F32` without one).
    pub fn weight_precision(&self) -> WeightPrecision {
        self.packed
            .as_ref()
            .map_or(WeightPrecision::F32, |p| p.precision())
    }

    /// The packed weights [`Policy::act_batch`] runs on, if any.
    pub fn packed(&self) -> Option<&PackedPolicy> {
        self.packed.as_deref()
    }

    /// The same weights standardizing observations with `normalization`.
    pub fn with_normalization(mut self, normalization: Normalization) -> Result<Self> {
        normalization.validate()?;
        self.normalization = normalization;
        Ok(self)
    }

    /// The observation normalization statistics.
    pub fn normalization(&self) -> &Normalization {
        &self.normalization
    }

    /// The architecture.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A process-unique id of this set of weights: caches built by one
    /// instance are never used by another.
    pub fn instance(&self) -> u64 {
        self.instance
    }

    /// What the action head reads for each row: the actor transformer's
    /// output, or under [`Ablation::no_temporal`](crate::Ablation) the
    /// current tick's fused embedding `z` (the same shape).
    pub(crate) fn actor_hidden(&self, transformed: Tensor, z: &Tensor) -> Tensor {
        if self.cfg.ablation.no_temporal {
            z.clone()
        } else {
            transformed
        }
    }

    /// The temporal mode of both transformers.
    pub fn temporal(&self) -> TemporalMode {
        self.cfg.temporal
    }

    /// Raw ticks whose escort features a swarm must keep: the actor's
    /// receptive field (its newest output and every key and value it caches
    /// depend on no older tick).
    pub fn escort_history_needed(&self) -> usize {
        self.cfg.actor.receptive_field(self.cfg.temporal)
    }

    /// Raw ticks a swarm must keep to rebuild its caches exactly: the
    /// receptive field of the actor's newest output, and of the opponent
    /// encoder's mean over its window.
    pub fn history_needed(&self) -> usize {
        let actor = self.cfg.actor.receptive_field(self.cfg.temporal);
        let o = &self.cfg.opponent;
        let opponent = match self.cfg.temporal {
            TemporalMode::FullWindow => o.window,
            TemporalMode::Streaming => o.receptive_field(self.cfg.temporal) + o.window - 1,
        };
        actor.max(opponent)
    }
}
