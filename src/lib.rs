//! # quadbatch
//!
//! Batched quadrotor dynamics: thousands to millions of vehicles integrated at once, by WGSL
//! compute kernels on any wgpu adapter, by an f32 SIMD CPU twin of those kernels, and by an f64
//! nalgebra reference that both are validated against, element by element.
//!
//! ```
//! use quadbatch::{Batch, CpuBackend, Backend, Integrator, ModelKind, ParamsA, StepConfig};
//! let p = ParamsA::f450();
//! let w = p.hover_speed();
//! let mut x0 = [0.0; 12];
//! x0[2] = -10.0; // 10 m up (z points down)
//! let mut batch = Batch::<f32>::uniform(ModelKind::A, 1000, &p.to_array(), &x0, &[w; 4])?;
//! CpuBackend::new().step(&mut batch, &StepConfig::new(Integrator::Rk4, 1e-3), 1000)?;
//! assert!((batch.state(0)[2] + 10.0).abs() < 1e-3); // hover stays put
//! # Ok::<(), quadbatch::Error>(())
//! ```

#![warn(missing_docs)]
// Doc comments give units in brackets, `[kg]`, `[m/s]`, `[rad]`: SI units, not links.
#![allow(rustdoc::broken_intra_doc_links)]

pub mod backend;
pub mod batch;
pub mod bench;
pub mod console;
pub mod control;
pub mod crosscheck;
pub mod engine;
pub mod error;
pub mod integrator;
pub mod lane;
pub mod laws;
pub mod mc;
pub mod model;
pub mod oracle;
pub mod params;
pub mod plot;
pub mod rng;
pub mod scenario;
pub mod sim;
pub mod stage;
pub mod status;
pub mod threads;
pub mod validate;
pub mod view;

pub use backend::{Backend, CpuBackend, GpuBackend, ReferenceBackend};
pub use batch::{Batch, StepConfig};
pub use error::{Error, Result};
pub use integrator::Integrator;
pub use model::ModelKind;
pub use params::{ParamsA, ParamsB};
pub use sim::{ActionKind, Sim, SimOptions};
pub use status::Status;
