//! The temporal transformer encoder used by the actor (over fused observation
//! embeddings) and by the opponent encoder (over adversary-behaviour tokens),
//! in the two [`TemporalMode`]s.
//!
//! - Full window (the paper): `h = Encoder(Z + PE)` over the last `window`
//!   tokens, bidirectional, learned positional encoding aligned so the newest
//!   token always has the last position.
//! - Streaming: causal sliding-window attention with ALiBi biases
//!   (`-slope_h * age`). Token `t` attends to tokens `t - window + 1 ..= t`,
//!   so its keys and values at every layer never change once computed and a
//!   tick only computes the newest token against cached keys and values.
//!   [`TemporalEncoder::forward_banded`] is the full recompute of the same
//!   causal model over a whole sequence; [`TemporalEncoder::step`] equals it.

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

use crate::config::{Activation, TemporalMode, TransformerConfig};
use crate::nn::{key_bias, EncoderLayer, Kernels, KeyValues, LayerNorm, Pass, MASKED};
use crate::{Error, Result};

/// A stack of encoder layers plus a final layer norm.
#[derive(Debug, Clone)]
pub struct TemporalEncoder {
    pub(crate) cfg: TransformerConfig,
    pub(crate) mode: TemporalMode,
    /// `[window, d]`, full-window mode only.
    pub(crate) pos: Option<Tensor>,
    pub(crate) layers: Vec<EncoderLayer>,
    pub(crate) norm: LayerNorm,
    pub(crate) slopes: Vec<f32>,
}

/// ALiBi head slopes `2^(-8 (h + 1) / H)`.
fn alibi_slopes(heads: usize) -> Vec<f32> {
    (0..heads)
        .map(|h| 2f32.powf(-8.0 * (h as f32 + 1.0) / heads as f32))
        .collect()
}

impl TemporalEncoder {
    /// Builds the encoder; weights `pos` (full window only), `layers.{i}`, `norm`.
    pub fn new(
        cfg: &TransformerConfig,
        mode: TemporalMode,
        activation: Activation,
        vb: VarBuilder,
        kernels: Kernels,
    ) -> Result<Self> {
        let pos = match mode {
            TemporalMode::FullWindow => Some(vb.get_with_hints(
                (cfg.window, cfg.d_model),
                "pos",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?),
            TemporalMode::Streaming => None,
        };
        let layers = (0..cfg.layers)
            .map(|i| {
                EncoderLayer::new(
                    cfg.d_model,
                    cfg.heads,
                    cfg.d_ff,
                    cfg.dropout,
                    activation,
                    vb.pp(format!("layers.{i}")),
                    kernels,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            mode,
            pos,
            layers,
            norm: LayerNorm::new(cfg.d_model, vb.pp("norm"), kernels)?,
            slopes: alibi_slopes(cfg.heads),
        })
    }

    /// The configuration this encoder was built with.
    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    /// The mode this encoder was built for.
    pub fn mode(&self) -> TemporalMode {
        self.mode
    }

    /// Full-window forward. `x: [B, T, d]` with `T <= window`, left-padded;
    /// `valid: [B, T]` 1.0 for real tokens. Returns `[B, T, d]`.
    pub fn forward_window(&self, x: &Tensor, valid: &Tensor, pass: Pass) -> Result<Tensor> {
        let pos = self
            .pos
            .as_ref()
            .ok_or_else(|| Error::Shape("forward_window needs a full-window encoder".into()))?;
        let (_, t, _) = x.dims3()?;
        if t > self.cfg.window {
            return Err(Error::Shape(format!(
                "window of {t} tokens exceeds the configured {}",
                self.cfg.window
            )));
        }
        let pe = pos.narrow(0, self.cfg.window - t, t)?; // [T, d]
        let mut h = x.broadcast_add(&pe)?;
        let bias = key_bias(valid)?; // [B, 1, 1, T]
        for layer in &self.layers {
            h = layer.forward(&h, &bias, pass)?.0;
        }
        self.norm.forward(&h)
    }

    /// The last layer's attention weights `[B, H, T, T]` over `x: [B, T,
    /// d]` with validity `valid: [B, T]`, as [`forward_window`] (full
    /// window, `T <= window`) or [`forward_banded`] (streaming) attend:
    /// row `i` of a head is token `i`'s weights over the tokens, summing
    /// to 1 (0 outside a streaming token's window and on padding). The
    /// reference of the attention the service reports
    /// ([`crate::attention`]).
    ///
    /// [`forward_window`]: TemporalEncoder::forward_window
    /// [`forward_banded`]: TemporalEncoder::forward_banded
    pub fn last_attention(&self, x: &Tensor, valid: &Tensor) -> Result<Tensor> {
        let (_, t, _) = x.dims3()?;
        let (mut h, bias) = match &self.pos {
            Some(pos) => {
                if t > self.cfg.window {
                    return Err(Error::Shape(format!(
                        "window of {t} tokens exceeds the configured {}",
                        self.cfg.window
                    )));
                }
                let pe = pos.narrow(0, self.cfg.window - t, t)?;
                (x.broadcast_add(&pe)?, key_bias(valid)?)
            }
            None => (
                x.clone(),
                self.banded_bias(t, x.device())?
                    .broadcast_add(&key_bias(valid)?)?,
            ),
        };
        let (last, earlier) = self
            .layers
            .split_last()
            .ok_or_else(|| Error::Shape("an encoder with no layers attends to nothing".into()))?;
        for layer in earlier {
            h = layer.forward(&h, &bias, Pass::Inference)?.0;
        }
        last.attention(&h, &bias)
    }

    /// `[1, H, T, T]` causal sliding-window ALiBi bias.
    fn banded_bias(&self, t: usize, device: &Device) -> Result<Tensor> {
        let heads = self.cfg.heads;
        let mut data = vec![MASKED; heads * t * t];
        for (h, slope) in self.slopes.iter().enumerate() {
            for i in 0..t {
                let lo = (i + 1).saturating_sub(self.cfg.window);
                for j in lo..=i {
                    data[(h * t + i) * t + j] = -slope * (i - j) as f32;
                }
            }
        }
        Ok(Tensor::from_vec(data, (1, heads, t, t), device)?)
    }

    /// Streaming model, full recompute over a whole sequence.
    /// `x: [B, T, d]` left-padded, `valid: [B, T]`. Returns the outputs
    /// `[B, T, d]` and every layer's keys and values `[B, H, T, dh]`.
    pub fn forward_banded(
        &self,
        x: &Tensor,
        valid: &Tensor,
        pass: Pass,
    ) -> Result<(Tensor, Vec<KeyValues>)> {
        let (_, t, _) = x.dims3()?;
        let bias = self
            .banded_bias(t, x.device())?
            .broadcast_add(&key_bias(valid)?)?; // [B, H, T, T]
        let mut h = x.clone();
        let mut kvs = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (out, kv) = layer.forward(&h, &bias, pass)?;
            h = out;
            kvs.push(kv);
        }
        Ok((self.norm.forward(&h)?, kvs))
    }

    /// Streaming model, one new token per row. `x: [B, 1, d]`; `past` holds
    /// per layer the cached keys and values of the previous `n <= window - 1`
    /// tokens (`[B, H, n, dh]`, left-padded, oldest first), `past_valid: [B, n]`;
    /// `past` is empty when no row has history. Returns the output `[B, 1, d]`
    /// and per layer the new token's keys and values `[B, H, 1, dh]`.
    pub fn step(
        &self,
        x: &Tensor,
        past: &[KeyValues],
        past_valid: Option<&Tensor>,
    ) -> Result<(Tensor, Vec<KeyValues>)> {
        let (b, _, _) = x.dims3()?;
        let n = match past_valid {
            Some(v) => v.dims2()?.1,
            None => 0,
        };
        if n >= self.cfg.window {
            return Err(Error::Shape(format!(
                "{n} cached tokens exceed window - 1 = {}",
                self.cfg.window - 1
            )));
        }
        let heads = self.cfg.heads;
        // ALiBi by age: past entry j has age n - j, the new token age 0.
        let mut ages = vec![0f32; heads * (n + 1)];
        for (h, slope) in self.slopes.iter().enumerate() {
            for j in 0..=n {
                ages[h * (n + 1) + j] = -slope * (n - j) as f32;
            }
        }
        let mut bias = Tensor::from_vec(ages, (1, heads, 1, n + 1), x.device())?;
        if let Some(valid) = past_valid {
            let ones = Tensor::ones((b, 1), valid.dtype(), x.device())?;
            let all = Tensor::cat(&[valid, &ones], 1)?;
            bias = bias.broadcast_add(&key_bias(&all)?)?; // [B, H, 1, n + 1]
        }
        let mut h = x.clone();
        let mut news = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            let (out, kv) = layer.step(&h, past.get(i), &bias)?;
            h = out;
            news.push(kv);
        }
        Ok((self.norm.forward(&h)?, news))
    }
}
