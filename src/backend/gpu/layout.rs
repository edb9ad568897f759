//! `#[repr(C)]` mirrors of the WGSL structs, with compile-time layout asserts; a naga reflection
//! test (tests/suite/layout.rs) checks them against `shaders/step.wgsl` member by member.

use bytemuck::{Pod, Zeroable};
use core::mem::{offset_of, size_of};

/// Per-dispatch constants. Must stay in sync with `GpuStepUniforms` in `shaders/step.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GpuStepUniforms {
    /// Drones in this chunk.
    pub count: u32,
    /// Stride between SoA columns in the chunk's buffers [elements].
    pub stride: u32,
    /// Steps per dispatch.
    pub steps: u32,
    /// Batch step count before this dispatch.
    pub base_step: u32,
    /// Step [s].
    pub dt: f32,
    /// |theta| guard [rad].
    pub pitch_limit: f32,
    /// Padding to 16 bytes.
    pub _pad0: u32,
    /// Padding to 16 bytes.
    pub _pad1: u32,
}

impl GpuStepUniforms {
    /// Uniforms for `n` drones packed with stride `n`, `steps` steps of `cfg` from `base_step`.
    pub fn new(n: usize, cfg: &crate::batch::StepConfig, steps: u32, base_step: u32) -> Self {
        GpuStepUniforms {
            count: n as u32,
            stride: n as u32,
            steps,
            base_step,
            dt: cfg.dt as f32,
            pitch_limit: cfg.pitch_limit as f32,
            _pad0: 0,
            _pad1: 0,
        }
    }
}

const _: () = assert!(size_of::<GpuStepUniforms>() == 32, "GpuStepUniforms size");
const _: () = assert!(offset_of!(GpuStepUniforms, count) == 0, "count offset");
const _: () = assert!(offset_of!(GpuStepUniforms, stride) == 4, "stride offset");
const _: () = assert!(offset_of!(GpuStepUniforms, steps) == 8, "steps offset");
const _: () = assert!(
    offset_of!(GpuStepUniforms, base_step) == 12,
    "base_step offset"
);
const _: () = assert!(offset_of!(GpuStepUniforms, dt) == 16, "dt offset");
const _: () = assert!(
    offset_of!(GpuStepUniforms, pitch_limit) == 20,
    "pitch_limit offset"
);
const _: () = assert!(offset_of!(GpuStepUniforms, _pad0) == 24, "_pad0 offset");
const _: () = assert!(offset_of!(GpuStepUniforms, _pad1) == 28, "_pad1 offset");

/// `(field name, offset)` of every member, for the reflection test.
pub const GPU_STEP_UNIFORMS_FIELDS: [(&str, usize); 8] = [
    ("count", offset_of!(GpuStepUniforms, count)),
    ("stride", offset_of!(GpuStepUniforms, stride)),
    ("steps", offset_of!(GpuStepUniforms, steps)),
    ("base_step", offset_of!(GpuStepUniforms, base_step)),
    ("dt", offset_of!(GpuStepUniforms, dt)),
    ("pitch_limit", offset_of!(GpuStepUniforms, pitch_limit)),
    ("_pad0", offset_of!(GpuStepUniforms, _pad0)),
    ("_pad1", offset_of!(GpuStepUniforms, _pad1)),
];

/// Global name and `@binding` number of every resource of group 0; pipelines and bind groups
/// are built from this table and a naga test checks the WGSL against it.
pub const BINDINGS: [(&str, u32); 6] = [
    ("u", 0),
    ("state", 1),
    ("input", 2),
    ("params", 3),
    ("status", 4),
    ("event_step", 5),
];
