//! What a boat sends back after a federated round, and how small: its
//! update (local weights minus the round's global weights) laid out flat
//! over the policy's tensors in name order ([`Layout`]), then encoded as
//! [`Compression`] says: dense `f32`, `int8` with one scale per tensor, or
//! the top `k` entries by magnitude with their indices (Stich et al. 2018,
//! Lin et al. 2018). What an encoding loses is not lost: [`ErrorFeedback`]
//! keeps it on the boat and adds it to the next round's update, so the sum
//! of what the shore receives tracks the sum of the boat's updates.
//!
//! An [`Encoded`] update is a handful of named arrays (`delta`; `q` and
//! `scale`; `idx` and `val`), what the boat's `.npz` file holds and what the
//! Flower ClientApp puts in its reply; the ServerApp decodes them with the
//! same layout (`trainer/federated/picket_fed/codec.py`).

use std::collections::HashMap;
use std::fmt;
use std::ops::Range;
use std::str::FromStr;

use candle_core::{Device, Tensor};

/// How an update is encoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Compression {
    /// Every entry as `f32`.
    None,
    /// Every entry as a signed byte, `round(x / scale)` in `[-127, 127]`
    /// (sent as `q + 128`, an unsigned byte), with one `f32` scale per
    /// tensor, `max |x| / 127`.
    Int8,
    /// The `fraction` of entries largest in magnitude, as `u32` indices
    /// into the flat layout and their `f32` values; at least one.
    TopK {
        /// Share of the entries sent, in `(0, 1]`.
        fraction: f64,
    },
}

impl FromStr for Compression {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "none" => Ok(Self::None),
            "int8" => Ok(Self::Int8),
            _ => {
                let f = s.strip_prefix("topk:").ok_or_else(|| {
                    anyhow::anyhow!(
                        "unknown compression {s:?}: none, int8 or topk:FRACTION (topk:0.01)"
                    )
                })?;
                let fraction: f64 = f
                    .parse()
                    .map_err(|_| anyhow::anyhow!("topk:{f}: the fraction is not a number"))?;
                anyhow::ensure!(
                    fraction > 0.0 && fraction <= 1.0,
                    "topk:{f}: the fraction must be in (0, 1]"
                );
                Ok(Self::TopK { fraction })
            }
        }
    }
}

impl fmt::Display for Compression {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::None => write!(f, "none"),
            Self::Int8 => write!(f, "int8"),
            Self::TopK { fraction } => write!(f, "topk:{fraction}"),
        }
    }
}

/// The policy's tensors in name order, each with its shape: how a set of
/// weights becomes one flat vector and back.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Name and shape of each tensor, sorted by name.
    pub tensors: Vec<(String, Vec<usize>)>,
}

impl Layout {
    /// The layout of `weights`.
    pub fn of(weights: &HashMap<String, Tensor>) -> Self {
        let mut tensors: Vec<(String, Vec<usize>)> = weights
            .iter()
            .map(|(n, t)| (n.clone(), t.dims().to_vec()))
            .collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Self { tensors }
    }

    /// Entries over every tensor.
    pub fn len(&self) -> usize {
        self.ranges().last().map_or(0, |r| r.end)
    }

    /// Whether the layout has no entry.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Each tensor's range in the flat vector.
    pub fn ranges(&self) -> impl Iterator<Item = Range<usize>> + '_ {
        let mut at = 0;
        self.tensors.iter().map(move |(_, shape)| {
            let n: usize = shape.iter().product();
            at += n;
            at - n..at
        })
    }

    /// The name of the tensor holding flat entry `i` (`None` past the end).
    pub fn name_of(&self, i: usize) -> Option<&str> {
        self.ranges()
            .zip(&self.tensors)
            .find(|(r, _)| r.contains(&i))
            .map(|(_, (name, _))| name.as_str())
    }

    /// `weights` as one vector in this layout (every tensor must be there).
    pub fn flatten(&self, weights: &HashMap<String, Tensor>) -> anyhow::Result<Vec<f32>> {
        let mut flat = Vec::with_capacity(self.len());
        for (name, shape) in &self.tensors {
            let t = weights
                .get(name)
                .ok_or_else(|| anyhow::anyhow!("no tensor {name}"))?;
            anyhow::ensure!(t.dims() == shape.as_slice(), "{name} is {:?}", t.dims());
            flat.extend(
                t.flatten_all()?
                    .to_dtype(candle_core::DType::F32)?
                    .to_vec1::<f32>()?,
            );
        }
        Ok(flat)
    }

    /// The tensors of a vector in this layout.
    pub fn unflatten(&self, flat: &[f32]) -> anyhow::Result<HashMap<String, Tensor>> {
        anyhow::ensure!(
            flat.len() == self.len(),
            "{} entries for a layout of {}",
            flat.len(),
            self.len()
        );
        self.tensors
            .iter()
            .zip(self.ranges())
            .map(|((name, shape), r)| {
                Ok((
                    name.clone(),
                    Tensor::from_slice(&flat[r], shape.as_slice(), &Device::Cpu)?,
                ))
            })
            .collect()
    }
}

/// An encoded update.
#[derive(Debug, Clone, PartialEq)]
pub enum Encoded {
    /// [`Compression::None`]: `delta`, every entry.
    Dense(Vec<f32>),
    /// [`Compression::Int8`]: `q` (`round(x / scale) + 128`), `scale` per tensor.
    Int8 {
        /// One byte per entry.
        q: Vec<u8>,
        /// One scale per tensor of the layout.
        scale: Vec<f32>,
    },
    /// [`Compression::TopK`]: `idx` (ascending) and `val`.
    Sparse {
        /// Indices into the flat layout, ascending.
        idx: Vec<u32>,
        /// The entries at them.
        val: Vec<f32>,
    },
}

impl Encoded {
    /// Encodes `v` (flat, in `layout`) as `compression` says.
    pub fn encode(compression: Compression, v: &[f32], layout: &Layout) -> Self {
        match compression {
            Compression::None => Self::Dense(v.to_vec()),
            Compression::Int8 => {
                let mut q = Vec::with_capacity(v.len());
                let mut scale = Vec::with_capacity(layout.tensors.len());
                for r in layout.ranges() {
                    let part = &v[r];
                    let max = part.iter().fold(0f32, |m, x| m.max(x.abs()));
                    let s = max / 127.0;
                    scale.push(s);
                    q.extend(part.iter().map(|x| {
                        let level = if s > 0.0 {
                            (x / s).round().clamp(-127.0, 127.0)
                        } else {
                            0.0
                        };
                        (level as i16 + 128) as u8
                    }));
                }
                Self::Int8 { q, scale }
            }
            Compression::TopK { fraction } => {
                let k = ((v.len() as f64 * fraction).ceil() as usize).clamp(1, v.len().max(1));
                let mut idx: Vec<u32> = (0..v.len() as u32).collect();
                if k < idx.len() {
                    idx.select_nth_unstable_by(k - 1, |&a, &b| {
                        v[b as usize].abs().total_cmp(&v[a as usize].abs())
                    });
                    idx.truncate(k);
                }
                idx.sort_unstable();
                let val = idx.iter().map(|&i| v[i as usize]).collect();
                Self::Sparse { idx, val }
            }
        }
    }

    /// The flat update this encodes, in `layout`.
    pub fn decode(&self, layout: &Layout) -> anyhow::Result<Vec<f32>> {
        let n = layout.len();
        match self {
            Self::Dense(d) => {
                anyhow::ensure!(d.len() == n, "delta has {} entries, not {n}", d.len());
                Ok(d.clone())
            }
            Self::Int8 { q, scale } => {
                anyhow::ensure!(q.len() == n, "q has {} entries, not {n}", q.len());
                anyhow::ensure!(
                    scale.len() == layout.tensors.len(),
                    "{} scales for {} tensors",
                    scale.len(),
                    layout.tensors.len()
                );
                let mut out = vec![0f32; n];
                for (r, s) in layout.ranges().zip(scale) {
                    for i in r {
                        out[i] = (f32::from(q[i]) - 128.0) * s;
                    }
                }
                Ok(out)
            }
            Self::Sparse { idx, val } => {
                anyhow::ensure!(
                    idx.len() == val.len(),
                    "{} indices, {} values",
                    idx.len(),
                    val.len()
                );
                let mut out = vec![0f32; n];
                for (&i, &x) in idx.iter().zip(val) {
                    *out.get_mut(i as usize)
                        .ok_or_else(|| anyhow::anyhow!("index {i} past {n} entries"))? = x;
                }
                Ok(out)
            }
        }
    }

    /// The encoding the named arrays hold (`delta`; `q` and `scale`;
    /// `idx` and `val`, as [`Encoded::arrays`] names them), their dtypes
    /// checked; lengths are checked against a layout by [`Encoded::decode`].
    pub fn from_arrays(arrays: &HashMap<String, Tensor>) -> anyhow::Result<Self> {
        let mut keys: Vec<&str> = arrays.keys().map(String::as_str).collect();
        keys.sort_unstable();
        let get = |k: &str| -> anyhow::Result<&Tensor> {
            let t = &arrays[k];
            anyhow::ensure!(t.rank() == 1, "{k} is {:?}, not a vector", t.dims());
            Ok(t)
        };
        let dtype_err = |k: &str, e: candle_core::Error| anyhow::anyhow!("{k}: {e}");
        Ok(match keys.as_slice() {
            ["delta"] => Self::Dense(
                get("delta")?
                    .to_vec1::<f32>()
                    .map_err(|e| dtype_err("delta", e))?,
            ),
            ["q", "scale"] => Self::Int8 {
                q: get("q")?.to_vec1::<u8>().map_err(|e| dtype_err("q", e))?,
                scale: get("scale")?
                    .to_vec1::<f32>()
                    .map_err(|e| dtype_err("scale", e))?,
            },
            ["idx", "val"] => Self::Sparse {
                idx: get("idx")?
                    .to_vec1::<u32>()
                    .map_err(|e| dtype_err("idx", e))?,
                val: get("val")?
                    .to_vec1::<f32>()
                    .map_err(|e| dtype_err("val", e))?,
            },
            other => {
                anyhow::bail!("arrays {other:?} are no known encoding (delta; q, scale; idx, val)")
            }
        })
    }

    /// The named arrays of the encoding, as the `.npz` and the Flower
    /// reply carry them.
    pub fn arrays(&self) -> anyhow::Result<Vec<(&'static str, Tensor)>> {
        let cpu = &Device::Cpu;
        Ok(match self {
            Self::Dense(d) => vec![("delta", Tensor::from_slice(d, d.len(), cpu)?)],
            Self::Int8 { q, scale } => vec![
                ("q", Tensor::from_slice(q, q.len(), cpu)?),
                ("scale", Tensor::from_slice(scale, scale.len(), cpu)?),
            ],
            Self::Sparse { idx, val } => vec![
                ("idx", Tensor::from_slice(idx, idx.len(), cpu)?),
                ("val", Tensor::from_slice(val, val.len(), cpu)?),
            ],
        })
    }

    /// Bytes of the arrays' contents (what the encoding costs on the wire
    /// before any framing).
    pub fn payload_bytes(&self) -> usize {
        match self {
            Self::Dense(d) => 4 * d.len(),
            Self::Int8 { q, scale } => q.len() + 4 * scale.len(),
            Self::Sparse { idx, val } => 4 * idx.len() + 4 * val.len(),
        }
    }
}

/// Error feedback: what the encodings have not sent yet, kept on the boat
/// and added to the next update before it is encoded.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorFeedback {
    /// The residual, flat in the layout.
    pub residual: Vec<f32>,
}

impl ErrorFeedback {
    /// No residual, for a layout of `n` entries.
    pub fn new(n: usize) -> Self {
        Self {
            residual: vec![0.0; n],
        }
    }

    /// Encodes `update + residual` and keeps what the encoding lost.
    pub fn compress(
        &mut self,
        compression: Compression,
        update: &[f32],
        layout: &Layout,
    ) -> anyhow::Result<Encoded> {
        anyhow::ensure!(
            update.len() == self.residual.len(),
            "an update of {} entries against a residual of {}",
            update.len(),
            self.residual.len()
        );
        let v: Vec<f32> = update
            .iter()
            .zip(&self.residual)
            .map(|(u, r)| u + r)
            .collect();
        let enc = Encoded::encode(compression, &v, layout);
        let sent = enc.decode(layout)?;
        for ((r, x), s) in self.residual.iter_mut().zip(&v).zip(&sent) {
            *r = x - s;
        }
        Ok(enc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> Layout {
        Layout {
            tensors: vec![("a".into(), vec![2, 3]), ("b".into(), vec![4])],
        }
    }

    fn update(seed: u32) -> Vec<f32> {
        (0..10u32)
            .map(|i| (((i * 7 + seed * 13) % 11) as f32 - 5.0) * 0.1 * (1.0 + i as f32))
            .collect()
    }

    #[test]
    fn compressions_parse_and_print_back() {
        for s in ["none", "int8", "topk:0.01", "topk:1"] {
            assert_eq!(s.parse::<Compression>().unwrap().to_string(), s);
        }
        for bad in ["gzip", "topk:0", "topk:1.5", "topk:x", "topk"] {
            assert!(bad.parse::<Compression>().is_err(), "{bad}");
        }
    }

    #[test]
    fn a_dense_update_is_sent_as_it_is() {
        let l = layout();
        let u = update(1);
        assert_eq!(
            Encoded::encode(Compression::None, &u, &l)
                .decode(&l)
                .unwrap(),
            u
        );
    }

    #[test]
    fn int8_is_within_half_a_step_of_each_tensor_s_scale() {
        let l = layout();
        let u = update(2);
        let e = Encoded::encode(Compression::Int8, &u, &l);
        let Encoded::Int8 { scale, .. } = &e else {
            panic!("not int8")
        };
        let d = e.decode(&l).unwrap();
        for (r, s) in l.ranges().zip(scale) {
            for i in r {
                assert!(
                    (d[i] - u[i]).abs() <= s / 2.0 + 1e-7,
                    "{i}: {} vs {}",
                    d[i],
                    u[i]
                );
            }
        }
        assert_eq!(e.payload_bytes(), 10 + 8);
    }

    #[test]
    fn top_k_keeps_the_largest_entries() {
        let l = layout();
        let u = update(3);
        let e = Encoded::encode(Compression::TopK { fraction: 0.3 }, &u, &l);
        let Encoded::Sparse { idx, .. } = &e else {
            panic!("not sparse")
        };
        assert_eq!(idx.len(), 3);
        let smallest_kept = idx
            .iter()
            .map(|&i| u[i as usize].abs())
            .fold(f32::MAX, f32::min);
        for (i, x) in u.iter().enumerate() {
            if !idx.contains(&(i as u32)) {
                assert!(x.abs() <= smallest_kept);
            }
        }
        let d = e.decode(&l).unwrap();
        assert_eq!(d.iter().filter(|x| **x != 0.0).count(), 3);
    }

    /// What the shore has received plus what the boat still holds is what
    /// the boat has learned, round after round.
    #[test]
    fn error_feedback_loses_nothing_over_rounds() {
        let l = layout();
        for c in [Compression::Int8, Compression::TopK { fraction: 0.2 }] {
            let mut ef = ErrorFeedback::new(l.len());
            let mut learned = vec![0f32; l.len()];
            let mut received = vec![0f32; l.len()];
            for round in 0..6 {
                let u = update(round);
                let e = ef.compress(c, &u, &l).unwrap();
                for (i, x) in e.decode(&l).unwrap().into_iter().enumerate() {
                    received[i] += x;
                    learned[i] += u[i];
                }
            }
            for i in 0..l.len() {
                assert!(
                    (received[i] + ef.residual[i] - learned[i]).abs() < 1e-5,
                    "{c}"
                );
            }
        }
    }

    #[test]
    fn bad_encodings_are_refused() {
        let l = layout();
        assert!(Encoded::Dense(vec![0.0; 3]).decode(&l).is_err());
        assert!(Encoded::Sparse {
            idx: vec![10],
            val: vec![1.0]
        }
        .decode(&l)
        .is_err());
        assert!(Encoded::Int8 {
            q: vec![128; 10],
            scale: vec![1.0]
        }
        .decode(&l)
        .is_err());
    }

    #[test]
    fn a_layout_flattens_and_back() {
        let l = layout();
        let u = update(4);
        let w = l.unflatten(&u).unwrap();
        assert_eq!(Layout::of(&w), l);
        assert_eq!(l.flatten(&w).unwrap(), u);
    }
}
