//! The centralized critic (training only, 3.4.2): at each tick a graph
//! attention network over the agents (escort nodes from the actors' hidden
//! states, attacker nodes from the swarm's tracked attackers), mean-pooled
//! into one snapshot; a causal transformer over the last `window` snapshots;
//! then an MLP on the state summary joined with the joint action gives Q.
//!
//! The state part does not depend on the action, so an update computes it
//! once per critic and evaluates the Q head for replayed, sampled and
//! reparameterized actions. Everything is built from differentiable
//! (composed) kernels; `tests/gradients.rs` checks that every tensor gets a
//! gradient and that the GAT and the Q head match finite differences.

use candle_core::{DType, Tensor, D};
use candle_nn::VarBuilder;
use policy::encoding::{SetBatch, ADVERSARY_FEATURES};
use policy::nn::{softmax, Kernels, Linear, Mlp, Pass};
use policy::temporal::TemporalEncoder;
use policy::TemporalMode;

use crate::config::{CriticConfig, CriticKind};

/// Score bias for masked keys (as in the policy's attention).
const MASKED: f64 = -1.0e9;

fn relu_leaky(x: &Tensor, slope: f64) -> candle_core::Result<Tensor> {
    x.relu()? - (x.neg()?.relu()? * slope)?
}

/// `elu(x) = relu(x) + exp(-relu(-x)) - 1`, from ops that all have a backward.
fn elu(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.neg()?.relu()?.neg()?.exp()? - 1.0)?
}

/// One multi-head graph attention layer (GAT, Velickovic et al.) with a
/// residual connection: `h_i' = h_i + elu(sum_j alpha_ij W h_j)`,
/// `alpha_ij = softmax_j(leaky_relu(a_dst . W h_i + a_src . W h_j))` over the
/// valid nodes `j` of the same graph.
#[derive(Debug, Clone)]
pub struct GatLayer {
    w: Linear,
    a_src: Tensor,
    a_dst: Tensor,
    heads: usize,
}

impl GatLayer {
    /// A layer of width `d` with `heads` heads.
    pub fn new(d: usize, heads: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let dh = d / heads;
        let init = candle_nn::Init::Uniform {
            lo: -1.0 / (dh as f64).sqrt(),
            up: 1.0 / (dh as f64).sqrt(),
        };
        Ok(Self {
            w: Linear::new(d, d, vb.pp("w"), Kernels::Composed)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
            a_src: vb.get_with_hints((heads, dh), "a_src", init)?,
            a_dst: vb.get_with_hints((heads, dh), "a_dst", init)?,
            heads,
        })
    }

    /// `x: [G, n, d]` nodes of `G` graphs, `mask: [G, n]` (1 for real nodes).
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
        let (g, n, d) = x.dims3()?;
        let dh = d / self.heads;
        let wh = self
            .w
            .forward(x)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?
            .reshape((g, n, self.heads, dh))?
            .transpose(1, 2)?
            .contiguous()?; // [G, H, n, dh]
        let src = wh
            .broadcast_mul(&self.a_src.reshape((1, self.heads, 1, dh))?)?
            .sum(D::Minus1)?; // [G, H, n]
        let dst = wh
            .broadcast_mul(&self.a_dst.reshape((1, self.heads, 1, dh))?)?
            .sum(D::Minus1)?;
        let scores = dst.unsqueeze(3)?.broadcast_add(&src.unsqueeze(2)?)?; // [G, H, i, j]
        let scores = relu_leaky(&scores, 0.2)?;
        let bias = ((mask.to_dtype(x.dtype())? - 1.0)? * (-MASKED))?.reshape((g, 1, 1, n))?;
        let alpha = softmax(&scores.broadcast_add(&bias)?, Kernels::Composed)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let out = alpha
            .matmul(&wh)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((g, n, d))?;
        x + elu(&out)?
    }
}

/// One critic: state encoder (nodes, GAT, transformer) and Q head.
#[derive(Debug, Clone)]
pub struct Critic {
    state: StateEncoder,
    q: Mlp,
    escorts: usize,
}

/// How a critic summarizes a tick ([`CriticKind`]).
#[derive(Debug, Clone)]
enum StateEncoder {
    Gat {
        escort_in: Linear,
        attacker_in: Mlp,
        gat: Vec<GatLayer>,
        temporal: TemporalEncoder,
    },
    /// The escorts' hidden states concatenated, `[E * d_actor] -> d`.
    Joint(Mlp),
}

fn err(e: policy::Error) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

impl Critic {
    /// A critic for swarms of `escorts` escorts whose actor hidden states
    /// are `d_actor` wide.
    pub fn new(
        cfg: &CriticConfig,
        activation: policy::config::Activation,
        d_actor: usize,
        escorts: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let d = cfg.d_model;
        let k = Kernels::Composed;
        let state = match cfg.kind {
            CriticKind::Mlp => StateEncoder::Joint(
                Mlp::new(escorts * d_actor, d, d, activation, vb.pp("joint"), k).map_err(err)?,
            ),
            CriticKind::Gat => StateEncoder::Gat {
                escort_in: Linear::new(d_actor, d, vb.pp("escort_in"), k).map_err(err)?,
                attacker_in: Mlp::new(
                    ADVERSARY_FEATURES,
                    d,
                    d,
                    activation,
                    vb.pp("attacker_in"),
                    k,
                )
                .map_err(err)?,
                gat: (0..cfg.gat_layers)
                    .map(|i| GatLayer::new(d, cfg.gat_heads, vb.pp(format!("gat{i}"))))
                    .collect::<candle_core::Result<_>>()?,
                temporal: TemporalEncoder::new(
                    &cfg.temporal,
                    TemporalMode::Streaming,
                    activation,
                    vb.pp("temporal"),
                    k,
                )
                .map_err(err)?,
            },
        };
        Ok(Self {
            state,
            q: Mlp::new(d + 2 * escorts, cfg.q_hidden, 1, activation, vb.pp("q"), k)
                .map_err(err)?,
            escorts,
        })
    }

    /// The state summary `[B, T, d]` of `B` segments of `T` ticks:
    /// `hidden: [B, E, T, d_actor]` (detached actor hidden states),
    /// `attackers`: the tracked-attacker sets of the `B * T` ticks in
    /// (segment, tick) order, `valid: [B, T]`.
    pub fn state(
        &self,
        hidden: &Tensor,
        attackers: &SetBatch,
        valid: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let (b, e, t, d_actor) = hidden.dims4()?;
        let (escort_in, attacker_in, gat, temporal) = match &self.state {
            StateEncoder::Joint(mlp) => {
                let joined = hidden
                    .transpose(1, 2)?
                    .contiguous()?
                    .reshape((b, t, e * d_actor))?;
                return mlp.forward(&joined).map_err(err);
            }
            StateEncoder::Gat {
                escort_in,
                attacker_in,
                gat,
                temporal,
            } => (escort_in, attacker_in, gat, temporal),
        };
        let escorts = escort_in
            .forward(&hidden.transpose(1, 2)?.contiguous()?)
            .map_err(err)?
            .reshape((b * t, e, ()))?; // [B*T, E, d]
        let attackers_h = attacker_in.forward(&attackers.features).map_err(err)?; // [B*T, S, d]
        let mut nodes = Tensor::cat(&[&escorts, &attackers_h], 1)?; // [B*T, E+S, d]
        let mask = Tensor::cat(
            &[
                &Tensor::ones((b * t, e), DType::F32, hidden.device())?,
                &attackers.mask,
            ],
            1,
        )?;
        for layer in gat {
            nodes = layer.forward(&nodes, &mask)?;
        }
        // Masked mean over the nodes as a batched matmul `[1, n] x [n, d]`:
        // candle sums over a middle dimension (and the broadcast backward)
        // with a division per element, the matmul and its backward are gemm.
        let pooled = mask
            .unsqueeze(1)?
            .matmul(&nodes)?
            .squeeze(1)?
            .broadcast_div(&mask.sum_keepdim(1)?)?; // [B*T, d]
        let snapshots = pooled.reshape((b, t, ()))?;
        let (out, _) = temporal
            .forward_banded(&snapshots, valid, Pass::Training)
            .map_err(err)?;
        Ok(out)
    }

    /// `Q(s, a)`: `state: [B, T, d]`, `actions: [B, T, 2E]` -> `[B, T]`.
    pub fn q(&self, state: &Tensor, actions: &Tensor) -> candle_core::Result<Tensor> {
        let x = Tensor::cat(&[state, actions], D::Minus1)?;
        self.q.forward(&x).map_err(err)?.squeeze(D::Minus1)
    }

    /// Escorts per swarm this critic was built for.
    pub fn escorts(&self) -> usize {
        self.escorts
    }
}
