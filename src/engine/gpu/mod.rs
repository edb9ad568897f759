//! The Monte Carlo engine on a wgpu adapter: `shaders/mc.wgsl` runs every drone's closed loop
//! (controller, motors, faults, gusts drawn in the kernel, integrator, outcome checks) for a
//! block of steps per dispatch; drones are streamed through the device in chunks that fit its
//! binding limits, and each chunk is read back once at the end.

mod context;
pub mod shaders;

pub use context::{AdapterReport, GpuContext, headless_vulkan_env, list_adapters};

use super::cpu::McTwin;
use crate::control::twin::{ControlParams, CtrlUniforms};
use crate::error::{Error, Result};
use crate::laws::{LAW_STATE, LawKernel};
use crate::mc::record::{
    RAW_ACT, RAW_CMD, RAW_EXTRA, RAW_FORCE, RAW_KQ, RAW_KT, RAW_SETPOINT, RAW_STATUS, RAW_TORQUE,
    RAW_WIND,
};
use crate::mc::{ActionKind, DroneOutcome, DroneSetup, IMPULSE_TABLE, MAX_TABLE, Plan, Status};
use crate::model::ModelKind;
use crate::model::a::ModelA;
use crate::model::b::ModelB;
use crate::model::q::ModelQ;
use crate::scenario::TaskKind;
use bytemuck::{Pod, Zeroable};
use rayon::prelude::*;
use shaders::{WORKGROUP_SIZE, WgslConst, WgslValue, wgsl_u32};
use std::num::NonZeroU64;

// Offsets of the engine's own columns after the model state in the `state` buffer
// (`DYN_*` in mc.wgsl, generated from these).
/// Actual motor speeds [rad/s] (4 columns).
pub const DYN_W_ACT: usize = 0;
/// Motor commands [rad/s] (4).
pub const DYN_W_CMD: usize = 4;
/// First of the control law's [`LAW_STATE`] state columns ([`crate::laws::Law::STATE`]; the
/// built-in loops of caller actions keep the PID's integrators in the first 6).
pub const DYN_LAW: usize = 8;
/// Gust velocity [m/s] (3).
pub const DYN_GUST: usize = DYN_LAW + LAW_STATE;
/// Setpoint [m], NED (3).
pub const DYN_P_REF: usize = DYN_GUST + 3;
/// Sum of squared position errors [m^2].
pub const DYN_SUM_SQ: usize = DYN_P_REF + 3;
/// Largest squared position error [m^2].
pub const DYN_MAX_E2: usize = DYN_SUM_SQ + 1;
/// Smallest cosine of the tilt.
pub const DYN_MIN_COS: usize = DYN_MAX_E2 + 1;
/// Impulse force in effect [N] (3).
pub const DYN_IMP_F: usize = DYN_MIN_COS + 1;
/// Impulse torque in effect [N m] (3).
pub const DYN_IMP_T: usize = DYN_IMP_F + 3;
/// Engine columns after the model state in the `state` buffer (`DYN_*`).
pub const DYN_COLUMNS: usize = DYN_IMP_T + 3;

/// Columns of the model parameters at the start of the `params` buffer (model B uses 8).
pub const MODEL_PARAM_COLUMNS: usize = 14;
/// First of the 4 thrust (c_T) factor columns of the `params` buffer.
pub const PARAM_KT: usize = MODEL_PARAM_COLUMNS;
/// First of the 4 torque (c_Q) factor columns.
pub const PARAM_KQ: usize = PARAM_KT + 4;
/// Column of the loss-of-effectiveness fraction.
pub const PARAM_LOSS: usize = PARAM_KQ + 4;
/// Column of the gust noise gain `b` [m/s] of the drone's drawn intensity
/// ([`crate::mc::GustPlan::gains`]).
pub const PARAM_GUST_B: usize = PARAM_LOSS + 1;
/// Column of the gust's initial standard deviation `sigma` [m/s] (the drawn intensity).
pub const PARAM_GUST_SIGMA: usize = PARAM_GUST_B + 1;
/// Columns of the `params` buffer: 14 model parameters, 4 + 4 rotor factors, loss fraction,
/// gust gains.
pub const PARAM_COLUMNS: usize = PARAM_GUST_SIGMA + 1;

/// Column of the status code in the `flags` buffer.
pub const FLAG_STATUS: usize = 0;
/// Column of the event step (steps completed at the event).
pub const FLAG_EVENT_STEP: usize = 1;
/// Column of the current waypoint index.
pub const FLAG_WAYPOINT: usize = 2;
/// Column of the end step of the impulse in effect.
pub const FLAG_IMPULSE_END: usize = 3;
/// Column of the global step at which the drone's episode began (0 in a study; the stepping
/// API's resets move it).
pub const FLAG_ORIGIN: usize = 4;
/// Columns of the `flags` buffer: status, event step, waypoint index, impulse end step, origin.
pub const FLAG_COLUMNS: usize = FLAG_ORIGIN + 1;

/// Column of the failed rotor in the `faults` buffer (then its first step).
pub const FAULT_FAIL_ROTOR: usize = 0;
/// First step of the rotor failure.
pub const FAULT_FAIL_STEP: usize = 1;
/// Rotor with a loss of effectiveness.
pub const FAULT_LOSS_ROTOR: usize = 2;
/// First step of the loss of effectiveness.
pub const FAULT_LOSS_STEP: usize = 3;
/// Stuck motor.
pub const FAULT_STUCK_ROTOR: usize = 4;
/// First step of the stuck motor.
pub const FAULT_STUCK_STEP: usize = 5;
/// Key of the drone's gust stream.
pub const FAULT_GUST_KEY: usize = 6;
/// Key of the drone's impulse stream.
pub const FAULT_IMPULSE_KEY: usize = 7;
/// The drone's row in the recording ([`REC_NONE`]: not recorded).
pub const FAULT_REC_INDEX: usize = 8;
/// Step at which the law knows of the rotor failure ([`crate::mc::DroneSetup::detection_step`]).
pub const FAULT_DETECT_STEP: usize = 9;
/// Columns of the `faults` buffer: three faults (rotor, step), the gust and impulse keys, the
/// drone's row in the recording, the detection step.
pub const FAULT_COLUMNS: usize = FAULT_DETECT_STEP + 1;

/// `task` of [`McUniforms`]: hold the first setpoint.
pub const TASK_HOVER: u32 = 0;
/// `task`: follow the waypoints.
pub const TASK_WAYPOINTS: u32 = 1;
/// `task`: first setpoint, the second from `switch_step` on.
pub const TASK_STEP: u32 = 2;
/// `task`: a circle about `points[0]` ([`crate::mc::Trajectory`], `traj`, `traj_step`).
pub const TASK_CIRCLE: u32 = 3;
/// `task`: a figure-eight about `points[0]`.
pub const TASK_FIGURE_EIGHT: u32 = 4;
/// `vec4<f32>` rows of each impulse quantile table of [`McUniforms`] (65 values, padded).
pub const IMPULSE_ROWS: usize = (IMPULSE_TABLE + 1).div_ceil(4);

/// Binding numbers of mc.wgsl, checked by a naga test.
pub const MC_BINDINGS: [(&str, u32); 8] = [
    ("u", 0),
    ("state", 1),
    ("params", 2),
    ("flags", 3),
    ("faults", 4),
    ("rec", 5),
    ("ctrl", 6),
    ("actions", 7),
];

/// Binding numbers of mc_reset.wgsl.
pub const RESET_BINDINGS: [(&str, u32); 6] = [
    ("r", 0),
    ("state", 1),
    ("params", 2),
    ("flags", 3),
    ("faults", 4),
    ("rows", 5),
];

/// Per-dispatch constants of mc_reset.wgsl; field for field `ResetUniforms` there.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct ResetUniforms {
    /// Drones to reset.
    pub count: u32,
    /// Column stride of the chunk's buffers.
    pub stride: u32,
    /// Columns of `state`.
    pub state_cols: u32,
    /// Columns of `params`.
    pub param_cols: u32,
    /// Columns of `flags`.
    pub flag_cols: u32,
    /// Columns of `faults`.
    pub fault_cols: u32,
    /// Workgroups along x.
    pub groups_x: u32,
    /// Padding.
    pub _pad: u32,
}

/// Name and byte offset of every field of [`ResetUniforms`], in order (checked against the
/// WGSL struct by a naga test).
pub const RESET_UNIFORMS_FIELDS: [(&str, usize); 8] = [
    ("count", core::mem::offset_of!(ResetUniforms, count)),
    ("stride", core::mem::offset_of!(ResetUniforms, stride)),
    (
        "state_cols",
        core::mem::offset_of!(ResetUniforms, state_cols),
    ),
    (
        "param_cols",
        core::mem::offset_of!(ResetUniforms, param_cols),
    ),
    ("flag_cols", core::mem::offset_of!(ResetUniforms, flag_cols)),
    (
        "fault_cols",
        core::mem::offset_of!(ResetUniforms, fault_cols),
    ),
    ("groups_x", core::mem::offset_of!(ResetUniforms, groups_x)),
    ("_pad", core::mem::offset_of!(ResetUniforms, _pad)),
];

const _: () = assert!(size_of::<ResetUniforms>() == 32, "ResetUniforms size");

/// Most drone-steps per dispatch: bounds one dispatch to well under a second on a CPU adapter
/// and keeps desktop GPU watchdogs quiet.
const DRONE_STEPS_PER_DISPATCH: u64 = 1 << 26;

/// Per-dispatch constants of mc.wgsl; field for field `McUniforms` there.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct McUniforms {
    /// Drones in the chunk.
    pub count: u32,
    /// Column stride of the SoA buffers.
    pub stride: u32,
    /// First physics step of the dispatch.
    pub step_begin: u32,
    /// One past the last physics step.
    pub step_end: u32,
    /// Physics steps per control period.
    pub per: u32,
    /// `TASK_*`: hover, waypoints, step, circle, figure-eight (unused without a task).
    pub task: u32,
    /// Setpoints in `points`.
    pub n_points: u32,
    /// Step task: first step with the second setpoint.
    pub switch_step: u32,
    /// Recording: slot in the `rec` buffer of the first sample at or after `step_begin` (the
    /// dispatch writes the rows of every sample step in `step_begin..step_end`, in consecutive
    /// slots).
    pub rec_slot: u32,
    /// Recording: physics steps between samples (samples fall on its multiples); 0 without
    /// recording.
    pub rec_every: u32,
    /// Recording: recorded drones in the chunk (the `rec` column stride).
    pub rec_count: u32,
    /// An impulse starts when its draw is below this.
    pub impulse_threshold: u32,
    /// Physics step [s].
    pub dt: f32,
    /// Control period [s].
    pub h: f32,
    /// Motor lag factor per step.
    pub motor_alpha: f32,
    /// Waypoint acceptance radius [m].
    pub radius: f32,
    /// Yaw setpoint [rad].
    pub yaw: f32,
    /// Gust decay per control period.
    pub gust_a: f32,
    /// Unused: keeps `wind` on 16 bytes (the gust gains are per drone, `PARAM_GUST_*`).
    pub _pad0: u32,
    /// Unused.
    pub _pad1: u32,
    /// Ground altitude [m].
    pub ground_altitude: f32,
    /// Cosine of the tilt limit.
    pub cos_max_tilt: f32,
    /// Squared position error limit [m^2].
    pub max_position_error2: f32,
    /// Lowest motor speed [rad/s].
    pub w_min: f32,
    /// Highest motor speed [rad/s].
    pub w_max: f32,
    /// Impulse duration [steps].
    pub impulse_steps: u32,
    /// Physics steps of an episode (the scenario's duration).
    pub episode_steps: u32,
    /// |theta| guard [rad] of the plain plan (`HELD`; models A and B).
    pub pitch_limit: f32,
    /// Wind [m/s], w unused.
    pub wind: [f32; 4],
    /// Setpoints [m], w unused.
    pub points: [[f32; 4]; MAX_TABLE],
    /// Impulse force magnitudes [N] at the quantiles `k / IMPULSE_TABLE`, padded.
    pub force_q: [[f32; 4]; IMPULSE_ROWS],
    /// Impulse torque magnitudes [N m].
    pub torque_q: [[f32; 4]; IMPULSE_ROWS],
    /// Trajectory tasks: radius [m], `r w` [m/s], `r w^2` [m/s^2], unused.
    pub traj: [f32; 4],
    /// Trajectory tasks: phase per physics step [2^-32 turns], then unused.
    pub traj_step: [u32; 4],
}

/// Name and byte offset of every field of [`McUniforms`], in order (checked against the WGSL
/// struct by a naga test).
pub const MC_UNIFORMS_FIELDS: [(&str, usize); 34] = [
    ("count", core::mem::offset_of!(McUniforms, count)),
    ("stride", core::mem::offset_of!(McUniforms, stride)),
    ("step_begin", core::mem::offset_of!(McUniforms, step_begin)),
    ("step_end", core::mem::offset_of!(McUniforms, step_end)),
    ("per", core::mem::offset_of!(McUniforms, per)),
    ("task", core::mem::offset_of!(McUniforms, task)),
    ("n_points", core::mem::offset_of!(McUniforms, n_points)),
    (
        "switch_step",
        core::mem::offset_of!(McUniforms, switch_step),
    ),
    ("rec_slot", core::mem::offset_of!(McUniforms, rec_slot)),
    ("rec_every", core::mem::offset_of!(McUniforms, rec_every)),
    ("rec_count", core::mem::offset_of!(McUniforms, rec_count)),
    (
        "impulse_threshold",
        core::mem::offset_of!(McUniforms, impulse_threshold),
    ),
    ("dt", core::mem::offset_of!(McUniforms, dt)),
    ("h", core::mem::offset_of!(McUniforms, h)),
    (
        "motor_alpha",
        core::mem::offset_of!(McUniforms, motor_alpha),
    ),
    ("radius", core::mem::offset_of!(McUniforms, radius)),
    ("yaw", core::mem::offset_of!(McUniforms, yaw)),
    ("gust_a", core::mem::offset_of!(McUniforms, gust_a)),
    ("_pad0", core::mem::offset_of!(McUniforms, _pad0)),
    ("_pad1", core::mem::offset_of!(McUniforms, _pad1)),
    (
        "ground_altitude",
        core::mem::offset_of!(McUniforms, ground_altitude),
    ),
    (
        "cos_max_tilt",
        core::mem::offset_of!(McUniforms, cos_max_tilt),
    ),
    (
        "max_position_error2",
        core::mem::offset_of!(McUniforms, max_position_error2),
    ),
    ("w_min", core::mem::offset_of!(McUniforms, w_min)),
    ("w_max", core::mem::offset_of!(McUniforms, w_max)),
    (
        "impulse_steps",
        core::mem::offset_of!(McUniforms, impulse_steps),
    ),
    (
        "episode_steps",
        core::mem::offset_of!(McUniforms, episode_steps),
    ),
    (
        "pitch_limit",
        core::mem::offset_of!(McUniforms, pitch_limit),
    ),
    ("wind", core::mem::offset_of!(McUniforms, wind)),
    ("points", core::mem::offset_of!(McUniforms, points)),
    ("force_q", core::mem::offset_of!(McUniforms, force_q)),
    ("torque_q", core::mem::offset_of!(McUniforms, torque_q)),
    ("traj", core::mem::offset_of!(McUniforms, traj)),
    ("traj_step", core::mem::offset_of!(McUniforms, traj_step)),
];

const _: () = assert!(size_of::<McUniforms>() == 960, "McUniforms size");
const _: () = assert!(
    core::mem::offset_of!(McUniforms, wind) == 112,
    "vec4 members start on 16 bytes"
);
const _: () = assert!(
    core::mem::offset_of!(McUniforms, points) == 128,
    "uniform arrays start on 16 bytes"
);
const _: () = assert!(
    core::mem::offset_of!(McUniforms, force_q) == 384,
    "uniform arrays start on 16 bytes"
);

fn uniforms(plan: &Plan) -> McUniforms {
    let mut u = McUniforms::zeroed();
    let f = |v: f64| v as f32;
    u.per = plan.per;
    u.episode_steps = plan.steps;
    u.rec_every = plan.record.as_ref().map_or(0, |r| r.every);
    u.dt = f(plan.dt);
    u.h = f(plan.h);
    u.motor_alpha = f(plan.motor_alpha);
    if let Some(gp) = plan.gust {
        u.gust_a = f(gp.a);
    }
    u.ground_altitude = f(plan.ground_altitude);
    u.cos_max_tilt = f(plan.cos_max_tilt);
    u.max_position_error2 = f(plan.max_position_error * plan.max_position_error);
    u.w_min = f(plan.w_min);
    u.w_max = f(plan.w_max);
    u.wind = [f(plan.wind[0]), f(plan.wind[1]), f(plan.wind[2]), 0.0];
    if let Some(ip) = &plan.impulse {
        u.impulse_threshold = ip.threshold;
        u.impulse_steps = ip.steps;
        for k in 0..ip.force_q.len() {
            u.force_q[k / 4][k % 4] = f(ip.force_q[k]);
            u.torque_q[k / 4][k % 4] = f(ip.torque_q[k]);
        }
    }
    if let Some(t) = &plan.task {
        u.task = match t.kind {
            TaskKind::Hover => TASK_HOVER,
            TaskKind::Waypoints => TASK_WAYPOINTS,
            TaskKind::Step => TASK_STEP,
            TaskKind::Circle => TASK_CIRCLE,
            TaskKind::FigureEight => TASK_FIGURE_EIGHT,
        };
        if let Some(tr) = &t.trajectory {
            u.traj = [f(tr.radius), f(tr.speed), f(tr.accel), 0.0];
            u.traj_step = [tr.phase_step, 0, 0, 0];
        }
        u.n_points = t.points.len() as u32;
        for (d, p) in u.points.iter_mut().zip(&t.points) {
            *d = [f(p[0]), f(p[1]), f(p[2]), 0.0];
        }
        u.switch_step = t.switch_step;
        u.radius = f(t.radius);
        u.yaw = f(t.yaw);
    }
    u
}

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
/// the column layout of its buffers, the raw row of src/mc/record.rs, task and action codes (the status codes are the prelude's),
/// table sizes.
pub fn mc_constants(model: ModelKind) -> Vec<WgslConst> {
    let u = WgslValue::U32;
    let c = wgsl_u32;
    vec![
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
    ]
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
        "// Generated by src/mc/gpu.rs: do not edit.\n{}{}",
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

/// Drones per chunk the device can hold for `model`.
pub fn chunk_capacity(ctx: &GpuContext, model: ModelKind) -> usize {
    let widest = (model.state_dim() + DYN_COLUMNS).max(PARAM_COLUMNS) as u64 * 4;
    let binding = ctx.limits.max_storage_buffer_binding_size;
    let buffer = ctx.limits.max_buffer_size;
    // The staging buffer holds the state and flag columns together.
    let staging = (model.state_dim() + DYN_COLUMNS + FLAG_COLUMNS) as u64 * 4;
    (binding / widest)
        .min(buffer / staging)
        .min(u32::MAX as u64) as usize
}

fn initial_cos_tilt(model: ModelKind, x: &[f32]) -> f32 {
    match model {
        ModelKind::Q => ModelQ::cos_tilt::<f32>(&core::array::from_fn(|c| x[c])),
        ModelKind::B => ModelB::cos_tilt::<f32>(&core::array::from_fn(|c| x[c])),
        ModelKind::A => ModelA::cos_tilt::<f32>(&core::array::from_fn(|c| x[c])),
    }
}

struct Host {
    state: Vec<f32>,
    params: Vec<f32>,
    flags: Vec<u32>,
    faults: Vec<u32>,
}

fn host_columns(plan: &Plan, setups: &[DroneSetup], rec_index: &[u32]) -> Host {
    let n = setups.len();
    let nd = plan.model.state_dim();
    let mut h = Host {
        state: vec![0.0; n * (nd + DYN_COLUMNS)],
        params: vec![0.0; n * PARAM_COLUMNS],
        flags: vec![0; n * FLAG_COLUMNS],
        faults: vec![0; n * FAULT_COLUMNS],
    };
    for (i, d) in setups.iter().enumerate() {
        let x: Vec<f32> = d
            .initial_state(plan.model)
            .iter()
            .map(|&v| v as f32)
            .collect();
        for (c, &v) in x.iter().enumerate() {
            h.state[c * n + i] = v;
        }
        // The setpoint starts at the initial position, NED (model A layout) for every model.
        for (k, &v) in d.initial.iter().take(3).enumerate() {
            h.state[(nd + DYN_P_REF + k) * n + i] = v as f32;
        }
        h.state[(nd + DYN_MIN_COS) * n + i] = initial_cos_tilt(plan.model, &x);
        let p = (plan.model.description().params.from_a)(&d.params);
        for (c, &v) in p.iter().enumerate() {
            h.params[c * n + i] = v as f32;
        }
        for r in 0..4 {
            h.params[(PARAM_KT + r) * n + i] = d.kt[r] as f32;
            h.params[(PARAM_KQ + r) * n + i] = d.kq[r] as f32;
        }
        h.params[PARAM_LOSS * n + i] = d.loss.fraction as f32;
        if let Some(gp) = plan.gust {
            // Rounded once from f64, as the CPU twin's lanes are.
            let (b, sigma) = gp.gains(d.gust_intensity);
            h.params[PARAM_GUST_B * n + i] = b as f32;
            h.params[PARAM_GUST_SIGMA * n + i] = sigma as f32;
        }
        let f = [
            (FAULT_FAIL_ROTOR, d.failure.rotor),
            (FAULT_FAIL_STEP, d.failure.step),
            (FAULT_LOSS_ROTOR, d.loss.rotor),
            (FAULT_LOSS_STEP, d.loss.step),
            (FAULT_STUCK_ROTOR, d.stuck.rotor),
            (FAULT_STUCK_STEP, d.stuck.step),
            (FAULT_GUST_KEY, d.gust_key),
            (FAULT_IMPULSE_KEY, d.impulse_key),
            (FAULT_REC_INDEX, rec_index[i]),
            (FAULT_DETECT_STEP, d.detection_step),
        ];
        for (c, v) in f {
            h.faults[c * n + i] = v;
        }
    }
    h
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

/// The law the plain plan's kernel (and [`shader_source`]) is assembled with: the module needs
/// one, `HELD` never calls it. The PID's, whose uniform block also sizes the plain plan's bind
/// group layout.
pub(crate) fn held_law() -> LawKernel {
    crate::laws::kernels()
        .into_iter()
        .find(|k| k.name == "pid")
        .expect("the pid law is registered")
}

/// Which entry point of the plain plan's kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum HeldEntry {
    /// `mc_step` with `HELD`: steps of the integrator.
    Step(crate::integrator::Integrator),
    /// `mc_derivatives`: the state columns overwritten with `xdot`.
    Derivatives,
}

/// The Monte Carlo kernel on one device: pipeline and bind group layout for one plan.
pub(crate) struct Engine<C: std::ops::Deref<Target = GpuContext>> {
    ctx: C,
    pipeline: wgpu::ComputePipeline,
    bgl: wgpu::BindGroupLayout,
    /// The controller's uniform (`ctrl`), the same for every chunk.
    cbuf: wgpu::Buffer,
    /// Most drone-steps per dispatch.
    dispatch_steps: u64,
}

/// Bits of the kernel's `RECORD_GROUPS` override: the raw row groups it writes (motor
/// commands, speeds, setpoint), those the dataset's fields read ([`RecordPlan::reads_extras`]).
///
/// [`RecordPlan::reads_extras`]: crate::mc::record::RecordPlan::reads_extras
pub const RECORD_CMD_BIT: u32 = 1;
/// See [`RECORD_CMD_BIT`].
pub const RECORD_ACT_BIT: u32 = 2;
/// See [`RECORD_CMD_BIT`].
pub const RECORD_SETPOINT_BIT: u32 = 4;

/// Row of an unrecorded drone in the `faults` record column, and `rec_slot` of a dispatch that
/// records nothing (`REC_NONE` in mc.wgsl).
pub const REC_NONE: u32 = u32::MAX;

/// The copy of a recorded block to a staging buffer at the end of its last dispatch.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RecCopy {
    /// Staging buffer.
    pub staging: usize,
    /// Samples in the block.
    pub samples: u32,
    /// Values per row ([`device_row`]).
    pub width: usize,
}

/// One chunk of drones resident on the device.
pub(crate) struct Chunk {
    setups: Vec<DroneSetup>,
    state: wgpu::Buffer,
    params: wgpu::Buffer,
    flags: wgpu::Buffer,
    faults: wgpu::Buffer,
    actions: wgpu::Buffer,
    rec: wgpu::Buffer,
    ubuf: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    u: McUniforms,
    groups: (u32, u32),
    /// Recorded drones in the chunk.
    rec_count: usize,
    /// Read-back buffers of the recording, used in turn.
    rec_staging: Vec<wgpu::Buffer>,
    /// The stepping API's current step (`None` in a study).
    clock: Option<u32>,
}

impl Chunk {
    /// The plain plan's step [s] and pitch guard [rad] for the next dispatches.
    pub(crate) fn set_held_step(&mut self, dt: f32, pitch_limit: f32) {
        self.u.dt = dt;
        self.u.pitch_limit = pitch_limit;
    }
}

/// Where a `map_async` callback reports.
type MapReceiver = std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>;

fn map_read(buf: &wgpu::Buffer) -> MapReceiver {
    let (tx, rx) = std::sync::mpsc::channel();
    buf.map_async(wgpu::MapMode::Read, .., move |r| {
        let _ = tx.send(r);
    });
    rx
}

fn mapped(rx: &MapReceiver) -> Result<()> {
    rx.recv()
        .map_err(|_| Error::Gpu("map_async callback never ran".into()))?
        .map_err(|e| Error::Gpu(format!("map_async: {e}")))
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

impl<C: std::ops::Deref<Target = GpuContext>> Engine<C> {
    fn new(ctx: C, plan: &Plan, record: bool) -> Result<Self> {
        Self::with_actions(ctx, plan, record, ActionKind::Builtin)
    }

    /// The kernel with commands from `acts`.
    fn with_actions(ctx: C, plan: &Plan, record: bool, acts: ActionKind) -> Result<Self> {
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

    /// The plain plan's kernel ([`HeldEntry`]) of `model` with `integrator`, on bind group
    /// layout `bgl` (the one of [`bind_group_layout`], so that one resident batch serves every
    /// integrator).
    pub(crate) fn held(
        ctx: C,
        bgl: wgpu::BindGroupLayout,
        model: ModelKind,
        entry: HeldEntry,
    ) -> Result<Self> {
        let (name, integrator) = match entry {
            HeldEntry::Step(i) => ("mc_step", i),
            HeldEntry::Derivatives => ("mc_derivatives", crate::integrator::Integrator::Rk4),
        };
        let constants = [("INTEGRATOR", integrator.code() as f64), ("HELD", 1.0)];
        let law = held_law();
        let ctrl = vec![0u8; size_of::<CtrlUniforms>() + law.uniforms_size];
        Self::build(ctx, bgl, model, &law, name, &constants, &ctrl)
    }

    /// The pipeline of entry point `entry` of `model`'s kernel flying `law`, with the override
    /// `constants` and the controller's uniform bytes `ctrl`.
    #[allow(clippy::too_many_arguments)]
    fn build(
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
        Ok(Engine {
            ctx,
            pipeline,
            bgl,
            cbuf,
            dispatch_steps: DRONE_STEPS_PER_DISPATCH,
        })
    }

    /// Uploads a chunk; `rec_index[i]` is drone `i`'s row in the recording, `rec_slots` the
    /// samples its recording buffer holds (0 without recording).
    fn load(
        &self,
        plan: &Plan,
        setups: Vec<DroneSetup>,
        rec_index: &[u32],
        rec_slots: u32,
    ) -> Result<Chunk> {
        let n = setups.len();
        let host = host_columns(plan, &setups, rec_index);
        let rec_count = rec_index.iter().filter(|&&j| j != REC_NONE).count();
        let rec_bytes = (rec_slots as usize * device_row(plan).len() * rec_count * 4).max(4) as u64;
        let mut u = uniforms(plan);
        u.rec_count = rec_count as u32;
        self.chunk_from(
            n,
            [
                bytemuck::cast_slice(&host.state),
                bytemuck::cast_slice(&host.params),
                bytemuck::cast_slice(&host.flags),
                bytemuck::cast_slice(&host.faults),
            ],
            None,
            (rec_bytes, rec_slots > 0, rec_count),
            u,
            setups,
            None,
        )
    }

    /// Uploads `n` drones of the plain plan: `state` and `params` the model's own columns (SoA,
    /// stride `n`), `input` drone-major (4 per drone: the `actions` binding), `status` and
    /// `event` codes; the steps are of `dt` [s] with the pitch guard `pitch_limit` [rad].
    /// `max_groups_x` caps the workgroups along x of its dispatches below the device limit.
    #[allow(
        clippy::too_many_arguments,
        reason = "the plain plan's columns and constants"
    )]
    pub(crate) fn load_held(
        &self,
        n: usize,
        state: &[f32],
        params: &[f32],
        input: &[f32],
        status: &[u32],
        event: &[u32],
        dt: f32,
        pitch_limit: f32,
        max_groups_x: Option<u32>,
    ) -> Result<Chunk> {
        // Status then event step: columns FLAG_STATUS and FLAG_EVENT_STEP, the only flags the
        // plain plan reads.
        const _: () = assert!(
            FLAG_STATUS == 0 && FLAG_EVENT_STEP == 1,
            "the plain plan uploads status then event step"
        );
        let flags: Vec<u32> = status.iter().chain(event).copied().collect();
        let mut u = McUniforms::zeroed();
        u.dt = dt;
        u.pitch_limit = pitch_limit;
        self.chunk_from(
            n,
            [
                bytemuck::cast_slice(state),
                bytemuck::cast_slice(params),
                bytemuck::cast_slice(&flags),
                // Not read by the plain plan; bound for the layout.
                bytemuck::cast_slice(&[0u32]),
            ],
            Some(bytemuck::cast_slice(input)),
            (4, false, 0),
            u,
            Vec::new(),
            max_groups_x,
        )
    }

    /// A chunk of `n` drones from the bytes of its `state`, `params`, `flags` and `faults`
    /// buffers, `actions` (or a zeroed buffer of one action per drone), a recording buffer of
    /// `rec.0` bytes (`rec.1`: with two staging buffers; `rec.2` drones recorded), uniforms
    /// `u`; one implementation of the device allocation and its out-of-memory check.
    #[allow(clippy::too_many_arguments, reason = "one chunk's buffers")]
    fn chunk_from(
        &self,
        n: usize,
        [state, params, flags, faults]: [&[u8]; 4],
        actions: Option<&[u8]>,
        (rec_bytes, rec_staged, rec_count): (u64, bool, usize),
        mut u: McUniforms,
        setups: Vec<DroneSetup>,
        max_groups_x: Option<u32>,
    ) -> Result<Chunk> {
        use wgpu::util::DeviceExt;
        let dev = &self.ctx.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let storage = |label: &str, bytes: &[u8], extra: wgpu::BufferUsages| {
            dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage: wgpu::BufferUsages::STORAGE | extra,
            })
        };
        let src = wgpu::BufferUsages::COPY_SRC;
        let state = storage("quadbatch:mc_state", state, src);
        let params = storage("quadbatch:mc_params", params, wgpu::BufferUsages::empty());
        let flags = storage("quadbatch:mc_flags", flags, src);
        let faults = storage("quadbatch:mc_faults", faults, wgpu::BufferUsages::empty());
        // One action per drone (the stepping API writes them before each dispatch; the plain
        // plan's inputs).
        let actions = match actions {
            Some(a) => storage("quadbatch:mc_actions", a, wgpu::BufferUsages::COPY_DST),
            None => dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("quadbatch:mc_actions"),
                size: (n * crate::mc::ACTION_WIDTH * 4).max(16) as u64,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
        };
        let rec = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_rec"),
            size: rec_bytes,
            usage: wgpu::BufferUsages::STORAGE | src,
            mapped_at_creation: false,
        });
        let rec_staging = if rec_staged {
            (0..2)
                .map(|_| {
                    dev.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("quadbatch:mc_rec_staging"),
                        size: rec_bytes,
                        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    })
                })
                .collect()
        } else {
            Vec::new()
        };
        let ubuf = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_uniforms"),
            size: size_of::<McUniforms>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = self.ctx.bind_buffers(
            "quadbatch:mc_bind_group",
            &self.bgl,
            &MC_BINDINGS,
            &[
                &ubuf, &state, &params, &flags, &faults, &rec, &self.cbuf, &actions,
            ],
        );
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: n as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        u.count = n as u32;
        u.stride = n as u32;
        let device_limit = self.ctx.limits.max_compute_workgroups_per_dimension;
        let limit = max_groups_x.map_or(device_limit, |m| m.clamp(1, device_limit));
        let wg = (n as u32).div_ceil(WORKGROUP_SIZE);
        let gx = wg.min(limit).max(1);
        Ok(Chunk {
            setups,
            state,
            params,
            flags,
            faults,
            actions,
            rec,
            ubuf,
            bind_group,
            u,
            groups: (gx, wg.div_ceil(gx)),
            rec_count,
            rec_staging,
            clock: None,
        })
    }

    /// Copies the first `nd` state columns and the status and event columns of the `n` drones
    /// of `c` back through a staging buffer of at most `round` bytes (several rounds for a
    /// larger chunk, so that device memory stays close to the chunk's own).
    pub(crate) fn read_held(
        &self,
        c: &Chunk,
        n: usize,
        nd: usize,
        round: usize,
    ) -> Result<(Vec<f32>, Vec<u32>, Vec<u32>)> {
        let dev = &self.ctx.device;
        let sb = n * nd * 4;
        let wb = n * 4;
        // The three columns as one virtual byte range: [state | status | event].
        let parts = [(&c.state, 0, 0, sb), (&c.flags, 0, sb, 2 * wb)];
        let total = sb + 2 * wb;
        let round = round.clamp(4, total.max(4)) / 4 * 4;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let staging = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_held_staging"),
            size: round as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: n as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        let mut bytes = Vec::with_capacity(total);
        let mut start = 0;
        while start < total {
            let len = round.min(total - start);
            let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("quadbatch:mc_held_readback"),
            });
            for &(buf, from, at, size) in &parts {
                let lo = at.max(start);
                let hi = (at + size).min(start + len);
                if lo < hi {
                    enc.copy_buffer_to_buffer(
                        buf,
                        (from + lo - at) as u64,
                        &staging,
                        (lo - start) as u64,
                        (hi - lo) as u64,
                    );
                }
            }
            let idx = self.ctx.queue.submit([enc.finish()]);
            let (tx, rx) = std::sync::mpsc::channel();
            staging.map_async(wgpu::MapMode::Read, 0..len as u64, move |r| {
                let _ = tx.send(r);
            });
            self.ctx.wait(idx)?;
            mapped(&rx)?;
            {
                let view = staging
                    .get_mapped_range(0..len as u64)
                    .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
                bytes.extend_from_slice(&view);
            }
            staging.unmap();
            start += len;
        }
        self.ctx.take_errors()?;
        Ok((
            bytemuck::allocation::pod_collect_to_vec(&bytes[..sb]),
            bytemuck::allocation::pod_collect_to_vec(&bytes[sb..sb + wb]),
            bytemuck::allocation::pod_collect_to_vec(&bytes[sb + wb..]),
        ))
    }

    /// Steps per dispatch of the plain plan for a chunk of `n` drones (the bound of studies).
    pub(crate) fn held_block(&self, n: usize) -> u32 {
        (self.dispatch_steps / n.max(1) as u64).clamp(1, u32::MAX as u64) as u32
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
    fn block(&self, plan: &Plan, n: usize) -> u32 {
        (self.dispatch_steps / n.max(1) as u64).clamp(1, plan.steps.max(1) as u64) as u32
    }

    /// Runs chunk `c` from step 0 to the end, without recording.
    fn run_chunk(&self, plan: &Plan, c: &mut Chunk, progress: &dyn Fn(f64)) -> Result<()> {
        let block = self.block(plan, c.setups.len());
        let mut s = 0u32;
        let mut last = None;
        while s < plan.steps {
            let end = s.saturating_add(block).min(plan.steps);
            let idx = self.dispatch(c, s, end, REC_NONE, None);
            // Wait on the previous dispatch: one in flight while the next is recorded.
            if let Some(prev) = last.replace(idx) {
                self.ctx.wait(prev)?;
                progress(s as f64 / plan.steps as f64);
            }
            s = end;
        }
        if let Some(prev) = last {
            self.ctx.wait(prev)?;
        }
        Ok(())
    }

    /// Reads chunk `c`'s final states and flags back as outcomes.
    fn outcomes(&self, plan: &Plan, chunk: &Chunk) -> Result<Vec<DroneOutcome>> {
        let dev = &self.ctx.device;
        let c = chunk;
        let n = c.setups.len();
        let nd = plan.model.state_dim();
        let state_bytes = (n * (nd + DYN_COLUMNS) * 4) as u64;
        let flag_bytes = (n * FLAG_COLUMNS * 4) as u64;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let staging = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_staging"),
            size: state_bytes + flag_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: n as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("quadbatch:mc_readback"),
        });
        enc.copy_buffer_to_buffer(&c.state, 0, &staging, 0, state_bytes);
        enc.copy_buffer_to_buffer(&c.flags, 0, &staging, state_bytes, flag_bytes);
        let idx = self.ctx.queue.submit([enc.finish()]);
        let rx = map_read(&staging);
        self.ctx.wait(idx)?;
        mapped(&rx)?;
        let (st, fl): (Vec<f32>, Vec<u32>) = {
            let view = staging
                .get_mapped_range(..)
                .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
            let sb = state_bytes as usize;
            (
                bytemuck::allocation::pod_collect_to_vec(&view[..sb]),
                bytemuck::allocation::pod_collect_to_vec(&view[sb..]),
            )
        };
        staging.unmap();
        (0..n)
            .map(|i| {
                let code = fl[FLAG_STATUS * n + i];
                let status = Status::from_code(code).ok_or_else(|| {
                    Error::Gpu(format!("kernel returned unknown status code {code}"))
                })?;
                let event_step = match (status, chunk.clock) {
                    // Still flying: at the end of a study, or the steps of its episode so far.
                    (Status::Active, None) => plan.steps,
                    (Status::Active, Some(now)) => now - fl[FLAG_ORIGIN * n + i],
                    _ => fl[FLAG_EVENT_STEP * n + i],
                };
                let c = |k: usize| st[k * n + i];
                Ok(DroneOutcome {
                    index: chunk.setups[i].index,
                    // Still flying (a stepping-API episode so far): a success so far.
                    status: match status {
                        Status::Active => Status::Success,
                        s => s,
                    },
                    event_step,
                    sum_sq_error: c(nd + DYN_SUM_SQ) as f64,
                    max_error: (c(nd + DYN_MAX_E2) as f64).sqrt(),
                    min_cos_tilt: c(nd + DYN_MIN_COS) as f64,
                    state: (0..nd).map(|k| c(k) as f64).collect(),
                })
            })
            .collect()
    }
}

/// Simulates drones `range` on the GPU, in chunks of at most `max_chunk` drones (the device's
/// capacity when `None`).
pub fn run_chunked(
    ctx: &GpuContext,
    plan: &Plan,
    range: core::ops::Range<u64>,
    max_chunk: Option<usize>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    run_split(ctx, plan, range, max_chunk, None, progress, sink)
}

/// [`run_chunked`] with at most `dispatch_steps` drone-steps per dispatch (default 2^26), so
/// that a sample's steps span several dispatches.
pub fn run_split(
    ctx: &GpuContext,
    plan: &Plan,
    range: core::ops::Range<u64>,
    max_chunk: Option<usize>,
    dispatch_steps: Option<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    let mut engine = Engine::new(ctx, plan, sink.is_some())?;
    if let Some(d) = dispatch_steps {
        engine.dispatch_steps = d.max(1);
    }
    let mut cap = chunk_capacity(ctx, plan.model) as u64;
    if sink.is_some() {
        // A chunk's recording buffer holds at least one sample of all its drones.
        let row = (device_row(plan).len() * 4) as u64;
        cap = cap.min(ctx.limits.max_storage_buffer_binding_size / row);
    }
    if cap == 0 {
        return Err(Error::BatchTooLarge {
            requested: range.end - range.start,
            reason: "the device cannot bind one drone's columns".into(),
        });
    }
    let cap = max_chunk.map_or(cap, |m| (m as u64).clamp(1, cap));
    let starts: Vec<u64> = (range.start..range.end).step_by(cap as usize).collect();
    let setups_of = |first: u64| -> Result<Vec<DroneSetup>> {
        let last = (first + cap).min(range.end);
        (first..last)
            .into_par_iter()
            .map(|i| plan.setup(i))
            .collect()
    };
    let total = range.end - range.start;
    let Some(sink) = sink else {
        let mut out = Vec::with_capacity(total as usize);
        for &first in &starts {
            let setups = setups_of(first)?;
            let len = setups.len() as u64;
            let none = vec![REC_NONE; setups.len()];
            let mut c = engine.load(plan, setups, &none, 0)?;
            let done = first - range.start;
            engine.run_chunk(plan, &mut c, &|f| progress(done + (f * len as f64) as u64))?;
            out.extend(engine.outcomes(plan, &c)?);
            progress(done + len);
        }
        return Ok(out);
    };
    run_recorded(&engine, plan, &range, &starts, &setups_of, progress, sink)
}

/// Every chunk resident at once, advanced one block of samples at a time (dispatches of up to
/// [`Engine::block`] steps, each writing the rows of the sample steps it flies), the block's
/// rows ([`device_row`]) copied to one of two staging buffers and read back, in the raw
/// layout and in the CPU engine's blocks, while the device runs the next.
fn run_recorded(
    engine: &Engine<&GpuContext>,
    plan: &Plan,
    range: &core::ops::Range<u64>,
    starts: &[u64],
    setups_of: &dyn Fn(u64) -> Result<Vec<DroneSetup>>,
    progress: &(dyn Fn(u64) + Sync),
    sink: &mut crate::mc::record::Sink,
) -> Result<Vec<DroneOutcome>> {
    let r = plan
        .record
        .as_ref()
        .expect("sink only with a recording plan");
    let raw = crate::mc::record::raw_width(plan.model);
    // The kernel's rows hold the values the writer reads (and the environment's rest).
    let row = device_row(plan);
    let dw = row.len();
    let mut chunks = Vec::with_capacity(starts.len());
    let mut recorded = 0usize;
    let mut loaded = Vec::new();
    for &first in starts {
        let setups = setups_of(first)?;
        let mut j = 0u32;
        let index: Vec<u32> = setups
            .iter()
            .map(|d| {
                if plan.is_recorded(d.index) {
                    j += 1;
                    j - 1
                } else {
                    REC_NONE
                }
            })
            .collect();
        recorded += j as usize;
        loaded.push((setups, index, j as usize));
    }
    let binding = engine.ctx.limits.max_storage_buffer_binding_size as usize;
    let widest = loaded.iter().map(|l| l.2).max().unwrap_or(0).max(1);
    // The writer gets the blocks the CPU engine hands over (`block_bytes` of raw values, so the
    // same row groups and the same memory bound); the device runs `per_block` samples between
    // two read-backs, a whole number of those when the binding allows: `block_bytes` of its
    // own rows, which hold only what the writer reads (fewer dispatches, each of which costs
    // a CPU adapter every drone's loads and stores).
    let host_block = crate::mc::record::samples_per_block(plan, recorded);
    let bound = (binding / (widest * dw * 4)).max(1) as u32;
    let device = crate::mc::record::samples_per_block_of(plan, recorded, dw).min(bound);
    let per_block = if device >= host_block {
        device / host_block * host_block
    } else {
        device
    };
    let host_block = host_block.min(per_block);
    for (setups, index, _) in loaded {
        chunks.push(engine.load(plan, setups, &index, per_block)?);
    }
    let offsets: Vec<usize> = chunks
        .iter()
        .scan(0, |o, c| {
            let at = *o;
            *o += c.rec_count;
            Some(at)
        })
        .collect();
    let n = range.end - range.start;
    // (first sample, samples, staging index, map receivers, last submission) of the block in
    // flight.
    type Pending = (
        u32,
        u32,
        usize,
        Vec<MapReceiver>,
        Option<wgpu::SubmissionIndex>,
    );
    let mut pending: Option<Pending> = None;
    let mut spare = None;
    let mut drain = |p: Pending, chunks: &[Chunk]| -> Result<()> {
        let (first, samples, k, rxs, idx) = p;
        // Waits for this block only; the next one is already queued behind it.
        if let Some(idx) = idx {
            engine.ctx.wait(idx)?;
        }
        // Every chunk's staging buffer mapped for the whole block.
        let mut views = Vec::with_capacity(chunks.len());
        for ((c, rx), &off) in chunks.iter().zip(&rxs).zip(&offsets) {
            if c.rec_count == 0 {
                continue;
            }
            mapped(rx)?;
            let view = c.rec_staging[k]
                .get_mapped_range(..)
                .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
            views.push((view, c.rec_count, off));
        }
        engine.ctx.take_errors()?;
        let mut p0 = 0u32;
        while p0 < samples {
            let ps = host_block.min(samples - p0);
            let mut data =
                crate::mc::record::block_buffer(spare.take(), recorded * ps as usize * raw);
            for (view, rc, off) in &views {
                let (rc, off) = (*rc, *off);
                let v: &[f32] = bytemuck::cast_slice(view);
                // The chunk's drones are one run of each (sample, value) row of the block:
                // value `d` of the kernel's row is raw value `row[d]`.
                data.par_chunks_mut(raw * recorded)
                    .zip(v.par_chunks(dw * rc).skip(p0 as usize))
                    .take(ps as usize)
                    .for_each(|(out, src)| {
                        for (&f, src) in row.iter().zip(src.chunks_exact(rc)) {
                            out[f * recorded + off..][..rc].copy_from_slice(src);
                        }
                    });
            }
            spare = sink(crate::mc::record::RawBlock {
                first: first + p0,
                samples: ps,
                data,
            })?;
            p0 += ps;
        }
        drop(views);
        for c in chunks.iter().filter(|c| c.rec_count > 0) {
            c.rec_staging[k].unmap();
        }
        Ok(())
    };
    let mut first = 0u32;
    let mut k = 0usize;
    while first < r.samples {
        let samples = per_block.min(r.samples - first);
        let mut rxs = Vec::with_capacity(chunks.len());
        let mut idx = None;
        for c in chunks.iter_mut() {
            let block = engine.block(plan, c.setups.len());
            // Dispatches of up to `block` steps across the block's samples, each writing the
            // rows of the sample steps it flies: on a CPU adapter every dispatch pays each
            // drone's loads, stores and set-up (one per sample cost lavapipe 4x the
            // unrecorded run at every 10th step).
            let (b0, b1) = (r.step_of(first), r.step_of(first + samples));
            let mut s = b0;
            while s < b1 {
                let e = s.saturating_add(block).min(b1);
                let last = e == b1 && c.rec_count > 0;
                // Samples fall on multiples of `every` (`RecordPlan::step_of`).
                let slot = s.div_ceil(r.every) - first;
                let copy = RecCopy {
                    staging: k,
                    samples,
                    width: row.len(),
                };
                idx = Some(engine.dispatch(c, s, e, slot, last.then_some(copy)));
                s = e;
            }
            if c.rec_count > 0 {
                rxs.push(map_read(&c.rec_staging[k]));
            } else {
                let (tx, rx) = std::sync::mpsc::channel();
                let _ = tx.send(Ok(()));
                rxs.push(rx);
            }
        }
        if let Some(p) = pending.take() {
            drain(p, &chunks)?;
        }
        let until = r.step_of(first + samples);
        progress((n as f64 * until as f64 / plan.steps.max(1) as f64) as u64);
        pending = Some((first, samples, k, rxs, idx));
        first += samples;
        k ^= 1;
    }
    if let Some(p) = pending.take() {
        drain(p, &chunks)?;
    }
    let mut out = Vec::with_capacity(n as usize);
    for c in &chunks {
        out.extend(engine.outcomes(plan, c)?);
    }
    Ok(out)
}

/// Simulates drones `range` (global indices) on the GPU, in index order; with `sink`, hands
/// the recorded rows over block by block.
pub fn run(
    ctx: &GpuContext,
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    run_chunked(ctx, plan, range, None, progress, sink)
}

const MC_RESET: &str = include_str!("../../../shaders/mc_reset.wgsl");

/// The complete WGSL module of the reset scatter kernel (entry point `mc_reset`).
pub fn reset_shader_source() -> String {
    let mut s = shaders::prelude();
    s.push('\n');
    s.push_str(MC_RESET);
    s
}

/// The GPU engine held between calls of the stepping API: every chunk resident on the device,
/// one dispatch per control period and chunk, the model state and flags read back once per
/// call; resets scattered on the device by `mc_reset.wgsl`.
struct Resident {
    plan: Plan,
    acts: ActionKind,
    engine: Engine<std::sync::Arc<GpuContext>>,
    chunks: Vec<Chunk>,
    /// Batch index of each chunk's first drone.
    starts: Vec<usize>,
    /// Read-back buffer of each chunk: model state columns, then the flags.
    staging: Vec<wgpu::Buffer>,
    reset_pipeline: wgpu::ComputePipeline,
    reset_bgl: wgpu::BindGroupLayout,
    /// Global step (the group clock every drone's episode origin is measured on).
    clock: u32,
}

impl Resident {
    fn read_back(&mut self, out: &mut crate::mc::SimBuffers) -> Result<()> {
        let ctx = &self.engine.ctx;
        let nd = self.plan.model.state_dim();
        let mut rxs = Vec::with_capacity(self.chunks.len());
        let mut last = None;
        for (c, st) in self.chunks.iter().zip(&self.staging) {
            let n = c.setups.len() as u64;
            let state_bytes = nd as u64 * n * 4;
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("quadbatch:sim_readback"),
                });
            // Columns 0..nd of the SoA state are one contiguous run.
            enc.copy_buffer_to_buffer(&c.state, 0, st, 0, state_bytes);
            enc.copy_buffer_to_buffer(&c.flags, 0, st, state_bytes, FLAG_COLUMNS as u64 * n * 4);
            last = Some(ctx.queue.submit([enc.finish()]));
            rxs.push(map_read(st));
        }
        if let Some(idx) = last {
            ctx.wait(idx)?;
        }
        let now = self.clock;
        for ((c, st), (rx, &b)) in self
            .chunks
            .iter()
            .zip(&self.staging)
            .zip(rxs.iter().zip(&self.starts))
        {
            mapped(rx)?;
            let n = c.setups.len();
            {
                let view = st
                    .get_mapped_range(..)
                    .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
                let words: &[u32] = bytemuck::cast_slice(&view);
                let (x, fl) = words.split_at(nd * n);
                out.state[b * nd..(b + n) * nd]
                    .par_chunks_mut(nd)
                    .enumerate()
                    .for_each(|(i, row)| {
                        for (k, v) in row.iter_mut().enumerate() {
                            *v = f32::from_bits(x[k * n + i]);
                        }
                    });
                for i in 0..n {
                    let (code, origin) = (fl[FLAG_STATUS * n + i], fl[FLAG_ORIGIN * n + i]);
                    out.status[b + i] = code;
                    out.steps[b + i] = if code == Status::Active.code() {
                        now - origin
                    } else {
                        fl[FLAG_EVENT_STEP * n + i]
                    };
                }
            }
            st.unmap();
        }
        ctx.take_errors()
    }
}

impl crate::mc::SimCore for Resident {
    fn step(&mut self, actions: &[f32], out: &mut crate::mc::SimBuffers) -> Result<()> {
        let per = self.plan.per;
        let s0 = self.clock;
        let s1 = s0
            .checked_add(per)
            .ok_or_else(|| Error::invalid("step", s0, "the batch has flown 2^32 physics steps"))?;
        let w = crate::mc::ACTION_WIDTH;
        let mut last = None;
        for (c, &b) in self.chunks.iter_mut().zip(&self.starts) {
            let n = c.setups.len();
            if self.acts != ActionKind::Builtin {
                self.engine.ctx.queue.write_buffer(
                    &c.actions,
                    0,
                    bytemuck::cast_slice(&actions[b * w..(b + n) * w]),
                );
            }
            let block = self.engine.block(&self.plan, n);
            let mut s = s0;
            while s < s1 {
                let e = s.saturating_add(block).min(s1);
                last = Some(self.engine.dispatch(c, s, e, REC_NONE, None));
                s = e;
            }
            c.clock = Some(s1);
        }
        if let Some(idx) = last {
            self.engine.ctx.wait(idx)?;
        }
        self.clock = s1;
        self.read_back(out)
    }

    fn reset(
        &mut self,
        drones: &[(usize, DroneSetup)],
        out: &mut crate::mc::SimBuffers,
    ) -> Result<()> {
        use wgpu::util::DeviceExt;
        let ctx = self.engine.ctx.clone();
        let plan = &self.plan;
        let nd = plan.model.state_dim();
        let (sc, pc, fc, qc) = (nd + DYN_COLUMNS, PARAM_COLUMNS, FLAG_COLUMNS, FAULT_COLUMNS);
        let width = 1 + sc + pc + fc + qc;
        let mut last = None;
        for (k, c) in self.chunks.iter_mut().enumerate() {
            let b = self.starts[k];
            let n = c.setups.len();
            let mut rows: Vec<u32> = Vec::new();
            for (i, d) in drones.iter().filter(|(i, _)| (b..b + n).contains(i)) {
                let mut d = d.clone();
                for f in [&mut d.failure, &mut d.loss, &mut d.stuck] {
                    if f.step != crate::mc::NEVER {
                        f.step = f.step.saturating_add(self.clock).min(crate::mc::NEVER - 1);
                    }
                }
                if d.detection_step != crate::mc::NEVER {
                    d.detection_step = d
                        .detection_step
                        .saturating_add(self.clock)
                        .min(crate::mc::NEVER - 1);
                }
                let h = host_columns(plan, std::slice::from_ref(&d), &[REC_NONE]);
                rows.push((i - b) as u32);
                rows.extend(h.state.iter().map(|v| v.to_bits()));
                rows.extend(h.params.iter().map(|v| v.to_bits()));
                let mut fl = h.flags.clone();
                fl[FLAG_ORIGIN] = self.clock;
                rows.extend(fl);
                rows.extend(h.faults.iter().copied());
                for (o, v) in out.state[i * nd..(i + 1) * nd].iter_mut().zip(&h.state) {
                    *o = *v;
                }
                out.status[*i] = Status::Active.code();
                out.steps[*i] = 0;
                c.setups[i - b] = d;
            }
            if rows.is_empty() {
                continue;
            }
            let count = (rows.len() / width) as u32;
            let limit = ctx.limits.max_compute_workgroups_per_dimension;
            let wg = count.div_ceil(WORKGROUP_SIZE);
            let gx = wg.min(limit);
            let u = ResetUniforms {
                count,
                stride: n as u32,
                state_cols: sc as u32,
                param_cols: pc as u32,
                flag_cols: fc as u32,
                fault_cols: qc as u32,
                groups_x: gx,
                _pad: 0,
            };
            let dev = &ctx.device;
            let ubuf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("quadbatch:mc_reset_uniforms"),
                contents: bytemuck::bytes_of(&u),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let rbuf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("quadbatch:mc_reset_rows"),
                contents: bytemuck::cast_slice(&rows),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let bg = ctx.bind_buffers(
                "quadbatch:mc_reset_bind_group",
                &self.reset_bgl,
                &RESET_BINDINGS,
                &[&ubuf, &c.state, &c.params, &c.flags, &c.faults, &rbuf],
            );
            let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("quadbatch:mc_reset"),
            });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("quadbatch:mc_reset"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&self.reset_pipeline);
                pass.set_bind_group(0, &bg, &[]);
                pass.dispatch_workgroups(gx, wg.div_ceil(gx), 1);
            }
            last = Some(ctx.queue.submit([enc.finish()]));
        }
        if let Some(idx) = last {
            ctx.wait(idx)?;
        }
        Ok(())
    }

    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        let mut out = Vec::with_capacity(self.starts.len());
        for c in &self.chunks {
            out.extend(self.engine.outcomes(&self.plan, c)?);
        }
        Ok(out)
    }
}

fn reset_pipeline(ctx: &GpuContext) -> Result<(wgpu::ComputePipeline, wgpu::BindGroupLayout)> {
    let dev = &ctx.device;
    let entries: Vec<wgpu::BindGroupLayoutEntry> = RESET_BINDINGS
        .iter()
        .map(|&(name, binding)| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: if name == "r" {
                    wgpu::BufferBindingType::Uniform
                } else {
                    wgpu::BufferBindingType::Storage {
                        read_only: name == "rows",
                    }
                },
                has_dynamic_offset: false,
                min_binding_size: NonZeroU64::new(if name == "r" {
                    size_of::<ResetUniforms>() as u64
                } else {
                    4
                }),
            },
            count: None,
        })
        .collect();
    let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
    let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("quadbatch:mc_reset_bgl"),
        entries: &entries,
    });
    let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("quadbatch:mc_reset_layout"),
        bind_group_layouts: &[Some(&bgl)],
        immediate_size: 0,
    });
    let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("quadbatch:mc_reset"),
        source: wgpu::ShaderSource::Wgsl(reset_shader_source().into()),
    });
    let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("quadbatch:mc_reset"),
        layout: Some(&layout),
        module: &module,
        entry_point: Some("mc_reset"),
        compilation_options: Default::default(),
        cache: None,
    });
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(Error::Gpu(format!("reset pipeline: {e}")));
    }
    ctx.take_errors()?;
    Ok((pipeline, bgl))
}

/// The GPU engine for the stepping API: the drones `setups` (in order) resident on `ctx`'s
/// device in chunks that fit its limits, commands from `acts`; their initial states written
/// into `out`.
pub(crate) fn resident(
    ctx: std::sync::Arc<GpuContext>,
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    let mut plan = plan.clone();
    plan.record = None;
    let (reset_pipeline, reset_bgl) = reset_pipeline(&ctx)?;
    let engine = Engine::with_actions(ctx.clone(), &plan, false, acts)?;
    let cap = chunk_capacity(&ctx, plan.model);
    if cap == 0 {
        return Err(Error::BatchTooLarge {
            requested: setups.len() as u64,
            reason: "the device cannot bind one drone's columns".into(),
        });
    }
    let nd = plan.model.state_dim();
    let mut chunks = Vec::new();
    let mut starts = Vec::new();
    let mut staging = Vec::new();
    let mut b = 0usize;
    let mut rest = setups;
    while !rest.is_empty() {
        let tail = rest.split_off(cap.min(rest.len()));
        let part = std::mem::replace(&mut rest, tail);
        let n = part.len();
        for (i, d) in part.iter().enumerate() {
            let x = d.initial_state(plan.model);
            for (o, v) in out.state[(b + i) * nd..(b + i + 1) * nd].iter_mut().zip(&x) {
                *o = *v as f32;
            }
        }
        let none = vec![REC_NONE; n];
        chunks.push(engine.load(&plan, part, &none, 0)?);
        staging.push(ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:sim_staging"),
            size: ((nd + FLAG_COLUMNS) * n * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        }));
        starts.push(b);
        b += n;
    }
    for c in chunks.iter_mut() {
        c.clock = Some(0);
    }
    Ok(Box::new(Resident {
        plan,
        acts,
        engine,
        chunks,
        starts,
        staging,
        reset_pipeline,
        reset_bgl,
        clock: 0,
    }))
}

/// Drones of `model` one chunk of the plain plan holds on this device: every buffer (the
/// model's state and parameter columns, one input of 4 per drone) within
/// `max_storage_buffer_binding_size` and `max_buffer_size`.
pub(crate) fn held_capacity(ctx: &GpuContext, model: ModelKind) -> usize {
    let l = &ctx.limits;
    let limit = l.max_storage_buffer_binding_size.min(l.max_buffer_size);
    let widest = model
        .state_dim()
        .max(model.param_dim())
        .max(crate::mc::ACTION_WIDTH) as u64
        * 4;
    (limit / widest).min(u32::MAX as u64) as usize
}
