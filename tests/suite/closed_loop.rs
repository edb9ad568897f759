//! Closed-loop validation, drone by drone, on every engine pair: the built-in PID flies hover
//! and step tasks (models A, B and Q; RK4, semi-implicit Euler and Euler) with every
//! disturbance on (wind, gusts of a per-drone intensity, random impulses, motor lag, per-rotor c_T/c_Q spread, vehicle
//! spread, initial-state spread) and no faults, and each drone's final state, `rms_error()`,
//! `max_error` and `max_tilt()` are compared between the f64 reference and the f32 CPU twin,
//! and between the CPU twin and the WGSL kernel, within bounds derived below. The geometric
//! SE(3) controller flies hover and a circle (a trajectory task: moving setpoints with velocity
//! and acceleration feed-forward) under the same disturbances and bounds (`GEO_CASES`).
//!
//! The same comparison runs on the loop opened to the caller (`Sim::step`): a law of this file
//! reads each engine's f32 state before every physics step and sends collective thrust + body
//! rates (through the engine's rate loop), velocity setpoints (through its attitude and rate
//! loops) or motor speeds (its own rate loop and the library's mixer) for hover; the gain `G` is measured on the reference through the same caller loop, so
//! it includes the caller's law, and the per-step budget adds the caller's read of the f64
//! state rounded to f32 (`Pair::read`).
//!
//! # The bound
//!
//! Write the f32 run as the f64 run plus a local perturbation `d_k` at every physics step `k`
//! (rounding of the state update, of the derivative, of the controller, the motor lag, the
//! gust and impulse arithmetic). To first order the error after step `n` is
//! `e_n = Phi(n, 0) e_0 + sum_{k < n} Phi(n, k) d_k`, `Phi` the transition matrix of the closed
//! loop linearised along the reference trajectory. Per state block `b` (position, velocity or
//! angles, attitude, rates), with `G_b = sup ||Phi_b(n, k)||` the induced norm of the rows of
//! block `b`, from the mixed metric (`quadbatch::validate::mixed`) to that block's part of it:
//!
//! `sup_n ||(e_n)_b|| <= B_b = G_b (||e_0|| + N d)`, `N` physics steps, `d` the per-step budget.
//!
//! Per block, because the inner loops amplify into the rates (a position perturbation becomes
//! a tilt, then a rate: `G` of the rate block is ~100) while the position block is barely
//! amplified (`G` ~1-2): one scalar `G` would hand the rates' gain to the position checks.
//!
//! Why `G` is finite and does not grow like `exp(L t)` (the open-loop Gronwall factor, which
//! with the PID's rate-loop gain of 20/s would be e^60 over 3 s): the loop is a stable cascade
//! (position -> velocity -> attitude -> rate), every disturbance enters additively (wind and gust
//! on the airspeed of a drag that is linear in it, impulses as forces and torques, rotor spread
//! as a constant gain), so the linearisation about the trajectory contracts perturbations at the
//! rate of the slowest loop (position_p = 1/s) once the transient of a perturbation has died
//! out; the clamps (velocity, tilt and rate setpoints, integrators, motor limits) are
//! 1-Lipschitz and only lower the gain of a perturbation. Two things would break this and are
//! kept out: faults (a rotor failure is a different vehicle after a random time: by design the
//! drones crash and diverge) and state-dependent decisions (the waypoint task's acceptance
//! radius, a yaw error near pi where the geometric attitude law has its unstable equilibrium):
//! the step task is used instead of waypoints (its switch is a fixed step), and the initial yaw
//! stays within +-1 rad.
//!
//! `G` is not assumed: it is measured for each drone on the f64 reference by perturbation runs
//! (the run's own contraction property). Each of the 12 initial-state coordinates (model A
//! layout: position, velocity, Euler angles, body rates) is shifted by `EPS` (in units of its
//! block's scale), the perturbed reference is recorded at every step, and the induced max-norm
//! `G_b(t) = max_{c in b} sum_j |Phi_cj(t)|` (rows `c` scaled by the reference's block scale at
//! `t`) is taken over every step; `G_b = max_t G_b(t)`. This measures `Phi(t, 0)`; `Phi(n, k)` is taken as
//! `Phi(n - k, 0)` (the loop is time-invariant up to the additive disturbances above). For model
//! B the 12 directions map to B's coordinates by a signed permutation (positions, velocities,
//! angles) and the Euler-rate map (within O(tilt) of one); for Q the three angle directions span
//! the quaternion's tangent space, and the norm direction is not amplified (quaternion
//! kinematics preserve |q|). Responses are read from f32 recordings: `u / EPS = 6e-3` relative
//! noise per entry, which can only raise `G`.
//!
//! Per-step budgets `d` (mixed metric):
//! * reference vs CPU: `F32_PER_STEP_MIXED + F32_DERIV_PER_MARGIN / margin` (SPEC 7.2-7.4, as
//!   the open-loop checks; `margin = pi/2 - max |theta|` of the run for A and B, 1 for Q). The
//!   rest of the loop's arithmetic is inside it: motor speeds, PID integrals, commands,
//!   impulse forces carry a relative rounding of a few `u` (`u = 2^-24`) that reaches the state
//!   as `dt` times an acceleration of at most ~40 m/s^2: ~1e-11 per step; the f32 gust (an AR(1)
//!   with `a = exp(-h/T)`) accumulates at most `u |g| / (1 - a) = 1e3 u |g|` m/s of airspeed,
//!   times `D_v / m` (~0.5/s), times `dt`: ~2e-7 m/s per step for |g| = 5.2 m/s (the
//!   intensity is drawn per drone in [0.5, 1.5] m/s: 5.2 m/s is ~3.5 sigma of the largest, a
//!   typical largest value over the run, not a hard bound of the AR(1) gust).
//!   `e_0 = u`: the drawn initial state, parameters and setpoints rounded to f32.
//! * CPU vs GPU: the same f32 operations in the same order (own trigonometry and RNG, bit-equal
//!   to the CPU's, see `montecarlo::kernel_rng_gives_the_cpu_bits` and
//!   `gpu::sin_cos_in_every_quadrant_matches_the_cpu_twin_bit_for_bit`); WGSL lets the driver
//!   fuse multiply-adds (one rounding fewer) and compute division and sqrt within 2.5 ulp:
//!   `crosscheck::GPU_CPU_RTOL_PER_STEP (1 + dt ACCEL_SCALE)` per step, the `--random`
//!   cross-check's per-step bound with the value term at most the block scale (mixed metric).
//!   `e_0 = 0`: both engines read the same host-rounded f32 inputs.
//!
//! The final state is checked block by block against `B_b`. From the state bounds (every step,
//! so the final state too) to the outcome quantities, per drone (`B_p` the position block's,
//! `B_att` the attitude block's):
//! * position error: `|d_a(t) - d_b(t)| <= |p_a - p_b|_2 + |p_ref,a - p_ref,b|_2
//!   <= sqrt(3) (B_p s_p + e_0 |p_ref|)`, `s_p` the largest position scale of the run; call it `D`;
//! * `max_error`: a max over the same steps moves by at most `D`, plus the f32 evaluation of
//!   the squared distance (3 differences, 3 squares, 2 sums: 8 u relative on each side that
//!   rounds);
//! * `rms_error()`: by Minkowski, `|rms(d_a) - rms(d_b)| <= max |d_a - d_b| <= D`, plus the f32
//!   running sum of `N` squares (relative `N u`, halved by the root) and the squares' own 8 u:
//!   `(N + 8) u` relative on each side that rounds;
//! * `max_tilt()`: the cosine of the tilt is `cos(phi) cos(theta)` (A, B: Lipschitz 1 in each
//!   angle) or `q0^2 - q1^2 - q2^2 + q3^2` (Q: `|dc| <= 2 |q|_1 max|dq| <= 4 max|dq|`), so the
//!   minimum over the run moves by `dc = L B_att s_att + 8 u` per rounding side; acos moves by at
//!   most `dc / sqrt(1 - c^2)` at the larger cosine `c <= c_ref + dc` (mean value theorem, acos
//!   steepest there), and never more than `pi sqrt(dc / 2)` (`acos(1 - h) = 2 asin(sqrt(h/2))`).
//!
//! The run is 3 s (3000 steps): the bound is linear in `N`, nothing in it needs shortening.

use crate::common::{context, lock, stepper};
use glam::DVec3;
use nalgebra::Vector3;
use quadbatch::backend::gpu::GpuContext;
use quadbatch::control::ControlVehicle;
use quadbatch::crosscheck::{ACCEL_SCALE, GPU_CPU_RTOL_PER_STEP};
use quadbatch::engine::Engine;
use quadbatch::mc::record::{RawBlock, raw_width};
use quadbatch::mc::{self, DroneOutcome, Plan, Status};
use quadbatch::scenario::{Dist, Scenario};
use quadbatch::sim::{ActionKind, SimOptions};
use quadbatch::validate::{F32_DERIV_PER_MARGIN, F32_PER_STEP_MIXED};
use quadbatch::view::DroneState;
use quadbatch::{Integrator, ModelKind};
use std::sync::Arc;

/// f32 unit roundoff.
const U: f64 = f32::EPSILON as f64 / 2.0;
/// Size of the initial perturbations of the gain runs, in units of each block's scale: far
/// above the f32 resolution of the recordings (`U / EPS = 6e-3`), small enough for the closed
/// loop to respond linearly (the f32 errors it stands for are of the same order).
const EPS: f64 = 1e-5;
/// Drones per case; four cases.
const DRONES: u64 = 64;

#[derive(Clone, Copy, Debug)]
enum Task {
    Hover,
    /// From the hover point to 1.1 m away at t = 1 s: the velocity and tilt clamps act.
    Step,
    /// Hover with `kind = "fault_tolerant"`: rotor 1 lost at U[0.8, 1.2] s, detected within
    /// U[0, 0.02] s, the relaxed hover after it (docs/fault_tolerant.md), the f450 with the FTC
    /// study's motors and yaw drag.
    Relaxed,
    /// A 1 m circle once every 4 s (1.57 m/s, 2.5 m/s^2) whose start is the hover point: the
    /// setpoints move every tick, with velocity and acceleration feed-forward.
    Circle,
}

/// The built-in law flying the case.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Law {
    Pid,
    /// The SE(3) controller (`kind = "geometric"`) with its default gains. It has no setpoint
    /// or rate clamps: its domain asks `F . e3 > 0` (never a commanded downward acceleration
    /// above g), and an attitude error of `e` asks `k_R e` = 486 e rad/s^2 of the f450's
    /// 107 rad/s^2 roll/pitch authority and ~10 rad/s^2 of yaw, beyond which the mixer's clamps
    /// trade one axis for another (a yaw error of 0.45 rad tipped 2 of 64 drones past the
    /// tilt limit on every engine alike). Its cases start within 0.3 times the PID cases'
    /// spread, yaw included (the largest vertical demand, 15 x 0.3 m + 9 x 0.09 m/s =
    /// 5.3 m/s^2, stays below g), and on the circle at the path's speed (a start at rest asks
    /// `k_v r w` = 6.3 m/s^2 at once and saturated a fifth of them).
    Geometric,
}

/// Who closes the loop.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Source {
    /// The scenario's PID inside the engine (a study).
    Builtin,
    /// A law of this file on the caller's side of [`Sim`], reading each engine's f32 state and
    /// writing actions of this kind every physics step ([`caller_law`]).
    Caller(ActionKind),
}

#[derive(Clone, Copy, Debug)]
struct Case {
    model: ModelKind,
    integrator: Integrator,
    task: Task,
    source: Source,
    law: Law,
}

const CASES: [Case; 4] = [
    Case {
        model: ModelKind::A,
        integrator: Integrator::Rk4,
        task: Task::Hover,
        source: Source::Builtin,
        law: Law::Pid,
    },
    Case {
        model: ModelKind::Q,
        integrator: Integrator::Rk4,
        task: Task::Step,
        source: Source::Builtin,
        law: Law::Pid,
    },
    Case {
        model: ModelKind::B,
        integrator: Integrator::SemiImplicitEuler,
        task: Task::Step,
        source: Source::Builtin,
        law: Law::Pid,
    },
    Case {
        model: ModelKind::Q,
        integrator: Integrator::Euler,
        task: Task::Hover,
        source: Source::Builtin,
        law: Law::Pid,
    },
];

/// The fault-tolerant plan: the PID, a rotor failure at a drawn step, the detection at a drawn
/// step, then the spinning relaxed hover. Both switches are fixed steps per drone (draws of
/// the drone, not of its state), the same in every engine and in every perturbed run, so the
/// loop is still a deterministic, Lipschitz map of the initial state and the per-step
/// perturbations; the gain `G` is measured through both switches. What the time-invariance
/// step `Phi(n, k) = Phi(n - k, 0)` assumes of this time-varying loop is that a perturbation
/// entering after the switch is amplified no more than one entering at 0 and carried through
/// it: the relaxed hover's nutation is neutral (a rotation of (p, q) at constant norm) and the
/// LQR damps it, while the PID phase before the switch amplifies into the rates by ~100.
const FTC_CASES: [Case; 1] = [Case {
    model: ModelKind::Q,
    integrator: Integrator::Rk4,
    task: Task::Relaxed,
    source: Source::Builtin,
    law: Law::Pid,
}];

/// The loop opened to the caller (`Sim::step`): the same disturbances and bounds, the commands
/// from [`caller_law`] through the engine's rate loop (thrust + rates) or its attitude and rate
/// loops (velocity), or motor speeds mixed by the caller (the engine's motor lag and clamps
/// only). Hover only: the caller's law holds the hover point.
const CALLER_CASES: [Case; 3] = [
    Case {
        model: ModelKind::A,
        integrator: Integrator::Rk4,
        task: Task::Hover,
        source: Source::Caller(ActionKind::ThrustRates),
        law: Law::Pid,
    },
    Case {
        model: ModelKind::B,
        integrator: Integrator::SemiImplicitEuler,
        task: Task::Hover,
        source: Source::Caller(ActionKind::Velocity),
        law: Law::Pid,
    },
    Case {
        model: ModelKind::Q,
        integrator: Integrator::Rk4,
        task: Task::Hover,
        source: Source::Caller(ActionKind::Motors),
        law: Law::Pid,
    },
];

/// The geometric controller (`kind = "geometric"`) on hover and on the circle, with the same
/// disturbances and bounds: the law, the trajectory's setpoints (a phase counted in integers,
/// the same on every engine) and its feed-forward are inside the per-step budget as the PID
/// is (f32 roundings of a few `u` of commands and setpoints, reaching the state through `dt`).
const GEO_CASES: [Case; 3] = [
    Case {
        model: ModelKind::Q,
        integrator: Integrator::Rk4,
        task: Task::Hover,
        source: Source::Builtin,
        law: Law::Geometric,
    },
    Case {
        model: ModelKind::A,
        integrator: Integrator::Rk4,
        task: Task::Circle,
        source: Source::Builtin,
        law: Law::Geometric,
    },
    Case {
        model: ModelKind::B,
        integrator: Integrator::SemiImplicitEuler,
        task: Task::Hover,
        source: Source::Builtin,
        law: Law::Geometric,
    },
];

impl Case {
    fn name(&self) -> String {
        let by = match self.source {
            Source::Builtin => String::new(),
            Source::Caller(k) => format!(" caller {}", k.name()),
        };
        format!(
            "{:?} model {} {} {:?}{by}",
            self.law,
            self.model.name(),
            self.integrator.name(),
            self.task
        )
    }

    /// The hover point (NED [m]) of the scenario moved by `shift` [m] along x.
    fn hover_point(&self, shift: f64) -> [f64; 3] {
        [shift, 0.0, -10.0]
    }

    /// The study, with every disturbance and spread and no fault; the hover point, its
    /// initial spread and the step's target moved by `shift` [m] along x (the detection check).
    fn scenario(&self, shift: f64, record: bool) -> Scenario {
        let x = |v: f64| v + shift;
        let task = match self.task {
            Task::Hover | Task::Relaxed => format!(
                "{{ type = \"hover\", position = {:?} }}",
                self.hover_point(shift)
            ),
            Task::Step => format!(
                "{{ type = \"step\", from = [{:?}, 0.0, -10.0], to = [{:?}, -0.5, -10.4], at = 1.0 }}",
                x(0.0),
                x(1.0)
            ),
            Task::Circle => format!(
                "{{ type = \"circle\", centre = [{:?}, 0.0, -10.0], radius = 1.0, period = 4.0 }}",
                x(-1.0)
            ),
        };
        let (law_kind, k) = match self.law {
            Law::Pid => ("pid", 1.0),
            Law::Geometric => ("geometric", 0.3),
        };
        let u = |lo: f64, hi: f64| format!("{{ dist = \"uniform\", min = {lo:?}, max = {hi:?} }}");
        let rel = |s: f64| format!("{{ dist = \"relative\", spread = {s:?} }}");
        let ftc = matches!(self.task, Task::Relaxed);
        // The fault-tolerant plan's additions: the FTC study's yaw drag and motors, the
        // failure and its detection (the rest of the scenario is every case's).
        let (d_omega, w_max, kind, faults) = if ftc {
            (
                "D_omega = [0.0, 0.0, 0.01322]\n",
                "max = 1000.0\n",
                format!(
                    "kind = \"fault_tolerant\"\ndetection_delay = {}",
                    u(0.0, 0.02)
                ),
                format!(
                    "[faults]\nrotor_failure = {{ rotor = 1, time = {} }}\n",
                    u(0.8, 1.2)
                ),
            )
        } else {
            ("", "", format!("kind = \"{law_kind}\""), String::new())
        };
        let text = format!(
            r#"
[sim]
model = "{model}"
integrator = "{integrator}"
dt = 0.001
duration = 3.0
control_rate = {rate:?}
drones = {DRONES}
seed = 15

[vehicle]
preset = "f450"
m = {r20}
Ixx = {r20}
Iyy = {r20}
Izz = {r20}
l = {r05}
c_T = {r10}
c_Q = {r10}
D_v = [{r50}, {r50}, {r50}]
rotor_c_T_spread = 0.05
rotor_c_Q_spread = 0.05
{d_omega}
[initial]
position = [{px}, {py}, {pz}]
velocity = [{v5}, {vy}, {v3}]
attitude = [{a2}, {a2}, {yaw}]
rates = [{v5}, {v5}, {v5}]

[actuators]
motor_time_constant = 0.02
{w_max}
[controller]
{kind}
task = {task}
{faults}
[disturbances]
wind = [2.0, -1.0, 0.0]
gusts = {{ intensity = {gust}, time_constant = 2.0 }}
impulses = {{ rate = 0.5, force = {force}, torque = {torque}, duration = 0.1 }}

[outcome]
ground_altitude = 0.0
max_tilt = 1.2
max_position_error = 5.0
{rec}"#,
            model = self.model.name(),
            integrator = self.integrator.name(),
            // The caller acts every physics step, so that its records are every step's.
            rate = match self.source {
                Source::Builtin => 500.0,
                Source::Caller(_) => 1000.0,
            },
            r20 = rel(0.2),
            r10 = rel(0.1),
            r05 = rel(0.05),
            r50 = rel(0.5),
            px = u(x(-k), x(k)),
            py = u(-k, k),
            pz = u(-10.0 - k, -10.0 + k),
            v5 = u(-0.5 * k, 0.5 * k),
            // On the circle the start is at the path's speed, east (`r w`).
            vy = match self.task {
                Task::Circle => u(
                    core::f64::consts::FRAC_PI_2 - 0.5 * k,
                    core::f64::consts::FRAC_PI_2 + 0.5 * k
                ),
                _ => u(-0.5 * k, 0.5 * k),
            },
            yaw = u(-k, k),
            v3 = u(-0.3 * k, 0.3 * k),
            a2 = u(-0.2, 0.2),
            // Drawn per drone: each engine reads its drone's own gains.
            gust = u(0.5, 1.5),
            force = u(0.5, 2.0),
            torque = u(0.005, 0.02),
            rec = if record { "[record]\nevery = 1\n" } else { "" },
        );
        Scenario::from_toml(&text, "closed_loop").unwrap_or_else(|e| panic!("{e}"))
    }

    fn plan(&self, shift: f64, record: bool) -> Plan {
        Plan::new(&self.scenario(shift, record), None, None).unwrap_or_else(|e| panic!("{e}"))
    }
}

fn sim(p: &Plan, engine: &Engine) -> Vec<DroneOutcome> {
    let _guard = engine.is_gpu().then(lock);
    mc::simulate(p, 0..p.drones, engine, &|_| {}, None)
        .unwrap_or_else(|e| panic!("{}: {e}", engine.name()))
}

/// Every step of every drone on the reference: `[step][value][drone]` (f32, state first) and
/// the outcomes.
fn recorded(p: &Plan) -> (Vec<f32>, Vec<DroneOutcome>) {
    let mut data = Vec::new();
    let mut sink = |b: RawBlock| -> quadbatch::Result<Option<Vec<f32>>> {
        assert_eq!(b.first, 0, "the reference hands over one block");
        data = b.data;
        Ok(None)
    };
    let out = mc::simulate(p, 0..p.drones, &Engine::Reference, &|_| {}, Some(&mut sink))
        .unwrap_or_else(|e| panic!("reference: {e}"));
    (data, out)
}

/// Gains of the caller's laws: position [1/s^2], velocity [1/s], tilt [1/s], yaw [1/s], and the
/// velocity law's position gain [1/s] and speed limit [m/s].
const KP: f64 = 4.0;
const KD: f64 = 3.0;
const K_TILT: f64 = 8.0;
const K_YAW: f64 = 2.0;
const K_VEL: f64 = 1.0;
const V_MAX: f64 = 2.0;
/// Rate gain of the caller's own rate loop for motor speeds [1/s].
const K_RATE: f64 = 20.0;

/// The caller's command for one drone of the nominal vehicle `veh` holding `target` (NED
/// [m]) at yaw 0. Thrust + rates: a PD law on the position whose wanted specific force tilts
/// body z onto it (the law of `examples/custom_controller.rs`); velocity: the position error
/// times `K_VEL`, at most `V_MAX`; motor speeds: the thrust + rates law, a proportional rate
/// loop `tau = J K_RATE (w_cmd - w)` on the nominal inertia, mixed by the library's own
/// "+" mixer (`control::reference::mix`, clamped to the motor limits). Every operation is
/// Lipschitz (clamps, a normalisation away from zero), as the bound's argument asks of the
/// loop.
fn caller_law(kind: ActionKind, s: &DroneState, target: DVec3, veh: &ControlVehicle) -> [f32; 4] {
    let (m, g) = (veh.params.m, veh.params.g);
    match kind {
        ActionKind::Motors => {
            let [thrust, p, q, r] = caller_law(ActionKind::ThrustRates, s, target, veh);
            let w = DVec3::new(p as f64, q as f64, r as f64) - s.body_rates;
            let pa = &veh.params;
            let tau = Vector3::new(pa.ixx * w.x, pa.iyy * w.y, pa.izz * w.z) * K_RATE;
            let u = quadbatch::control::reference::mix(thrust as f64, &tau, veh);
            u.map(|v| v as f32).into()
        }
        ActionKind::ThrustRates => {
            let a = (target - s.position) * KP - s.velocity * KD;
            let mut f = DVec3::new(0.0, 0.0, g) - a;
            f.z = f.z.max(0.1 * g);
            let horiz = f.truncate().length();
            let max_h = f.z * 0.7;
            if horiz > max_h {
                let k = max_h / horiz;
                f.x *= k;
                f.y *= k;
            }
            let b3 = s.attitude * DVec3::Z;
            let w = s.attitude.inverse() * (b3.cross(f.normalize()) * K_TILT);
            let (_, _, yaw) = s.euler();
            let thrust = m * f.dot(b3);
            [thrust as f32, w.x as f32, w.y as f32, (-K_YAW * yaw) as f32]
        }
        ActionKind::Velocity => {
            let v = ((target - s.position) * K_VEL).clamp_length_max(V_MAX);
            [v.x as f32, v.y as f32, v.z as f32, 0.0]
        }
        k => panic!("no caller law for {}", k.name()),
    }
}

/// Flies `case`'s scenario `s` (hover point `target`) on `engine`: the outcomes and, with
/// `record`, every step of every drone (`[step][value][drone]`, f32, state first) with the
/// width of one step's rows. The built-in source runs the study; a caller source runs `Sim`,
/// [`caller_law`] reading the engine's f32 state before every step.
fn fly(
    case: &Case,
    s: &Scenario,
    target: [f64; 3],
    engine: &Engine,
    record: bool,
) -> (Vec<f32>, usize, Vec<DroneOutcome>) {
    let model = case.model;
    let kind = match case.source {
        Source::Builtin => {
            let p = Plan::new(s, None, None).unwrap_or_else(|e| panic!("{e}"));
            if record {
                assert_eq!(*engine, Engine::Reference, "records of the reference");
                let (data, out) = recorded(&p);
                return (data, raw_width(model), out);
            }
            return (Vec::new(), 0, sim(&p, engine));
        }
        Source::Caller(kind) => kind,
    };
    let _guard = engine.is_gpu().then(lock);
    let opts = SimOptions {
        actions: kind,
        ..SimOptions::default()
    };
    let mut sim = stepper(s, &opts, engine);
    assert_eq!(sim.steps_per_period(), 1, "the caller acts every step");
    let (vehicle, _) = sim.plan().control();
    let (n, dim) = (sim.len(), sim.state_dim());
    let target = DVec3::from_array(target);
    let mut data = Vec::new();
    let mut actions = vec![0f32; sim.action_len()];
    for _ in 0..sim.episode_steps() {
        let x = sim.state();
        if record {
            for c in 0..dim {
                data.extend((0..n).map(|j| x[j * dim + c]));
            }
        }
        for (a, x) in actions.chunks_mut(4).zip(x.chunks(dim)) {
            let x: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let s = DroneState::from_state(model, &x).expect("the model's dimension");
            a.copy_from_slice(&caller_law(kind, &s, target, &vehicle));
        }
        sim.step(&actions)
            .unwrap_or_else(|e| panic!("{}: {e}", engine.name()));
    }
    let out = sim
        .outcomes()
        .unwrap_or_else(|e| panic!("{}: {e}", engine.name()));
    (data, dim, out)
}

/// Block scales of the mixed metric (`max(1, max |x_c|)` per block) of state `x`.
fn scales(model: ModelKind, x: impl Fn(usize) -> f64) -> Vec<f64> {
    let mut s = vec![1.0f64; model.state_dim()];
    for r in model.blocks() {
        let m = r.clone().fold(1.0f64, |m, c| m.max(x(c).abs()));
        for c in r.clone() {
            s[c] = m;
        }
    }
    s
}

/// What the measured loop gives each drone.
#[derive(Clone, Debug)]
struct Loop {
    /// Largest induced gain of a perturbation over the run into each state block (position,
    /// velocity or angles, attitude, rates; the model's block order), `G_b`.
    gain: [f64; 4],
    /// Largest position block scale over the run [m].
    s_p: f64,
    /// Largest attitude block scale over the run.
    s_att: f64,
    /// `pi/2 - max |theta|` over the run (A and B), 1 for Q.
    margin: f64,
    /// Largest setpoint coordinate [m].
    p_ref: f64,
}

/// The attitude block of `model`'s state, and the pitch coordinate (A and B).
fn attitude(model: ModelKind) -> (core::ops::Range<usize>, Option<usize>) {
    match model {
        ModelKind::A => (6..9, Some(7)),
        ModelKind::B => (3..6, Some(4)),
        ModelKind::Q => (6..10, None),
    }
}

/// Index of the attitude block among the model's four blocks.
fn attitude_block(model: ModelKind) -> usize {
    match model {
        ModelKind::B => 1,
        ModelKind::A | ModelKind::Q => 2,
    }
}

/// Measures [`Loop`] of every drone of `case` on the f64 reference (module docs).
fn measure_loop(case: &Case) -> Vec<Loop> {
    let model = case.model;
    let n = DRONES as usize;
    let dim = model.state_dim();
    let base_plan = case.plan(0.0, true);
    let steps = base_plan.steps as usize;
    let target = case.hover_point(0.0);
    let (base, raw, base_out) = fly(
        case,
        &case.scenario(0.0, true),
        target,
        &Engine::Reference,
        true,
    );
    assert_eq!(base.len(), steps * raw * n, "every step recorded");
    let at = |data: &[f32], k: usize, c: usize, j: usize| data[(k * raw + c) * n + j] as f64;
    // Per drone, per step, per state coordinate: sum over directions of |Phi_cj(t)|.
    let mut rows = vec![0.0f64; n * (steps + 1) * dim];
    let base_setups: Vec<_> = (0..DRONES)
        .map(|i| base_plan.setup(i).expect("setup"))
        .collect();
    for dir in 0..12 {
        let mut s = case.scenario(0.0, true);
        let ini = &mut s.initial;
        let blocks = [
            &mut ini.position,
            &mut ini.velocity,
            &mut ini.attitude,
            &mut ini.rates,
        ];
        // The position block's scale is ~10 m (altitude): shift it in those units.
        let shift = if dir < 3 { 10.0 * EPS } else { EPS };
        match &mut blocks[dir / 3][dir % 3] {
            Dist::Uniform { min, max } => {
                *min += shift;
                *max += shift;
            }
            d => panic!("uniform initial draws expected, got {d:?}"),
        }
        let p = Plan::new(&s, None, None).expect("plan");
        let (data, _, out) = fly(case, &s, target, &Engine::Reference, true);
        for j in 0..n {
            // The perturbation's size in the mixed metric, exact (f64 draws).
            let x0 = base_setups[j].initial_state(model);
            let x1 = p.setup(j as u64).expect("setup").initial_state(model);
            let a = quadbatch::validate::mixed(model, &x1, &x0);
            // Model Q: an angle moves the quaternion by half as much.
            assert!(a > 0.25 * EPS, "direction {dir} perturbs drone {j}: {a:e}");
            for k in 0..=steps {
                let (xb, xp): (Vec<f64>, Vec<f64>) = if k < steps {
                    (0..dim)
                        .map(|c| (at(&base, k, c, j), at(&data, k, c, j)))
                        .unzip()
                } else {
                    (base_out[j].state.clone(), out[j].state.clone())
                };
                let sc = scales(model, |c| xb[c]);
                for c in 0..dim {
                    rows[(j * (steps + 1) + k) * dim + c] += (xp[c] - xb[c]).abs() / sc[c] / a;
                }
            }
        }
    }
    let (att, pitch) = attitude(model);
    // A trajectory's setpoints reach its centre's coordinates plus its radius.
    let p_ref = match &base_plan.task {
        Some(t) => {
            t.points
                .iter()
                .flatten()
                .fold(0.0f64, |m, v| m.max(v.abs()))
                + t.trajectory.map_or(0.0, |tr| tr.radius)
        }
        None => unreachable!("cases with a task"),
    };
    (0..n)
        .map(|j| {
            let state = |k: usize, c: usize| {
                if k < steps {
                    at(&base, k, c, j)
                } else {
                    base_out[j].state[c]
                }
            };
            let mut l = Loop {
                gain: [0.0; 4],
                s_p: 1.0,
                s_att: 1.0,
                margin: 1.0,
                p_ref,
            };
            let mut max_pitch = 0.0f64;
            for k in 0..=steps {
                for (b, r) in model.blocks().iter().enumerate() {
                    let g = r
                        .clone()
                        .map(|c| rows[(j * (steps + 1) + k) * dim + c])
                        .fold(0.0, f64::max);
                    l.gain[b] = l.gain[b].max(g);
                }
                for c in 0..3 {
                    l.s_p = l.s_p.max(state(k, c).abs());
                }
                for c in att.clone() {
                    l.s_att = l.s_att.max(state(k, c).abs());
                }
                if let Some(c) = pitch {
                    max_pitch = max_pitch.max(state(k, c).abs());
                }
            }
            if pitch.is_some() {
                l.margin = core::f64::consts::FRAC_PI_2 - max_pitch;
            }
            l
        })
        .collect()
}

/// One side of an engine pair; the GPU's device is the suite's ([`context`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    Reference,
    Cpu,
    Gpu,
}

impl Side {
    fn name(self) -> &'static str {
        match self {
            Side::Reference => "reference",
            Side::Cpu => "cpu",
            Side::Gpu => "gpu",
        }
    }

    /// The engine of this side, none for the GPU without an adapter.
    fn engine(self, ctx: &Option<Arc<GpuContext>>) -> Option<Engine> {
        match self {
            Side::Reference => Some(Engine::Reference),
            Side::Cpu => Some(Engine::Cpu),
            Side::Gpu => ctx.clone().map(Engine::Gpu),
        }
    }
}

/// An engine pair and its budget (module docs).
#[derive(Clone, Copy, Debug)]
struct Pair {
    a: Side,
    b: Side,
    /// Mixed-metric budget per physics step, before the margin term.
    per_step: f64,
    /// `F32_DERIV_PER_MARGIN` where one side is f64, 0 between two f32 engines.
    per_margin: f64,
    /// Mixed size of the input rounding `e_0`.
    input: f64,
    /// Sides whose output arithmetic (squared distance, running sum, cosine) rounds in f32.
    rounding_sides: f64,
    /// Mixed size per step of what a caller's law reads differently on the two sides beyond
    /// the state difference itself: the f64 reference's state rounded to f32 for the caller
    /// (at most `u` of each coordinate, so `u` of its block's scale), nothing between two f32
    /// engines (both lend their own f32 state). A read error perturbs the law's input as a
    /// state error of the same size would, so it is budgeted as one.
    read: f64,
}

impl Pair {
    /// Budget per physics step `d` of `case` on a run whose pitch margin is `margin`.
    fn per_step(&self, case: &Case, margin: f64) -> f64 {
        let read = match case.source {
            Source::Builtin => 0.0,
            Source::Caller(_) => self.read,
        };
        self.per_step + self.per_margin / margin + read
    }
}

fn pairs(dt: f64) -> [Pair; 2] {
    [
        Pair {
            a: Side::Reference,
            b: Side::Cpu,
            per_step: F32_PER_STEP_MIXED,
            per_margin: F32_DERIV_PER_MARGIN,
            input: U,
            rounding_sides: 1.0,
            read: U,
        },
        Pair {
            a: Side::Cpu,
            b: Side::Gpu,
            per_step: GPU_CPU_RTOL_PER_STEP * (1.0 + dt * ACCEL_SCALE),
            per_margin: 0.0,
            input: 0.0,
            rounding_sides: 2.0,
            read: 0.0,
        },
    ]
}

/// Worst `error / bound` of each quantity, and the drones over a bound.
#[derive(Clone, Debug, Default)]
struct Verdict {
    state: f64,
    rms: f64,
    max_error: f64,
    tilt: f64,
    violations: Vec<String>,
    /// Drones that crashed identically on both engines (fault-tolerant plan only).
    crashes: usize,
}

/// The one comparison of every engine pair: `b` against `a`, drone by drone, scales from `a`.
fn compare(
    case: &Case,
    plan: &Plan,
    loops: &[Loop],
    pair: &Pair,
    a: &[DroneOutcome],
    b: &[DroneOutcome],
) -> Verdict {
    let model = case.model;
    let n_steps = plan.steps as f64;
    let lc = if model == ModelKind::Q { 4.0 } else { 2.0 };
    let mut v = Verdict::default();
    assert_eq!(a.len(), b.len(), "same drones");
    for ((x, y), l) in a.iter().zip(b).zip(loops) {
        assert_eq!(x.index, y.index, "index order");
        let who = format!(
            "{} drone {}: {} vs {}",
            case.name(),
            x.index,
            pair.a.name(),
            pair.b.name()
        );
        // The fault-tolerant plan: a drone that the relaxed hover does not save (here: carried
        // beyond the position limit by the case's gusts and impulses on a rotor short) must
        // crash the same way at the same step on both engines; its state after the event is
        // frozen and not compared. Every other case has no crash.
        let same_event = (x.status, x.event_step) == (y.status, y.event_step);
        if matches!(case.task, Task::Relaxed) && same_event && x.status != Status::Success {
            v.crashes += 1;
            continue;
        }
        if !same_event || x.status != Status::Success {
            v.violations.push(format!(
                "{who}: status {:?} at {} vs {:?} at {}",
                x.status, x.event_step, y.status, y.event_step
            ));
            continue;
        }
        let d = pair.per_step(case, l.margin);
        // Per state block b: B_b = G_b (e_0 + N d), the rows of block b of the transition
        // matrix applied to perturbations of mixed size e_0 and d.
        let bound: [f64; 4] = l.gain.map(|g| g * (pair.input + n_steps * d));
        let att = attitude_block(model);
        let dist = 3f64.sqrt() * (bound[0] * l.s_p + pair.input * l.p_ref);
        let dc = lc * bound[att] * l.s_att + pair.rounding_sides * 8.0 * U;
        let c = (x.min_cos_tilt + dc).min(1.0);
        let tilt_bound = (dc / (1.0 - c * c).sqrt()).min(core::f64::consts::PI * (dc / 2.0).sqrt());
        let blocks = quadbatch::validate::mixed_blocks(model, &y.state, &x.state);
        let (state_err, state_bound) = blocks
            .iter()
            .zip(bound)
            .max_by(|p, q| (p.0 / p.1).total_cmp(&(q.0 / q.1)))
            .map(|(e, b)| (*e, b))
            .expect("four blocks");
        let checks = [
            (
                "final state (mixed, worst block)",
                state_err,
                state_bound,
                &mut v.state,
            ),
            (
                "rms_error [m]",
                (y.rms_error() - x.rms_error()).abs(),
                dist + pair.rounding_sides * (n_steps + 8.0) * U * x.rms_error(),
                &mut v.rms,
            ),
            (
                "max_error [m]",
                (y.max_error - x.max_error).abs(),
                dist + pair.rounding_sides * 8.0 * U * x.max_error,
                &mut v.max_error,
            ),
            (
                "max_tilt [rad]",
                (y.max_tilt() - x.max_tilt()).abs(),
                tilt_bound,
                &mut v.tilt,
            ),
        ];
        for (what, err, bound, worst) in checks {
            // NaN-safe: a NaN error or bound is a violation.
            let ratio = if err.is_nan() || bound.is_nan() {
                f64::INFINITY
            } else {
                err / bound
            };
            *worst = worst.max(ratio);
            if ratio > 1.0 {
                v.violations.push(format!(
                    "{who}: {what} {err:e} > bound {bound:e} (G = {:.2?})",
                    l.gain
                ));
            }
        }
    }
    v
}

#[test]
fn engines_agree_drone_by_drone_in_closed_loop_within_the_derived_bounds() {
    check_cases(&CASES);
}

#[test]
fn the_geometric_controller_agrees_drone_by_drone_on_every_engine_within_the_derived_bounds() {
    check_cases(&GEO_CASES);
}

#[test]
fn the_callers_loop_agrees_drone_by_drone_on_every_engine_within_the_derived_bounds() {
    check_cases(&CALLER_CASES);
}

#[test]
fn the_fault_tolerant_plan_agrees_drone_by_drone_on_every_engine_within_the_derived_bounds() {
    check_cases(&FTC_CASES);
}

/// The comparison of every engine pair on `cases`, and the check that it can fail.
fn check_cases(cases: &[Case]) {
    let ctx = context();
    if ctx.is_none() {
        crate::common::skip("cpu vs gpu pair left out: no wgpu adapter");
    }
    let mut report = Vec::new();
    for case in cases {
        let loops = measure_loop(case);
        let plan = case.plan(0.0, false);
        let run = |shift: f64, e: Side| {
            let s = case.scenario(shift, false);
            let target = case.hover_point(shift);
            e.engine(&ctx)
                .map(|engine| fly(case, &s, target, &engine, false).2)
        };
        let outcomes = |e: Side| run(0.0, e);
        let results = [Side::Reference, Side::Cpu, Side::Gpu].map(|e| (e, outcomes(e)));
        let get = |e: Side| {
            results
                .iter()
                .find(|(k, _)| *k == e)
                .and_then(|r| r.1.as_ref())
        };
        let g_max: [f64; 4] =
            core::array::from_fn(|b| loops.iter().map(|l| l.gain[b]).fold(0.0, f64::max));
        for pair in pairs(plan.dt) {
            let (Some(a), Some(b)) = (get(pair.a), get(pair.b)) else {
                continue;
            };
            let v = compare(case, &plan, &loops, &pair, a, b);
            assert!(v.violations.is_empty(), "{}", v.violations.join("\n"));
            report.push(format!(
                "{:<40} {:>9} vs {:<4}: worst error/bound: state {:.2e}, rms {:.2e}, max_error {:.2e}, max_tilt {:.2e}; G max per block {g_max:.2?}; identical crashes {}",
                case.name(),
                pair.a.name(),
                pair.b.name(),
                v.state,
                v.rms,
                v.max_error,
                v.tilt,
                v.crashes
            ));
            // Most drones of the fault-tolerant plan fly the relaxed hover: the comparison
            // is about them, not about agreeing crashes.
            assert!(
                2 * v.crashes < DRONES as usize,
                "{}: {} of {DRONES} drones crash",
                case.name(),
                v.crashes
            );

            // The comparison can fail: the hover point (and the spread and target around it)
            // moved along x by three times the largest position bound of the case translates
            // every trajectory by exactly that (the dynamics, wind and draws do not depend on
            // the horizontal position), so every drone's final state is off by at least
            // 3 B - B = 2 B in the mixed metric and must be flagged.
            let shift = loops
                .iter()
                .zip(a)
                .map(|(l, o)| {
                    let s_fin = o.state[..3].iter().fold(1.0f64, |m, v| m.max(v.abs()));
                    let d = pair.per_step(case, l.margin);
                    3.0 * l.gain[0] * (pair.input + plan.steps as f64 * d) * s_fin
                })
                .fold(0.0, f64::max);
            assert!(
                shift < 0.5 * plan.max_position_error,
                "{}: a bound of {shift} m is too loose to mean anything",
                case.name()
            );
            let moved = run(shift, pair.b).expect("engine ran above");
            let caught = compare(case, &plan, &loops, &pair, a, &moved);
            let flagged = caught
                .violations
                .iter()
                .filter(|s| s.contains("final state"))
                .count();
            assert_eq!(
                flagged,
                DRONES as usize - v.crashes,
                "{} {} vs {}: a {shift:.3e} m shift is caught for every drone that flew: {:?}",
                case.name(),
                pair.a.name(),
                pair.b.name(),
                caught.violations
            );
        }
    }
    println!("{}", report.join("\n"));
}
