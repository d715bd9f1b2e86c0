//! The per-swarm attention caches both act paths read and write: flat
//! rings of vectors written in place, one row per escort (the actor) and
//! one for the swarm's adversary stream (the opponent encoder). Below
//! [`crate::state`] (which owns them in a `SwarmState`) and
//! [`crate::packed`] (which computes on them), so neither imports the other
//! for them.

use half::f16;
use half::slice::HalfFloatSliceExt;

/// How a streaming cache stores its keys, values and past outputs: a load
/// option of a [`crate::Policy`] ([`crate::Policy::with_cache_precision`]),
/// not part of the architecture, so any checkpoint can be served either way.
/// `F16` halves a swarm's cache (at paper size 438 of a session's 536 KiB
/// are cache) at the cost of rounding every cached vector to 11 significant
/// bits; what the model computes is `f32` either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CachePrecision {
    /// Exact: the packed path equals candle to 1e-5 (the default).
    #[default]
    F32,
    /// IEEE half precision (converted with F16C where the CPU has it).
    F16,
}

/// `f32` or `f16`, the names the service's configuration uses (for
/// command-line options).
impl std::str::FromStr for CachePrecision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            other => Err(format!("{other:?} is neither f32 nor f16")),
        }
    }
}

/// A ring's slots, flat.
#[derive(Debug, Clone)]
enum Slots {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

impl Default for Slots {
    fn default() -> Self {
        Self::F32(Vec::new())
    }
}

/// A fixed-capacity queue of `width`-wide vectors, oldest first, in one
/// flat buffer allocated when the cache is made: a push overwrites the
/// oldest slot in place, so a warm tick allocates nothing for its cache.
/// Vectors go in and come out as `f32`, whatever the ring stores.
#[derive(Debug, Clone, Default)]
pub(crate) struct Ring {
    cap: usize,
    width: usize,
    len: usize,
    /// Slot of the oldest vector.
    head: usize,
    slots: Slots,
}

impl Ring {
    /// An exact (`f32`) ring.
    pub(crate) fn new(cap: usize, width: usize) -> Self {
        Self::with_precision(cap, width, CachePrecision::F32)
    }

    pub(crate) fn with_precision(cap: usize, width: usize, precision: CachePrecision) -> Self {
        let slots = match precision {
            CachePrecision::F32 => Slots::F32(vec![0.0; cap * width]),
            CachePrecision::F16 => Slots::F16(vec![f16::ZERO; cap * width]),
        };
        Self {
            cap,
            width,
            len: 0,
            head: 0,
            slots,
        }
    }

    /// Vectors held (at most the capacity).
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// Flat index range of element range `part` of the `i`-th oldest vector.
    fn range(&self, i: usize, part: std::ops::Range<usize>) -> std::ops::Range<usize> {
        debug_assert!(i < self.len && part.end <= self.width);
        let at = (self.head + i) % self.cap * self.width;
        at + part.start..at + part.end
    }

    /// Elements `part` of the `i`-th oldest vector: borrowed from the ring
    /// when it stores `f32`, converted into `buf` (at least `part.len()`
    /// long) when it stores `f16`.
    pub(crate) fn part<'a>(
        &'a self,
        i: usize,
        part: std::ops::Range<usize>,
        buf: &'a mut [f32],
    ) -> &'a [f32] {
        let n = part.len();
        let range = self.range(i, part);
        match &self.slots {
            Slots::F32(data) => &data[range],
            Slots::F16(data) => {
                data[range].convert_to_f32_slice(&mut buf[..n]);
                &buf[..n]
            }
        }
    }

    /// Copies the `i`-th oldest vector into `out` (`width` long).
    pub(crate) fn read(&self, i: usize, out: &mut [f32]) {
        let range = self.range(i, 0..self.width);
        match &self.slots {
            Slots::F32(data) => out.copy_from_slice(&data[range]),
            Slots::F16(data) => data[range].convert_to_f32_slice(out),
        }
    }

    /// Appends `v` (`width` wide), dropping the oldest vector when full.
    pub(crate) fn push(&mut self, v: &[f32]) {
        debug_assert_eq!(v.len(), self.width);
        if self.cap == 0 {
            return;
        }
        let slot = if self.len < self.cap {
            self.len += 1;
            (self.head + self.len - 1) % self.cap
        } else {
            let oldest = self.head;
            self.head = (self.head + 1) % self.cap;
            oldest
        };
        let range = slot * self.width..(slot + 1) * self.width;
        match &mut self.slots {
            Slots::F32(data) => data[range].copy_from_slice(v),
            Slots::F16(data) => data[range].convert_from_f32_slice(v),
        }
    }

    pub(crate) fn bytes(&self) -> usize {
        match &self.slots {
            Slots::F32(data) => data.len() * 4,
            Slots::F16(data) => data.len() * 2,
        }
    }
}

/// One row's (escort's, or the swarm's adversary stream's) temporal cache.
#[derive(Debug, Clone)]
pub(crate) enum RowCache {
    /// Inputs of the last `window` ticks (layer-0 embeddings).
    Full { inputs: Ring },
    /// Keys and values per layer of the last `window - 1` tokens, and the
    /// last `window` outputs (for the opponent encoder's mean; an empty
    /// ring for the actor, which reads only its newest output).
    Streaming {
        keys: Vec<Ring>,
        values: Vec<Ring>,
        outputs: Ring,
    },
}

#[derive(Debug, Clone)]
pub(crate) struct Cache {
    pub(crate) instance: u64,
    /// Raw ticks folded into this cache.
    pub(crate) consumed: u64,
    pub(crate) escorts: Vec<RowCache>,
    pub(crate) adversary: RowCache,
}

impl RowCache {
    /// An empty streaming row: `layers` key and value rings of `window - 1`
    /// vectors of width `d`, and `window` past outputs when the encoder's
    /// output is the mean over its window (`mean`; none otherwise), stored
    /// at `precision`.
    pub(crate) fn streaming(
        layers: usize,
        window: usize,
        d: usize,
        mean: bool,
        precision: CachePrecision,
    ) -> Self {
        let ring = |cap| Ring::with_precision(cap, d, precision);
        Self::Streaming {
            keys: (0..layers).map(|_| ring(window - 1)).collect(),
            values: (0..layers).map(|_| ring(window - 1)).collect(),
            outputs: ring(if mean { window } else { 0 }),
        }
    }
}
