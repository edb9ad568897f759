//! What the sensitivity and histogram figures draw, read from `summary.json`: the success
//! rate against every randomised parameter, and the histogram of every outcome metric.

use super::json_err;
use crate::error::Result;
use crate::mc::stats::{BINS_PER_DECADE, HIST_MIN, wilson_95};
use serde_json::Value;
use std::path::Path;

/// Success rate of one randomised parameter, bin by bin.
pub(super) struct Sensitivity {
    pub(super) parameter: String,
    pub(super) unit: Option<String>,
    /// Overall success rate of the study [0, 1], drawn as a reference line.
    pub(super) overall: Option<f64>,
    /// Non-empty bins.
    pub(super) bins: Vec<RateBin>,
}

/// One bin of the sensitivity table.
#[derive(Clone, Copy)]
pub(super) struct RateBin {
    /// Bin centre, in the parameter's unit.
    pub(super) x: f64,
    /// Success rate [0, 1].
    pub(super) rate: f64,
    /// Its 95 % interval [0, 1], where known.
    pub(super) ci: Option<(f64, f64)>,
}

/// Field `key` of `v` as a number (absent or null: `None`); `at` names it in the error.
fn num(path: &Path, v: &Value, key: &str, at: &str) -> Result<Option<f64>> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(x) => x
            .as_f64()
            .map(Some)
            .ok_or_else(|| json_err(path, at, "expected a number")),
    }
}

pub(super) fn sensitivity(path: &Path, summary: &Value) -> Result<Vec<Sensitivity>> {
    let Some(entries) = summary.get("sensitivity") else {
        return Ok(Vec::new());
    };
    let entries = entries
        .as_array()
        .ok_or_else(|| json_err(path, "sensitivity", "expected an array"))?;
    let overall = summary
        .pointer("/success_probability/estimate")
        .and_then(Value::as_f64);
    let mut out = Vec::new();
    for (k, e) in entries.iter().enumerate() {
        let at = |rest: &str| format!("sensitivity[{k}]{rest}");
        let parameter = e
            .get("parameter")
            .and_then(Value::as_str)
            .ok_or_else(|| json_err(path, &at(".parameter"), "expected a string"))?
            .to_string();
        let bins = e
            .get("bins")
            .and_then(Value::as_array)
            .ok_or_else(|| json_err(path, &at(".bins"), "expected an array"))?;
        let mut pts = Vec::new();
        for (j, b) in bins.iter().enumerate() {
            let key = |f: &str| at(&format!(".bins[{j}].{f}"));
            let get = |f: &str| num(path, b, f, &key(f));
            let (Some(lo), Some(hi)) = (get("lo")?, get("hi")?) else {
                return Err(json_err(path, &key("lo"), "every bin needs `lo` and `hi`"));
            };
            let drones = get("drones")?;
            let success = get("success")?;
            // An empty bin has no rate; drawing it at 0 % would read as a failure.
            let rate = match (get("success_rate")?, drones, success) {
                (Some(r), _, _) => r,
                (None, Some(n), Some(s)) if n > 0.0 => s / n,
                _ => continue,
            };
            // The interval comes from the file where it carries one, else from the counts
            // with the formula the study's own interval uses.
            let ci = match b.get("ci95").and_then(Value::as_array).map(Vec::as_slice) {
                Some([l, h]) => l.as_f64().zip(h.as_f64()),
                _ => drones
                    .zip(success)
                    .filter(|&(n, _)| n > 0.0)
                    .map(|(n, s)| wilson_95(s as u64, n as u64)),
            };
            pts.push(RateBin {
                x: 0.5 * (lo + hi),
                rate,
                ci,
            });
        }
        if pts.is_empty() {
            continue;
        }
        let unit = e
            .get("unit")
            .and_then(Value::as_str)
            .map(str::to_string)
            .or_else(|| param_unit(&parameter).map(str::to_string));
        out.push(Sensitivity {
            parameter,
            unit,
            overall,
            bins: pts,
        });
    }
    Ok(out)
}

/// Unit of a randomised parameter named as in the sensitivity table (src/mc/stats.rs).
pub(super) fn param_unit(name: &str) -> Option<&'static str> {
    let base = name.split('[').next().unwrap_or(name);
    Some(match base {
        "vehicle.m" => "kg",
        "vehicle.Ixx" | "vehicle.Iyy" | "vehicle.Izz" => "kg m²",
        "vehicle.l" => "m",
        "vehicle.c_T" => "N s²/rad²",
        "vehicle.c_Q" => "N m s²/rad²",
        "vehicle.D_v" => "N s/m",
        "vehicle.D_omega" => "N m s/rad",
        "rotor_c_T" | "rotor_c_Q" => "× nominal",
        "initial.position" => "m",
        "initial.velocity" => "m/s",
        "initial.attitude" => "rad",
        "initial.rates" => "rad/s",
        "faults.loss_of_effectiveness.fraction" => "fraction",
        "controller.detection_delay" => "s",
        "disturbances.gusts.intensity" => "m/s",
        b if b.starts_with("faults.") && b.ends_with(".time") => "s",
        _ => return None,
    })
}

/// What an initial-state component means, model A layout (NED, ZYX Euler angles).
pub(super) fn param_hint(name: &str) -> Option<&'static str> {
    let (base, idx) = name.split_once('[')?;
    let idx: usize = idx.trim_end_matches(']').parse().ok()?;
    let names: [&str; 3] = match base {
        "initial.position" | "initial.velocity" => ["north", "east", "down"],
        "initial.attitude" => ["roll", "pitch", "yaw"],
        "initial.rates" => ["roll rate p", "pitch rate q", "yaw rate r"],
        _ => return None,
    };
    names.get(idx).copied()
}

/// Histogram of one outcome metric: (lower edge, upper edge, drones) of every non-empty bin
/// above [`HIST_MIN`], in display units.
pub(super) struct Histogram {
    pub(super) metric: String,
    pub(super) quantity: String,
    pub(super) unit: Option<&'static str>,
    pub(super) bins: Vec<(f64, f64, u64)>,
    /// Drones below [`HIST_MIN`] (bin 0, zero included): no place on a log axis.
    pub(super) below: u64,
    /// (label, value in display units) of the percentiles marked on the figure.
    pub(super) marks: Vec<(String, f64)>,
}

/// Quantity, unit and the factor to display units of a metric named `<quantity>_<unit>`.
fn metric_meta(name: &str) -> (String, Option<&'static str>, f64) {
    let (q, unit, f) = if let Some(q) = name.strip_suffix("_rad") {
        // Degrees, as in the tilt figure: nobody reads 0.52 rad at a glance.
        (q, Some("deg"), 180.0 / std::f64::consts::PI)
    } else if let Some(q) = name.strip_suffix("_m") {
        (q, Some("m"), 1.0)
    } else if let Some(q) = name.strip_suffix("_s") {
        (q, Some("s"), 1.0)
    } else {
        (name, None, 1.0)
    };
    (q.replace('_', " "), unit, f)
}

pub(super) fn histograms(path: &Path, summary: &Value) -> Result<Vec<Histogram>> {
    let Some(metrics) = summary.pointer("/accumulators/metrics") else {
        return Ok(Vec::new());
    };
    let metrics = metrics
        .as_object()
        .ok_or_else(|| json_err(path, "accumulators.metrics", "expected an object"))?;
    let edge = |k: u32| HIST_MIN * 10f64.powf(f64::from(k) / f64::from(BINS_PER_DECADE));
    let mut out = Vec::new();
    for (name, acc) in metrics {
        let key = format!("accumulators.metrics.{name}.hist");
        let Some(hist) = acc.get("hist") else {
            continue;
        };
        let hist = hist
            .as_object()
            .ok_or_else(|| json_err(path, &key, "expected an object of bin -> count"))?;
        let (quantity, unit, f) = metric_meta(name);
        let mut bins = Vec::new();
        let mut below = 0;
        for (b, c) in hist {
            let bad = || json_err(path, &format!("{key}.{b}"), "expected bin index -> count");
            let b: u32 = b.parse().map_err(|_| bad())?;
            let c = c.as_u64().ok_or_else(bad)?;
            if b == 0 {
                below += c;
            } else if c > 0 {
                bins.push((edge(b - 1) * f, edge(b) * f, c));
            }
        }
        if bins.is_empty() {
            continue;
        }
        // serde_json's map sorts keys as text ("10" before "9"): sort by value.
        bins.sort_by(|a, b| a.0.total_cmp(&b.0));
        let report = summary.pointer(&format!("/metrics/{name}"));
        let marks = ["p50", "p99"]
            .iter()
            .filter_map(|p| {
                let v = report?.get(*p)?.as_f64()? * f;
                (v > 0.0).then(|| (p.to_string(), v))
            })
            .collect();
        out.push(Histogram {
            metric: name.clone(),
            quantity,
            unit,
            bins,
            below,
            marks,
        });
    }
    Ok(out)
}
