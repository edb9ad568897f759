//! Where the motor commands of a control tick come from ([`ActionKind`]).

use crate::error::{Error, Result};
use crate::model::ModelKind;

/// Where the motor commands of a control tick come from. Setpoints and commands are in model
/// A's frames for every model: NED inertial [m], [m/s]; FRD body rates [rad/s]; yaw [rad].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ActionKind {
    /// The scenario's own controller: the built-in cascaded PID on its task, or its open-loop
    /// schedule. No actions are read.
    Builtin,
    /// Motor commands: speeds [rad/s] for models A and Q, rotor thrusts [N] for model B,
    /// clamped to the actuator limits; the motors follow them with the scenario's lag.
    Motors,
    /// Collective thrust [N] and FRD body rates `p, q, r` [rad/s], tracked by the built-in
    /// rate loop (rates limited to `controller.gains.max_rate`).
    ThrustRates,
    /// NED velocity [m/s] and yaw [rad] setpoints for the built-in velocity, attitude and rate
    /// loops (speed limited to `controller.gains.max_velocity`).
    Velocity,
    /// NED position [m] and yaw [rad] setpoints for the whole built-in cascade.
    Position,
}

impl ActionKind {
    /// Every kind, in the order of [`ActionKind::code`].
    pub const ALL: [ActionKind; 5] = [
        ActionKind::Builtin,
        ActionKind::Motors,
        ActionKind::ThrustRates,
        ActionKind::Velocity,
        ActionKind::Position,
    ];

    /// Values per drone and control period (0 for [`ActionKind::Builtin`]).
    pub const fn width(self) -> usize {
        match self {
            ActionKind::Builtin => 0,
            _ => ACTION_WIDTH,
        }
    }

    /// Name as in the APIs (`builtin`, `motors`, `thrust_rates`, `velocity`, `position`).
    pub const fn name(self) -> &'static str {
        match self {
            ActionKind::Builtin => "builtin",
            ActionKind::Motors => "motors",
            ActionKind::ThrustRates => "thrust_rates",
            ActionKind::Velocity => "velocity",
            ActionKind::Position => "position",
        }
    }

    /// Code shared with the kernel (`ACTION_*` in mc.wgsl).
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// Parses [`ActionKind::name`].
    pub fn parse(field: &str, s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                Error::invalid(
                    field,
                    s,
                    "expected builtin, motors, thrust_rates, velocity or position",
                )
            })
    }

    /// What each of the four values is, with its unit, for `model`.
    pub fn fields(self, model: ModelKind) -> [&'static str; ACTION_WIDTH] {
        match self {
            ActionKind::Builtin => ["", "", "", ""],
            ActionKind::Motors => model.description().input.action_fields(),
            ActionKind::ThrustRates => [
                "collective thrust [N]",
                "roll rate p [rad/s]",
                "pitch rate q [rad/s]",
                "yaw rate r [rad/s]",
            ],
            ActionKind::Velocity => ["v_north [m/s]", "v_east [m/s]", "v_down [m/s]", "yaw [rad]"],
            ActionKind::Position => ["north [m]", "east [m]", "down [m]", "yaw [rad]"],
        }
    }
}

/// Values per drone of every action kind but [`ActionKind::Builtin`].
pub const ACTION_WIDTH: usize = 4;
