//! DAgger carried on to the run's budget ([`crate::config::DaggerConfig`]):
//! the method whose every update is the actor's cloning update
//! ([`Actor::clone_update`]) on a batch of the aggregated replay, where the
//! policy's own rollouts land labelled with the teacher's answers. It has
//! no networks and no optimizer of its own, so a checkpoint of it holds
//! the actor's state only.
//!
//! The learner that the fleet's experience feeds in the smallest form: it
//! can be no better than its teacher, and it is the reference the learning
//! methods that must beat the teacher are measured against on the same
//! episodes (a clone trained as long as they are).

use candle_nn::VarMap;

use super::{Actor, Batch, Experience, Method, Step, UpdateStats};
use crate::adam::Adam;

/// The method; its state is the actor's.
#[derive(Debug, Clone, Copy, Default)]
pub struct Dagger;

impl Method for Dagger {
    fn experience(&self) -> Experience {
        Experience::Replay
    }

    fn clones(&self) -> bool {
        true
    }

    /// A cloning update, whatever the step.
    fn update(
        &mut self,
        actor: &mut Actor,
        batch: &Batch<'_>,
        _step: Step,
    ) -> anyhow::Result<UpdateStats> {
        actor.clone_update(batch)
    }

    fn networks(&self) -> Vec<(String, &VarMap)> {
        Vec::new()
    }

    fn optimizer(&self) -> Option<&Adam> {
        None
    }

    fn optimizer_mut(&mut self) -> Option<&mut Adam> {
        None
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
