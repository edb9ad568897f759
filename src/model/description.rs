//! What the rest of the crate needs to know about a model, written once in the model's own
//! module ([`super::a::DESCRIPTION`], [`super::b::DESCRIPTION`], [`super::q::DESCRIPTION`]) and
//! read through [`super::ModelKind::description`]: state and parameter names and units, the
//! state's blocks, the input kind and mixer, how the controller's NED view and the altitude
//! read the state, the map from model A's layout, and the model's WGSL files. The record
//! writers, the scenario checks, the cross-check, the golden-file validation, the typed view,
//! the command line and the WGSL assembly read these facts instead of each matching on
//! [`super::ModelKind`].
//!
//! What needs a type, not a value, stays typed: the engines' `McModel` / `McTwin`
//! implementations (the derivative with its environment, the view, altitude, tilt and mixer
//! in f64 and over lanes), in the model's own file too, and the dispatch from a `ModelKind`
//! to them, the one macro `with_model!` next to the registry (`src/model/mod.rs`) that the
//! engines' dispatches go through. `tests/suite/model_description.rs` checks the descriptions
//! in themselves and against the typed view and the WGSL files; unit
//! tests in `engine::reference` and `engine::cpu` check the engines' models against them.

use crate::error::Result;
use crate::params::ParamsA;
use crate::view::DroneState;
use core::ops::Range;

/// Everything the crate reads about one model besides its equations.
#[derive(Debug)]
pub struct ModelDescription {
    /// Lower-case name in scenarios, golden files and `--model` (`a`, `b`, `q`).
    pub name: &'static str,
    /// State component names, in storage order (the oracle's where it has the model).
    pub state_names: &'static [&'static str],
    /// Unit of each state component (`1` for dimensionless), in storage order.
    pub state_units: &'static [&'static str],
    /// The state's blocks (SPEC sec. 6 metrics: mixed error per block), in storage order,
    /// together covering the state.
    pub blocks: &'static [Range<usize>],
    /// What each of [`ModelDescription::blocks`] holds.
    pub block_kinds: &'static [BlockKind],
    /// The inertial and body frames the state is written in.
    pub frame: Frame,
    /// The model's parameter set.
    pub params: &'static ParamSet,
    /// What the four inputs are.
    pub input: InputKind,
    /// The rotor layout whose mixer turns thrust and torque into inputs.
    pub mixer: Mixer,
    /// Index of the pitch angle whose cosine the equations divide by; `None` without an Euler
    /// singularity.
    pub pitch_index: Option<usize>,
    /// A study's tilt limit (`outcome.max_tilt`) must be below this [rad]: the Euler-angle
    /// models are singular at pi/2 and would divide by a vanishing cosine before the tilt
    /// check stopped the drone. `None`: any limit.
    pub tilt_limit_below: Option<f64>,
    /// Where the controller's NED view finds position, velocity and body rates in the state,
    /// where they are copies (or sign flips) of state components.
    pub ned: NedCopies,
    /// Altitude above the origin [m]: the state component and whether it is negated
    /// (z down in NED).
    pub altitude: Axis,
    /// The model's state of the same motion as a model A state (`[x, y, z, vx, vy, vz, phi,
    /// theta, psi, p, q, r]`, NED / FRD): the scenarios draw initial states in model A's
    /// layout.
    pub from_model_a: fn(&[f64]) -> Vec<f64>,
    /// A state of this model's layout from parts drawn block by block, with no frame
    /// conversion (random test and benchmark states): position, velocity, the ZYX angles
    /// `(phi, theta, psi)` written in the model's attitude form, and `rates` written into its
    /// rate block as they are.
    pub compose: fn(&StateParts) -> Vec<f64>,
    /// The typed NED / FRD view of a state of this layout (its length already checked).
    pub drone_state: fn(&[f64]) -> DroneState,
    /// The golden files give intermediate values (`aux`: rotor forces, torques, matrices) of
    /// this model's derivative, checked by `quadbatch validate` on the f64 reference.
    pub golden_aux: bool,
    /// The model's WGSL files.
    pub wgsl: ModelWgsl,
}

/// What a block of the state holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    /// Position [m].
    Position,
    /// Velocity [m/s].
    Velocity,
    /// ZYX Euler angles [rad].
    EulerAngles,
    /// A unit quaternion [1].
    Quaternion,
    /// Body rates [rad/s].
    BodyRates,
    /// Rates of the Euler angles [rad/s].
    EulerRates,
}

impl BlockKind {
    /// Name in `validate --random` reports.
    pub const fn name(self) -> &'static str {
        match self {
            BlockKind::Position => "position",
            BlockKind::Velocity => "velocity",
            BlockKind::EulerAngles => "euler_angles",
            BlockKind::Quaternion => "quaternion",
            BlockKind::BodyRates => "body_rates",
            BlockKind::EulerRates => "euler_rates",
        }
    }

    /// Components of the block.
    pub const fn components(self) -> usize {
        match self {
            BlockKind::Quaternion => 4,
            _ => 3,
        }
    }

    /// Unit of each component.
    pub const fn unit(self) -> &'static str {
        match self {
            BlockKind::Position => "m",
            BlockKind::Velocity => "m/s",
            BlockKind::EulerAngles => "rad",
            BlockKind::Quaternion => "1",
            BlockKind::BodyRates | BlockKind::EulerRates => "rad/s",
        }
    }
}

/// Frames of a model's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Frame {
    /// Inertial z down (NED-like), body x forward, y right, z down (FRD).
    NedFrd,
    /// Inertial Z up, body x forward, y left, z up (FLU).
    ZUpFlu,
}

/// What the four inputs of a model are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputKind {
    /// Motor speeds [rad/s]; thrust `c_T w^2`.
    MotorSpeeds,
    /// Rotor thrusts [N].
    RotorThrusts,
}

impl InputKind {
    /// Unit of an input (and of the actuator limits).
    pub const fn unit(self) -> &'static str {
        match self {
            InputKind::MotorSpeeds => "rad/s",
            InputKind::RotorThrusts => "N",
        }
    }

    /// The input of a rotor turning at `w` [rad/s] with thrust coefficient `c_t`
    /// [N s^2/rad^2]: `w`, or the thrust `c_t w^2`.
    pub fn from_speed(self, w: f64, c_t: f64) -> f64 {
        match self {
            InputKind::MotorSpeeds => w,
            InputKind::RotorThrusts => c_t * w * w,
        }
    }

    /// What each of a caller's four motor actions is, with its unit.
    pub const fn action_fields(self) -> [&'static str; 4] {
        match self {
            InputKind::MotorSpeeds => [
                "motor 1 speed [rad/s]",
                "motor 2 speed [rad/s]",
                "motor 3 speed [rad/s]",
                "motor 4 speed [rad/s]",
            ],
            InputKind::RotorThrusts => [
                "rotor 1 thrust [N]",
                "rotor 2 thrust [N]",
                "rotor 3 thrust [N]",
                "rotor 4 thrust [N]",
            ],
        }
    }
}

/// Rotor layout of a model, and so its mixer (`control::*::mix` / `mix_x`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mixer {
    /// "+": 1 front, 2 left, 3 rear, 4 right (`mix`).
    Plus,
    /// "x": 1 front-left, 2 rear-left, 3 front-right, 4 rear-right (`mix_x`).
    X,
}

/// Which parameter structure a set is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// [`ParamsA`] (models A and Q).
    A,
    /// [`crate::params::ParamsB`] (model B).
    B,
}

/// A model's per-drone parameters: names, units and how they come from model A's set, which
/// scenarios and presets give.
#[derive(Debug)]
pub struct ParamSet {
    /// Which structure holds them.
    pub kind: ParamKind,
    /// Names, in storage order; `X[k]` is component `k` of the golden files' array `X`.
    pub names: &'static [&'static str],
    /// Unit of each, in storage order.
    pub units: &'static [&'static str],
    /// The set of a vehicle given in model A's parameters (model B: `ParamsA::to_b`).
    pub from_a: fn(&ParamsA) -> Vec<f64>,
    /// Checks a vector of the set; the prefix names the vehicle in the error.
    pub validate: fn(&[f64], &str) -> Result<()>,
    /// Each rotor's input at hover for a vector of the set ([`InputKind`] units).
    pub hover_input: fn(&[f64]) -> f64,
}

/// A state component, negated or not.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Axis {
    /// Index in the state.
    pub index: usize,
    /// Whether the value is the negated component.
    pub negate: bool,
}

impl Axis {
    /// The component as it is.
    pub const fn of(index: usize) -> Self {
        Axis {
            index,
            negate: false,
        }
    }

    /// The negated component.
    pub const fn neg(index: usize) -> Self {
        Axis {
            index,
            negate: true,
        }
    }

    /// The value in state `x`.
    pub fn read(self, x: &[f64]) -> f64 {
        if self.negate {
            -x[self.index]
        } else {
            x[self.index]
        }
    }
}

/// Three consecutive components `from..from + 3`, as they are.
pub const fn axes3(from: usize) -> [Axis; 3] {
    [Axis::of(from), Axis::of(from + 1), Axis::of(from + 2)]
}

/// The parts of the controller's NED / FRD view that are copies (or sign flips) of state
/// components, so that the record writers copy them instead of computing the view (the same
/// bits: a sign flip is exact).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NedCopies {
    /// NED position [m].
    pub position: [Axis; 3],
    /// NED velocity [m/s].
    pub velocity: [Axis; 3],
    /// FRD body rates [rad/s]; `None` where the view computes them (model B's Euler rates).
    pub body_rates: Option<[Axis; 3]>,
}

/// Parts of a state, drawn block by block ([`ModelDescription::compose`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateParts {
    /// Position [m].
    pub position: [f64; 3],
    /// Velocity [m/s].
    pub velocity: [f64; 3],
    /// ZYX angles `(phi, theta, psi)` [rad].
    pub euler: (f64, f64, f64),
    /// Rates [rad/s], written into the model's rate block as they are.
    pub rates: [f64; 3],
}

/// One WGSL file of the crate: its path under the crate root and its text.
#[derive(Clone, Copy, Debug)]
pub struct WgslFile {
    /// Path relative to the crate root (`shaders/...`).
    pub path: &'static str,
    /// The file's text, included at compile time.
    pub source: &'static str,
}

/// A [`WgslFile`] of `shaders/`: the path and `include_str!` of it, written once.
macro_rules! wgsl_file {
    ($name:literal) => {
        $crate::model::description::WgslFile {
            path: concat!("shaders/", $name),
            source: include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/", $name)),
        }
    };
}
pub(crate) use wgsl_file;

/// The WGSL of a model, in the order the kernels assemble it.
#[derive(Clone, Copy, Debug)]
pub struct ModelWgsl {
    /// State I/O and parameter helpers, right after the kernel's bindings.
    pub support: &'static [WgslFile],
    /// The derivative (twin of the model's `twin` module), after the environment hooks.
    pub derivative: WgslFile,
    /// The Monte Carlo kernel's rotation, view, altitude, tilt and mixer, after the
    /// controller.
    pub mc: &'static [WgslFile],
}

impl ModelWgsl {
    /// Every file, each once, in assembly order.
    pub fn files(&self) -> Vec<WgslFile> {
        let mut v: Vec<WgslFile> = self.support.to_vec();
        v.push(self.derivative);
        v.extend_from_slice(self.mc);
        v
    }
}

/// State I/O of the 12-component models (A, B).
pub const WGSL_STATE12: WgslFile = wgsl_file!("state12.wgsl");
