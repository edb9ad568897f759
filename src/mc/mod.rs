//! Monte Carlo engine: a scenario compiled into a [`Plan`], per-drone draws ([`DroneSetup`]), and
//! the closed-loop simulation of every drone (controller at its own rate, motors with lag and
//! limits, faults, wind and gusts, outcome checks) on three engines with the same meaning:
//!
//! * [`reference`]: f64, nalgebra, one drone at a time; the ground truth.
//! * [`cpu`]: the f32 twin over SIMD lanes, rayon over lane groups.
//! * [`gpu`]: `shaders/mc.wgsl`, the WGSL transcription of the twin, everything in the kernel.
//!
//! One physics step `s` (time `s dt`) of one drone:
//! 1. if `s` is a multiple of the control period: gusts advance (Gauss-Markov), the controller
//!    (or the open-loop schedule) sets the motor commands, clamped to the actuator limits;
//! 2. faults in effect at `s` set each rotor's thrust and torque factor (failure: 0, loss of
//!    effectiveness: the fraction) and freeze a stuck motor's speed;
//! 3. each motor moves towards its command, `w += (1 - exp(-dt/tau)) (w_cmd - w)` (exact first
//!    order over the step; `tau = 0` takes the command), and is held over the step;
//! 4. the integrator advances the state with the drone's own parameters, rotor factors, wind
//!    plus gust on the airspeed;
//! 5. the outcome checks run on the new state, in this order: non-finite (`diverged`), altitude
//!    below the ground (`ground`), tilt beyond the limit (`tilt`), distance to the setpoint beyond
//!    the limit (`position_error`). A drone with an event is frozen at that state.
//!
//! Draws: vehicles, rotor factors, faults and initial states are drawn on the host from the
//! counter RNG keyed by (seed, drone index, stream, counter); gust noise is drawn inside the
//! kernels from the same integer RNG ([`crate::rng::normal_keyed`]), so drone `i` sees the same
//! numbers on every backend, whatever N, chunking or shard.

pub mod output;
pub mod record;
pub mod stats;

mod actions;
mod disturbance;
mod memory;
mod outcome;
mod plan;
mod study;
mod task;

// The reference engine as `mc::reference` (the recording's NED view, `record::ned_view`).
use crate::engine::reference;

pub use crate::laws::ControlLaw;
pub use crate::status::Status;
pub use actions::{ACTION_WIDTH, ActionKind};
pub use disturbance::{
    GustPlan, IMPULSE_TABLE, ImpulsePlan, impulse_draw, impulse_draw_f32, impulse_starts,
    random_direction, random_direction_f32, table_lookup, table_lookup_f32,
};
pub use memory::{available_memory, check_memory, check_memory_sim, host_bytes_per_drone};
pub(crate) use outcome::SimCore;
pub use outcome::{DroneOutcome, SimBuffers, samples, simulate};
pub(crate) use plan::step_at;
pub use plan::{DroneSetup, FaultDraw, MAX_TABLE, NEVER, Plan, episode_seed};
pub use study::{RunOptions, RunReport, parse_shard, run_to_dir, shard_range};
pub use task::{PHASE_TO_RAD, TaskPlan, Trajectory};
