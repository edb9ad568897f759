//! Model A (seed 000, SPEC sec. 1): Newton-Euler with ZYX Euler angles, NED inertial frame, FRD
//! body frame, "+" rotor layout (1 front, 2 left, 3 rear, 4 right), motor speeds [rad/s] in.
//!
//! State `[x, y, z, vx, vy, vz, phi, theta, psi, p, q, r]`: position [m] and velocity [m/s] in
//! the inertial frame (z down), roll/pitch/yaw [rad], body rates [rad/s].

use super::description::{
    Axis, BlockKind, Frame, InputKind, Mixer, ModelDescription, ModelWgsl, NedCopies, ParamKind,
    ParamSet, WGSL_STATE12, WgslFile, axes3, wgsl_file,
};
use super::{Env, Reference, Twin};
use crate::lane::{Lane, sin_cos};
use crate::view::DroneState;
use glam::{DQuat, DVec3, EulerRot};
use nalgebra::{SVector, Vector3, Vector4};

/// State component names (oracle order).
pub const STATE_NAMES: [&str; 12] = [
    "x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r",
];
/// Parameter names (storage order; also model Q's).
pub const PARAM_NAMES: [&str; 14] = [
    "m",
    "g",
    "Ixx",
    "Iyy",
    "Izz",
    "l",
    "c_T",
    "c_Q",
    "D_v[0]",
    "D_v[1]",
    "D_v[2]",
    "D_omega[0]",
    "D_omega[1]",
    "D_omega[2]",
];
/// Index of the pitch angle theta.
pub const THETA: usize = 7;
const CONFIG: [bool; 12] = [
    true, true, true, false, false, false, true, true, true, false, false, false,
];

// ---- Description (what the rest of the crate reads about model A) ----

/// Units of [`STATE_NAMES`].
pub const STATE_UNITS: [&str; 12] = [
    "m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad", "rad", "rad/s", "rad/s", "rad/s",
];
/// Units of [`PARAM_NAMES`] (also model Q's).
pub const PARAM_UNITS: [&str; 14] = [
    "kg",
    "m/s^2",
    "kg m^2",
    "kg m^2",
    "kg m^2",
    "m",
    "N s^2/rad^2",
    "N m s^2/rad^2",
    "N s/m",
    "N s/m",
    "N s/m",
    "N m s/rad",
    "N m s/rad",
    "N m s/rad",
];

/// Model A's parameter set, [`crate::params::ParamsA`] (also model Q's).
pub static PARAMS: ParamSet = ParamSet {
    kind: ParamKind::A,
    names: &PARAM_NAMES,
    units: &PARAM_UNITS,
    from_a: |p| p.to_array().to_vec(),
    validate: |p, prefix| crate::params::ParamsA::from_array(p).validate(prefix),
    hover_input: |p| crate::params::ParamsA::from_array(p).hover_speed(),
};

/// Parameters and force/torque helpers of the models with [`PARAMS`] (A and Q).
pub const WGSL_PARAMS: WgslFile = wgsl_file!("params_a.wgsl");
/// The Monte Carlo kernel's view of the NED models (A and Q).
pub const WGSL_MC_NED: WgslFile = wgsl_file!("mc_ned.wgsl");

/// Model A as the rest of the crate reads it.
pub static DESCRIPTION: ModelDescription = ModelDescription {
    name: "a",
    state_names: &STATE_NAMES,
    state_units: &STATE_UNITS,
    blocks: &[0..3, 3..6, 6..9, 9..12],
    block_kinds: &[
        BlockKind::Position,
        BlockKind::Velocity,
        BlockKind::EulerAngles,
        BlockKind::BodyRates,
    ],
    frame: Frame::NedFrd,
    params: &PARAMS,
    input: InputKind::MotorSpeeds,
    mixer: Mixer::Plus,
    pitch_index: Some(THETA),
    tilt_limit_below: Some(1.5),
    ned: NedCopies {
        position: axes3(0),
        velocity: axes3(3),
        body_rates: Some(axes3(9)),
    },
    altitude: Axis::neg(2),
    from_model_a: |x| x.to_vec(),
    compose: |s| {
        let (phi, theta, psi) = s.euler;
        let mut x = s.position.to_vec();
        x.extend(s.velocity);
        x.extend([phi, theta, psi]);
        x.extend(s.rates);
        x
    },
    drone_state,
    golden_aux: true,
    wgsl: ModelWgsl {
        support: &[WGSL_STATE12, WGSL_PARAMS],
        derivative: wgsl_file!("model_a.wgsl"),
        mc: &[wgsl_file!("mc_model_a.wgsl"), WGSL_MC_NED],
    },
};

/// The typed view of a model A state.
fn drone_state(x: &[f64]) -> DroneState {
    let v3 = |k: usize| DVec3::new(x[k], x[k + 1], x[k + 2]);
    DroneState {
        position: v3(0),
        velocity: v3(3),
        attitude: DQuat::from_euler(EulerRot::ZYX, x[8], x[7], x[6]),
        body_rates: v3(9),
    }
}

// ---- Equations ----

/// Model A marker type; implements both [`Reference`] and [`Twin`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ModelA;

/// f64 reference (nalgebra), written for clarity.
pub mod reference {
    use super::*;
    use crate::params::ParamsA;

    /// Rotor thrusts `F_i = c_T w_i^2` [N] and reaction torques `T_i = c_Q w_i^2` [N m].
    pub fn rotor_forces(u: &Vector4<f64>, p: &ParamsA) -> (Vector4<f64>, Vector4<f64>) {
        let w2 = u.component_mul(u);
        (w2 * p.c_t, w2 * p.c_q)
    }

    /// Body torque `[l (F2 - F4), l (F1 - F3), T1 - T2 + T3 - T4]` [N m].
    pub fn body_torque(f: &Vector4<f64>, t: &Vector4<f64>, p: &ParamsA) -> Vector3<f64> {
        Vector3::new(
            p.l * (f[1] - f[3]),
            p.l * (f[0] - f[2]),
            t[0] - t[1] + t[2] - t[3],
        )
    }

    /// What acts on the vehicle besides nominal rotors in still air (Monte Carlo runs): per-rotor
    /// thrust and torque factors (manufacturing spread, faults), wind, external force and torque.
    /// [`Env::still`] changes nothing, bit for bit (factors 1, zeros added).
    #[derive(Clone, Copy, Debug, PartialEq)]
    pub struct Env {
        /// Thrust factor of each rotor (1 = nominal, 0 = failed).
        pub kt: Vector4<f64>,
        /// Reaction-torque factor of each rotor.
        pub kq: Vector4<f64>,
        /// Wind velocity in the inertial frame [m/s]; drag acts on `v - wind`.
        pub wind: Vector3<f64>,
        /// External force, inertial frame [N].
        pub force: Vector3<f64>,
        /// External torque, body frame [N m].
        pub torque: Vector3<f64>,
    }

    impl Env {
        /// Nominal rotors, still air, no external force.
        pub fn still() -> Self {
            Env {
                kt: Vector4::repeat(1.0),
                kq: Vector4::repeat(1.0),
                wind: Vector3::zeros(),
                force: Vector3::zeros(),
                torque: Vector3::zeros(),
            }
        }
    }

    /// `xdot = f_A(x, u, params)`, SPEC eqs. (4)-(7), in environment `env` (rotor factors, wind,
    /// external force/torque; [`Env::still`] for the plain dynamics).
    pub fn derivative(
        x: &SVector<f64, 12>,
        u: &Vector4<f64>,
        p: &ParamsA,
        env: &Env,
    ) -> SVector<f64, 12> {
        let v = Vector3::new(x[3], x[4], x[5]);
        let (phi, theta, psi) = (x[6], x[7], x[8]);
        let w = Vector3::new(x[9], x[10], x[11]);
        let (sph, cph) = phi.sin_cos();
        let (sth, cth) = theta.sin_cos();
        let (sps, cps) = psi.sin_cos();
        // One division per evaluation: reciprocals, then products (same in the twin and WGSL).
        let inv_cth = 1.0 / cth;
        let tth = sth * inv_cth;

        let (f, t) = rotor_forces(u, p);
        let (f, t) = (f.component_mul(&env.kt), t.component_mul(&env.kq));
        let f_l = f[0] + f[1] + f[2] + f[3];
        let tau = body_torque(&f, &t, p) + env.torque;
        // Third column of R = Rz(psi) Ry(theta) Rx(phi): the body z axis in the inertial frame.
        let re3 = Vector3::new(
            cph * sth * cps + sph * sps,
            cph * sth * sps - sph * cps,
            cph * cth,
        );
        let d_v = Vector3::from(p.d_v);
        let gravity = Vector3::new(0.0, 0.0, p.g);
        let inv_m = 1.0 / p.m;
        let v_air = v - env.wind;
        let v_dot =
            gravity - re3 * (f_l * inv_m) - d_v.component_mul(&v_air) * inv_m + env.force * inv_m;

        let eta_dot = Vector3::new(
            w[0] + sph * tth * w[1] + cph * tth * w[2],
            cph * w[1] - sph * w[2],
            (sph * w[1] + cph * w[2]) * inv_cth,
        );
        let inv_inertia = Vector3::new(1.0 / p.ixx, 1.0 / p.iyy, 1.0 / p.izz);
        let d_w = Vector3::from(p.d_omega);
        let gyro = Vector3::new(
            (p.iyy - p.izz) * w[1] * w[2],
            (p.izz - p.ixx) * w[2] * w[0],
            (p.ixx - p.iyy) * w[0] * w[1],
        );
        let w_dot = (tau + gyro - d_w.component_mul(&w)).component_mul(&inv_inertia);

        let mut xdot = SVector::<f64, 12>::zeros();
        xdot.fixed_rows_mut::<3>(0).copy_from(&v);
        xdot.fixed_rows_mut::<3>(3).copy_from(&v_dot);
        xdot.fixed_rows_mut::<3>(6).copy_from(&eta_dot);
        xdot.fixed_rows_mut::<3>(9).copy_from(&w_dot);
        xdot
    }

    /// Total energy `m|v|^2/2 + w.I w/2 - m g z` [J] (z down), conserved without input and drag.
    pub fn energy(x: &SVector<f64, 12>, p: &ParamsA) -> f64 {
        let v2 = x[3] * x[3] + x[4] * x[4] + x[5] * x[5];
        let rot = p.ixx * x[9] * x[9] + p.iyy * x[10] * x[10] + p.izz * x[11] * x[11];
        0.5 * p.m * v2 + 0.5 * rot - p.m * p.g * x[2]
    }

    /// Rotation body -> inertial `Rz(psi) Ry(theta) Rx(phi)`.
    pub fn rotation(phi: f64, theta: f64, psi: f64) -> nalgebra::Rotation3<f64> {
        nalgebra::Rotation3::from_euler_angles(phi, theta, psi)
    }

    /// Inertial angular momentum `R I w` [kg m^2/s], conserved without input and drag.
    pub fn angular_momentum(x: &SVector<f64, 12>, p: &ParamsA) -> Vector3<f64> {
        let r = rotation(x[6], x[7], x[8]);
        r * Vector3::new(p.ixx * x[9], p.iyy * x[10], p.izz * x[11])
    }
}

impl Reference<12> for ModelA {
    type Params = crate::params::ParamsA;
    fn params(p: &[f64]) -> Self::Params {
        crate::params::ParamsA::from_array(p)
    }
    fn derivative(
        x: &SVector<f64, 12>,
        u: &Vector4<f64>,
        p: &Self::Params,
        env: &Env,
    ) -> SVector<f64, 12> {
        reference::derivative(x, u, p, env)
    }
    const CONFIG: [bool; 12] = CONFIG;
}

/// f32 twin over lanes; `shaders/model_a.wgsl` is its transcription.
pub mod twin {
    use super::*;

    /// Model A parameters, one value per lane (field order = [`PARAM_NAMES`]).
    #[derive(Clone, Copy, Debug)]
    pub struct ParamsA<R> {
        /// Mass [kg].
        pub m: R,
        /// Gravity [m/s^2].
        pub g: R,
        /// Inertia [kg m^2].
        pub ixx: R,
        /// Inertia [kg m^2].
        pub iyy: R,
        /// Inertia [kg m^2].
        pub izz: R,
        /// Arm [m].
        pub l: R,
        /// Thrust coefficient [N s^2].
        pub c_t: R,
        /// Torque coefficient [N m s^2].
        pub c_q: R,
        /// Linear drag [N s/m].
        pub d_v: [R; 3],
        /// Angular drag [N m s/rad].
        pub d_omega: [R; 3],
        /// `1 / m` [1/kg], computed once per load.
        pub inv_m: R,
        /// `1 / I` per axis [1/(kg m^2)], computed once per load.
        pub inv_i: [R; 3],
    }

    /// Builds [`ParamsA`] from the 14 parameter columns.
    #[inline(always)]
    pub fn params<R: Lane>(p: &[R]) -> ParamsA<R> {
        ParamsA {
            m: p[0],
            g: p[1],
            ixx: p[2],
            iyy: p[3],
            izz: p[4],
            l: p[5],
            c_t: p[6],
            c_q: p[7],
            d_v: [p[8], p[9], p[10]],
            d_omega: [p[11], p[12], p[13]],
            inv_m: R::splat(1.0) / p[0],
            inv_i: [
                R::splat(1.0) / p[2],
                R::splat(1.0) / p[3],
                R::splat(1.0) / p[4],
            ],
        }
    }

    /// Rotor thrusts [N] and reaction torques [N m].
    #[inline(always)]
    pub fn rotor_forces<R: Lane>(u: &[R; 4], p: &ParamsA<R>) -> ([R; 4], [R; 4]) {
        let w2 = [u[0] * u[0], u[1] * u[1], u[2] * u[2], u[3] * u[3]];
        (w2.map(|w| w * p.c_t), w2.map(|w| w * p.c_q))
    }

    /// Body torque [N m].
    #[inline(always)]
    pub fn body_torque<R: Lane>(f: &[R; 4], t: &[R; 4], p: &ParamsA<R>) -> [R; 3] {
        [
            p.l * (f[1] - f[3]),
            p.l * (f[0] - f[2]),
            t[0] - t[1] + t[2] - t[3],
        ]
    }

    /// Rate of change of the body rates (Euler's equations with drag), shared with model Q.
    #[inline(always)]
    pub fn body_rate_dot<R: Lane>(w: [R; 3], tau: [R; 3], p: &ParamsA<R>) -> [R; 3] {
        [
            (tau[0] + (p.iyy - p.izz) * w[1] * w[2] - p.d_omega[0] * w[0]) * p.inv_i[0],
            (tau[1] + (p.izz - p.ixx) * w[2] * w[0] - p.d_omega[1] * w[1]) * p.inv_i[1],
            (tau[2] + (p.ixx - p.iyy) * w[0] * w[1] - p.d_omega[2] * w[2]) * p.inv_i[2],
        ]
    }

    /// Translational acceleration given the body z axis `re3` [m/s^2], shared with model Q.
    #[inline(always)]
    pub fn linear_accel<R: Lane>(v: [R; 3], re3: [R; 3], f_l: R, p: &ParamsA<R>) -> [R; 3] {
        let a = f_l * p.inv_m;
        [
            -(re3[0] * a) - p.d_v[0] * v[0] * p.inv_m,
            -(re3[1] * a) - p.d_v[1] * v[1] * p.inv_m,
            p.g - re3[2] * a - p.d_v[2] * v[2] * p.inv_m,
        ]
    }

    /// Twin of [`reference::Env`]: hooks the derivative calls at the same points. [`Still`]
    /// returns its inputs, so the plain derivative costs nothing extra.
    pub trait Env<R: Lane> {
        /// Per-rotor factors on thrusts `f` [N] and reaction torques `t` [N m].
        fn rotors(&self, f: [R; 4], t: [R; 4]) -> ([R; 4], [R; 4]);
        /// Body torque plus the external torque [N m].
        fn torque(&self, tau: [R; 3]) -> [R; 3];
        /// Velocity the drag acts on: `v - wind` [m/s].
        fn airspeed(&self, v: [R; 3]) -> [R; 3];
        /// Acceleration plus external force x `inv_m` [m/s^2].
        fn accel(&self, a: [R; 3], inv_m: R) -> [R; 3];
    }

    /// Nominal rotors in still air.
    #[derive(Clone, Copy, Debug, Default)]
    pub struct Still;

    impl<R: Lane> Env<R> for Still {
        #[inline(always)]
        fn rotors(&self, f: [R; 4], t: [R; 4]) -> ([R; 4], [R; 4]) {
            (f, t)
        }
        #[inline(always)]
        fn torque(&self, tau: [R; 3]) -> [R; 3] {
            tau
        }
        #[inline(always)]
        fn airspeed(&self, v: [R; 3]) -> [R; 3] {
            v
        }
        #[inline(always)]
        fn accel(&self, a: [R; 3], _inv_m: R) -> [R; 3] {
            a
        }
    }

    /// `xdot = f_A(x, u, params)` with the hooks of `e` ([`Still`] for the plain dynamics),
    /// same operations as [`reference::derivative`].
    #[inline(always)]
    pub fn derivative<R: Lane, E: Env<R>>(
        x: &[R; 12],
        u: &[R; 4],
        p: &ParamsA<R>,
        e: &E,
    ) -> [R; 12] {
        let v = [x[3], x[4], x[5]];
        let w = [x[9], x[10], x[11]];
        let (sph, cph) = sin_cos(x[6]);
        let (sth, cth) = sin_cos(x[7]);
        let (sps, cps) = sin_cos(x[8]);
        let inv_cth = R::splat(1.0) / cth;
        let tth = sth * inv_cth;

        let (f, t) = rotor_forces(u, p);
        let (f, t) = e.rotors(f, t);
        let f_l = f[0] + f[1] + f[2] + f[3];
        let tau = e.torque(body_torque(&f, &t, p));
        let re3 = [
            cph * sth * cps + sph * sps,
            cph * sth * sps - sph * cps,
            cph * cth,
        ];
        let v_dot = e.accel(linear_accel(e.airspeed(v), re3, f_l, p), p.inv_m);
        let eta_dot = [
            w[0] + sph * tth * w[1] + cph * tth * w[2],
            cph * w[1] - sph * w[2],
            (sph * w[1] + cph * w[2]) * inv_cth,
        ];
        let w_dot = body_rate_dot(w, tau, p);
        [
            v[0], v[1], v[2], v_dot[0], v_dot[1], v_dot[2], eta_dot[0], eta_dot[1], eta_dot[2],
            w_dot[0], w_dot[1], w_dot[2],
        ]
    }
}

impl Twin<12> for ModelA {
    type Params<R: Lane> = twin::ParamsA<R>;
    #[inline(always)]
    fn params<R: Lane>(p: &[R]) -> Self::Params<R> {
        twin::params(p)
    }
    #[inline(always)]
    fn derivative<R: Lane, E: twin::Env<R>>(
        x: &[R; 12],
        u: &[R; 4],
        p: &Self::Params<R>,
        e: &E,
    ) -> [R; 12] {
        twin::derivative(x, u, p, e)
    }
    const CONFIG: [bool; 12] = CONFIG;
}

/// Model A as the f64 engine needs it besides its derivative ([`crate::engine::reference`]'s
/// `McModel`): parameters from a drone's vehicle, the controller's view, altitude, tilt, mixer.
mod mc_reference {
    use super::ModelA;
    use crate::control::ControlVehicle;
    use crate::control::reference::mix;
    use crate::engine::reference::{CtrlView, McModel, view_ned};
    use crate::params::ParamsA;
    use nalgebra::{SVector, Vector3, Vector4};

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
}

/// Model A as the f32 engines need it besides its derivative ([`crate::engine::cpu::McTwin`]):
/// twin of [`mc_reference`].
mod mc_twin {
    use super::ModelA;
    use crate::control::twin::{ControlParams, mix};
    use crate::engine::cpu::{CtrlView, McTwin, rotation_from_euler};
    use crate::lane::{Lane, sin_cos};

    type V3<R> = [R; 3];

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
}
