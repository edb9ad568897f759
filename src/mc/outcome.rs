//! The result of one drone ([`DroneOutcome`]), [`simulate`], and the stepping API's buffers
//! and engines ([`SimBuffers`], `SimCore`).

use super::record;
use super::{DroneSetup, Plan, Status};
use crate::engine::Engine;
use crate::error::Result;

/// Steps in the error statistics of a drone: all completed steps, less the step that
/// diverged (its state is not kept).
pub fn samples(status: Status, event_step: u32) -> u32 {
    match status {
        Status::Diverged => event_step - 1,
        _ => event_step,
    }
}

/// Result of one drone.
#[derive(Clone, Debug, PartialEq)]
pub struct DroneOutcome {
    /// Global index.
    pub index: u64,
    /// Outcome.
    pub status: Status,
    /// Physics steps completed when the event happened (the run length on success).
    pub event_step: u32,
    /// Sum over the recorded steps of the squared distance to the setpoint [m^2].
    pub sum_sq_error: f64,
    /// Largest distance to the setpoint [m].
    pub max_error: f64,
    /// Smallest cosine of the tilt (body z against the vertical).
    pub min_cos_tilt: f64,
    /// Final state (at the event for a failed drone) in the model's layout.
    pub state: Vec<f64>,
}

impl DroneOutcome {
    /// RMS distance to the setpoint [m] over the recorded steps.
    pub fn rms_error(&self) -> f64 {
        match samples(self.status, self.event_step) {
            0 => 0.0,
            n => (self.sum_sq_error / n as f64).sqrt(),
        }
    }

    /// Largest tilt [rad].
    pub fn max_tilt(&self) -> f64 {
        self.min_cos_tilt.clamp(-1.0, 1.0).acos()
    }
}

/// Simulates drones `range` of `plan` on `engine` ([`Engine::run`]).
pub fn simulate(
    plan: &Plan,
    range: core::ops::Range<u64>,
    engine: &Engine,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    engine.run(plan, range, progress, sink)
}

/// Host buffers the stepping API lends its caller, written by the engines after each call:
/// drone-major states (`state_dim` values per drone, the model's own layout), status codes
/// ([`Status`] codes: [`Status::Active`] while flying) and the physics steps
/// each drone has flown in its episode (at its event for a stopped drone).
#[derive(Clone, Debug, Default)]
pub struct SimBuffers {
    /// States, `drone * state_dim + column`.
    pub state: Vec<f32>,
    /// Status codes.
    pub status: Vec<u32>,
    /// Physics steps flown in the episode.
    pub steps: Vec<u32>,
}

/// An engine held between calls of the stepping API.
pub(crate) trait SimCore: Send {
    /// One control period of every drone with `actions` (drone-major, [`ACTION_WIDTH`] each;
    /// empty for [`ActionKind::Builtin`]); writes the new states into `out`.
    fn step(&mut self, actions: &[f32], out: &mut SimBuffers) -> Result<()>;
    /// Starts drones `(batch index, draws)` again at the current step; writes their states into
    /// `out`.
    fn reset(&mut self, drones: &[(usize, DroneSetup)], out: &mut SimBuffers) -> Result<()>;
    /// The outcome of every drone so far (its episode's statistics), in batch order.
    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>>;
}
