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

/// The engine a command asks for (`--backend`, `sim.backend`, `QUADBATCH_BACKEND`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EngineChoice {
    /// A hardware GPU adapter if there is one (or the adapter named), else the CPU engine.
    Auto,
    /// The WGSL kernels on a wgpu adapter (a software one too).
    Gpu,
    /// The f32 SIMD CPU twin.
    Cpu,
    /// The f64 nalgebra reference.
    Reference,
}

impl EngineChoice {
    /// Parses `auto`, `gpu`, `cpu` or `reference` (the scenario's `sim.backend`).
    pub fn parse(field: &str, s: &str) -> Result<Self> {
        Ok(match s {
            "auto" => EngineChoice::Auto,
            "gpu" => EngineChoice::Gpu,
            "cpu" => EngineChoice::Cpu,
            "reference" => EngineChoice::Reference,
            _ => {
                return Err(crate::Error::invalid(
                    field,
                    s,
                    "expected auto, gpu, cpu or reference",
                ));
            }
        })
    }
}

/// What an [`EngineChoice`] resolved to on this machine.
#[derive(Debug)]
pub struct EngineSelection {
    /// The engine that runs.
    pub engine: crate::mc::EngineKind,
    /// Its GPU context, for the GPU engine.
    pub gpu: Option<std::sync::Arc<gpu::GpuContext>>,
    /// One line saying what was picked and, for `auto`, why.
    pub description: String,
}

/// The one rule every command uses to pick its engine. `Auto` takes a hardware adapter (any
/// adapter when `adapter` names one) and otherwise the CPU engine: on the same cores the f32
/// SIMD twin is faster than a software Vulkan driver (llvmpipe) running the kernels.
pub fn select_engine(choice: EngineChoice, adapter: Option<&str>) -> Result<EngineSelection> {
    use crate::mc::EngineKind;
    use std::sync::Arc;
    let cpu = || CpuBackend::new().describe();
    Ok(match choice {
        EngineChoice::Reference => EngineSelection {
            engine: EngineKind::Reference,
            gpu: None,
            description: ReferenceBackend::new().describe(),
        },
        EngineChoice::Cpu => EngineSelection {
            engine: EngineKind::Cpu,
            gpu: None,
            description: cpu(),
        },
        EngineChoice::Gpu => {
            let g = gpu::GpuContext::new(adapter)?;
            EngineSelection {
                engine: EngineKind::Gpu,
                description: g.describe(),
                gpu: Some(Arc::new(g)),
            }
        }
        EngineChoice::Auto => match gpu::GpuContext::new(adapter) {
            Ok(g) if g.info.device_type != wgpu::DeviceType::Cpu || adapter.is_some() => {
                EngineSelection {
                    engine: EngineKind::Gpu,
                    description: format!("auto picked {}", g.describe()),
                    gpu: Some(Arc::new(g)),
                }
            }
            Ok(g) => EngineSelection {
                engine: EngineKind::Cpu,
                gpu: None,
                description: format!(
                    "auto picked {} (the only adapter, {}, is a software one; --backend gpu uses it)",
                    cpu(),
                    g.info.name
                ),
            },
            Err(e) => EngineSelection {
                engine: EngineKind::Cpu,
                gpu: None,
                description: format!("auto picked {} (no GPU: {e})", cpu()),
            },
        },
    })
}
