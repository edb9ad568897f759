//! f32 twin of the Monte Carlo engine over SIMD lanes ([`crate::lane::Lane`]): one lane group of
//! drones is simulated from the first step to the last in registers, rayon spreads the groups
//! over the cores. Same steps, names and order of operations as [`super::reference`];
//! `shaders/mc.wgsl` transcribes it.

use super::{ControlLaw, DroneOutcome, DroneSetup, McStatus, NEVER, Plan};
use crate::backend::cpu::Wide;
use crate::control::twin::{
    ControlParams, ControlState, mix, mix_x, pid_wrench, rotation_from_quaternion,
};
use crate::error::Result;
use crate::integrator::Integrator;
use crate::integrator::twin::{Euler, Rk4, Scheme, SemiImplicitEuler};
use crate::lane::{Lane, sin_cos};
use crate::model::ModelKind;
use crate::model::Twin;
use crate::model::a::twin::{Env, ParamsA, params};
use crate::model::b::twin::ParamsB;
use crate::rng;
use crate::scenario::TaskKind;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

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

/// A model as the engine needs it: twin of `McModel` in [`super::reference`].
pub trait McTwin<const N: usize>: Twin<N> {
    /// The model's parameters, one value per lane.
    type P<R: Lane>: Copy;
    /// The model's parameter columns of a drone's vehicle (model B converts model A's).
    fn columns(p: &crate::params::ParamsA) -> Vec<f64>;
    /// Parameters from those columns, one value per lane.
    fn load<R: Lane>(cols: &[R]) -> Self::P<R>;
    /// The integrator's parameters in environment `e`.
    fn pack<R: Lane>(p: Self::P<R>, e: McEnv<R>) -> Self::Params<R>;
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

/// Model A in the engine.
pub struct McA;
/// Model Q in the engine.
pub struct McQ;
/// Model B in the engine.
pub struct McB;

impl Twin<12> for McA {
    type Params<R: Lane> = (ParamsA<R>, McEnv<R>);
    fn params<R: Lane>(p: &[R]) -> Self::Params<R> {
        (params(p), McEnv::still())
    }
    #[inline(always)]
    fn derivative<R: Lane>(x: &[R; 12], u: &[R; 4], p: &Self::Params<R>) -> [R; 12] {
        crate::model::a::twin::derivative_env(x, u, &p.0, &p.1)
    }
    const CONFIG: [bool; 12] = <crate::model::a::ModelA as Twin<12>>::CONFIG;
}

impl Twin<13> for McQ {
    type Params<R: Lane> = (ParamsA<R>, McEnv<R>);
    fn params<R: Lane>(p: &[R]) -> Self::Params<R> {
        (params(p), McEnv::still())
    }
    #[inline(always)]
    fn derivative<R: Lane>(x: &[R; 13], u: &[R; 4], p: &Self::Params<R>) -> [R; 13] {
        crate::model::q::twin::derivative_env(x, u, &p.0, &p.1)
    }
    #[inline(always)]
    fn post_step<R: Lane>(x: &mut [R; 13]) {
        crate::model::q::twin::normalize_attitude(x);
    }
    const CONFIG: [bool; 13] = <crate::model::q::ModelQ as Twin<13>>::CONFIG;
}

impl Twin<12> for McB {
    type Params<R: Lane> = (ParamsB<R>, McEnv<R>);
    fn params<R: Lane>(p: &[R]) -> Self::Params<R> {
        (crate::model::b::twin::params(p), McEnv::still())
    }
    #[inline(always)]
    fn derivative<R: Lane>(x: &[R; 12], u: &[R; 4], p: &Self::Params<R>) -> [R; 12] {
        crate::model::b::twin::derivative_env(x, u, &p.0, &p.1)
    }
    const CONFIG: [bool; 12] = <crate::model::b::ModelB as Twin<12>>::CONFIG;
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

impl McTwin<12> for McA {
    type P<R: Lane> = ParamsA<R>;
    fn columns(p: &crate::params::ParamsA) -> Vec<f64> {
        p.to_array().to_vec()
    }
    #[inline(always)]
    fn load<R: Lane>(cols: &[R]) -> ParamsA<R> {
        params(cols)
    }
    #[inline(always)]
    fn pack<R: Lane>(p: ParamsA<R>, e: McEnv<R>) -> Self::Params<R> {
        (p, e)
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

impl McTwin<13> for McQ {
    type P<R: Lane> = ParamsA<R>;
    fn columns(p: &crate::params::ParamsA) -> Vec<f64> {
        McA::columns(p)
    }
    #[inline(always)]
    fn load<R: Lane>(cols: &[R]) -> ParamsA<R> {
        McA::load(cols)
    }
    #[inline(always)]
    fn pack<R: Lane>(p: ParamsA<R>, e: McEnv<R>) -> Self::Params<R> {
        (p, e)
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

impl McTwin<12> for McB {
    type P<R: Lane> = ParamsB<R>;
    fn columns(p: &crate::params::ParamsA) -> Vec<f64> {
        p.to_b().to_array().to_vec()
    }
    #[inline(always)]
    fn load<R: Lane>(cols: &[R]) -> ParamsB<R> {
        crate::model::b::twin::params(cols)
    }
    #[inline(always)]
    fn pack<R: Lane>(p: ParamsB<R>, e: McEnv<R>) -> Self::Params<R> {
        (p, e)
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

const W: usize = Wide::WIDTH;

fn zero_f() -> Wide {
    Wide::splat(0.0)
}

/// Integer lanes as wide as [`Wide`], for the in-kernel RNG.
#[cfg(target_feature = "avx512f")]
type WideU = wide::u32x16;
#[cfg(target_feature = "avx512f")]
type WideI = wide::i32x16;
#[cfg(not(target_feature = "avx512f"))]
type WideU = wide::u32x8;
#[cfg(not(target_feature = "avx512f"))]
type WideI = wide::i32x8;

/// [`rng::pcg_hash`] on every lane.
#[inline(always)]
fn pcg_hash_lanes(x: WideU) -> WideU {
    let state = x * WideU::splat(747_796_405) + WideU::splat(2_891_336_453);
    let word = ((state >> ((state >> 28) + WideU::splat(4))) ^ state) * WideU::splat(277_803_737);
    (word >> 22) ^ word
}

/// [`rng::normal_keyed_f32`] on every lane: the counter is the same for every drone of the
/// group, so its hash is computed once.
#[inline(always)]
fn normal_lanes(keys: WideU, c: u32) -> Wide {
    let d0 = pcg_hash_lanes(keys ^ WideU::splat(rng::pcg_hash(2 * c)));
    let d1 = pcg_hash_lanes(keys ^ WideU::splat(rng::pcg_hash(2 * c + 1)));
    let m = WideU::splat(0xffff);
    let s = (d0 & m) + (d0 >> 16) + (d1 & m) + (d1 >> 16);
    // s < 2^18: exact as i32 and as f32.
    let sf = bytemuck::cast::<WideU, WideI>(s).round_float();
    (sf * Wide::splat(1.0 / 65536.0) - Wide::splat(2.0)) * Wide::splat(rng::SQRT_3 as f32)
}

/// One lane value from per-lane f32 values.
#[inline(always)]
fn gather(f: impl Fn(usize) -> f32) -> Wide {
    let a: [f32; W] = core::array::from_fn(f);
    Wide::load(&a)
}

#[inline(always)]
fn lanes(v: Wide) -> [f32; W] {
    let mut a = [0.0; W];
    v.store(&mut a);
    a
}

/// Thrust/torque factors and motor lag factors of each lane at step `s`.
fn faults_at(plan: &Plan, d: &[&DroneSetup; W], s: u32) -> ([Wide; 4], [Wide; 4], [Wide; 4]) {
    let mut kt = [[0f32; W]; 4];
    let mut kq = [[0f32; W]; 4];
    let mut lag = [[0f32; W]; 4];
    for (l, d) in d.iter().enumerate() {
        let (t, q, stuck) = super::reference::fault_factors_f32(d, s);
        for r in 0..4 {
            kt[r][l] = t[r];
            kq[r][l] = q[r];
            lag[r][l] = if stuck[r] {
                0.0
            } else {
                plan.motor_alpha as f32
            };
        }
    }
    (
        kt.map(|a| Wide::load(&a)),
        kq.map(|a| Wide::load(&a)),
        lag.map(|a| Wide::load(&a)),
    )
}

/// First fault step after `s` over the lanes.
fn next_fault(d: &[&DroneSetup; W], s: u32) -> u32 {
    d.iter()
        .flat_map(|d| [d.failure.step, d.loss.step, d.stuck.step])
        .filter(|&t| t > s)
        .min()
        .unwrap_or(NEVER)
}

fn group<const N: usize, M: McTwin<N>, S: Scheme>(
    plan: &Plan,
    ctrl_params: Option<&ControlParams<Wide>>,
    d: &[&DroneSetup; W],
    live: usize,
) -> Vec<DroneOutcome> {
    let x0: Vec<Vec<f64>> = d.iter().map(|d| d.initial_state(plan.model)).collect();
    let mut x: [Wide; N] = core::array::from_fn(|c| gather(|l| x0[l][c] as f32));
    let pa: Vec<Vec<f64>> = d.iter().map(|d| M::columns(&d.params)).collect();
    let pcols: Vec<Wide> = (0..pa[0].len())
        .map(|c| gather(|l| pa[l][c] as f32))
        .collect();
    let p = M::load(&pcols);
    let splat = |v: f64| Wide::splat(v as f32);
    let dt = splat(plan.dt);
    let h = splat(plan.h);
    let wind0 = plan.wind.map(splat);
    let (w_min, w_max) = (splat(plan.w_min), splat(plan.w_max));
    let mut ctrl = ControlState::<Wide>::default();
    let mut gust = [Wide::splat(0.0); 3];
    let heading = match &plan.law {
        ControlLaw::Pid { yaw, .. } => sin_cos(splat(*yaw)),
        ControlLaw::OpenLoop { .. } => (zero_f(), zero_f()),
    };
    let gust_keys = WideU::new(core::array::from_fn(|l| d[l].gust_key));
    let imp_keys = WideU::new(core::array::from_fn(|l| d[l].impulse_key));
    let imp_q = plan
        .impulse
        .as_ref()
        .map(|ip| (ip.force_q.map(|v| v as f32), ip.torque_q.map(|v| v as f32)));
    let mut imp_end = [0u32; W];
    let mut imp_f = [[0f32; 3]; W];
    let mut imp_t = [[0f32; 3]; W];
    let mut f_now = [zero_f(); 3];
    let mut t_now = [zero_f(); 3];
    let mut imp_next_end = NEVER;
    let mut w_cmd = [Wide::splat(0.0); 4];
    let mut w_act = [Wide::splat(0.0); 4];
    let mut wp = [0usize; W];
    let mut p_ref = M::position(&x);
    let (mut kt, mut kq, mut lag) = faults_at(plan, d, 0);
    let mut next = next_fault(d, 0);
    let mut status = [McStatus::Success; W];
    let mut event = [plan.steps; W];
    let mut active = gather(|l| if l < live { 1.0 } else { 0.0 }).ge(Wide::splat(0.5));
    let mut sum_sq = Wide::splat(0.0);
    let mut max_e2 = Wide::splat(0.0);
    let max_err2 = splat(plan.max_position_error * plan.max_position_error);
    let mut min_cos = M::cos_tilt(&x);
    let zero = Wide::splat(0.0);
    let (mut until_tick, mut next_tick) = (0u32, 0u32);
    for s in 0..plan.steps {
        // A countdown rather than `s % per`: an integer division per step costs ~10 % here.
        if until_tick == 0 {
            until_tick = plan.per;
            let tick = next_tick;
            next_tick += 1;
            if let Some((a, b, sigma)) = plan.gust {
                for (c, g) in gust.iter_mut().enumerate() {
                    let n = normal_lanes(gust_keys, tick.wrapping_mul(3).wrapping_add(c as u32));
                    *g = if tick == 0 {
                        splat(sigma) * n
                    } else {
                        splat(a) * *g + splat(b) * n
                    };
                }
            }
            if let (Some(ip), Some((fq, tq))) = (plan.impulse.as_ref(), &imp_q) {
                let c = WideU::splat(rng::pcg_hash(tick.wrapping_mul(16)));
                let draws = pcg_hash_lanes(imp_keys ^ c).to_array();
                for l in 0..live {
                    if s >= imp_end[l] && draws[l] < ip.threshold {
                        (imp_f[l], imp_t[l]) =
                            super::impulse_draw_f32(fq, tq, d[l].impulse_key, tick);
                        imp_end[l] = s.saturating_add(ip.steps);
                        imp_next_end = s;
                    }
                }
            }
            w_cmd = match &plan.law {
                ControlLaw::Pid {
                    task,
                    points,
                    switch_step,
                    radius,
                    ..
                } => {
                    let c = ctrl_params.expect("built for a pid law");
                    let cv = M::view(&x);
                    let pos = cv.p;
                    p_ref = if *task == TaskKind::Waypoints {
                        let px = pos.map(lanes);
                        for (l, k) in wp.iter_mut().enumerate() {
                            let q = points[*k];
                            let dd: [f32; 3] = core::array::from_fn(|j| px[j][l] - q[j] as f32);
                            let dist = (dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2]).sqrt();
                            if *k + 1 < points.len() && dist < *radius as f32 {
                                *k += 1;
                            }
                        }
                        core::array::from_fn(|j| gather(|l| points[wp[l]][j] as f32))
                    } else {
                        let k = usize::from(*task == TaskKind::Step && s >= *switch_step);
                        points[k].map(splat)
                    };
                    let (thrust, tau) =
                        pid_wrench(cv.p, cv.v, cv.r, cv.w, p_ref, heading, c, &mut ctrl, h);
                    M::mix(thrust, tau, c)
                }
                ControlLaw::OpenLoop { segments } => super::reference::schedule_at(segments, s)
                    .map(|u| {
                        let u = splat(u);
                        Wide::select(u.ge(w_max), w_max, Wide::select(u.ge(w_min), u, w_min))
                    }),
            };
            if s == 0 {
                w_act = w_cmd;
            }
        }
        until_tick -= 1;
        if s >= next {
            (kt, kq, lag) = faults_at(plan, d, s);
            next = next_fault(d, s);
        }
        for r in 0..4 {
            w_act[r] = w_act[r] + lag[r] * (w_cmd[r] - w_act[r]);
        }
        if s >= imp_next_end {
            let on: [bool; W] = core::array::from_fn(|l| s < imp_end[l]);
            f_now = core::array::from_fn(|k| gather(|l| if on[l] { imp_f[l][k] } else { 0.0 }));
            t_now = core::array::from_fn(|k| gather(|l| if on[l] { imp_t[l][k] } else { 0.0 }));
            imp_next_end = imp_end
                .iter()
                .copied()
                .filter(|&e| e > s)
                .min()
                .unwrap_or(NEVER);
        }
        let env = McEnv {
            kt,
            kq,
            wind: [wind0[0] + gust[0], wind0[1] + gust[1], wind0[2] + gust[2]],
            force: f_now,
            torque: t_now,
        };
        let nx = S::step::<Wide, N, M>(&x, &w_act, &M::pack(p, env), dt);
        let fin = nx
            .iter()
            .fold(nx[0].finite(), |m, v| Wide::and(m, v.finite()));
        let pos = M::position(&nx);
        let d3 = [pos[0] - p_ref[0], pos[1] - p_ref[1], pos[2] - p_ref[2]];
        let e2 = d3[0] * d3[0] + d3[1] * d3[1] + d3[2] * d3[2];
        let cos_tilt = M::cos_tilt(&nx);
        let ok = Wide::and(active, fin);
        for c in 0..N {
            x[c] = Wide::select(ok, nx[c], x[c]);
        }
        sum_sq += Wide::select(ok, e2, zero);
        max_e2 = Wide::select(Wide::and(ok, e2.ge(max_e2)), e2, max_e2);
        min_cos = Wide::select(Wide::and(ok, min_cos.ge(cos_tilt)), cos_tilt, min_cos);
        let ground = Wide::not(M::altitude(&nx).ge(splat(plan.ground_altitude)));
        let tilt = Wide::not(cos_tilt.ge(splat(plan.cos_max_tilt)));
        let perr = Wide::not(max_err2.ge(e2));
        let ev = Wide::and(
            active,
            Wide::or(Wide::not(fin), Wide::or(ground, Wide::or(tilt, perr))),
        );
        if Wide::any(ev) {
            for l in 0..W {
                if !Wide::mask_lane(ev, l) {
                    continue;
                }
                status[l] = if !Wide::mask_lane(fin, l) {
                    McStatus::Diverged
                } else if Wide::mask_lane(ground, l) {
                    McStatus::Ground
                } else if Wide::mask_lane(tilt, l) {
                    McStatus::Tilt
                } else {
                    McStatus::PositionError
                };
                event[l] = s + 1;
            }
            active = Wide::and(active, Wide::not(ev));
            if !Wide::any(active) {
                break;
            }
        }
    }
    let xs = x.map(lanes);
    let (sum_sq, max_e2, min_cos) = (lanes(sum_sq), lanes(max_e2), lanes(min_cos));
    (0..live)
        .map(|l| DroneOutcome {
            index: d[l].index,
            status: status[l],
            event_step: event[l],
            sum_sq_error: sum_sq[l] as f64,
            max_error: (max_e2[l] as f64).sqrt(),
            min_cos_tilt: min_cos[l] as f64,
            state: (0..N).map(|c| xs[c][l] as f64).collect(),
        })
        .collect()
}

fn run_with<const N: usize, M: McTwin<N>, S: Scheme>(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<DroneOutcome>> {
    let ctrl = match &plan.law {
        ControlLaw::Pid { vehicle, gains, .. } => Some(ControlParams::new(vehicle, gains)),
        ControlLaw::OpenLoop { .. } => None,
    };
    // A lane group runs until its last drone stops. Drones whose first fault comes at about
    // the same time crash at about the same time, so grouping them by it keeps the lanes busy
    // (a 10 s rotor-failure study: 76 % -> ~100 % of the lanes live). Lanes never interact, so
    // the grouping changes no result; outcomes go back to index order at the end.
    let faulty = {
        let f = &plan.scenario.faults;
        f.rotor_failure.is_some() || f.loss_of_effectiveness.is_some() || f.stuck_motor.is_some()
    };
    let order: Vec<u64> = if faulty {
        let mut keyed: Vec<(u32, u64)> = range
            .clone()
            .into_par_iter()
            .map(|i| (plan.first_fault_step(i), i))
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
            // Idle lanes repeat the last drone and are inactive from the start.
            let d: [&DroneSetup; W] = core::array::from_fn(|l| &setups[l.min(live - 1)]);
            let out = group::<N, M, S>(plan, ctrl.as_ref(), &d, live);
            progress(done.fetch_add(live as u64, Ordering::Relaxed) + live as u64);
            Ok(out)
        })
        .collect::<Result<_>>()?;
    let mut out: Vec<DroneOutcome> = parts.into_iter().flatten().collect();
    if faulty {
        out.par_sort_unstable_by_key(|o| o.index);
    }
    Ok(out)
}

/// Simulates drones `range` (global indices) in index order.
pub fn run(
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<DroneOutcome>> {
    match (plan.model, plan.integrator) {
        (ModelKind::Q, Integrator::Rk4) => run_with::<13, McQ, Rk4>(plan, range, progress),
        (ModelKind::Q, Integrator::Euler) => run_with::<13, McQ, Euler>(plan, range, progress),
        (ModelKind::Q, Integrator::SemiImplicitEuler) => {
            run_with::<13, McQ, SemiImplicitEuler>(plan, range, progress)
        }
        (ModelKind::B, Integrator::Rk4) => run_with::<12, McB, Rk4>(plan, range, progress),
        (ModelKind::B, Integrator::Euler) => run_with::<12, McB, Euler>(plan, range, progress),
        (ModelKind::B, Integrator::SemiImplicitEuler) => {
            run_with::<12, McB, SemiImplicitEuler>(plan, range, progress)
        }
        (ModelKind::A, Integrator::Rk4) => run_with::<12, McA, Rk4>(plan, range, progress),
        (ModelKind::A, Integrator::Euler) => run_with::<12, McA, Euler>(plan, range, progress),
        (ModelKind::A, Integrator::SemiImplicitEuler) => {
            run_with::<12, McA, SemiImplicitEuler>(plan, range, progress)
        }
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
}
