//! f32 twin of the Monte Carlo engine over SIMD lanes ([`crate::lane::Lane`]): one lane group of
//! drones is simulated from the first step to the last in registers, rayon spreads the groups
//! over the cores. Same steps, names and order of operations as [`super::reference`];
//! `shaders/mc.wgsl` transcribes it.

use crate::control::twin::ControlParams;
use crate::lane::{Lane, sin_cos};
use crate::laws::{LawTwin, TwinPlant};
use crate::mc::Plan;
use crate::model::Twin;
use crate::model::a::twin::Env;
use crate::rng;

/// Wide lane type of the CPU engine: 16 drones per instruction on AVX-512, 8 elsewhere
/// (where `wide::f32x16` would be emulated with two or four narrower registers).
#[cfg(target_feature = "avx512f")]
pub(crate) type Wide = wide::f32x16;
#[cfg(not(target_feature = "avx512f"))]
pub(crate) type Wide = wide::f32x8;

/// The one model x integrator dispatch of the CPU engine: `$f::<N, M, S>(args...)` with the
/// state length `N`, model `M` and scheme `S` of `($model, $integrator)`, the model through
/// the registry's [`with_model!`](crate::model::with_model). Studies, the stepping API and the
/// plain plan all enter through it.
macro_rules! dispatch {
    ($model:expr, $integrator:expr, $f:ident ( $($arg:expr),* $(,)? )) => {
        crate::model::with_model!($model, |N, M| match $integrator {
            Integrator::Rk4 => $f::<N, M, Rk4>($($arg),*),
            Integrator::Euler => $f::<N, M, Euler>($($arg),*),
            Integrator::SemiImplicitEuler => $f::<N, M, SemiImplicitEuler>($($arg),*),
        })
    };
}

mod plain;
mod resident;
mod step;
mod study;

pub(crate) use plain::{held, held_derivatives};

/// What runs the numbers on `threads` worker threads, e.g. `cpu (f32, 8 lanes, 2 threads)`.
pub(crate) fn describe(threads: usize) -> String {
    format!("cpu (f32, {W} lanes, {threads} threads)")
}
pub(crate) use resident::resident;
pub(crate) use study::lane_bytes_per_drone;
pub use study::run;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::twin::{mix, mix_x};
    use crate::model::ModelKind;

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
        for model in ModelKind::ALL {
            crate::model::with_model!(model, |N, M| check_description::<N, M>(model));
        }
    }
}
