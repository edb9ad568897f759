//! Typed views of one drone's state as `glam` vectors, the same for every model: position and
//! velocity in the inertial NED frame, attitude as a unit quaternion body FRD -> NED, body
//! rates in FRD. The batches keep their flat f32/f64 columns (the lane code and the kernels
//! work on those); this is the host-side, per-drone face of them.

use crate::batch::{Batch, Scalar};
use crate::error::{Error, Result};
use crate::model::ModelKind;
use glam::{DQuat, DVec3, EulerRot};

/// One drone's state in model A's frames, whatever the model it was simulated with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DroneState {
    /// Position [m], inertial NED (z down: altitude is `-position.z`).
    pub position: DVec3,
    /// Velocity [m/s], inertial NED.
    pub velocity: DVec3,
    /// Attitude, unit quaternion rotating body FRD vectors into NED.
    pub attitude: DQuat,
    /// Body rates p, q, r [rad/s], FRD.
    pub body_rates: DVec3,
}

impl DroneState {
    /// The view of a state vector of `model` in its own layout ([`ModelKind::state_names`]:
    /// model A `[x, y, z, vx, vy, vz, phi, theta, psi, p, q, r]`, Q `[x, y, z, vx, vy, vz, qx,
    /// qy, qz, qw, p, q, r]`, B `[X, Y, Z, psi, theta, phi, Xdot, Ydot, Zdot, psidot, thetadot,
    /// phidot]`, Z up, FLU), through the model's description.
    pub fn from_state(model: ModelKind, x: &[f64]) -> Result<Self> {
        if x.len() != model.state_dim() {
            return Err(Error::LengthMismatch {
                field: "state".into(),
                expected: model.state_dim(),
                got: x.len(),
            });
        }
        Ok((model.description().drone_state)(x))
    }

    /// ZYX Euler angles `(roll, pitch, yaw)` [rad] of the attitude.
    pub fn euler(&self) -> (f64, f64, f64) {
        let (yaw, pitch, roll) = self.attitude.to_euler(EulerRot::ZYX);
        (roll, pitch, yaw)
    }

    /// Tilt: the angle between body z and the vertical [rad], in [0, pi].
    pub fn tilt(&self) -> f64 {
        (self.attitude * DVec3::Z)
            .dot(DVec3::Z)
            .clamp(-1.0, 1.0)
            .acos()
    }

    /// Altitude above the origin [m] (`-z` in NED).
    pub fn altitude(&self) -> f64 {
        -self.position.z
    }
}

impl<T: Scalar> Batch<T> {
    /// The typed view of drone `i`'s state ([`DroneState`]).
    ///
    /// # Panics
    /// If `i >= len()`, like [`Batch::state`].
    pub fn drone_state(&self, i: usize) -> DroneState {
        DroneState::from_state(self.model(), &self.state(i))
            .expect("a batch's state has its model's dimension")
    }
}
