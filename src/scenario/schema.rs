//! The scenario file's schema: one serde type per table (`[sim]`, `[vehicle]`, ...), with
//! units and defaults; `docs/scenario.md` documents every key.

use super::dist::Dist;
use super::exact;
use crate::integrator::Integrator;
use crate::model::ModelKind;
use serde::Deserialize;
use serde::de::{self, Deserializer};

/// `[sim]`: what to integrate and for how long.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sim {
    /// Model: `a`, `b` or `q` (default `q`: no Euler singularity, needed after rotor failures).
    #[serde(default = "default_model")]
    pub model: ModelKind,
    /// Integrator (default `rk4`).
    #[serde(default = "default_integrator")]
    pub integrator: Integrator,
    /// Physics step [s] (default 0.001).
    #[serde(default = "default_dt")]
    pub dt: f64,
    /// Simulated time [s].
    pub duration: f64,
    /// Controller rate [Hz] (default 500); must divide the physics rate 1/dt.
    #[serde(default = "default_control_rate")]
    pub control_rate: f64,
    /// Number of drones (overridable with `--drones`).
    pub drones: u64,
    /// Seed of every random draw (default 0; overridable with `--seed`).
    #[serde(default)]
    pub seed: u64,
    /// Backend: `auto`, `gpu`, `cpu`, `reference` (default `auto`).
    #[serde(default = "default_backend")]
    pub backend: String,
}

fn default_model() -> ModelKind {
    ModelKind::DEFAULT
}
fn default_integrator() -> Integrator {
    Integrator::Rk4
}
fn default_dt() -> f64 {
    1e-3
}
fn default_control_rate() -> f64 {
    500.0
}
fn default_backend() -> String {
    "auto".into()
}

/// `[vehicle]`: a preset and/or explicit parameters, each fixed or drawn per drone.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    /// `crazyflie2` or `f450`; gives every nominal value. Without it, every parameter is
    /// required.
    pub preset: Option<String>,
    /// Mass [kg].
    pub m: Option<Dist>,
    /// Gravity [m/s^2] (fixed).
    pub g: Option<f64>,
    /// Inertia about body x [kg m^2].
    #[serde(rename = "Ixx")]
    pub ixx: Option<Dist>,
    /// Inertia about body y [kg m^2].
    #[serde(rename = "Iyy")]
    pub iyy: Option<Dist>,
    /// Inertia about body z [kg m^2].
    #[serde(rename = "Izz")]
    pub izz: Option<Dist>,
    /// Arm length [m] (model B uses a = b = sqrt(2) l).
    pub l: Option<Dist>,
    /// Thrust coefficient [N s^2/rad^2].
    #[serde(rename = "c_T")]
    pub c_t: Option<Dist>,
    /// Rotor torque coefficient [N m s^2/rad^2].
    #[serde(rename = "c_Q")]
    pub c_q: Option<Dist>,
    /// Linear drag, diagonal [N s/m], three entries.
    #[serde(rename = "D_v", default, deserialize_with = "exact::option")]
    pub d_v: Option<[Dist; 3]>,
    /// Angular drag, diagonal [N m s/rad], three entries.
    #[serde(rename = "D_omega", default, deserialize_with = "exact::option")]
    pub d_omega: Option<[Dist; 3]>,
    /// Manufacturing spread of each rotor's c_T: relative half-width, uniform (default 0).
    #[serde(default, rename = "rotor_c_T_spread")]
    pub rotor_c_t_spread: f64,
    /// Manufacturing spread of each rotor's c_Q: relative half-width, uniform (default 0).
    #[serde(default, rename = "rotor_c_Q_spread")]
    pub rotor_c_q_spread: f64,
}

/// `[initial]`: distributions of the initial state (model A/Q frames: NED, z down).
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// Position [m], x y z (z down: altitude is -z).
    #[serde(default, deserialize_with = "exact::array")]
    pub position: [Dist; 3],
    /// Velocity [m/s].
    #[serde(default, deserialize_with = "exact::array")]
    pub velocity: [Dist; 3],
    /// Roll, pitch, yaw [rad].
    #[serde(default, deserialize_with = "exact::array")]
    pub attitude: [Dist; 3],
    /// Body rates p q r [rad/s].
    #[serde(default, deserialize_with = "exact::array")]
    pub rates: [Dist; 3],
}

/// `[actuators]`: motors between the controller and the rotors.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Actuators {
    /// First-order motor time constant [s]; 0 = instantaneous, as in the seed models.
    #[serde(default)]
    pub motor_time_constant: f64,
    /// Lowest motor speed [rad/s] (models A, Q) or rotor thrust [N] (model B).
    #[serde(default)]
    pub min: f64,
    /// Highest motor speed [rad/s] or rotor thrust [N]; default: 2618 rad/s (crazyflie2),
    /// 880 rad/s (f450), or the thrusts at those speeds for model B.
    pub max: Option<f64>,
}

impl Default for Actuators {
    fn default() -> Self {
        Actuators {
            motor_time_constant: 0.0,
            min: 0.0,
            max: None,
        }
    }
}

/// Kind of controller task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// Hold `position` and `yaw`.
    Hover,
    /// Visit `points` in order, each reached within `radius`.
    Waypoints,
    /// Hold `from`, switch to `to` at time `at`.
    Step,
    /// Fly a horizontal circle of `radius` about `centre` once per `period`, counter-clockwise
    /// seen from above (north towards east), starting at `centre + (radius, 0, 0)`.
    Circle,
    /// Fly a horizontal figure-eight (Gerono's lemniscate `x = r sin th`, `y = r sin th cos th`)
    /// of half-length `radius` about `centre` once per `period`, starting at `centre`.
    FigureEight,
}

impl TaskKind {
    /// Whether the setpoint is a function of the drone's clock (circle, figure-eight): the
    /// task then also gives velocity and acceleration setpoints.
    pub fn is_trajectory(self) -> bool {
        matches!(self, TaskKind::Circle | TaskKind::FigureEight)
    }
}

/// What the controller tracks (`controller.task`). Plain keys rather than a tagged enum, so
/// that every error keeps its full field path.
#[derive(Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    /// `hover`, `waypoints` or `step`.
    #[serde(rename = "type")]
    pub kind: TaskKind,
    /// Hover: target position [m] (NED).
    #[serde(default, deserialize_with = "exact::option")]
    pub position: Option<[f64; 3]>,
    /// Target yaw [rad], |yaw| <= 2 pi (default 0); every task type takes it.
    #[serde(default)]
    pub yaw: f64,
    /// Waypoints: the points [m].
    #[serde(default, deserialize_with = "exact::option_vec")]
    pub points: Option<Vec<[f64; 3]>>,
    /// Waypoints: acceptance radius [m]; `None` (the key absent) means
    /// [`DEFAULT_WAYPOINT_RADIUS`], see [`Task::radius_or_default`]. Kept optional so that a
    /// radius given to another task type is refused, not ignored. Circle: its radius [m];
    /// figure-eight: its half-length [m] (required for both).
    #[serde(default)]
    pub radius: Option<f64>,
    /// Step: first setpoint [m].
    #[serde(default, deserialize_with = "exact::option")]
    pub from: Option<[f64; 3]>,
    /// Step: second setpoint [m].
    #[serde(default, deserialize_with = "exact::option")]
    pub to: Option<[f64; 3]>,
    /// Step: switch time [s].
    pub at: Option<f64>,
    /// Circle, figure-eight: centre [m] (NED); the path lies in its horizontal plane.
    #[serde(default, deserialize_with = "exact::option")]
    pub centre: Option<[f64; 3]>,
    /// Circle, figure-eight: time of one lap [s].
    pub period: Option<f64>,
}

impl std::fmt::Debug for Task {
    /// The derived form, with the trajectory keys only when given: the `Debug` of the
    /// scenario is the input of `summary.json`'s scenario hash, which stays that of the keys
    /// the hover, waypoint and step tasks had before the trajectories.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut d = f.debug_struct("Task");
        d.field("kind", &self.kind)
            .field("position", &self.position)
            .field("yaw", &self.yaw)
            .field("points", &self.points)
            .field("radius", &self.radius)
            .field("from", &self.from)
            .field("to", &self.to)
            .field("at", &self.at);
        if let Some(c) = &self.centre {
            d.field("centre", c);
        }
        if let Some(p) = &self.period {
            d.field("period", p);
        }
        d.finish()
    }
}

/// Acceptance radius of a waypoint when `radius` is not given [m].
pub const DEFAULT_WAYPOINT_RADIUS: f64 = 0.2;

impl Task {
    /// The acceptance radius [m]: `radius`, or [`DEFAULT_WAYPOINT_RADIUS`] without it.
    pub fn radius_or_default(&self) -> f64 {
        self.radius.unwrap_or(DEFAULT_WAYPOINT_RADIUS)
    }
}

/// `[controller]`: `kind` names a registered law (`crate::laws`: `pid`, `open_loop`,
/// `geometric`); `task` is what a closed-loop law tracks; every other key is the law's own
/// ([`crate::laws::Law::Config`], parsed and checked by the law with its field path: `gains`
/// for `pid` and `geometric`, `schedule` for `open_loop`).
#[derive(Clone, PartialEq, Deserialize)]
pub struct Controller {
    /// The law's name (`pid`, `open_loop`, `geometric`).
    pub kind: String,
    /// What a law with a task tracks ([`crate::laws::Law::TASK`]).
    pub task: Option<Task>,
    /// The law's own keys, as written.
    #[serde(flatten)]
    pub keys: toml::Table,
}

impl std::fmt::Debug for Controller {
    /// `Controller { kind: <registry variant>, task, <the law's keys> }`: the input of the
    /// scenario hash of `summary.json` ([`crate::laws::Law::debug_keys`]).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut d = f.debug_struct("Controller");
        match self.law() {
            Ok(law) => {
                d.field("kind", &format_args!("{}", law.variant()))
                    .field("task", &self.task);
                law.debug_keys(&mut d);
            }
            Err(_) => {
                d.field("kind", &self.kind)
                    .field("task", &self.task)
                    .field("keys", &self.keys);
            }
        }
        d.finish()
    }
}

impl Controller {
    /// The law's own keys parsed by the law `kind` names; a failure is `(field path, reason)`.
    pub fn law(&self) -> std::result::Result<crate::laws::LawConfig, (String, String)> {
        crate::laws::LawConfig::parse(&self.kind, &self.keys)
    }
}

/// Which rotor a fault hits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RotorChoice {
    /// Rotor 1..4.
    Fixed(u8),
    /// Drawn uniformly per drone.
    Random,
}

impl<'de> Deserialize<'de> for RotorChoice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        match toml::Value::deserialize(d)? {
            toml::Value::Integer(i) if (1..=4).contains(&i) => Ok(RotorChoice::Fixed(i as u8)),
            toml::Value::String(s) if s == "random" => Ok(RotorChoice::Random),
            other => Err(de::Error::custom(format!(
                "expected a rotor 1..4 or \"random\", got {other}"
            ))),
        }
    }
}

/// A fault of one rotor at a random time with a probability.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotorFault {
    /// Which rotor.
    pub rotor: RotorChoice,
    /// When [s].
    pub time: Dist,
    /// Probability that a drone gets the fault, in [0, 1] (default 1).
    #[serde(default = "one")]
    pub probability: f64,
    /// Remaining effectiveness for `loss_of_effectiveness`, in [0, 1].
    pub fraction: Option<Dist>,
}

fn one() -> f64 {
    1.0
}

/// `[faults]`.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Faults {
    /// The rotor stops producing thrust and torque.
    pub rotor_failure: Option<RotorFault>,
    /// The rotor keeps `fraction` of its thrust and torque.
    pub loss_of_effectiveness: Option<RotorFault>,
    /// The motor holds its speed at the fault time whatever the command.
    pub stuck_motor: Option<RotorFault>,
}

/// First-order Gauss-Markov gusts.
#[derive(Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gusts {
    /// Standard deviation of each gust component [m/s]: a number (every drone), or a
    /// distribution drawn once per drone ([`crate::mc::DroneSetup::gust_intensity`]).
    pub intensity: Dist,
    /// Correlation time [s].
    pub time_constant: f64,
}

// By hand: a fixed intensity prints as the bare number it was before it could be drawn, so
// that a study's `scenario_hash` (of the scenario's `Debug` text) stays what it was.
impl std::fmt::Debug for Gusts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut d = f.debug_struct("Gusts");
        match &self.intensity {
            Dist::Fixed { value } => d.field("intensity", value),
            other => d.field("intensity", other),
        };
        d.field("time_constant", &self.time_constant).finish()
    }
}

/// Random force/torque impulses.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Impulses {
    /// Mean rate [1/s].
    pub rate: f64,
    /// Force magnitude [N].
    pub force: Dist,
    /// Torque magnitude [N m].
    pub torque: Dist,
    /// Duration of each impulse [s].
    pub duration: f64,
}

/// `[disturbances]`.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbances {
    /// Constant wind [m/s] (inertial frame); drag then acts on the airspeed.
    #[serde(default, deserialize_with = "exact::array")]
    pub wind: [f64; 3],
    /// Gusts on top of the wind.
    pub gusts: Option<Gusts>,
    /// Impulses.
    pub impulses: Option<Impulses>,
}

/// `[outcome]`: when a drone counts as failed.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Outcome {
    /// Ground contact below this altitude [m] (altitude = -z for A and Q, Z for B).
    pub ground_altitude: f64,
    /// Tilt limit [rad]: beyond it the drone has lost control.
    pub max_tilt: f64,
    /// Position error limit [m] against the controller's setpoint.
    pub max_position_error: f64,
}

impl Default for Outcome {
    fn default() -> Self {
        Outcome {
            ground_altitude: 0.0,
            max_tilt: 1.2,
            max_position_error: 10.0,
        }
    }
}

/// A whole scenario file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// `[sim]`.
    pub sim: Sim,
    /// `[vehicle]`.
    pub vehicle: Vehicle,
    /// `[initial]`.
    #[serde(default)]
    pub initial: Initial,
    /// `[actuators]`.
    #[serde(default)]
    pub actuators: Actuators,
    /// `[controller]`; absent = hover at the initial mean position.
    pub controller: Option<Controller>,
    /// `[faults]`.
    #[serde(default)]
    pub faults: Faults,
    /// `[disturbances]`.
    #[serde(default)]
    pub disturbances: Disturbances,
    /// `[outcome]`.
    #[serde(default)]
    pub outcome: Outcome,
    /// `[record]`: trajectory recording; absent = none (overridable on the command line).
    pub record: Option<Record>,
    /// The TOML text the scenario was parsed from (written into recorded datasets).
    #[serde(skip)]
    pub source: String,
}

/// A group of recorded fields (`[record] fields`); see `docs/datasets.md` for the columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldGroup {
    /// The model's own state vector, in its own frames and layout.
    State,
    /// Position [m], NED.
    Position,
    /// Velocity [m/s], NED.
    Velocity,
    /// Attitude quaternion (w, x, y, z), body FRD to NED.
    Quaternion,
    /// ZYX Euler angles roll, pitch, yaw [rad], FRD / NED.
    Euler,
    /// Body rates [rad/s], FRD.
    BodyRates,
    /// Tilt: angle between body z and the vertical [rad].
    Tilt,
    /// Motor commands after the actuator limits [rad/s] (model B: rotor thrusts [N]).
    MotorCommands,
    /// Actual motor speeds after the lag [rad/s] (model B: thrusts [N]).
    MotorSpeeds,
    /// The controller's position setpoint [m], NED.
    Setpoint,
    /// The air velocity disturbance in effect over the step [m/s]: constant wind plus gust,
    /// NED (model B has no drag: it does not act there).
    Wind,
    /// The random impulse in effect over the step: force [N] in the model's inertial frame
    /// (NED; model B: Z up) and torque [N m] in its body frame (FRD; model B: FLU); zero
    /// between impulses.
    Impulse,
    /// The effective per-rotor thrust and torque factors over the step [1]: manufacturing
    /// spread times the fault in effect (a failed rotor 0, a loss of effectiveness its
    /// remaining fraction).
    RotorFactors,
}

impl FieldGroup {
    /// Every group, in column order.
    pub const ALL: [FieldGroup; 13] = [
        FieldGroup::State,
        FieldGroup::Position,
        FieldGroup::Velocity,
        FieldGroup::Quaternion,
        FieldGroup::Euler,
        FieldGroup::BodyRates,
        FieldGroup::Tilt,
        FieldGroup::MotorCommands,
        FieldGroup::MotorSpeeds,
        FieldGroup::Setpoint,
        FieldGroup::Wind,
        FieldGroup::Impulse,
        FieldGroup::RotorFactors,
    ];
}

/// Dataset file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordFormat {
    /// `trajectories.parquet`: one row per drone and sample.
    Parquet,
    /// `trajectories.npz`: dense `[samples, drones, fields]` arrays.
    Npy,
}

impl RecordFormat {
    /// Name as in the scenario and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            RecordFormat::Parquet => "parquet",
            RecordFormat::Npy => "npy",
        }
    }
}

/// Compression of `trajectories.parquet` pages.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordCompression {
    /// zstd, level 1 unless `zstd_level` says otherwise.
    Zstd,
    /// LZ4 (raw): faster, larger.
    Lz4,
    /// Uncompressed pages.
    None,
}

/// `[record]`: which drones and steps to record, and where.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    /// Record every K-th physics step (steps 0, K, 2K, ... below the run length).
    pub every: u32,
    /// Fraction of the drones recorded, a deterministic sample by drone index (default 1).
    #[serde(default = "default_fraction")]
    pub fraction: f64,
    /// File format (default parquet).
    #[serde(default = "default_format")]
    pub format: RecordFormat,
    /// Field groups (default all).
    #[serde(default = "default_fields")]
    pub fields: Vec<FieldGroup>,
    /// Parquet page compression (default zstd).
    #[serde(default = "default_compression")]
    pub compression: RecordCompression,
    /// zstd level, from zstd's fast levels (negative: faster, larger) to 22 (default 1); only
    /// with `compression = "zstd"`.
    #[serde(default)]
    pub zstd_level: Option<i32>,
}

fn default_compression() -> RecordCompression {
    RecordCompression::Zstd
}

fn default_fraction() -> f64 {
    1.0
}
fn default_format() -> RecordFormat {
    RecordFormat::Parquet
}
fn default_fields() -> Vec<FieldGroup> {
    FieldGroup::ALL.to_vec()
}
