use super::Backend;
use crate::batch::{Batch, StepConfig};
use crate::error::Result;
use crate::integrator::{self, Integrator};
use crate::model::a::ModelA;
use crate::model::b::ModelB;
use crate::model::q::ModelQ;
use crate::model::{ModelKind, Reference};
use nalgebra::{SVector, Vector4};
use rayon::prelude::*;

/// The f64 reference backend: nalgebra, one drone at a time (drones in parallel).
#[derive(Clone, Copy, Debug, Default)]
pub struct ReferenceBackend;

impl ReferenceBackend {
    /// A new reference backend.
    pub fn new() -> Self {
        ReferenceBackend
    }
}

impl Backend for ReferenceBackend {
    type Scalar = f64;

    fn describe(&self) -> String {
        format!(
            "reference (f64 nalgebra, {} threads)",
            rayon::current_num_threads()
        )
    }

    fn step(&mut self, batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate()?;
        batch.check_step_budget(steps)?;
        match batch.model() {
            ModelKind::A => run::<12, ModelA>(batch, cfg, steps),
            ModelKind::B => run::<12, ModelB>(batch, cfg, steps),
            ModelKind::Q => run::<13, ModelQ>(batch, cfg, steps),
        }
        batch.advance_step_count(steps as u64);
        Ok(())
    }

    fn derivatives(&mut self, batch: &Batch<f64>) -> Result<Vec<f64>> {
        Ok(match batch.model() {
            ModelKind::A => derivs::<12, ModelA>(batch),
            ModelKind::B => derivs::<12, ModelB>(batch),
            ModelKind::Q => derivs::<13, ModelQ>(batch),
        })
    }
}

fn derivs<const N: usize, M: Reference<N>>(batch: &Batch<f64>) -> Vec<f64> {
    let len = batch.len();
    let cols = batch.columns();
    let (state, input, params) = (cols.state, cols.input, cols.params);
    let pd = batch.model().param_dim();
    let per: Vec<SVector<f64, N>> = (0..len)
        .into_par_iter()
        .map(|i| {
            let x = SVector::<f64, N>::from_fn(|c, _| state[c * len + i]);
            let u = Vector4::from_fn(|c, _| input[c * len + i]);
            let pv: Vec<f64> = (0..pd).map(|k| params[k * len + i]).collect();
            M::derivative(&x, &u, &M::params(&pv))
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

/// Outcome of one drone's K steps.
struct DroneRun<const N: usize> {
    x: SVector<f64, N>,
    status: u32,
    event: u32,
}

fn run<const N: usize, M: Reference<N>>(batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) {
    let len = batch.len();
    let model = batch.model();
    let pd = model.param_dim();
    let pitch = model.pitch_index();
    let base = batch.steps() as u32;
    let cols = batch.columns_mut();
    let (state, input, params) = (&*cols.state, cols.input, cols.params);
    let (status, event_step) = (&*cols.status, &*cols.event_step);
    let runs: Vec<DroneRun<N>> = (0..len)
        .into_par_iter()
        .map(|i| {
            let mut x = SVector::<f64, N>::from_fn(|c, _| state[c * len + i]);
            let mut st = status[i];
            let mut ev = event_step[i];
            if st != 0 {
                return DroneRun {
                    x,
                    status: st,
                    event: ev,
                };
            }
            let u = Vector4::from_fn(|c, _| input[c * len + i]);
            let pv: Vec<f64> = (0..pd).map(|k| params[k * len + i]).collect();
            let p = M::params(&pv);
            for s in 0..steps {
                let nx = step_one::<N, M>(cfg.integrator, &x, &u, &p, cfg.dt);
                if !nx.iter().all(|v| v.is_finite()) {
                    st = crate::batch::Status::Diverged as u32;
                    ev = base + s + 1;
                    break;
                }
                x = nx;
                if let Some(t) = pitch
                    && x[t].abs() >= cfg.pitch_limit
                {
                    st = crate::batch::Status::PitchGuard as u32;
                    ev = base + s + 1;
                    break;
                }
            }
            DroneRun {
                x,
                status: st,
                event: ev,
            }
        })
        .collect();
    let cols = batch.columns_mut();
    for (i, r) in runs.into_iter().enumerate() {
        for c in 0..N {
            cols.state[c * len + i] = r.x[c];
        }
        cols.status[i] = r.status;
        cols.event_step[i] = r.event;
    }
}

fn step_one<const N: usize, M: Reference<N>>(
    integrator: Integrator,
    x: &SVector<f64, N>,
    u: &Vector4<f64>,
    p: &M::Params,
    dt: f64,
) -> SVector<f64, N> {
    integrator::reference::step::<N, M>(integrator, x, u, p, dt)
}
