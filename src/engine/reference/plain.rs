//! The plain plan on the reference engine ([`crate::backend`]): every drone of a batch with its
//! own state, parameters and input held, in still air, no controller.

use super::McModel;
use crate::integrator;
use crate::mc::Status;
use crate::model::a::reference::Env;
use crate::model::{Reference, with_model};
use nalgebra::{SVector, Vector4};
use rayon::prelude::*;

/// The plain plan on the f64 engine ([`crate::backend::Backend::step`]): every active drone of
/// `batch` advanced by `steps` steps of `cfg` with its own state, parameters and input held, in
/// still air, no controller. Checks after each step: non-finite ([`Status::Diverged`], the
/// drone keeps its last finite state) and, for the Euler-angle models, `|theta|` at the guard
/// ([`Status::PitchGuard`], the drone keeps that state). Event steps count from the batch's
/// step count.
pub(crate) fn held(
    batch: &mut crate::batch::Batch<f64>,
    cfg: &crate::batch::StepConfig,
    steps: u32,
) {
    with_model!(batch.model(), |N, M| held_as::<N, M>(batch, cfg, steps))
}

/// `xdot` of every drone of `batch` in still air, SoA (`c * len + i`).
pub(crate) fn held_derivatives(batch: &crate::batch::Batch<f64>) -> Vec<f64> {
    with_model!(batch.model(), |N, M| held_derivatives_as::<N, M>(batch))
}

/// Drone `i`'s state, input and parameters from the batch's columns.
fn held_drone<const N: usize, M: Reference<N>>(
    cols: &crate::batch::BatchColumns<'_, f64>,
    len: usize,
    pd: usize,
    i: usize,
) -> (SVector<f64, N>, Vector4<f64>, M::Params) {
    let x = SVector::<f64, N>::from_fn(|c, _| cols.state[c * len + i]);
    let u = Vector4::from_fn(|c, _| cols.input[c * len + i]);
    let pv: Vec<f64> = (0..pd).map(|k| cols.params[k * len + i]).collect();
    (x, u, M::params(&pv))
}

fn held_derivatives_as<const N: usize, M: McModel<N>>(
    batch: &crate::batch::Batch<f64>,
) -> Vec<f64> {
    let len = batch.len();
    let cols = batch.columns();
    let pd = batch.model().param_dim();
    let per: Vec<SVector<f64, N>> = (0..len)
        .into_par_iter()
        .map(|i| {
            let (x, u, p) = held_drone::<N, M>(&cols, len, pd, i);
            M::derivative(&x, &u, &p, &Env::still())
        })
        .collect();
    let mut out = vec![0.0; N * len];
    for (i, d) in per.iter().enumerate() {
        for c in 0..N {
            out[c * len + i] = d[c];
        }
    }
    out
}

fn held_as<const N: usize, M: McModel<N>>(
    batch: &mut crate::batch::Batch<f64>,
    cfg: &crate::batch::StepConfig,
    steps: u32,
) {
    let len = batch.len();
    let model = batch.model();
    let pd = model.param_dim();
    let pitch = model.pitch_index();
    let base = batch.steps() as u32;
    let still = Env::still();
    let cols = batch.columns();
    let runs: Vec<(SVector<f64, N>, u32, u32)> = (0..len)
        .into_par_iter()
        .map(|i| {
            let (mut x, u, p) = held_drone::<N, M>(&cols, len, pd, i);
            let (mut st, mut ev) = (cols.status[i], cols.event_step[i]);
            if st != Status::Active.code() {
                return (x, st, ev);
            }
            for s in 0..steps {
                let nx =
                    integrator::reference::step::<N, M>(cfg.integrator, &x, &u, &p, &still, cfg.dt);
                if !nx.iter().all(|v| v.is_finite()) {
                    (st, ev) = (Status::Diverged.code(), base + s + 1);
                    break;
                }
                x = nx;
                if let Some(t) = pitch
                    && x[t].abs() >= cfg.pitch_limit
                {
                    (st, ev) = (Status::PitchGuard.code(), base + s + 1);
                    break;
                }
            }
            (x, st, ev)
        })
        .collect();
    let cols = batch.columns_mut();
    for (i, (x, st, ev)) in runs.into_iter().enumerate() {
        for c in 0..N {
            cols.state[c * len + i] = x[c];
        }
        cols.status[i] = st;
        cols.event_step[i] = ev;
    }
}
