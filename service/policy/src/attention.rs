//! What the policy attended to when it acted (the paper's Figure 11): per
//! escort, the fusion encoder's weights over its six modalities, each set
//! encoder's pooling weights over its entities (radar tracks, optical
//! detections, friendlies, the fused attacker picture), and the actor's
//! temporal attention over its window in the transformer's last layer,
//! per head.
//!
//! The packed act step records it for the swarms that ask
//! ([`Policy::act_batch_attending`](crate::Policy::act_batch_attending)),
//! from the weights it computes anyway; when no swarm asks it records
//! nothing and allocates nothing. [`Policy::attention_reference`] recomputes
//! it from a swarm's raw history through candle, the reference the packed
//! path is pinned to (`tests/attention.rs`). [`AttentionWeights::summary`]
//! turns an escort's weights into what the service answers with
//! ([`domain::EscortAttention`]: the most weighted entities by id).
//!
//! [`Policy::attention_reference`]: crate::Policy::attention_reference

use domain::{
    AttackerKinematics, AttendedEntity, AttentionRequest, EntityKind, EscortAttention,
    EscortObservation,
};

use crate::config::MODALITIES;

/// One escort's attention on the tick it acted on.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AttentionWeights {
    /// The fusion weights over the modalities in [`crate::model::MODALITIES`]'
    /// order (ego, radar, optical, friendly, threats, tactical): they sum
    /// to 1 (uniform when the modalities are concatenated, an ablation).
    pub modalities: [f32; MODALITIES],
    /// Per [`EntityKind`] set, in [`EntityKind::ALL`]'s order, the pooling weight of
    /// each element in the observation's order: each sums to 1 over its
    /// elements (uniform under mean pooling, an ablation; empty when the
    /// set is).
    pub entities: [Vec<f32>; 4],
    /// Per head of the actor's last layer, the tick's weights over the
    /// window, oldest tick first and the tick itself last: each sums to 1.
    /// Empty without the temporal transformer (an ablation).
    pub temporal: Vec<Vec<f32>>,
}

impl AttentionWeights {
    /// The pooling weights over one set's elements.
    pub fn entity(&self, set: EntityKind) -> &[f32] {
        &self.entities[set as usize]
    }

    /// The temporal attention averaged over heads, oldest tick first.
    pub fn temporal_mean(&self) -> Vec<f32> {
        let Some(first) = self.temporal.first() else {
            return Vec::new();
        };
        let mut mean = vec![0.0; first.len()];
        for head in &self.temporal {
            mean.iter_mut().zip(head).for_each(|(m, w)| *m += w);
        }
        let heads = self.temporal.len() as f32;
        mean.iter_mut().for_each(|m| *m /= heads);
        mean
    }

    /// What the service reports for `escort`, the observation these
    /// weights are of (`attackers`: its tick's fused picture): the
    /// modality weights, each set's `request.top_entities` most weighted
    /// entities with their ids, largest first (ties to the lower id), and
    /// the temporal attention's mean over heads (every head too when asked).
    pub fn summary(
        &self,
        escort: &EscortObservation,
        attackers: &[AttackerKinematics],
        request: &AttentionRequest,
    ) -> EscortAttention {
        let mut entities = Vec::new();
        for kind in EntityKind::ALL {
            let ids: Vec<u32> = match kind {
                EntityKind::Radar => escort.radar_tracks.iter().map(|t| t.track_id).collect(),
                EntityKind::Optical => (0..escort.optical_detections.len() as u32).collect(),
                EntityKind::Friendly => escort.friendlies.iter().map(|f| f.escort_id).collect(),
                EntityKind::Threat => attackers.iter().map(|a| a.track_id).collect(),
            };
            let mut set: Vec<AttendedEntity> = ids
                .into_iter()
                .zip(self.entity(kind))
                .map(|(id, &weight)| AttendedEntity { kind, id, weight })
                .collect();
            set.sort_by(|a, b| b.weight.total_cmp(&a.weight).then(a.id.cmp(&b.id)));
            entities.extend(set.into_iter().take(request.top_entities));
        }
        EscortAttention {
            escort_id: escort.escort_id,
            modalities: self.modalities,
            entities,
            temporal: self.temporal_mean(),
            temporal_heads: if request.per_head {
                self.temporal.clone()
            } else {
                Vec::new()
            },
        }
    }
}

/// What the packed step records into for the rows whose swarm asked: the
/// act step's actor tokens and rows, known before it runs.
#[derive(Debug)]
pub(crate) struct Recorder {
    /// Per actor token: `row + 1` when it is the newest token of a row
    /// that records, else 0.
    newest: Vec<u32>,
    /// Per actor row, its attention when it records.
    pub(crate) rows: Vec<Option<AttentionWeights>>,
}

impl Recorder {
    /// For `tokens` actor tokens; `rows` gives each actor row's newest
    /// token and whether it records.
    pub(crate) fn new(tokens: usize, rows: impl Iterator<Item = (usize, bool)>) -> Self {
        let mut newest = vec![0; tokens];
        let rows = rows
            .enumerate()
            .map(|(r, (token, asked))| {
                asked.then(|| {
                    newest[token] = r as u32 + 1;
                    AttentionWeights::default()
                })
            })
            .collect();
        Self { newest, rows }
    }

    /// The recording row whose newest token is `token`.
    pub(crate) fn row_of(&mut self, token: usize) -> Option<&mut AttentionWeights> {
        match self.newest[token] {
            0 => None,
            r => self.rows[r as usize - 1].as_mut(),
        }
    }

    /// Row `row`, when it records.
    pub(crate) fn row(&mut self, row: usize) -> Option<&mut AttentionWeights> {
        self.rows[row].as_mut()
    }
}
