//! Model B (seed 001, corrected; SPEC sec. 2): Euler-Lagrange in generalized coordinates
//! `q = [X, Y, Z, psi, theta, phi]`, Z up, FLU body frame, "x" rotor layout
//! (1 front-left, 2 rear-left, 3 front-right, 4 rear-right), rotor thrusts [N] in.
//!
//! State `[X, Y, Z, psi, theta, phi, Xdot, Ydot, Zdot, psidot, thetadot, phidot]`: position [m],
//! ZYX angles [rad], inertial velocity [m/s] and **Euler-angle rates** [rad/s].
//!
//! Both implementations evaluate the accelerations through the Newton-Euler route of SPEC sec.
//! 2.5: the Lagrangian solve `M_rot^-1 (Q - h)` is the same mathematics but loses up to 7 digits
//! near |theta| = pi/2 (SPEC sec. 7). The reference also exposes `M_rot`, `h` and `Q`.

use super::description::{
    Axis, BlockKind, Frame, InputKind, Mixer, ModelDescription, ModelWgsl, NedCopies, ParamKind,
    ParamSet, WGSL_STATE12, wgsl_file,
};
use super::{Env, Reference, Twin};
use crate::lane::{Lane, sin_cos};
use crate::view::DroneState;
use glam::{DQuat, DVec3, EulerRot};
use nalgebra::{Matrix3, SVector, Vector3, Vector4, Vector6};

/// State component names (oracle order).
pub const STATE_NAMES: [&str; 12] = [
    "X", "Y", "Z", "psi", "theta", "phi", "Xdot", "Ydot", "Zdot", "psidot", "thetadot", "phidot",
];
/// Parameter names (storage order).
pub const PARAM_NAMES: [&str; 8] = ["m", "g", "Ixx", "Iyy", "Izz", "a", "b", "k_Q"];
/// Index of the pitch angle theta.
pub const THETA: usize = 4;
const CONFIG: [bool; 12] = [
    true, true, true, true, true, true, false, false, false, false, false, false,
];

/// Model B state of the same motion as a model A state (NED, FRD, Euler angles, body rates):
/// `S = diag(1, -1, -1)` flips y and z of positions, velocities and body rates, the angles
/// become `(psi, theta, phi)_B = (-psi, -theta, phi)`, and the Euler-angle rates follow from the
/// FLU body rates through `W^-1`.
pub fn from_model_a(x: &[f64]) -> [f64; 12] {
    let (phi, theta, psi) = (x[6], -x[7], -x[8]);
    let w = [x[9], -x[10], -x[11]];
    let (sth, cth) = theta.sin_cos();
    let (sph, cph) = phi.sin_cos();
    let psid = (sph * w[1] + cph * w[2]) / cth;
    let thd = cph * w[1] - sph * w[2];
    let phid = w[0] + sph * sth / cth * w[1] + cph * sth / cth * w[2];
    [
        x[0], -x[1], -x[2], psi, theta, phi, x[3], -x[4], -x[5], psid, thd, phid,
    ]
}

// ---- Description (what the rest of the crate reads about model B) ----

/// Units of [`STATE_NAMES`].
pub const STATE_UNITS: [&str; 12] = [
    "m", "m", "m", "rad", "rad", "rad", "m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s",
];
/// Units of [`PARAM_NAMES`] (`k_Q = c_Q / c_T` is a length).
pub const PARAM_UNITS: [&str; 8] = ["kg", "m/s^2", "kg m^2", "kg m^2", "kg m^2", "m", "m", "m"];

/// Model B's parameter set, [`crate::params::ParamsB`].
pub static PARAMS: ParamSet = ParamSet {
    kind: ParamKind::B,
    names: &PARAM_NAMES,
    units: &PARAM_UNITS,
    from_a: |p| p.to_b().to_array().to_vec(),
    validate: |p, prefix| crate::params::ParamsB::from_array(p).validate(prefix),
    hover_input: |p| crate::params::ParamsB::from_array(p).hover_thrust(),
};

/// Model B as the rest of the crate reads it.
pub static DESCRIPTION: ModelDescription = ModelDescription {
    name: "b",
    state_names: &STATE_NAMES,
    state_units: &STATE_UNITS,
    blocks: &[0..3, 3..6, 6..9, 9..12],
    block_kinds: &[
        BlockKind::Position,
        BlockKind::EulerAngles,
        BlockKind::Velocity,
        BlockKind::EulerRates,
    ],
    frame: Frame::ZUpFlu,
    params: &PARAMS,
    input: InputKind::RotorThrusts,
    mixer: Mixer::X,
    pitch_index: Some(THETA),
    tilt_limit_below: Some(1.5),
    // S = diag(1, -1, -1) takes Z up to NED.
    ned: NedCopies {
        position: [Axis::of(0), Axis::neg(1), Axis::neg(2)],
        velocity: [Axis::of(6), Axis::neg(7), Axis::neg(8)],
        body_rates: None,
    },
    altitude: Axis::of(2),
    from_model_a: |x| from_model_a(x).to_vec(),
    compose: |s| {
        let (phi, theta, psi) = s.euler;
        let mut x = s.position.to_vec();
        x.extend([psi, theta, phi]);
        x.extend(s.velocity);
        x.extend(s.rates);
        x
    },
    drone_state,
    golden_aux: true,
    wgsl: ModelWgsl {
        support: &[WGSL_STATE12],
        derivative: wgsl_file!("model_b.wgsl"),
        mc: &[wgsl_file!("mc_model_b.wgsl")],
    },
};

/// The typed NED / FRD view of a model B state.
fn drone_state(x: &[f64]) -> DroneState {
    let v3 = |k: usize| DVec3::new(x[k], x[k + 1], x[k + 2]);
    // S = diag(1, -1, -1) takes Z-up / FLU to NED / FRD; the angles become
    // (phi, theta, psi)_A = (phi, -theta, -psi)_B (the inverse of `from_model_a`).
    let flip = |v: DVec3| DVec3::new(v.x, -v.y, -v.z);
    let (psi, theta, phi) = (x[3], x[4], x[5]);
    let (psid, thd, phid) = (x[9], x[10], x[11]);
    let (sth, cth) = theta.sin_cos();
    let (sph, cph) = phi.sin_cos();
    // FLU body rates from the Euler-angle rates: w = W(phi, theta) [psid, thd, phid].
    let w = DVec3::new(
        phid - sth * psid,
        cph * thd + sph * cth * psid,
        -sph * thd + cph * cth * psid,
    );
    DroneState {
        position: flip(v3(0)),
        velocity: flip(v3(6)),
        attitude: DQuat::from_euler(EulerRot::ZYX, -psi, -theta, phi),
        body_rates: flip(w),
    }
}

// ---- Equations ----

/// Model B marker type; implements both [`Reference`] and [`Twin`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ModelB;

/// f64 reference (nalgebra), written for clarity.
pub mod reference {
    use super::*;
    pub use crate::model::a::reference::Env;
    use crate::params::ParamsB;

    /// Body torque `[b/2 (F1+F2-F3-F4), -a/2 (F1-F2+F3-F4), k_Q (F1-F2-F3+F4)]` [N m].
    pub fn body_torque(u: &Vector4<f64>, p: &ParamsB) -> Vector3<f64> {
        body_torque_ft(u, u, p)
    }

    /// [`body_torque`] from thrusts `f` (roll, pitch) and the thrusts `t` whose reaction torque
    /// makes the yaw (equal without rotor factors).
    pub fn body_torque_ft(f: &Vector4<f64>, t: &Vector4<f64>, p: &ParamsB) -> Vector3<f64> {
        Vector3::new(
            p.b / 2.0 * (f[0] + f[1] - f[2] - f[3]),
            -(p.a / 2.0) * (f[0] - f[1] + f[2] - f[3]),
            p.k_q * (t[0] - t[1] - t[2] + t[3]),
        )
    }

    /// `W(q)`: body angular velocity = `W [psidot, thetadot, phidot]`.
    pub fn euler_rate_matrix(theta: f64, phi: f64) -> Matrix3<f64> {
        let (sth, cth) = theta.sin_cos();
        let (sph, cph) = phi.sin_cos();
        Matrix3::new(-sth, 0.0, 1.0, cth * sph, cph, 0.0, cth * cph, -sph, 0.0)
    }

    /// Angular block of the mass matrix `M_rot(q)` (rows/cols psi, theta, phi) [kg m^2].
    pub fn mass_matrix_rot(x: &SVector<f64, 12>, p: &ParamsB) -> Matrix3<f64> {
        let w = euler_rate_matrix(x[4], x[5]);
        w.transpose() * Matrix3::from_diagonal(&Vector3::new(p.ixx, p.iyy, p.izz)) * w
    }

    /// Coriolis/centrifugal vector `h = C(q, qdot) qdot` for psi, theta, phi [N m] (SPEC 2.4).
    pub fn coriolis(x: &SVector<f64, 12>, p: &ParamsB) -> Vector3<f64> {
        let (sth, cth) = x[4].sin_cos();
        let (sph, cph) = x[5].sin_cos();
        let (psid, thd, phid) = (x[9], x[10], x[11]);
        let d = p.iyy - p.izz;
        let c2ph = (2.0 * x[5]).cos();
        let k = p.ixx - p.iyy * sph * sph - p.izz * cph * cph;
        Vector3::new(
            2.0 * k * sth * cth * psid * thd + 2.0 * d * sph * cph * cth * cth * psid * phid
                - d * sph * cph * sth * thd * thd
                - (p.ixx - d * c2ph) * cth * thd * phid,
            -k * sth * cth * psid * psid + (p.ixx + d * c2ph) * cth * psid * phid
                - 2.0 * d * sph * cph * thd * phid,
            -d * sph * cph * cth * cth * psid * psid - (p.ixx + d * c2ph) * cth * psid * thd
                + d * sph * cph * thd * thd,
        )
    }

    /// Generalized forces `Q = Jv^T F_I + Jw^T tau_B` (thrust and rotor torque; gravity is in V).
    pub fn generalized_forces(x: &SVector<f64, 12>, u: &Vector4<f64>, p: &ParamsB) -> Vector6<f64> {
        let r = nalgebra::Rotation3::from_euler_angles(x[5], x[4], x[3]);
        let f_s = u.sum();
        let f = r * Vector3::new(0.0, 0.0, f_s);
        let tau = body_torque(u, p);
        let q_rot = euler_rate_matrix(x[4], x[5]).transpose() * tau;
        Vector6::new(f[0], f[1], f[2], q_rot[0], q_rot[1], q_rot[2])
    }

    /// `xdot = f_B(x, u, params)` through the Newton-Euler route (SPEC sec. 2.5), with per-rotor
    /// thrust and torque factors and an external force (inertial frame, Z up) and torque (body
    /// FLU) from `env` ([`Env::still`] for the plain dynamics). Model B has no drag: wind does
    /// not act.
    pub fn derivative(
        x: &SVector<f64, 12>,
        u: &Vector4<f64>,
        p: &ParamsB,
        env: &Env,
    ) -> SVector<f64, 12> {
        let (psi, theta, phi) = (x[3], x[4], x[5]);
        let (psid, thd, phid) = (x[9], x[10], x[11]);
        let (sps, cps) = psi.sin_cos();
        let (sth, cth) = theta.sin_cos();
        let (sph, cph) = phi.sin_cos();
        let inv_cth = 1.0 / cth;
        let tth = sth * inv_cth;

        let (f, t) = (u.component_mul(&env.kt), u.component_mul(&env.kq));
        let f_s = f[0] + f[1] + f[2] + f[3];
        let tau = body_torque_ft(&f, &t, p) + env.torque;
        let re3 = Vector3::new(
            cph * sth * cps + sph * sps,
            cph * sth * sps - sph * cps,
            cph * cth,
        );
        let gravity = Vector3::new(0.0, 0.0, p.g);
        let r_ddot = re3 * (f_s * (1.0 / p.m)) - gravity + env.force * (1.0 / p.m);

        // Body rates and Euler's equations.
        let w = Vector3::new(
            -sth * psid + phid,
            cth * sph * psid + cph * thd,
            cth * cph * psid - sph * thd,
        );
        let gyro = Vector3::new(
            (p.iyy - p.izz) * w[1] * w[2],
            (p.izz - p.ixx) * w[2] * w[0],
            (p.ixx - p.iyy) * w[0] * w[1],
        );
        let w_dot =
            (tau + gyro).component_mul(&Vector3::new(1.0 / p.ixx, 1.0 / p.iyy, 1.0 / p.izz));
        let wdot_qd = Vector3::new(
            -cth * thd * psid,
            (cth * cph * phid - sth * sph * thd) * psid - sph * phid * thd,
            -(sth * cph * thd + cth * sph * phid) * psid - cph * phid * thd,
        );
        let e = w_dot - wdot_qd;
        // W^-1 e, with W^-1 = [[0, s_ph/c_th, c_ph/c_th], [0, c_ph, -s_ph], [1, s_ph t_th, c_ph t_th]].
        let qa_ddot = Vector3::new(
            (sph * e[1] + cph * e[2]) * inv_cth,
            cph * e[1] - sph * e[2],
            e[0] + sph * tth * e[1] + cph * tth * e[2],
        );

        let mut xdot = SVector::<f64, 12>::zeros();
        xdot.fixed_rows_mut::<6>(0).copy_from(&x.fixed_rows::<6>(6));
        xdot.fixed_rows_mut::<3>(6).copy_from(&r_ddot);
        xdot.fixed_rows_mut::<3>(9).copy_from(&qa_ddot);
        xdot
    }

    /// The Lagrangian form `M_rot^-1 (Q_rot - h)` of the angular accelerations, for cross-checks
    /// only (ill-conditioned near |theta| = pi/2). `None` when `M_rot` is singular.
    pub fn derivative_lagrangian(
        x: &SVector<f64, 12>,
        u: &Vector4<f64>,
        p: &ParamsB,
    ) -> Option<SVector<f64, 12>> {
        let q = generalized_forces(x, u, p);
        let rhs = Vector3::new(q[3], q[4], q[5]) - coriolis(x, p);
        let qa_ddot = mass_matrix_rot(x, p).lu().solve(&rhs)?;
        let mut xdot = SVector::<f64, 12>::zeros();
        xdot.fixed_rows_mut::<6>(0).copy_from(&x.fixed_rows::<6>(6));
        xdot[6] = q[0] / p.m;
        xdot[7] = q[1] / p.m;
        xdot[8] = q[2] / p.m - p.g;
        xdot.fixed_rows_mut::<3>(9).copy_from(&qa_ddot);
        Some(xdot)
    }

    /// `T + V` [J] (Z up), conserved without input.
    pub fn energy(x: &SVector<f64, 12>, p: &ParamsB) -> f64 {
        let v2 = x[6] * x[6] + x[7] * x[7] + x[8] * x[8];
        let qd = Vector3::new(x[9], x[10], x[11]);
        0.5 * p.m * v2 + 0.5 * qd.dot(&(mass_matrix_rot(x, p) * qd)) + p.m * p.g * x[2]
    }

    /// Inertial angular momentum `R I w` [kg m^2/s].
    pub fn angular_momentum(x: &SVector<f64, 12>, p: &ParamsB) -> Vector3<f64> {
        let w = euler_rate_matrix(x[4], x[5]) * Vector3::new(x[9], x[10], x[11]);
        let r = nalgebra::Rotation3::from_euler_angles(x[5], x[4], x[3]);
        r * Vector3::new(p.ixx * w[0], p.iyy * w[1], p.izz * w[2])
    }
}

impl Reference<12> for ModelB {
    type Params = crate::params::ParamsB;
    fn params(p: &[f64]) -> Self::Params {
        crate::params::ParamsB::from_array(p)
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

/// f32 twin over lanes; `shaders/model_b.wgsl` is its transcription.
pub mod twin {
    use super::*;
    pub use crate::model::a::twin::{Env, Still};

    /// Model B parameters, one value per lane (field order = [`PARAM_NAMES`]).
    #[derive(Clone, Copy, Debug)]
    pub struct ParamsB<R> {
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
        /// Rotor spacing along x [m].
        pub a: R,
        /// Rotor spacing along y [m].
        pub b: R,
        /// Yaw torque per newton [m].
        pub k_q: R,
        /// `1 / m` [1/kg], computed once per load.
        pub inv_m: R,
        /// `1 / I` per axis [1/(kg m^2)], computed once per load.
        pub inv_i: [R; 3],
    }

    /// Builds [`ParamsB`] from the 8 parameter columns.
    #[inline(always)]
    pub fn params<R: Lane>(p: &[R]) -> ParamsB<R> {
        ParamsB {
            m: p[0],
            g: p[1],
            ixx: p[2],
            iyy: p[3],
            izz: p[4],
            a: p[5],
            b: p[6],
            k_q: p[7],
            inv_m: R::splat(1.0) / p[0],
            inv_i: [
                R::splat(1.0) / p[2],
                R::splat(1.0) / p[3],
                R::splat(1.0) / p[4],
            ],
        }
    }

    /// Body torque [N m].
    #[inline(always)]
    pub fn body_torque<R: Lane>(u: &[R; 4], p: &ParamsB<R>) -> [R; 3] {
        body_torque_ft(u, u, p)
    }

    /// Body torque from thrusts `f` (roll, pitch) and `t` (yaw reaction) [N m].
    #[inline(always)]
    pub fn body_torque_ft<R: Lane>(f: &[R; 4], t: &[R; 4], p: &ParamsB<R>) -> [R; 3] {
        // `x * 0.5` equals `x / 2` exactly in binary floating point.
        let half = R::splat(0.5);
        [
            p.b * half * (f[0] + f[1] - f[2] - f[3]),
            -(p.a * half) * (f[0] - f[1] + f[2] - f[3]),
            p.k_q * (t[0] - t[1] - t[2] + t[3]),
        ]
    }

    /// `xdot = f_B(x, u, params)` with the hooks of `e` (rotor factors, external force and
    /// torque; no drag, so no airspeed; [`Still`] for the plain dynamics), same operations as
    /// [`reference::derivative`].
    #[inline(always)]
    pub fn derivative<R: Lane, E: Env<R>>(
        x: &[R; 12],
        u: &[R; 4],
        p: &ParamsB<R>,
        e: &E,
    ) -> [R; 12] {
        let (psid, thd, phid) = (x[9], x[10], x[11]);
        let (sps, cps) = sin_cos(x[3]);
        let (sth, cth) = sin_cos(x[4]);
        let (sph, cph) = sin_cos(x[5]);
        let inv_cth = R::splat(1.0) / cth;
        let tth = sth * inv_cth;

        let (f, t) = e.rotors(*u, *u);
        let f_s = f[0] + f[1] + f[2] + f[3];
        let tau = e.torque(body_torque_ft(&f, &t, p));
        let re3 = [
            cph * sth * cps + sph * sps,
            cph * sth * sps - sph * cps,
            cph * cth,
        ];
        let a = f_s * p.inv_m;
        let r_ddot = e.accel([re3[0] * a, re3[1] * a, re3[2] * a - p.g], p.inv_m);

        let w = [
            -sth * psid + phid,
            cth * sph * psid + cph * thd,
            cth * cph * psid - sph * thd,
        ];
        let w_dot = [
            (tau[0] + (p.iyy - p.izz) * w[1] * w[2]) * p.inv_i[0],
            (tau[1] + (p.izz - p.ixx) * w[2] * w[0]) * p.inv_i[1],
            (tau[2] + (p.ixx - p.iyy) * w[0] * w[1]) * p.inv_i[2],
        ];
        let wdot_qd = [
            -cth * thd * psid,
            (cth * cph * phid - sth * sph * thd) * psid - sph * phid * thd,
            -(sth * cph * thd + cth * sph * phid) * psid - cph * phid * thd,
        ];
        let e = [
            w_dot[0] - wdot_qd[0],
            w_dot[1] - wdot_qd[1],
            w_dot[2] - wdot_qd[2],
        ];
        [
            x[6],
            x[7],
            x[8],
            x[9],
            x[10],
            x[11],
            r_ddot[0],
            r_ddot[1],
            r_ddot[2],
            (sph * e[1] + cph * e[2]) * inv_cth,
            cph * e[1] - sph * e[2],
            e[0] + sph * tth * e[1] + cph * tth * e[2],
        ]
    }
}

impl Twin<12> for ModelB {
    type Params<R: Lane> = twin::ParamsB<R>;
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

/// Model B as the f64 engine needs it besides its derivative ([`crate::engine::reference`]'s
/// `McModel`): parameters from a drone's vehicle, the controller's view, altitude, tilt, mixer.
mod mc_reference {
    use super::ModelB;
    use crate::control::ControlVehicle;
    use crate::control::reference::mix_x;
    use crate::engine::reference::{CtrlView, McModel};
    use crate::params::{ParamsA, ParamsB};
    use nalgebra::{SVector, Vector3, Vector4};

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
}

/// Model B as the f32 engines need it besides its derivative ([`crate::engine::cpu::McTwin`]):
/// twin of [`mc_reference`].
mod mc_twin {
    use super::ModelB;
    use crate::control::twin::{ControlParams, mix_x};
    use crate::engine::cpu::{CtrlView, McTwin, rotation_from_euler};
    use crate::lane::{Lane, sin_cos};

    type V3<R> = [R; 3];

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
}
