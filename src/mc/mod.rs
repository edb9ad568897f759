//! Monte Carlo engine: a scenario compiled into a [`Plan`], per-drone draws ([`DroneSetup`]), and
//! the closed-loop simulation of every drone (controller at its own rate, motors with lag and
//! limits, faults, wind and gusts, outcome checks) on three engines with the same meaning:
//!
//! * [`reference`]: f64, nalgebra, one drone at a time; the ground truth.
//! * [`cpu`]: the f32 twin over SIMD lanes, rayon over lane groups.
//! * [`gpu`]: `shaders/mc.wgsl`, the WGSL transcription of the twin, everything in the kernel.
//!
//! One physics step `s` (time `s dt`) of one drone:
//! 1. if `s` is a multiple of the control period: gusts advance (Gauss-Markov), the controller
//!    (or the open-loop schedule) sets the motor commands, clamped to the actuator limits;
//! 2. faults in effect at `s` set each rotor's thrust and torque factor (failure: 0, loss of
//!    effectiveness: the fraction) and freeze a stuck motor's speed;
//! 3. each motor moves towards its command, `w += (1 - exp(-dt/tau)) (w_cmd - w)` (exact first
//!    order over the step; `tau = 0` takes the command), and is held over the step;
//! 4. the integrator advances the state with the drone's own parameters, rotor factors, wind
//!    plus gust on the airspeed;
//! 5. the outcome checks run on the new state, in this order: non-finite (`diverged`), altitude
//!    below the ground (`ground`), tilt beyond the limit (`tilt`), distance to the setpoint beyond
//!    the limit (`position_error`). A drone with an event is frozen at that state.
//!
//! Draws: vehicles, rotor factors, faults and initial states are drawn on the host from the
//! counter RNG keyed by (seed, drone index, stream, counter); gust noise is drawn inside the
//! kernels from the same integer RNG ([`crate::rng::normal_keyed`]), so drone `i` sees the same
//! numbers on every backend, whatever N, chunking or shard.

pub mod output;
pub mod record;
pub mod stats;

use crate::engine::{Engine, cpu, gpu, reference};

use crate::control::ControlVehicle;
use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::model::ModelKind;
use crate::params::ParamsA;
use crate::rng;
use crate::scenario::{Gains, RotorChoice, RotorFault, Scenario, TaskKind};

pub use crate::status::Status;

/// No fault: the step at which it starts is never reached.
pub const NEVER: u32 = u32::MAX;

/// A fault of one drone: rotor (0-based) and the first physics step it acts on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaultDraw {
    /// Rotor index 0..4.
    pub rotor: u32,
    /// First step with the fault, or [`NEVER`].
    pub step: u32,
    /// Remaining effectiveness (loss of effectiveness only; 0 for a failure).
    pub fraction: f64,
}

impl FaultDraw {
    const NONE: FaultDraw = FaultDraw {
        rotor: 0,
        step: NEVER,
        fraction: 1.0,
    };

    /// True when the drone gets this fault at all.
    pub fn occurs(&self) -> bool {
        self.step != NEVER
    }
}

/// Gusts compiled: the first-order Gauss-Markov process `g+ = a g + b n` per control period
/// with `g0 = sigma n` (`n` standard normal per component), where `sigma` is the drone's drawn
/// intensity ([`DroneSetup::gust_intensity`]) and `b = sigma sqrt(1 - a^2)` keeps the variance
/// at `sigma^2` at every tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GustPlan {
    /// Decay per control period `a = exp(-h / time_constant)` [1].
    pub a: f64,
    /// `sqrt(1 - a^2)` [1].
    pub root: f64,
}

impl GustPlan {
    /// `(b, sigma)` [m/s] of a drone with gust intensity `intensity` [m/s]: the noise gain per
    /// control period and the initial standard deviation.
    pub fn gains(&self, intensity: f64) -> (f64, f64) {
        (intensity * self.root, intensity)
    }
}

/// Everything drawn for one drone before the simulation.
#[derive(Clone, Debug, PartialEq)]
pub struct DroneSetup {
    /// Global drone index.
    pub index: u64,
    /// Vehicle parameters.
    pub params: ParamsA,
    /// Per-rotor thrust factors (manufacturing spread).
    pub kt: [f64; 4],
    /// Per-rotor torque factors.
    pub kq: [f64; 4],
    /// Total rotor failure.
    pub failure: FaultDraw,
    /// Partial loss of effectiveness.
    pub loss: FaultDraw,
    /// Stuck motor.
    pub stuck: FaultDraw,
    /// First step at which the law knows of the rotor failure: its step plus the law's drawn
    /// detection delay ([`crate::laws::Law::detection_delay`]); [`NEVER`] without a failure
    /// or for a law without detection.
    pub detection_step: u32,
    /// Initial state in model A layout (Euler angles).
    pub initial: [f64; 12],
    /// Key of the gust noise stream ([`rng::stream_key`]).
    pub gust_key: u32,
    /// Standard deviation of each gust component [m/s]: `disturbances.gusts.intensity` drawn
    /// from counter 0 of its own stream ([`Plan::gust_intensity`]); 0 without gusts.
    pub gust_intensity: f64,
    /// Key of the impulse stream.
    pub impulse_key: u32,
}

/// Why a tilt limit of at least `limit` is refused: the registry's models with that bound and
/// those without one ("models a and b need a tilt limit below 1.5 rad (...); use model q").
fn tilt_limit_reason(limit: f64) -> String {
    let names = |f: &dyn Fn(Option<f64>) -> bool| -> Vec<&str> {
        ModelKind::ALL
            .iter()
            .filter(|m| f(m.description().tilt_limit_below))
            .map(|m| m.name())
            .collect()
    };
    let bound = names(&|l| l == Some(limit));
    let free = names(&|l| l.is_none());
    let (models, need) = match bound.len() {
        1 => ("model", "needs"),
        _ => ("models", "need"),
    };
    let mut s = format!(
        "{models} {} {need} a tilt limit below {limit} rad (their Euler angles are singular at pi/2)",
        bound.join(" and ")
    );
    if !free.is_empty() {
        s.push_str(&format!("; use model {}", free.join(" or ")));
    }
    s
}

impl DroneSetup {
    /// The step at which the law knows of the rotor failure ([`Self::detection_step`]);
    /// `None` without a failure or for a law without detection.
    pub fn detected(&self) -> Option<u32> {
        (self.failure.occurs() && self.detection_step != NEVER).then_some(self.detection_step)
    }

    /// The initial state in the plan's model layout.
    pub fn initial_state(&self, model: ModelKind) -> Vec<f64> {
        (model.description().from_model_a)(&self.initial)
    }
}

pub use crate::laws::ControlLaw;

/// The task of a law that tracks one ([`crate::laws::Law::TASK`]): the setpoints the engines
/// choose at each control tick, and what the outcome checks measure against.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskPlan {
    /// Task kind.
    pub kind: TaskKind,
    /// Setpoints [m] (NED): hover 1, step 2 (from, to), waypoints n.
    pub points: Vec<[f64; 3]>,
    /// Step task: first physics step with the second setpoint.
    pub switch_step: u32,
    /// Waypoints: acceptance radius [m].
    pub radius: f64,
    /// Yaw setpoint [rad].
    pub yaw: f64,
    /// Circle and figure-eight: the path as a function of the drone's clock (`points` holds
    /// its centre).
    pub trajectory: Option<Trajectory>,
}

/// Radians per unit of a trajectory's phase: a `u32` phase counts turns in units of 2^-32, so
/// that `step * phase_step` wraps exactly once per lap on every engine (integer arithmetic, no
/// growth of the f32 angle's rounding with time).
pub const PHASE_TO_RAD: f64 = core::f64::consts::TAU / 4_294_967_296.0;

/// A time-parametrised task compiled (circle or figure-eight about `centre`): at physics step
/// `s` of the drone's episode the phase angle is `th = i32(s * phase_step) PHASE_TO_RAD` in
/// [-pi, pi), and
/// * circle: `p = c + r (cos th, sin th, 0)`, `v = r w (-sin th, cos th, 0)`,
///   `a = -r w^2 (cos th, sin th, 0)`;
/// * figure-eight (Gerono): `p = c + r (sin th, sin th cos th, 0)`,
///   `v = r w (cos th, cos^2 th - sin^2 th, 0)`, `a = -r w^2 (sin th, 4 sin th cos th, 0)`;
///
/// with `w = phase_step PHASE_TO_RAD / dt` the angular rate of the phase as rounded to a whole
/// number of 2^-32 turns per step (relative period error below `2^-33 period / dt`, 1e-7 for
/// a 4 s lap at 1 kHz): `v` and `a` are the exact derivatives of the path that is flown.
/// The reference ([`Trajectory::reference`]) and the f32 twins (`engine::cpu`, `mc.wgsl`) differ
/// only by the f32 roundings of the angle and the products, bounded for all time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trajectory {
    /// Circle or figure-eight.
    pub kind: TaskKind,
    /// Centre [m] (NED).
    pub centre: [f64; 3],
    /// Radius (circle) or half-length (figure-eight) `r` [m].
    pub radius: f64,
    /// `r w` [m/s].
    pub speed: f64,
    /// `r w^2` [m/s^2].
    pub accel: f64,
    /// Phase per physics step, in 2^-32 turns.
    pub phase_step: u32,
}

impl Trajectory {
    /// Compiles a circle or figure-eight of radius `radius` [m] about `centre` with a lap of
    /// `period` [s], physics step `dt` [s]; the period must span at least 4 steps.
    pub fn new(
        kind: TaskKind,
        centre: [f64; 3],
        radius: f64,
        period: f64,
        dt: f64,
    ) -> Result<Self> {
        let inc = (dt / period * 4_294_967_296.0).round();
        if !(inc >= 1.0 && inc <= (1u64 << 30) as f64) {
            return Err(Error::invalid(
                "controller.task.period",
                period,
                format!(
                    "must span 4 to 2^32 physics steps of {dt} s (a lap of {:.3e} s to {:.3e} s)",
                    4.0 * dt,
                    4_294_967_296.0 * dt
                ),
            ));
        }
        let phase_step = inc as u32;
        let w = phase_step as f64 * PHASE_TO_RAD / dt;
        Ok(Trajectory {
            kind,
            centre,
            radius,
            speed: radius * w,
            accel: radius * w * w,
            phase_step,
        })
    }

    /// The phase at step `step` of the episode, in 2^-32 turns as a signed angle.
    #[inline(always)]
    pub fn phase(&self, step: u32) -> i32 {
        step.wrapping_mul(self.phase_step) as i32
    }

    /// f64 reference: position [m], velocity [m/s] and acceleration [m/s^2] setpoints (NED) at
    /// step `step` of the episode.
    pub fn reference(&self, step: u32) -> ([f64; 3], [f64; 3], [f64; 3]) {
        let th = self.phase(step) as f64 * PHASE_TO_RAD;
        let (s, c) = th.sin_cos();
        let (r, rw, rw2) = (self.radius, self.speed, self.accel);
        let p0 = self.centre;
        match self.kind {
            TaskKind::FigureEight => {
                let sc = s * c;
                (
                    [p0[0] + r * s, p0[1] + r * sc, p0[2]],
                    [rw * c, rw * (c * c - s * s), 0.0],
                    [-(rw2 * s), -(rw2 * (4.0 * sc)), 0.0],
                )
            }
            _ => (
                [p0[0] + r * c, p0[1] + r * s, p0[2]],
                [-(rw * s), rw * c, 0.0],
                [-(rw2 * c), -(rw2 * s), 0.0],
            ),
        }
    }

    /// f32 twin of [`Trajectory::reference`] over lanes, from the phase of each lane (same
    /// operations; the constants rounded to f32).
    #[inline(always)]
    pub fn twin<R: crate::lane::Lane>(&self, phase: R) -> ([R; 3], [R; 3], [R; 3]) {
        let k = |v: f64| R::splat(v as f32);
        let th = phase * k(PHASE_TO_RAD);
        let (s, c) = crate::lane::sin_cos(th);
        let (r, rw, rw2) = (k(self.radius), k(self.speed), k(self.accel));
        let p0 = self.centre.map(k);
        let z = R::splat(0.0);
        match self.kind {
            TaskKind::FigureEight => {
                let sc = s * c;
                (
                    [p0[0] + r * s, p0[1] + r * sc, p0[2]],
                    [rw * c, rw * (c * c - s * s), z],
                    [-(rw2 * s), -(rw2 * (R::splat(4.0) * sc)), z],
                )
            }
            _ => (
                [p0[0] + r * c, p0[1] + r * s, p0[2]],
                [-(rw * s), rw * c, z],
                [-(rw2 * c), -(rw2 * s), z],
            ),
        }
    }
}

/// Most waypoints / schedule segments (fixed-size tables in the kernel's uniforms).
pub const MAX_TABLE: usize = 16;

/// A scenario compiled for the engines: every time in steps, every derived constant computed
/// once in f64.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The scenario it came from.
    pub scenario: Scenario,
    /// Model (a or q).
    pub model: ModelKind,
    /// Integrator.
    pub integrator: Integrator,
    /// Physics step [s].
    pub dt: f64,
    /// Physics steps in the run.
    pub steps: u32,
    /// Physics steps per control period.
    pub per: u32,
    /// Control period [s].
    pub h: f64,
    /// The scenario's built-in controller.
    pub law: ControlLaw,
    /// What the law tracks; `None` for a law without a task, whose setpoint stays at each
    /// drone's initial position.
    pub task: Option<TaskPlan>,
    /// Lowest motor speed [rad/s].
    pub w_min: f64,
    /// Highest motor speed [rad/s].
    pub w_max: f64,
    /// Motor lag factor per physics step, `1 - exp(-dt/tau)` (1 without lag).
    pub motor_alpha: f64,
    /// Constant wind [m/s], inertial frame.
    pub wind: [f64; 3],
    /// Gusts: the decay per control period; each drone's gains from its drawn intensity
    /// ([`GustPlan::gains`]).
    pub gust: Option<GustPlan>,
    /// Random impulses.
    pub impulse: Option<ImpulsePlan>,
    /// Ground contact altitude [m] (altitude = -z).
    pub ground_altitude: f64,
    /// Cosine of the tilt limit.
    pub cos_max_tilt: f64,
    /// Position error limit [m].
    pub max_position_error: f64,
    /// Seed.
    pub seed: u64,
    /// Number of drones of the whole study.
    pub drones: u64,
    /// Trajectory recording, if any.
    pub record: Option<record::RecordPlan>,
    /// The vehicle the controllers assume (the scenario's nominal vehicle and actuator limits),
    /// also for an open-loop scenario flown by caller actions that use the built-in loops.
    pub nominal: ControlVehicle,
}

/// Where the motor commands of a control tick come from. Setpoints and commands are in model
/// A's frames for every model: NED inertial [m], [m/s]; FRD body rates [rad/s]; yaw [rad].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ActionKind {
    /// The scenario's own controller: the built-in cascaded PID on its task, or its open-loop
    /// schedule. No actions are read.
    Builtin,
    /// Motor commands: speeds [rad/s] for models A and Q, rotor thrusts [N] for model B,
    /// clamped to the actuator limits; the motors follow them with the scenario's lag.
    Motors,
    /// Collective thrust [N] and FRD body rates `p, q, r` [rad/s], tracked by the built-in
    /// rate loop (rates limited to `controller.gains.max_rate`).
    ThrustRates,
    /// NED velocity [m/s] and yaw [rad] setpoints for the built-in velocity, attitude and rate
    /// loops (speed limited to `controller.gains.max_velocity`).
    Velocity,
    /// NED position [m] and yaw [rad] setpoints for the whole built-in cascade.
    Position,
}

impl ActionKind {
    /// Every kind, in the order of [`ActionKind::code`].
    pub const ALL: [ActionKind; 5] = [
        ActionKind::Builtin,
        ActionKind::Motors,
        ActionKind::ThrustRates,
        ActionKind::Velocity,
        ActionKind::Position,
    ];

    /// Values per drone and control period (0 for [`ActionKind::Builtin`]).
    pub const fn width(self) -> usize {
        match self {
            ActionKind::Builtin => 0,
            _ => ACTION_WIDTH,
        }
    }

    /// Name as in the APIs (`builtin`, `motors`, `thrust_rates`, `velocity`, `position`).
    pub const fn name(self) -> &'static str {
        match self {
            ActionKind::Builtin => "builtin",
            ActionKind::Motors => "motors",
            ActionKind::ThrustRates => "thrust_rates",
            ActionKind::Velocity => "velocity",
            ActionKind::Position => "position",
        }
    }

    /// Code shared with the kernel (`ACTION_*` in mc.wgsl).
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// Parses [`ActionKind::name`].
    pub fn parse(field: &str, s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                Error::invalid(
                    field,
                    s,
                    "expected builtin, motors, thrust_rates, velocity or position",
                )
            })
    }

    /// What each of the four values is, with its unit, for `model`.
    pub fn fields(self, model: ModelKind) -> [&'static str; ACTION_WIDTH] {
        match self {
            ActionKind::Builtin => ["", "", "", ""],
            ActionKind::Motors => model.description().input.action_fields(),
            ActionKind::ThrustRates => [
                "collective thrust [N]",
                "roll rate p [rad/s]",
                "pitch rate q [rad/s]",
                "yaw rate r [rad/s]",
            ],
            ActionKind::Velocity => ["v_north [m/s]", "v_east [m/s]", "v_down [m/s]", "yaw [rad]"],
            ActionKind::Position => ["north [m]", "east [m]", "down [m]", "yaw [rad]"],
        }
    }
}

/// Values per drone of every action kind but [`ActionKind::Builtin`].
pub const ACTION_WIDTH: usize = 4;

/// Intervals of the impulse magnitude tables (piecewise-linear inverse CDFs).
pub const IMPULSE_TABLE: usize = 64;

/// Random force/torque impulses compiled for the engines. At each control tick a drone without
/// an impulse in effect starts one with probability `rate h` (draw `16 tick` of its impulse
/// stream below `threshold`); it lasts `steps` physics steps with a force of magnitude drawn
/// from `force_q` (draw `16 tick + 1`) along a random direction (normals `8 tick + 2..5`),
/// inertial frame, and a torque from `torque_q` (draw `16 tick + 2`, normals `8 tick + 5..8`),
/// body frame.
#[derive(Clone, Debug, PartialEq)]
pub struct ImpulsePlan {
    /// Start when the 32-bit draw is below this.
    pub threshold: u32,
    /// Duration in physics steps.
    pub steps: u32,
    /// Force magnitude [N] at the quantiles `k / IMPULSE_TABLE`.
    pub force_q: [f64; IMPULSE_TABLE + 1],
    /// Torque magnitude [N m] at the same quantiles.
    pub torque_q: [f64; IMPULSE_TABLE + 1],
}

/// The uniform in [0, 1) of a draw (24 bits), as the tables use it.
fn unit24(d: u32) -> f64 {
    (d >> 8) as f64 * (1.0 / (1u32 << 24) as f64)
}

/// Magnitude for draw `d` from a quantile table, interpolated linearly.
pub fn table_lookup(q: &[f64; IMPULSE_TABLE + 1], d: u32) -> f64 {
    let x = unit24(d) * IMPULSE_TABLE as f64;
    let k = (x as usize).min(IMPULSE_TABLE - 1);
    let frac = x - k as f64;
    q[k] + (q[k + 1] - q[k]) * frac
}

/// f32 twin of [`table_lookup`].
pub fn table_lookup_f32(q: &[f32; IMPULSE_TABLE + 1], d: u32) -> f32 {
    let x = (d >> 8) as f32 * (1.0 / (1u32 << 24) as f32) * IMPULSE_TABLE as f32;
    let k = (x as usize).min(IMPULSE_TABLE - 1);
    let frac = x - k as f32;
    q[k] + (q[k + 1] - q[k]) * frac
}

/// Unit vector from normals `c, c + 1, c + 2` of `key` (zero in the measure-zero case of three
/// zero draws).
pub fn random_direction(key: u32, c: u32) -> [f64; 3] {
    let n: [f64; 3] = core::array::from_fn(|k| rng::normal_keyed(key, c.wrapping_add(k as u32)));
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let inv = if len > 0.0 { 1.0 / len } else { 0.0 };
    n.map(|v| v * inv)
}

/// f32 twin of [`random_direction`].
pub fn random_direction_f32(key: u32, c: u32) -> [f32; 3] {
    let n: [f32; 3] =
        core::array::from_fn(|k| rng::normal_keyed_f32(key, c.wrapping_add(k as u32)));
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let inv = if len > 0.0 { 1.0 / len } else { 0.0 };
    n.map(|v| v * inv)
}

/// An impulse that starts at tick `tick`: force [N] (inertial) and torque [N m] (body).
pub fn impulse_draw(ip: &ImpulsePlan, key: u32, tick: u32) -> ([f64; 3], [f64; 3]) {
    let t16 = tick.wrapping_mul(16);
    let t8 = tick.wrapping_mul(8);
    let fm = table_lookup(&ip.force_q, rng::draw_keyed(key, t16.wrapping_add(1)));
    let tm = table_lookup(&ip.torque_q, rng::draw_keyed(key, t16.wrapping_add(2)));
    let fd = random_direction(key, t8.wrapping_add(2));
    let td = random_direction(key, t8.wrapping_add(5));
    (fd.map(|v| v * fm), td.map(|v| v * tm))
}

/// f32 twin of [`impulse_draw`].
pub fn impulse_draw_f32(
    fq: &[f32; IMPULSE_TABLE + 1],
    tq: &[f32; IMPULSE_TABLE + 1],
    key: u32,
    tick: u32,
) -> ([f32; 3], [f32; 3]) {
    let t16 = tick.wrapping_mul(16);
    let t8 = tick.wrapping_mul(8);
    let fm = table_lookup_f32(fq, rng::draw_keyed(key, t16.wrapping_add(1)));
    let tm = table_lookup_f32(tq, rng::draw_keyed(key, t16.wrapping_add(2)));
    let fd = random_direction_f32(key, t8.wrapping_add(2));
    let td = random_direction_f32(key, t8.wrapping_add(5));
    (fd.map(|v| v * fm), td.map(|v| v * tm))
}

/// Whether an impulse starts at tick `tick` (when none is in effect).
pub fn impulse_starts(ip: &ImpulsePlan, key: u32, tick: u32) -> bool {
    rng::draw_keyed(key, tick.wrapping_mul(16)) < ip.threshold
}

/// Streams of the counter RNG used by the engine (the scenario module uses 100..=102).
mod stream {
    pub(super) const FAULTS: u32 = 103;
    pub(super) const GUST: u32 = 104;
    pub(super) const IMPULSE: u32 = 105;
    // 106 is the recording's sample of drones (`record::STREAM_RECORD`).
    pub(super) const GUST_INTENSITY: u32 = 107;
}

/// First physics step at or after time `t` [s].
pub(crate) fn step_at(t: f64, dt: f64) -> u32 {
    let s = (t / dt - 1e-9).ceil().max(0.0);
    if s >= NEVER as f64 {
        NEVER - 1
    } else {
        s as u32
    }
}

impl Plan {
    /// Compiles `scenario` with optional overrides of drones and seed.
    pub fn new(scenario: &Scenario, drones: Option<u64>, seed: Option<u64>) -> Result<Self> {
        let s = scenario;
        let field = |f: &str, v: &dyn std::fmt::Display, r: &str| Error::invalid(f, v, r);
        let dt = s.sim.dt;
        let steps = (s.sim.duration / dt).round() as u32;
        let per = (1.0 / (dt * s.sim.control_rate)).round() as u32;
        let drones = drones.unwrap_or(s.sim.drones);
        if drones == 0 {
            return Err(field("drones", &0, "must be >= 1"));
        }
        if drones > u32::MAX as u64 {
            return Err(field(
                "drones",
                &drones,
                "at most 2^32 - 1 drones per study",
            ));
        }
        let nominal = s.nominal()?;
        let w_max = s
            .actuator_max()
            .ok_or_else(|| field("actuators.max", &"missing", "needed without a preset"))?;
        let w_min = s.actuators.min;
        let vehicle = ControlVehicle {
            params: nominal,
            w_min,
            w_max,
        };
        let ctx = crate::laws::LawContext {
            dt,
            per,
            h: per as f64 * dt,
            nominal: vehicle,
            model: s.sim.model,
        };
        let (law, task) = match &s.controller {
            // Without [controller]: the PID with default gains holding the initial mean
            // position.
            None => (
                ControlLaw::Pid(crate::laws::pid::PidPlan {
                    vehicle,
                    gains: Gains::default(),
                }),
                Some(TaskPlan {
                    kind: TaskKind::Hover,
                    points: vec![core::array::from_fn(|k| s.initial.position[k].center(0.0))],
                    switch_step: NEVER,
                    radius: 0.2,
                    yaw: 0.0,
                    trajectory: None,
                }),
            ),
            Some(c) => {
                let cfg = c
                    .law()
                    .map_err(|(f, reason)| field(&f, &"given", &reason))?;
                let task = match (&c.task, cfg.takes_task()) {
                    (Some(t), true) => {
                        let (points, switch_step) = match t.kind {
                            TaskKind::Hover => (vec![t.position.expect("validated")], NEVER),
                            TaskKind::Step => (
                                vec![t.from.expect("validated"), t.to.expect("validated")],
                                step_at(t.at.expect("validated"), dt),
                            ),
                            TaskKind::Waypoints => (t.points.clone().expect("validated"), NEVER),
                            TaskKind::Circle | TaskKind::FigureEight => {
                                (vec![t.centre.expect("validated")], NEVER)
                            }
                        };
                        let trajectory = if t.kind.is_trajectory() {
                            Some(Trajectory::new(
                                t.kind,
                                t.centre.expect("validated"),
                                t.radius.expect("validated"),
                                t.period.expect("validated"),
                                dt,
                            )?)
                        } else {
                            None
                        };
                        if points.len() > MAX_TABLE {
                            return Err(field(
                                "controller.task.points",
                                &points.len(),
                                &format!("at most {MAX_TABLE} waypoints"),
                            ));
                        }
                        Some(TaskPlan {
                            kind: t.kind,
                            points,
                            switch_step,
                            radius: t.radius_or_default(),
                            yaw: t.yaw,
                            trajectory,
                        })
                    }
                    (None, true) => {
                        return Err(field(
                            "controller.task",
                            &"missing",
                            &format!("required for kind = \"{}\"", cfg.name()),
                        ));
                    }
                    (_, false) => None,
                };
                (cfg.compile(&ctx)?, task)
            }
        };
        let tau = s.actuators.motor_time_constant;
        let motor_alpha = if tau > 0.0 {
            -(-dt / tau).exp_m1()
        } else {
            1.0
        };
        let h = per as f64 * dt;
        let gust = s.disturbances.gusts.as_ref().map(|g| {
            let a = (-h / g.time_constant).exp();
            GustPlan {
                a,
                root: (1.0 - a * a).sqrt(),
            }
        });
        let impulse = match &s.disturbances.impulses {
            None => None,
            Some(im) => {
                let p = im.rate * h;
                if p > 1.0 {
                    return Err(field(
                        "disturbances.impulses.rate",
                        &im.rate,
                        &format!("rate x control period ({h} s) must be <= 1"),
                    ));
                }
                let table = |d: &crate::scenario::Dist| {
                    core::array::from_fn(|k| d.sample(f64::NAN, k as f64 / IMPULSE_TABLE as f64))
                };
                Some(ImpulsePlan {
                    threshold: (p * 4_294_967_296.0).round().min(u32::MAX as f64) as u32,
                    steps: step_at(im.duration, dt).max(1),
                    force_q: table(&im.force),
                    torque_q: table(&im.torque),
                })
            }
        };
        let o = &s.outcome;
        if let Some(limit) = s.sim.model.description().tilt_limit_below
            && o.max_tilt >= limit
        {
            return Err(field(
                "outcome.max_tilt",
                &o.max_tilt,
                &tilt_limit_reason(limit),
            ));
        }
        Ok(Plan {
            scenario: s.clone(),
            model: s.sim.model,
            integrator: s.sim.integrator,
            dt,
            steps,
            per,
            h,
            law,
            task,
            w_min,
            w_max,
            motor_alpha,
            wind: s.disturbances.wind,
            gust,
            impulse,
            ground_altitude: o.ground_altitude,
            cos_max_tilt: o.max_tilt.cos(),
            max_position_error: o.max_position_error,
            seed: seed.unwrap_or(s.sim.seed),
            drones,
            record: match &s.record {
                Some(r) => Some(record::RecordPlan::new(r, steps)?),
                None => None,
            },
            nominal: vehicle,
        })
    }

    fn fault(&self, seed: u64, f: &Option<RotorFault>, i: u64, base: u32) -> FaultDraw {
        let Some(f) = f else {
            return FaultDraw::NONE;
        };
        let u = |k: u32| rng::uniform(seed, i, stream::FAULTS, base + k);
        if u(0) >= f.probability {
            return FaultDraw::NONE;
        }
        let rotor = match f.rotor {
            RotorChoice::Fixed(r) => r as u32 - 1,
            RotorChoice::Random => ((u(1) * 4.0) as u32).min(3),
        };
        FaultDraw {
            rotor,
            step: step_at(f.time.sample(0.0, u(2)), self.dt),
            fraction: f.fraction.map_or(0.0, |d| d.sample(0.0, u(3))),
        }
    }

    /// The detection step of drone `i` with rotor failure `failure` ([`DroneSetup::detection_step`]):
    /// the law's delay drawn from counter 12 of the faults stream (the three faults use 0..12).
    fn detection_step(&self, seed: u64, i: u64, failure: &FaultDraw) -> u32 {
        match self.law.detection_delay() {
            Some(d) if failure.occurs() => {
                let u = rng::uniform(seed, i, stream::FAULTS, 12);
                let delay = step_at(d.sample(0.0, u), self.dt);
                failure.step.saturating_add(delay).min(NEVER - 1)
            }
            _ => NEVER,
        }
    }

    /// The gust intensity of drone `i` [m/s] ([`DroneSetup::gust_intensity`]): a stream of its
    /// own, so that no other draw moves when the intensity becomes a distribution; 0 without
    /// gusts.
    fn gust_intensity(&self, seed: u64, i: u64) -> f64 {
        match &self.scenario.disturbances.gusts {
            Some(g) => g
                .intensity
                .sample(0.0, rng::uniform(seed, i, stream::GUST_INTENSITY, 0)),
            None => 0.0,
        }
    }

    /// Whether the drones' gust intensities differ ([`DroneSetup::gust_intensity`] drawn from a
    /// distribution): only then do the outcomes and the recorded draws have a column for it,
    /// so that a plan with a fixed intensity writes the files it always wrote.
    pub fn draws_gust_intensity(&self) -> bool {
        self.scenario
            .disturbances
            .gusts
            .as_ref()
            .is_some_and(|g| !g.intensity.is_fixed())
    }

    /// Whether the law draws a detection delay ([`DroneSetup::detection_step`]): only then do
    /// the outcomes and the recorded draws have columns for it.
    pub fn draws_detection(&self) -> bool {
        self.law.detection_delay().is_some()
    }

    /// The vehicle and gains of the built-in loops: the PID's, or for an open-loop scenario the
    /// nominal vehicle with default gains (what caller actions other than motor commands use).
    pub fn control(&self) -> (ControlVehicle, Gains) {
        (
            self.nominal,
            self.law.loop_gains().cloned().unwrap_or_default(),
        )
    }

    /// The key the CPU engine groups a study's drones into lanes by: drones with the same key
    /// stop at about the same step. The detection delay in steps first (0 for laws without
    /// one): with a fault-tolerant law it decides whether a drone survives its failure at all,
    /// so drones of one delay share a fate; then the first fault step, which fixes when the
    /// crashing ones crash.
    pub fn lane_key(&self, i: u64) -> (u32, u32) {
        let first = self.first_fault_step(i);
        let failure = self.fault(self.seed, &self.scenario.faults.rotor_failure, i, 0);
        let delay = match self.detection_step(self.seed, i, &failure) {
            NEVER => 0,
            d => d - failure.step,
        };
        (delay, first)
    }

    /// First physics step at which drone `i` has any fault ([`NEVER`] without one).
    pub fn first_fault_step(&self, i: u64) -> u32 {
        let f = &self.scenario.faults;
        [
            self.fault(self.seed, &f.rotor_failure, i, 0).step,
            self.fault(self.seed, &f.loss_of_effectiveness, i, 4).step,
            self.fault(self.seed, &f.stuck_motor, i, 8).step,
        ]
        .into_iter()
        .min()
        .unwrap_or(NEVER)
    }

    /// Draws of drone `i` (global index): its first episode, the one a study flies.
    pub fn setup(&self, i: u64) -> Result<DroneSetup> {
        self.setup_episode(i, 0)
    }

    /// Draws of episode `episode` of drone `i`: a pure function of (seed, drone, episode);
    /// episode 0 is [`Plan::setup`].
    pub fn setup_episode(&self, i: u64, episode: u32) -> Result<DroneSetup> {
        self.setup_seeded(self.seed, i, episode)
    }

    /// [`Plan::setup_episode`] of the same scenario seeded `seed` instead of the plan's seed
    /// (the stepping API's drones with seeds of their own, [`crate::sim::Sim::reseed`]).
    pub fn setup_seeded(&self, seed: u64, i: u64, episode: u32) -> Result<DroneSetup> {
        let s = &self.scenario;
        let seed = episode_seed(seed, episode);
        let f = s.sample_rotor_factors(seed, i);
        let faults = &s.faults;
        let failure = self.fault(seed, &faults.rotor_failure, i, 0);
        Ok(DroneSetup {
            index: i,
            params: s.sample_vehicle(seed, i)?,
            kt: core::array::from_fn(|r| f[r][0]),
            kq: core::array::from_fn(|r| f[r][1]),
            failure,
            loss: self.fault(seed, &faults.loss_of_effectiveness, i, 4),
            stuck: self.fault(seed, &faults.stuck_motor, i, 8),
            detection_step: self.detection_step(seed, i, &failure),
            initial: s.sample_initial(seed, i),
            gust_key: rng::stream_key(seed, i, stream::GUST),
            gust_intensity: self.gust_intensity(seed, i),
            impulse_key: rng::stream_key(seed, i, stream::IMPULSE),
        })
    }
}

/// The seed of episode `episode` of a study seeded `seed`: the seed itself for episode 0, else
/// a SplitMix64 mix of the two, so every episode draws its own vehicles, faults and noise.
pub fn episode_seed(seed: u64, episode: u32) -> u64 {
    if episode == 0 {
        return seed;
    }
    let mut z = seed ^ (episode as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Steps in the error statistics of a drone: all completed steps, less the step that
/// diverged (its state is not kept).
pub fn samples(status: Status, event_step: u32) -> u32 {
    match status {
        Status::Diverged => event_step - 1,
        _ => event_step,
    }
}

/// Result of one drone.
#[derive(Clone, Debug, PartialEq)]
pub struct DroneOutcome {
    /// Global index.
    pub index: u64,
    /// Outcome.
    pub status: Status,
    /// Physics steps completed when the event happened (the run length on success).
    pub event_step: u32,
    /// Sum over the recorded steps of the squared distance to the setpoint [m^2].
    pub sum_sq_error: f64,
    /// Largest distance to the setpoint [m].
    pub max_error: f64,
    /// Smallest cosine of the tilt (body z against the vertical).
    pub min_cos_tilt: f64,
    /// Final state (at the event for a failed drone) in the model's layout.
    pub state: Vec<f64>,
}

impl DroneOutcome {
    /// RMS distance to the setpoint [m] over the recorded steps.
    pub fn rms_error(&self) -> f64 {
        match samples(self.status, self.event_step) {
            0 => 0.0,
            n => (self.sum_sq_error / n as f64).sqrt(),
        }
    }

    /// Largest tilt [rad].
    pub fn max_tilt(&self) -> f64 {
        self.min_cos_tilt.clamp(-1.0, 1.0).acos()
    }
}

/// Simulates drones `range` of `plan` on `engine` ([`Engine::run`]).
pub fn simulate(
    plan: &Plan,
    range: core::ops::Range<u64>,
    engine: &Engine,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    engine.run(plan, range, progress, sink)
}

/// Host buffers the stepping API lends its caller, written by the engines after each call:
/// drone-major states (`state_dim` values per drone, the model's own layout), status codes
/// ([`Status`] codes: [`Status::Active`] while flying) and the physics steps
/// each drone has flown in its episode (at its event for a stopped drone).
#[derive(Clone, Debug, Default)]
pub struct SimBuffers {
    /// States, `drone * state_dim + column`.
    pub state: Vec<f32>,
    /// Status codes.
    pub status: Vec<u32>,
    /// Physics steps flown in the episode.
    pub steps: Vec<u32>,
}

/// An engine held between calls of the stepping API.
pub(crate) trait SimCore: Send {
    /// One control period of every drone with `actions` (drone-major, [`ACTION_WIDTH`] each;
    /// empty for [`ActionKind::Builtin`]); writes the new states into `out`.
    fn step(&mut self, actions: &[f32], out: &mut SimBuffers) -> Result<()>;
    /// Starts drones `(batch index, draws)` again at the current step; writes their states into
    /// `out`.
    fn reset(&mut self, drones: &[(usize, DroneSetup)], out: &mut SimBuffers) -> Result<()>;
    /// The outcome of every drone so far (its episode's statistics), in batch order.
    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>>;
}

/// The drones of shard `k` of `m` of a study of `n`: a contiguous slice
/// `[floor(k n / m), floor((k + 1) n / m))`.
pub fn shard_range(n: u64, k: u64, m: u64) -> Result<core::ops::Range<u64>> {
    if m == 0 || k >= m {
        return Err(Error::invalid(
            "--shard",
            format!("{k}/{m}"),
            "expected k/M with 0 <= k < M",
        ));
    }
    if m > n {
        return Err(Error::invalid(
            "--shard",
            format!("{k}/{m}"),
            format!("more shards than drones ({n})"),
        ));
    }
    let at = |j: u64| ((j as u128 * n as u128) / m as u128) as u64;
    Ok(at(k)..at(k + 1))
}

/// Parses `k/M`.
pub fn parse_shard(s: &str) -> Result<(u64, u64)> {
    let bad = || Error::invalid("--shard", s, "expected k/M, e.g. 0/4 (k counts from 0)");
    let (k, m) = s.split_once('/').ok_or_else(bad)?;
    Ok((
        k.trim().parse().map_err(|_| bad())?,
        m.trim().parse().map_err(|_| bad())?,
    ))
}

/// What a finished study reports besides its files.
#[derive(Clone, Debug)]
pub struct RunReport {
    /// The summary written to `summary.json`.
    pub summary: stats::Summary,
    /// Wall time of the simulation alone [s].
    pub sim_seconds: f64,
    /// Physics steps simulated (frozen drones stop counting).
    pub drone_steps: u64,
    /// The dataset written, with its row count (drones x samples).
    pub dataset: Option<(std::path::PathBuf, u64)>,
}

/// Host memory [B] the engines need per simulated drone beyond the study's fixed costs: each
/// drone's outcome (held until `outcomes.parquet` is written, once more while the engine's
/// parts are joined) with its final state, the index order, and the engine's own state of it
/// (the CPU engine keeps every lane group alive through a recording).
pub fn host_bytes_per_drone(plan: &Plan, engine: &Engine) -> u64 {
    let outcome = std::mem::size_of::<DroneOutcome>() as u64;
    // The final state's heap block, rounded up to the allocator's 16 B with its header.
    let state = (plan.model.state_dim() as u64 * 8 + 8).next_multiple_of(16) + 16;
    let order = 2 * std::mem::size_of::<u64>() as u64 + 4;
    let engine_state = match engine {
        Engine::Cpu if plan.record.is_some() => cpu::lane_bytes_per_drone(plan),
        _ => 0,
    };
    2 * outcome + state + order + engine_state
}

/// Memory available to this process [B]: `MemAvailable` of `/proc/meminfo`, bounded by what
/// its cgroup and every cgroup above it still allow (limit less usage: a Slurm job's limit sits
/// on an ancestor of the task's cgroup; a container's on its own), cgroup v2 or v1; `None`
/// where `/proc/meminfo` cannot be read.
pub fn available_memory() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let mut avail = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())?
        .saturating_mul(1024);
    let num = |p: std::path::PathBuf| -> Option<u64> {
        std::fs::read_to_string(p).ok()?.trim().parse().ok()
    };
    let cgroups = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    for line in cgroups.lines() {
        let mut f = line.splitn(3, ':');
        let (_, controllers, path) = (f.next(), f.next().unwrap_or(""), f.next().unwrap_or(""));
        let (root, limit, usage) = if controllers.is_empty() {
            ("/sys/fs/cgroup", "memory.max", "memory.current")
        } else if controllers.split(',').any(|c| c == "memory") {
            (
                "/sys/fs/cgroup/memory",
                "memory.limit_in_bytes",
                "memory.usage_in_bytes",
            )
        } else {
            continue;
        };
        let mut dir = std::path::PathBuf::from(root).join(path.trim_start_matches('/'));
        loop {
            if let Some(l) = num(dir.join(limit)) {
                let used = num(dir.join(usage)).unwrap_or(0);
                avail = avail.min(l.saturating_sub(used));
            }
            if dir.as_os_str().len() <= root.len() || !dir.pop() {
                break;
            }
        }
    }
    Some(avail)
}

/// Refuses a run of drones `range` whose host memory ([`host_bytes_per_drone`]) exceeds what
/// the machine has available, before anything runs, with the figures and the shard count the
/// whole study would need.
pub fn check_memory(plan: &Plan, range: &core::ops::Range<u64>, engine: &Engine) -> Result<()> {
    let n = range.end - range.start;
    let per = host_bytes_per_drone(plan, engine);
    let need = n.saturating_mul(per);
    let Some(avail) = available_memory() else {
        return Ok(());
    };
    if need > avail {
        // Half the available memory per shard, for the whole study, not just this range.
        let shards = plan
            .drones
            .saturating_mul(per)
            .div_ceil((avail / 2).max(1))
            .max(2);
        return Err(too_large(
            n,
            engine,
            per,
            avail,
            &format!("split the study with --shard k/M (M >= {shards}) and merge the shards"),
        ));
    }
    Ok(())
}

/// The error of `n` drones needing `per` bytes each of host memory where `avail` are free.
fn too_large(n: u64, engine: &Engine, per: u64, avail: u64, advice: &str) -> Error {
    Error::BatchTooLarge {
        requested: n,
        reason: format!(
            "the {} engine needs about {:.1} GiB of host memory ({per} B per drone), {:.1} GiB available; {advice}",
            engine.name(),
            n.saturating_mul(per) as f64 / (1u64 << 30) as f64,
            avail as f64 / (1u64 << 30) as f64,
        ),
    }
}

/// Fails before anything is allocated when `n` drones of the stepping API would not fit in host
/// memory: the lent buffers, the draws and the engine's resident state of each drone.
pub fn check_memory_sim(plan: &Plan, n: u64, engine: &Engine) -> Result<()> {
    let dim = plan.model.state_dim() as u64;
    let buffers = dim * 4 + 8 + 4 * ACTION_WIDTH as u64 + 4;
    let setup = std::mem::size_of::<DroneSetup>() as u64;
    let resident = match engine {
        Engine::Cpu => cpu::lane_bytes_per_drone(plan),
        Engine::Reference => reference::resident_bytes_per_drone(plan),
        // Host columns during the upload.
        Engine::Gpu(_) => {
            ((dim as usize
                + gpu::DYN_COLUMNS
                + gpu::PARAM_COLUMNS
                + gpu::FLAG_COLUMNS
                + gpu::FAULT_COLUMNS)
                * 4) as u64
        }
    };
    let per = buffers + setup + resident;
    let need = n.saturating_mul(per);
    if let Some(avail) = available_memory()
        && need > avail
    {
        return Err(too_large(
            n,
            engine,
            per,
            avail,
            "fly fewer drones per batch (first_drone splits a study)",
        ));
    }
    Ok(())
}

/// How a study runs into its folder ([`run_to_dir`]): which drones, whether it may replace the
/// folder's earlier results, its progress callback, what `run.json` keeps besides the run's
/// conditions, and a flag that stops it.
pub struct RunOptions<'a> {
    /// The drones to simulate (a shard's range; the whole study by default).
    pub range: core::ops::Range<u64>,
    /// Replace the folder's earlier results (only once every new file is complete).
    pub overwrite: bool,
    /// Called with the drones done now and then.
    pub progress: &'a (dyn Fn(u64) + Sync),
    /// An object merged into `run.json` (the shard `[k, M]`, the command line), or null.
    pub extra: serde_json::Value,
    /// When it becomes true (a signal handler, another thread) the run stops within one slice
    /// of drones and returns [`Error::Interrupted`], leaving the folder as an error does
    /// (earlier results untouched, no temporary file). Without a `[record]` section the drones
    /// run in slices of the range, each drone's outcome a function of its own draws only, so
    /// the files are the same bits as an uncancellable run's; a recording run checks the flag
    /// at each block of rows.
    pub cancel: Option<&'a std::sync::atomic::AtomicBool>,
}

impl RunOptions<'_> {
    /// Every drone of `plan`, no overwrite, no progress, nothing extra, no stop.
    pub fn new(plan: &Plan) -> Self {
        RunOptions {
            range: 0..plan.drones,
            overwrite: false,
            progress: &|_| {},
            extra: serde_json::Value::Null,
            cancel: None,
        }
    }
}

/// Simulates drones `opts.range` of `plan` on `engine` and writes `summary.json`,
/// `outcomes.parquet` and `run.json` (and the dataset, if the plan records one) into `out`.
///
/// The folder is locked for the whole run ([`output::StudyDir`]): another run into it fails at
/// once naming this one. Writability and memory are checked before anything runs. Every file is
/// written into a staging folder and published only when all are complete, replacing the
/// folder's earlier results (`opts.overwrite`) only then; an error or an interruption leaves
/// those as they were and no temporary file.
pub fn run_to_dir(
    plan: &Plan,
    engine: &Engine,
    out: &std::path::Path,
    opts: &RunOptions<'_>,
) -> Result<RunReport> {
    run_to_dir_impl(
        plan,
        opts.range.clone(),
        engine,
        out,
        opts.overwrite,
        opts.progress,
        &opts.extra,
        opts.cancel,
    )
}

/// Drones of one slice of a cancellable run: enough to keep every engine's workers busy
/// (the GPU's chunks hold up to about a million drones), and at most 1/32 of the range so that
/// a stop waits for about 3 % of the run.
fn cancel_slice(engine: &Engine, n: u64) -> u64 {
    let floor = match engine {
        Engine::Reference => 256,
        Engine::Cpu => 16_384,
        Engine::Gpu(_) => 1 << 20,
    };
    n.div_ceil(32).max(floor)
}

/// `simulate` over `range`, in slices that check `cancel` between them when there is one.
fn simulate_cancellable(
    plan: &Plan,
    range: core::ops::Range<u64>,
    engine: &Engine,
    progress: &(dyn Fn(u64) + Sync),
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> Result<Vec<DroneOutcome>> {
    let Some(cancel) = cancel else {
        return engine.run(plan, range, progress, None);
    };
    let slice = cancel_slice(engine, range.end - range.start);
    let mut outcomes = Vec::with_capacity((range.end - range.start) as usize);
    let mut start = range.start;
    while start < range.end {
        if cancel.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(Error::Interrupted);
        }
        let end = (start + slice).min(range.end);
        let done = start - range.start;
        outcomes.extend(engine.run(plan, start..end, &|d| progress(done + d), None)?);
        start = end;
    }
    if cancel.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(Error::Interrupted);
    }
    Ok(outcomes)
}

#[allow(clippy::too_many_arguments, reason = "RunOptions spelled out")]
fn run_to_dir_impl(
    plan: &Plan,
    range: core::ops::Range<u64>,
    engine: &Engine,
    out: &std::path::Path,
    overwrite: bool,
    progress: &(dyn Fn(u64) + Sync),
    extra: &serde_json::Value,
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> Result<RunReport> {
    // A plan the machine cannot hold fails before any folder is created or taken.
    check_memory(plan, &range, engine)?;
    let target = output::StudyDir::open(out, overwrite, "run")?;
    let stage = target.staging().to_path_buf();
    let stage = stage.as_path();
    let t0 = std::time::Instant::now();
    let (outcomes, dataset) = match &plan.record {
        None => (
            simulate_cancellable(plan, range.clone(), engine, progress, cancel)?,
            None,
        ),
        Some(_) => {
            let drones = plan.recorded_in(range.clone());
            let meta = record::metadata(plan, engine, &range, drones.len());
            let writer = record::DatasetWriter::create(stage, plan, drones, &meta)?;
            // Up to three blocks alive: one being written, one waiting in the channel, one being
            // filled; spent buffers go back to the engine.
            let (tx, rx) = std::sync::mpsc::sync_channel::<record::RawBlock>(1);
            let (back_tx, back_rx) = std::sync::mpsc::channel::<Vec<f32>>();
            let handle = std::thread::Builder::new()
                .name("quadbatch-writer".into())
                .spawn(move || -> Result<record::Finished> {
                    let mut w = writer;
                    for block in rx {
                        let _ = back_tx.send(w.write(block)?);
                    }
                    w.finish()
                })
                .map_err(|e| Error::io(out, e))?;
            let stopped = std::cell::Cell::new(false);
            let mut sink = |b: record::RawBlock| -> Result<Option<Vec<f32>>> {
                if cancel.is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed)) {
                    return Err(Error::Interrupted);
                }
                // A closed channel means the writer failed; its error comes from join below.
                tx.send(b).map_err(|_| {
                    stopped.set(true);
                    Error::invalid("record", "writer", "the dataset writer stopped")
                })?;
                Ok(back_rx.try_recv().ok())
            };
            let sim = engine.run(plan, range.clone(), progress, Some(&mut sink));
            drop(tx);
            let written = handle
                .join()
                .map_err(|_| Error::invalid("record", "writer", "the dataset writer panicked"))?;
            // The writer's own error (disk full, permissions) when it is why the run stopped;
            // otherwise the engine's.
            match (sim, written) {
                (Ok(o), Ok(w)) => (o, Some(w)),
                (Err(_), Err(w)) if stopped.get() => return Err(w),
                (Err(e), _) | (Ok(_), Err(e)) => return Err(e),
            }
        }
    };
    let sim_seconds = t0.elapsed().as_secs_f64();
    let drone_steps = outcomes.iter().map(|o| o.event_step as u64).sum();
    let summary = output::write_outcomes_and_summarize(
        stage,
        plan,
        engine,
        [range.start, range.end],
        &outcomes,
    )?;
    // The dataset under its final name inside the staging folder; it moves out with the rest.
    let dataset = dataset.map(|d| d.publish()).transpose()?;
    let mut info = serde_json::json!({
        "quadbatch_version": env!("CARGO_PKG_VERSION"),
        "engine": engine.name(),
        "adapter": engine.gpu().map(|g| g.describe()),
        "threads": rayon::current_num_threads(),
        "drone_range": [range.start, range.end],
        "drones_total": plan.drones,
        "steps": plan.steps,
        "dt_s": plan.dt,
        "integrator": plan.integrator.name(),
        "model": plan.model.name(),
        "precision": engine.precision(),
        "sim_seconds": sim_seconds,
        "drone_steps_simulated": drone_steps,
        "drone_steps_per_s": drone_steps as f64 / sim_seconds,
        "nominal_drone_steps_per_s": (range.end - range.start) as f64 * plan.steps as f64 / sim_seconds,
        "total_seconds": t0.elapsed().as_secs_f64(),
        "dataset": dataset.as_ref().map(|(p, rows)| serde_json::json!({
            "file": p.file_name().map(|n| n.to_string_lossy().into_owned()),
            "rows": rows,
        })),
    });
    if let (Some(info), Some(extra)) = (info.as_object_mut(), extra.as_object()) {
        info.extend(extra.clone());
    }
    output::write_atomic(
        &stage.join(output::RUN),
        (serde_json::to_string_pretty(&info).expect("json") + "\n").as_bytes(),
    )?;
    output::write_atomic(&stage.join(output::SUMMARY), summary.to_json().as_bytes())?;
    target.publish()?;
    Ok(RunReport {
        summary,
        sim_seconds,
        drone_steps,
        dataset: dataset.map(|(p, rows)| (out.join(p.file_name().unwrap_or_default()), rows)),
    })
}
