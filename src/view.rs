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
    /// The view of a state vector of `model` in its own layout (model A `[x, y, z, vx, vy, vz,
    /// phi, theta, psi, p, q, r]`, Q `[x, y, z, vx, vy, vz, qx, qy, qz, qw, p, q, r]`, B `[X, Y,
    /// Z, psi, theta, phi, Xdot, Ydot, Zdot, psidot, thetadot, phidot]`, Z up, FLU).
    pub fn from_state(model: ModelKind, x: &[f64]) -> Result<Self> {
        if x.len() != model.state_dim() {
            return Err(Error::LengthMismatch {
                field: "state".into(),
                expected: model.state_dim(),
                got: x.len(),
            });
        }
        let v3 = |k: usize| DVec3::new(x[k], x[k + 1], x[k + 2]);
        Ok(match model {
            ModelKind::A => DroneState {
                position: v3(0),
                velocity: v3(3),
                attitude: DQuat::from_euler(EulerRot::ZYX, x[8], x[7], x[6]),
                body_rates: v3(9),
            },
            ModelKind::Q => DroneState {
                position: v3(0),
                velocity: v3(3),
                attitude: DQuat::from_xyzw(x[6], x[7], x[8], x[9]).normalize(),
                body_rates: v3(10),
            },
            ModelKind::B => {
                // S = diag(1, -1, -1) takes Z-up / FLU to NED / FRD; the angles become
                // (phi, theta, psi)_A = (phi, -theta, -psi)_B (the inverse of
                // `model::b::from_model_a`).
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
        })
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
