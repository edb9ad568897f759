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
