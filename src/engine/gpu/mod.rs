//! The Monte Carlo engine on a wgpu adapter: `shaders/mc.wgsl` runs every drone's closed loop
//! (controller, motors, faults, gusts drawn in the kernel, integrator, outcome checks) for a
//! block of steps per dispatch; drones are streamed through the device in chunks that fit its
//! binding limits, and each chunk is read back once at the end.
//!
//! By concern: the layout of the buffers and uniforms shared with the WGSL (`layout.rs`), the
//! kernel's source and pipelines (`kernel.rs`), one chunk on the device (`chunk.rs`),
//! studies (`study.rs`), the stepping API's resident engine (`resident.rs`) and the plain plan
//! (`plain.rs`); the device itself (`context.rs`) and the generated prelude ([`shaders`]).

mod chunk;
mod context;
mod kernel;
mod layout;
mod plain;
mod resident;
pub mod shaders;
mod study;

pub(crate) use chunk::Chunk;
pub use chunk::chunk_capacity;
pub use context::{AdapterReport, GpuContext, headless_vulkan_env, list_adapters};
pub(crate) use kernel::{Kernels, bind_group_layout};
pub use kernel::{
    RNG_WGSL, ctrl_uniforms_wgsl, device_row, generated_constants, kernel_overrides, mc_constants,
    rng_prelude, shader_source, shader_source_for,
};
pub use layout::{
    DYN_COLUMNS, DYN_GUST, DYN_IMP_F, DYN_IMP_T, DYN_LAW, DYN_MAX_E2, DYN_MIN_COS, DYN_P_REF,
    DYN_SUM_SQ, DYN_W_ACT, DYN_W_CMD, FAULT_COLUMNS, FAULT_DETECT_STEP, FAULT_FAIL_ROTOR,
    FAULT_FAIL_STEP, FAULT_GUST_KEY, FAULT_IMPULSE_KEY, FAULT_LOSS_ROTOR, FAULT_LOSS_STEP,
    FAULT_REC_INDEX, FAULT_STUCK_ROTOR, FAULT_STUCK_STEP, FLAG_COLUMNS, FLAG_EVENT_STEP,
    FLAG_IMPULSE_END, FLAG_ORIGIN, FLAG_STATUS, FLAG_WAYPOINT, IMPULSE_ROWS, MC_BINDINGS,
    MC_UNIFORMS_FIELDS, MODEL_PARAM_COLUMNS, McUniforms, PARAM_COLUMNS, PARAM_GUST_B,
    PARAM_GUST_SIGMA, PARAM_KQ, PARAM_KT, PARAM_LOSS, REC_NONE, RECORD_ACT_BIT, RECORD_CMD_BIT,
    RECORD_SETPOINT_BIT, TASK_CIRCLE, TASK_FIGURE_EIGHT, TASK_HOVER, TASK_STEP, TASK_WAYPOINTS,
};
pub(crate) use plain::{HeldEntry, held_capacity, held_law};
pub(crate) use resident::resident;
pub use resident::{RESET_BINDINGS, RESET_UNIFORMS_FIELDS, ResetUniforms, reset_shader_source};
pub use study::{run, run_chunked, run_split};
