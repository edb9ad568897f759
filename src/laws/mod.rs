//! The built-in control laws of the Monte Carlo engines, each described once ([`Law`]) and
//! listed once in the registry at the end of this file, from which the scenario's
//! `[controller]` kinds, the plan's [`ControlLaw`], the engines' dispatch, the per-drone state
//! columns and the law's uniform block in the kernel are all built.
//!
//! Adding a law `foo` touches three files:
//! 1. `src/laws/foo.rs`: its parameters (`[controller]` keys, serde schema, validation by
//!    field path), its compiled plan, the f64 reference and the f32 twin over
//!    [`Lane`] values (same function names and order of operations), its uniform block
//!    ([`law_uniforms!`]);
//! 2. `shaders/law_foo.wgsl`: the WGSL transcription of the twin (`LawState`, `law_load`,
//!    `law_store`, `law_tick`);
//! 3. this file: `mod foo;` and one line of the registry.
//!
//! The engines call a law once per control tick of a drone flown by the scenario's own
//! controller ([`crate::mc::ActionKind::Builtin`]); caller actions of the stepping API run the
//! PID's stages instead and never reach a law.

pub mod fault_tolerant;
pub mod geometric;
pub mod open_loop;
pub mod pid;

use crate::control::ControlVehicle;
use crate::error::{Error, Result};
use crate::lane::Lane;
use crate::scenario::{Dist, Gains, Scenario};
use nalgebra::{Vector3, Vector4};

pub use crate::engine::cpu::CtrlView as TwinView;
pub use crate::engine::reference::CtrlView as RefView;

/// State values per drone that every engine keeps for the built-in loops of the stepping API's
/// caller actions (the PID's two integrators, [`crate::control::twin::ControlState`]): they
/// share the law's columns, which are therefore at least this many.
pub const LOOPS_STATE: usize = 6;

/// What every engine gives a law at a control tick besides the state (the plant): the task's
/// setpoint, the control period, the drone's clock and faults. Model A's frames: NED [m],
/// yaw [rad].
#[derive(Clone, Copy, Debug)]
pub struct Tick {
    /// Position setpoint [m] of the task (the initial position for a law without a task).
    pub p_ref: Vector3<f64>,
    /// Velocity setpoint [m/s] of the task: the trajectory's (circle, figure-eight), zero for
    /// the others.
    pub v_ref: Vector3<f64>,
    /// Acceleration setpoint [m/s^2] of the task (feed-forward), zero but on a trajectory.
    pub a_ref: Vector3<f64>,
    /// Yaw setpoint [rad] of the task (0 without one).
    pub yaw: f64,
    /// Control period [s].
    pub h: f64,
    /// Physics step of the tick since the drone's episode began.
    pub step: u32,
    /// First physics step of the episode with a fault of the drone (failure, loss of
    /// effectiveness or stuck motor), [`crate::mc::NEVER`] without one: `step - fault_step`
    /// is the time since the fault in steps once `step >= fault_step`.
    pub fault_step: u32,
    /// First physics step at which the law knows of the episode's rotor failure (the failure
    /// step plus the drawn detection delay, [`Law::detection_delay`]), [`crate::mc::NEVER`]
    /// without a failure or for a law that draws no delay.
    pub detect_step: u32,
    /// The failed rotor, 0-based (meaningful once `step >= detect_step`).
    pub failed_rotor: u32,
}

/// The f64 engine's side of a tick: the controller's view of the state and the model's
/// actuators.
pub trait RefPlant {
    /// The controller's view of the state (NED / FRD).
    fn view(&self) -> RefView;
    /// Actuator commands from a collective thrust [N] and an FRD body torque [N m] by the
    /// model's mixer, clamped to the actuator limits.
    fn mix(&self, thrust: f64, tau: &Vector3<f64>) -> Vector4<f64>;
    /// Actuator commands (motor speeds [rad/s], model B: rotor thrusts [N]) clamped to the
    /// actuator limits.
    fn clamp(&self, u: Vector4<f64>) -> Vector4<f64>;
}

/// [`Tick`] for the f32 twin: one value per lane.
#[derive(Clone, Copy, Debug)]
pub struct TwinTick<'a, R> {
    /// Position setpoint [m].
    pub p_ref: [R; 3],
    /// Velocity setpoint [m/s] ([`Tick::v_ref`]).
    pub v_ref: [R; 3],
    /// Acceleration setpoint [m/s^2] ([`Tick::a_ref`]).
    pub a_ref: [R; 3],
    /// `sin_cos` of the yaw setpoint (constant per task: computed once by the engine).
    pub heading: (R, R),
    /// Control period [s].
    pub h: R,
    /// The step of every lane when all lanes share one clock (a study), else `None`.
    pub step: Option<u32>,
    /// Each lane's step since its episode began.
    pub steps: &'a [u32],
    /// Each lane's first fault step of the episode ([`Tick::fault_step`]).
    pub fault_steps: &'a [u32],
    /// Each lane's detection step ([`Tick::detect_step`]).
    pub detect_steps: &'a [u32],
    /// Each lane's failed rotor ([`Tick::failed_rotor`]).
    pub failed_rotors: &'a [u32],
}

/// [`RefPlant`] of the f32 twin.
pub trait TwinPlant<R: Lane> {
    /// The controller's view of the state (NED / FRD).
    fn view(&self) -> TwinView<R>;
    /// The model's mixer, clamped to the actuator limits.
    fn mix(&self, thrust: R, tau: [R; 3]) -> [R; 4];
    /// Actuator commands clamped to the actuator limits.
    fn clamp(&self, u: [R; 4]) -> [R; 4];
}

/// What compiling a law may use besides its own keys.
#[derive(Clone, Copy, Debug)]
pub struct LawContext {
    /// Physics step [s].
    pub dt: f64,
    /// Physics steps per control period.
    pub per: u32,
    /// Control period [s], `per * dt`.
    pub h: f64,
    /// The scenario's nominal vehicle and actuator limits.
    pub nominal: ControlVehicle,
    /// The model flown (its actuator limits are motor speeds, or rotor thrusts for model B).
    pub model: crate::model::ModelKind,
}

/// A WGSL type of a uniform member, with its alignment in the uniform address space.
pub trait WgslMember: bytemuck::Pod {
    /// Its WGSL spelling.
    fn wgsl() -> String;
    /// Alignment [B].
    const ALIGN: usize;
}

impl WgslMember for f32 {
    fn wgsl() -> String {
        "f32".into()
    }
    const ALIGN: usize = 4;
}

impl WgslMember for u32 {
    fn wgsl() -> String {
        "u32".into()
    }
    const ALIGN: usize = 4;
}

impl WgslMember for [f32; 4] {
    fn wgsl() -> String {
        "vec4<f32>".into()
    }
    const ALIGN: usize = 16;
}

impl WgslMember for [u32; 4] {
    fn wgsl() -> String {
        "vec4<u32>".into()
    }
    const ALIGN: usize = 16;
}

impl<const N: usize> WgslMember for [[f32; 4]; N] {
    fn wgsl() -> String {
        format!("array<vec4<f32>, {N}>")
    }
    const ALIGN: usize = 16;
}

impl<const N: usize> WgslMember for [[u32; 4]; N] {
    fn wgsl() -> String {
        format!("array<vec4<u32>, {N}>")
    }
    const ALIGN: usize = 16;
}

/// A law's uniform block: the struct `LawUniforms` of its kernel, the member `law` of the
/// controller's uniform `ctrl` (binding 6).
pub trait UniformBlock: bytemuck::Pod {
    /// Name, WGSL type and byte offset of every member, in order.
    fn members() -> Vec<(&'static str, String, usize)>;
}

/// No uniform block: the law reads only the built-in loops' constants.
impl UniformBlock for () {
    fn members() -> Vec<(&'static str, String, usize)> {
        Vec::new()
    }
}

/// Defines a law's uniform block from one field list: the `#[repr(C)]` host struct (`Pod`, so
/// without hidden padding), compile-time checks of WGSL's alignment, and [`UniformBlock`],
/// from which the WGSL struct and the layout test's list are generated.
#[macro_export]
macro_rules! law_uniforms {
    ($(#[doc = $sdoc:literal])* $name:ident { $($(#[doc = $doc:literal])* $f:ident: $t:ty,)* }) => {
        $(#[doc = $sdoc])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
        pub struct $name {
            $($(#[doc = $doc])* pub $f: $t,)*
        }
        $(const _: () = assert!(
            core::mem::offset_of!($name, $f) % <$t as $crate::laws::WgslMember>::ALIGN == 0,
            "uniform members start on their WGSL alignment"
        );)*
        const _: () = assert!(size_of::<$name>() % 16 == 0, "uniform blocks fill 16-byte rows");
        impl $crate::laws::UniformBlock for $name {
            fn members() -> Vec<(&'static str, String, usize)> {
                vec![$((
                    stringify!($f),
                    <$t as $crate::laws::WgslMember>::wgsl(),
                    core::mem::offset_of!($name, $f),
                ),)*]
            }
        }
    };
}

/// One built-in control law, written once: its scenario keys, its compiled plan, its f64
/// reference, its f32 twin and (in [`Law::WGSL`]) its kernel transcription.
pub trait Law: 'static {
    /// `kind` in `[controller]`.
    const NAME: &'static str;
    /// Whether the law tracks `controller.task` (then required, else refused).
    const TASK: bool;
    /// f32 state values per drone (integrators, memory), zero at the start of every episode;
    /// the engines keep them in [`LAW_STATE`] columns from `DYN_LAW`.
    const STATE: usize;
    /// `shaders/law_<name>.wgsl`: `struct LawState`, `law_load(o, i)`, `law_store(o, i, st)`
    /// and `law_tick(t: LawIn, st: LawState) -> LawOut` (see `shaders/mc.wgsl`).
    const WGSL: &'static str;
    /// The law's own keys of `[controller]` (all but `kind` and `task`).
    type Config: serde::de::DeserializeOwned + Clone + std::fmt::Debug + PartialEq;
    /// The law compiled for the engines (f64).
    type Plan: Clone + std::fmt::Debug + PartialEq + Send + Sync;
    /// The twin's constants, one value per lane.
    type Twin<R: Lane>: Send + Sync;
    /// The kernel's uniform block (`()` for none).
    type Uniforms: UniformBlock;
    /// Validates the keys; errors name the field path (`controller.<key>...`).
    fn validate(c: &Self::Config, s: &Scenario) -> Result<()>;
    /// Compiles validated keys.
    fn compile(c: &Self::Config, ctx: &LawContext) -> Result<Self::Plan>;
    /// The gains of the built-in loops, when the law has its own (the PID's).
    fn loop_gains(_p: &Self::Plan) -> Option<&Gains> {
        None
    }
    /// The delay [s] after a rotor failure before the law knows of it, drawn per drone by the
    /// plan ([`Tick::detect_step`]); `None` for a law that never learns of failures.
    fn detection_delay(_p: &Self::Plan) -> Option<Dist> {
        None
    }
    /// Writes the keys into the `Debug` form of `[controller]`, the input of the scenario hash
    /// of every `summary.json` (by default as the parsed `keys`).
    fn debug_keys(c: &Self::Config, d: &mut std::fmt::DebugStruct<'_, '_>) {
        d.field("keys", c);
    }
    /// The uniform block of `p`: the twin's own f32 roundings.
    fn uniforms(p: &Self::Plan) -> Self::Uniforms;
    /// The twin's constants of `p`.
    fn twin_params<R: Lane>(p: &Self::Plan) -> Self::Twin<R>;
    /// f64 reference: the actuator commands of one tick; updates the drone's state `st`.
    fn reference<P: RefPlant>(p: &Self::Plan, t: &Tick, st: &mut [f64], plant: &P) -> Vector4<f64>;
    /// f32 twin of [`Law::reference`].
    fn twin<R: Lane, P: TwinPlant<R>>(
        c: &Self::Twin<R>,
        t: &TwinTick<'_, R>,
        st: &mut [R],
        plant: &P,
    ) -> [R; 4];
}

/// `max` of a list, for the state width.
const fn max_of(v: &[usize]) -> usize {
    let mut m = 0;
    let mut k = 0;
    while k < v.len() {
        if v[k] > m {
            m = v[k];
        }
        k += 1;
    }
    m
}

/// The prefix `controller.` before a field path of a law's keys.
fn under_controller(path: &str) -> String {
    if path.is_empty() || path == "." {
        "controller".into()
    } else {
        format!("controller.{path}")
    }
}

/// Parses a law's keys from the `[controller]` table (its keys but `kind` and `task`): a
/// failure is `(field path, reason)`.
fn parse_keys<C: serde::de::DeserializeOwned>(
    keys: &toml::Table,
) -> std::result::Result<C, (String, String)> {
    serde_path_to_error::deserialize(toml::Value::Table(keys.clone())).map_err(|e| {
        (
            under_controller(&e.path().to_string()),
            e.into_inner().message().to_string(),
        )
    })
}

/// WGSL of a law's uniform block: `struct LawUniforms`, empty without members.
fn uniforms_wgsl<U: UniformBlock>() -> String {
    let m = U::members();
    if m.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "// Generated from the law's law_uniforms! list (src/laws/): do not edit.\nstruct LawUniforms {\n",
    );
    for (name, ty, _) in m {
        s.push_str(&format!("    {name}: {ty},\n"));
    }
    s.push_str("}\n");
    s
}

/// Everything the kernel of a law is assembled from, by name: its WGSL, the WGSL of its
/// uniform block, the block's members and size [B].
#[derive(Clone, Debug)]
pub struct LawKernel {
    /// `kind` in `[controller]`.
    pub name: &'static str,
    /// `shaders/law_<name>.wgsl`.
    pub wgsl: &'static str,
    /// `struct LawUniforms` ("" without a block).
    pub uniforms_wgsl: String,
    /// Name, WGSL type and byte offset of every member of the block.
    pub members: Vec<(&'static str, String, usize)>,
    /// Size of the block [B].
    pub uniforms_size: usize,
}

fn kernel_of<L: Law>() -> LawKernel {
    LawKernel {
        name: L::NAME,
        wgsl: L::WGSL,
        uniforms_wgsl: uniforms_wgsl::<L::Uniforms>(),
        members: L::Uniforms::members(),
        uniforms_size: size_of::<L::Uniforms>(),
    }
}

macro_rules! registry {
    ($($(#[doc = $doc:literal])* $variant:ident => $law:ty,)*) => {
        /// A scenario's built-in controller compiled for the engines: one variant per
        /// registered law, its [`Law::Plan`].
        #[derive(Clone, Debug, PartialEq)]
        pub enum ControlLaw {
            $($(#[doc = $doc])* $variant(<$law as Law>::Plan),)*
        }

        /// The law's own keys of a `[controller]` table, parsed ([`Law::Config`]).
        #[derive(Clone, Debug, PartialEq)]
        pub enum LawConfig {
            $($(#[doc = $doc])* $variant(<$law as Law>::Config),)*
        }

        /// The twin's constants of a plan's law ([`Law::Twin`]).
        pub enum LawTwin<R: Lane> {
            $($(#[doc = $doc])* $variant(<$law as Law>::Twin<R>),)*
        }

        /// `kind` of every registered law, in registry order.
        pub const LAW_NAMES: &[&str] = &[$(<$law as Law>::NAME,)*];

        /// State columns per drone of every engine: the widest law's, at least
        /// [`LOOPS_STATE`].
        pub const LAW_STATE: usize = max_of(&[LOOPS_STATE, $(<$law as Law>::STATE,)*]);

        /// The kernel pieces of every registered law, in registry order.
        pub fn kernels() -> Vec<LawKernel> {
            vec![$(kernel_of::<$law>(),)*]
        }

        impl LawConfig {
            /// Parses the keys of law `kind` (all of `[controller]` but `kind` and `task`);
            /// a failure is `(field path, reason)`.
            pub fn parse(kind: &str, keys: &toml::Table) -> std::result::Result<Self, (String, String)> {
                $(if kind == <$law as Law>::NAME {
                    return parse_keys::<<$law as Law>::Config>(keys).map(LawConfig::$variant);
                })*
                Err((
                    "controller.kind".into(),
                    format!("unknown controller `{kind}`, expected one of: {}", LAW_NAMES.join(", ")),
                ))
            }

            /// `kind` of the law.
            pub fn name(&self) -> &'static str {
                match self {
                    $(LawConfig::$variant(_) => <$law as Law>::NAME,)*
                }
            }

            /// The law's variant name in the registry (`Pid`, `OpenLoop`).
            pub fn variant(&self) -> &'static str {
                match self {
                    $(LawConfig::$variant(_) => stringify!($variant),)*
                }
            }

            /// [`Law::debug_keys`].
            pub fn debug_keys(&self, d: &mut std::fmt::DebugStruct<'_, '_>) {
                match self {
                    $(LawConfig::$variant(c) => <$law as Law>::debug_keys(c, d),)*
                }
            }

            /// Whether the law tracks `controller.task` ([`Law::TASK`]).
            pub fn takes_task(&self) -> bool {
                match self {
                    $(LawConfig::$variant(_) => <$law as Law>::TASK,)*
                }
            }

            /// [`Law::validate`].
            pub fn validate(&self, s: &Scenario) -> Result<()> {
                match self {
                    $(LawConfig::$variant(c) => <$law as Law>::validate(c, s),)*
                }
            }

            /// [`Law::compile`].
            pub fn compile(&self, ctx: &LawContext) -> Result<ControlLaw> {
                match self {
                    $(LawConfig::$variant(c) => Ok(ControlLaw::$variant(<$law as Law>::compile(c, ctx)?)),)*
                }
            }
        }

        impl ControlLaw {
            /// `kind` of the law.
            pub fn name(&self) -> &'static str {
                match self {
                    $(ControlLaw::$variant(_) => <$law as Law>::NAME,)*
                }
            }

            /// [`Law::TASK`].
            pub fn takes_task(&self) -> bool {
                match self {
                    $(ControlLaw::$variant(_) => <$law as Law>::TASK,)*
                }
            }

            /// [`Law::loop_gains`].
            pub fn loop_gains(&self) -> Option<&Gains> {
                match self {
                    $(ControlLaw::$variant(p) => <$law as Law>::loop_gains(p),)*
                }
            }

            /// [`Law::detection_delay`].
            pub fn detection_delay(&self) -> Option<Dist> {
                match self {
                    $(ControlLaw::$variant(p) => <$law as Law>::detection_delay(p),)*
                }
            }

            /// The pieces of the law's kernel.
            pub fn kernel(&self) -> LawKernel {
                match self {
                    $(ControlLaw::$variant(_) => kernel_of::<$law>(),)*
                }
            }

            /// The bytes of the law's uniform block ([`Law::uniforms`]).
            pub fn uniform_bytes(&self) -> Vec<u8> {
                match self {
                    $(ControlLaw::$variant(p) => bytemuck::bytes_of(&<$law as Law>::uniforms(p)).to_vec(),)*
                }
            }

            /// [`Law::twin_params`].
            pub fn twin_params<R: Lane>(&self) -> LawTwin<R> {
                match self {
                    $(ControlLaw::$variant(p) => LawTwin::$variant(<$law as Law>::twin_params::<R>(p)),)*
                }
            }

            /// [`Law::reference`]: the commands of one tick.
            #[inline]
            pub fn reference<P: RefPlant>(&self, t: &Tick, st: &mut [f64], plant: &P) -> Vector4<f64> {
                match self {
                    $(ControlLaw::$variant(p) => <$law as Law>::reference(p, t, st, plant),)*
                }
            }
        }

        impl<R: Lane> LawTwin<R> {
            /// [`Law::twin`]: the commands of one tick, every lane.
            #[inline(always)]
            pub fn command<P: TwinPlant<R>>(&self, t: &TwinTick<'_, R>, st: &mut [R], plant: &P) -> [R; 4] {
                match self {
                    $(LawTwin::$variant(c) => <$law as Law>::twin(c, t, st, plant),)*
                }
            }
        }
    };
}

// The registry: one line per law (variant of `ControlLaw` => its `Law` type).
registry! {
    /// Cascaded PID tracking the task ([`pid::Pid`]).
    Pid => pid::Pid,
    /// Piecewise-constant motor schedule ([`open_loop::OpenLoop`]).
    OpenLoop => open_loop::OpenLoop,
    /// The PID until a rotor failure is detected, then the relaxed hover on three rotors
    /// ([`fault_tolerant::FaultTolerant`]).
    FaultTolerant => fault_tolerant::FaultTolerant,
    /// SE(3) tracking controller of Lee, Leok and McClamroch ([`geometric::Geometric`]).
    Geometric => geometric::Geometric,
}

impl Error {
    /// The error of a law's keys that failed to parse.
    pub(crate) fn law_keys(origin: &str, (field, reason): (String, String)) -> Error {
        Error::scenario(origin, field, &reason)
    }
}

/// The checks of a law that flies the nominal vehicle through the built-in mixer: each named
/// nominal value (`vehicle.<name>`, the law divides by it) positive, and the motors' limit
/// given (`actuators.max`; a preset has one). `law` names the controller in the messages.
pub(crate) fn check_nominal(s: &Scenario, law: &str, values: &[(&str, f64)]) -> Result<()> {
    for (name, val) in values {
        crate::scenario::positive(
            &format!("vehicle.{name} (nominal, used by the {law} controller)"),
            *val,
        )?;
    }
    if s.actuator_max().is_none() {
        return Err(crate::scenario::bad(
            "actuators.max",
            "missing",
            &format!("required by the {law} controller without a preset"),
        ));
    }
    Ok(())
}
