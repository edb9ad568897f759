//! f64 reference of the Monte Carlo engine: one drone at a time, nalgebra, written for clarity.
//! The steps are those of the module documentation of [`crate::mc`]; [`super::cpu`] and
//! `shaders/mc.wgsl` are its f32 twins.

use crate::control::ControlVehicle;
use crate::integrator;
use crate::model::a::reference::Env;
use crate::model::{ModelKind, Reference, with_model};
use crate::params::ParamsA;
use nalgebra::{Matrix3, SVector, Vector3, Vector4};

mod plain;
mod resident;
mod step;
mod study;

pub(crate) use plain::{held, held_derivatives};
pub(crate) use resident::{resident, resident_bytes_per_drone};
pub use study::{run, simulate_drone};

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
pub(crate) fn view_ned<const N: usize>(x: &SVector<f64, N>, r: Matrix3<f64>) -> CtrlView {
    CtrlView {
        p: Vector3::new(x[0], x[1], x[2]),
        v: Vector3::new(x[3], x[4], x[5]),
        r,
        w: Vector3::new(x[N - 3], x[N - 2], x[N - 1]),
    }
}

/// The controller's view of state `x` of `model` (NED / FRD for every model).
pub(crate) fn ned_view(model: ModelKind, x: &[f64]) -> CtrlView {
    with_model!(model, |N, M| M::view(
        &SVector::<f64, N>::from_column_slice(x)
    ))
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
    with_model!(model, |N, M| step_as::<N, M>(integrator, p, env, x, u, dt))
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
    with_model!(model, |N, M| of::<N, M>(p, env, x, u))
}

#[cfg(test)]
mod description_tests {
    //! The engine's models against their descriptions (`src/model/description.rs`): the NED
    //! copies the record writers take instead of the view, the altitude of the ground check,
    //! and the mixer of the rotor layout.
    use super::*;
    use crate::control::reference::{mix, mix_x};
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
        for model in ModelKind::ALL {
            with_model!(model, |N, M| check::<N, M>(model));
        }
    }
}
