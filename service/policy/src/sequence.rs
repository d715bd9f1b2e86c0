//! The policy over whole segments of an episode, for training: one banded
//! forward gives the head outputs at every tick of every segment, exactly
//! what the service's streaming path would give at that tick when the
//! segment starts at the episode's start (or holds at least
//! [`Policy::history_needed`] ticks before the tick in question).
//!
//! The service acts one tick at a time ([`crate::state`]); the trainer needs
//! thousands of ticks per update, so it runs this instead. Both share every
//! layer, the encoding and the pooling of the opponent encoder's outputs, and
//! `tests/sequence.rs` checks that they agree.

use candle_core::{DType, Tensor};

use crate::config::TemporalMode;
use crate::encoding::{EscortFeatures, FusionInput, SetBatch, TickFeatures, ADVERSARY_FEATURES};
use crate::model::Policy;
use crate::nn::Pass;
use crate::{Error, Result};

/// What the policy computes over a batch of segments, `B` segments of `E`
/// escorts, left-padded to `T` ticks.
#[derive(Debug, Clone)]
pub struct SequenceOutput {
    /// Head outputs `[B, E, T, outputs]`: for the Gaussian head mean
    /// thrust, mean rudder and their log deviations; for a discrete head
    /// one value per grid action.
    pub head: Tensor,
    /// The actor's hidden states `[B, E, T, d_model]` (the critic's escort
    /// node features).
    pub hidden: Tensor,
    /// `[B, T]`: 1.0 for real ticks, 0.0 for left padding.
    pub valid: Tensor,
}

/// `[B, T, T]` weights of the mean over each tick's last `window` valid
/// opponent-encoder outputs (the service's pooling, see `state::pool`).
fn window_means(valid: &[Vec<f32>], window: usize, device: &candle_core::Device) -> Result<Tensor> {
    let b = valid.len();
    let t = valid.first().map_or(0, Vec::len);
    let mut w = vec![0f32; b * t * t];
    for (row, v) in valid.iter().enumerate() {
        for j in 0..t {
            let lo = (j + 1).saturating_sub(window);
            let count: f32 = v[lo..=j].iter().sum();
            if count > 0.0 {
                for i in lo..=j {
                    w[(row * t + j) * t + i] = v[i] / count;
                }
            }
        }
    }
    Ok(Tensor::from_vec(w, (b, t, t), device)?)
}

impl Policy {
    /// The policy over `segments`, each a run of consecutive ticks of one
    /// episode, oldest first, all with the same number of escorts. Only the
    /// streaming architecture has a sequence form (a full-window model sees
    /// a different window at every tick).
    pub fn forward_sequences(
        &self,
        segments: &[&[TickFeatures]],
        pass: Pass,
    ) -> Result<SequenceOutput> {
        if self.temporal() != TemporalMode::Streaming {
            return Err(Error::Config(
                "sequence training needs the streaming temporal mode".into(),
            ));
        }
        let b = segments.len();
        let first = segments
            .iter()
            .find_map(|s| s.first())
            .ok_or_else(|| Error::Shape("no ticks in any segment".into()))?;
        let e = first.escorts.len();
        if let Some(bad) = segments
            .iter()
            .flat_map(|s| s.iter())
            .find(|t| t.escorts.len() != e)
        {
            return Err(Error::Shape(format!(
                "segments mix escort counts: {} and {e}",
                bad.escorts.len()
            )));
        }
        if segments.iter().any(|s| s.is_empty()) {
            return Err(Error::Shape("an empty segment".into()));
        }
        let t = segments.iter().map(|s| s.len()).max().unwrap_or(0);
        let device = self.device().clone();
        // Left padding repeats the first tick; padded ticks are masked as keys
        // and their outputs are never used.
        let tick_at = |s: &[TickFeatures], j: usize| -> usize { j.saturating_sub(t - s.len()) };
        let valid: Vec<Vec<f32>> = segments
            .iter()
            .map(|s| (0..t).map(|j| f32::from(j >= t - s.len())).collect())
            .collect();

        // Escort rows in (segment, escort, tick) order.
        let rows: Vec<&EscortFeatures> = segments
            .iter()
            .flat_map(|s| {
                (0..e).flat_map(move |k| (0..t).map(move |j| &s[tick_at(s, j)].escorts[k]))
            })
            .collect();
        let input = FusionInput::new(&rows, self.normalization(), &device)?;
        let z = self.fusion.forward(&input)?.0.reshape((b * e, t, ()))?;
        let valid_rows: Vec<f32> = valid
            .iter()
            .flat_map(|v| std::iter::repeat_n(v.iter().copied(), e).flatten())
            .collect();
        let valid_rows = Tensor::from_vec(valid_rows, (b * e, t), &device)?;
        let (hidden, _) = self.actor.forward_banded(&z, &valid_rows, pass)?; // [B*E, T, d]
        let hidden = self.actor_hidden(hidden, &z);

        let sets: Vec<&[[f32; ADVERSARY_FEATURES]]> = segments
            .iter()
            .flat_map(|s| (0..t).map(move |j| &s[tick_at(s, j)].adversary[..]))
            .collect();
        let batch = SetBatch::new(&sets, &self.normalization().adversary, &device)?;
        let tokens = self.adversary_tokens.forward(&batch)?.reshape((b, t, ()))?;
        let valid_t = Tensor::from_vec(valid.concat(), (b, t), &device)?;
        let (opp, _) = self.opponent.forward_banded(&tokens, &valid_t, pass)?; // [B, T, d_opp]
        let means = window_means(&valid, self.config().opponent.window, &device)?;
        let z_adv = means.matmul(&opp)?.reshape((b * t, ()))?; // [B*T, d_opp]

        let deltas = self.hyper.forward(&z_adv)?;
        let owner: Vec<u32> = (0..b)
            .flat_map(|s| (0..e).flat_map(move |_| (0..t).map(move |j| (s * t + j) as u32)))
            .collect();
        let owner = Tensor::from_vec(owner, b * e * t, &device)?;
        let deltas = [deltas[0].select(&owner)?, deltas[1].select(&owner)?];
        let d = hidden.dim(2)?;
        let flat = hidden.reshape((b * e * t, d))?;
        let head = self.head.forward(&flat, &deltas)?;
        Ok(SequenceOutput {
            head: head.reshape((b, e, t, self.config().action_head.outputs()))?,
            hidden: flat.reshape((b, e, t, d))?,
            valid: valid_t.to_dtype(DType::F32)?,
        })
    }
}
