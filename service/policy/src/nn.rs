//! Building blocks shared by every network of the model: layer norm, MLPs and
//! multi-head attention, each in a fused form for inference and a composed,
//! differentiable form for training.
//!
//! candle 0.11's fused `layer_norm` and `softmax_last_dim` have no backward
//! pass (candle issues #2977, #3011): a model built on them trains only part
//! of its parameters without any error. [`Kernels::Composed`] builds both from
//! differentiable primitives; the trainer must use it.

use candle_core::{DType, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::Activation;
use crate::Result;

/// Which kernels the forward pass uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// candle's fused layer norm and softmax: fast, no gradients. For inference.
    Fused,
    /// Layer norm and softmax composed from differentiable ops. For training.
    Composed,
}

/// Masked-score value: finite so a fully masked row gives a uniform
/// distribution instead of NaN, and `exp(MASKED - max)` is exactly 0 in f32.
pub const MASKED: f32 = -1.0e9;

/// Softmax over the last dimension.
pub fn softmax(x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    Ok(match kernels {
        Kernels::Fused => candle_nn::ops::softmax_last_dim(x)?,
        Kernels::Composed => {
            let max = x.max_keepdim(D::Minus1)?.detach();
            let e = x.broadcast_sub(&max)?.exp()?;
            let sum = e.sum_keepdim(D::Minus1)?;
            e.broadcast_div(&sum)?
        }
    })
}

/// Layer normalization over the last dimension with learned scale and shift.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    kernels: Kernels,
}

impl LayerNorm {
    /// Parameters `weight` (init 1) and `bias` (init 0) of width `dim`.
    pub fn new(dim: usize, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            kernels,
        })
    }

    /// `x`: `[..., dim]` -> `[..., dim]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        const EPS: f64 = 1e-5;
        Ok(match self.kernels {
            Kernels::Fused => {
                candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, EPS as f32)?
            }
            Kernels::Composed => {
                let mean = x.mean_keepdim(D::Minus1)?;
                let centered = x.broadcast_sub(&mean)?;
                let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
                let normed = centered.broadcast_div(&(var + EPS)?.sqrt()?)?;
                normed
                    .broadcast_mul(&self.weight)?
                    .broadcast_add(&self.bias)?
            }
        })
    }
}

/// A linear layer `y = x W^T + b` (weights `weight: [out, in]`, `bias: [out]`,
/// PyTorch's layout). For inference it keeps a contiguous copy of `W^T`:
/// candle's CPU matmul of a few rows against a transposed view repacks the
/// weights on every call and is 2-5x slower than against `[in, out]`
/// memory. Training keeps the view, so gradients reach the variable and
/// optimizer updates are seen.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[in, out]`, contiguous (fused) or a view of the variable (composed).
    weight_t: Tensor,
    bias: Tensor,
}

impl Linear {
    /// `input -> output`, PyTorch's default initialization hints.
    pub fn new(input: usize, output: usize, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        let inner = candle_nn::linear(input, output, vb)?;
        let weight_t = match kernels {
            Kernels::Fused => inner.weight().t()?.contiguous()?,
            Kernels::Composed => inner.weight().t()?,
        };
        let bias = inner
            .bias()
            .cloned()
            .ok_or_else(|| crate::Error::Shape("linear layer without bias".into()))?;
        Ok(Self { weight_t, bias })
    }

    /// `x: [..., in]` -> `[..., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let input = dims.last().copied().unwrap_or(0);
        let rows: usize = dims[..dims.len().saturating_sub(1)].iter().product();
        let y = x
            .reshape((rows, input))?
            .matmul(&self.weight_t)?
            .broadcast_add(&self.bias)?;
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = self.bias.dim(0)?;
        }
        Ok(y.reshape(out)?)
    }
}

/// Applies the configured activation.
pub fn activate(x: &Tensor, activation: Activation) -> Result<Tensor> {
    Ok(match activation {
        Activation::Relu => x.relu()?,
        Activation::Gelu => x.gelu_erf()?,
    })
}

/// A two-layer perceptron `fc2(act(fc1(x)))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
    activation: Activation,
}

impl Mlp {
    /// `input -> hidden -> output`, weights `fc1`, `fc2`.
    pub fn new(
        input: usize,
        hidden: usize,
        output: usize,
        activation: Activation,
        vb: VarBuilder,
        kernels: Kernels,
    ) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(input, hidden, vb.pp("fc1"), kernels)?,
            fc2: Linear::new(hidden, output, vb.pp("fc2"), kernels)?,
            activation,
        })
    }

    /// `x`: `[..., input]` -> `[..., output]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = activate(&self.fc1.forward(x)?, self.activation)?;
        self.fc2.forward(&h)
    }
}

/// Multi-head self-attention with a fused QKV projection.
#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    out: Linear,
    heads: usize,
    head_dim: usize,
    kernels: Kernels,
}

/// Keys and values of one layer: `[batch, heads, time, head_dim]` each.
#[derive(Debug, Clone)]
pub struct KeyValues {
    /// Keys.
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
}

impl Attention {
    /// Width `d_model` split into `heads` heads; weights `qkv`, `out`.
    pub fn new(d_model: usize, heads: usize, vb: VarBuilder, kernels: Kernels) -> Result<Self> {
        Ok(Self {
            qkv: Linear::new(d_model, 3 * d_model, vb.pp("qkv"), kernels)?,
            out: Linear::new(d_model, d_model, vb.pp("out"), kernels)?,
            heads,
            head_dim: d_model / heads,
            kernels,
        })
    }

    /// Projects `x: [B, T, d]` into queries, keys and values `[B, H, T, dh]`.
    pub fn project(&self, x: &Tensor) -> Result<(Tensor, KeyValues)> {
        let (b, t, _) = x.dims3()?;
        let qkv = self.qkv.forward(x)?; // [B, T, 3d]
        let qkv = qkv
            .reshape((b, t, 3, self.heads, self.head_dim))?
            .permute((2, 0, 3, 1, 4))?; // [3, B, H, T, dh]
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        Ok((q, KeyValues { k, v }))
    }

    /// Attends queries `q: [B, H, Tq, dh]` over `kv` (`[B, H, Tk, dh]`) with an
    /// additive score bias broadcastable to `[B, H, Tq, Tk]`; returns `[B, Tq, d]`.
    pub fn attend(&self, q: &Tensor, kv: &KeyValues, bias: &Tensor) -> Result<Tensor> {
        let (b, h, tq, dh) = q.dims4()?;
        let scale = 1.0 / (dh as f64).sqrt();
        let scores = (q.matmul(&kv.k.t()?)? * scale)?.broadcast_add(bias)?; // [B, H, Tq, Tk]
        let weights = softmax(&scores, self.kernels)?;
        let ctx = weights.matmul(&kv.v)?; // [B, H, Tq, dh]
        let ctx = ctx.transpose(1, 2)?.reshape((b, tq, h * dh))?;
        self.out.forward(&ctx)
    }
}

/// A pre-norm transformer encoder layer:
/// `x += attn(ln1(x)); x += ff(ln2(x))`.
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    ff: Mlp,
    dropout: f32,
}

/// Whether a forward pass is for inference or for training (dropout on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// No dropout.
    Inference,
    /// Dropout as configured.
    Training,
}

fn dropout(x: Tensor, p: f32, pass: Pass) -> Result<Tensor> {
    if pass == Pass::Training && p > 0.0 {
        Ok(candle_nn::ops::dropout(&x, p)?)
    } else {
        Ok(x)
    }
}

impl EncoderLayer {
    /// A layer of width `d_model` with `heads` heads and FF width `d_ff`.
    pub fn new(
        d_model: usize,
        heads: usize,
        d_ff: usize,
        dropout: f32,
        activation: Activation,
        vb: VarBuilder,
        kernels: Kernels,
    ) -> Result<Self> {
        Ok(Self {
            ln1: LayerNorm::new(d_model, vb.pp("ln1"), kernels)?,
            attn: Attention::new(d_model, heads, vb.pp("attn"), kernels)?,
            ln2: LayerNorm::new(d_model, vb.pp("ln2"), kernels)?,
            ff: Mlp::new(d_model, d_ff, d_model, activation, vb.pp("ff"), kernels)?,
            dropout,
        })
    }

    /// Self-attention over the sequence `x: [B, T, d]` with score bias
    /// broadcastable to `[B, H, T, T]`. Returns the output and this layer's
    /// keys and values (for a streaming cache).
    pub fn forward(&self, x: &Tensor, bias: &Tensor, pass: Pass) -> Result<(Tensor, KeyValues)> {
        let (q, kv) = self.attn.project(&self.ln1.forward(x)?)?;
        let a = dropout(self.attn.attend(&q, &kv, bias)?, self.dropout, pass)?;
        let x = (x + a)?;
        let f = dropout(self.ff.forward(&self.ln2.forward(&x)?)?, self.dropout, pass)?;
        Ok(((x + f)?, kv))
    }

    /// One new token `x: [B, 1, d]` attending over `past` keys and values
    /// (`[B, H, n, dh]`, may be `None` when there is no history) and itself,
    /// with `bias: [B, H, 1, n + 1]`. Returns the output and the new token's
    /// keys and values `[B, H, 1, dh]`.
    pub fn step(
        &self,
        x: &Tensor,
        past: Option<&KeyValues>,
        bias: &Tensor,
    ) -> Result<(Tensor, KeyValues)> {
        let (q, new) = self.attn.project(&self.ln1.forward(x)?)?;
        let all = match past {
            Some(p) => KeyValues {
                k: Tensor::cat(&[&p.k, &new.k], 2)?,
                v: Tensor::cat(&[&p.v, &new.v], 2)?,
            },
            None => new.clone(),
        };
        let x = (x + self.attn.attend(&q, &all, bias)?)?;
        let x = (&x + self.ff.forward(&self.ln2.forward(&x)?)?)?;
        Ok((x, new))
    }
}

/// A `[rows, n]` f32 tensor of 0/1 validity flags turned into additive
/// key biases `[rows, 1, 1, n]` (0 where valid, [`MASKED`] where not).
pub fn key_bias(valid: &Tensor) -> Result<Tensor> {
    let (rows, n) = valid.dims2()?;
    let bias = ((valid.to_dtype(DType::F32)? - 1.0)? * (-(MASKED as f64)))?;
    Ok(bias.reshape((rows, 1, 1, n))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fused_and_composed_kernels_agree() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (3, 5, 8), &dev).unwrap();
        let a = softmax(&x, Kernels::Fused).unwrap();
        let b = softmax(&x, Kernels::Composed).unwrap();
        let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);

        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let fused = LayerNorm::new(8, vb.pp("ln"), Kernels::Fused).unwrap();
        let composed = LayerNorm::new(8, vb.pp("ln"), Kernels::Composed).unwrap();
        let diff = (fused.forward(&x).unwrap() - composed.forward(&x).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
    }
}
