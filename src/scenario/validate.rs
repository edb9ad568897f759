//! Validation of a parsed scenario: every value checked, each error naming its field path
//! (`vehicle.m.max`, `faults.rotor_failure.probability`), and the checks of single values
//! (finite, positive, representable in f32) the laws share.

use super::dist::Dist;
use super::schema::{Controller, Record, RecordCompression, Scenario, Task, TaskKind};
use crate::batch::validate_params;
use crate::error::{Error, Result};
use crate::model::ModelKind;
use crate::params::ParamsA;

pub(crate) fn bad(field: &str, value: impl std::fmt::Display, reason: &str) -> Error {
    Error::invalid(field, value, reason)
}

impl Record {
    /// Checks the values; errors name the field.
    pub fn validate(&self) -> Result<()> {
        if self.every == 0 {
            return Err(bad("record.every", 0, "must be >= 1 (physics steps)"));
        }
        if !(self.fraction > 0.0 && self.fraction <= 1.0) {
            return Err(bad("record.fraction", self.fraction, "must lie in (0, 1]"));
        }
        if self.fields.is_empty() {
            return Err(bad("record.fields", "[]", "name at least one field group"));
        }
        if let Some(level) = self.zstd_level {
            if self.compression != RecordCompression::Zstd {
                return Err(bad(
                    "record.zstd_level",
                    level,
                    "applies only to compression = \"zstd\"",
                ));
            }
            // 0 would silently mean zstd's own default (3): ask for a level by its number.
            if level == 0 || parquet::basic::ZstdLevel::try_new(level).is_err() {
                return Err(bad(
                    "record.zstd_level",
                    level,
                    "must be a zstd level: 1 to 22, or negative for zstd's fast levels",
                ));
            }
        }
        Ok(())
    }
}

impl Scenario {
    /// Checks every value; errors name the field path.
    pub fn validate(&self) -> Result<()> {
        let s = &self.sim;
        positive("sim.dt", s.dt)?;
        positive_f64("sim.duration", s.duration)?;
        positive_f64("sim.control_rate", s.control_rate)?;
        if s.drones == 0 {
            return Err(bad("sim.drones", 0, "must be >= 1"));
        }
        let per = 1.0 / (s.dt * s.control_rate);
        let steps = s.duration / s.dt;
        if per.is_finite() && per < 1.0 - 1e-9 {
            return Err(bad(
                "sim.control_rate",
                s.control_rate,
                &format!("must not exceed the physics rate 1/dt = {} Hz", 1.0 / s.dt),
            ));
        }
        if !per.is_finite() || (per - per.round()).abs() > 1e-9 * per {
            return Err(bad(
                "sim.control_rate",
                s.control_rate,
                &format!("1/dt = {} Hz must be a whole multiple of it", 1.0 / s.dt),
            ));
        }
        // The rates fit; what is wrong is a run without a whole control period.
        if per > steps.max(1.0) {
            return Err(bad(
                "sim.duration",
                s.duration,
                &format!(
                    "must last at least one control period ({} s = {} physics steps at {} Hz)",
                    per.round() * s.dt,
                    per.round(),
                    s.control_rate
                ),
            ));
        }
        if s.duration / s.dt > u32::MAX as f64 {
            return Err(bad("sim.duration", s.duration, "more than 2^32 - 1 steps"));
        }
        if !matches!(s.backend.as_str(), "auto" | "gpu" | "cpu" | "reference") {
            return Err(bad(
                "sim.backend",
                &s.backend,
                "expected auto, gpu, cpu or reference",
            ));
        }
        let v = &self.vehicle;
        let has_nominal = match &v.preset {
            Some(p) => {
                ParamsA::preset(p).map_err(|_| {
                    bad(
                        "vehicle.preset",
                        p,
                        "unknown preset; known: crazyflie2, f450",
                    )
                })?;
                true
            }
            None => false,
        };
        let scalars: [(&str, &Option<Dist>); 7] = [
            ("m", &v.m),
            ("Ixx", &v.ixx),
            ("Iyy", &v.iyy),
            ("Izz", &v.izz),
            ("l", &v.l),
            ("c_T", &v.c_t),
            ("c_Q", &v.c_q),
        ];
        for (name, d) in scalars {
            let field = format!("vehicle.{name}");
            match d {
                Some(d) => d.validate(&field, has_nominal)?,
                None if !has_nominal => {
                    return Err(bad(&field, "missing", "required without vehicle.preset"));
                }
                None => {}
            }
        }
        for (name, arr) in [("D_v", &v.d_v), ("D_omega", &v.d_omega)] {
            if let Some(a) = arr {
                for (k, d) in a.iter().enumerate() {
                    d.validate(&format!("vehicle.{name}[{k}]"), has_nominal)?;
                }
            }
        }
        if let Some(g) = v.g {
            nonneg("vehicle.g", g)?;
        }
        unit_interval_open("vehicle.rotor_c_T_spread", v.rotor_c_t_spread)?;
        unit_interval_open("vehicle.rotor_c_Q_spread", v.rotor_c_q_spread)?;
        // Every value a distribution can produce must be physical, checked at both ends.
        let nom = self.preset_params();
        let nominal_of = |f: fn(&ParamsA) -> f64| nom.as_ref().map_or(f64::NAN, f);
        let ranged: [(&str, &Option<Dist>, f64, bool); 7] = [
            ("m", &v.m, nominal_of(|p| p.m), true),
            ("Ixx", &v.ixx, nominal_of(|p| p.ixx), true),
            ("Iyy", &v.iyy, nominal_of(|p| p.iyy), true),
            ("Izz", &v.izz, nominal_of(|p| p.izz), true),
            ("l", &v.l, nominal_of(|p| p.l), true),
            ("c_T", &v.c_t, nominal_of(|p| p.c_t), false),
            ("c_Q", &v.c_q, nominal_of(|p| p.c_q), false),
        ];
        for (name, d, n, strictly) in ranged {
            if let Some(d) = d {
                check_range(&format!("vehicle.{name}"), d, n, strictly)?;
            }
        }
        for (name, arr, base) in [
            ("D_v", &v.d_v, nom.map_or([0.0; 3], |p| p.d_v)),
            ("D_omega", &v.d_omega, nom.map_or([0.0; 3], |p| p.d_omega)),
        ] {
            if let Some(a) = arr {
                for (k, d) in a.iter().enumerate() {
                    check_range(&format!("vehicle.{name}[{k}]"), d, base[k], false)?;
                }
            }
        }
        let nominal = self.nominal()?;
        nominal.validate("vehicle (nominal)")?;
        // Fixed values are every drone's draw: refuse what the f32 engines cannot hold now,
        // not at the first drone (ranges of drawn values are checked above and in
        // `sample_vehicle`).
        params_in_f32(self.sim.model, &nominal, "vehicle (nominal, in f32)")?;

        let i = &self.initial;
        for (name, arr) in [
            ("position", &i.position),
            ("velocity", &i.velocity),
            ("attitude", &i.attitude),
            ("rates", &i.rates),
        ] {
            for (k, d) in arr.iter().enumerate() {
                let field = format!("initial.{name}[{k}]");
                d.validate(&field, false)?;
                check_f32_range(&field, d, 0.0)?;
            }
        }
        let a = &self.actuators;
        nonneg_f64("actuators.motor_time_constant", a.motor_time_constant)?;
        nonneg("actuators.min", a.min)?;
        if let Some(max) = a.max {
            positive("actuators.max", max)?;
        }
        if let Some(c) = &self.controller {
            self.validate_controller(c)?;
        }
        let a = &self.actuators;
        if let Some(max) = self.actuator_max()
            && max <= a.min
        {
            return Err(bad(
                "actuators.min",
                a.min,
                &format!("must be below the actuator maximum ({max})"),
            ));
        }
        for (name, f) in [
            ("rotor_failure", &self.faults.rotor_failure),
            ("loss_of_effectiveness", &self.faults.loss_of_effectiveness),
            ("stuck_motor", &self.faults.stuck_motor),
        ] {
            if let Some(f) = f {
                let p = format!("faults.{name}");
                f.time.validate(&format!("{p}.time"), false)?;
                if f.time.range(0.0).0 < 0.0 {
                    return Err(bad(
                        &format!("{p}.time"),
                        f.time.range(0.0).0,
                        "fault times must be >= 0 s",
                    ));
                }
                if !(0.0..=1.0).contains(&f.probability) {
                    return Err(bad(
                        &format!("{p}.probability"),
                        f.probability,
                        "must lie in [0, 1]",
                    ));
                }
                match (name, &f.fraction) {
                    ("loss_of_effectiveness", None) => {
                        return Err(bad(
                            &format!("{p}.fraction"),
                            "missing",
                            "required for loss_of_effectiveness",
                        ));
                    }
                    ("loss_of_effectiveness", Some(d)) => {
                        d.validate(&format!("{p}.fraction"), false)?;
                        let (lo, hi) = d.range(0.0);
                        if lo < 0.0 || hi > 1.0 {
                            return Err(bad(
                                &format!("{p}.fraction"),
                                format!("[{lo}, {hi}]"),
                                "must lie in [0, 1]",
                            ));
                        }
                    }
                    (_, Some(_)) => {
                        return Err(bad(
                            &format!("{p}.fraction"),
                            "given",
                            "only loss_of_effectiveness takes a fraction",
                        ));
                    }
                    _ => {}
                }
            }
        }
        let d = &self.disturbances;
        for (k, w) in d.wind.iter().enumerate() {
            finite(&format!("disturbances.wind[{k}]"), *w)?;
        }
        if let Some(g) = &d.gusts {
            match g.intensity {
                // A plain number keeps its own message ("-1: must be finite and >= 0").
                Dist::Fixed { value } => nonneg("disturbances.gusts.intensity", value)?,
                d => check_range("disturbances.gusts.intensity", &d, f64::NAN, false)?,
            }
            positive_f64("disturbances.gusts.time_constant", g.time_constant)?;
        }
        if let Some(i) = &d.impulses {
            nonneg_f64("disturbances.impulses.rate", i.rate)?;
            positive_f64("disturbances.impulses.duration", i.duration)?;
            check_range("disturbances.impulses.force", &i.force, f64::NAN, false)?;
            check_range("disturbances.impulses.torque", &i.torque, f64::NAN, false)?;
        }
        let o = &self.outcome;
        finite("outcome.ground_altitude", o.ground_altitude)?;
        positive_f64("outcome.max_tilt", o.max_tilt)?;
        positive("outcome.max_position_error", o.max_position_error)?;
        if let Some(r) = &self.record {
            r.validate()?;
        }
        Ok(())
    }
}

/// The library's own check of what the f32 engines receive (as `Batch::set_params` does): the
/// parameters `model` takes (model B: `a`, `b`, `k_Q = c_Q / c_T` derived from them) rounded
/// to f32, then validated, so that a value that vanishes or overflows in f32 is refused rather
/// than run. `prefix` names the vehicle in the error.
pub(super) fn params_in_f32(model: ModelKind, p: &ParamsA, prefix: &str) -> Result<()> {
    let rounded = |v: &[f64]| v.iter().map(|&x| x as f32 as f64).collect::<Vec<_>>();
    let set = (model.description().params.from_a)(p);
    validate_params(model, &rounded(&set), prefix)
}

/// `d` validates and its whole range is >= 0 (> 0 when `strictly`).
fn check_range(field: &str, d: &Dist, nominal: f64, strictly: bool) -> Result<()> {
    d.validate(field, !nominal.is_nan())?;
    let (lo, hi) = d.range(nominal);
    let ok = if strictly { lo > 0.0 } else { lo >= 0.0 };
    if !ok || !hi.is_finite() {
        let want = if strictly { "> 0" } else { ">= 0" };
        return Err(bad(
            field,
            format!("[{lo}, {hi}]"),
            &format!("every draw must be finite and {want}"),
        ));
    }
    check_f32_range(field, d, nominal)
}

/// Both ends of the range of `d` pass [`in_f32`]. Draws lie between the ends and rounding to
/// f32 is monotonic, so no draw overflows; a draw that vanishes is caught where it is drawn
/// ([`Scenario::sample_vehicle`]).
fn check_f32_range(field: &str, d: &Dist, nominal: f64) -> Result<()> {
    let (lo, hi) = d.range(nominal);
    in_f32(field, lo)?;
    in_f32(field, hi)
}

impl Scenario {
    fn validate_controller(&self, c: &Controller) -> Result<()> {
        // `from_toml` has reported a parse failure with the file's name; a `Scenario` built
        // otherwise gets it here.
        let law = c
            .law()
            .map_err(|(field, reason)| bad(&field, "given", &reason))?;
        if law.takes_task() {
            let task = c.task.as_ref().ok_or_else(|| {
                bad(
                    "controller.task",
                    "missing",
                    &format!("required for kind = \"{}\"", law.name()),
                )
            })?;
            validate_task(task)?;
        } else if c.task.is_some() {
            return Err(bad(
                "controller.task",
                "given",
                "not used by this controller kind",
            ));
        }
        law.validate(self)
    }
}

fn validate_task(t: &Task) -> Result<()> {
    let kind = match t.kind {
        TaskKind::Hover => "hover",
        TaskKind::Waypoints => "waypoints",
        TaskKind::Step => "step",
        TaskKind::Circle => "circle",
        TaskKind::FigureEight => "figure_eight",
    };
    // The keys each type takes; `yaw` is every type's heading setpoint.
    let takes: &[&str] = match t.kind {
        TaskKind::Hover => &["position", "yaw"],
        TaskKind::Waypoints => &["points", "radius", "yaw"],
        TaskKind::Step => &["from", "to", "at", "yaw"],
        TaskKind::Circle | TaskKind::FigureEight => &["centre", "radius", "period", "yaw"],
    };
    // Optional where taken: the waypoints' acceptance radius (it has a default).
    let optional = |key: &str| key == "radius" && t.kind == TaskKind::Waypoints;
    let given = [
        ("position", t.position.is_some()),
        ("points", t.points.is_some()),
        ("radius", t.radius.is_some()),
        ("from", t.from.is_some()),
        ("to", t.to.is_some()),
        ("at", t.at.is_some()),
        ("centre", t.centre.is_some()),
        ("period", t.period.is_some()),
    ];
    for (key, present) in given {
        if present && !takes.contains(&key) {
            return Err(bad(
                &format!("controller.task.{key}"),
                "given",
                &format!(
                    "not a key of type = \"{kind}\" (it takes {})",
                    takes.join(", ")
                ),
            ));
        }
    }
    for (key, present) in given {
        if !present && takes.contains(&key) && !optional(key) {
            return Err(bad(
                &format!("controller.task.{key}"),
                "missing",
                &format!("required for type = \"{kind}\""),
            ));
        }
    }
    let vec3 = |name: &str, v: &[f64; 3]| -> Result<()> {
        for (k, x) in v.iter().enumerate() {
            finite(&format!("controller.task.{name}[{k}]"), *x)?;
        }
        Ok(())
    };
    finite("controller.task.yaw", t.yaw)?;
    if t.yaw.abs() > std::f64::consts::TAU {
        return Err(bad(
            "controller.task.yaw",
            t.yaw,
            "must lie within [-2 pi, 2 pi] rad",
        ));
    }
    if let Some(r) = t.radius {
        positive("controller.task.radius", r)?;
    }
    if let Some(p) = &t.position {
        vec3("position", p)?;
    }
    if let Some(points) = &t.points {
        if points.is_empty() {
            return Err(bad(
                "controller.task.points",
                "[]",
                "needs at least one point",
            ));
        }
        for (k, p) in points.iter().enumerate() {
            vec3(&format!("points[{k}]"), p)?;
        }
    }
    if let Some(p) = &t.from {
        vec3("from", p)?;
    }
    if let Some(p) = &t.to {
        vec3("to", p)?;
    }
    if let Some(at) = t.at {
        nonneg_f64("controller.task.at", at)?;
    }
    if let Some(c) = &t.centre {
        vec3("centre", c)?;
    }
    if let Some(p) = t.period {
        // Turned into a phase step per physics step on the host (`mc::Trajectory`), whose
        // bound needs the physics step: checked there.
        positive_f64("controller.task.period", p)?;
    }
    Ok(())
}

/// Smallest magnitude a nonzero f32 holds (the least subnormal, 2^-149).
const F32_TINY: f64 = 1.401298464324817e-45;

/// `v` survives the rounding to f32 of the cpu and gpu engines: no overflow to infinity, and
/// a nonzero value does not become 0 (a mass of 1e39 kg or an inertia of 1e-46 kg m^2 would
/// otherwise run as infinite or zero). Checked for every value the engines take in f32.
pub(crate) fn in_f32(field: &str, v: f64) -> Result<()> {
    let r = v as f32;
    if !r.is_finite() {
        Err(bad(
            field,
            format!("{v:e}"),
            &format!(
                "overflows f32, the precision of the cpu and gpu engines (|value| <= {:e})",
                f32::MAX
            ),
        ))
    } else if v != 0.0 && r == 0.0 {
        Err(bad(
            field,
            format!("{v:e}"),
            &format!(
                "vanishes in f32, the precision of the cpu and gpu engines (|value| >= {F32_TINY:e} or 0)"
            ),
        ))
    } else {
        Ok(())
    }
}

/// Finite, and representable in f32 ([`in_f32`]).
pub(crate) fn finite(field: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        in_f32(field, v)
    } else {
        Err(bad(field, v, "must be finite"))
    }
}

/// Finite and > 0, and representable in f32 ([`in_f32`]).
pub(crate) fn positive(field: &str, v: f64) -> Result<()> {
    positive_f64(field, v)?;
    in_f32(field, v)
}

/// Finite and >= 0, and representable in f32 ([`in_f32`]).
pub(crate) fn nonneg(field: &str, v: f64) -> Result<()> {
    nonneg_f64(field, v)?;
    in_f32(field, v)
}

/// Finite and > 0, for values used only in f64 on the host (times, rates turned into steps).
pub(crate) fn positive_f64(field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, v, "must be finite and > 0"))
    }
}

/// Finite and >= 0, for values used only in f64 on the host.
pub(crate) fn nonneg_f64(field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(bad(field, v, "must be finite and >= 0"))
    }
}

fn unit_interval_open(field: &str, v: f64) -> Result<()> {
    if (0.0..1.0).contains(&v) {
        Ok(())
    } else {
        Err(bad(field, v, "must lie in [0, 1)"))
    }
}
