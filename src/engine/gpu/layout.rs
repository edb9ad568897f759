//! The column layout the Monte Carlo kernel shares with the host: the engine's own columns of
//! its `state`, `params`, `flags` and `faults` buffers (`DYN_*`, `PARAM_*`, `FLAG_*`,
//! `FAULT_*`, generated into mc.wgsl), task codes, recording bits, the bindings of mc.wgsl and
//! its per-dispatch uniforms ([`McUniforms`]).

use crate::laws::LAW_STATE;
use crate::mc::{IMPULSE_TABLE, MAX_TABLE, Plan};
use crate::scenario::TaskKind;
use bytemuck::{Pod, Zeroable};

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

/// Columns of the model parameters at the start of the `params` buffer: the most of any
/// model (model B uses 8 of them).
pub const MODEL_PARAM_COLUMNS: usize = crate::model::ModelKind::MAX_PARAM_DIM;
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

pub(super) fn uniforms(plan: &Plan) -> McUniforms {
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
