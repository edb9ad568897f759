use super::Backend;
use crate::batch::{Batch, StepConfig};
use crate::error::Result;

/// The f64 reference backend: the plain plan (held inputs, still air) on the f64 Monte Carlo
/// engine ([`crate::engine::reference`]), one drone at a time (drones in parallel).
#[derive(Clone, Copy, Debug, Default)]
pub struct ReferenceBackend;

impl ReferenceBackend {
    /// A new reference backend.
    pub fn new() -> Self {
        ReferenceBackend
    }
}

impl Backend for ReferenceBackend {
    type Scalar = f64;

    fn describe(&self) -> String {
        crate::engine::Engine::Reference.describe()
    }

    fn step(&mut self, batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate()?;
        batch.check_step_budget(steps)?;
        crate::engine::reference::held(batch, cfg, steps);
        batch.advance_step_count(steps as u64);
        Ok(())
    }

    fn derivatives(&mut self, batch: &Batch<f64>) -> Result<Vec<f64>> {
        Ok(crate::engine::reference::held_derivatives(batch))
    }
}
