//! The engines: one step loop per precision, each a folder of its own.
//!
//! * [`reference`]: f64 nalgebra, one drone at a time on its own clock, the ground truth.
//! * [`cpu`]: the f32 twin over SIMD lanes ([`crate::lane`]), lane groups spread over the
//!   cores by rayon.
//! * [`gpu`]: the WGSL transcription of the twin (`shaders/mc.wgsl`) on any wgpu adapter, with
//!   its device ([`gpu::GpuContext`]), limits and the generated prelude.
//!
//! Each runs the step's stages ([`crate::stage`]) in the same order, for studies (`run`), the
//! stepping API (`resident`) and the plain plan (`held`). The engines stand on the model,
//! integrator, law and stage layers and on the compiled plan ([`crate::mc::Plan`]); the study
//! layer ([`crate::mc`]), the backends ([`crate::backend`]) and the stepping API
//! ([`crate::sim`]) stand on them.

pub mod cpu;
pub mod gpu;
pub mod reference;

use crate::error::{Error, Result};
use crate::mc::{ActionKind, DroneOutcome, DroneSetup, Plan, SimBuffers, SimCore, record};
use std::sync::Arc;

/// The engine a command asks for (`--backend`, `sim.backend`, `QUADBATCH_BACKEND`), resolved by
/// [`Engine::select`]. Its variants' doc lines are the command line's help.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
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
                return Err(Error::invalid(
                    field,
                    s,
                    "expected auto, gpu, cpu or reference",
                ));
            }
        })
    }
}

/// One engine with what it runs on: the value every study, the stepping API and the commands
/// hand around.
#[derive(Clone, Debug)]
pub enum Engine {
    /// The f64 reference, on the process's thread pool.
    Reference,
    /// The f32 SIMD twin, on the process's thread pool.
    Cpu,
    /// The WGSL kernels on this device.
    Gpu(Arc<gpu::GpuContext>),
}

impl Engine {
    /// The one rule every command uses to pick its engine: `Auto` takes a hardware adapter (any
    /// adapter when `adapter` names one) and otherwise the CPU engine, since on the same cores
    /// the f32 SIMD twin is faster than a software Vulkan driver (llvmpipe) running the
    /// kernels. Returns the engine and one line saying what was picked and, for `auto`, why.
    pub fn select(choice: EngineChoice, adapter: Option<&str>) -> Result<(Engine, String)> {
        let cpu = || Engine::Cpu.describe();
        Ok(match choice {
            EngineChoice::Reference => (Engine::Reference, Engine::Reference.describe()),
            EngineChoice::Cpu => (Engine::Cpu, cpu()),
            EngineChoice::Gpu => {
                let e = Engine::Gpu(Arc::new(gpu::GpuContext::new(adapter)?));
                let d = e.describe();
                (e, d)
            }
            EngineChoice::Auto => match gpu::GpuContext::new(adapter) {
                Ok(g) if g.info.device_type != wgpu::DeviceType::Cpu || adapter.is_some() => {
                    let d = format!("auto picked {}", g.describe());
                    (Engine::Gpu(Arc::new(g)), d)
                }
                Ok(g) => (
                    Engine::Cpu,
                    format!(
                        "auto picked {} (the only adapter, {}, is a software one; --backend gpu uses it)",
                        cpu(),
                        g.info.name
                    ),
                ),
                Err(e) => (Engine::Cpu, format!("auto picked {} (no GPU: {e})", cpu())),
            },
        })
    }

    /// Name as on the command line: `reference`, `cpu` or `gpu`.
    pub const fn name(&self) -> &'static str {
        match self {
            Engine::Reference => "reference",
            Engine::Cpu => "cpu",
            Engine::Gpu(_) => "gpu",
        }
    }

    /// The precision of its arithmetic: `f64` or `f32`.
    pub const fn precision(&self) -> &'static str {
        match self {
            Engine::Reference => "f64",
            Engine::Cpu | Engine::Gpu(_) => "f32",
        }
    }

    /// Its device, for the GPU engine.
    pub fn gpu(&self) -> Option<&Arc<gpu::GpuContext>> {
        match self {
            Engine::Gpu(g) => Some(g),
            _ => None,
        }
    }

    /// Whether it is the GPU engine.
    pub const fn is_gpu(&self) -> bool {
        matches!(self, Engine::Gpu(_))
    }

    /// One line saying what runs the numbers, e.g. `cpu (f32, 8 lanes, 2 threads)`.
    pub fn describe(&self) -> String {
        match self {
            Engine::Reference => format!(
                "reference (f64 nalgebra, {} threads)",
                rayon::current_num_threads()
            ),
            Engine::Cpu => cpu::describe(rayon::current_num_threads()),
            Engine::Gpu(g) => g.describe(),
        }
    }

    /// Simulates drones `range` of `plan`, calling `progress(drones_done)` now and then
    /// (recording runs count drones times the fraction of the run done). With `sink`, the
    /// recorded drones' rows go to it block by block, in sample order ([`record`]).
    pub fn run(
        &self,
        plan: &Plan,
        range: core::ops::Range<u64>,
        progress: &(dyn Fn(u64) + Sync),
        sink: Option<&mut record::Sink>,
    ) -> Result<Vec<DroneOutcome>> {
        if sink.is_some() && plan.record.is_none() {
            return Err(Error::invalid(
                "record",
                "missing",
                "a sink needs a plan with a [record] section",
            ));
        }
        match self {
            Engine::Reference => reference::run(plan, range, progress, sink),
            Engine::Cpu => cpu::run(plan, range, progress, sink),
            Engine::Gpu(ctx) => gpu::run(ctx, plan, range, progress, sink),
        }
    }

    /// The drones `setups` of `plan` held on this engine between calls of the stepping API,
    /// commands from `acts`; their states written into `buf`.
    pub(crate) fn resident(
        &self,
        plan: &Plan,
        acts: ActionKind,
        setups: Vec<DroneSetup>,
        buf: &mut SimBuffers,
    ) -> Result<Box<dyn SimCore>> {
        match self {
            Engine::Reference => reference::resident(plan, acts, setups, buf),
            Engine::Cpu => cpu::resident(plan, acts, setups, buf),
            Engine::Gpu(ctx) => gpu::resident(ctx.clone(), plan, acts, setups, buf),
        }
    }
}

impl PartialEq for Engine {
    /// The same engine on the same device.
    fn eq(&self, other: &Self) -> bool {
        match (self, other) {
            (Engine::Gpu(a), Engine::Gpu(b)) => Arc::ptr_eq(a, b),
            (a, b) => core::mem::discriminant(a) == core::mem::discriminant(b),
        }
    }
}
