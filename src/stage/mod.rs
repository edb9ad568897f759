//! The physics step of one drone as named stages, in the order every engine runs them:
//!
//! | stage | when | what | file |
//! |---|---|---|---|
//! | [`tick`] | each control period | the task's setpoint, the law's (or the caller's) commands | `src/stage/tick.rs`, `shaders/stage/tick.wgsl`; the laws in `src/laws/` |
//! | [`actuate`] | each physics step | faults in effect, motor lag toward the commands | `src/stage/actuate.rs`, `shaders/stage/actuate.wgsl` |
//! | [`environment`] | each control period and step | wind plus gust, impulses: the environment of the step | `src/stage/environment.rs`, `shaders/stage/environment.wgsl` |
//! | integrate | each physics step | the state advanced in that environment | `src/integrator.rs`, `shaders/integrate.wgsl` |
//! | [`check`] | each physics step | outcome limits on the new state, error and tilt metrics | `src/stage/check.rs`, `shaders/stage/check.wgsl` |
//!
//! Each stage file holds its f64 `reference` and its f32 `twin` (the CPU engine's lanes) with
//! the same function names and order of operations, and its WGSL of the same name, which the
//! GPU kernel assembles from [`STAGES`]. What a stage reads, writes, carries per drone, takes
//! from the uniforms and draws from the counter RNG is declared in its [`StageInfo`], the way
//! the [`crate::laws::Law`] trait declares a law's; `tests/suite/layout.rs` checks that each
//! stage's WGSL defines the functions it names, in the kernel of every model.

pub mod actuate;
pub mod check;
pub mod environment;
pub mod tick;

/// What a stage declares about itself.
#[derive(Debug)]
pub struct StageInfo {
    /// The stage's name, the same in the three twins.
    pub name: &'static str,
    /// The values of the step it reads (other stages' outputs, the drone's draws).
    pub reads: &'static [&'static str],
    /// The values of the step it writes.
    pub writes: &'static [&'static str],
    /// The per-drone state it carries from one step to the next (GPU `DYN_*` / `FLAG_*`
    /// columns, lane-group fields of the CPU engine, fields of the reference's drone).
    pub state: &'static [&'static str],
    /// The uniforms it reads (`McUniforms` fields on the GPU).
    pub uniforms: &'static [&'static str],
    /// The counter-RNG streams it draws from at run time (`rng::normal_keyed`, `draw_keyed`).
    pub draws: &'static [&'static str],
    /// The functions of its reference, twin and WGSL, by name.
    pub functions: &'static [&'static str],
    /// Its WGSL source, assembled into the kernel.
    pub wgsl: &'static str,
    /// Where that WGSL lives in the repository.
    pub wgsl_path: &'static str,
}

/// The registry: every stage that has its own files, in the order of the step. A new stage is
/// its file pair and one line here.
pub const STAGES: &[&StageInfo] = &[
    &tick::STAGE,
    &actuate::STAGE,
    &environment::STAGE,
    &check::STAGE,
];
