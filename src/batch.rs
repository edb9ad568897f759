//! A batch of N drones of one model, each with its own parameters, state and input, stored as
//! structure of arrays (column `c` of drone `i` at `c * len + i`), exactly the layout of the GPU
//! storage buffers.

use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::model::ModelKind;

/// Element type of a batch: `f64` for the reference backend, `f32` for the CPU and GPU backends.
pub trait Scalar: Copy + Default + Send + Sync + PartialEq + std::fmt::Debug + 'static {
    /// Rounds from f64 (to nearest for f32).
    fn from_f64(v: f64) -> Self;
    /// Widens to f64 (exact).
    fn to_f64(self) -> f64;
}

impl Scalar for f32 {
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
}

impl Scalar for f64 {
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

pub use crate::status::Status;

/// Default singularity guard on |theta| [rad] for the Euler-angle models: margin 0.07 rad to
/// pi/2, where the f32 derivative error bound `2e-6 + 2e-7/margin` (SPEC 7.4) is still ~5e-6.
pub const DEFAULT_PITCH_LIMIT: f64 = 1.5;

/// How a batch is advanced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepConfig {
    /// Integration scheme.
    pub integrator: Integrator,
    /// Step [s].
    pub dt: f64,
    /// A drone of model A or B whose |theta| reaches this [rad] is flagged and frozen.
    pub pitch_limit: f64,
}

impl StepConfig {
    /// A configuration with the default pitch guard.
    pub fn new(integrator: Integrator, dt: f64) -> Self {
        StepConfig {
            integrator,
            dt,
            pitch_limit: DEFAULT_PITCH_LIMIT,
        }
    }

    /// Checks `dt` as the f32 backends see it: it must neither vanish nor overflow in f32.
    pub fn validate_f32(&self) -> Result<()> {
        self.validate()?;
        let dt = self.dt as f32;
        if dt.is_finite() && dt > 0.0 {
            Ok(())
        } else {
            Err(Error::invalid(
                "dt",
                self.dt,
                "vanishes or overflows in f32",
            ))
        }
    }

    /// Checks `dt` and the guard.
    pub fn validate(&self) -> Result<()> {
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(Error::invalid("dt", self.dt, "must be finite and > 0 s"));
        }
        if !(self.pitch_limit > 0.0 && self.pitch_limit < std::f64::consts::FRAC_PI_2) {
            return Err(Error::invalid(
                "pitch_limit",
                self.pitch_limit,
                "must lie in (0, pi/2) rad",
            ));
        }
        Ok(())
    }
}

/// N drones of one model in structure-of-arrays layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch<T> {
    model: ModelKind,
    len: usize,
    state: Vec<T>,
    input: Vec<T>,
    params: Vec<T>,
    status: Vec<u32>,
    event_step: Vec<u32>,
    steps: u64,
}

/// Number of inputs per drone: motor speeds [rad/s] (A, Q) or rotor thrusts [N] (B).
pub const INPUT_DIM: usize = 4;

impl<T: Scalar> Batch<T> {
    /// `len` identical drones: `params` in [`ModelKind::param_names`] order, `state` of
    /// [`ModelKind::state_dim`] values and 4 inputs. Parameters are validated.
    pub fn uniform(
        model: ModelKind,
        len: usize,
        params: &[f64],
        state: &[f64],
        input: &[f64],
    ) -> Result<Self> {
        check_len("params", model.param_dim(), params.len())?;
        check_len("state", model.state_dim(), state.len())?;
        check_len("input", INPUT_DIM, input.len())?;
        validate_params(model, &rounded::<T>(params), "params")?;
        validate_finite("state", &rounded::<T>(state))?;
        validate_finite("input", &rounded::<T>(input))?;
        let col = |v: &[f64]| -> Vec<T> {
            v.iter()
                .flat_map(|&x| std::iter::repeat_n(T::from_f64(x), len))
                .collect()
        };
        Ok(Batch {
            model,
            len,
            state: col(state),
            input: col(input),
            params: col(params),
            status: vec![0; len],
            event_step: vec![0; len],
            steps: 0,
        })
    }

    /// The model integrated.
    pub fn model(&self) -> ModelKind {
        self.model
    }
    /// Number of drones.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Steps taken since creation.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// State of drone `i`, widened to f64.
    ///
    /// # Panics
    /// If `i >= len()`, like slice indexing (the setters return errors instead).
    pub fn state(&self, i: usize) -> Vec<f64> {
        gather(&self.state, self.len, self.model.state_dim(), i)
    }
    /// Input of drone `i`, widened to f64.
    pub fn input(&self, i: usize) -> Vec<f64> {
        gather(&self.input, self.len, INPUT_DIM, i)
    }
    /// Parameters of drone `i`, widened to f64.
    pub fn params(&self, i: usize) -> Vec<f64> {
        gather(&self.params, self.len, self.model.param_dim(), i)
    }
    /// Status of drone `i`.
    pub fn status(&self, i: usize) -> Status {
        Status::from_code(self.status[i]).unwrap_or(Status::Diverged)
    }
    /// Step count at which drone `i` left [`Status::Active`] (0 while active).
    pub fn event_step(&self, i: usize) -> u32 {
        self.event_step[i]
    }
    /// Sets the state of drone `i` (rounded to `T`); must be finite after rounding.
    pub fn set_state(&mut self, i: usize, x: &[f64]) -> Result<()> {
        self.check_index(i)?;
        check_len("state", self.model.state_dim(), x.len())?;
        validate_finite(&format!("state[{i}]"), &rounded::<T>(x))?;
        scatter(&mut self.state, self.len, i, x);
        Ok(())
    }
    /// Sets the input of drone `i`; must be finite.
    pub fn set_input(&mut self, i: usize, u: &[f64]) -> Result<()> {
        self.check_index(i)?;
        check_len("input", INPUT_DIM, u.len())?;
        validate_finite(&format!("input[{i}]"), &rounded::<T>(u))?;
        scatter(&mut self.input, self.len, i, u);
        Ok(())
    }
    /// Sets and validates the parameters of drone `i`.
    pub fn set_params(&mut self, i: usize, p: &[f64]) -> Result<()> {
        self.check_index(i)?;
        check_len("params", self.model.param_dim(), p.len())?;
        validate_params(self.model, &rounded::<T>(p), &format!("params[{i}]"))?;
        scatter(&mut self.params, self.len, i, p);
        Ok(())
    }
    /// Sets drone `i` back to [`Status::Active`].
    pub fn reset_status(&mut self, i: usize) {
        self.status[i] = 0;
        self.event_step[i] = 0;
    }

    /// The same batch in another precision (f64 -> f32 rounds to nearest). Fails when a
    /// parameter stops being valid after rounding (a mass of 1e-50 kg becomes 0 in f32).
    pub fn convert<U: Scalar>(&self) -> Result<Batch<U>> {
        let conv = |v: &[T]| -> Vec<U> { v.iter().map(|x| U::from_f64(x.to_f64())).collect() };
        let out = Batch {
            model: self.model,
            len: self.len,
            state: conv(&self.state),
            input: conv(&self.input),
            params: conv(&self.params),
            status: self.status.clone(),
            event_step: self.event_step.clone(),
            steps: self.steps,
        };
        for i in 0..out.len {
            validate_params(out.model, &out.params(i), &format!("params[{i}]"))?;
            validate_finite(&format!("state[{i}]"), &out.state(i))?;
            validate_finite(&format!("input[{i}]"), &out.input(i))?;
        }
        Ok(out)
    }

    /// Raw columns, for backends.
    pub fn columns(&self) -> BatchColumns<'_, T> {
        BatchColumns {
            state: &self.state,
            input: &self.input,
            params: &self.params,
            status: &self.status,
            event_step: &self.event_step,
        }
    }

    /// Mutable state, status and event columns plus read-only input and parameters, for
    /// backends.
    pub fn columns_mut(&mut self) -> BatchColumnsMut<'_, T> {
        BatchColumnsMut {
            state: &mut self.state,
            input: &self.input,
            params: &self.params,
            status: &mut self.status,
            event_step: &mut self.event_step,
        }
    }

    /// Checks that `k` more steps keep the step count within u32 (the event step of every
    /// backend, WGSL included, is a u32).
    pub fn check_step_budget(&self, k: u32) -> Result<()> {
        if self.steps + k as u64 <= u32::MAX as u64 {
            Ok(())
        } else {
            Err(Error::invalid(
                "steps",
                k,
                format!(
                    "the batch has taken {} steps; at most 2^32 - 1 in all",
                    self.steps
                ),
            ))
        }
    }

    /// Records that `k` steps were taken (backends call this).
    pub fn advance_step_count(&mut self, k: u64) {
        self.steps += k;
    }

    /// Counts per status code.
    pub fn status_counts(&self) -> std::collections::BTreeMap<u32, usize> {
        let mut m = std::collections::BTreeMap::new();
        for &s in &self.status {
            *m.entry(s).or_insert(0) += 1;
        }
        m
    }

    fn check_index(&self, i: usize) -> Result<()> {
        if i < self.len {
            Ok(())
        } else {
            Err(Error::invalid(
                "drone index",
                i,
                format!("batch holds {} drones", self.len),
            ))
        }
    }
}

/// Borrowed columns of a batch (see [`Batch::columns`]), SoA: column `c` of drone `i` at
/// `c * len + i`.
#[derive(Clone, Copy, Debug)]
pub struct BatchColumns<'a, T> {
    /// State.
    pub state: &'a [T],
    /// Input.
    pub input: &'a [T],
    /// Parameters.
    pub params: &'a [T],
    /// Status codes.
    pub status: &'a [u32],
    /// Event steps.
    pub event_step: &'a [u32],
}

/// Borrowed columns of a batch (see [`Batch::columns_mut`]).
#[derive(Debug)]
pub struct BatchColumnsMut<'a, T> {
    /// State, SoA.
    pub state: &'a mut [T],
    /// Input, SoA.
    pub input: &'a [T],
    /// Parameters, SoA.
    pub params: &'a [T],
    /// Status codes.
    pub status: &'a mut [u32],
    /// Event steps.
    pub event_step: &'a mut [u32],
}

fn gather<T: Scalar>(col: &[T], len: usize, dim: usize, i: usize) -> Vec<f64> {
    (0..dim).map(|c| col[c * len + i].to_f64()).collect()
}

fn scatter<T: Scalar>(col: &mut [T], len: usize, i: usize, v: &[f64]) {
    for (c, &x) in v.iter().enumerate() {
        col[c * len + i] = T::from_f64(x);
    }
}

fn rounded<T: Scalar>(v: &[f64]) -> Vec<f64> {
    v.iter().map(|&x| T::from_f64(x).to_f64()).collect()
}

fn check_len(field: &str, expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(Error::LengthMismatch {
            field: field.to_string(),
            expected,
            got,
        })
    }
}

fn validate_finite(field: &str, v: &[f64]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(k) => Err(Error::invalid(
            format!("{field}[{k}]"),
            v[k],
            "must be finite",
        )),
    }
}

/// Validates a parameter vector of `model` in storage order; `prefix` names it in errors.
pub fn validate_params(model: ModelKind, p: &[f64], prefix: &str) -> Result<()> {
    check_len(prefix, model.param_dim(), p.len())?;
    (model.description().params.validate)(p, prefix)
}
