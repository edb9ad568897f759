//! f32 twin of the Monte Carlo engine over SIMD lanes ([`crate::lane::Lane`]): one lane group of
//! drones is simulated from the first step to the last in registers, rayon spreads the groups
//! over the cores. Same steps, names and order of operations as [`super::reference`];
//! `shaders/mc.wgsl` transcribes it.

use crate::batch::{Batch, StepConfig};
use crate::control::twin::{
    ControlParams, attitude_loop, mix, mix_x, position_loop, rate_loop, rate_setpoint,
    rotation_from_quaternion, velocity_setpoint,
};
use crate::error::Result;
use crate::integrator::Integrator;
use crate::integrator::twin::{Euler, Rk4, Scheme, SemiImplicitEuler};
use crate::lane::{Lane, sin_cos};
use crate::laws::pid::{load_twin, store_twin};
use crate::laws::{LAW_STATE, LawTwin, TwinPlant, TwinTick};
use crate::mc::record::{RAW_CMD, RAW_EXTRA};
use crate::mc::{ACTION_WIDTH, ActionKind, DroneOutcome, DroneSetup, NEVER, Plan, Status};
use crate::model::ModelKind;
use crate::model::Still;
use crate::model::Twin;
use crate::model::a::ModelA;
use crate::model::a::twin::Env;
use crate::model::b::ModelB;
use crate::model::q::ModelQ;
use crate::rng;
use crate::stage::{actuate, check, environment, tick};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Wide lane type of the CPU engine: 16 drones per instruction on AVX-512, 8 elsewhere
/// (where `wide::f32x16` would be emulated with two or four narrower registers).
#[cfg(target_feature = "avx512f")]
pub(crate) type Wide = wide::f32x16;
#[cfg(not(target_feature = "avx512f"))]
pub(crate) type Wide = wide::f32x8;

/// The one model x integrator dispatch of the CPU engine: `$f::<N, M, S>(args...)` with the
/// state length `N`, model `M` and scheme `S` of `($model, $integrator)`. Studies, the stepping
/// API and the plain plan all enter through it.
macro_rules! dispatch {
    ($model:expr, $integrator:expr, $f:ident ( $($arg:expr),* $(,)? )) => {
        match ($model, $integrator) {
            (ModelKind::Q, Integrator::Rk4) => $f::<13, ModelQ, Rk4>($($arg),*),
            (ModelKind::Q, Integrator::Euler) => $f::<13, ModelQ, Euler>($($arg),*),
            (ModelKind::Q, Integrator::SemiImplicitEuler) => {
                $f::<13, ModelQ, SemiImplicitEuler>($($arg),*)
            }
            (ModelKind::B, Integrator::Rk4) => $f::<12, ModelB, Rk4>($($arg),*),
            (ModelKind::B, Integrator::Euler) => $f::<12, ModelB, Euler>($($arg),*),
            (ModelKind::B, Integrator::SemiImplicitEuler) => {
                $f::<12, ModelB, SemiImplicitEuler>($($arg),*)
            }
            (ModelKind::A, Integrator::Rk4) => $f::<12, ModelA, Rk4>($($arg),*),
            (ModelKind::A, Integrator::Euler) => $f::<12, ModelA, Euler>($($arg),*),
            (ModelKind::A, Integrator::SemiImplicitEuler) => {
                $f::<12, ModelA, SemiImplicitEuler>($($arg),*)
            }
        }
    };
}

type V3<R> = [R; 3];

/// The environment of one step: rotor factors and the wind on the airspeed.
#[derive(Clone, Copy, Debug)]
pub struct McEnv<R> {
    /// Thrust factor per rotor.
    pub kt: [R; 4],
    /// Torque factor per rotor.
    pub kq: [R; 4],
    /// Wind plus gust [m/s].
    pub wind: V3<R>,
    /// External force, inertial frame [N].
    pub force: V3<R>,
    /// External torque, body frame [N m].
    pub torque: V3<R>,
}

impl<R: Lane> Env<R> for McEnv<R> {
    #[inline(always)]
    fn rotors(&self, f: [R; 4], t: [R; 4]) -> ([R; 4], [R; 4]) {
        (
            core::array::from_fn(|k| f[k] * self.kt[k]),
            core::array::from_fn(|k| t[k] * self.kq[k]),
        )
    }
    #[inline(always)]
    fn torque(&self, tau: [R; 3]) -> [R; 3] {
        [
            tau[0] + self.torque[0],
            tau[1] + self.torque[1],
            tau[2] + self.torque[2],
        ]
    }
    #[inline(always)]
    fn airspeed(&self, v: [R; 3]) -> [R; 3] {
        [
            v[0] - self.wind[0],
            v[1] - self.wind[1],
            v[2] - self.wind[2],
        ]
    }
    #[inline(always)]
    fn accel(&self, a: [R; 3], inv_m: R) -> [R; 3] {
        [
            a[0] + self.force[0] * inv_m,
            a[1] + self.force[1] * inv_m,
            a[2] + self.force[2] * inv_m,
        ]
    }
}

/// What the controller sees of a state, in model A's frames: NED position [m] and velocity
/// [m/s], the body (FRD) -> NED rotation as columns `[b1, b2, b3]`, FRD body rates [rad/s].
pub struct CtrlView<R> {
    /// Position [m].
    pub p: V3<R>,
    /// Velocity [m/s].
    pub v: V3<R>,
    /// Rotation columns.
    pub r: [V3<R>; 3],
    /// Body rates [rad/s].
    pub w: V3<R>,
}

/// A model as the engine needs it besides its derivative: twin of `McModel` in
/// [`super::reference`].
pub trait McTwin<const N: usize>: Twin<N> {
    /// The model's parameter columns of a drone's vehicle (model B converts model A's).
    fn columns(p: &crate::params::ParamsA) -> Vec<f64>;
    /// The controller's view of `x`.
    fn view<R: Lane>(x: &[R; N]) -> CtrlView<R>;
    /// NED position [m] (the controller's `p`, without the rest of the view).
    fn position<R: Lane>(x: &[R; N]) -> V3<R>;
    /// Altitude [m].
    fn altitude<R: Lane>(x: &[R; N]) -> R;
    /// Cosine of the tilt.
    fn cos_tilt<R: Lane>(x: &[R; N]) -> R;
    /// Actuator commands from the controller's thrust [N] and FRD torque [N m].
    fn mix<R: Lane>(thrust: R, tau: V3<R>, c: &ControlParams<R>) -> [R; 4];
}

impl<R: Lane> McEnv<R> {
    /// Nominal rotors in still air.
    pub fn still() -> Self {
        McEnv {
            kt: [R::splat(1.0); 4],
            kq: [R::splat(1.0); 4],
            wind: [R::splat(0.0); 3],
            force: [R::splat(0.0); 3],
            torque: [R::splat(0.0); 3],
        }
    }
}

/// Columns `[b1, b2, b3]` of `Rz(psi) Ry(theta) Rx(phi)`.
#[inline(always)]
pub fn rotation_from_euler<R: Lane>(phi: R, theta: R, psi: R) -> [V3<R>; 3] {
    let (sph, cph) = sin_cos(phi);
    let (sth, cth) = sin_cos(theta);
    let (sps, cps) = sin_cos(psi);
    [
        [cth * cps, cth * sps, -sth],
        [
            sph * sth * cps - cph * sps,
            sph * sth * sps + cph * cps,
            sph * cth,
        ],
        [
            cph * sth * cps + sph * sps,
            cph * sth * sps - sph * cps,
            cph * cth,
        ],
    ]
}

impl McTwin<12> for ModelA {
    fn columns(p: &crate::params::ParamsA) -> Vec<f64> {
        p.to_array().to_vec()
    }
    #[inline(always)]
    fn view<R: Lane>(x: &[R; 12]) -> CtrlView<R> {
        CtrlView {
            p: [x[0], x[1], x[2]],
            v: [x[3], x[4], x[5]],
            r: rotation_from_euler(x[6], x[7], x[8]),
            w: [x[9], x[10], x[11]],
        }
    }
    #[inline(always)]
    fn position<R: Lane>(x: &[R; 12]) -> V3<R> {
        [x[0], x[1], x[2]]
    }
    #[inline(always)]
    fn altitude<R: Lane>(x: &[R; 12]) -> R {
        -x[2]
    }
    #[inline(always)]
    fn cos_tilt<R: Lane>(x: &[R; 12]) -> R {
        let (_, cph) = sin_cos(x[6]);
        let (_, cth) = sin_cos(x[7]);
        cph * cth
    }
    #[inline(always)]
    fn mix<R: Lane>(thrust: R, tau: V3<R>, c: &ControlParams<R>) -> [R; 4] {
        mix(thrust, tau, c)
    }
}

impl McTwin<13> for ModelQ {
    fn columns(p: &crate::params::ParamsA) -> Vec<f64> {
        <ModelA as McTwin<12>>::columns(p)
    }
    #[inline(always)]
    fn view<R: Lane>(x: &[R; 13]) -> CtrlView<R> {
        CtrlView {
            p: [x[0], x[1], x[2]],
            v: [x[3], x[4], x[5]],
            r: rotation_from_quaternion([x[6], x[7], x[8], x[9]]),
            w: [x[10], x[11], x[12]],
        }
    }
    #[inline(always)]
    fn position<R: Lane>(x: &[R; 13]) -> V3<R> {
        [x[0], x[1], x[2]]
    }
    #[inline(always)]
    fn altitude<R: Lane>(x: &[R; 13]) -> R {
        -x[2]
    }
    #[inline(always)]
    fn cos_tilt<R: Lane>(x: &[R; 13]) -> R {
        R::splat(1.0) - R::splat(2.0) * (x[6] * x[6] + x[7] * x[7])
    }
    #[inline(always)]
    fn mix<R: Lane>(thrust: R, tau: V3<R>, c: &ControlParams<R>) -> [R; 4] {
        mix(thrust, tau, c)
    }
}

impl McTwin<12> for ModelB {
    fn columns(p: &crate::params::ParamsA) -> Vec<f64> {
        p.to_b().to_array().to_vec()
    }
    /// Twin of the reference's view: Z up / FLU to NED / FRD.
    #[inline(always)]
    fn view<R: Lane>(x: &[R; 12]) -> CtrlView<R> {
        let (sth, cth) = sin_cos(x[4]);
        let (sph, cph) = sin_cos(x[5]);
        let (psid, thd, phid) = (x[9], x[10], x[11]);
        let w = [
            -sth * psid + phid,
            cth * sph * psid + cph * thd,
            cth * cph * psid - sph * thd,
        ];
        CtrlView {
            p: [x[0], -x[1], -x[2]],
            v: [x[6], -x[7], -x[8]],
            r: rotation_from_euler(x[5], -x[4], -x[3]),
            w: [w[0], -w[1], -w[2]],
        }
    }
    #[inline(always)]
    fn position<R: Lane>(x: &[R; 12]) -> V3<R> {
        [x[0], -x[1], -x[2]]
    }
    #[inline(always)]
    fn altitude<R: Lane>(x: &[R; 12]) -> R {
        x[2]
    }
    #[inline(always)]
    fn cos_tilt<R: Lane>(x: &[R; 12]) -> R {
        let (_, cth) = sin_cos(x[4]);
        let (_, cph) = sin_cos(x[5]);
        cph * cth
    }
    #[inline(always)]
    fn mix<R: Lane>(thrust: R, tau: V3<R>, c: &ControlParams<R>) -> [R; 4] {
        mix_x(thrust, tau, c)
    }
}

pub(crate) const W: usize = Wide::WIDTH;

fn zero_f() -> Wide {
    Wide::splat(0.0)
}

/// Integer lanes as wide as [`Wide`], for the in-kernel RNG.
#[cfg(target_feature = "avx512f")]
pub(crate) type WideU = wide::u32x16;
#[cfg(target_feature = "avx512f")]
type WideI = wide::i32x16;
#[cfg(not(target_feature = "avx512f"))]
pub(crate) type WideU = wide::u32x8;
#[cfg(not(target_feature = "avx512f"))]
type WideI = wide::i32x8;

/// [`rng::pcg_hash`] on every lane.
#[inline(always)]
pub(crate) fn pcg_hash_lanes(x: WideU) -> WideU {
    let state = x * WideU::splat(747_796_405) + WideU::splat(2_891_336_453);
    let word = ((state >> ((state >> 28) + WideU::splat(4))) ^ state) * WideU::splat(277_803_737);
    (word >> 22) ^ word
}

/// [`rng::normal_keyed_f32`] on every lane: the counter is the same for every drone of the
/// group, so its hash is computed once.
#[inline(always)]
pub(crate) fn normal_lanes(keys: WideU, c: u32) -> Wide {
    normal_hashed(
        keys,
        WideU::splat(rng::pcg_hash(c.wrapping_mul(2))),
        WideU::splat(rng::pcg_hash(c.wrapping_mul(2).wrapping_add(1))),
    )
}

/// [`rng::normal_keyed_f32`] on every lane with its own counter `c[l]`.
#[inline(always)]
pub(crate) fn normal_lanes_each(keys: WideU, c: [u32; W]) -> Wide {
    normal_hashed(
        keys,
        WideU::new(c.map(|c| rng::pcg_hash(c.wrapping_mul(2)))),
        WideU::new(c.map(|c| rng::pcg_hash(c.wrapping_mul(2).wrapping_add(1)))),
    )
}

/// The normal of the hashed counters `h0`, `h1` (`pcg_hash(2 c)`, `pcg_hash(2 c + 1)`).
#[inline(always)]
fn normal_hashed(keys: WideU, h0: WideU, h1: WideU) -> Wide {
    let d0 = pcg_hash_lanes(keys ^ h0);
    let d1 = pcg_hash_lanes(keys ^ h1);
    let m = WideU::splat(0xffff);
    let s = (d0 & m) + (d0 >> 16) + (d1 & m) + (d1 >> 16);
    // s < 2^18: exact as i32 and as f32.
    let sf = bytemuck::cast::<WideU, WideI>(s).round_float();
    (sf * Wide::splat(1.0 / 65536.0) - Wide::splat(2.0)) * Wide::splat(rng::SQRT_3 as f32)
}

/// One lane value from per-lane f32 values.
#[inline(always)]
pub(crate) fn gather(f: impl Fn(usize) -> f32) -> Wide {
    let a: [f32; W] = core::array::from_fn(f);
    Wide::load(&a)
}

#[inline(always)]
pub(crate) fn lanes(v: Wide) -> [f32; W] {
    let mut a = [0.0; W];
    v.store(&mut a);
    a
}

/// The constants of a run's control ticks, built once: the built-in loops' (caller actions, and
/// the mixers of every law) and the law's own.
pub(crate) struct Controls {
    loops: ControlParams<Wide>,
    law: LawTwin<Wide>,
    /// The impulse quantile tables in f32 (force, torque), the same for every drone: here
    /// rather than in each lane group, whose bytes come from memory once per call of the
    /// stepping API.
    imp_q: Option<(
        [f32; crate::mc::IMPULSE_TABLE + 1],
        [f32; crate::mc::IMPULSE_TABLE + 1],
    )>,
}

impl Controls {
    pub(crate) fn new(plan: &Plan) -> Self {
        let (vehicle, gains) = plan.control();
        Controls {
            loops: ControlParams::new(&vehicle, &gains),
            law: plan.law.twin_params(),
            imp_q: plan
                .impulse
                .as_ref()
                .map(|ip| (ip.force_q.map(|v| v as f32), ip.torque_q.map(|v| v as f32))),
        }
    }
}

/// A lane group's state and the model's actuators as a control law sees them at a tick.
struct Plant<'a, const N: usize, M> {
    x: &'a [Wide; N],
    c: &'a ControlParams<Wide>,
    w_min: Wide,
    w_max: Wide,
    model: core::marker::PhantomData<M>,
}

impl<const N: usize, M: McTwin<N>> TwinPlant<Wide> for Plant<'_, N, M> {
    #[inline(always)]
    fn view(&self) -> CtrlView<Wide> {
        M::view(self.x)
    }
    #[inline(always)]
    fn mix(&self, thrust: Wide, tau: [Wide; 3]) -> [Wide; 4] {
        M::mix(thrust, tau, self.c)
    }
    #[inline(always)]
    fn clamp(&self, u: [Wide; 4]) -> [Wide; 4] {
        let (lo, hi) = (self.w_min, self.w_max);
        u.map(|u| Wide::select(u.ge(hi), hi, Wide::select(u.ge(lo), u, lo)))
    }
}

/// First fault step of each lane's episode ([`crate::laws::TwinTick::fault_steps`]).
fn first_faults(d: &[&DroneSetup; W]) -> [u32; W] {
    d.map(|d| d.failure.step.min(d.loss.step).min(d.stuck.step))
}

/// The gust gains `(b, sigma)` of drone `d` in f32 ([`crate::mc::GustPlan::gains`], rounded once
/// from f64 as the kernel's columns are); zero without gusts.
fn gust_gains(plan: &Plan, d: &DroneSetup) -> (f32, f32) {
    plan.gust.map_or((0.0, 0.0), |gp| {
        let (b, sigma) = gp.gains(d.gust_intensity);
        (b as f32, sigma as f32)
    })
}

/// One lane group in flight: everything the step loop carries from one step to the next, so
/// that a run can stop at any step and go on (recording runs advance every group one block of
/// samples at a time). `repr(C)` with the fields every call reads first: the stepping API
/// brings each group from memory once per call and prefetches only that part
/// ([`Self::hot_bytes`]); the gust and impulse columns follow (read only by plans that have
/// them), then what waypoints, recording and events read.
#[repr(C)]
pub(crate) struct LaneGroup<const N: usize, M: McTwin<N>> {
    x: [Wide; N],
    p: M::Params<Wide>,
    w_cmd: [Wide; 4],
    w_act: [Wide; 4],
    /// The actuate stage's rotor and lag factors ([`actuate::twin::Factors`]).
    rotors: actuate::twin::Factors,
    p_ref: [Wide; 3],
    active: <Wide as Lane>::Mask,
    sum_sq: Wide,
    max_e2: Wide,
    min_cos: Wide,
    /// The law's state ([`crate::laws::Law::STATE`]), or the built-in loops' of caller actions.
    law_st: [Wide; LAW_STATE],
    heading: (Wide, Wide),
    until_tick: u32,
    next_tick: u32,
    /// Next physics step.
    s: u32,
    next: u32,
    imp_next_end: u32,
    /// Where the commands come from at each tick.
    acts: ActionKind,
    /// Every `t0` is 0: the per-lane clocks are the group's.
    aligned: bool,
    /// Global step at which each lane's episode began (all 0 in a study; `Sim::reset` moves
    /// them), so that faults, noise counters, tasks and events run on each drone's own clock.
    t0: [u32; W],
    /// Each lane's first fault step of its episode.
    first_fault: [u32; W],
    /// Each lane's detection step of its episode ([`DroneSetup::detection_step`]).
    detect: [u32; W],
    /// Each lane's failed rotor.
    failed: [u32; W],
    status: [Status; W],
    event: [u32; W],
    live: usize,
    /// The lanes' draws; fault steps on the group's clock (shifted by `t0`).
    setups: Vec<DroneSetup>,
    // Read and written only by plans with gusts (zero otherwise).
    gust: [Wide; 3],
    /// The environment stage's gust keys and gains, from each lane's drawn intensity.
    gusts: environment::twin::GustLanes,
    // Read and written only by plans with impulses (zero otherwise).
    f_now: [Wide; 3],
    t_now: [Wide; 3],
    /// The environment stage's impulses.
    impulses: environment::twin::ImpulseLanes,
    // Read by waypoint tasks, recording and events only.
    wp: [usize; W],
    /// Lanes recorded, in index order.
    rec_lanes: Vec<usize>,
    /// Recorded drones before this group's first (its rows' offset in a block).
    rec_base: usize,
    /// Which of commands, speeds, setpoint, wind, impulse and rotor factors the writer reads
    /// (`RecordPlan::reads_extras`).
    rec_extras: [bool; 6],
    /// Raw values after the state of each lane when its event happened (commands, speeds,
    /// setpoint, the environment of its last step).
    frozen: [[f32; RAW_EXTRA]; W],
}

impl<const N: usize, M: McTwin<N>> LaneGroup<N, M> {
    /// Idle lanes repeat the last drone and are inactive from the start.
    pub(crate) fn new(plan: &Plan, acts: ActionKind, setups: Vec<DroneSetup>) -> Self {
        let live = setups.len();
        let d: [&DroneSetup; W] = core::array::from_fn(|l| &setups[l.min(live - 1)]);
        let x0: Vec<Vec<f64>> = d.iter().map(|d| d.initial_state(plan.model)).collect();
        let x: [Wide; N] = core::array::from_fn(|c| gather(|l| x0[l][c] as f32));
        let pa: Vec<Vec<f64>> = d.iter().map(|d| M::columns(&d.params)).collect();
        let pcols: Vec<Wide> = (0..pa[0].len())
            .map(|c| gather(|l| pa[l][c] as f32))
            .collect();
        let splat = |v: f64| Wide::splat(v as f32);
        let heading = sin_cos(splat(plan.task.as_ref().map_or(0.0, |t| t.yaw)));
        let rec_lanes = (0..live)
            .filter(|&l| plan.is_recorded(setups[l].index))
            .collect();
        LaneGroup {
            acts,
            t0: [0; W],
            aligned: true,
            live,
            rec_lanes,
            rec_base: 0,
            rec_extras: plan
                .record
                .as_ref()
                .map_or([false; 6], |r| r.reads_extras()),
            x,
            p: M::params(&pcols),
            law_st: [zero_f(); LAW_STATE],
            first_fault: first_faults(&d),
            detect: d.map(|d| d.detection_step),
            failed: d.map(|d| d.failure.rotor),
            gust: [zero_f(); 3],
            heading,
            gusts: environment::twin::GustLanes {
                keys: WideU::new(core::array::from_fn(|l| d[l].gust_key)),
                b: gather(|l| gust_gains(plan, d[l]).0),
                sigma: gather(|l| gust_gains(plan, d[l]).1),
            },
            impulses: environment::twin::ImpulseLanes {
                keys: WideU::new(core::array::from_fn(|l| d[l].impulse_key)),
                end: [0u32; W],
                f: [[0f32; 3]; W],
                t: [[0f32; 3]; W],
            },
            f_now: [zero_f(); 3],
            t_now: [zero_f(); 3],
            imp_next_end: NEVER,
            w_cmd: [zero_f(); 4],
            w_act: [zero_f(); 4],
            wp: [0usize; W],
            p_ref: M::position(&x),
            rotors: actuate::twin::faults_at(plan, &d, 0),
            next: actuate::twin::next_fault(&d, 0),
            status: [Status::Active; W],
            event: [plan.steps; W],
            active: gather(|l| if l < live { 1.0 } else { 0.0 }).ge(Wide::splat(0.5)),
            sum_sq: zero_f(),
            max_e2: zero_f(),
            min_cos: M::cos_tilt(&x),
            until_tick: 0,
            next_tick: 0,
            s: 0,
            frozen: [[0f32; RAW_EXTRA]; W],
            setups,
        }
    }

    /// Raw value `RAW_CMD + c` after the state (`c` < `RAW_EXTRA`; the status slot is 0) of
    /// every lane in environment `env`: commands, speeds, setpoint, wind plus gust, impulse
    /// force and torque, rotor factors.
    #[inline(always)]
    fn extra(&self, env: &McEnv<Wide>, c: usize) -> Wide {
        use crate::mc::record::{
            RAW_ACT, RAW_FORCE, RAW_KQ, RAW_KT, RAW_SETPOINT, RAW_STATUS, RAW_TORQUE, RAW_WIND,
        };
        match c {
            RAW_CMD..RAW_ACT => self.w_cmd[c - RAW_CMD],
            RAW_ACT..RAW_SETPOINT => self.w_act[c - RAW_ACT],
            RAW_SETPOINT..RAW_STATUS => self.p_ref[c - RAW_SETPOINT],
            RAW_STATUS => zero_f(),
            RAW_WIND..RAW_FORCE => env.wind[c - RAW_WIND],
            RAW_FORCE..RAW_TORQUE => env.force[c - RAW_FORCE],
            RAW_TORQUE..RAW_KT => env.torque[c - RAW_TORQUE],
            RAW_KT..RAW_KQ => env.kt[c - RAW_KT],
            RAW_KQ..RAW_EXTRA => env.kq[c - RAW_KQ],
            _ => zero_f(),
        }
    }

    /// The raw values after the state of every lane, as recorded ([`Self::extra`]).
    fn extras_now(&self, env: &McEnv<Wide>) -> [[f32; RAW_EXTRA]; W] {
        let v: [[f32; W]; RAW_EXTRA] = core::array::from_fn(|c| lanes(self.extra(env, c)));
        core::array::from_fn(|l| core::array::from_fn(|c| v[c][l]))
    }

    /// Writes sample `k` of the recorded lanes into `out`, flying lanes in environment `env`
    /// (frozen lanes repeat their last row): twin of the reference's `record_row`, for every
    /// lane.
    fn record_row(&self, out: &crate::mc::record::BlockOut, k: u32, env: &McEnv<Wide>) {
        let m = self.rec_lanes.len();
        if m == 0 {
            return;
        }
        let xs = self.x.map(lanes);
        let j0 = self.rec_base;
        // Usually every lane is recorded and flying: each value is one run of lanes.
        let all = m == W && (0..W).all(|l| Wide::mask_lane(self.active, l));
        if all {
            // SAFETY: recorded drones `j0..j0 + W` belong to this lane group alone.
            unsafe {
                for (c, x) in xs.iter().enumerate() {
                    out.put_run(k, c, j0, x);
                }
                for c in (0..RAW_EXTRA).filter(|&c| c != crate::mc::record::RAW_STATUS) {
                    if self.rec_extras[crate::mc::record::extra_group(c)] {
                        out.put_run(k, N + c, j0, &lanes(self.extra(env, c)));
                    }
                }
                out.put_run(k, N + crate::mc::record::RAW_STATUS, j0, &[0.0; W]);
            }
            return;
        }
        let now = self.extras_now(env);
        for (jj, &l) in self.rec_lanes.iter().enumerate() {
            let j = j0 + jj;
            let flying = Wide::mask_lane(self.active, l);
            let extra = if flying { &now[l] } else { &self.frozen[l] };
            // SAFETY: recorded drone `j` belongs to this lane group alone.
            unsafe {
                for (c, x) in xs.iter().enumerate() {
                    out.put(k, c, j, x[l]);
                }
                for (c, &v) in extra.iter().enumerate() {
                    if c != crate::mc::record::RAW_STATUS
                        && self.rec_extras[crate::mc::record::extra_group(c)]
                    {
                        out.put(k, N + c, j, v);
                    }
                }
                out.put(
                    k,
                    N + crate::mc::record::RAW_STATUS,
                    j,
                    self.status[l].code() as f32,
                );
            }
        }
    }

    /// Advances every lane to step `until`; with `rec` records the samples on the way. `act`
    /// holds each lane's action for the ticks on the way (caller-driven groups advance one
    /// control period per call); `ctrl` the constants of the law and the built-in loops;
    /// `next` the group that flies after this one (the stepping API), whose hot bytes are
    /// prefetched a share per step (a hint: no result depends on it).
    pub(crate) fn advance<S: Scheme>(
        &mut self,
        plan: &Plan,
        ctrl: &Controls,
        until: u32,
        rec: Option<&crate::mc::record::BlockOut>,
        act: Option<&[[f32; ACTION_WIDTH]; W]>,
        next: Option<&Self>,
    ) {
        let every = plan.record.as_ref().map_or(NEVER, |r| r.every);
        // The next group's hot bytes, a share per step (4 lines of model Q's 37 at 10 steps
        // per call): a burst of all of them at the group's start left the call's memory
        // traffic adding to the physics instead of overlapping it (BENCHMARKS.md, "The
        // caller-driven loop's actions check": 0.74x - 0.82x -> 0.80x - 0.87x the study).
        let s_start = self.s;
        let steps_left = until.saturating_sub(self.s).max(1) as usize;
        let next_bytes = next.map_or(0, |n| n.hot_bytes(plan));
        let share = next_bytes.div_ceil(steps_left).next_multiple_of(64);
        let splat = |v: f64| Wide::splat(v as f32);
        let dt = splat(plan.dt);
        let h = splat(plan.h);
        let wind0 = plan.wind.map(splat);
        let (w_min, w_max) = (splat(plan.w_min), splat(plan.w_max));
        let limits = check::twin::Limits::new(plan);
        let zero = Wide::splat(0.0);
        let mut until_rec = match &rec {
            Some(_) => (every - self.s % every) % every,
            None => NEVER,
        };
        // Held outside `self` while the loop mutates the rest of it.
        let setups = std::mem::take(&mut self.setups);
        let live = self.live;
        let d: [&DroneSetup; W] = core::array::from_fn(|l| &setups[l.min(live - 1)]);
        // The state and the error accumulators live in locals over the loop, written back to
        // `self` where it is read (`record_row`, the end). Updated in place in `self`, LLVM
        // turned their `select(ok, new, old)` into masked stores (`vmaskmovps` with AVX2, 15
        // per step), microcoded on AMD cores: a fifth of the PID study's samples on Zen 2, which
        // ran it at 2.8x the bare dynamics (BENCHMARKS.md, AMD EPYC). Same operations, same bits.
        let mut x = self.x;
        let (mut sum_sq, mut max_e2, mut min_cos) = (self.sum_sq, self.max_e2, self.min_cos);
        // Zero and never touched in `self` without gusts or impulses (`hot_bytes`).
        let (gusts, impulses) = (plan.gust.is_some(), plan.impulse.is_some());
        let mut gust = if gusts { self.gust } else { [zero; 3] };
        let (mut f_now, mut t_now) = if impulses {
            (self.f_now, self.t_now)
        } else {
            ([zero; 3], [zero; 3])
        };
        while self.s < until {
            let s = self.s;
            if !Wide::any(self.active) {
                // Every lane is frozen: the remaining samples repeat the frozen rows.
                self.x = x;
                if let Some(out) = rec {
                    let mut k = s.div_ceil(every);
                    // In u64: one past the last sample may lie beyond u32 steps.
                    while (k as u64) * (every as u64) < until as u64 {
                        // No lane flies: the environment is not read.
                        self.record_row(out, k, &McEnv::still());
                        k += 1;
                    }
                }
                self.s = until;
                // The countdown and the tick counter as if the steps had run (ticks fall on
                // multiples of `per` of the group's clock).
                self.until_tick = (plan.per - until % plan.per) % plan.per;
                self.next_tick = until.div_ceil(plan.per);
                break;
            }
            // A countdown rather than `s % per`: an integer division per step costs ~10 % here.
            if self.until_tick == 0 {
                // The law's and the loops' constants are read through a reference the optimiser
                // cannot see through: otherwise it hoists the loads of them out of the step loop
                // into stack slots, hundreds of instructions at each call (~1.1 physics steps of
                // a group; a call of the stepping API flies 10), where a study pays them once.
                // The tick reads them from the same L1 lines either way.
                let ctrl = core::hint::black_box(ctrl);
                self.until_tick = plan.per;
                let tick = self.next_tick;
                self.next_tick += 1;
                // Each lane's own tick and step since its episode began: the group's in a
                // study, where they are not computed.
                let (lt, ls): ([u32; W], [u32; W]) = if self.aligned {
                    ([tick; W], [s; W])
                } else {
                    (
                        core::array::from_fn(|l| tick - self.t0[l] / plan.per),
                        core::array::from_fn(|l| s - self.t0[l]),
                    )
                };
                environment::twin::environment_tick(
                    plan,
                    ctrl.imp_q.as_ref(),
                    &d,
                    self.live,
                    &mut gust,
                    &self.gusts,
                    &mut self.impulses,
                    &mut self.imp_next_end,
                    s,
                    tick,
                    self.aligned,
                    &lt,
                );
                // The task's setpoint: what the outcome checks measure, whoever commands.
                let (v_ref, a_ref) = tick::twin::setpoint::<N, M>(
                    plan,
                    s,
                    self.aligned,
                    &ls,
                    &x,
                    &mut self.wp,
                    &mut self.p_ref,
                );
                let clamp_cmd =
                    |u: Wide| Wide::select(u.ge(w_max), w_max, Wide::select(u.ge(w_min), u, w_min));
                self.w_cmd = match self.acts {
                    ActionKind::Builtin => {
                        let tick = TwinTick {
                            p_ref: self.p_ref,
                            v_ref,
                            a_ref,
                            heading: self.heading,
                            h,
                            step: self.aligned.then_some(s),
                            steps: &ls,
                            fault_steps: &self.first_fault,
                            detect_steps: &self.detect,
                            failed_rotors: &self.failed,
                        };
                        let plant = Plant::<N, M> {
                            x: &x,
                            c: &ctrl.loops,
                            w_min,
                            w_max,
                            model: core::marker::PhantomData,
                        };
                        ctrl.law.command(&tick, &mut self.law_st, &plant)
                    }
                    kind => {
                        let a = act.expect("actions for a caller-driven group");
                        let col = |k: usize| gather(|l| a[l][k]);
                        let c = || &ctrl.loops;
                        let cv = M::view(&x);
                        let mut cs = load_twin(&self.law_st);
                        let cmd = match kind {
                            ActionKind::Motors => core::array::from_fn(|r| clamp_cmd(col(r))),
                            ActionKind::ThrustRates => {
                                let w_sp = rate_setpoint([col(1), col(2), col(3)], c());
                                let tau = rate_loop(w_sp, cv.w, c(), &mut cs, h);
                                M::mix(col(0), tau, c())
                            }
                            ActionKind::Velocity | ActionKind::Position => {
                                let target = [col(0), col(1), col(2)];
                                let v_sp = if kind == ActionKind::Position {
                                    position_loop(cv.p, target, c())
                                } else {
                                    velocity_setpoint(target, c())
                                };
                                let (thrust, w_sp) = attitude_loop(
                                    v_sp,
                                    cv.v,
                                    cv.r,
                                    sin_cos(col(3)),
                                    c(),
                                    &mut cs,
                                    h,
                                );
                                let tau = rate_loop(w_sp, cv.w, c(), &mut cs, h);
                                M::mix(thrust, tau, c())
                            }
                            ActionKind::Builtin => unreachable!("matched above"),
                        };
                        store_twin(&cs, &mut self.law_st);
                        cmd
                    }
                };
                if self.aligned {
                    if s == 0 {
                        self.w_act = self.w_cmd;
                    }
                } else {
                    // A lane's first tick starts its motors at the command.
                    let first = gather(|l| if ls[l] == 0 { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
                    for r in 0..4 {
                        self.w_act[r] = Wide::select(first, self.w_cmd[r], self.w_act[r]);
                    }
                }
            }
            self.until_tick -= 1;
            if let Some(n) = next {
                let from = (s - s_start) as usize * share;
                prefetch_range(n, from, (from + share).min(next_bytes));
            }
            actuate::twin::actuate(
                plan,
                &d,
                s,
                &mut self.rotors,
                &mut self.next,
                &self.w_cmd,
                &mut self.w_act,
            );
            let env = environment::twin::environment(
                &self.impulses,
                &mut self.imp_next_end,
                &mut f_now,
                &mut t_now,
                wind0,
                &gust,
                self.rotors.kt,
                self.rotors.kq,
                s,
            );
            if until_rec == 0 {
                until_rec = every;
                if let Some(out) = rec {
                    self.x = x;
                    self.record_row(out, s / every, &env);
                }
            }
            until_rec -= 1;
            let nx = S::step::<Wide, N, M, McEnv<Wide>>(&x, &self.w_act, &self.p, &env, dt);
            let active = self.active;
            let events = check::twin::check::<N, M>(
                &limits,
                active,
                &mut x,
                &nx,
                &self.p_ref,
                &mut sum_sq,
                &mut max_e2,
                &mut min_cos,
            );
            let ev = events.ev;
            self.s = s + 1;
            if Wide::any(ev) {
                let now = self.extras_now(&env);
                for (l, now) in now.iter().enumerate() {
                    if !Wide::mask_lane(ev, l) {
                        continue;
                    }
                    self.status[l] = events.status(l);
                    self.event[l] = s + 1 - self.t0[l];
                    self.frozen[l] = *now;
                }
                self.active = Wide::and(active, Wide::not(ev));
            }
        }
        self.x = x;
        (self.sum_sq, self.max_e2, self.min_cos) = (sum_sq, max_e2, min_cos);
        if gusts {
            self.gust = gust;
        }
        if impulses {
            (self.f_now, self.t_now) = (f_now, t_now);
        }
        self.setups = setups;
    }

    /// Starts lane `l` again at the group's current step with draws `d` (a new episode of
    /// its drone): state, controller, motors, noise, impulses, statistics and status as at the
    /// start of a study; the other lanes are untouched.
    pub(crate) fn reset_lane(&mut self, plan: &Plan, l: usize, mut d: DroneSetup) {
        let s = self.s;
        self.first_fault[l] = d.failure.step.min(d.loss.step).min(d.stuck.step);
        self.detect[l] = d.detection_step;
        self.failed[l] = d.failure.rotor;
        // Fault steps move onto the group's clock.
        for f in [&mut d.failure, &mut d.loss, &mut d.stuck] {
            if f.step != NEVER {
                f.step = f.step.saturating_add(s).min(NEVER - 1);
            }
        }
        let x0 = d.initial_state(plan.model);
        let set = |v: &mut Wide, x: f32| {
            let mut a = lanes(*v);
            a[l] = x;
            *v = Wide::load(&a);
        };
        for (c, v) in self.x.iter_mut().enumerate() {
            set(v, x0[c] as f32);
        }
        let xl: [f32; N] = core::array::from_fn(|c| x0[c] as f32);
        let mut keys = self.gusts.keys.to_array();
        keys[l] = d.gust_key;
        self.gusts.keys = WideU::new(keys);
        let (b, sigma) = gust_gains(plan, &d);
        set(&mut self.gusts.b, b);
        set(&mut self.gusts.sigma, sigma);
        let mut keys = self.impulses.keys.to_array();
        keys[l] = d.impulse_key;
        self.impulses.keys = WideU::new(keys);
        self.setups[l] = d;
        let live = self.live;
        let dd: [&DroneSetup; W] = core::array::from_fn(|k| &self.setups[k.min(live - 1)]);
        let pa: Vec<Vec<f64>> = dd.iter().map(|d| M::columns(&d.params)).collect();
        let pcols: Vec<Wide> = (0..pa[0].len())
            .map(|c| gather(|k| pa[k][c] as f32))
            .collect();
        self.p = M::params(&pcols);
        self.rotors = actuate::twin::faults_at(plan, &dd, s);
        self.next = actuate::twin::next_fault(&dd, s);
        for v in self.law_st.iter_mut() {
            set(v, 0.0);
        }
        for k in 0..3 {
            set(&mut self.gust[k], 0.0);
        }
        let pos = M::position(&xl);
        for (p, v) in self.p_ref.iter_mut().zip(pos) {
            set(p, v);
        }
        for r in 0..4 {
            set(&mut self.w_cmd[r], 0.0);
            set(&mut self.w_act[r], 0.0);
        }
        self.impulses.end[l] = 0;
        self.impulses.f[l] = [0.0; 3];
        self.impulses.t[l] = [0.0; 3];
        // The impulse columns are rebuilt at the next step.
        self.imp_next_end = s;
        self.wp[l] = 0;
        self.status[l] = Status::Active;
        self.event[l] = plan.steps;
        set(&mut self.sum_sq, 0.0);
        set(&mut self.max_e2, 0.0);
        set(&mut self.min_cos, M::cos_tilt(&xl));
        self.frozen[l] = [0.0; RAW_EXTRA];
        let mut on = [false; W];
        for (k, o) in on.iter_mut().enumerate() {
            *o = if k == l {
                true
            } else {
                Wide::mask_lane(self.active, k)
            };
        }
        self.active = gather(|k| if on[k] { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
        self.t0[l] = s;
        self.aligned = self.t0.iter().all(|&t| t == 0);
    }

    /// Ends the episodes that have flown the scenario's whole duration: their drones stop with
    /// a success, as at the end of a study.
    pub(crate) fn finish_episodes(&mut self, plan: &Plan) {
        let s = self.s;
        let mut on = [false; W];
        for (l, o) in on.iter_mut().enumerate() {
            *o = Wide::mask_lane(self.active, l) && s - self.t0[l] < plan.steps;
            if Wide::mask_lane(self.active, l) && !*o {
                self.status[l] = Status::Success;
            }
        }
        self.active = gather(|k| if on[k] { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
    }

    /// Bytes at the start of the group that every call of `plan` reads ([`LaneGroup`]'s
    /// layout): up to the gust columns, the impulse columns or the waypoint indices. A field
    /// read on every call but not prefetched costs a miss per group and call (the clocks,
    /// status and event steps that `finish_episodes` and `write_state` read).
    fn hot_bytes(&self, plan: &Plan) -> usize {
        let end = if plan.impulse.is_some() {
            &raw const self.wp as usize
        } else if plan.gust.is_some() {
            &raw const self.f_now as usize
        } else {
            &raw const self.gust as usize
        };
        end - (self as *const Self as usize)
    }

    /// Lanes in use (the rest repeat the last drone, inactive).
    pub(crate) fn live(&self) -> usize {
        self.live
    }

    /// The group's current step (its clock).
    pub(crate) fn step_now(&self) -> u32 {
        self.s
    }

    /// Writes each live lane's state into `x` (drone-major rows of `N`), its status code into
    /// `status` and its steps flown in the episode (at the event for a stopped drone) into
    /// `steps`.
    pub(crate) fn write_state(&self, x: &mut [f32], status: &mut [u32], steps: &mut [u32]) {
        // W columns at a time through one register transpose: row `l` of a block is lane `l`'s
        // values of those columns (a scalar scatter of every value cost ~6 % of a call).
        for c0 in (0..N).step_by(W) {
            let n = (N - c0).min(W);
            let block: [Wide; W] =
                core::array::from_fn(|k| if k < n { self.x[c0 + k] } else { zero_f() });
            let rows = Wide::transpose(block);
            for (l, row) in rows.iter().enumerate().take(self.live) {
                x[l * N + c0..l * N + c0 + n].copy_from_slice(&row.as_array()[..n]);
            }
        }
        for l in 0..self.live {
            let flying = Wide::mask_lane(self.active, l);
            status[l] = self.status[l].code();
            steps[l] = if flying {
                self.s - self.t0[l]
            } else {
                self.event[l]
            };
        }
    }

    pub(crate) fn outcomes(&self) -> Vec<DroneOutcome> {
        let xs = self.x.map(lanes);
        let (sum_sq, max_e2, min_cos) =
            (lanes(self.sum_sq), lanes(self.max_e2), lanes(self.min_cos));
        (0..self.live)
            .map(|l| DroneOutcome {
                index: self.setups[l].index,
                // Still flying at the end of the study: it flew the whole duration.
                status: match self.status[l] {
                    Status::Active => Status::Success,
                    s => s,
                },
                event_step: self.event[l],
                sum_sq_error: sum_sq[l] as f64,
                max_error: (max_e2[l] as f64).sqrt(),
                min_cos_tilt: min_cos[l] as f64,
                state: (0..N).map(|c| xs[c][l] as f64).collect(),
            })
            .collect()
    }
}

fn run_with<const N: usize, M: McTwin<N>, S: Scheme>(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    let ctrl = Controls::new(plan);
    if let Some(sink) = sink {
        return run_recorded::<N, M, S>(plan, range, &ctrl, progress, sink);
    }
    // A lane group runs until its last drone stops. Drones whose first fault comes at about
    // the same time crash at about the same time, so grouping them by it keeps the lanes busy
    // (a 10 s rotor-failure study: 76 % -> ~100 % of the lanes live); under a fault-tolerant
    // law the detection delay decides who survives, so it is the first key
    // ([`Plan::lane_key`]). Lanes never interact, so the grouping changes no result; outcomes
    // go back to index order at the end.
    let faulty = {
        let f = &plan.scenario.faults;
        f.rotor_failure.is_some() || f.loss_of_effectiveness.is_some() || f.stuck_motor.is_some()
    };
    let order: Vec<u64> = if faulty {
        let mut keyed: Vec<((u32, u32), u64)> = range
            .clone()
            .into_par_iter()
            .map(|i| (plan.lane_key(i), i))
            .collect();
        keyed.par_sort_unstable();
        keyed.into_iter().map(|(_, i)| i).collect()
    } else {
        range.collect()
    };
    let done = AtomicU64::new(0);
    let parts: Vec<Vec<DroneOutcome>> = order
        .par_chunks(W)
        .map(|ids| {
            let live = ids.len();
            let setups: Vec<DroneSetup> =
                ids.iter().map(|&i| plan.setup(i)).collect::<Result<_>>()?;
            let mut g = LaneGroup::<N, M>::new(plan, ActionKind::Builtin, setups);
            g.advance::<S>(plan, &ctrl, plan.steps, None, None, None);
            progress(done.fetch_add(live as u64, Ordering::Relaxed) + live as u64);
            Ok(g.outcomes())
        })
        .collect::<Result<_>>()?;
    let mut out: Vec<DroneOutcome> = parts.into_iter().flatten().collect();
    if faulty {
        out.par_sort_unstable_by_key(|o| o.index);
    }
    Ok(out)
}

/// Every lane group advances one block of samples at a time, writing its recorded drones'
/// values into the block.
fn run_recorded<const N: usize, M: McTwin<N>, S: Scheme>(
    plan: &Plan,
    range: core::ops::Range<u64>,
    ctrl: &Controls,
    progress: &(dyn Fn(u64) + Sync),
    sink: &mut crate::mc::record::Sink,
) -> Result<Vec<DroneOutcome>> {
    let r = plan
        .record
        .as_ref()
        .expect("sink only with a recording plan");
    let ids: Vec<u64> = range.clone().collect();
    let mut groups: Vec<LaneGroup<N, M>> = ids
        .par_chunks(W)
        .map(|ids| {
            let setups = ids.iter().map(|&i| plan.setup(i)).collect::<Result<_>>()?;
            Ok(LaneGroup::<N, M>::new(plan, ActionKind::Builtin, setups))
        })
        .collect::<Result<_>>()?;
    let mut recorded = 0;
    for g in groups.iter_mut() {
        g.rec_base = recorded;
        recorded += g.rec_lanes.len();
    }
    let per_block = crate::mc::record::samples_per_block(plan, recorded);
    let raw = N + crate::mc::record::RAW_EXTRA;
    let n = range.end - range.start;
    let mut first = 0u32;
    let mut spare = None;
    while first < r.samples {
        let samples = per_block.min(r.samples - first);
        let until = r.step_of(first + samples);
        let mut data =
            crate::mc::record::block_buffer(spare.take(), recorded * samples as usize * raw);
        {
            let out = crate::mc::record::BlockOut::new(&mut data, recorded, raw, first);
            groups
                .par_iter_mut()
                .for_each(|g| g.advance::<S>(plan, ctrl, until, Some(&out), None, None));
        }
        spare = sink(crate::mc::record::RawBlock {
            first,
            samples,
            data,
        })?;
        progress((n as f64 * until as f64 / plan.steps.max(1) as f64) as u64);
        first += samples;
    }
    Ok(groups.iter().flat_map(|g| g.outcomes()).collect())
}

/// Simulates drones `range` (global indices) in index order; with `sink`, hands the recorded
/// rows over block by block.
pub fn run(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    dispatch!(
        plan.model,
        plan.integrator,
        run_with(plan, range, progress, sink)
    )
}

/// Asks the CPU to bring the first `bytes` bytes of `v` into the cache (a hint; nothing on
/// other targets).
#[inline(always)]
fn prefetch<T>(v: &T, bytes: usize) {
    prefetch_range(v, 0, bytes)
}

/// [`prefetch`] of bytes `from..to` of `v`.
#[inline(always)]
fn prefetch_range<T>(v: &T, from: usize, to: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        let p = v as *const T as *const i8;
        for off in (from..to.min(size_of::<T>())).step_by(64) {
            // SAFETY: a prefetch never faults; the addresses lie within `v`.
            unsafe {
                core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(
                    p.wrapping_add(off),
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (v, from, to);
}

/// The CPU engine held between calls of the stepping API: every lane group resident, advanced
/// one control period per call in parallel, drones in index order.
struct Resident<const N: usize, M: McTwin<N>, S: Scheme> {
    plan: Plan,
    ctrl: Controls,
    groups: Vec<LaneGroup<N, M>>,
    scheme: core::marker::PhantomData<S>,
}

impl<const N: usize, M: McTwin<N>, S: Scheme> Resident<N, M, S> {
    /// Writes lane group `g`'s drones into the lent buffers.
    fn write_group(&self, g: usize, out: &mut crate::mc::SimBuffers) {
        let grp = &self.groups[g];
        let (b, n) = (g * W, grp.live());
        grp.write_state(
            &mut out.state[b * N..(b + n) * N],
            &mut out.status[b..b + n],
            &mut out.steps[b..b + n],
        );
    }
}

impl<const N: usize, M: McTwin<N> + Send + Sync, S: Scheme + Send> crate::mc::SimCore
    for Resident<N, M, S>
where
    LaneGroup<N, M>: Send,
{
    fn step(&mut self, actions: &[f32], out: &mut crate::mc::SimBuffers) -> Result<()> {
        let plan = &self.plan;
        let ctrl = &self.ctrl;
        let kind_reads = self
            .groups
            .first()
            .is_some_and(|g| g.acts != ActionKind::Builtin);
        let until = self
            .groups
            .first()
            .map_or(0, |g| g.step_now())
            .saturating_add(plan.per);
        let (rows, _) = actions.as_chunks::<ACTION_WIDTH>();
        // Runs of groups per task: within one, the next group's memory is fetched while the
        // current one flies (every group's state comes from DRAM once per call at large N).
        const RUN: usize = 64;
        self.groups
            .par_chunks_mut(RUN)
            .zip(out.state.par_chunks_mut(RUN * W * N))
            .zip(out.status.par_chunks_mut(RUN * W))
            .zip(out.steps.par_chunks_mut(RUN * W))
            .enumerate()
            .for_each(|(r, (((grps, x), st), sp))| {
                for k in 0..grps.len() {
                    let g = r * RUN + k;
                    if grps.get(k + 1).is_some() {
                        // The next group's action rows (its hot bytes are prefetched by
                        // `advance`, spread over the steps): read once per call, they come
                        // from memory, a miss per group and call otherwise.
                        if let Some(next) =
                            rows.get((g + 1) * W..(g + 2) * W).filter(|_| kind_reads)
                        {
                            let next: &[[f32; ACTION_WIDTH]; W] = next.try_into().expect("W rows");
                            prefetch(next, size_of_val(next));
                        }
                    }
                    let (grp, rest) = grps[k..].split_first_mut().expect("k < len");
                    let live = grp.live();
                    // A whole group reads its rows where the caller wrote them; a last group
                    // of fewer drones repeats its last row into the idle lanes.
                    let tail: [[f32; ACTION_WIDTH]; W];
                    let act: Option<&[[f32; ACTION_WIDTH]; W]> = if !kind_reads {
                        None
                    } else if let Some(rows) = rows.get(g * W..(g + 1) * W).filter(|_| live == W) {
                        Some(rows.try_into().expect("W rows"))
                    } else {
                        tail = core::array::from_fn(|l| rows[g * W + l.min(live - 1)]);
                        Some(&tail)
                    };
                    grp.advance::<S>(plan, ctrl, until, None, act, rest.first());
                    grp.finish_episodes(plan);
                    let (a, b) = (k * W, (k * W + live).min(st.len()));
                    grp.write_state(&mut x[a * N..b * N], &mut st[a..b], &mut sp[a..b]);
                }
            });
        Ok(())
    }

    fn reset(
        &mut self,
        drones: &[(usize, DroneSetup)],
        out: &mut crate::mc::SimBuffers,
    ) -> Result<()> {
        for (i, d) in drones {
            let g = &mut self.groups[i / W];
            g.reset_lane(&self.plan, i % W, d.clone());
        }
        let mut touched: Vec<usize> = drones.iter().map(|(i, _)| i / W).collect();
        touched.dedup();
        for g in touched {
            self.write_group(g, out);
        }
        Ok(())
    }

    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        Ok(self.groups.iter().flat_map(|g| g.outcomes()).collect())
    }
}

fn resident_with<const N: usize, M: McTwin<N> + Send + Sync + 'static, S: Scheme + Send + 'static>(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>>
where
    LaneGroup<N, M>: Send,
{
    let mut plan = plan.clone();
    plan.record = None;
    let ctrl = Controls::new(&plan);
    let groups: Vec<LaneGroup<N, M>> = setups
        .chunks(W)
        .map(|c| LaneGroup::<N, M>::new(&plan, acts, c.to_vec()))
        .collect();
    let r = Resident::<N, M, S> {
        plan,
        ctrl,
        groups,
        scheme: core::marker::PhantomData,
    };
    for g in 0..r.groups.len() {
        r.write_group(g, out);
    }
    Ok(Box::new(r))
}

/// The CPU engine for the stepping API: the drones `setups` (in order) held resident, with
/// commands from `acts`; their initial states written into `out`.
pub(crate) fn resident(
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    dispatch!(
        plan.model,
        plan.integrator,
        resident_with(plan, acts, setups, out)
    )
}

/// Host memory [B] per drone of the lane groups a recording run keeps alive all at once: the
/// group's lanes (a share of the group) and the drone's draws.
pub(crate) fn lane_bytes_per_drone(plan: &Plan) -> u64 {
    let group = match plan.model {
        ModelKind::Q => std::mem::size_of::<LaneGroup<13, ModelQ>>(),
        ModelKind::B => std::mem::size_of::<LaneGroup<12, ModelB>>(),
        ModelKind::A => std::mem::size_of::<LaneGroup<12, ModelA>>(),
    };
    (group as u64).div_ceil(W as u64) + std::mem::size_of::<DroneSetup>() as u64 + 8
}

/// Most parameter columns of any model.
const MAX_PARAMS: usize = 14;

/// The plain plan on the CPU engine ([`crate::backend::Backend::step`]): every active drone of
/// `batch` advanced by `steps` steps of `cfg` with its own state, parameters and input held, in
/// still air ([`Still`]), no controller; rayon over chunks of `chunk` drones (whole lane
/// groups). Checks after each step, as in [`super::reference::held`]: non-finite (the drone
/// keeps its last finite state) and the pitch guard (it keeps that state).
///
/// A lean loop of its own rather than [`LaneGroup::advance`]: the bare dynamics with nothing
/// of the study's per-step work (faults, motor lag, impulses, error statistics), so that
/// `quadbatch bench` measures the integrator alone.
pub(crate) fn held(batch: &mut Batch<f32>, cfg: &StepConfig, steps: u32, chunk: usize) {
    dispatch!(
        batch.model(),
        cfg.integrator,
        held_with(batch, cfg, steps, chunk)
    )
}

/// `xdot` of every drone of `batch` in still air, SoA (`c * len + i`), widened to f64.
pub(crate) fn held_derivatives(batch: &Batch<f32>) -> Vec<f64> {
    match batch.model() {
        ModelKind::Q => held_derivatives_with::<13, ModelQ>(batch),
        ModelKind::B => held_derivatives_with::<12, ModelB>(batch),
        ModelKind::A => held_derivatives_with::<12, ModelA>(batch),
    }
}

fn held_derivatives_with<const N: usize, M: Twin<N>>(batch: &Batch<f32>) -> Vec<f64> {
    let len = batch.len();
    let pd = batch.model().param_dim();
    let cols = batch.columns();
    let (state, input, params) = (cols.state, cols.input, cols.params);
    let mut out = vec![0.0; N * len];
    for i in 0..len {
        let x: [f32; N] = core::array::from_fn(|c| state[c * len + i]);
        let u: [f32; 4] = core::array::from_fn(|c| input[c * len + i]);
        let pr: [f32; MAX_PARAMS] =
            core::array::from_fn(|k| if k < pd { params[k * len + i] } else { 0.0 });
        let d = M::derivative(&x, &u, &M::params(&pr[..pd]), &Still);
        for c in 0..N {
            out[c * len + i] = d[c] as f64;
        }
    }
    out
}

/// Read-only inputs shared by every lane group of one call of the plain plan.
struct Held<'a> {
    len: usize,
    input: &'a [f32],
    params: &'a [f32],
    param_dim: usize,
    pitch: Option<usize>,
    dt: f32,
    pitch_limit: f32,
    steps: u32,
    base_step: u32,
}

fn held_with<const N: usize, M: Twin<N>, S: Scheme>(
    batch: &mut Batch<f32>,
    cfg: &StepConfig,
    steps: u32,
    chunk: usize,
) {
    let len = batch.len();
    if len == 0 || steps == 0 {
        return;
    }
    let model = batch.model();
    let base_step = batch.steps() as u32;
    let cols = batch.columns_mut();
    let shared = Held {
        len,
        input: cols.input,
        params: cols.params,
        param_dim: model.param_dim(),
        pitch: model.pitch_index(),
        dt: cfg.dt as f32,
        pitch_limit: cfg.pitch_limit as f32,
        steps,
        base_step,
    };
    // Per chunk, one mutable slice of each state column.
    let n_chunks = len.div_ceil(chunk);
    let mut per_chunk: Vec<Vec<&mut [f32]>> =
        (0..n_chunks).map(|_| Vec::with_capacity(N)).collect();
    for column in cols.state.chunks_mut(len) {
        for (k, part) in column.chunks_mut(chunk).enumerate() {
            per_chunk[k].push(part);
        }
    }
    per_chunk
        .into_par_iter()
        .zip(cols.status.par_chunks_mut(chunk))
        .zip(cols.event_step.par_chunks_mut(chunk))
        .enumerate()
        .for_each(|(k, ((mut xs, st), ev))| {
            let start = k * chunk;
            let n = st.len();
            let mut j = 0;
            while j + W <= n {
                held_group::<Wide, N, M, S>(&mut xs, j, start + j, st, ev, &shared);
                j += W;
            }
            while j < n {
                held_group::<f32, N, M, S>(&mut xs, j, start + j, st, ev, &shared);
                j += 1;
            }
        });
}

/// Integrates `R::WIDTH` drones of the plain plan (local index `j` in the chunk, global index
/// `g`) for all steps, holding their state in registers.
#[inline(always)]
fn held_group<R: Lane, const N: usize, M: Twin<N>, S: Scheme>(
    xs: &mut [&mut [f32]],
    j: usize,
    g: usize,
    st: &mut [u32],
    ev: &mut [u32],
    sh: &Held<'_>,
) {
    let mut active = [0.0f32; 16];
    for l in 0..R::WIDTH {
        active[l] = if st[j + l] == Status::Active.code() {
            1.0
        } else {
            0.0
        };
    }
    let mut alive = R::load(&active).eq(R::splat(1.0));
    if !R::any(alive) {
        return;
    }
    let len = sh.len;
    let mut x: [R; N] = core::array::from_fn(|c| R::load(&xs[c][j..]));
    let u: [R; 4] = core::array::from_fn(|c| R::load(&sh.input[c * len + g..]));
    let pr: [R; MAX_PARAMS] = core::array::from_fn(|k| {
        if k < sh.param_dim {
            R::load(&sh.params[k * len + g..])
        } else {
            R::splat(0.0)
        }
    });
    let p = M::params(&pr[..sh.param_dim]);
    let dt = R::splat(sh.dt);
    let limit = R::splat(sh.pitch_limit);
    let never = R::splat(0.0).eq(R::splat(1.0));
    for s in 0..sh.steps {
        let nx = S::step::<R, N, M, Still>(&x, &u, &p, &Still, dt);
        let mut finite = nx[0].finite();
        for v in &nx[1..] {
            finite = R::and(finite, v.finite());
        }
        let commit = R::and(alive, finite);
        for c in 0..N {
            x[c] = R::select(commit, nx[c], x[c]);
        }
        let guard = match sh.pitch {
            Some(t) => nx[t].abs().ge(limit),
            None => never,
        };
        let event = R::and(alive, R::or(R::not(finite), guard));
        if R::any(event) {
            for l in 0..R::WIDTH {
                if R::mask_lane(event, l) {
                    st[j + l] = if R::mask_lane(finite, l) {
                        Status::PitchGuard.code()
                    } else {
                        Status::Diverged.code()
                    };
                    ev[j + l] = sh.base_step + s + 1;
                }
            }
            alive = R::and(alive, R::not(event));
            if !R::any(alive) {
                break;
            }
        }
    }
    for c in 0..N {
        x[c].store(&mut xs[c][j..]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_normals_equal_the_scalar_draws_bit_for_bit() {
        let keys: [u32; W] = core::array::from_fn(|l| rng::stream_key(9, l as u64 * 7919, 104));
        for c in [0, 1, 2, 1000, 123_456] {
            let v = lanes(normal_lanes(WideU::new(keys), c));
            for l in 0..W {
                let want = rng::normal_keyed_f32(keys[l], c);
                assert_eq!(v[l].to_bits(), want.to_bits(), "lane {l}, counter {c}");
            }
        }
    }

    /// The f32 twin of each model against its description, as `engine::reference`'s test does for
    /// the f64 engine: the view's NED copies, position and altitude bit for bit (copies and
    /// sign flips are exact in f32 too), and the mixer of the rotor layout.
    fn check_description<const N: usize, M: McTwin<N>>(model: ModelKind) {
        use crate::model::description::{Axis, Mixer, StateParts};
        let d = model.description();
        assert_eq!(
            N,
            model.state_dim(),
            "model {model}: the twin's state length"
        );
        let veh = crate::control::ControlVehicle {
            params: crate::params::ParamsA::f450(),
            w_min: 0.0,
            w_max: 1e4,
        };
        let c = ControlParams::<f32>::new(&veh, &crate::scenario::Gains::default());
        for i in 0..200 {
            let r = |k: u32, h: f64| rng::uniform_in(6, i, 0, k, -h, h);
            let parts = StateParts {
                position: [r(0, 20.0), r(1, 20.0), r(2, 20.0)],
                velocity: [r(3, 5.0), r(4, 5.0), r(5, 5.0)],
                euler: (r(6, 3.0), r(7, 1.2), r(8, 3.0)),
                rates: [r(9, 4.0), r(10, 4.0), r(11, 4.0)],
            };
            let x64: Vec<f64> = (d.compose)(&parts)
                .iter()
                .map(|&v| v as f32 as f64)
                .collect();
            let x: [f32; N] = core::array::from_fn(|k| x64[k] as f32);
            let v = M::view(&x);
            let read = |a: [Axis; 3]| a.map(|a| a.read(&x64) as f32);
            assert_eq!(v.p, read(d.ned.position), "model {model}: view position");
            assert_eq!(M::position(&x), v.p, "model {model}: position");
            assert_eq!(v.v, read(d.ned.velocity), "model {model}: view velocity");
            if let Some(w) = d.ned.body_rates {
                assert_eq!(v.w, read(w), "model {model}: view body rates");
            }
            assert_eq!(
                M::altitude(&x),
                d.altitude.read(&x64) as f32,
                "model {model}: altitude"
            );
            let thrust = (10.0 + r(12, 5.0)) as f32;
            let tau = [r(13, 0.5) as f32, r(14, 0.5) as f32, r(15, 0.1) as f32];
            let want = match d.mixer {
                Mixer::Plus => mix(thrust, tau, &c),
                Mixer::X => mix_x(thrust, tau, &c),
            };
            assert_eq!(M::mix(thrust, tau, &c), want, "model {model}: mixer");
        }
    }

    #[test]
    fn twin_models_match_their_descriptions() {
        check_description::<12, ModelA>(ModelKind::A);
        check_description::<12, ModelB>(ModelKind::B);
        check_description::<13, ModelQ>(ModelKind::Q);
    }
}
