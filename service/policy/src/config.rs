//! The typed architecture configuration of the Adv-TransAC model, with the
//! paper's sizes (Table 1) as one preset and a CPU preset that trains on two
//! cores as another. A checkpoint carries its configuration.

use domain::tactics::{Doctrine, Platform};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Modalities the fusion encoder fuses: ego, radar, optical, friendly,
/// threats (the swarm's fused attacker picture from the escort) and
/// tactical (the doctrine's picture for the escort).
pub const MODALITIES: usize = 6;

/// Outputs of the Gaussian action head: mean thrust, mean rudder, and their log deviations.
pub const ACTION_OUTPUTS: usize = 4;

/// What the action head's outputs are. A checkpoint carries it, so both
/// act paths (candle and packed) and the trainer read the same outputs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ActionHead {
    /// A squashed Gaussian over thrust and rudder ([`ACTION_OUTPUTS`]
    /// outputs: the two means before the tanh and their log deviations):
    /// the actor of Adv-TransAC and of every actor-critic baseline.
    #[default]
    Gaussian,
    /// One value per action of a discrete set, the grid of
    /// `thrust_levels` evenly spaced thrusts times `rudder_levels` evenly
    /// spaced rudders over `[-1, 1]` (both ends included), thrust major:
    /// the per-agent utilities of a value-based learner (QMIX). The action
    /// taken is the grid point of the largest value.
    Discrete {
        /// Thrust levels, at least 2 (`-1` and `1`).
        thrust_levels: usize,
        /// Rudder levels, at least 2.
        rudder_levels: usize,
    },
}

impl ActionHead {
    /// Whether this is the Gaussian head (the default, not written to a manifest).
    pub fn is_gaussian(&self) -> bool {
        *self == Self::Gaussian
    }

    /// Outputs per escort row.
    pub fn outputs(&self) -> usize {
        self.levels().map_or(ACTION_OUTPUTS, |(t, r)| t * r)
    }

    /// `(thrust_levels, rudder_levels)` of a discrete head.
    fn levels(&self) -> Option<(usize, usize)> {
        match *self {
            Self::Gaussian => None,
            Self::Discrete {
                thrust_levels,
                rudder_levels,
            } => Some((thrust_levels, rudder_levels)),
        }
    }

    /// `(thrust, rudder)` of the discrete action `index` (`None` for the
    /// Gaussian head or an index past the grid).
    pub fn grid_action(&self, index: usize) -> Option<(f32, f32)> {
        let (thrust, rudder) = self.levels()?;
        (index < thrust * rudder)
            .then(|| (level(index / rudder, thrust), level(index % rudder, rudder)))
    }

    /// The index of the grid point nearest `(thrust, rudder)` (`None` for
    /// the Gaussian head): what a replayed action was, for a discrete head.
    pub fn grid_index(&self, thrust: f32, rudder: f32) -> Option<usize> {
        let (thrust_levels, rudder_levels) = self.levels()?;
        let nearest = |x: f32, n: usize| {
            let i = ((x.clamp(-1.0, 1.0) + 1.0) * 0.5 * (n - 1) as f32).round();
            (i as usize).min(n - 1)
        };
        Some(nearest(thrust, thrust_levels) * rudder_levels + nearest(rudder, rudder_levels))
    }

    fn validate(&self) -> Result<()> {
        if let Some((thrust_levels, rudder_levels)) = self.levels() {
            if thrust_levels < 2 || rudder_levels < 2 || thrust_levels * rudder_levels > 1024 {
                return Err(Error::Config(format!(
                    "action_head: a discrete head needs at least 2 levels per output and at most 1024 actions, got {thrust_levels} x {rudder_levels}"
                )));
            }
        }
        Ok(())
    }
}

/// Level `i` of `n` evenly spaced over `[-1, 1]`.
fn level(i: usize, n: usize) -> f32 {
    -1.0 + 2.0 * i as f32 / (n - 1) as f32
}

/// The doctrine and platform the tactical modality computes its picture
/// with ([`domain::tactics::picture`]). A checkpoint carries them, so the
/// service encodes exactly what the trainer encoded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TacticsConfig {
    /// The doctrine's ten constants.
    pub doctrine: Doctrine,
    /// The escorts' top speed and intercept radius.
    pub platform: Platform,
}

impl Default for TacticsConfig {
    /// The default doctrine on the simulator's default escort (17 m/s, 100 m intercept radius).
    fn default() -> Self {
        Self {
            doctrine: Doctrine::default(),
            platform: Platform {
                max_speed_mps: 17.0,
                intercept_radius_m: 100.0,
            },
        }
    }
}

/// How the temporal transformers (actor and opponent encoder) see their window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TemporalMode {
    /// The paper's form: every tick recomputes the whole window of the last
    /// `window` fused embeddings with bidirectional attention and a learned
    /// additive positional encoding.
    FullWindow,
    /// Causal sliding-window attention (each token attends to itself and the
    /// `window - 1` tokens before it) with ALiBi relative-position biases, so a
    /// tick computes only the newest token per layer against cached keys and
    /// values. Equal to the banded full recompute of the same causal model.
    Streaming,
}

/// Activation of the transformer feed-forward blocks and MLPs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// ReLU: the default; candle's erf GELU costs about 60x more on this CPU.
    Relu,
    /// GELU (erf form), as in PyTorch's `nn.GELU()`.
    Gelu,
}

/// Parts of the architecture switched off, to measure what each earns (the
/// paper's Table 4). The default, everything on, is the full model; a
/// checkpoint carries its ablation, so the service serves what was trained.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ablation {
    /// Set encoders pool their elements by the mean instead of attention
    /// (no entity attention): the closest threat is blurred with the rest.
    pub mean_pooling: bool,
    /// The tactical modality sees zeros instead of the doctrine's picture
    /// (its encoder keeps its weights, so only the information is gone).
    pub no_tactics: bool,
    /// No multi-modal attention fusion: the six modality embeddings are
    /// concatenated and projected to `d_model` by one linear layer (weights
    /// `fusion.concat` in place of `fusion.attention`), the paper's
    /// "feature stitching".
    pub no_fusion: bool,
    /// No temporal transformer: the action head reads the fused embedding
    /// of the current tick, so the actor sees one tick and no history. The
    /// actor's transformer weights stay in the checkpoint and its caches
    /// are kept (both act paths stay one mechanism), but nothing reads its
    /// output: they get no gradient and count as dead in
    /// [`ModelConfig::is_dead_weight`].
    pub no_temporal: bool,
    /// No opponent encoder and hypernetwork: the action head keeps its own
    /// weights (the hypernetwork's update is scaled by zero), so the policy
    /// cannot adapt to the attackers' history. The opponent encoder and
    /// hypernetwork weights stay, dead, as for `no_temporal`.
    pub no_opponent: bool,
}

impl Ablation {
    /// Fusion, temporal transformer and opponent encoder off: the
    /// modalities concatenated and projected, the head on the current tick
    /// alone, its own weights; a perceptron over one tick's encoded
    /// features (the MAPPO and MADDPG baselines' actor).
    pub fn mlp_actor() -> Self {
        Self::default()
            .without(Part::Fusion)
            .without(Part::Temporal)
            .without(Part::OpponentEncoder)
    }

    /// Whether the head reads the current tick alone (temporal transformer
    /// and opponent encoder both off): no history changes an action.
    pub fn current_tick_only(&self) -> bool {
        self.is_off(Part::Temporal) && self.is_off(Part::OpponentEncoder)
    }

    /// Nothing switched off.
    pub fn is_full_model(&self) -> bool {
        *self == Self::default()
    }

    /// The same ablation with `part` switched off too.
    pub fn without(mut self, part: Part) -> Self {
        match part {
            Part::EntityAttention => self.mean_pooling = true,
            Part::Tactics => self.no_tactics = true,
            Part::Fusion => self.no_fusion = true,
            Part::Temporal => self.no_temporal = true,
            Part::OpponentEncoder => self.no_opponent = true,
        }
        self
    }

    /// Whether `part` is switched off.
    pub fn is_off(&self, part: Part) -> bool {
        match part {
            Part::EntityAttention => self.mean_pooling,
            Part::Tactics => self.no_tactics,
            Part::Fusion => self.no_fusion,
            Part::Temporal => self.no_temporal,
            Part::OpponentEncoder => self.no_opponent,
        }
    }

    /// The parts switched off, in [`Part::ALL`]'s order.
    pub fn parts(&self) -> Vec<Part> {
        Part::ALL.into_iter().filter(|&p| self.is_off(p)).collect()
    }
}

/// One part of the architecture an [`Ablation`] can switch off, by the
/// name the command lines use (`--ablate temporal`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Part {
    /// Attention pooling in the set encoders (`entity-attention`).
    EntityAttention,
    /// The tactical modality's picture (`tactics`).
    Tactics,
    /// The multi-modal attention fusion (`fusion`).
    Fusion,
    /// The actor's temporal transformer (`temporal`).
    Temporal,
    /// The opponent encoder and its hypernetwork (`opponent-encoder`).
    OpponentEncoder,
}

impl Part {
    /// Every part, in the order tables list them.
    pub const ALL: [Part; 5] = [
        Part::Fusion,
        Part::Temporal,
        Part::OpponentEncoder,
        Part::Tactics,
        Part::EntityAttention,
    ];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Part::EntityAttention => "entity-attention",
            Part::Tactics => "tactics",
            Part::Fusion => "fusion",
            Part::Temporal => "temporal",
            Part::OpponentEncoder => "opponent-encoder",
        }
    }
}

impl std::fmt::Display for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Part {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Part::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Part::ALL.iter().map(|p| p.name()).collect();
                Error::Config(format!(
                    "unknown part {s:?} (expected one of {})",
                    names.join(", ")
                ))
            })
    }
}

/// One temporal transformer encoder (the actor's or the opponent encoder's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    /// Encoder layers.
    pub layers: usize,
    /// Model width.
    pub d_model: usize,
    /// Attention heads; must divide `d_model`.
    pub heads: usize,
    /// Feed-forward hidden width.
    pub d_ff: usize,
    /// Window length k: ticks of history the transformer attends over.
    pub window: usize,
    /// Dropout probability (training only).
    pub dropout: f32,
}

impl TransformerConfig {
    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.heads
    }

    /// Raw ticks whose observations influence the newest output: the window
    /// for [`TemporalMode::FullWindow`], `layers * (window - 1) + 1` for
    /// [`TemporalMode::Streaming`] (each layer reaches `window - 1` ticks further back).
    pub fn receptive_field(&self, mode: TemporalMode) -> usize {
        match mode {
            TemporalMode::FullWindow => self.window,
            TemporalMode::Streaming => self.layers * (self.window - 1) + 1,
        }
    }

    fn validate(&self, what: &str) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("{what}: {m}")));
        if self.layers == 0 || self.d_model == 0 || self.heads == 0 || self.d_ff == 0 {
            return bad("layers, d_model, heads and d_ff must be positive".into());
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return bad(format!(
                "heads ({}) must divide d_model ({})",
                self.heads, self.d_model
            ));
        }
        if self.window < 2 {
            return bad(format!("window must be at least 2, got {}", self.window));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout must be in [0, 1), got {}", self.dropout));
        }
        Ok(())
    }
}

/// The whole model's architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Preset name this configuration came from (informational).
    pub name: String,
    /// Full-window (paper) or streaming temporal attention, for both transformers.
    pub temporal: TemporalMode,
    /// Feed-forward activation.
    pub activation: Activation,
    /// The actor's temporal transformer; its `d_model` is also the fusion
    /// embedding size d_e.
    pub actor: TransformerConfig,
    /// The opponent encoder's transformer over the adversary history.
    pub opponent: TransformerConfig,
    /// Hidden width of the actor's action head (its two last layers, which the
    /// hypernetwork modulates).
    pub head_hidden: usize,
    /// Hidden width of the hypernetwork.
    pub hyper_hidden: usize,
    /// Rank of the hypernetwork's weight deltas: `delta_W = A B^T` with
    /// `A: [out, r]`, `B: [in, r]`, so the hypernetwork stays small at paper
    /// size (a full delta of the head would need ~17M outputs per swarm).
    pub hyper_rank: usize,
    /// The scale of the hypernetwork's additive update, `theta' = theta + scale * delta`
    /// (paper: 0.1).
    pub hyper_scale: f32,
    /// The doctrine behind the tactical modality.
    pub tactics: TacticsConfig,
    /// What is switched off (nothing, by default and in every preset). Not
    /// written when nothing is, so a full model's manifest still loads in
    /// a service built before ablations existed.
    #[serde(default, skip_serializing_if = "Ablation::is_full_model")]
    pub ablation: Ablation,
    /// What the action head outputs (the Gaussian by default; not written
    /// then, so older manifests load and older services load this one's).
    #[serde(default, skip_serializing_if = "ActionHead::is_gaussian")]
    pub action_head: ActionHead,
}

impl ModelConfig {
    /// The paper's sizes (Table 1): actor 3 layers, d_model 256, 4 heads,
    /// dropout 0.1; opponent encoder 2 layers, 4 heads. Window 16 ticks for
    /// the actor, 32 for the opponent history.
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            temporal: TemporalMode::Streaming,
            activation: Activation::Relu,
            actor: TransformerConfig {
                layers: 3,
                d_model: 256,
                heads: 4,
                d_ff: 1024,
                window: 16,
                dropout: 0.1,
            },
            opponent: TransformerConfig {
                layers: 2,
                d_model: 128,
                heads: 4,
                d_ff: 512,
                window: 32,
                dropout: 0.1,
            },
            head_hidden: 256,
            hyper_hidden: 128,
            hyper_rank: 4,
            hyper_scale: 0.1,
            tactics: TacticsConfig::default(),
            ablation: Ablation::default(),
            action_head: ActionHead::Gaussian,
        }
    }

    /// A smaller model that trains on a 2-core CPU.
    pub fn cpu() -> Self {
        Self {
            name: "cpu".into(),
            temporal: TemporalMode::Streaming,
            activation: Activation::Relu,
            actor: TransformerConfig {
                layers: 2,
                d_model: 64,
                heads: 4,
                d_ff: 128,
                window: 8,
                dropout: 0.0,
            },
            opponent: TransformerConfig {
                layers: 1,
                d_model: 32,
                heads: 2,
                d_ff: 64,
                window: 8,
                dropout: 0.0,
            },
            head_hidden: 64,
            hyper_hidden: 32,
            hyper_rank: 2,
            hyper_scale: 0.1,
            tactics: TacticsConfig::default(),
            ablation: Ablation::default(),
            action_head: ActionHead::Gaussian,
        }
    }

    /// A preset by name: `paper` or `cpu`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => Err(Error::Config(format!(
                "unknown preset {other:?} (expected \"paper\" or \"cpu\")"
            ))),
        }
    }

    /// The same architecture with another temporal mode.
    pub fn with_temporal(mut self, temporal: TemporalMode) -> Self {
        self.temporal = temporal;
        self
    }

    /// The scale the action head applies to the hypernetwork's deltas:
    /// `hyper_scale`, or zero without the opponent encoder.
    pub fn effective_hyper_scale(&self) -> f32 {
        if self.ablation.no_opponent {
            0.0
        } else {
            self.hyper_scale
        }
    }

    /// Whether the weight `name` is built but never read by this
    /// architecture (its ablation leaves it dead), so a count of the
    /// parameters the policy uses leaves it out.
    pub fn is_dead_weight(&self, name: &str) -> bool {
        let a = &self.ablation;
        (a.no_temporal && name.starts_with("actor."))
            || (a.no_opponent
                && ["opponent_tokens.", "opponent.", "hyper."]
                    .iter()
                    .any(|p| name.starts_with(p)))
            || (a.mean_pooling && name.contains(".score."))
    }

    /// Checks every size once; call before building a model.
    pub fn validate(&self) -> Result<()> {
        self.actor.validate("actor")?;
        self.opponent.validate("opponent")?;
        if self.head_hidden == 0 || self.hyper_hidden == 0 || self.hyper_rank == 0 {
            return Err(Error::Config(
                "head_hidden, hyper_hidden and hyper_rank must be positive".into(),
            ));
        }
        if !self.hyper_scale.is_finite() {
            return Err(Error::Config("hyper_scale must be finite".into()));
        }
        self.action_head.validate()?;
        self.tactics.doctrine.validate().map_err(Error::Config)?;
        let p = &self.tactics.platform;
        let positive = |x: f32| x > 0.0 && x.is_finite();
        if !positive(p.max_speed_mps) || !positive(p.intercept_radius_m) {
            return Err(Error::Config(
                "tactics.platform speeds and radii must be positive and finite".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_parse_back() {
        for cfg in [ModelConfig::paper(), ModelConfig::cpu()] {
            cfg.validate().unwrap();
            let json = serde_json::to_string(&cfg).unwrap();
            let back: ModelConfig = serde_json::from_str(&json).unwrap();
            assert_eq!(back, cfg);
            // A full model's manifest has no `ablation` (nor `action_head`) for older readers.
            assert!(!json.contains("ablation"), "{json}");
            assert!(!json.contains("action_head"), "{json}");
        }
        let mut ablated = ModelConfig::cpu();
        ablated.ablation.mean_pooling = true;
        let json = serde_json::to_string(&ablated).unwrap();
        assert_eq!(serde_json::from_str::<ModelConfig>(&json).unwrap(), ablated);
        // An ablation written before the later parts existed still loads.
        let old: Ablation = serde_json::from_str(r#"{"mean_pooling":true}"#).unwrap();
        assert_eq!(old, ablated.ablation);
    }

    #[test]
    fn parts_parse_by_name_and_round_trip_through_an_ablation() {
        for part in Part::ALL {
            assert_eq!(part.name().parse::<Part>().unwrap(), part);
            assert_eq!(Ablation::default().without(part).parts(), vec![part]);
        }
        let both = Ablation::default()
            .without(Part::Temporal)
            .without(Part::Fusion);
        assert_eq!(both.parts(), vec![Part::Fusion, Part::Temporal]);
        let err = "gat".parse::<Part>().unwrap_err().to_string();
        assert!(err.contains("unknown part \"gat\""), "{err}");
        assert!(err.contains("opponent-encoder"), "{err}");
    }

    #[test]
    fn bad_sizes_are_refused_with_a_reason() {
        let mut cfg = ModelConfig::cpu();
        cfg.actor.heads = 3;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("heads (3) must divide d_model (64)"), "{err}");
    }

    #[test]
    fn a_discrete_head_maps_every_grid_index_to_its_action_and_back() {
        let head = ActionHead::Discrete {
            thrust_levels: 3,
            rudder_levels: 5,
        };
        assert_eq!(head.outputs(), 15);
        assert_eq!(head.grid_action(0), Some((-1.0, -1.0)));
        assert_eq!(head.grid_action(7), Some((0.0, 0.0)));
        assert_eq!(head.grid_action(14), Some((1.0, 1.0)));
        assert_eq!(head.grid_action(15), None);
        for i in 0..15 {
            let (t, r) = head.grid_action(i).unwrap();
            assert_eq!(head.grid_index(t, r), Some(i));
        }
        // Off-grid and out-of-range actions go to the nearest point.
        assert_eq!(head.grid_index(0.9, -0.6), Some(2 * 5 + 1));
        assert_eq!(head.grid_index(7.0, -7.0), Some(2 * 5));
        assert_eq!(ActionHead::Gaussian.grid_index(0.0, 0.0), None);
        // Written only when not the Gaussian, and read back.
        let mut cfg = ModelConfig::cpu();
        cfg.action_head = head;
        let json = serde_json::to_string(&cfg).unwrap();
        assert!(json.contains("\"discrete\""), "{json}");
        assert_eq!(serde_json::from_str::<ModelConfig>(&json).unwrap(), cfg);
        cfg.action_head = ActionHead::Discrete {
            thrust_levels: 1,
            rudder_levels: 5,
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("at least 2 levels"), "{err}");
    }

    #[test]
    fn streaming_receptive_field_spans_all_layers() {
        let a = ModelConfig::paper().actor;
        assert_eq!(a.receptive_field(TemporalMode::FullWindow), 16);
        assert_eq!(a.receptive_field(TemporalMode::Streaming), 46);
    }
}
