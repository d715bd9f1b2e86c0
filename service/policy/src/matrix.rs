//! A packed layer's weight matrix and its product with a batch of rows, at
//! the precision the policy was loaded with ([`WeightPrecision`]).
//!
//! `f32` weights are one row-major `[in, out]` matrix multiplied through the
//! `gemm` crate (what candle's CPU backend calls). `bf16` and `int8` weights
//! halve and quarter the bytes a tick reads: at one swarm the act step is
//! bound by reading its weights (14.3 MB at paper size in `f32`, which a
//! swarm paced at 5 Hz finds out of cache every tick), not by arithmetic.
//! No product crate multiplies `f32` rows by narrower weights, so they go
//! through `narrow_product`: the weights stored in column panels of
//! [`PANEL`] outputs (each panel's `in x 32` block contiguous, read once
//! front to back), widened to `f32` as they are read, the rows' products
//! accumulated in `f32` in registers. It is compiled for AVX-512 and for
//! AVX2 + FMA and picked at run time (`multiversion`), with a portable
//! version for other CPUs.
//!
//! The rounding is the only difference from `f32`: `bf16` rounds each
//! weight to 8 significant bits (to nearest even); `int8` stores each
//! output's weights as `round(w / s)` with one scale `s` per output (its
//! largest magnitude over 127). The tests pin the panel product to `gemm`
//! on the rounded weights; what the rounding does to the actions is in
//! `tests/packed.rs` and BENCHMARKS.md.

use half::bf16;
use multiversion::multiversion;

/// How the packed act step stores its weights: a load option of a
/// [`crate::Policy`] ([`crate::Policy::with_weight_precision`]), not part
/// of the architecture, so any checkpoint can be served at any of them.
/// Training and the candle reference always use the checkpoint's `f32`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightPrecision {
    /// Exact: the packed path equals candle to 1e-5 (the default).
    #[default]
    F32,
    /// bfloat16: 8 significant bits, `f32`'s range; half the bytes.
    Bf16,
    /// 8-bit integers with one `f32` scale per output; a quarter of the bytes.
    Int8,
}

/// `f32`, `bf16` or `int8`, the names the service's configuration uses
/// (for command-line options).
impl std::str::FromStr for WeightPrecision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "int8" => Ok(Self::Int8),
            other => Err(format!("{other:?} is none of f32, bf16 and int8")),
        }
    }
}

impl std::fmt::Display for WeightPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::Int8 => "int8",
        })
    }
}

/// Outputs per column panel of a narrow matrix: two AVX-512 registers of
/// `f32`, one 64-byte cache line of `bf16`. A matrix's last columns go in
/// panels of 16 or 8 (zero-padded), so a narrow layer (a score of one
/// output) is not padded to 32.
const PANEL: usize = 32;

/// The column panels of a matrix of `output` columns: `(first column, width)`.
fn panel_widths(output: usize) -> impl Iterator<Item = (usize, usize)> {
    let mut first = 0;
    std::iter::from_fn(move || {
        let rest = output.checked_sub(first).filter(|&r| r > 0)?;
        let width = match rest {
            r if r >= PANEL => PANEL,
            r if r > 8 => 16,
            _ => 8,
        };
        first += width;
        Some((first - width, width))
    })
}

/// Rows multiplied together against one panel, their accumulators in
/// registers: 4 rows x 32 `f32` in 8 of AVX-512's 32 registers; with AVX2
/// (16 registers) 2 rows in 8, or the accumulators spill to the stack
/// (measured: 3x slower).
const GROUP_AVX512: usize = 4;
const GROUP_AVX2: usize = 2;

/// Rows per block: a block's inputs stay in the core's L2 cache while
/// every panel passes over them.
const BLOCK: usize = 64;

/// From this many rows on, a narrow matrix is widened to `f32` (into a
/// buffer of the thread) and multiplied by `gemm`: with enough rows the
/// product is bound by arithmetic, not by reading the weights, and `gemm`'s
/// kernels beat the panel kernel (at 64 paper-size swarms it ran at 0.8x
/// of `gemm`; widening costs one pass over the weights per layer).
const WIDEN_ROWS: usize = 64;

thread_local! {
    static WIDE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One packed weight matrix `W: [in, out]`.
#[derive(Clone)]
pub(crate) struct Matrix {
    input: usize,
    output: usize,
    store: Store,
}

#[derive(Clone)]
enum Store {
    /// Row-major `[in, out]`.
    F32(Vec<f32>),
    /// Column panels ([`panel_widths`]): the panel of width `w` starting
    /// at column `c` holds `W[k, c + j]` at `c * in + k * w + j` (zero past `out`).
    Bf16(Vec<u16>),
    /// Column panels like `Bf16`, and each output's scale.
    Int8(Vec<i8>, Vec<f32>),
}

impl std::fmt::Debug for Matrix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Matrix({} x {}, {})",
            self.input,
            self.output,
            self.precision()
        )
    }
}

#[cfg(test)]
/// `W[k, n]`'s place in the panelled layout of an `[input, output]` matrix.
fn panelled(k: usize, n: usize, input: usize, output: usize) -> usize {
    let (first, width) = panel_widths(output)
        .find(|&(first, width)| n < first + width)
        .expect("n < output");
    first * input + k * width + n - first
}

/// `weight` (row-major `[input, output]`) in column panels, each value
/// `narrow(w, column)`, zero past the last column.
fn panels<T: Copy + Default>(
    weight: &[f32],
    input: usize,
    output: usize,
    narrow: impl Fn(f32, usize) -> T,
) -> Vec<T> {
    let mut out = Vec::with_capacity(input * panel_widths(output).map(|(_, w)| w).sum::<usize>());
    for (first, width) in panel_widths(output) {
        for k in 0..input {
            out.extend((first..first + width).map(|n| match n < output {
                true => narrow(weight[k * output + n], n),
                false => T::default(),
            }));
        }
    }
    out
}

impl Matrix {
    /// `weight`, row-major `[input, output]`, stored at `precision`.
    pub(crate) fn pack(
        weight: Vec<f32>,
        input: usize,
        output: usize,
        precision: WeightPrecision,
    ) -> Self {
        assert_eq!(weight.len(), input * output, "weight is not [in, out]");
        let store = match precision {
            WeightPrecision::F32 => Store::F32(weight),
            WeightPrecision::Bf16 => Store::Bf16(panels(&weight, input, output, |w, _| {
                bf16::from_f32(w).to_bits()
            })),
            WeightPrecision::Int8 => {
                let mut scale = vec![1f32; output];
                for (n, s) in scale.iter_mut().enumerate() {
                    let max = (0..input)
                        .map(|k| weight[k * output + n].abs())
                        .fold(0f32, f32::max);
                    if max > 0.0 {
                        *s = max / 127.0;
                    }
                }
                let q = panels(&weight, input, output, |w, n| {
                    (w / scale[n]).round().clamp(-127.0, 127.0) as i8
                });
                Store::Int8(q, scale)
            }
        };
        Self {
            input,
            output,
            store,
        }
    }

    pub(crate) fn input(&self) -> usize {
        self.input
    }

    pub(crate) fn output(&self) -> usize {
        self.output
    }

    pub(crate) fn precision(&self) -> WeightPrecision {
        match self.store {
            Store::F32(_) => WeightPrecision::F32,
            Store::Bf16(_) => WeightPrecision::Bf16,
            Store::Int8(..) => WeightPrecision::Int8,
        }
    }

    /// Bytes of weights a product reads.
    pub(crate) fn bytes(&self) -> usize {
        match &self.store {
            Store::F32(w) => std::mem::size_of_val(w.as_slice()),
            Store::Bf16(p) => std::mem::size_of_val(p.as_slice()),
            Store::Int8(p, s) => p.len() + std::mem::size_of_val(s.as_slice()),
        }
    }

    /// The weights as `f32`, row-major `[in, out]`: the rounded values a
    /// narrow matrix multiplies by.
    #[cfg(test)]
    fn values(&self) -> Vec<f32> {
        let (i, o) = (self.input, self.output);
        let at = |k: usize, n: usize| match &self.store {
            Store::F32(w) => w[k * o + n],
            Store::Bf16(p) => bf16::from_bits(p[panelled(k, n, i, o)]).to_f32(),
            Store::Int8(p, s) => f32::from(p[panelled(k, n, i, o)]) * s[n],
        };
        (0..i * o).map(|e| at(e / o, e % o)).collect()
    }

    /// Reads one value per cache line (see `PackedPolicy::prefetch`).
    pub(crate) fn touch(&self) -> f32 {
        match &self.store {
            Store::F32(w) => w.iter().step_by(64 / 4).sum(),
            Store::Bf16(p) => p.iter().step_by(64 / 2).map(|&b| f32::from(b)).sum(),
            Store::Int8(p, _) => p.iter().step_by(64).map(|&b| f32::from(b)).sum(),
        }
    }

    /// `y[rows, out] += x[rows, in] W`, all row-major and contiguous.
    pub(crate) fn product_add(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        let (i, o) = (self.input, self.output);
        assert!(x.len() >= rows * i && y.len() >= rows * o);
        match &self.store {
            Store::F32(w) => gemm_add(rows, i, o, x, w, y),
            Store::Bf16(p) => narrow_add(x, rows, i, o, p, None, y),
            Store::Int8(p, s) => narrow_add(x, rows, i, o, p, Some(s), y),
        }
    }
}

/// `y[rows, o] += x[rows, i] W` for a narrow `W`: through the panel kernel,
/// or from [`WIDEN_ROWS`] rows on widened and through `gemm`.
fn narrow_add<T: Narrow>(
    x: &[f32],
    rows: usize,
    i: usize,
    o: usize,
    panels: &[T],
    scale: Option<&[f32]>,
    y: &mut [f32],
) {
    if rows >= WIDEN_ROWS {
        WIDE.with_borrow_mut(|w| {
            widen(i, o, panels, scale, w);
            gemm_add(rows, i, o, x, w, y);
        })
    } else {
        narrow_product(&x[..rows * i], i, o, panels, scale, &mut y[..rows * o])
    }
}

/// `c[m, n] += a[m, k] b[k, n]`, all row-major and contiguous.
#[allow(unsafe_code)]
fn gemm_add(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the assert above bounds every element the product reads or
    // writes (row strides k, n and n, column stride 1), and `c` is borrowed
    // mutably, so it aliases neither `a` nor `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            true,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// A narrow weight, widened to `f32` as it is read.
trait Narrow: Copy {
    fn widen(self) -> f32;
}

impl Narrow for u16 {
    #[inline(always)]
    fn widen(self) -> f32 {
        f32::from_bits(u32::from(self) << 16)
    }
}

impl Narrow for i8 {
    #[inline(always)]
    fn widen(self) -> f32 {
        f32::from(self)
    }
}

/// `y += x W` for `W` in column panels of `T`, each output's sum times its
/// `scale` (int8) or not (bf16).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx2+fma", "x86_64+avx2+fma"))]
fn narrow_product<T: Narrow>(
    x: &[f32],
    input: usize,
    output: usize,
    panels: &[T],
    scale: Option<&[f32]>,
    y: &mut [f32],
) {
    use multiversion::target::target_cfg_f;
    // Constants in each version (what the version was compiled for).
    let avx512 = target_cfg_f!(target_feature = "avx512f");
    match (avx512, target_cfg_f!(target_feature = "fma")) {
        (true, _) => panel_product::<T, true, GROUP_AVX512>(x, input, output, panels, scale, y),
        (false, true) => panel_product::<T, true, GROUP_AVX2>(x, input, output, panels, scale, y),
        (false, false) => panel_product::<T, false, GROUP_AVX2>(x, input, output, panels, scale, y),
    }
}

/// The panels back into row-major `[input, output]` `f32`, each value times
/// its output's `scale` if there is one: the rounded weights the panel
/// kernel multiplies by.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx2+fma", "x86_64+avx2+fma"))]
fn widen<T: Narrow>(
    input: usize,
    output: usize,
    panels: &[T],
    scale: Option<&[f32]>,
    wide: &mut Vec<f32>,
) {
    wide.resize(input * output, 0.0);
    let mut at = 0;
    for (first, width) in panel_widths(output) {
        let count = width.min(output - first);
        for k in 0..input {
            let src = &panels[at + k * width..][..count];
            let dst = &mut wide[k * output + first..][..count];
            match scale {
                Some(s) => {
                    for ((d, &v), s) in dst.iter_mut().zip(src).zip(&s[first..]) {
                        *d = v.widen() * s;
                    }
                }
                None => dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v.widen()),
            }
        }
        at += input * width;
    }
}

/// `y[rows, output] += (x[rows, input] W) * scale` for `W` in column panels
/// of `T`: row blocks of [`BLOCK`], then panels ([`one_panel`]). Inlined
/// into each CPU's version of its caller, so the loops are vectorized for
/// that CPU (`FMA`: fused multiply-add is there; `G`: rows per group).
#[inline(always)]
fn panel_product<T: Narrow, const FMA: bool, const G: usize>(
    x: &[f32],
    input: usize,
    output: usize,
    panels: &[T],
    scale: Option<&[f32]>,
    y: &mut [f32],
) {
    if input == 0 || output == 0 {
        return;
    }
    let rows = x.len() / input;
    for block in (0..rows).step_by(BLOCK) {
        let rows = block..rows.min(block + BLOCK);
        let mut at = 0;
        for (first, width) in panel_widths(output) {
            let panel = &panels[at..at + input * width];
            at += input * width;
            let columns = Columns {
                first,
                count: width.min(output - first),
                output,
                scale: scale.map(|s| &s[first..]),
            };
            match width {
                PANEL => one_panel::<T, PANEL, FMA, G>(x, input, rows.clone(), panel, columns, y),
                16 => one_panel::<T, 16, FMA, G>(x, input, rows.clone(), panel, columns, y),
                _ => one_panel::<T, 8, FMA, G>(x, input, rows.clone(), panel, columns, y),
            }
        }
    }
}

/// Where one panel's results go: `count` columns of `y` from `first`, each
/// times its `scale`.
struct Columns<'a> {
    first: usize,
    count: usize,
    output: usize,
    scale: Option<&'a [f32]>,
}

/// One panel of width `W` against `rows`, in groups of `G` rows whose
/// accumulators stay in registers while the panel streams by.
#[inline(always)]
fn one_panel<T: Narrow, const W: usize, const FMA: bool, const G: usize>(
    x: &[f32],
    input: usize,
    rows: std::ops::Range<usize>,
    panel: &[T],
    columns: Columns<'_>,
    y: &mut [f32],
) {
    for group in rows.clone().step_by(G) {
        let n = G.min(rows.end - group);
        let x = &x[group * input..];
        let mut acc = [[0f32; W]; G];
        match n {
            4 => accumulate::<T, 4, W, FMA, G>(x, input, panel, &mut acc),
            3 => accumulate::<T, 3, W, FMA, G>(x, input, panel, &mut acc),
            2 => accumulate::<T, 2, W, FMA, G>(x, input, panel, &mut acc),
            _ => accumulate::<T, 1, W, FMA, G>(x, input, panel, &mut acc),
        }
        for (r, acc) in acc.iter().enumerate().take(n) {
            let dst = &mut y[(group + r) * columns.output + columns.first..][..columns.count];
            match columns.scale {
                Some(s) => {
                    for ((d, a), s) in dst.iter_mut().zip(acc).zip(s) {
                        *d += a * s;
                    }
                }
                None => dst.iter_mut().zip(acc).for_each(|(d, a)| *d += a),
            }
        }
    }
}

/// `acc[r] += x[r, k] * panel[k]` over `k`, for `R` rows of `x` (stride `input`).
#[inline(always)]
fn accumulate<T: Narrow, const R: usize, const W: usize, const FMA: bool, const G: usize>(
    x: &[f32],
    input: usize,
    panel: &[T],
    acc: &mut [[f32; W]; G],
) {
    let rows: [&[f32]; R] = std::array::from_fn(|r| &x[r * input..(r + 1) * input]);
    for (k, wk) in panel.chunks_exact(W).enumerate() {
        let mut w = [0f32; W];
        for (w, v) in w.iter_mut().zip(wk) {
            *w = v.widen();
        }
        for (acc, row) in acc.iter_mut().zip(rows) {
            let a = row[k];
            for (acc, w) in acc.iter_mut().zip(w) {
                *acc = if FMA {
                    a.mul_add(w, *acc)
                } else {
                    a * w + *acc
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(input: usize, output: usize) -> Vec<f32> {
        (0..input * output)
            .map(|e| ((e * 7919 % 1013) as f32 / 1013.0 - 0.5) * (1.0 + (e % output % 4) as f32))
            .collect()
    }

    fn rows(n: usize, input: usize) -> Vec<f32> {
        (0..n * input)
            .map(|e| ((e * 104729 % 2003) as f32 / 2003.0 - 0.5) * 3.0)
            .collect()
    }

    /// Every shape the kernel's loops split on (a partial panel, a partial
    /// group, more than one row block), every precision: the product
    /// equals `gemm` on the rounded weights.
    #[test]
    fn the_panel_product_is_gemm_on_the_rounded_weights() {
        for &(n, input, output) in &[
            (1, 7, 1),
            (4, 256, 768),
            (5, 33, 65),
            (130, 64, 40),
            (3, 20, 30),
        ] {
            let x = rows(n, input);
            for precision in [WeightPrecision::Bf16, WeightPrecision::Int8] {
                let m = Matrix::pack(weights(input, output), input, output, precision);
                let mut want = vec![0.5f32; n * output];
                gemm_add(n, input, output, &x, &m.values(), &mut want);
                let mut got = vec![0.5f32; n * output];
                m.product_add(&x, n, &mut got);
                // Summation order differs: the bound is relative to the
                // sum of the terms' magnitudes.
                let abs = |v: &[f32]| v.iter().map(|e| e.abs()).collect::<Vec<_>>();
                let mut size = vec![1f32; n * output];
                gemm_add(n, input, output, &abs(&x), &abs(&m.values()), &mut size);
                for ((g, w), size) in got.iter().zip(&want).zip(&size) {
                    assert!(
                        (g - w).abs() <= 1e-6 * size,
                        "{precision} {n}x{input}x{output}: {g} vs {w} (terms {size})"
                    );
                }
            }
        }
    }

    #[test]
    fn rounding_is_within_each_precisions_step() {
        let (input, output) = (64, 40);
        let w = weights(input, output);
        let bf = Matrix::pack(w.clone(), input, output, WeightPrecision::Bf16).values();
        for (a, b) in w.iter().zip(&bf) {
            assert!((a - b).abs() <= a.abs() / 256.0, "bf16 {a} -> {b}");
        }
        let q = Matrix::pack(w.clone(), input, output, WeightPrecision::Int8).values();
        for n in 0..output {
            let max = (0..input)
                .map(|k| w[k * output + n].abs())
                .fold(0f32, f32::max);
            for k in 0..input {
                let (a, b) = (w[k * output + n], q[k * output + n]);
                assert!((a - b).abs() <= 0.5 * max / 127.0 + 1e-6, "int8 {a} -> {b}");
            }
        }
        let exact = Matrix::pack(w.clone(), input, output, WeightPrecision::F32);
        assert_eq!(exact.values(), w);
        assert_eq!(exact.bytes(), 4 * input * output);
        // 40 columns: a panel of 32 and one of 8, no padding.
        assert_eq!(
            Matrix::pack(w, input, output, WeightPrecision::Int8).bytes(),
            input * 40 + 4 * 40
        );
        let widths = |o| panel_widths(o).collect::<Vec<_>>();
        assert_eq!(widths(1), [(0, 8)]);
        assert_eq!(widths(30), [(0, 16), (16, 16)]);
        assert_eq!(widths(70), [(0, 32), (32, 32), (64, 8)]);
        assert!(widths(0).is_empty());
    }

    #[test]
    fn precisions_parse_by_their_configuration_names() {
        for p in [
            WeightPrecision::F32,
            WeightPrecision::Bf16,
            WeightPrecision::Int8,
        ] {
            assert_eq!(p.to_string().parse::<WeightPrecision>(), Ok(p));
        }
        assert!("f16"
            .parse::<WeightPrecision>()
            .unwrap_err()
            .contains("f16"));
    }
}
