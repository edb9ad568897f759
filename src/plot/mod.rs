//! Figures of a finished study folder, as PNG and SVG: sampled trajectories (top view,
//! altitude, tilt) from `trajectories.parquet`, the success rate against every randomised
//! parameter and a histogram of every outcome metric from `summary.json`.
//!
//! Each figure is drawn once per backend by the same code, so the PNG and the SVG show the
//! same thing. The PNG's text is rasterised with the bundled DejaVu Sans, so a machine without
//! any installed font still gets labelled figures. Every file goes through
//! [`write_atomic`]: an interrupted run never leaves a half-written figure.

mod axis;
mod draw;
mod summary;
mod tracks;

use crate::error::{Error, Result};
use crate::mc::output::{PLOTS_MANIFEST, SUMMARY, write_atomic};
use crate::mc::record::PARQUET as TRAJECTORIES;
use draw::{Figure, save};
use plotters::style::FontStyle;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use summary::{histograms, sensitivity};
use tracks::{read_tracks, successes};

/// Sub-folder of the study that receives the figures.
/// The figures' folder inside a study folder.
pub const PLOTS: &str = "plots";
/// Drones whose trajectories are drawn: more lines than this are unreadable.
const MAX_DRONES: usize = 20;
/// Font family that the bundled font is registered under (plotters' default family).
const FONT: &str = "sans-serif";
/// DejaVu Sans 2.37, Bitstream Vera license (`assets/DejaVuSans-LICENSE.txt`).
const FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Draws every figure the folder's files allow, as PNG and SVG, into `dir/plots/`; returns the paths written.
///
/// `dir` is a study folder written by `quadbatch run` or `quadbatch merge`. `summary.json` is
/// required and gives `success_vs_<parameter>` (success rate [%] against each randomised
/// parameter, in its own unit, with Wilson 95 % intervals) and `hist_<metric>` (drones per
/// histogram bin against the metric's value, log axis, [m], [deg] or [s]).
/// `trajectories.parquet`, when present, gives `trajectories_top` (north [m] against east
/// [m]), `altitude` ([m] against time [s]) and `tilt` ([deg] against time [s]) for the first
/// 20 drones it holds, each only where the columns it needs exist.
///
/// Errors name the file at fault: [`Error::Io`] when a file cannot be read or written,
/// [`Error::Json`] when `summary.json` or a Parquet file does not parse, and
/// [`Error::InvalidParameter`] when a column or key has the wrong type.
pub fn plot_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    plot_dir_with(dir, &PlotOptions::default())
}

/// What `quadbatch plot` draws beyond the defaults of [`plot_dir`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlotOptions {
    /// Draw only drones whose outcome is `success` (read from `outcomes.parquet`) in the
    /// trajectory figures: the recovery of a failure study's survivors rather than the first
    /// recorded drones, most of which may have crashed.
    pub survivors: bool,
    /// Most drones drawn in the trajectory figures, 1 to 20 (default 20).
    pub tracks: usize,
}

impl Default for PlotOptions {
    fn default() -> Self {
        PlotOptions {
            survivors: false,
            tracks: MAX_DRONES,
        }
    }
}

/// [`plot_dir`] with `options`. Besides [`plot_dir`]'s errors: `tracks` outside 1..=20 and,
/// with `survivors`, an `outcomes.parquet` that is missing or lacks `index` and `status`.
pub fn plot_dir_with(dir: &Path, options: &PlotOptions) -> Result<Vec<PathBuf>> {
    if !(1..=MAX_DRONES).contains(&options.tracks) {
        return Err(Error::invalid(
            "tracks",
            options.tracks,
            format!("must lie in 1..={MAX_DRONES}: more lines are unreadable"),
        ));
    }
    // Not while a run or merge publishes into the folder: its files would be half old, half new.
    let _lock = crate::mc::output::lock_for_reading(dir)?;
    register_font()?;
    let summary_path = dir.join(SUMMARY);
    let text = std::fs::read_to_string(&summary_path).map_err(|e| Error::io(&summary_path, e))?;
    let summary: Value = serde_json::from_str(&text).map_err(|e| Error::Json {
        path: summary_path.clone(),
        reason: e.to_string(),
    })?;
    if !summary.is_object() {
        return Err(json_err(&summary_path, "", "expected a JSON object"));
    }
    let title = study_title(dir, &summary);
    let mut figures: Vec<(String, Figure<'_>)> = Vec::new();

    let traj_path = dir.join(TRAJECTORIES);
    let mut tracks = None;
    if traj_path.is_file() {
        let dt = summary.pointer("/study/dt").and_then(Value::as_f64);
        let only = if options.survivors {
            Some(successes(&dir.join(crate::mc::output::OUTCOMES))?)
        } else {
            None
        };
        tracks = read_tracks(&traj_path, dt, options.tracks, only.as_deref())?;
    }
    if let Some(t) = &tracks {
        if t.has_top {
            figures.push(("trajectories_top".into(), Figure::Top(t)));
        }
        if t.has_alt {
            figures.push(("altitude".into(), Figure::Altitude(t)));
        }
        if t.has_tilt {
            figures.push(("tilt".into(), Figure::Tilt(t)));
        }
    }
    for s in sensitivity(&summary_path, &summary)? {
        figures.push((
            format!("success_vs_{}", file_stem(&s.parameter)),
            Figure::Success(s),
        ));
    }
    for h in histograms(&summary_path, &summary)? {
        figures.push((format!("hist_{}", file_stem(&h.metric)), Figure::Hist(h)));
    }

    let out = dir.join(PLOTS);
    std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    let mut written = Vec::with_capacity(2 * figures.len());
    for (name, fig) in &figures {
        written.extend(save(&out, name, &title, fig)?);
    }
    // What we wrote, so that a later study in this folder removes these figures (stale then)
    // and nothing else the user keeps in plots/. Earlier lists are kept: a figure of another
    // parameter drawn before is just as stale.
    let manifest = out.join(PLOTS_MANIFEST);
    let mut names: std::collections::BTreeSet<String> = std::fs::read_to_string(&manifest)
        .unwrap_or_default()
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    names.extend(
        written
            .iter()
            .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())),
    );
    let list: String = names.into_iter().map(|n| n + "\n").collect();
    write_atomic(&manifest, list.as_bytes())?;
    Ok(written)
}

/// Registers the bundled DejaVu Sans as plotters' `sans-serif` family. Needed before any
/// plotters text is laid out, SVG included: with the `ab_glyph` feature plotters knows no font
/// but the registered ones.
pub(crate) fn register_font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(Error::invalid(
            "assets/DejaVuSans.ttf",
            "bundled font",
            "is not a TrueType font ab_glyph can read",
        ))
    }
}

fn json_err(path: &Path, key: &str, reason: &str) -> Error {
    Error::Json {
        path: path.to_path_buf(),
        reason: if key.is_empty() {
            reason.to_string()
        } else {
            format!("`{key}`: {reason}")
        },
    }
}

fn parquet_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Json {
        path: path.to_path_buf(),
        reason: format!("parquet: {e}"),
    }
}

/// A parameter or metric name as a file-name part: `vehicle.D_v[0]` -> `vehicle.D_v_0`.
fn file_stem(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    s.trim_end_matches('_').to_string()
}

/// "NAME: model q, rk4, 2000 drones", NAME being the scenario's name where `summary.json`
/// carries one (`study.scenario_name` or `study.scenario`; today's summaries do not) and the
/// folder's otherwise.
fn study_title(dir: &Path, summary: &Value) -> String {
    let study = summary.get("study");
    let key = |k: &str| study.and_then(|s| s.get(k)).and_then(Value::as_str);
    let name = key("scenario_name")
        .or_else(|| key("scenario"))
        .map(str::to_string)
        .unwrap_or_else(|| {
            // Canonicalise so that `.` still gives the folder's name.
            let abs = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
            abs.file_name()
                .map_or("study".into(), |n| n.to_string_lossy().into_owned())
        });
    let mut parts = Vec::new();
    if let Some(m) = key("model") {
        parts.push(format!("model {m}"));
    }
    if let Some(i) = key("integrator") {
        parts.push(i.to_string());
    }
    if let Some(n) = summary.get("drones").and_then(Value::as_u64) {
        parts.push(format!("{n} drones"));
    }
    if parts.is_empty() {
        name
    } else {
        format!("{name}: {}", parts.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::summary::{param_hint, param_unit};
    use super::*;

    #[test]
    fn parameter_names_give_file_stems_units_and_hints() {
        assert_eq!(file_stem("vehicle.D_v[0]"), "vehicle.D_v_0");
        assert_eq!(param_unit("faults.stuck_motor.time"), Some("s"));
        assert_eq!(param_hint("initial.rates[2]"), Some("yaw rate r"));
    }
}
