//! Backends advance a [`Batch`] by K steps per call: the *plain plan* (the caller's states,
//! parameters and inputs held, still air, no controller; non-finite and pitch checks only) on
//! the Monte Carlo engine of each precision, so that a batch and a study step through the same
//! model x integrator dispatch, derivatives and (on the GPU) kernel, chunking and
//! out-of-memory checks.
//!
//! * [`ReferenceBackend`]: f64 nalgebra, the ground truth, for validation
//!   ([`crate::engine::reference`]).
//! * [`CpuBackend`]: the f32 twin, SIMD across drones and parallel over all cores (rayon); the
//!   fallback wherever no GPU adapter exists ([`crate::engine::cpu`]).
//! * [`GpuBackend`]: the WGSL transcription of the CPU twin on any wgpu adapter
//!   ([`crate::engine::gpu`], `shaders/mc.wgsl` with `HELD`).

pub(crate) mod cpu;
pub mod gpu;
mod reference;

pub use cpu::CpuBackend;
pub use gpu::GpuBackend;
pub use reference::ReferenceBackend;

use crate::batch::{Batch, Scalar, StepConfig};
use crate::error::Result;

/// Something that integrates batches.
pub trait Backend {
    /// Precision of the batches it takes.
    type Scalar: Scalar;
    /// One line saying what runs the numbers (e.g. `cpu (f32x8, 2 threads)`).
    fn describe(&self) -> String;
    /// Advances every active drone by `steps` steps of `cfg`, inputs held. Drones that become
    /// non-finite or reach the pitch guard are flagged and frozen; the others are untouched by
    /// that.
    fn step(&mut self, batch: &mut Batch<Self::Scalar>, cfg: &StepConfig, steps: u32)
    -> Result<()>;
    /// `xdot` of every drone, SoA (`c * len + i`), widened to f64.
    fn derivatives(&mut self, batch: &Batch<Self::Scalar>) -> Result<Vec<f64>>;
}

pub use crate::engine::{Engine, EngineChoice};
