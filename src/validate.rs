//! Validation against the oracle's golden files with the tolerances of SPEC sec. 7.4, shared by
//! `quadbatch validate` and the test suite.
//!
//! Metrics (SPEC sec. 6): **scaled** `max_k max_{i in k} |a_i - b_i| / error_scale[k]` for single
//! derivatives, **mixed** `max_k max_{i in k} |a_i - b_i| / max(max_{i in k} |b_i|, 1)` for states.

use crate::backend::{Backend, CpuBackend, ReferenceBackend};
use crate::batch::{Batch, StepConfig};
use crate::error::{Error, Result};
use crate::model::ModelKind;
use crate::model::description::ParamKind;
use crate::oracle::{self, AnalyticCase, DerivativeCase, GoldenFile, InputSegment, TrajectoryCase};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// SPEC 7.4: f64 derivative vs golden `xdot`, scaled.
pub const F64_DERIVATIVE_SCALED: f64 = 1e-13;
/// SPEC 7.4: f32 derivative, scaled bound `F32_DERIV_BASE + F32_DERIV_PER_MARGIN / margin`.
pub const F32_DERIV_BASE: f64 = 2e-6;
/// See [`F32_DERIV_BASE`].
pub const F32_DERIV_PER_MARGIN: f64 = 2e-7;
/// SPEC 7.4: f64 trajectory vs golden states, mixed.
pub const F64_TRAJECTORY_MIXED: f64 = 1e-10;
/// SPEC 7.4: f32 RK4 trajectory (1000 steps at 1 ms) vs f64 `x_final`, mixed.
pub const F32_TRAJECTORY_MIXED: f64 = 5e-4;
/// SPEC 7.4: per-case f32 bound `max(F32_CASE_FLOOR, F32_CASE_FACTOR * f32_numpy error)`.
pub const F32_CASE_FLOOR: f64 = 1e-5;
/// See [`F32_CASE_FLOOR`].
pub const F32_CASE_FACTOR: f64 = 10.0;
/// SPEC 7.2: f32 state-update rounding grows about linearly, ~5e-7 per step (mixed).
pub const F32_PER_STEP_MIXED: f64 = 5e-7;
/// SPEC 7.4: analytic cases, f64 RK4 vs closed form, absolute.
pub const ANALYTIC_ABS: f64 = 1e-9;

/// Block-mixed error per block.
pub fn mixed_blocks(model: ModelKind, a: &[f64], b: &[f64]) -> Vec<f64> {
    model
        .blocks()
        .iter()
        .map(|r| {
            let scale = b[r.clone()].iter().fold(1.0f64, |m, v| m.max(v.abs()));
            let err = r.clone().fold(0.0f64, |m, i| m.max(abs_diff(a[i], b[i])));
            err / scale
        })
        .collect()
}

/// Block-mixed error (max over blocks).
pub fn mixed(model: ModelKind, a: &[f64], b: &[f64]) -> f64 {
    mixed_blocks(model, a, b).into_iter().fold(0.0, f64::max)
}

/// Scaled error (max over blocks of 3).
pub fn scaled(a: &[f64], b: &[f64], scale: &[f64]) -> f64 {
    (0..a.len()).fold(0.0f64, |m, i| m.max(abs_diff(a[i], b[i]) / scale[i / 3]))
}

/// `|a - b|`, infinite when either is NaN so that a NaN never passes.
pub fn abs_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).abs();
    if d.is_nan() { f64::INFINITY } else { d }
}

/// The backends `validate` can run; f32 backends get f64 batches rounded to f32.
pub trait Evaluator {
    /// Short name (`reference`, `cpu`, `gpu`).
    fn name(&self) -> &'static str;
    /// True for f64 arithmetic.
    fn is_f64(&self) -> bool;
    /// Derivatives of every drone, SoA.
    fn derivatives(&mut self, batch: &Batch<f64>) -> Result<Vec<f64>>;
    /// Advances by `steps`.
    fn advance(&mut self, batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) -> Result<()>;
}

impl Evaluator for ReferenceBackend {
    fn name(&self) -> &'static str {
        "reference"
    }
    fn is_f64(&self) -> bool {
        true
    }
    fn derivatives(&mut self, batch: &Batch<f64>) -> Result<Vec<f64>> {
        Backend::derivatives(self, batch)
    }
    fn advance(&mut self, batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) -> Result<()> {
        self.step(batch, cfg, steps)
    }
}

/// Runs an f32 [`Backend`] on f64 batches: rounds in, widens out (f32 -> f64 -> f32 is exact,
/// so segment boundaries add no rounding).
pub fn advance_f32<B: Backend<Scalar = f32>>(
    b: &mut B,
    batch: &mut Batch<f64>,
    cfg: &StepConfig,
    steps: u32,
) -> Result<()> {
    let mut b32 = batch.convert::<f32>()?;
    b.step(&mut b32, cfg, steps)?;
    *batch = b32.convert::<f64>()?;
    Ok(())
}

impl Evaluator for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu"
    }
    fn is_f64(&self) -> bool {
        false
    }
    fn derivatives(&mut self, batch: &Batch<f64>) -> Result<Vec<f64>> {
        Backend::derivatives(self, &batch.convert::<f32>()?)
    }
    fn advance(&mut self, batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) -> Result<()> {
        advance_f32(self, batch, cfg, steps)
    }
}

/// One check of one case.
#[derive(Clone, Debug)]
pub struct CaseResult {
    /// Case id.
    pub id: String,
    /// Group (tag and check).
    pub group: String,
    /// Measured metric.
    pub metric: f64,
    /// Bound it must not exceed.
    pub bound: f64,
}

impl CaseResult {
    /// `metric <= bound` (NaN fails).
    pub fn pass(&self) -> bool {
        self.metric <= self.bound
    }
    fn ratio(&self) -> f64 {
        if self.metric.is_nan() {
            f64::INFINITY
        } else {
            self.metric / self.bound
        }
    }
}

/// Summary of one case group of one file on one backend.
#[derive(Clone, Debug)]
pub struct GroupReport {
    /// File name.
    pub file: String,
    /// Backend name.
    pub backend: String,
    /// Group name.
    pub group: String,
    /// Number of cases.
    pub cases: usize,
    /// Failing cases.
    pub failures: usize,
    /// The case closest to (or furthest past) its bound.
    pub worst: CaseResult,
}

/// Runs every case of a golden file on `ev` and returns every check. `Ok(None)` for a JSON
/// file that holds no cases of a known schema.
pub fn check_file(path: &Path, ev: &mut dyn Evaluator) -> Result<Option<Vec<CaseResult>>> {
    let Some(file) = oracle::load(path)? else {
        return Ok(None);
    };
    let mut out = Vec::new();
    match &file {
        GoldenFile::Derivatives { model, cases } => {
            check_derivatives(path, *model, cases, ev, &mut out)?
        }
        GoldenFile::Trajectories { model, cases } => {
            for c in cases {
                check_trajectory(path, *model, c, ev, &mut out)?;
            }
        }
        GoldenFile::Analytic { cases } => {
            for c in cases {
                check_analytic(path, c, ev, &mut out)?;
            }
        }
    }
    Ok(Some(out))
}

/// Groups checks; the worst case of a group is the one with the largest metric/bound.
pub fn summarize(file: &str, backend: &str, results: &[CaseResult]) -> Vec<GroupReport> {
    let mut groups: BTreeMap<&str, Vec<&CaseResult>> = BTreeMap::new();
    for r in results {
        groups.entry(&r.group).or_default().push(r);
    }
    groups
        .into_iter()
        .map(|(g, rs)| {
            let worst = rs
                .iter()
                .copied()
                .max_by(|a, b| a.ratio().total_cmp(&b.ratio()))
                .expect("a group is never empty")
                .clone();
            GroupReport {
                file: file.to_string(),
                backend: backend.to_string(),
                group: g.to_string(),
                cases: rs.len(),
                failures: rs.iter().filter(|r| !r.pass()).count(),
                worst,
            }
        })
        .collect()
}

/// Runs every golden file of `dir` on every evaluator; returns the group reports.
pub fn validate_dir(dir: &Path, evs: &mut [Box<dyn Evaluator>]) -> Result<Vec<GroupReport>> {
    let files = oracle::json_files(dir)?;
    if files.is_empty() {
        return Err(Error::invalid(
            "--golden",
            dir.display(),
            "folder holds no .json files",
        ));
    }
    let mut reports = Vec::new();
    for f in &files {
        let name = file_name(f);
        for ev in evs.iter_mut() {
            if let Some(results) = check_file(f, ev.as_mut())? {
                reports.extend(summarize(&name, ev.name(), &results));
            }
        }
    }
    Ok(reports)
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

/// Prints group reports as a table; returns true when everything passed.
pub fn print_reports(reports: &[GroupReport]) -> bool {
    crate::console::outln!(
        "{:<28} {:<9} {:<34} {:>5} {:>10} {:>10} {:<6} worst case",
        "file",
        "backend",
        "group",
        "cases",
        "worst",
        "bound",
        "result"
    );
    let mut ok = true;
    for r in reports {
        let pass = r.failures == 0;
        ok &= pass;
        crate::console::outln!(
            "{:<28} {:<9} {:<34} {:>5} {:>10.3e} {:>10.3e} {:<6} {}",
            r.file,
            r.backend,
            r.group,
            r.cases,
            r.worst.metric,
            r.worst.bound,
            if pass { "pass" } else { "FAIL" },
            r.worst.id
        );
    }
    ok
}

fn derivative_group(tags: &[String]) -> String {
    tags.iter()
        .find(|t| t.starts_with("pitch_margin"))
        .or(tags.first())
        .cloned()
        .unwrap_or_else(|| "untagged".into())
}

fn aux_num(aux: &Value, k: &str) -> Option<f64> {
    aux.get(k).and_then(Value::as_f64)
}

fn aux_vec(aux: &Value, k: &str) -> Option<Vec<f64>> {
    aux.get(k)
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
}

fn missing(path: &Path, id: &str, what: &str) -> Error {
    Error::Json {
        path: path.into(),
        reason: format!("case {id}: missing `{what}`"),
    }
}

fn check_derivatives(
    path: &Path,
    model: ModelKind,
    cases: &[DerivativeCase],
    ev: &mut dyn Evaluator,
    out: &mut Vec<CaseResult>,
) -> Result<()> {
    if cases.is_empty() {
        return Ok(());
    }
    // One batch holds every case: one dispatch on the GPU.
    let n = cases.len();
    let p0 = oracle::params_from_json(model, &cases[0].params, path, &cases[0].id)?;
    let mut batch = Batch::<f64>::uniform(model, n, &p0, &cases[0].x, &cases[0].u)?;
    for (i, c) in cases.iter().enumerate() {
        batch.set_params(i, &oracle::params_from_json(model, &c.params, path, &c.id)?)?;
        batch.set_state(i, &c.x)?;
        batch.set_input(i, &c.u)?;
    }
    let d = ev.derivatives(&batch)?;
    let dim = model.state_dim();
    for (i, c) in cases.iter().enumerate() {
        let got: Vec<f64> = (0..dim).map(|k| d[k * n + i]).collect();
        let margin = aux_num(&c.aux, "pitch_margin")
            .ok_or_else(|| missing(path, &c.id, "aux.pitch_margin"))?;
        let bound = if ev.is_f64() {
            F64_DERIVATIVE_SCALED
        } else {
            F32_DERIV_BASE + F32_DERIV_PER_MARGIN / margin
        };
        out.push(CaseResult {
            id: c.id.clone(),
            group: derivative_group(&c.tags),
            metric: scaled(&got, &c.xdot, &c.error_scale),
            bound,
        });
        // The oracle gives intermediate values for the seed models only.
        if ev.is_f64() && model.description().golden_aux {
            let p = batch.params(i);
            out.extend(check_aux(path, model, c, &p)?);
        }
    }
    Ok(())
}

/// Intermediate values of the f64 reference vs the golden `aux` fields, each relative to the
/// magnitude of the terms that form it, bound [`F64_DERIVATIVE_SCALED`].
fn check_aux(
    path: &Path,
    model: ModelKind,
    c: &DerivativeCase,
    p: &[f64],
) -> Result<Vec<CaseResult>> {
    use nalgebra::{SVector, Vector4};
    let x = SVector::<f64, 12>::from_column_slice(&c.x);
    let u = Vector4::from_column_slice(&c.u);
    let get = |k: &str, len: usize| {
        aux_vec(&c.aux, k)
            .filter(|v| v.len() == len)
            .ok_or_else(|| missing(path, &c.id, &format!("aux.{k} ({len} numbers)")))
    };
    let mut res = Vec::new();
    let mut push = |name: &str, got: &[f64], want: &[f64], scale: f64| {
        let err = got
            .iter()
            .zip(want)
            .fold(0.0f64, |m, (a, b)| m.max(abs_diff(*a, *b)));
        res.push(CaseResult {
            id: c.id.clone(),
            group: format!("aux.{name}"),
            metric: err / scale,
            bound: F64_DERIVATIVE_SCALED,
        });
    };
    // The intermediate values are those of the model's parameter set's forces and torques.
    match model.description().params.kind {
        ParamKind::A => {
            let pa = crate::params::ParamsA::from_array(p);
            let (f, t) = crate::model::a::reference::rotor_forces(&u, &pa);
            let f_l = f.sum();
            let tau = crate::model::a::reference::body_torque(&f, &t, &pa);
            let want_fl = aux_num(&c.aux, "F_l").ok_or_else(|| missing(path, &c.id, "aux.F_l"))?;
            push("F_l", &[f_l], &[want_fl], f_l.max(f64::MIN_POSITIVE));
            let tscale = (pa.l * f_l + t.sum()).max(f64::MIN_POSITIVE);
            push("tau", tau.as_slice(), &get("tau", 3)?, tscale);
        }
        ParamKind::B => {
            use crate::model::b::reference as rb;
            let pb = crate::params::ParamsB::from_array(p);
            let f_s = u.sum();
            let inertia = pb.ixx + pb.iyy + pb.izz;
            let arm = pb.a + pb.b + pb.k_q;
            let m_rot = rb::mass_matrix_rot(&x, &pb);
            // nalgebra is column-major; the oracle writes row-major. M_rot is symmetric anyway,
            // but transpose so an asymmetric bug would show.
            let m_rows: Vec<f64> = m_rot.transpose().iter().copied().collect();
            push("M_rot", &m_rows, &get("M_rot", 9)?, inertia);
            let rates = x[9].abs() + x[10].abs() + x[11].abs();
            let h = rb::coriolis(&x, &pb);
            push(
                "h",
                h.as_slice(),
                &get("h", 3)?,
                (2.0 * inertia * rates * rates).max(f64::MIN_POSITIVE),
            );
            let q = rb::generalized_forces(&x, &u, &pb);
            let qs = get("Q", 6)?;
            let fscale = f_s.abs().max(f64::MIN_POSITIVE);
            push("Q.force", &q.as_slice()[..3], &qs[..3], fscale);
            push(
                "Q.torque",
                &q.as_slice()[3..],
                &qs[3..],
                (arm * fscale).max(f64::MIN_POSITIVE),
            );
            let tau = rb::body_torque(&u, &pb);
            push(
                "tau_body",
                tau.as_slice(),
                &get("tau_body", 3)?,
                (arm * fscale).max(f64::MIN_POSITIVE),
            );
        }
    }
    Ok(res)
}

/// Runs `x0` through piecewise-constant `inputs`, stopping at every recorded step; returns the
/// states at `recorded_steps`.
fn simulate(
    ev: &mut dyn Evaluator,
    model: ModelKind,
    params: &[f64],
    x0: &[f64],
    inputs: &[InputSegment],
    cfg: &StepConfig,
    recorded: &[u64],
) -> Result<Vec<Vec<f64>>> {
    let u0 = inputs
        .first()
        .map(|s| s.u.clone())
        .unwrap_or_else(|| vec![0.0; 4]);
    let mut batch = Batch::<f64>::uniform(model, 1, params, x0, &u0)?;
    let mut stops: Vec<u64> = recorded.to_vec();
    stops.extend(inputs.iter().map(|s| s.start_step));
    stops.sort_unstable();
    stops.dedup();
    let mut out = Vec::new();
    let mut now = 0u64;
    for &stop in &stops {
        if stop > now {
            let k = u32::try_from(stop - now)
                .map_err(|_| Error::invalid("recorded_steps", stop, "step gap exceeds u32"))?;
            ev.advance(&mut batch, cfg, k)?;
            now = stop;
        }
        if let Some(seg) = inputs.iter().rev().find(|s| s.start_step <= now) {
            batch.set_input(0, &seg.u)?;
        }
        if recorded.contains(&now) {
            out.push(batch.state(0));
        }
    }
    Ok(out)
}

/// Pitch guard off for validation: golden cases stay within |theta| <= 1.45 by construction, so
/// nothing should be frozen; a freeze would show up as a failure.
fn validation_config(integrator: crate::Integrator, dt: f64) -> StepConfig {
    let mut cfg = StepConfig::new(integrator, dt);
    cfg.pitch_limit = std::f64::consts::FRAC_PI_2 - 1e-6;
    cfg
}

fn check_trajectory(
    path: &Path,
    model: ModelKind,
    c: &TrajectoryCase,
    ev: &mut dyn Evaluator,
    out: &mut Vec<CaseResult>,
) -> Result<()> {
    let params = oracle::params_from_json(model, &c.params, path, &c.id)?;
    let cfg = validation_config(oracle::integrator(&c.integrator, path, &c.id)?, c.dt);
    let states = simulate(
        ev,
        model,
        &params,
        &c.x0,
        &c.inputs,
        &cfg,
        &c.recorded_steps,
    )?;
    let group = c.tags.first().cloned().unwrap_or_else(|| "untagged".into());
    let last = states
        .last()
        .ok_or_else(|| missing(path, &c.id, "recorded_steps"))?;
    if ev.is_f64() {
        let worst = states
            .iter()
            .zip(&c.states)
            .fold(0.0f64, |m, (a, b)| m.max(mixed(model, a, b)));
        out.push(CaseResult {
            id: c.id.clone(),
            group: format!("{group} [states]"),
            metric: worst,
            bound: F64_TRAJECTORY_MIXED,
        });
        // Against DOP853: per block, the case's own truncation error plus 1e-10.
        let blocks = mixed_blocks(model, last, &c.reference.x_final);
        let allowed = &c.errors.integrator_vs_reference_final_block_mixed;
        // The block closest to its bound; NaN counts as the worst.
        let (k, _) = blocks
            .iter()
            .zip(allowed)
            .map(|(e, a)| e / (a + F64_TRAJECTORY_MIXED))
            .enumerate()
            .fold(
                (0, -1.0f64),
                |(bk, br), (k, r)| {
                    if r <= br { (bk, br) } else { (k, r) }
                },
            );
        out.push(CaseResult {
            id: c.id.clone(),
            group: format!("{group} [dop853]"),
            metric: blocks[k],
            bound: allowed[k] + F64_TRAJECTORY_MIXED,
        });
    } else {
        let per_case = c.f32_numpy.as_ref().map(|f| {
            let worst = f
                .final_block_mixed_err
                .iter()
                .fold(0.0f64, |m, v| m.max(*v));
            F32_CASE_FLOOR.max(F32_CASE_FACTOR * worst)
        });
        let bound = per_case.map_or(F32_TRAJECTORY_MIXED, |b| b.min(F32_TRAJECTORY_MIXED));
        out.push(CaseResult {
            id: c.id.clone(),
            group: format!("{group} [final]"),
            metric: mixed(model, last, &c.x_final),
            bound,
        });
    }
    Ok(())
}

fn check_analytic(
    path: &Path,
    c: &AnalyticCase,
    ev: &mut dyn Evaluator,
    out: &mut Vec<CaseResult>,
) -> Result<()> {
    let model: ModelKind = c.model.parse()?;
    let params = oracle::params_from_json(model, &c.params, path, &c.id)?;
    let cfg = validation_config(oracle::integrator(&c.integrator, path, &c.id)?, c.dt);
    let states = simulate(
        ev,
        model,
        &params,
        &c.x0,
        &c.inputs,
        &cfg,
        &c.recorded_steps,
    )?;
    let group =
        c.id.split('_')
            .take_while(|w| !matches!(*w, "A" | "B"))
            .collect::<Vec<_>>()
            .join("_");
    let group = if group.is_empty() {
        c.id.clone()
    } else {
        group
    };
    match &c.analytic_states {
        Some(exact) if ev.is_f64() => {
            let worst = states.iter().zip(exact).fold(0.0f64, |m, (a, b)| {
                a.iter().zip(b).fold(m, |m, (x, y)| m.max(abs_diff(*x, *y)))
            });
            out.push(CaseResult {
                id: c.id.clone(),
                group: format!("{group} [closed form]"),
                metric: worst,
                bound: ANALYTIC_ABS,
            });
        }
        _ => {
            let want = c.analytic_states.as_ref().unwrap_or(&c.rk4_states);
            let (metric, bound) = if ev.is_f64() {
                let worst = states
                    .iter()
                    .zip(want)
                    .fold(0.0f64, |m, (a, b)| m.max(mixed(model, a, b)));
                (worst, F64_TRAJECTORY_MIXED)
            } else {
                let last = states
                    .last()
                    .ok_or_else(|| missing(path, &c.id, "recorded_steps"))?;
                let want_last = want.last().ok_or_else(|| missing(path, &c.id, "states"))?;
                (
                    mixed(model, last, want_last),
                    F32_PER_STEP_MIXED * c.n_steps as f64,
                )
            };
            out.push(CaseResult {
                id: c.id.clone(),
                group: format!("{group} [states]"),
                metric,
                bound,
            });
        }
    }
    if let (Some(xf), Some(xd), Some(fail)) = (
        &c.analytic_state_at_failure,
        &c.analytic_xdot_after_failure,
        c.fail_step,
    ) {
        let seg = c
            .inputs
            .iter()
            .rev()
            .find(|s| s.start_step <= fail)
            .ok_or_else(|| missing(path, &c.id, "inputs"))?;
        let batch = Batch::<f64>::uniform(model, 1, &params, xf, &seg.u)?;
        let d = ev.derivatives(&batch)?;
        // f64: absolute 1e-9; f32: the level-attitude f32 derivative bound on the mixed metric.
        let (metric, bound) = if ev.is_f64() {
            (
                d.iter()
                    .zip(xd)
                    .fold(0.0f64, |m, (a, b)| m.max(abs_diff(*a, *b))),
                ANALYTIC_ABS,
            )
        } else {
            let margin = std::f64::consts::FRAC_PI_2 - xf[model.pitch_index().unwrap_or(7)].abs();
            (
                mixed(model, &d, xd),
                F32_DERIV_BASE + F32_DERIV_PER_MARGIN / margin,
            )
        };
        out.push(CaseResult {
            id: c.id.clone(),
            group: format!("{group} [xdot at failure]"),
            metric,
            bound,
        });
    }
    Ok(())
}

/// The repository's copy of the oracle's golden files, `tests/data/golden` of the checkout
/// this crate was built from (the path is fixed at compile time, so a binary moved elsewhere
/// still points at its checkout; `quadbatch validate` without `--golden` reads it).
pub fn default_golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden")
}
