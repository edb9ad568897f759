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
//!
//! What the rest of the crate reads about a model besides its equations (names, units, blocks,
//! parameters, input, mixer, NED view, altitude, WGSL files) is its `DESCRIPTION`, a
//! [`ModelDescription`] in the model's own file, reached through [`ModelKind::description`]:
//! [`ModelKind::ALL`] and that function are the registry a new model joins.

pub mod a;
pub mod b;
pub mod description;
pub mod q;

pub use description::ModelDescription;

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

/// The one `ModelKind -> (state length, type)` dispatch of the crate: `with_model!(model, |N, M|
/// expr)` evaluates `expr` with the const `N` (the state length) and the type `M` (the model's
/// type) of the value `model`. The engines' `match`es on a model all go through it, so a new
/// model joins with one line here (besides [`ModelKind`] and [`ModelKind::description`]).
macro_rules! with_model {
    ($model:expr, |$n:ident, $m:ident| $e:expr) => {
        match $model {
            // The registry: one line a model, its state length and its type in `crate::model`.
            $crate::model::ModelKind::A => $crate::model::with_model!(@12, a::ModelA; $n, $m, $e),
            $crate::model::ModelKind::B => $crate::model::with_model!(@12, b::ModelB; $n, $m, $e),
            $crate::model::ModelKind::Q => $crate::model::with_model!(@13, q::ModelQ; $n, $m, $e),
        }
    };
    (@ $len:literal, $($path:ident)::+; $n:ident, $m:ident, $e:expr) => {{
        #[allow(dead_code)]
        const $n: usize = $len;
        #[allow(dead_code)]
        type $m = $crate::model::$($path)::+;
        $e
    }};
}
pub(crate) use with_model;

impl ModelKind {
    /// Every model, in the order of `--model`'s help and of error messages: the registry.
    pub const ALL: [ModelKind; 3] = [ModelKind::A, ModelKind::B, ModelKind::Q];

    /// The model of a scenario without `sim.model`: no Euler singularity.
    pub const DEFAULT: ModelKind = ModelKind::Q;

    /// What the crate reads about the model: written once, in its own module.
    pub const fn description(self) -> &'static ModelDescription {
        match self {
            ModelKind::A => &a::DESCRIPTION,
            ModelKind::B => &b::DESCRIPTION,
            ModelKind::Q => &q::DESCRIPTION,
        }
    }

    /// The longest state vector of any model ([`ModelKind::ALL`]).
    pub const MAX_STATE_DIM: usize = {
        let (mut m, mut i) = (0, 0);
        while i < Self::ALL.len() {
            let d = Self::ALL[i].state_dim();
            if d > m {
                m = d;
            }
            i += 1;
        }
        m
    };

    /// The most per-drone parameters of any model ([`ModelKind::ALL`]).
    pub const MAX_PARAM_DIM: usize = {
        let (mut m, mut i) = (0, 0);
        while i < Self::ALL.len() {
            let d = Self::ALL[i].param_dim();
            if d > m {
                m = d;
            }
            i += 1;
        }
        m
    };

    /// Length of the state vector.
    pub const fn state_dim(self) -> usize {
        self.description().state_names.len()
    }

    /// Number of per-drone parameters.
    pub const fn param_dim(self) -> usize {
        self.description().params.names.len()
    }

    /// State component names, in storage order.
    pub fn state_names(self) -> &'static [&'static str] {
        self.description().state_names
    }

    /// Parameter names, in storage order.
    pub fn param_names(self) -> &'static [&'static str] {
        self.description().params.names
    }

    /// Index of the pitch angle, whose cosine the Euler-angle models divide by.
    pub const fn pitch_index(self) -> Option<usize> {
        self.description().pitch_index
    }

    /// Lower-case name (`a`, `b`, `q`).
    pub const fn name(self) -> &'static str {
        self.description().name
    }

    /// State blocks used by the spec's metrics (SPEC sec. 6): blocks of 3, Q's quaternion a
    /// block of 4.
    pub fn blocks(self) -> &'static [core::ops::Range<usize>] {
        self.description().blocks
    }
}

/// `a, b or q`: the registry's names, as the errors list them.
fn expected_names() -> String {
    let names: Vec<&str> = ModelKind::ALL.iter().map(|m| m.name()).collect();
    match names.split_last() {
        Some((last, [])) => (*last).to_string(),
        Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
        None => String::new(),
    }
}

impl std::str::FromStr for ModelKind {
    type Err = crate::Error;
    fn from_str(s: &str) -> crate::Result<Self> {
        let lower = s.to_ascii_lowercase();
        ModelKind::ALL
            .into_iter()
            .find(|m| m.name() == lower)
            .ok_or_else(|| {
                crate::Error::invalid("model", s, format!("expected {}", expected_names()))
            })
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
