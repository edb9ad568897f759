//! The three models. Each lives in its own file with two implementations of the same
//! mathematics under the same function names:
//!
//! * `reference`: f64 with nalgebra, written for clarity; the ground truth.
//! * `twin`: f32 over [`Lane`] values, written line by line like the WGSL
//!   kernel in `shaders/` so that a difference between them is a bug, not rounding.
//!
//! Frames: model A and Q use an inertial frame with z **down** (NED-like) and a body frame x
//! forward, y right, z down (FRD); model B uses Z **up** and a body frame x forward, y left, z up
//! (FLU). All angles in rad, never wrapped.

pub mod a;
pub mod b;
pub mod q;

use crate::lane::Lane;
use nalgebra::{SVector, Vector4};

/// The environment of the f64 derivatives: rotor factors, wind, external force and torque.
pub use a::reference::Env;
/// The environment hooks of the f32 twins, and the still air of the plain dynamics.
pub use a::twin::{Env as TwinEnv, Still};
use serde::{Deserialize, Serialize};

/// Which equations of motion a batch integrates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// Seed model A: Newton-Euler, ZYX Euler angles, body rates, motor speeds in (SPEC sec. 1).
    A,
    /// Seed model B: Euler-Lagrange in `[X,Y,Z,psi,theta,phi]`, rotor thrusts in, evaluated
    /// through the Newton-Euler route (SPEC sec. 2.5).
    B,
    /// Model A's physics with a unit quaternion attitude: no singularity.
    Q,
}

impl ModelKind {
    /// Length of the state vector.
    pub const fn state_dim(self) -> usize {
        match self {
            ModelKind::A | ModelKind::B => 12,
            ModelKind::Q => 13,
        }
    }

    /// Number of per-drone parameters.
    pub const fn param_dim(self) -> usize {
        match self {
            ModelKind::A | ModelKind::Q => 14,
            ModelKind::B => 8,
        }
    }

    /// State component names, in storage order.
    pub fn state_names(self) -> &'static [&'static str] {
        match self {
            ModelKind::A => &a::STATE_NAMES,
            ModelKind::B => &b::STATE_NAMES,
            ModelKind::Q => &q::STATE_NAMES,
        }
    }

    /// Parameter names, in storage order.
    pub fn param_names(self) -> &'static [&'static str] {
        match self {
            ModelKind::A | ModelKind::Q => &a::PARAM_NAMES,
            ModelKind::B => &b::PARAM_NAMES,
        }
    }

    /// Index of the pitch angle, whose cosine the Euler-angle models divide by.
    pub const fn pitch_index(self) -> Option<usize> {
        match self {
            ModelKind::A => Some(a::THETA),
            ModelKind::B => Some(b::THETA),
            ModelKind::Q => None,
        }
    }

    /// Lower-case name (`a`, `b`, `q`).
    pub const fn name(self) -> &'static str {
        match self {
            ModelKind::A => "a",
            ModelKind::B => "b",
            ModelKind::Q => "q",
        }
    }

    /// State blocks of 3 used by the spec's metrics (SPEC sec. 6); Q's quaternion is a block of 4.
    pub fn blocks(self) -> &'static [core::ops::Range<usize>] {
        const B12: [core::ops::Range<usize>; 4] = [0..3, 3..6, 6..9, 9..12];
        const B13: [core::ops::Range<usize>; 4] = [0..3, 3..6, 6..10, 10..13];
        match self {
            ModelKind::A | ModelKind::B => &B12,
            ModelKind::Q => &B13,
        }
    }
}

impl std::str::FromStr for ModelKind {
    type Err = crate::Error;
    fn from_str(s: &str) -> crate::Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "a" => Ok(ModelKind::A),
            "b" => Ok(ModelKind::B),
            "q" => Ok(ModelKind::Q),
            _ => Err(crate::Error::invalid("model", s, "expected a, b or q")),
        }
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The f32 twin of a model, over any [`Lane`] width. `N` is the state length.
pub trait Twin<const N: usize> {
    /// Parameters, one value per lane.
    type Params<R: Lane>: Copy + Send + Sync;
    /// Builds the parameters from the model's parameter columns (see
    /// [`ModelKind::param_names`]).
    fn params<R: Lane>(p: &[R]) -> Self::Params<R>;
    /// `xdot = f(x, u, params)` in environment `e` ([`Still`] for the plain dynamics).
    fn derivative<R: Lane, E: TwinEnv<R>>(
        x: &[R; N],
        u: &[R; 4],
        p: &Self::Params<R>,
        e: &E,
    ) -> [R; N];
    /// Projection applied after every step (quaternion renormalisation); identity by default.
    #[inline(always)]
    fn post_step<R: Lane>(_x: &mut [R; N]) {}
    /// Components that are configuration (integrated second in semi-implicit Euler).
    const CONFIG: [bool; N];
}

/// The f64 reference of a model. `N` is the state length.
pub trait Reference<const N: usize> {
    /// Parameters.
    type Params: Copy;
    /// Builds the parameters from the model's parameter columns.
    fn params(p: &[f64]) -> Self::Params;
    /// `xdot = f(x, u, params)` in environment `env` ([`Env::still`] for the plain dynamics).
    fn derivative(
        x: &SVector<f64, N>,
        u: &Vector4<f64>,
        p: &Self::Params,
        env: &Env,
    ) -> SVector<f64, N>;
    /// Projection applied after every step; identity by default.
    fn post_step(_x: &mut SVector<f64, N>) {}
    /// Components that are configuration (integrated second in semi-implicit Euler).
    const CONFIG: [bool; N];
}
