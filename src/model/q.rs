//! Model Q: model A's physics (NED, FRD, "+" layout, motor speeds in, same parameters) with the
//! attitude held as a unit quaternion, body -> inertial, stored `[qx, qy, qz, qw]`. No Euler
//! singularity: a vehicle may tumble through |theta| = pi/2. No trigonometry at all.
//!
//! State `[x, y, z, vx, vy, vz, qx, qy, qz, qw, p, q, r]`. The quaternion is renormalised after
//! every step (`post_step`), in every integrator and every backend.

use super::a;
use super::description::{
    Axis, BlockKind, Frame, InputKind, Mixer, ModelDescription, ModelWgsl, NedCopies, axes3,
    wgsl_file,
};
use super::{Env, Reference, Twin};
use crate::lane::Lane;
use crate::view::DroneState;
use glam::{DQuat, DVec3};
use nalgebra::{Quaternion, SVector, UnitQuaternion, Vector3, Vector4};

/// State component names.
pub const STATE_NAMES: [&str; 13] = [
    "x", "y", "z", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "p", "q", "r",
];
const CONFIG: [bool; 13] = [
    true, true, true, false, false, false, true, true, true, true, false, false, false,
];

// ---- Description (what the rest of the crate reads about model Q) ----

/// Units of [`STATE_NAMES`].
pub const STATE_UNITS: [&str; 13] = [
    "m", "m", "m", "m/s", "m/s", "m/s", "1", "1", "1", "1", "rad/s", "rad/s", "rad/s",
];

/// Model Q as the rest of the crate reads it.
pub static DESCRIPTION: ModelDescription = ModelDescription {
    name: "q",
    state_names: &STATE_NAMES,
    state_units: &STATE_UNITS,
    blocks: &[0..3, 3..6, 6..10, 10..13],
    block_kinds: &[
        BlockKind::Position,
        BlockKind::Velocity,
        BlockKind::Quaternion,
        BlockKind::BodyRates,
    ],
    frame: Frame::NedFrd,
    params: &a::PARAMS,
    input: InputKind::MotorSpeeds,
    mixer: Mixer::Plus,
    pitch_index: None,
    tilt_limit_below: None,
    ned: NedCopies {
        position: axes3(0),
        velocity: axes3(3),
        body_rates: Some(axes3(10)),
    },
    altitude: Axis::neg(2),
    from_model_a: |x| from_model_a(x).to_vec(),
    compose: |s| {
        let (phi, theta, psi) = s.euler;
        let mut x = s.position.to_vec();
        x.extend(s.velocity);
        x.extend(quaternion_from_euler(phi, theta, psi));
        x.extend(s.rates);
        x
    },
    drone_state,
    // The oracle gives intermediate values for the seed models only.
    golden_aux: false,
    wgsl: ModelWgsl {
        // Q has its own state I/O, in model_q.wgsl.
        support: &[a::WGSL_PARAMS],
        derivative: wgsl_file!("model_q.wgsl"),
        mc: &[wgsl_file!("mc_model_q.wgsl"), a::WGSL_MC_NED],
    },
};

/// The typed view of a model Q state (the quaternion normalised).
fn drone_state(x: &[f64]) -> DroneState {
    let v3 = |k: usize| DVec3::new(x[k], x[k + 1], x[k + 2]);
    DroneState {
        position: v3(0),
        velocity: v3(3),
        attitude: DQuat::from_xyzw(x[6], x[7], x[8], x[9]).normalize(),
        body_rates: v3(10),
    }
}

// ---- Equations ----

/// Model Q marker type; implements both [`Reference`] and [`Twin`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ModelQ;

/// Quaternion `[qx, qy, qz, qw]` of the ZYX Euler angles `(phi, theta, psi)` [rad].
pub fn quaternion_from_euler(phi: f64, theta: f64, psi: f64) -> [f64; 4] {
    let q = UnitQuaternion::from_euler_angles(phi, theta, psi);
    [q.i, q.j, q.k, q.w]
}

/// ZYX Euler angles `(phi, theta, psi)` [rad] of a quaternion `[qx, qy, qz, qw]` (normalised
/// first); psi in (-pi, pi].
pub fn euler_from_quaternion(q: [f64; 4]) -> (f64, f64, f64) {
    let uq = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
    uq.euler_angles()
}

/// Model A state from a model Q state (attitude as Euler angles, psi in (-pi, pi]).
pub fn to_model_a(x: &[f64]) -> [f64; 12] {
    let (phi, theta, psi) = euler_from_quaternion([x[6], x[7], x[8], x[9]]);
    [
        x[0], x[1], x[2], x[3], x[4], x[5], phi, theta, psi, x[10], x[11], x[12],
    ]
}

/// Model Q state from a model A state.
pub fn from_model_a(x: &[f64]) -> [f64; 13] {
    let q = quaternion_from_euler(x[6], x[7], x[8]);
    [
        x[0], x[1], x[2], x[3], x[4], x[5], q[0], q[1], q[2], q[3], x[9], x[10], x[11],
    ]
}

/// f64 reference (nalgebra), written for clarity.
pub mod reference {
    use super::*;
    use crate::model::a::reference::{Env, body_torque, rotor_forces};
    use crate::params::ParamsA;

    /// The attitude as a nalgebra quaternion (not renormalised).
    pub fn attitude(x: &SVector<f64, 13>) -> Quaternion<f64> {
        Quaternion::new(x[9], x[6], x[7], x[8])
    }

    /// `xdot = f_Q(x, u, params)`: model A's forces, `qdot = q (x) (w, 0) / 2`, with rotor
    /// factors, wind and external force/torque from `env` ([`Env::still`] for the plain
    /// dynamics).
    pub fn derivative(
        x: &SVector<f64, 13>,
        u: &Vector4<f64>,
        p: &ParamsA,
        env: &Env,
    ) -> SVector<f64, 13> {
        let v = Vector3::new(x[3], x[4], x[5]);
        let w = Vector3::new(x[10], x[11], x[12]);
        let q = attitude(x);
        let (f, t) = rotor_forces(u, p);
        let (f, t) = (f.component_mul(&env.kt), t.component_mul(&env.kq));
        let f_l = f[0] + f[1] + f[2] + f[3];
        let tau = body_torque(&f, &t, p) + env.torque;
        // Third column of the rotation matrix of q (not assumed unit beyond the step).
        let (qx, qy, qz, qw) = (q.i, q.j, q.k, q.w);
        let re3 = Vector3::new(
            2.0 * (qx * qz + qw * qy),
            2.0 * (qy * qz - qw * qx),
            1.0 - 2.0 * (qx * qx + qy * qy),
        );
        let d_v = Vector3::from(p.d_v);
        let gravity = Vector3::new(0.0, 0.0, p.g);
        let inv_m = 1.0 / p.m;
        let v_air = v - env.wind;
        let v_dot =
            gravity - re3 * (f_l * inv_m) - d_v.component_mul(&v_air) * inv_m + env.force * inv_m;
        let q_dot = q * Quaternion::from_imag(w) * 0.5;
        let inv_inertia = Vector3::new(1.0 / p.ixx, 1.0 / p.iyy, 1.0 / p.izz);
        let d_w = Vector3::from(p.d_omega);
        let gyro = Vector3::new(
            (p.iyy - p.izz) * w[1] * w[2],
            (p.izz - p.ixx) * w[2] * w[0],
            (p.ixx - p.iyy) * w[0] * w[1],
        );
        let w_dot = (tau + gyro - d_w.component_mul(&w)).component_mul(&inv_inertia);
        let mut xdot = SVector::<f64, 13>::zeros();
        xdot.fixed_rows_mut::<3>(0).copy_from(&v);
        xdot.fixed_rows_mut::<3>(3).copy_from(&v_dot);
        xdot[6] = q_dot.i;
        xdot[7] = q_dot.j;
        xdot[8] = q_dot.k;
        xdot[9] = q_dot.w;
        xdot.fixed_rows_mut::<3>(10).copy_from(&w_dot);
        xdot
    }

    /// Renormalises the quaternion.
    pub fn normalize_attitude(x: &mut SVector<f64, 13>) {
        // One division, four products (the twin and the kernel do the same).
        let inv_n = 1.0 / (x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9]).sqrt();
        for i in 6..10 {
            x[i] *= inv_n;
        }
    }

    /// Total energy [J] (z down), conserved without input and drag.
    pub fn energy(x: &SVector<f64, 13>, p: &ParamsA) -> f64 {
        let v2 = x[3] * x[3] + x[4] * x[4] + x[5] * x[5];
        let rot = p.ixx * x[10] * x[10] + p.iyy * x[11] * x[11] + p.izz * x[12] * x[12];
        0.5 * p.m * v2 + 0.5 * rot - p.m * p.g * x[2]
    }

    /// Inertial angular momentum `R I w` [kg m^2/s].
    pub fn angular_momentum(x: &SVector<f64, 13>, p: &ParamsA) -> Vector3<f64> {
        let r = UnitQuaternion::from_quaternion(attitude(x));
        r * Vector3::new(p.ixx * x[10], p.iyy * x[11], p.izz * x[12])
    }
}

impl Reference<13> for ModelQ {
    type Params = crate::params::ParamsA;
    fn params(p: &[f64]) -> Self::Params {
        crate::params::ParamsA::from_array(p)
    }
    fn derivative(
        x: &SVector<f64, 13>,
        u: &Vector4<f64>,
        p: &Self::Params,
        env: &Env,
    ) -> SVector<f64, 13> {
        reference::derivative(x, u, p, env)
    }
    fn post_step(x: &mut SVector<f64, 13>) {
        reference::normalize_attitude(x);
    }
    const CONFIG: [bool; 13] = CONFIG;
}

/// f32 twin over lanes; `shaders/model_q.wgsl` is its transcription.
pub mod twin {
    use super::*;
    use crate::model::a::twin::{
        Env, ParamsA, body_rate_dot, body_torque, linear_accel, rotor_forces,
    };

    /// `xdot = f_Q(x, u, params)` with the hooks of `e` ([`Still`](crate::model::Still) for the plain
    /// dynamics), same operations as [`reference::derivative`].
    #[inline(always)]
    pub fn derivative<R: Lane, E: Env<R>>(
        x: &[R; 13],
        u: &[R; 4],
        p: &ParamsA<R>,
        e: &E,
    ) -> [R; 13] {
        let v = [x[3], x[4], x[5]];
        let (qx, qy, qz, qw) = (x[6], x[7], x[8], x[9]);
        let w = [x[10], x[11], x[12]];
        let (f, t) = rotor_forces(u, p);
        let (f, t) = e.rotors(f, t);
        let f_l = f[0] + f[1] + f[2] + f[3];
        let tau = e.torque(body_torque(&f, &t, p));
        let two = R::splat(2.0);
        let re3 = [
            two * (qx * qz + qw * qy),
            two * (qy * qz - qw * qx),
            R::splat(1.0) - two * (qx * qx + qy * qy),
        ];
        let v_dot = e.accel(linear_accel(e.airspeed(v), re3, f_l, p), p.inv_m);
        // q (x) (w, 0) / 2: vector part qw w + qv x w, scalar part -qv . w.
        let half = R::splat(0.5);
        let q_dot = [
            (qw * w[0] + (qy * w[2] - qz * w[1])) * half,
            (qw * w[1] + (qz * w[0] - qx * w[2])) * half,
            (qw * w[2] + (qx * w[1] - qy * w[0])) * half,
            -(qx * w[0] + qy * w[1] + qz * w[2]) * half,
        ];
        let w_dot = body_rate_dot(w, tau, p);
        [
            v[0], v[1], v[2], v_dot[0], v_dot[1], v_dot[2], q_dot[0], q_dot[1], q_dot[2], q_dot[3],
            w_dot[0], w_dot[1], w_dot[2],
        ]
    }

    /// Renormalises the quaternion.
    #[inline(always)]
    pub fn normalize_attitude<R: Lane>(x: &mut [R; 13]) {
        let inv_n = R::splat(1.0) / (x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9]).sqrt();
        for c in &mut x[6..10] {
            *c = *c * inv_n;
        }
    }
}

impl Twin<13> for ModelQ {
    type Params<R: Lane> = crate::model::a::twin::ParamsA<R>;
    #[inline(always)]
    fn params<R: Lane>(p: &[R]) -> Self::Params<R> {
        crate::model::a::twin::params(p)
    }
    #[inline(always)]
    fn derivative<R: Lane, E: crate::model::a::twin::Env<R>>(
        x: &[R; 13],
        u: &[R; 4],
        p: &Self::Params<R>,
        e: &E,
    ) -> [R; 13] {
        twin::derivative(x, u, p, e)
    }
    #[inline(always)]
    fn post_step<R: Lane>(x: &mut [R; 13]) {
        twin::normalize_attitude(x);
    }
    const CONFIG: [bool; 13] = CONFIG;
}

/// Model Q as the f64 engine needs it besides its derivative ([`crate::engine::reference`]'s
/// `McModel`): parameters from a drone's vehicle, the controller's view, altitude, tilt, mixer.
mod mc_reference {
    use super::ModelQ;
    use crate::control::ControlVehicle;
    use crate::control::reference::mix;
    use crate::engine::reference::{CtrlView, McModel, view_ned};
    use crate::params::ParamsA;
    use nalgebra::{Matrix3, SVector, Vector3, Vector4};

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
}

/// Model Q as the f32 engines need it besides its derivative ([`crate::engine::cpu::McTwin`]):
/// twin of [`mc_reference`].
mod mc_twin {
    use super::ModelQ;
    use crate::control::twin::{ControlParams, mix, rotation_from_quaternion};
    use crate::engine::cpu::{CtrlView, McTwin};
    use crate::lane::Lane;
    use crate::model::a::ModelA;

    type V3<R> = [R; 3];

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
}
