//! Readers for the golden test vectors of the independent f64 oracle (copied as they are into
//! `tests/data/golden`, schema in the README there). Files are read at run time; no number from them lives in the code.

use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::model::ModelKind;
use serde::Deserialize;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// One piecewise-constant input segment: `u` holds from `start_step` on.
#[derive(Clone, Debug, Deserialize)]
pub struct InputSegment {
    /// First step of the segment.
    pub start_step: u64,
    /// Motor speeds [rad/s] (A) or thrusts [N] (B).
    pub u: Vec<f64>,
}

/// A single-derivative case.
#[derive(Clone, Debug, Deserialize)]
pub struct DerivativeCase {
    /// Case id.
    pub id: String,
    /// Tags (group first).
    pub tags: Vec<String>,
    /// Parameters object.
    pub params: Value,
    /// State.
    pub x: Vec<f64>,
    /// Input.
    pub u: Vec<f64>,
    /// Expected derivative.
    pub xdot: Vec<f64>,
    /// Per-block magnitude of the summed terms.
    pub error_scale: Vec<f64>,
    /// Intermediate values.
    pub aux: Value,
}

/// DOP853 reference of a trajectory case.
#[derive(Clone, Debug, Deserialize)]
pub struct TrajectoryReference {
    /// States at the recorded steps.
    pub states: Vec<Vec<f64>>,
    /// Final state.
    pub x_final: Vec<f64>,
}

/// Fixed-step integrator error of a trajectory case.
#[derive(Clone, Debug, Deserialize)]
pub struct TrajectoryErrors {
    /// Block-mixed error of the fixed-step solution vs DOP853 at the end.
    pub integrator_vs_reference_final_block_mixed: Vec<f64>,
}

/// What a float32 numpy implementation achieved on a case.
#[derive(Clone, Debug, Deserialize)]
pub struct F32Numpy {
    /// Block-mixed final error.
    pub final_block_mixed_err: Vec<f64>,
}

/// A fixed-step trajectory case.
#[derive(Clone, Debug, Deserialize)]
pub struct TrajectoryCase {
    /// Case id.
    pub id: String,
    /// Tags.
    pub tags: Vec<String>,
    /// Parameters object.
    pub params: Value,
    /// Initial state.
    pub x0: Vec<f64>,
    /// Piecewise-constant input.
    pub inputs: Vec<InputSegment>,
    /// `rk4` or `euler`.
    pub integrator: String,
    /// Step [s].
    pub dt: f64,
    /// Steps.
    pub n_steps: u64,
    /// Steps at which `states` are recorded.
    pub recorded_steps: Vec<u64>,
    /// Fixed-step f64 states.
    pub states: Vec<Vec<f64>>,
    /// Final fixed-step state.
    pub x_final: Vec<f64>,
    /// DOP853 solution.
    pub reference: TrajectoryReference,
    /// Integrator errors.
    pub errors: TrajectoryErrors,
    /// f32 numpy result, when given.
    pub f32_numpy: Option<F32Numpy>,
}

/// A closed-form case.
#[derive(Clone, Debug, Deserialize)]
pub struct AnalyticCase {
    /// Case id.
    pub id: String,
    /// `A` or `B`.
    pub model: String,
    /// Parameters object.
    pub params: Value,
    /// Initial state.
    pub x0: Vec<f64>,
    /// Piecewise-constant input.
    pub inputs: Vec<InputSegment>,
    /// Integrator name.
    pub integrator: String,
    /// Step [s].
    pub dt: f64,
    /// Steps.
    pub n_steps: u64,
    /// Recorded steps.
    pub recorded_steps: Vec<u64>,
    /// Closed-form states, where one exists.
    pub analytic_states: Option<Vec<Vec<f64>>>,
    /// f64 RK4 states.
    pub rk4_states: Vec<Vec<f64>>,
    /// Rotor failure: step of the failure.
    pub fail_step: Option<u64>,
    /// Rotor failure: state at the failure.
    pub analytic_state_at_failure: Option<Vec<f64>>,
    /// Rotor failure: closed-form derivative right after the failure.
    pub analytic_xdot_after_failure: Option<Vec<f64>>,
}

/// A parsed golden file.
#[derive(Clone, Debug)]
pub enum GoldenFile {
    /// `quadrotor-oracle/derivatives/v1`.
    Derivatives {
        /// Model of every case.
        model: ModelKind,
        /// Cases.
        cases: Vec<DerivativeCase>,
    },
    /// `quadrotor-oracle/trajectories/v1`.
    Trajectories {
        /// Model of every case.
        model: ModelKind,
        /// Cases.
        cases: Vec<TrajectoryCase>,
    },
    /// `quadrotor-oracle/analytic/v1`.
    Analytic {
        /// Cases (each names its model).
        cases: Vec<AnalyticCase>,
    },
}

/// Reads and parses one golden file. `Ok(None)` for JSON without a known case schema (such as
/// the precision study), an error for unreadable or malformed files.
pub fn load(path: &Path) -> Result<Option<GoldenFile>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| json_err(path, e))?;
    let schema = v.get("schema").and_then(Value::as_str).unwrap_or("");
    let model = || -> Result<ModelKind> {
        let m = v
            .get("model")
            .and_then(Value::as_str)
            .ok_or_else(|| Error::Json {
                path: path.into(),
                reason: "missing `model`".into(),
            })?;
        m.parse().map_err(|_| Error::Json {
            path: path.into(),
            reason: format!("unknown model `{m}`"),
        })
    };
    let cases = || v.get("cases").cloned().unwrap_or(Value::Null);
    let file = match schema {
        s if s.starts_with("quadrotor-oracle/derivatives/") => Some(GoldenFile::Derivatives {
            model: model()?,
            cases: serde_json::from_value(cases()).map_err(|e| json_err(path, e))?,
        }),
        s if s.starts_with("quadrotor-oracle/trajectories/") => Some(GoldenFile::Trajectories {
            model: model()?,
            cases: serde_json::from_value(cases()).map_err(|e| json_err(path, e))?,
        }),
        s if s.starts_with("quadrotor-oracle/analytic/") => Some(GoldenFile::Analytic {
            cases: serde_json::from_value(cases()).map_err(|e| json_err(path, e))?,
        }),
        _ => None,
    };
    if let Some(f) = &file {
        check_shapes(path, f)?;
    }
    Ok(file)
}

/// Every vector has the length its schema gives, so that checks index without panicking.
fn check_shapes(path: &Path, file: &GoldenFile) -> Result<()> {
    let want = |id: &str, what: &str, got: usize, len: usize| -> Result<()> {
        if got == len {
            Ok(())
        } else {
            Err(Error::Json {
                path: path.into(),
                reason: format!("case {id}: `{what}` has {got} entries, expected {len}"),
            })
        }
    };
    let inputs = |id: &str, segs: &[InputSegment]| -> Result<()> {
        if segs.is_empty() {
            return want(id, "inputs", 0, 1);
        }
        segs.iter()
            .try_for_each(|s| want(id, "inputs[].u", s.u.len(), 4))
    };
    let states = |id: &str, what: &str, st: &[Vec<f64>], n: usize, dim: usize| -> Result<()> {
        want(id, what, st.len(), n)?;
        st.iter().try_for_each(|x| want(id, what, x.len(), dim))
    };
    match file {
        GoldenFile::Derivatives { model, cases } => {
            let dim = model.state_dim();
            for c in cases {
                want(&c.id, "x", c.x.len(), dim)?;
                want(&c.id, "xdot", c.xdot.len(), dim)?;
                want(&c.id, "u", c.u.len(), 4)?;
                want(
                    &c.id,
                    "error_scale",
                    c.error_scale.len(),
                    model.blocks().len(),
                )?;
            }
        }
        GoldenFile::Trajectories { model, cases } => {
            let dim = model.state_dim();
            for c in cases {
                let n = c.recorded_steps.len();
                want(&c.id, "x0", c.x0.len(), dim)?;
                inputs(&c.id, &c.inputs)?;
                states(&c.id, "states", &c.states, n, dim)?;
                want(&c.id, "x_final", c.x_final.len(), dim)?;
                states(&c.id, "reference.states", &c.reference.states, n, dim)?;
                want(&c.id, "reference.x_final", c.reference.x_final.len(), dim)?;
                let e = &c.errors.integrator_vs_reference_final_block_mixed;
                want(
                    &c.id,
                    "errors.integrator_vs_reference_final_block_mixed",
                    e.len(),
                    4,
                )?;
                if let Some(f) = &c.f32_numpy {
                    want(
                        &c.id,
                        "f32_numpy.final_block_mixed_err",
                        f.final_block_mixed_err.len(),
                        4,
                    )?;
                }
            }
        }
        GoldenFile::Analytic { cases } => {
            for c in cases {
                let model: ModelKind = c.model.parse().map_err(|_| Error::Json {
                    path: path.into(),
                    reason: format!("case {}: unknown model `{}`", c.id, c.model),
                })?;
                let (dim, n) = (model.state_dim(), c.recorded_steps.len());
                want(&c.id, "x0", c.x0.len(), dim)?;
                inputs(&c.id, &c.inputs)?;
                states(&c.id, "rk4_states", &c.rk4_states, n, dim)?;
                if let Some(a) = &c.analytic_states {
                    states(&c.id, "analytic_states", a, n, dim)?;
                }
                if let Some(x) = &c.analytic_state_at_failure {
                    want(&c.id, "analytic_state_at_failure", x.len(), dim)?;
                }
                if let Some(x) = &c.analytic_xdot_after_failure {
                    want(&c.id, "analytic_xdot_after_failure", x.len(), dim)?;
                }
            }
        }
    }
    Ok(())
}

/// Every `*.json` file of a folder, sorted. Errors name the folder when it is missing.
pub fn json_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    out.sort();
    Ok(out)
}

/// Parameter vector (storage order of `model`) from an oracle params object.
pub fn params_from_json(model: ModelKind, v: &Value, path: &Path, id: &str) -> Result<Vec<f64>> {
    let num = |k: &str| -> Result<f64> {
        v.get(k).and_then(Value::as_f64).ok_or_else(|| Error::Json {
            path: path.into(),
            reason: format!("case {id}: params.{k} missing or not a number"),
        })
    };
    let arr = |k: &str, len: usize| -> Result<Vec<f64>> {
        let a = v
            .get(k)
            .and_then(Value::as_array)
            .ok_or_else(|| Error::Json {
                path: path.into(),
                reason: format!("case {id}: params.{k} missing"),
            })?;
        let f: Vec<f64> = a.iter().filter_map(Value::as_f64).collect();
        if f.len() == len {
            Ok(f)
        } else {
            Err(Error::Json {
                path: path.into(),
                reason: format!("case {id}: params.{k} must hold {len} numbers"),
            })
        }
    };
    // The model's parameter names, in storage order; `X[k]` is component k of the array `X`.
    let names = model.param_names();
    let mut p = Vec::with_capacity(names.len());
    let mut k = 0;
    while k < names.len() {
        match names[k].split_once('[') {
            None => {
                p.push(num(names[k])?);
                k += 1;
            }
            Some((base, _)) => {
                let len = names[k..]
                    .iter()
                    .take_while(|n| n.split_once('[').map(|(b, _)| b) == Some(base))
                    .count();
                p.extend(arr(base, len)?);
                k += len;
            }
        }
    }
    Ok(p)
}

/// Parses an oracle integrator name.
pub fn integrator(name: &str, path: &Path, id: &str) -> Result<Integrator> {
    name.parse().map_err(|_| Error::Json {
        path: path.into(),
        reason: format!("case {id}: unknown integrator `{name}`"),
    })
}

fn json_err(path: &Path, e: serde_json::Error) -> Error {
    Error::Json {
        path: path.into(),
        reason: e.to_string(),
    }
}
