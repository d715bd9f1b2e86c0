//! Building blocks shared by every network of the model: layer norm, MLPs and
//! multi-head attention, each in a fused form for inference and a composed,
//! differentiable form for training.
//!
//! candle 0.11's fused `layer_norm` and `softmax_last_dim` have no backward
//! pass (candle issues #2977, #3011): a model built on them trains only part
//! of its parameters without any error. [`Kernels::Composed`] is the
//! differentiable form; the trainer must use it. On the CPU its softmax,
//! layer-norm normalization and erf GELU are single-pass kernels with an
//! explicit backward (module `trainable`), which the tests check against the
//! same functions composed from candle's primitives: the composed graph
//! takes 5 to 10 tensor passes forward and 10 to 20 backward per call and
//! was most of a critic update's time.

use candle_core::{DType, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::Activation;
use crate::Result;

/// Which kernels the forward pass uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// candle's fused layer norm and softmax: fast, no gradients. For inference.
    Fused,
    /// Differentiable layer norm, softmax and GELU. For training.
    Composed,
}

/// Masked-score value: finite so a fully masked row gives a uniform
/// distribution instead of NaN, and `exp(MASKED - max)` is exactly 0 in f32.
pub const MASKED: f32 = -1.0e9;

/// Softmax over the last dimension.
pub fn softmax(x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    Ok(match kernels {
        Kernels::Fused => candle_nn::ops::softmax_last_dim(x)?,
        Kernels::Composed => match trainable::applies(x) {
            true => x.contiguous()?.apply_op1(trainable::Softmax)?,
            false => softmax_composed(x)?,
        },
    })
}

/// Softmax over the last dimension from candle's primitives (the reference
/// for [`trainable::Softmax`], and its fallback off the CPU).
fn softmax_composed(x: &Tensor) -> candle_core::Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let sum = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&sum)
}

/// `(x - mean) / sqrt(var + eps)` over the last dimension from candle's
/// primitives (the reference for [`trainable::Normalize`]).
fn normalize_composed(x: &Tensor) -> candle_core::Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centered = x.broadcast_sub(&mean)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    centered.broadcast_div(&(var + trainable::LN_EPS)?.sqrt()?)
}

/// Layer normalization over the last dimension with learned scale and shift.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub(crate) weight: Tensor,
    pub(crate) bias: Tensor,
    pub(crate) kernels: Kernels,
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
        Ok(match self.kernels {
            Kernels::Fused => candle_nn::ops::layer_norm(
                &x.contiguous()?,
                &self.weight,
                &self.bias,
                trainable::LN_EPS as f32,
            )?,
            Kernels::Composed => {
                if trainable::applies(x) {
                    x.contiguous()?.apply_op1(trainable::Normalize)?.apply_op3(
                        &self.weight,
                        &self.bias,
                        trainable::ScaleShift,
                    )?
                } else {
                    normalize_composed(x)?
                        .broadcast_mul(&self.weight)?
                        .broadcast_add(&self.bias)?
                }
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
    pub(crate) weight_t: Tensor,
    pub(crate) bias: Tensor,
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
        let y = x.reshape((rows, input))?.matmul(&self.weight_t)?;
        // The same sum as `broadcast_add`; its backward sums the bias
        // gradient in one pass (candle's broadcast backward divides per element).
        let y = match trainable::applies(&y) {
            true => y.apply_op2(&self.bias, trainable::AddBias)?,
            false => y.broadcast_add(&self.bias)?,
        };
        let mut out = dims;
        if let Some(last) = out.last_mut() {
            *last = self.bias.dim(0)?;
        }
        Ok(y.reshape(out)?)
    }
}

/// Applies the configured activation with candle's kernels (inference).
pub fn activate(x: &Tensor, activation: Activation) -> Result<Tensor> {
    activate_with(x, activation, Kernels::Fused)
}

/// Applies the configured activation; [`Kernels::Composed`] takes kernels
/// with a single-pass backward ([`trainable::GeluErf`], [`trainable::Relu`]):
/// candle's `gelu_erf` backward is ten tensor passes and two libm `erf`s per
/// element, its `relu` backward four passes.
pub fn activate_with(x: &Tensor, activation: Activation, kernels: Kernels) -> Result<Tensor> {
    Ok(match activation {
        Activation::Relu if kernels == Kernels::Composed && trainable::applies(x) => {
            x.contiguous()?.apply_op1(trainable::Relu)?
        }
        Activation::Relu => x.relu()?,
        Activation::Gelu if kernels == Kernels::Composed && trainable::applies(x) => {
            x.contiguous()?.apply_op1(trainable::GeluErf)?
        }
        Activation::Gelu => x.gelu_erf()?,
    })
}

/// A two-layer perceptron `fc2(act(fc1(x)))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub(crate) fc1: Linear,
    pub(crate) fc2: Linear,
    pub(crate) activation: Activation,
    pub(crate) kernels: Kernels,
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
            kernels,
        })
    }

    /// `x`: `[..., input]` -> `[..., output]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = activate_with(&self.fc1.forward(x)?, self.activation, self.kernels)?;
        self.fc2.forward(&h)
    }
}

/// Multi-head self-attention with a fused QKV projection.
#[derive(Debug, Clone)]
pub struct Attention {
    pub(crate) qkv: Linear,
    pub(crate) out: Linear,
    pub(crate) heads: usize,
    pub(crate) head_dim: usize,
    pub(crate) kernels: Kernels,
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

    /// The attention weights `[B, H, Tq, Tk]` of queries `q` over `kv`'s
    /// keys with the score bias of [`Attention::attend`]: each query's row
    /// sums to 1.
    pub fn weights(&self, q: &Tensor, kv: &KeyValues, bias: &Tensor) -> Result<Tensor> {
        let dh = q.dim(3)?;
        let scale = 1.0 / (dh as f64).sqrt();
        let scores = (q.matmul(&kv.k.t()?)? * scale)?.broadcast_add(bias)?; // [B, H, Tq, Tk]
        softmax(&scores, self.kernels)
    }

    /// Attends queries `q: [B, H, Tq, dh]` over `kv` (`[B, H, Tk, dh]`) with an
    /// additive score bias broadcastable to `[B, H, Tq, Tk]`; returns `[B, Tq, d]`.
    pub fn attend(&self, q: &Tensor, kv: &KeyValues, bias: &Tensor) -> Result<Tensor> {
        let (b, h, tq, dh) = q.dims4()?;
        let ctx = self.weights(q, kv, bias)?.matmul(&kv.v)?; // [B, H, Tq, dh]
        let ctx = ctx.transpose(1, 2)?.reshape((b, tq, h * dh))?;
        self.out.forward(&ctx)
    }
}

/// A pre-norm transformer encoder layer:
/// `x += attn(ln1(x)); x += ff(ln2(x))`.
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    pub(crate) ln1: LayerNorm,
    pub(crate) attn: Attention,
    pub(crate) ln2: LayerNorm,
    pub(crate) ff: Mlp,
    pub(crate) dropout: f32,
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

    /// The attention weights `[B, H, T, T]` of this layer's self-attention
    /// over `x: [B, T, d]` with score bias `bias` (what [`EncoderLayer::forward`] attends with).
    pub fn attention(&self, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (q, kv) = self.attn.project(&self.ln1.forward(x)?)?;
        self.attn.weights(&q, &kv, bias)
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

/// Softmax, layer-norm normalization and erf GELU as single-pass CPU kernels
/// with explicit backward passes, for [`Kernels::Composed`]. Each works on
/// contiguous f32 rows; [`applies`](trainable::applies) says when, and the callers fall back to
/// the primitive compositions otherwise. The backward kernels are not
/// themselves differentiable (no second derivatives, which training never
/// takes).
pub mod trainable {
    use candle_core::Tensor;
    use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Error, Layout, Result, Shape};

    /// The layer norm's variance epsilon (PyTorch's default).
    pub const LN_EPS: f64 = 1e-5;

    /// Whether the kernels here take `x` (f32 on the CPU).
    pub fn applies(x: &Tensor) -> bool {
        x.device().is_cpu() && x.dtype() == DType::F32 && x.rank() > 0
    }

    fn rows<'a>(name: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
        let CpuStorage::F32(v) = s else {
            return Err(Error::Msg(format!("{name}: f32 only")));
        };
        let (a, b) = l
            .contiguous_offsets()
            .ok_or_else(|| Error::Msg(format!("{name}: contiguous input only")))?;
        Ok(&v[a..b])
    }

    fn last_dim(l: &Layout) -> usize {
        l.dims().last().copied().unwrap_or(1).max(1)
    }

    fn same_shape(name: &str, l1: &Layout, l2: &Layout) -> Result<()> {
        if l1.dims() != l2.dims() {
            return Err(Error::Msg(format!(
                "{name}: shapes {:?} and {:?} differ",
                l1.dims(),
                l2.dims()
            )));
        }
        Ok(())
    }

    /// Checks that `v` is a vector as wide as the last dimension of `l`.
    fn row_vector<'a>(name: &str, s: &'a CpuStorage, lv: &Layout, l: &Layout) -> Result<&'a [f32]> {
        let v = rows(name, s, lv)?;
        if v.len() != last_dim(l) || lv.dims().len() != 1 {
            return Err(Error::Msg(format!(
                "{name}: vector {:?} for rows of {:?}",
                lv.dims(),
                l.dims()
            )));
        }
        Ok(v)
    }

    /// `y = x + b` for `x: [..., n]`, `b: [n]` (what `broadcast_add` gives);
    /// backward `(g, sum of g's rows)`.
    pub struct AddBias;

    impl CustomOp2 for AddBias {
        fn name(&self) -> &'static str {
            "picket-add-bias"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            let x = rows(self.name(), s1, l1)?;
            let b = row_vector(self.name(), s2, l2, l1)?;
            let mut y = x.to_vec();
            for yr in y.chunks_exact_mut(b.len()) {
                yr.iter_mut().zip(b).for_each(|(o, &bv)| *o += bv);
            }
            Ok((CpuStorage::F32(y), l1.shape().clone()))
        }

        fn bwd(
            &self,
            _x: &Tensor,
            _b: &Tensor,
            _y: &Tensor,
            g: &Tensor,
        ) -> Result<(Option<Tensor>, Option<Tensor>)> {
            let g = g.contiguous()?;
            let db = g.apply_op1_no_bwd(&ColumnSums)?;
            Ok((Some(g), Some(db)))
        }
    }

    /// `y = x w + b` for `x: [..., n]`, `w, b: [n]` (a layer norm's scale
    /// and shift, the values `broadcast_mul` then `broadcast_add` give);
    /// backward `(g w, sum of rows of g x, sum of rows of g)`.
    pub struct ScaleShift;

    impl candle_core::CustomOp3 for ScaleShift {
        fn name(&self) -> &'static str {
            "picket-scale-shift"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
            s3: &CpuStorage,
            l3: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            let x = rows(self.name(), s1, l1)?;
            let w = row_vector(self.name(), s2, l2, l1)?;
            let b = row_vector(self.name(), s3, l3, l1)?;
            let mut y = vec![0f32; x.len()];
            for (xr, yr) in x.chunks_exact(w.len()).zip(y.chunks_exact_mut(w.len())) {
                for (((o, &xv), &wv), &bv) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                    *o = xv * wv + bv;
                }
            }
            Ok((CpuStorage::F32(y), l1.shape().clone()))
        }

        fn bwd(
            &self,
            x: &Tensor,
            w: &Tensor,
            _b: &Tensor,
            _y: &Tensor,
            g: &Tensor,
        ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
            let g = g.contiguous()?;
            let dx = g.apply_op2_no_bwd(w, &ScaleColumns)?;
            let dw = g.apply_op2_no_bwd(x, &ColumnDots)?;
            let db = g.apply_op1_no_bwd(&ColumnSums)?;
            Ok((Some(dx), Some(dw), Some(db)))
        }
    }

    /// `[..., n] -> [n]`: the sum of all rows.
    struct ColumnSums;

    impl CustomOp1 for ColumnSums {
        fn name(&self) -> &'static str {
            "picket-column-sums"
        }

        fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
            let g = rows(self.name(), s, l)?;
            let n = last_dim(l);
            let mut acc = vec![0f32; n];
            for gr in g.chunks_exact(n) {
                acc.iter_mut().zip(gr).for_each(|(a, &v)| *a += v);
            }
            Ok((CpuStorage::F32(acc), Shape::from(n)))
        }
    }

    /// `(g, x) -> [n]`: the sum over rows of `g x` (elementwise).
    struct ColumnDots;

    impl CustomOp2 for ColumnDots {
        fn name(&self) -> &'static str {
            "picket-column-dots"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            same_shape(self.name(), l1, l2)?;
            let (g, x) = (rows(self.name(), s1, l1)?, rows(self.name(), s2, l2)?);
            let n = last_dim(l1);
            let mut acc = vec![0f32; n];
            for (gr, xr) in g.chunks_exact(n).zip(x.chunks_exact(n)) {
                for ((a, &gv), &xv) in acc.iter_mut().zip(gr).zip(xr) {
                    *a += gv * xv;
                }
            }
            Ok((CpuStorage::F32(acc), Shape::from(n)))
        }
    }

    /// `(g: [..., n], w: [n]) -> g w` (each row scaled elementwise).
    struct ScaleColumns;

    impl CustomOp2 for ScaleColumns {
        fn name(&self) -> &'static str {
            "picket-scale-columns"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            let g = rows(self.name(), s1, l1)?;
            let w = row_vector(self.name(), s2, l2, l1)?;
            let mut out = g.to_vec();
            for r in out.chunks_exact_mut(w.len()) {
                r.iter_mut().zip(w).for_each(|(o, &wv)| *o *= wv);
            }
            Ok((CpuStorage::F32(out), l1.shape().clone()))
        }
    }

    /// Softmax over the last dimension; backward `dx = y (g - sum(g y))`.
    pub struct Softmax;

    impl CustomOp1 for Softmax {
        fn name(&self) -> &'static str {
            "picket-softmax"
        }

        fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
            let x = rows(self.name(), s, l)?;
            let n = last_dim(l);
            let mut y = vec![0f32; x.len()];
            for (xr, yr) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
                let max = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for (o, &v) in yr.iter_mut().zip(xr) {
                    *o = (v - max).exp();
                    sum += *o;
                }
                let inv = 1.0 / sum;
                yr.iter_mut().for_each(|o| *o *= inv);
            }
            Ok((CpuStorage::F32(y), l.shape().clone()))
        }

        fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
            Ok(Some(y.apply_op2_no_bwd(&g.contiguous()?, &SoftmaxGrad)?))
        }
    }

    struct SoftmaxGrad;

    impl CustomOp2 for SoftmaxGrad {
        fn name(&self) -> &'static str {
            "picket-softmax-grad"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            same_shape(self.name(), l1, l2)?;
            let (y, g) = (rows(self.name(), s1, l1)?, rows(self.name(), s2, l2)?);
            let n = last_dim(l1);
            let mut dx = vec![0f32; y.len()];
            for ((yr, gr), dr) in y
                .chunks_exact(n)
                .zip(g.chunks_exact(n))
                .zip(dx.chunks_exact_mut(n))
            {
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for ((d, &yv), &gv) in dr.iter_mut().zip(yr).zip(gr) {
                    *d = yv * (gv - dot);
                }
            }
            Ok((CpuStorage::F32(dx), l1.shape().clone()))
        }
    }

    /// `y = (x - mean) / sqrt(var + eps)` over the last dimension (biased
    /// variance); backward `dx = (g - mean(g) - y mean(g y)) / sqrt(var + eps)`.
    pub struct Normalize;

    /// Mean and `1 / sqrt(var + eps)` of one row.
    fn moments(xr: &[f32]) -> (f32, f32) {
        let n = xr.len() as f32;
        let mean = xr.iter().sum::<f32>() / n;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        (mean, 1.0 / (var + LN_EPS as f32).sqrt())
    }

    impl CustomOp1 for Normalize {
        fn name(&self) -> &'static str {
            "picket-normalize"
        }

        fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
            let x = rows(self.name(), s, l)?;
            let n = last_dim(l);
            let mut y = vec![0f32; x.len()];
            for (xr, yr) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
                let (mean, rstd) = moments(xr);
                for (o, &v) in yr.iter_mut().zip(xr) {
                    *o = (v - mean) * rstd;
                }
            }
            Ok((CpuStorage::F32(y), l.shape().clone()))
        }

        fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
            Ok(Some(x.apply_op2_no_bwd(&g.contiguous()?, &NormalizeGrad)?))
        }
    }

    struct NormalizeGrad;

    impl CustomOp2 for NormalizeGrad {
        fn name(&self) -> &'static str {
            "picket-normalize-grad"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            same_shape(self.name(), l1, l2)?;
            let (x, g) = (rows(self.name(), s1, l1)?, rows(self.name(), s2, l2)?);
            let n = last_dim(l1);
            let mut dx = vec![0f32; x.len()];
            for ((xr, gr), dr) in x
                .chunks_exact(n)
                .zip(g.chunks_exact(n))
                .zip(dx.chunks_exact_mut(n))
            {
                let (mean, rstd) = moments(xr);
                let (mut g_sum, mut gy_sum) = (0f32, 0f32);
                for (&xv, &gv) in xr.iter().zip(gr) {
                    g_sum += gv;
                    gy_sum += gv * (xv - mean) * rstd;
                }
                let (g_mean, gy_mean) = (g_sum / n as f32, gy_sum / n as f32);
                for ((d, &xv), &gv) in dr.iter_mut().zip(xr).zip(gr) {
                    *d = rstd * (gv - g_mean - (xv - mean) * rstd * gy_mean);
                }
            }
            Ok((CpuStorage::F32(dx), l1.shape().clone()))
        }
    }

    /// `relu(x) = max(x, 0)`; backward `g` where `x >= 0` (candle's
    /// convention at 0), else 0.
    pub struct Relu;

    impl CustomOp1 for Relu {
        fn name(&self) -> &'static str {
            "picket-relu"
        }

        fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
            let x = rows(self.name(), s, l)?;
            let y = x.iter().map(|&v| v.max(0.0)).collect();
            Ok((CpuStorage::F32(y), l.shape().clone()))
        }

        fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
            Ok(Some(x.apply_op2_no_bwd(&g.contiguous()?, &ReluGrad)?))
        }
    }

    struct ReluGrad;

    impl CustomOp2 for ReluGrad {
        fn name(&self) -> &'static str {
            "picket-relu-grad"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            same_shape(self.name(), l1, l2)?;
            let (x, g) = (rows(self.name(), s1, l1)?, rows(self.name(), s2, l2)?);
            let dx = x
                .iter()
                .zip(g)
                .map(|(&v, &gv)| if v >= 0.0 { gv } else { 0.0 })
                .collect();
            Ok((CpuStorage::F32(dx), l1.shape().clone()))
        }
    }

    /// `erf` in f32 to a few ulp, branch-free so loops over it vectorize:
    /// the rational approximation on `[-4, 4]` of Eigen's
    /// `generic_fast_erf_float` (outside, erf is +-1 in f32). Plain `*` and
    /// `+`, not `mul_add`: without a target FMA feature that is a libm call.
    pub fn erf(x: f32) -> f32 {
        let x = x.clamp(-4.0, 4.0);
        let x2 = x * x;
        let mut p = x2 * -2.726_142_3e-10 + 2.770_681_4e-8;
        p = x2 * p - 2.101_024e-6;
        p = x2 * p - 5.692_506_4e-5;
        p = x2 * p - 7.349_906_3e-4;
        p = x2 * p - 2.954_6e-3;
        p = x2 * p - 1.609_603_3e-2;
        p *= x;
        let mut q = x2 * -1.456_607_2e-5 - 2.133_740_6e-4;
        q = x2 * q - 1.682_827e-3;
        q = x2 * q - 7.373_329_2e-3;
        q = x2 * q - 1.426_474e-2;
        p / q
    }

    /// `Phi(x) = P(N(0, 1) <= x)`.
    fn phi_cdf(x: f32) -> f32 {
        0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
    }

    /// `gelu(x) = x Phi(x)` (PyTorch's default, exact form); backward
    /// `dx = g (Phi(x) + x exp(-x^2 / 2) / sqrt(2 pi))`.
    pub struct GeluErf;

    impl CustomOp1 for GeluErf {
        fn name(&self) -> &'static str {
            "picket-gelu-erf"
        }

        fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
            let x = rows(self.name(), s, l)?;
            let y = x.iter().map(|&v| v * phi_cdf(v)).collect();
            Ok((CpuStorage::F32(y), l.shape().clone()))
        }

        fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
            Ok(Some(x.apply_op2_no_bwd(&g.contiguous()?, &GeluErfGrad)?))
        }
    }

    struct GeluErfGrad;

    impl CustomOp2 for GeluErfGrad {
        fn name(&self) -> &'static str {
            "picket-gelu-erf-grad"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
        ) -> Result<(CpuStorage, Shape)> {
            same_shape(self.name(), l1, l2)?;
            let (x, g) = (rows(self.name(), s1, l1)?, rows(self.name(), s2, l2)?);
            // 1 / sqrt(2 pi)
            const INV_SQRT_2PI: f32 = 0.398_942_3;
            let dx = x
                .iter()
                .zip(g)
                .map(|(&v, &gv)| gv * (phi_cdf(v) + v * INV_SQRT_2PI * (-0.5 * v * v).exp()))
                .collect();
            Ok((CpuStorage::F32(dx), l1.shape().clone()))
        }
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

    /// Forward values and gradients of `fast` against `reference` on a
    /// random `[3, 5, n]` input, under a random linear loss.
    fn agree(
        n: usize,
        fast: impl Fn(&Tensor) -> Result<Tensor>,
        reference: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
        tol: f32,
    ) {
        let dev = Device::Cpu;
        let x = candle_core::Var::from_tensor(
            &(Tensor::randn(0f32, 1.0, (3, 5, n), &dev).unwrap() * 3.0).unwrap(),
        )
        .unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 5, n), &dev).unwrap();
        let max_diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let mut out = Vec::new();
        for y in [
            fast(x.as_tensor()).unwrap(),
            reference(x.as_tensor()).unwrap(),
        ] {
            let grads = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
            out.push((y, grads.get(x.as_tensor()).expect("gradient").clone()));
        }
        let (dy, dg) = (
            max_diff(&out[0].0, &out[1].0),
            max_diff(&out[0].1, &out[1].1),
        );
        assert!(dy < tol && dg < tol, "value diff {dy}, gradient diff {dg}");
    }

    #[test]
    fn trainable_kernels_match_their_compositions() {
        for n in [1, 7, 64] {
            agree(n, |x| softmax(x, Kernels::Composed), softmax_composed, 1e-5);
            agree(
                n,
                |x| Ok(x.contiguous()?.apply_op1(trainable::Normalize)?),
                normalize_composed,
                1e-4,
            );
            agree(
                n,
                |x| activate_with(x, Activation::Gelu, Kernels::Composed),
                |x| x.gelu_erf(),
                1e-5,
            );
            agree(
                n,
                |x| activate_with(x, Activation::Relu, Kernels::Composed),
                |x| x.relu(),
                0.0 + f32::EPSILON,
            );
        }
        // Scale, shift and bias: gradients of all three arguments.
        let dev = Device::Cpu;
        let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 3, 6), &dev).unwrap())
            .unwrap();
        let w = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, 6, &dev).unwrap()).unwrap();
        let b = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, 6, &dev).unwrap()).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (4, 3, 6), &dev).unwrap();
        let (xt, wt, bt) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
        let candidates = [
            (
                xt.apply_op3(wt, bt, trainable::ScaleShift).unwrap(),
                xt.broadcast_mul(wt).unwrap().broadcast_add(bt).unwrap(),
            ),
            (
                xt.apply_op2(bt, trainable::AddBias).unwrap(),
                xt.broadcast_add(bt).unwrap(),
            ),
        ];
        for (fast, reference) in candidates {
            let gf = (&fast * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gr = (&reference * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let mut pairs = vec![(fast.clone(), reference.clone())];
            for v in [xt, wt, bt] {
                match (gf.get(v), gr.get(v)) {
                    (Some(a), Some(b)) => pairs.push((a.clone(), b.clone())),
                    (None, None) => {}
                    _ => panic!("gradient present on one side only"),
                }
            }
            for (a, b) in pairs {
                let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
            }
        }

        // A transposed (non-contiguous) input takes the same kernels.
        let x = Tensor::randn(0f32, 1.0, (6, 4), &Device::Cpu)
            .unwrap()
            .t()
            .unwrap();
        let a = softmax(&x, Kernels::Composed).unwrap();
        let b = softmax_composed(&x).unwrap();
        let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    }

    #[test]
    fn fast_erf_matches_libm() {
        let xs: Vec<f32> = (-12_000..=12_000).map(|i| i as f32 / 1000.0).collect();
        let exact = Tensor::new(&xs[..], &Device::Cpu)
            .unwrap()
            .erf()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let worst = xs
            .iter()
            .zip(&exact)
            .map(|(&x, &e)| (trainable::erf(x) - e).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-6, "worst erf error {worst}");
    }
}
