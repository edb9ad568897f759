//! Vehicle parameters of the two seed models (SPEC sec. 1.2, 2.2), presets (SPEC sec. 4) and
//! validation.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Parameters of model A (Newton-Euler, "+" layout) and model Q (same physics, quaternion
/// attitude). SI units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsA {
    /// Mass [kg].
    pub m: f64,
    /// Gravitational acceleration [m/s^2].
    pub g: f64,
    /// Principal inertia about body x [kg m^2].
    pub ixx: f64,
    /// Principal inertia about body y [kg m^2].
    pub iyy: f64,
    /// Principal inertia about body z [kg m^2].
    pub izz: f64,
    /// Centre-to-rotor distance [m].
    pub l: f64,
    /// Thrust coefficient, `F_i = c_T w_i^2` [N s^2/rad^2].
    pub c_t: f64,
    /// Rotor torque coefficient, `T_i = c_Q w_i^2` [N m s^2/rad^2].
    pub c_q: f64,
    /// Linear drag on the inertial velocity, diagonal [N s/m].
    pub d_v: [f64; 3],
    /// Angular drag on the body rates, diagonal [N m s/rad].
    pub d_omega: [f64; 3],
}

/// Parameters of model B (Euler-Lagrange, "x" layout, Z up). SI units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsB {
    /// Mass [kg].
    pub m: f64,
    /// Gravitational acceleration [m/s^2].
    pub g: f64,
    /// Principal inertia about body x [kg m^2].
    pub ixx: f64,
    /// Principal inertia about body y [kg m^2].
    pub iyy: f64,
    /// Principal inertia about body z [kg m^2].
    pub izz: f64,
    /// Rotor spacing along body x [m].
    pub a: f64,
    /// Rotor spacing along body y [m].
    pub b: f64,
    /// Yaw reaction torque per newton of thrust, `c_Q / c_T` [m]; 0 reproduces the seed.
    pub k_q: f64,
}

/// Gravity used by the presets [m/s^2].
pub const G: f64 = 9.81;

// Crazyflie 2.x (CrazyS / Foerster) and F450-class (Luukkonen) constants, SPEC sec. 4.
const CF_MASS: f64 = 0.027;
const CF_INERTIA: [f64; 3] = [1.657171e-5, 1.657171e-5, 2.9261652e-5];
const CF_ARM: f64 = 0.046;
const CF_CT: f64 = 1.28192e-8;
const CF_KQ: f64 = 5.964552e-3;
/// Foerster's K_aero [kg/rad]; times the hover sum of rotor speeds it gives D_v.
const CF_K_AERO: [f64; 3] = [9.1785e-7, 9.1785e-7, 10.311e-7];
const F450_MASS: f64 = 0.468;
const F450_INERTIA: [f64; 3] = [4.856e-3, 4.856e-3, 8.801e-3];
const F450_ARM: f64 = 0.225;
const F450_CT: f64 = 2.980e-6;
const F450_CQ: f64 = 1.140e-7;
const F450_DRAG: f64 = 0.25;

/// Highest motor speed of a preset [rad/s] (SPEC sec. 4: 2618 for the Crazyflie, ~880 assumed
/// for the F450 class).
pub fn preset_max_speed(name: &str) -> Option<f64> {
    match name {
        "crazyflie2" => Some(2618.0),
        "f450" => Some(880.0),
        _ => None,
    }
}

/// Names of the shipped vehicle presets.
pub const PRESETS: [&str; 2] = ["crazyflie2", "f450"];

impl ParamsA {
    /// Crazyflie 2.x (SPEC sec. 4): 27 g, 46 mm arm, D_v from Foerster's K_aero at hover.
    pub fn crazyflie2() -> Self {
        let w_h = (CF_MASS * G / (4.0 * CF_CT)).sqrt();
        let d_v = CF_K_AERO.map(|k| k * 4.0 * w_h);
        ParamsA {
            m: CF_MASS,
            g: G,
            ixx: CF_INERTIA[0],
            iyy: CF_INERTIA[1],
            izz: CF_INERTIA[2],
            l: CF_ARM,
            c_t: CF_CT,
            c_q: CF_KQ * CF_CT,
            d_v,
            d_omega: [0.0; 3],
        }
    }

    /// ~0.5 kg F450-class frame (SPEC sec. 4).
    pub fn f450() -> Self {
        ParamsA {
            m: F450_MASS,
            g: G,
            ixx: F450_INERTIA[0],
            iyy: F450_INERTIA[1],
            izz: F450_INERTIA[2],
            l: F450_ARM,
            c_t: F450_CT,
            c_q: F450_CQ,
            d_v: [F450_DRAG; 3],
            d_omega: [0.0; 3],
        }
    }

    /// A preset by name (`crazyflie2`, `f450`).
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "crazyflie2" => Ok(Self::crazyflie2()),
            "f450" => Ok(Self::f450()),
            _ => Err(Error::invalid(
                "preset",
                name,
                format!("unknown preset; known: {}", PRESETS.join(", ")),
            )),
        }
    }

    /// Hover motor speed `sqrt(m g / (4 c_T))` [rad/s].
    pub fn hover_speed(&self) -> f64 {
        (self.m * self.g / (4.0 * self.c_t)).sqrt()
    }

    /// Model B parameters of the same vehicle: "x" layout with `a = b = sqrt(2) l` (SPEC sec. 4).
    pub fn to_b(&self) -> ParamsB {
        let ab = std::f64::consts::SQRT_2 * self.l;
        ParamsB {
            m: self.m,
            g: self.g,
            ixx: self.ixx,
            iyy: self.iyy,
            izz: self.izz,
            a: ab,
            b: ab,
            k_q: self.c_q / self.c_t,
        }
    }

    /// Checks every field; `prefix` names the vehicle in the error, e.g. `params[3]`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        positive(prefix, "m", self.m)?;
        finite_nonneg(prefix, "g", self.g)?;
        positive(prefix, "Ixx", self.ixx)?;
        positive(prefix, "Iyy", self.iyy)?;
        positive(prefix, "Izz", self.izz)?;
        positive(prefix, "l", self.l)?;
        finite_nonneg(prefix, "c_T", self.c_t)?;
        finite_nonneg(prefix, "c_Q", self.c_q)?;
        for (i, d) in self.d_v.iter().enumerate() {
            finite_nonneg(prefix, format_args!("D_v[{i}]"), *d)?;
        }
        for (i, d) in self.d_omega.iter().enumerate() {
            finite_nonneg(prefix, format_args!("D_omega[{i}]"), *d)?;
        }
        Ok(())
    }

    /// Packs into the column order of [`crate::model::ModelKind::param_names`].
    pub fn to_array(&self) -> [f64; 14] {
        [
            self.m,
            self.g,
            self.ixx,
            self.iyy,
            self.izz,
            self.l,
            self.c_t,
            self.c_q,
            self.d_v[0],
            self.d_v[1],
            self.d_v[2],
            self.d_omega[0],
            self.d_omega[1],
            self.d_omega[2],
        ]
    }

    /// Inverse of [`ParamsA::to_array`]. Missing entries read as NaN, which
    /// [`ParamsA::validate`] rejects.
    pub fn from_array(a: &[f64]) -> Self {
        let a = |k: usize| a.get(k).copied().unwrap_or(f64::NAN);
        ParamsA {
            m: a(0),
            g: a(1),
            ixx: a(2),
            iyy: a(3),
            izz: a(4),
            l: a(5),
            c_t: a(6),
            c_q: a(7),
            d_v: [a(8), a(9), a(10)],
            d_omega: [a(11), a(12), a(13)],
        }
    }
}

impl ParamsB {
    /// Crazyflie 2.x in the "x" layout (SPEC sec. 4).
    pub fn crazyflie2() -> Self {
        ParamsA::crazyflie2().to_b()
    }

    /// F450 class in the "x" layout (SPEC sec. 4).
    pub fn f450() -> Self {
        ParamsA::f450().to_b()
    }

    /// A preset by name (`crazyflie2`, `f450`).
    pub fn preset(name: &str) -> Result<Self> {
        ParamsA::preset(name).map(|p| p.to_b())
    }

    /// Hover thrust per rotor `m g / 4` [N].
    pub fn hover_thrust(&self) -> f64 {
        self.m * self.g / 4.0
    }

    /// Checks every field; `prefix` names the vehicle in the error.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        positive(prefix, "m", self.m)?;
        finite_nonneg(prefix, "g", self.g)?;
        positive(prefix, "Ixx", self.ixx)?;
        positive(prefix, "Iyy", self.iyy)?;
        positive(prefix, "Izz", self.izz)?;
        positive(prefix, "a", self.a)?;
        positive(prefix, "b", self.b)?;
        finite_nonneg(prefix, "k_Q", self.k_q)?;
        Ok(())
    }

    /// Packs into the column order of [`crate::model::ModelKind::param_names`].
    pub fn to_array(&self) -> [f64; 8] {
        [
            self.m, self.g, self.ixx, self.iyy, self.izz, self.a, self.b, self.k_q,
        ]
    }

    /// Inverse of [`ParamsB::to_array`]. Missing entries read as NaN, which
    /// [`ParamsB::validate`] rejects.
    pub fn from_array(a: &[f64]) -> Self {
        let a = |k: usize| a.get(k).copied().unwrap_or(f64::NAN);
        ParamsB {
            m: a(0),
            g: a(1),
            ixx: a(2),
            iyy: a(3),
            izz: a(4),
            a: a(5),
            b: a(6),
            k_q: a(7),
        }
    }
}

fn field(prefix: &str, name: impl std::fmt::Display) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

fn positive(prefix: &str, name: impl std::fmt::Display, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            field(prefix, name),
            v,
            "must be finite and > 0",
        ))
    }
}

// The name is formatted only on an error: every drone's parameters pass through here.
fn finite_nonneg(prefix: &str, name: impl std::fmt::Display, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            field(prefix, name),
            v,
            "must be finite and >= 0",
        ))
    }
}
