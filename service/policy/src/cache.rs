//! The per-swarm attention caches both act paths read and write: flat
//! rings of vectors written in place, one row per escort (the actor) and
//! one for the swarm's adversary stream (the opponent encoder). Below
//! [`crate::state`] (which owns them in a `SwarmState`) and
//! [`crate::packed`] (which computes on them), so neither imports the other
//! for them.

/// A fixed-capacity queue of `width`-wide vectors, oldest first, in one
/// flat buffer allocated when the cache is made: a push overwrites the
/// oldest slot in place, so a warm tick allocates nothing for its cache.
#[derive(Debug, Clone, Default)]
pub(crate) struct Ring {
    cap: usize,
    width: usize,
    len: usize,
    /// Slot of the oldest vector.
    head: usize,
    data: Vec<f32>,
}

impl Ring {
    pub(crate) fn new(cap: usize, width: usize) -> Self {
        Self {
            cap,
            width,
            len: 0,
            head: 0,
            data: vec![0.0; cap * width],
        }
    }

    /// Vectors held (at most the capacity).
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// The `i`-th oldest vector.
    pub(crate) fn get(&self, i: usize) -> &[f32] {
        debug_assert!(i < self.len);
        let slot = (self.head + i) % self.cap;
        &self.data[slot * self.width..(slot + 1) * self.width]
    }

    /// Oldest first.
    pub(crate) fn iter(&self) -> impl Iterator<Item = &[f32]> {
        (0..self.len).map(|i| self.get(i))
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
        self.data[slot * self.width..(slot + 1) * self.width].copy_from_slice(v);
    }

    pub(crate) fn bytes(&self) -> usize {
        self.data.len() * 4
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
    /// output is the mean over its window (`mean`; none otherwise).
    pub(crate) fn streaming(layers: usize, window: usize, d: usize, mean: bool) -> Self {
        let ring = |cap| Ring::new(cap, d);
        Self::Streaming {
            keys: (0..layers).map(|_| ring(window - 1)).collect(),
            values: (0..layers).map(|_| ring(window - 1)).collect(),
            outputs: ring(if mean { window } else { 0 }),
        }
    }
}
