//! The reference engine's step loop: one drone on its own clock ([`RefDrone`]), the stages of
//! a step in order, and the rows it records.

use super::{McModel, Plant};
use crate::control::reference::{
    ControlState, attitude_loop, position_loop, rate_loop, rate_setpoint, velocity_setpoint,
};
use crate::integrator;
use crate::laws::LAW_STATE;
use crate::laws::pid::{loops_state, store_loops_state};
use crate::mc::record::BlockOut;
use crate::mc::{ACTION_WIDTH, ActionKind, DroneOutcome, DroneSetup, Plan, Status};
use crate::model::a::reference::Env;
use crate::stage::{actuate, check, environment, tick};
use nalgebra::{SVector, Vector3, Vector4};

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
    pub(super) s: u32,
}

impl<const N: usize> RefDrone<N> {
    pub(super) fn new<M: McModel<N>>(plan: &Plan, d: DroneSetup) -> Self {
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
    pub(super) fn advance<M: McModel<N>>(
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

    pub(super) fn outcome(&self) -> DroneOutcome {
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

    pub(super) fn write_state(&self, x: &mut [f32], status: &mut u32, steps: &mut u32) {
        for (o, v) in x.iter_mut().zip(self.x.iter()) {
            *o = *v as f32;
        }
        *status = self.status.code();
        *steps = if self.active { self.s } else { self.event_step };
    }
}

/// Simulates one drone; with `rec = (block, j)`, writes every sample as recorded drone `j`.
pub(super) fn drone<const N: usize, M: McModel<N>>(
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
