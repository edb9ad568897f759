//! Monte Carlo scenario files (TOML): schema, validation with field paths, and deterministic
//! per-drone sampling of vehicles and initial states.
//!
//! Every key is documented, with units and defaults, in `docs/scenario.md`. Unknown keys are
//! errors naming the key and its path; every value is checked and an error names its field
//! path (`vehicle.m.max`, `faults.rotor_failure.probability`). Draws come from the
//! counter-based RNG ([`crate::rng`]) keyed by (seed, drone index, stream, counter), so drone
//! `i` gets the same vehicle and initial state whatever N, chunking, backend or shard.

mod dist;
/// Fixed-length arrays of the schema (`wind`, `D_v`, `initial.*`, setpoints, schedule `u`):
/// exactly `N` entries. serde's own `[T; N]` stops reading after `N` entries, and the TOML
/// deserializer does not check for more, so a longer array would be cut silently.
pub(crate) mod exact;
mod sample;
mod schema;
mod validate;

pub use dist::Dist;
pub use schema::{
    Actuators, Controller, DEFAULT_WAYPOINT_RADIUS, Disturbances, Faults, FieldGroup, Gusts,
    Impulses, Initial, Outcome, Record, RecordCompression, RecordFormat, RotorChoice, RotorFault,
    Scenario, Sim, Task, TaskKind, Vehicle,
};
pub(crate) use validate::{bad, nonneg, nonneg_f64, positive};

use crate::error::{Error, Result};
use crate::model::description::InputKind;
use crate::params::ParamsA;
use std::path::Path;

pub use crate::laws::open_loop::ScheduleEntry;
pub use crate::laws::pid::Gains;

impl Scenario {
    /// Parses TOML text; `origin` names the source in errors. Unknown keys and bad values are
    /// errors naming their field path.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let de = toml::Deserializer::parse(text).map_err(|e| Error::Json {
            path: origin.into(),
            reason: toml_error(&e, text),
        })?;
        let s: Scenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            Error::scenario(origin, field, e.into_inner().message())
        })?;
        if let Some(c) = &s.controller {
            // The law's own keys, with the same field paths as the rest of the file.
            c.law().map_err(|e| Error::law_keys(origin, e))?;
        }
        let mut s = s;
        s.source = text.to_string();
        s.validate().map_err(|e| match e {
            Error::InvalidParameter {
                field,
                value,
                reason,
            } => Error::Scenario {
                file: origin.to_string(),
                field,
                reason: format!("{value}: {reason}"),
            },
            other => other,
        })?;
        Ok(s)
    }

    /// Reads and parses a scenario file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Actuator upper limit: `actuators.max`, else the preset's motor speed limit (model B:
    /// the thrust `c_T w_max^2` at that speed). `None` without either.
    pub fn actuator_max(&self) -> Option<f64> {
        if let Some(m) = self.actuators.max {
            return Some(m);
        }
        let preset = self.vehicle.preset.as_deref()?;
        let w = crate::params::preset_max_speed(preset)?;
        Some(match self.sim.model.description().input {
            InputKind::MotorSpeeds => w,
            k @ InputKind::RotorThrusts => k.from_speed(w, self.nominal().ok()?.c_t),
        })
    }

    /// The preset's parameters, if a preset is named.
    pub fn preset_params(&self) -> Option<ParamsA> {
        self.vehicle
            .preset
            .as_deref()
            .and_then(|p| ParamsA::preset(p).ok())
    }
}

/// A TOML syntax error on one line, `line L, column C: message`, its quoted text cut: the
/// parser's own rendering echoes the source line whole.
fn toml_error(e: &toml::de::Error, text: &str) -> String {
    let msg = crate::error::clip_quoted(e.message().trim());
    match e.span() {
        Some(span) => {
            let before = text.get(..span.start).unwrap_or(text);
            let line = before.matches('\n').count() + 1;
            let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
            format!("line {line}, column {column}: {msg}")
        }
        None => msg,
    }
}
