//! f64 reference of the Monte Carlo engine: one drone at a time, nalgebra, written for clarity.
//! The steps are those of the module documentation of [`crate::mc`]; [`super::cpu`] and
//! `shaders/mc.wgsl` are its f32 twins.

use crate::control::ControlVehicle;
use crate::control::reference::{
    ControlState, attitude_loop, mix, mix_x, position_loop, rate_loop, rate_setpoint,
    velocity_setpoint,
};
use crate::error::{Error, Result};
use crate::integrator;
use crate::laws::LAW_STATE;
use crate::laws::pid::{loops_state, store_loops_state};
use crate::mc::record::BlockOut;
use crate::mc::{ACTION_WIDTH, ActionKind, DroneOutcome, DroneSetup, Plan, Status};
use crate::model::a::ModelA;
use crate::model::a::reference::Env;
use crate::model::b::ModelB;
use crate::model::q::ModelQ;
use crate::model::{ModelKind, Reference};
use crate::params::{ParamsA, ParamsB};
use crate::stage::{actuate, check, environment, tick};
use nalgebra::{Matrix3, SVector, Vector3, Vector4};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// What the controller sees of a state, in model A's frames: NED position [m] and velocity
/// [m/s], the body (FRD) -> NED rotation and the FRD body rates [rad/s].
pub struct CtrlView {
    /// Position [m].
    pub p: Vector3<f64>,
    /// Velocity [m/s].
    pub v: Vector3<f64>,
    /// Body -> NED rotation.
    pub r: Matrix3<f64>,
    /// Body rates [rad/s].
    pub w: Vector3<f64>,
}

/// A drone's state and the model's actuators as a control law sees them at a tick.
struct Plant<'a, const N: usize, M> {
    x: &'a SVector<f64, N>,
    vehicle: &'a ControlVehicle,
    w_min: f64,
    w_max: f64,
    model: core::marker::PhantomData<M>,
}

impl<const N: usize, M: McModel<N>> crate::laws::RefPlant for Plant<'_, N, M> {
    fn view(&self) -> CtrlView {
        M::view(self.x)
    }
    fn mix(&self, thrust: f64, tau: &Vector3<f64>) -> Vector4<f64> {
        M::mix(thrust, tau, self.vehicle)
    }
    fn clamp(&self, u: Vector4<f64>) -> Vector4<f64> {
        u.map(|u| u.clamp(self.w_min, self.w_max))
    }
}

/// A model as the engine needs it besides its derivative: its parameters from a drone's
/// vehicle, the controller's view, altitude, tilt and mixer.
pub(crate) trait McModel<const N: usize>: Reference<N> {
    /// The model's parameters of a drone with vehicle `p` (model A's set).
    fn make(p: &ParamsA) -> Self::Params;
    /// The controller's view of `x`.
    fn view(x: &SVector<f64, N>) -> CtrlView;
    /// NED position [m] (the view's `p`, without the rest).
    fn position(x: &SVector<f64, N>) -> Vector3<f64>;
    /// Altitude [m].
    fn altitude(x: &SVector<f64, N>) -> f64;
    /// Cosine of the tilt: the vertical component of the body z axis.
    fn cos_tilt(x: &SVector<f64, N>) -> f64;
    /// Actuator commands from the controller's thrust [N] and FRD torque [N m].
    fn mix(thrust: f64, tau: &Vector3<f64>, veh: &ControlVehicle) -> Vector4<f64>;
}

/// Model A's view of NED states `[p, v, angles or quaternion, rates]`.
fn view_ned<const N: usize>(x: &SVector<f64, N>, r: Matrix3<f64>) -> CtrlView {
    CtrlView {
        p: Vector3::new(x[0], x[1], x[2]),
        v: Vector3::new(x[3], x[4], x[5]),
        r,
        w: Vector3::new(x[N - 3], x[N - 2], x[N - 1]),
    }
}

impl McModel<12> for ModelA {
    fn make(p: &ParamsA) -> Self::Params {
        *p
    }
    fn view(x: &SVector<f64, 12>) -> CtrlView {
        view_ned(
            x,
            *crate::model::a::reference::rotation(x[6], x[7], x[8]).matrix(),
        )
    }
    fn position(x: &SVector<f64, 12>) -> Vector3<f64> {
        Vector3::new(x[0], x[1], x[2])
    }
    fn altitude(x: &SVector<f64, 12>) -> f64 {
        -x[2]
    }
    fn cos_tilt(x: &SVector<f64, 12>) -> f64 {
        x[6].cos() * x[7].cos()
    }
    fn mix(thrust: f64, tau: &Vector3<f64>, veh: &ControlVehicle) -> Vector4<f64> {
        mix(thrust, tau, veh)
    }
}

impl McModel<13> for ModelQ {
    fn make(p: &ParamsA) -> Self::Params {
        *p
    }
    fn view(x: &SVector<f64, 13>) -> CtrlView {
        let (qx, qy, qz, qw) = (x[6], x[7], x[8], x[9]);
        let r = Matrix3::new(
            1.0 - 2.0 * (qy * qy + qz * qz),
            2.0 * (qx * qy - qw * qz),
            2.0 * (qx * qz + qw * qy),
            2.0 * (qx * qy + qw * qz),
            1.0 - 2.0 * (qx * qx + qz * qz),
            2.0 * (qy * qz - qw * qx),
            2.0 * (qx * qz - qw * qy),
            2.0 * (qy * qz + qw * qx),
            1.0 - 2.0 * (qx * qx + qy * qy),
        );
        view_ned(x, r)
    }
    fn position(x: &SVector<f64, 13>) -> Vector3<f64> {
        Vector3::new(x[0], x[1], x[2])
    }
    fn altitude(x: &SVector<f64, 13>) -> f64 {
        -x[2]
    }
    fn cos_tilt(x: &SVector<f64, 13>) -> f64 {
        1.0 - 2.0 * (x[6] * x[6] + x[7] * x[7])
    }
    fn mix(thrust: f64, tau: &Vector3<f64>, veh: &ControlVehicle) -> Vector4<f64> {
        mix(thrust, tau, veh)
    }
}

impl McModel<12> for ModelB {
    fn make(p: &ParamsA) -> ParamsB {
        p.to_b()
    }
    /// Z up / FLU to NED / FRD: `S = diag(1, -1, -1)` on positions, velocities and rates,
    /// `R_NED = S R_B S = Rz(-psi) Ry(-theta) Rx(phi)`.
    fn view(x: &SVector<f64, 12>) -> CtrlView {
        let w = crate::model::b::reference::euler_rate_matrix(x[4], x[5])
            * Vector3::new(x[9], x[10], x[11]);
        CtrlView {
            p: Self::position(x),
            v: Vector3::new(x[6], -x[7], -x[8]),
            r: *crate::model::a::reference::rotation(x[5], -x[4], -x[3]).matrix(),
            w: Vector3::new(w[0], -w[1], -w[2]),
        }
    }
    fn position(x: &SVector<f64, 12>) -> Vector3<f64> {
        Vector3::new(x[0], -x[1], -x[2])
    }
    fn altitude(x: &SVector<f64, 12>) -> f64 {
        x[2]
    }
    fn cos_tilt(x: &SVector<f64, 12>) -> f64 {
        x[5].cos() * x[4].cos()
    }
    fn mix(thrust: f64, tau: &Vector3<f64>, veh: &ControlVehicle) -> Vector4<f64> {
        mix_x(thrust, tau, veh)
    }
}

/// The controller's view of state `x` of `model` (NED / FRD for every model).
pub(crate) fn ned_view(model: ModelKind, x: &[f64]) -> CtrlView {
    match model {
        ModelKind::Q => ModelQ::view(&SVector::<f64, 13>::from_column_slice(x)),
        ModelKind::B => ModelB::view(&SVector::<f64, 12>::from_column_slice(x)),
        ModelKind::A => ModelA::view(&SVector::<f64, 12>::from_column_slice(x)),
    }
}

fn step_as<const N: usize, M: McModel<N>>(
    integrator: crate::integrator::Integrator,
    p: &ParamsA,
    env: &Env,
    x: &[f64],
    u: &[f64; 4],
    dt: f64,
) -> Vec<f64> {
    let x = SVector::<f64, N>::from_column_slice(x);
    let nx = integrator::reference::step::<N, M>(
        integrator,
        &x,
        &Vector4::from(*u),
        &M::make(p),
        env,
        dt,
    );
    nx.as_slice().to_vec()
}

/// One physics step of `dt` [s] of the engine's f64 dynamics: state `x` of `model` (its own
/// layout) advanced by `integrator` with the motor speeds [rad/s] (model B: rotor thrusts [N])
/// `u` held over the step, vehicle `p` (model A's set; model B converts it) and environment
/// `env` (rotor factors, wind plus gust, impulse force and torque). What a drone's step is in
/// [`run`], for re-integrating a recorded row from its own columns ([`crate::mc::record`]).
///
/// # Panics
/// If `x` does not have the model's state dimension.
pub fn step(
    model: ModelKind,
    integrator: crate::integrator::Integrator,
    p: &ParamsA,
    env: &Env,
    x: &[f64],
    u: &[f64; 4],
    dt: f64,
) -> Vec<f64> {
    assert_eq!(
        x.len(),
        model.state_dim(),
        "state of model {}",
        model.name()
    );
    match model {
        ModelKind::Q => step_as::<13, ModelQ>(integrator, p, env, x, u, dt),
        ModelKind::B => step_as::<12, ModelB>(integrator, p, env, x, u, dt),
        ModelKind::A => step_as::<12, ModelA>(integrator, p, env, x, u, dt),
    }
}

/// The derivative of [`step`]'s dynamics at `x` (units of the state per second).
///
/// # Panics
/// If `x` does not have the model's state dimension.
pub fn derivative(model: ModelKind, p: &ParamsA, env: &Env, x: &[f64], u: &[f64; 4]) -> Vec<f64> {
    fn of<const N: usize, M: McModel<N>>(
        p: &ParamsA,
        env: &Env,
        x: &[f64],
        u: &[f64; 4],
    ) -> Vec<f64> {
        let x = SVector::<f64, N>::from_column_slice(x);
        M::derivative(&x, &Vector4::from(*u), &M::make(p), env)
            .as_slice()
            .to_vec()
    }
    assert_eq!(
        x.len(),
        model.state_dim(),
        "state of model {}",
        model.name()
    );
    match model {
        ModelKind::Q => of::<13, ModelQ>(p, env, x, u),
        ModelKind::B => of::<12, ModelB>(p, env, x, u),
        ModelKind::A => of::<12, ModelA>(p, env, x, u),
    }
}

/// Writes drone `j`'s raw values of sample `k` ([`crate::mc::record`]) into `out`: twin of
/// `LaneGroup::record_row` and `record_row` in mc.wgsl.
#[allow(
    clippy::too_many_arguments,
    reason = "one row's parts, as the kernel takes them"
)]
fn record_row<const N: usize>(
    out: &BlockOut,
    k: u32,
    j: usize,
    x: &SVector<f64, N>,
    w_cmd: &Vector4<f64>,
    w_act: &Vector4<f64>,
    p_ref: &Vector3<f64>,
    env: &Env,
    status: Status,
) {
    use crate::mc::record::{
        RAW_ACT, RAW_CMD, RAW_FORCE, RAW_KQ, RAW_KT, RAW_SETPOINT, RAW_STATUS, RAW_TORQUE, RAW_WIND,
    };
    // SAFETY: recorded drone `j` is simulated by this call alone.
    unsafe {
        for (c, v) in x.iter().enumerate() {
            out.put(k, c, j, *v as f32);
        }
        for r in 0..4 {
            out.put(k, N + RAW_CMD + r, j, w_cmd[r] as f32);
            out.put(k, N + RAW_ACT + r, j, w_act[r] as f32);
        }
        for c in 0..3 {
            out.put(k, N + RAW_SETPOINT + c, j, p_ref[c] as f32);
        }
        out.put(k, N + RAW_STATUS, j, status.code() as f32);
        for c in 0..3 {
            out.put(k, N + RAW_WIND + c, j, env.wind[c] as f32);
            out.put(k, N + RAW_FORCE + c, j, env.force[c] as f32);
            out.put(k, N + RAW_TORQUE + c, j, env.torque[c] as f32);
        }
        for r in 0..4 {
            out.put(k, N + RAW_KT + r, j, env.kt[r] as f32);
            out.put(k, N + RAW_KQ + r, j, env.kq[r] as f32);
        }
    }
}

/// One drone in flight on its own clock: everything the step loop carries from one step to the
/// next, so that a run can stop at any step and go on (the stepping API advances it one control
/// period per call).
pub(crate) struct RefDrone<const N: usize> {
    d: DroneSetup,
    x: SVector<f64, N>,
    /// The law's state ([`crate::laws::Law::STATE`]), or the built-in loops' of caller actions.
    law_st: [f64; LAW_STATE],
    /// First fault step of the episode ([`crate::laws::Tick::fault_step`]).
    fault_step: u32,
    /// The environment stage's gust and impulse.
    air: environment::reference::State,
    w_cmd: Vector4<f64>,
    w_act: Vector4<f64>,
    wp: usize,
    p_ref: Vector3<f64>,
    status: Status,
    event_step: u32,
    /// Still flying.
    active: bool,
    /// The check stage's metrics.
    metrics: check::reference::Metrics,
    /// The environment of the last step simulated, recorded again after an event.
    env: Env,
    /// Next physics step of the drone's episode.
    s: u32,
}

impl<const N: usize> RefDrone<N> {
    fn new<M: McModel<N>>(plan: &Plan, d: DroneSetup) -> Self {
        let x = SVector::<f64, N>::from_iterator(d.initial_state(plan.model));
        RefDrone {
            law_st: [0.0; LAW_STATE],
            fault_step: d.failure.step.min(d.loss.step).min(d.stuck.step),
            air: environment::reference::State::new(),
            w_cmd: Vector4::zeros(),
            w_act: Vector4::zeros(),
            wp: 0,
            p_ref: M::position(&x),
            status: Status::Active,
            event_step: plan.steps,
            active: true,
            metrics: check::reference::Metrics {
                sum_sq: 0.0,
                max_e2: 0.0,
                min_cos: M::cos_tilt(&x),
            },
            env: Env::still(),
            s: 0,
            x,
            d,
        }
    }

    /// Advances the drone to step `until` of its episode (or its event), commands from `acts`
    /// (`act` the caller's action of the ticks on the way); with `rec = (block, j)` writes the
    /// samples on the way as recorded drone `j`.
    fn advance<M: McModel<N>>(
        &mut self,
        plan: &Plan,
        until: u32,
        acts: ActionKind,
        act: Option<&[f64; ACTION_WIDTH]>,
        rec: Option<(&BlockOut, usize)>,
    ) {
        let every = plan.record.as_ref().map_or(0, |r| r.every);
        let d = &self.d;
        while self.active && self.s < until {
            let s = self.s;
            if s.is_multiple_of(plan.per) {
                let tick = s / plan.per;
                environment::reference::environment_tick(plan, d, &mut self.air, s, tick);
                // The task's setpoint: what the outcome checks measure, whoever commands.
                let (v_ref, a_ref) = tick::reference::setpoint::<N, M>(
                    plan,
                    s,
                    &self.x,
                    &mut self.wp,
                    &mut self.p_ref,
                );
                let cmd = match acts {
                    ActionKind::Builtin => {
                        let tick = crate::laws::Tick {
                            p_ref: self.p_ref,
                            v_ref,
                            a_ref,
                            yaw: plan.task.as_ref().map_or(0.0, |t| t.yaw),
                            h: plan.h,
                            step: s,
                            fault_step: self.fault_step,
                            detect_step: self.d.detection_step,
                            failed_rotor: self.d.failure.rotor,
                        };
                        let plant = Plant::<N, M> {
                            x: &self.x,
                            vehicle: &plan.nominal,
                            w_min: plan.w_min,
                            w_max: plan.w_max,
                            model: core::marker::PhantomData,
                        };
                        plan.law.reference(&tick, &mut self.law_st, &plant)
                    }
                    kind => {
                        let a = act.expect("actions for a caller-driven drone");
                        let mut ctrl = loops_state(&self.law_st);
                        let (vehicle, gains) = plan.control();
                        let cv = M::view(&self.x);
                        let rate_loop = |w_sp: &Vector3<f64>, st: &mut ControlState| {
                            rate_loop(w_sp, &cv.w, &vehicle, &gains, st, plan.h)
                        };
                        let target = Vector3::new(a[0], a[1], a[2]);
                        let cmd = match kind {
                            ActionKind::Motors => {
                                Vector4::from(*a).map(|u| u.clamp(plan.w_min, plan.w_max))
                            }
                            ActionKind::ThrustRates => {
                                let rates = Vector3::new(a[1], a[2], a[3]);
                                let w_sp = rate_setpoint(&rates, &gains);
                                let tau = rate_loop(&w_sp, &mut ctrl);
                                M::mix(a[0], &tau, &vehicle)
                            }
                            ActionKind::Velocity | ActionKind::Position => {
                                let v_sp = if kind == ActionKind::Position {
                                    position_loop(&cv.p, &target, &gains)
                                } else {
                                    velocity_setpoint(&target, &gains)
                                };
                                let (thrust, w_sp) = attitude_loop(
                                    &v_sp, &cv.v, &cv.r, a[3], &vehicle, &gains, &mut ctrl, plan.h,
                                );
                                let tau = rate_loop(&w_sp, &mut ctrl);
                                M::mix(thrust, &tau, &vehicle)
                            }
                            ActionKind::Builtin => unreachable!("matched above"),
                        };
                        store_loops_state(&ctrl, &mut self.law_st);
                        cmd
                    }
                };
                self.w_cmd = cmd;
                if s == 0 {
                    self.w_act = self.w_cmd;
                }
            }
            let (kt, kq) = actuate::reference::actuate(plan, d, s, &self.w_cmd, &mut self.w_act);
            self.env = environment::reference::environment(plan, &self.air, kt, kq, s);
            if let Some((out, j)) = rec
                && s.is_multiple_of(every)
            {
                record_row(
                    out,
                    s / every,
                    j,
                    &self.x,
                    &self.w_cmd,
                    &self.w_act,
                    &self.p_ref,
                    &self.env,
                    self.status,
                );
            }
            self.s = s + 1;
            let nx = integrator::reference::step::<N, M>(
                plan.integrator,
                &self.x,
                &self.w_act,
                &M::make(&d.params),
                &self.env,
                plan.dt,
            );
            let event = check::reference::check::<N, M>(
                plan,
                &mut self.x,
                nx,
                &self.p_ref,
                &mut self.metrics,
            );
            if let Some(ev) = event {
                self.status = ev;
                self.event_step = s + 1;
                self.active = false;
                break;
            }
        }
        if self.active && self.s >= plan.steps {
            // The episode has flown the scenario's whole duration.
            self.active = false;
            self.status = Status::Success;
        }
    }

    fn outcome(&self) -> DroneOutcome {
        DroneOutcome {
            index: self.d.index,
            // Still flying (the stepping API's episode so far): a success so far.
            status: match self.status {
                Status::Active => Status::Success,
                s => s,
            },
            event_step: self.event_step,
            sum_sq_error: self.metrics.sum_sq,
            max_error: self.metrics.max_e2.sqrt(),
            min_cos_tilt: self.metrics.min_cos,
            state: self.x.as_slice().to_vec(),
        }
    }
}

/// Simulates one drone; with `rec = (block, j)`, writes every sample as recorded drone `j`.
fn drone<const N: usize, M: McModel<N>>(
    plan: &Plan,
    d: &DroneSetup,
    rec: Option<(&BlockOut, usize)>,
) -> DroneOutcome {
    let (every, samples) = plan
        .record
        .as_ref()
        .map_or((0, 0), |r| (r.every, r.samples));
    let mut r = RefDrone::<N>::new::<M>(plan, d.clone());
    r.advance::<M>(plan, plan.steps, ActionKind::Builtin, None, rec);
    if let Some((out, j)) = rec {
        // After an event the drone keeps its state, commands, setpoint and the environment of
        // its last step.
        for k in r.event_step.div_ceil(every)..samples {
            record_row(
                out, k, j, &r.x, &r.w_cmd, &r.w_act, &r.p_ref, &r.env, r.status,
            );
        }
    }
    r.outcome()
}

/// The reference engine held between calls of the stepping API: every drone on its own clock,
/// advanced one control period per call in parallel.
struct Resident<const N: usize, M> {
    plan: Plan,
    acts: ActionKind,
    drones: Vec<RefDrone<N>>,
    model: core::marker::PhantomData<M>,
}

impl<const N: usize> RefDrone<N> {
    fn write_state(&self, x: &mut [f32], status: &mut u32, steps: &mut u32) {
        for (o, v) in x.iter_mut().zip(self.x.iter()) {
            *o = *v as f32;
        }
        *status = self.status.code();
        *steps = if self.active { self.s } else { self.event_step };
    }
}

impl<const N: usize, M: McModel<N> + Send + Sync> crate::mc::SimCore for Resident<N, M> {
    fn step(&mut self, actions: &[f32], out: &mut crate::mc::SimBuffers) -> Result<()> {
        let (plan, acts) = (&self.plan, self.acts);
        self.drones
            .par_iter_mut()
            .zip(out.state.par_chunks_mut(N))
            .zip(out.status.par_iter_mut())
            .zip(out.steps.par_iter_mut())
            .enumerate()
            .for_each(|(i, (((d, x), st), sp))| {
                let a: Option<[f64; ACTION_WIDTH]> = (acts != ActionKind::Builtin)
                    .then(|| core::array::from_fn(|k| actions[i * ACTION_WIDTH + k] as f64));
                let until = d.s.saturating_add(plan.per);
                d.advance::<M>(plan, until, acts, a.as_ref(), None);
                d.write_state(x, st, sp);
            });
        Ok(())
    }

    fn reset(
        &mut self,
        drones: &[(usize, DroneSetup)],
        out: &mut crate::mc::SimBuffers,
    ) -> Result<()> {
        for (i, setup) in drones {
            let d = RefDrone::<N>::new::<M>(&self.plan, setup.clone());
            d.write_state(
                &mut out.state[i * N..(i + 1) * N],
                &mut out.status[*i],
                &mut out.steps[*i],
            );
            self.drones[*i] = d;
        }
        Ok(())
    }

    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        Ok(self.drones.iter().map(|d| d.outcome()).collect())
    }
}

fn resident_with<const N: usize, M: McModel<N> + Send + Sync + 'static>(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    let mut plan = plan.clone();
    plan.record = None;
    let drones: Vec<RefDrone<N>> = setups
        .into_iter()
        .map(|d| RefDrone::<N>::new::<M>(&plan, d))
        .collect();
    for (i, d) in drones.iter().enumerate() {
        d.write_state(
            &mut out.state[i * N..(i + 1) * N],
            &mut out.status[i],
            &mut out.steps[i],
        );
    }
    Ok(Box::new(Resident::<N, M> {
        plan,
        acts,
        drones,
        model: core::marker::PhantomData,
    }))
}

/// Host memory [B] of one resident drone of the stepping API.
pub(crate) fn resident_bytes_per_drone(plan: &Plan) -> u64 {
    match plan.model {
        ModelKind::Q => std::mem::size_of::<RefDrone<13>>() as u64,
        _ => std::mem::size_of::<RefDrone<12>>() as u64,
    }
}

/// The reference engine for the stepping API: the drones `setups` (in order) held resident,
/// commands from `acts`; their initial states written into `out`.
pub(crate) fn resident(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    match plan.model {
        ModelKind::Q => resident_with::<13, ModelQ>(plan, acts, setups, out),
        ModelKind::B => resident_with::<12, ModelB>(plan, acts, setups, out),
        ModelKind::A => resident_with::<12, ModelA>(plan, acts, setups, out),
    }
}

/// Simulates one drone from its draws.
pub fn simulate_drone(plan: &Plan, d: &DroneSetup) -> DroneOutcome {
    simulate_recorded(plan, d, None)
}

/// Simulates one drone, recording it as drone `j` of `block` when given.
fn simulate_recorded(plan: &Plan, d: &DroneSetup, rec: Option<(&BlockOut, usize)>) -> DroneOutcome {
    match plan.model {
        ModelKind::Q => drone::<13, ModelQ>(plan, d, rec),
        ModelKind::B => drone::<12, ModelB>(plan, d, rec),
        ModelKind::A => drone::<12, ModelA>(plan, d, rec),
    }
}

/// Most bytes of raw values the reference engine holds: it simulates each drone to the end, so
/// the whole recording sits in memory before it is handed over as one block.
const MAX_RECORDING_BYTES: usize = 1 << 30;

/// Simulates drones `range` (global indices), in parallel, in index order; with `sink`, the
/// recorded drones' rows go to it as one block of every sample.
pub fn run(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    let recorded = if sink.is_some() {
        plan.recorded_in(range.clone())
    } else {
        Vec::new()
    };
    let (raw, samples) = (
        crate::mc::record::raw_width(plan.model),
        plan.record.as_ref().map_or(0, |r| r.samples),
    );
    let bytes = recorded.len().saturating_mul(samples as usize * raw * 4);
    if bytes > MAX_RECORDING_BYTES {
        return Err(Error::BatchTooLarge {
            requested: recorded.len() as u64,
            reason: format!(
                "the reference engine holds the whole recording in memory ({} MiB > {} MiB); record with the cpu or gpu engine, fewer drones or a larger record.every",
                bytes >> 20,
                MAX_RECORDING_BYTES >> 20
            ),
        });
    }
    let mut data = vec![0f32; bytes / 4];
    let done = AtomicU64::new(0);
    let out = {
        let block = BlockOut::new(&mut data, recorded.len(), raw, 0);
        range
            .into_par_iter()
            .map(|i| {
                let rec = recorded.binary_search(&i).ok().map(|j| (&block, j));
                let o = simulate_recorded(plan, &plan.setup(i)?, rec);
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_multiple_of(256) {
                    progress(n);
                }
                Ok(o)
            })
            .collect::<Result<Vec<_>>>()?
    };
    if let Some(sink) = sink {
        sink(crate::mc::record::RawBlock {
            first: 0,
            samples,
            data,
        })?;
    }
    Ok(out)
}

/// The plain plan on the f64 engine ([`crate::backend::Backend::step`]): every active drone of
/// `batch` advanced by `steps` steps of `cfg` with its own state, parameters and input held, in
/// still air, no controller. Checks after each step: non-finite ([`Status::Diverged`], the
/// drone keeps its last finite state) and, for the Euler-angle models, `|theta|` at the guard
/// ([`Status::PitchGuard`], the drone keeps that state). Event steps count from the batch's
/// step count.
pub(crate) fn held(
    batch: &mut crate::batch::Batch<f64>,
    cfg: &crate::batch::StepConfig,
    steps: u32,
) {
    match batch.model() {
        ModelKind::Q => held_as::<13, ModelQ>(batch, cfg, steps),
        ModelKind::B => held_as::<12, ModelB>(batch, cfg, steps),
        ModelKind::A => held_as::<12, ModelA>(batch, cfg, steps),
    }
}

/// `xdot` of every drone of `batch` in still air, SoA (`c * len + i`).
pub(crate) fn held_derivatives(batch: &crate::batch::Batch<f64>) -> Vec<f64> {
    match batch.model() {
        ModelKind::Q => held_derivatives_as::<13, ModelQ>(batch),
        ModelKind::B => held_derivatives_as::<12, ModelB>(batch),
        ModelKind::A => held_derivatives_as::<12, ModelA>(batch),
    }
}

/// Drone `i`'s state, input and parameters from the batch's columns.
fn held_drone<const N: usize, M: Reference<N>>(
    cols: &crate::batch::BatchColumns<'_, f64>,
    len: usize,
    pd: usize,
    i: usize,
) -> (SVector<f64, N>, Vector4<f64>, M::Params) {
    let x = SVector::<f64, N>::from_fn(|c, _| cols.state[c * len + i]);
    let u = Vector4::from_fn(|c, _| cols.input[c * len + i]);
    let pv: Vec<f64> = (0..pd).map(|k| cols.params[k * len + i]).collect();
    (x, u, M::params(&pv))
}

fn held_derivatives_as<const N: usize, M: McModel<N>>(
    batch: &crate::batch::Batch<f64>,
) -> Vec<f64> {
    let len = batch.len();
    let cols = batch.columns();
    let pd = batch.model().param_dim();
    let per: Vec<SVector<f64, N>> = (0..len)
        .into_par_iter()
        .map(|i| {
            let (x, u, p) = held_drone::<N, M>(&cols, len, pd, i);
            M::derivative(&x, &u, &p, &Env::still())
        })
        .collect();
    let mut out = vec![0.0; N * len];
    for (i, d) in per.iter().enumerate() {
        for c in 0..N {
            out[c * len + i] = d[c];
        }
    }
    out
}

fn held_as<const N: usize, M: McModel<N>>(
    batch: &mut crate::batch::Batch<f64>,
    cfg: &crate::batch::StepConfig,
    steps: u32,
) {
    let len = batch.len();
    let model = batch.model();
    let pd = model.param_dim();
    let pitch = model.pitch_index();
    let base = batch.steps() as u32;
    let still = Env::still();
    let cols = batch.columns();
    let runs: Vec<(SVector<f64, N>, u32, u32)> = (0..len)
        .into_par_iter()
        .map(|i| {
            let (mut x, u, p) = held_drone::<N, M>(&cols, len, pd, i);
            let (mut st, mut ev) = (cols.status[i], cols.event_step[i]);
            if st != Status::Active.code() {
                return (x, st, ev);
            }
            for s in 0..steps {
                let nx =
                    integrator::reference::step::<N, M>(cfg.integrator, &x, &u, &p, &still, cfg.dt);
                if !nx.iter().all(|v| v.is_finite()) {
                    (st, ev) = (Status::Diverged.code(), base + s + 1);
                    break;
                }
                x = nx;
                if let Some(t) = pitch
                    && x[t].abs() >= cfg.pitch_limit
                {
                    (st, ev) = (Status::PitchGuard.code(), base + s + 1);
                    break;
                }
            }
            (x, st, ev)
        })
        .collect();
    let cols = batch.columns_mut();
    for (i, (x, st, ev)) in runs.into_iter().enumerate() {
        for c in 0..N {
            cols.state[c * len + i] = x[c];
        }
        cols.status[i] = st;
        cols.event_step[i] = ev;
    }
}

#[cfg(test)]
mod description_tests {
    //! The engine's models against their descriptions (`src/model/description.rs`): the NED
    //! copies the record writers take instead of the view, the altitude of the ground check,
    //! and the mixer of the rotor layout.
    use super::*;
    use crate::model::description::{Axis, Mixer, StateParts};

    fn check<const N: usize, M: McModel<N>>(model: ModelKind) {
        let d = model.description();
        assert_eq!(
            N,
            model.state_dim(),
            "model {model}: the engine's state length"
        );
        let veh = ControlVehicle {
            params: ParamsA::f450(),
            w_min: 0.0,
            w_max: 1e4,
        };
        for i in 0..200 {
            let r = |c: u32, h: f64| crate::rng::uniform_in(5, i, 0, c, -h, h);
            let parts = StateParts {
                position: [r(0, 20.0), r(1, 20.0), r(2, 20.0)],
                velocity: [r(3, 5.0), r(4, 5.0), r(5, 5.0)],
                euler: (r(6, 3.0), r(7, 1.2), r(8, 3.0)),
                rates: [r(9, 4.0), r(10, 4.0), r(11, 4.0)],
            };
            let x = (d.compose)(&parts);
            let xs = SVector::<f64, N>::from_column_slice(&x);
            let v = M::view(&xs);
            let read = |a: [Axis; 3]| Vector3::from(a.map(|a| a.read(&x)));
            assert_eq!(v.p, read(d.ned.position), "model {model}: view position");
            assert_eq!(M::position(&xs), v.p, "model {model}: position");
            assert_eq!(v.v, read(d.ned.velocity), "model {model}: view velocity");
            if let Some(w) = d.ned.body_rates {
                assert_eq!(v.w, read(w), "model {model}: view body rates");
            }
            assert_eq!(
                M::altitude(&xs),
                d.altitude.read(&x),
                "model {model}: altitude"
            );
            let thrust = 10.0 + r(12, 5.0);
            let tau = Vector3::new(r(13, 0.5), r(14, 0.5), r(15, 0.1));
            let want = match d.mixer {
                Mixer::Plus => mix(thrust, &tau, &veh),
                Mixer::X => mix_x(thrust, &tau, &veh),
            };
            assert_eq!(M::mix(thrust, &tau, &veh), want, "model {model}: mixer");
        }
    }

    #[test]
    fn engine_models_match_their_descriptions() {
        check::<12, ModelA>(ModelKind::A);
        check::<12, ModelB>(ModelKind::B);
        check::<13, ModelQ>(ModelKind::Q);
    }
}
