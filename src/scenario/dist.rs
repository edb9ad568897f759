//! [`Dist`]: a scalar of the schema that is fixed or drawn per drone; its parameters' checks
//! and its draws.

use super::validate::bad;
use crate::error::Result;
use serde::Deserialize;
use serde::de::{self, Deserializer};
use statrs::distribution::{ContinuousCDF, Normal};

/// A scalar that is either fixed or drawn per drone. In TOML: a number, or a table with
/// `dist` = `uniform` {min, max}, `truncated_normal` {mean, std, min, max}, `lognormal`
/// {median, sigma}, or `relative` {spread} (uniform within +-spread x the nominal value).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Dist {
    /// Always this value.
    Fixed {
        /// The value.
        value: f64,
    },
    /// Uniform on [min, max].
    Uniform {
        /// Lower end.
        min: f64,
        /// Upper end.
        max: f64,
    },
    /// Normal(mean, std) restricted to [min, max], sampled by inverse CDF.
    TruncatedNormal {
        /// Mean.
        mean: f64,
        /// Standard deviation (> 0).
        std: f64,
        /// Lower end.
        min: f64,
        /// Upper end.
        max: f64,
    },
    /// `median * exp(sigma * N(0, 1))`.
    LogNormal {
        /// Median (> 0).
        median: f64,
        /// Log-space standard deviation (>= 0).
        sigma: f64,
    },
    /// Uniform on nominal x [1 - spread, 1 + spread]; needs a nominal value (a preset).
    Relative {
        /// Relative half-width, in [0, 1).
        spread: f64,
    },
}

impl Default for Dist {
    fn default() -> Self {
        Dist::Fixed { value: 0.0 }
    }
}

impl<'de> Deserialize<'de> for Dist {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let v = toml::Value::deserialize(d)?;
        let num = |v: &toml::Value| -> Option<f64> {
            match v {
                toml::Value::Float(f) => Some(*f),
                toml::Value::Integer(i) => Some(*i as f64),
                _ => None,
            }
        };
        if let Some(x) = num(&v) {
            return Ok(Dist::Fixed { value: x });
        }
        let toml::Value::Table(t) = v else {
            return Err(de::Error::custom(
                "expected a number or a table with `dist` (uniform, truncated_normal, lognormal, relative)",
            ));
        };
        let kind = match t.get("dist") {
            Some(toml::Value::String(s)) => s.clone(),
            Some(_) => return Err(de::Error::custom("`dist` must be a string")),
            None => return Err(de::Error::custom("missing key `dist`")),
        };
        let keys: &[&str] = match kind.as_str() {
            "uniform" => &["min", "max"],
            "truncated_normal" => &["mean", "std", "min", "max"],
            "lognormal" => &["median", "sigma"],
            "relative" => &["spread"],
            other => {
                return Err(de::Error::custom(format!(
                    "unknown dist `{other}`, expected uniform, truncated_normal, lognormal or relative"
                )));
            }
        };
        for k in t.keys() {
            if k != "dist" && !keys.contains(&k.as_str()) {
                return Err(de::Error::custom(format!(
                    "unknown key `{k}` for dist = \"{kind}\", expected {}",
                    keys.join(", ")
                )));
            }
        }
        let get = |k: &str| -> std::result::Result<f64, D::Error> {
            let v = t
                .get(k)
                .ok_or_else(|| de::Error::custom(format!("dist = \"{kind}\" needs `{k}`")))?;
            num(v).ok_or_else(|| de::Error::custom(format!("`{k}` must be a number")))
        };
        Ok(match kind.as_str() {
            "uniform" => Dist::Uniform {
                min: get("min")?,
                max: get("max")?,
            },
            "truncated_normal" => Dist::TruncatedNormal {
                mean: get("mean")?,
                std: get("std")?,
                min: get("min")?,
                max: get("max")?,
            },
            "lognormal" => Dist::LogNormal {
                median: get("median")?,
                sigma: get("sigma")?,
            },
            _ => Dist::Relative {
                spread: get("spread")?,
            },
        })
    }
}

/// The uniform `u` in [0, 1) as the lognormal uses it: moved half a step of the RNG's 2^-24
/// grid off 0 and clamped below 1, so the inverse normal CDF stays finite; `u = 1` gives the
/// largest value any draw can reach.
fn lognormal_u(u: f64) -> f64 {
    let step = 1.0 / (1u32 << 24) as f64;
    (u + 0.5 * step).min(1.0 - 0.5 * step)
}

impl Dist {
    /// A fixed value.
    pub const fn fixed(value: f64) -> Self {
        Dist::Fixed { value }
    }

    /// Checks the parameters; `has_nominal` says whether `relative` is allowed here.
    pub fn validate(&self, field: &str, has_nominal: bool) -> Result<()> {
        let finite = |k: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(bad(&format!("{field}.{k}"), v, "must be finite"))
            }
        };
        match *self {
            Dist::Fixed { value } => {
                if !value.is_finite() {
                    return Err(bad(field, value, "must be finite"));
                }
            }
            Dist::Uniform { min, max } => {
                finite("min", min)?;
                finite("max", max)?;
                if min > max {
                    return Err(bad(
                        &format!("{field}.max"),
                        max,
                        &format!("must be >= min ({min})"),
                    ));
                }
                if !(max - min).is_finite() {
                    return Err(bad(
                        field,
                        format!("[{min}, {max}]"),
                        "width must be finite",
                    ));
                }
            }
            Dist::TruncatedNormal {
                mean,
                std,
                min,
                max,
            } => {
                finite("mean", mean)?;
                finite("std", std)?;
                finite("min", min)?;
                finite("max", max)?;
                if std <= 0.0 {
                    return Err(bad(&format!("{field}.std"), std, "must be > 0"));
                }
                if min >= max {
                    return Err(bad(
                        &format!("{field}.max"),
                        max,
                        &format!("must be > min ({min})"),
                    ));
                }
                // The inverse CDF needs a window with probability mass f64 can resolve.
                let n = Normal::new(mean, std).map_err(|e| bad(field, mean, &e.to_string()))?;
                if n.cdf(max) - n.cdf(min) < 1e-9 {
                    return Err(bad(
                        field,
                        format!("[{min}, {max}]"),
                        "window holds no probability mass",
                    ));
                }
            }
            Dist::LogNormal { median, sigma } => {
                finite("median", median)?;
                finite("sigma", sigma)?;
                if median <= 0.0 {
                    return Err(bad(&format!("{field}.median"), median, "must be > 0"));
                }
                if sigma < 0.0 {
                    return Err(bad(&format!("{field}.sigma"), sigma, "must be >= 0"));
                }
            }
            Dist::Relative { spread } => {
                if !has_nominal {
                    return Err(bad(
                        field,
                        "relative",
                        "needs a nominal value: set vehicle.preset",
                    ));
                }
                if !(0.0..1.0).contains(&spread) {
                    return Err(bad(
                        &format!("{field}.spread"),
                        spread,
                        "must lie in [0, 1)",
                    ));
                }
            }
        }
        Ok(())
    }

    /// A draw from one uniform `u` in [0, 1); `nominal` is used by `relative` only.
    pub fn sample(&self, nominal: f64, u: f64) -> f64 {
        match *self {
            Dist::Fixed { value } => value,
            Dist::Uniform { min, max } => min + (max - min) * u,
            Dist::TruncatedNormal {
                mean,
                std,
                min,
                max,
            } => match Normal::new(mean, std) {
                Ok(n) => {
                    let (lo, hi) = (n.cdf(min), n.cdf(max));
                    n.inverse_cdf((lo + (hi - lo) * u).clamp(0.0, 1.0))
                        .clamp(min, max)
                }
                Err(_) => mean,
            },
            Dist::LogNormal { median, sigma } => {
                median * (sigma * Normal::standard().inverse_cdf(lognormal_u(u))).exp()
            }
            Dist::Relative { spread } => nominal * (1.0 - spread + 2.0 * spread * u),
        }
    }

    /// Smallest and largest value a draw can take (`nominal` for `relative`), for binning.
    pub fn range(&self, nominal: f64) -> (f64, f64) {
        match *self {
            Dist::Fixed { value } => (value, value),
            Dist::Uniform { min, max } | Dist::TruncatedNormal { min, max, .. } => (min, max),
            Dist::LogNormal { median, sigma } => {
                let z = Normal::standard().inverse_cdf(lognormal_u(1.0));
                (median * (-sigma * z).exp(), median * (sigma * z).exp())
            }
            Dist::Relative { spread } => (nominal * (1.0 - spread), nominal * (1.0 + spread)),
        }
    }

    /// The centre of the distribution: fixed value, midpoint, mean (clamped to the window),
    /// median, or `nominal` for `relative`.
    pub fn center(&self, nominal: f64) -> f64 {
        match *self {
            Dist::Fixed { value } => value,
            Dist::Uniform { min, max } => 0.5 * (min + max),
            Dist::TruncatedNormal { mean, min, max, .. } => mean.clamp(min, max),
            Dist::LogNormal { median, .. } => median,
            Dist::Relative { .. } => nominal,
        }
    }

    /// True when every drone gets the same value.
    pub fn is_fixed(&self) -> bool {
        matches!(self, Dist::Fixed { .. } | Dist::Relative { spread: 0.0 })
            || matches!(self, Dist::Uniform { min, max } if min == max)
    }
}
