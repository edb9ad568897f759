//! The Monte Carlo kernel: the WGSL module assembled for a model and law (generated constants,
//! the controller's uniform), its override constants, the bind group layout, and the device
//! pipelines ([`Kernels`]) with their dispatch.

use super::GpuContext;
use super::chunk::{Chunk, RecCopy};
use super::layout::{
    DYN_GUST, DYN_IMP_F, DYN_IMP_T, DYN_LAW, DYN_MAX_E2, DYN_MIN_COS, DYN_P_REF, DYN_SUM_SQ,
    DYN_W_ACT, DYN_W_CMD, FAULT_DETECT_STEP, FAULT_FAIL_ROTOR, FAULT_FAIL_STEP, FAULT_GUST_KEY,
    FAULT_IMPULSE_KEY, FAULT_LOSS_ROTOR, FAULT_LOSS_STEP, FAULT_REC_INDEX, FAULT_STUCK_ROTOR,
    FAULT_STUCK_STEP, FLAG_EVENT_STEP, FLAG_IMPULSE_END, FLAG_ORIGIN, FLAG_STATUS, FLAG_WAYPOINT,
    IMPULSE_ROWS, MC_BINDINGS, McUniforms, PARAM_GUST_B, PARAM_GUST_SIGMA, PARAM_KQ, PARAM_KT,
    PARAM_LOSS, REC_NONE, RECORD_ACT_BIT, RECORD_CMD_BIT, RECORD_SETPOINT_BIT, TASK_CIRCLE,
    TASK_FIGURE_EIGHT, TASK_HOVER, TASK_STEP, TASK_WAYPOINTS,
};
use super::plain::held_law;
use super::shaders::{self, WgslConst, WgslValue, wgsl_u32};
use crate::control::twin::{ControlParams, CtrlUniforms};
use crate::error::{Error, Result};
use crate::laws::{LAW_STATE, LawKernel};
use crate::mc::record::{
    RAW_ACT, RAW_CMD, RAW_EXTRA, RAW_FORCE, RAW_KQ, RAW_KT, RAW_SETPOINT, RAW_STATUS, RAW_TORQUE,
    RAW_WIND,
};
use crate::mc::{ActionKind, IMPULSE_TABLE, MAX_TABLE, Plan};
use crate::model::ModelKind;
use std::num::NonZeroU64;

/// Most drone-steps per dispatch: bounds one dispatch to well under a second on a CPU adapter
/// and keeps desktop GPU watchdogs quiet.
const DRONE_STEPS_PER_DISPATCH: u64 = 1 << 26;

/// The controller's uniform (`ctrl`, binding 6) for `plan`: the built-in loops' constants, also
/// for caller actions on an open-loop scenario, the CPU twin's constants themselves
/// ([`ControlParams::<f32>::new`]), so that the roundings cannot drift apart; then the law's
/// uniform block (`ctrl.law`, [`crate::laws::Law::uniforms`]).
fn ctrl_uniforms(plan: &Plan) -> Vec<u8> {
    let (vehicle, k) = plan.control();
    let loops = CtrlUniforms::from(&ControlParams::<f32>::new(&vehicle, &k));
    let mut b = bytemuck::bytes_of(&loops).to_vec();
    b.extend(plan.law.uniform_bytes());
    b
}

/// The WGSL struct `CtrlUniforms` of a kernel with law `law`: the built-in loops' constants
/// (`control_params!`), then the law's block as member `law` when it has one.
pub fn ctrl_uniforms_wgsl(law: &LawKernel) -> String {
    let loops = CtrlUniforms::wgsl();
    if law.members.is_empty() {
        return loops;
    }
    let body = loops.trim_end().strip_suffix('}').expect("a WGSL struct");
    format!("{body}    law: LawUniforms,\n}}\n{}", law.uniforms_wgsl)
}

/// The constants the Monte Carlo kernel of `model` adds to [`shaders::prelude`]: the RNG's,
/// the column layout of its buffers, the raw row of src/mc/record/mod.rs, task and action codes (the status codes are the prelude's),
/// table sizes.
pub fn mc_constants(model: ModelKind) -> Vec<WgslConst> {
    let u = WgslValue::U32;
    let c = wgsl_u32;
    let mut v = vec![
        ("SQRT_3", WgslValue::F32(crate::rng::SQRT_3 as f32)),
        ("N_STATE", c(model.state_dim())),
        ("TASK_HOVER", u(TASK_HOVER)),
        ("TASK_WAYPOINTS", u(TASK_WAYPOINTS)),
        ("TASK_STEP", u(TASK_STEP)),
        ("TASK_CIRCLE", u(TASK_CIRCLE)),
        ("TASK_FIGURE_EIGHT", u(TASK_FIGURE_EIGHT)),
        (
            "PHASE_TO_RAD",
            WgslValue::F32(crate::mc::PHASE_TO_RAD as f32),
        ),
        ("DYN_W_ACT", c(DYN_W_ACT)),
        ("DYN_W_CMD", c(DYN_W_CMD)),
        ("DYN_LAW", c(DYN_LAW)),
        ("LAW_STATE", c(LAW_STATE)),
        ("DYN_GUST", c(DYN_GUST)),
        ("DYN_P_REF", c(DYN_P_REF)),
        ("DYN_SUM_SQ", c(DYN_SUM_SQ)),
        ("DYN_MAX_E2", c(DYN_MAX_E2)),
        ("DYN_MIN_COS", c(DYN_MIN_COS)),
        ("DYN_IMP_F", c(DYN_IMP_F)),
        ("DYN_IMP_T", c(DYN_IMP_T)),
        ("PARAM_KT", c(PARAM_KT)),
        ("PARAM_KQ", c(PARAM_KQ)),
        ("PARAM_LOSS", c(PARAM_LOSS)),
        ("PARAM_GUST_B", c(PARAM_GUST_B)),
        ("PARAM_GUST_SIGMA", c(PARAM_GUST_SIGMA)),
        ("FLAG_STATUS", c(FLAG_STATUS)),
        ("FLAG_EVENT_STEP", c(FLAG_EVENT_STEP)),
        ("FLAG_WAYPOINT", c(FLAG_WAYPOINT)),
        ("FLAG_IMPULSE_END", c(FLAG_IMPULSE_END)),
        ("FLAG_ORIGIN", c(FLAG_ORIGIN)),
        ("ACTION_BUILTIN", u(ActionKind::Builtin.code())),
        ("ACTION_MOTORS", u(ActionKind::Motors.code())),
        ("ACTION_THRUST_RATES", u(ActionKind::ThrustRates.code())),
        ("ACTION_VELOCITY", u(ActionKind::Velocity.code())),
        ("ACTION_POSITION", u(ActionKind::Position.code())),
        ("ACTION_WIDTH", c(crate::mc::ACTION_WIDTH)),
        ("FAULT_FAIL_ROTOR", c(FAULT_FAIL_ROTOR)),
        ("FAULT_FAIL_STEP", c(FAULT_FAIL_STEP)),
        ("FAULT_LOSS_ROTOR", c(FAULT_LOSS_ROTOR)),
        ("FAULT_LOSS_STEP", c(FAULT_LOSS_STEP)),
        ("FAULT_STUCK_ROTOR", c(FAULT_STUCK_ROTOR)),
        ("FAULT_STUCK_STEP", c(FAULT_STUCK_STEP)),
        ("FAULT_GUST_KEY", c(FAULT_GUST_KEY)),
        ("FAULT_IMPULSE_KEY", c(FAULT_IMPULSE_KEY)),
        ("FAULT_REC_INDEX", c(FAULT_REC_INDEX)),
        ("FAULT_DETECT_STEP", c(FAULT_DETECT_STEP)),
        ("REC_NONE", u(REC_NONE)),
        ("RECORD_CMD_BIT", u(RECORD_CMD_BIT)),
        ("RECORD_ACT_BIT", u(RECORD_ACT_BIT)),
        ("RECORD_SETPOINT_BIT", u(RECORD_SETPOINT_BIT)),
        ("RAW_WIND", c(RAW_WIND)),
        ("RAW_FORCE", c(RAW_FORCE)),
        ("RAW_TORQUE", c(RAW_TORQUE)),
        ("RAW_KT", c(RAW_KT)),
        ("RAW_KQ", c(RAW_KQ)),
        ("MAX_TABLE", c(MAX_TABLE)),
        ("IMPULSE_TABLE", c(IMPULSE_TABLE)),
        ("IMPULSE_ROWS", c(IMPULSE_ROWS)),
    ];
    v.extend(
        config_blocks(model)
            .iter()
            .enumerate()
            .map(|(b, &cfg)| (CONFIG_NAMES[b], WgslValue::Bool(cfg))),
    );
    v
}

/// The WGSL names of the state blocks' configuration flags.
const CONFIG_NAMES: [&str; 4] = ["CONFIG_0", "CONFIG_1", "CONFIG_2", "CONFIG_3"];

/// Which of the model's four state blocks (`struct State`'s `b0..b3`) are configuration,
/// integrated second by the semi-implicit Euler step: the twin's `CONFIG` at each block's first
/// component (the blocks' lengths from the description).
fn config_blocks(model: ModelKind) -> [bool; 4] {
    let kinds = model.description().block_kinds;
    let mut starts = [0usize; 4];
    for b in 1..4 {
        starts[b] = starts[b - 1] + kinds[b - 1].components();
    }
    crate::model::with_model!(model, |N, M| {
        let cfg = <M as crate::model::Twin<N>>::CONFIG;
        starts.map(|k| cfg[k])
    })
}

/// Every constant generated into the Monte Carlo kernel of `model`: [`shaders::prelude_constants`]
/// then [`mc_constants`].
pub fn generated_constants(model: ModelKind) -> Vec<WgslConst> {
    let mut v = shaders::prelude_constants();
    v.extend(mc_constants(model));
    v
}

/// The complete WGSL module of the Monte Carlo kernel for `model` with the default law (the
/// PID; entry point `mc_step`).
pub fn shader_source(model: ModelKind) -> String {
    shader_source_for(model, &held_law())
}

/// The complete WGSL module of the Monte Carlo kernel for `model` flying law `law`: the law's
/// file from the registry (`crate::laws::kernels`) and its uniform block in `ctrl`.
pub fn shader_source_for(model: ModelKind, law: &LawKernel) -> String {
    let consts = format!(
        "// Generated by src/engine/gpu/kernel.rs: do not edit.\n{}{}",
        shaders::wgsl_constants(&mc_constants(model)),
        ctrl_uniforms_wgsl(law)
    );
    // The kernel's files around the model's own (its description), in the order they were
    // always assembled: bindings, state I/O and parameters, environment, derivative,
    // integrators, controller loops, the plan's law, the model's view and mixer, RNG.
    let w = &model.description().wgsl;
    let mut parts: Vec<&str> = vec![shaders::COMMON, MC];
    parts.extend(w.support.iter().map(|f| f.source));
    parts.extend([
        MC_ENV,
        w.derivative.source,
        shaders::INTEGRATE,
        CONTROL,
        law.wgsl,
    ]);
    parts.extend(w.mc.iter().map(|f| f.source));
    // The step's stages (src/stage/), in the registry's order.
    parts.extend(crate::stage::STAGES.iter().map(|st| st.wgsl));
    parts.push(RNG_WGSL);
    let mut s = shaders::prelude();
    s.push_str(&consts);
    for p in parts {
        s.push('\n');
        s.push_str(p);
    }
    s
}

const MC: &str = include_str!("../../../shaders/mc.wgsl");
const MC_ENV: &str = include_str!("../../../shaders/mc_env.wgsl");
const CONTROL: &str = include_str!("../../../shaders/control.wgsl");
/// The kernels' RNG (`shaders/rng.wgsl`), needs `SQRT_3` from [`rng_prelude`].
pub const RNG_WGSL: &str = include_str!("../../../shaders/rng.wgsl");

/// The constant `rng.wgsl` needs, as WGSL.
pub fn rng_prelude() -> String {
    shaders::wgsl_constants(&[("SQRT_3", WgslValue::F32(crate::rng::SQRT_3 as f32))])
}

/// The bind group layout of every Monte Carlo pipeline (the [`MC_BINDINGS`] table): one for
/// studies, the stepping API and the plain plan.
pub(crate) fn bind_group_layout(ctx: &GpuContext, law: &LawKernel) -> wgpu::BindGroupLayout {
    let dev = &ctx.device;
    let entries: Vec<wgpu::BindGroupLayoutEntry> = MC_BINDINGS
        .iter()
        .map(|&(name, binding)| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: if let Some(size) = match name {
                "u" => Some(size_of::<McUniforms>()),
                "ctrl" => Some(size_of::<CtrlUniforms>() + law.uniforms_size),
                _ => None,
            } {
                wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: NonZeroU64::new(size as u64),
                }
            } else {
                wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: matches!(name, "params" | "faults" | "actions"),
                    },
                    has_dynamic_offset: false,
                    // `actions` holds vec4 elements.
                    min_binding_size: NonZeroU64::new(if name == "actions" { 16 } else { 4 }),
                }
            },
            count: None,
        })
        .collect();
    dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("quadbatch:mc_bgl"),
        entries: &entries,
    })
}

/// The Monte Carlo kernel on one device: pipeline and bind group layout for one plan.
pub(crate) struct Kernels<C: std::ops::Deref<Target = GpuContext>> {
    pub(super) ctx: C,
    pipeline: wgpu::ComputePipeline,
    pub(super) bgl: wgpu::BindGroupLayout,
    /// The controller's uniform (`ctrl`), the same for every chunk.
    pub(super) cbuf: wgpu::Buffer,
    /// Most drone-steps per dispatch.
    pub(super) dispatch_steps: u64,
}

#[doc(hidden)]
/// The override constants of the study kernel (`mc_step`) for `plan`, recording or not, with
/// commands from `acts`: the plan's features, and where the recorded rows hold each group
/// ([`device_row`]). Every override of `mc.wgsl` but the plain plan's `HELD` (and
/// `INTEGRATOR`, which both set) is set here (a naga test).
pub fn kernel_overrides(plan: &Plan, record: bool, acts: ActionKind) -> Vec<(&'static str, f64)> {
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let constants = [
        ("INTEGRATOR", plan.integrator.code() as f64),
        ("HAS_GUST", flag(plan.gust.is_some())),
        ("HAS_IMPULSE", flag(plan.impulse.is_some())),
        ("HAS_TASK", flag(plan.task.is_some())),
        ("RECORD", flag(record)),
        ("ACTIONS", acts.code() as f64),
        (
            "RECORD_GROUPS",
            plan.record.as_ref().map_or(0.0, |r| {
                let g = r.reads_extras();
                [RECORD_CMD_BIT, RECORD_ACT_BIT, RECORD_SETPOINT_BIT]
                    .iter()
                    .zip(g)
                    .filter(|(_, read)| *read)
                    .fold(0, |m, (b, _)| m | b) as f64
            }),
        ),
        ("RECORD_ENV", flag(record && writes_env(plan))),
    ];
    // Where the kernel writes each group in its rows (`device_row`).
    let row = device_row(plan);
    let nd = plan.model.state_dim();
    let at = |f: usize| row.iter().position(|&r| r == nd + f).map_or(0, |d| d - nd) as f64;
    constants
        .into_iter()
        .chain([
            ("REC_WIDTH", row.len() as f64),
            ("REC_CMD", at(RAW_CMD)),
            ("REC_ACT", at(RAW_ACT)),
            ("REC_SETPOINT", at(RAW_SETPOINT)),
            ("REC_STATUS", at(RAW_STATUS)),
            ("REC_ENV", at(RAW_WIND)),
        ])
        .collect()
}

/// Whether the kernel writes the environment of a sample (`RECORD_ENV`): wind plus gust,
/// impulse and rotor factors, all of them when the dataset reads any.
fn writes_env(plan: &Plan) -> bool {
    plan.record
        .as_ref()
        .is_some_and(|r| r.reads_extras()[3..].contains(&true))
}

/// The kernel's row of one recorded sample: the raw value ([`crate::mc::record::RawBlock`]'s row
/// index) of each value it holds, in raw-row order. Only what it writes: the state, the
/// commands, speeds and setpoint the dataset reads (`RECORD_GROUPS`), the status, and the
/// environment with `RECORD_ENV`. A lean recording (state and commands) of model q holds 18
/// of the 42 raw values: fewer bytes to copy back, and more samples per block, so fewer
/// dispatches, each of which costs a CPU adapter every drone's loads and stores.
#[doc(hidden)]
pub fn device_row(plan: &Plan) -> Vec<usize> {
    let nd = plan.model.state_dim();
    let reads = plan
        .record
        .as_ref()
        .map_or([false; 6], |r| r.reads_extras());
    let env = writes_env(plan);
    let written = |f: usize| match f {
        RAW_STATUS => true,
        f if f >= RAW_WIND => env,
        f => reads[crate::mc::record::extra_group(f)],
    };
    (0..nd)
        .chain((0..RAW_EXTRA).filter(|&f| written(f)).map(|f| nd + f))
        .collect()
}

impl<C: std::ops::Deref<Target = GpuContext>> Kernels<C> {
    pub(super) fn new(ctx: C, plan: &Plan, record: bool) -> Result<Self> {
        Self::with_actions(ctx, plan, record, ActionKind::Builtin)
    }

    /// The kernel with commands from `acts`.
    pub(super) fn with_actions(
        ctx: C,
        plan: &Plan,
        record: bool,
        acts: ActionKind,
    ) -> Result<Self> {
        let law = plan.law.kernel();
        let bgl = bind_group_layout(&ctx, &law);
        let constants = kernel_overrides(plan, record, acts);
        Self::build(
            ctx,
            bgl,
            plan.model,
            &law,
            "mc_step",
            &constants,
            &ctrl_uniforms(plan),
        )
    }

    /// The pipeline of entry point `entry` of `model`'s kernel flying `law`, with the override
    /// `constants` and the controller's uniform bytes `ctrl`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn build(
        ctx: C,
        bgl: wgpu::BindGroupLayout,
        model: ModelKind,
        law: &LawKernel,
        entry: &str,
        constants: &[(&str, f64)],
        ctrl: &[u8],
    ) -> Result<Self> {
        let dev = &ctx.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("quadbatch:mc_layout"),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("quadbatch:mc"),
            source: wgpu::ShaderSource::Wgsl(shader_source_for(model, law).into()),
        });
        let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&format!("quadbatch:{entry}_{}", model.name())),
            layout: Some(&layout),
            module: &module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants,
                ..Default::default()
            },
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!(
                "Monte Carlo pipeline {entry} for model {model}: {e}"
            )));
        }
        use wgpu::util::DeviceExt;
        // Constant over the plan: one buffer bound by every chunk.
        let cbuf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("quadbatch:mc_ctrl"),
            contents: ctrl,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        ctx.take_errors()?;
        Ok(Kernels {
            ctx,
            pipeline,
            bgl,
            cbuf,
            dispatch_steps: DRONE_STEPS_PER_DISPATCH,
        })
    }

    /// Submits steps `s0..s1` of chunk `c`, recording the row of step `s0` in `slot`
    /// ([`REC_NONE`]: none). `copy_rec` appends a copy of the block's rows (the kernel's,
    /// [`device_row`]) to a staging buffer.
    pub(crate) fn dispatch(
        &self,
        c: &mut Chunk,
        s0: u32,
        s1: u32,
        slot: u32,
        copy_rec: Option<RecCopy>,
    ) -> wgpu::SubmissionIndex {
        c.u.step_begin = s0;
        c.u.step_end = s1;
        c.u.rec_slot = slot;
        self.ctx
            .queue
            .write_buffer(&c.ubuf, 0, bytemuck::bytes_of(&c.u));
        let mut enc = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("quadbatch:mc"),
            });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("quadbatch:mc_step"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &c.bind_group, &[]);
            pass.dispatch_workgroups(c.groups.0, c.groups.1, 1);
        }
        if let Some(cp) = copy_rec {
            // The block's samples only (the last block of a run may hold fewer).
            let bytes = (cp.samples as usize * cp.width * c.rec_count * 4) as u64;
            enc.copy_buffer_to_buffer(&c.rec, 0, &c.rec_staging[cp.staging], 0, bytes);
        }
        self.ctx.queue.submit([enc.finish()])
    }

    /// Steps per dispatch for a chunk of `n` drones.
    pub(super) fn block(&self, plan: &Plan, n: usize) -> u32 {
        (self.dispatch_steps / n.max(1) as u64).clamp(1, plan.steps.max(1) as u64) as u32
    }
}
