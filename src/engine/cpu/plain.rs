//! The plain plan on the CPU engine: drones advanced with their input held, no controller.

use super::{W, Wide};
use crate::batch::{Batch, StepConfig};
use crate::integrator::Integrator;
use crate::integrator::twin::Scheme;
use crate::integrator::twin::{Euler, Rk4, SemiImplicitEuler};
use crate::lane::Lane;
use crate::mc::Status;
use crate::model::Still;
use crate::model::Twin;
use crate::model::with_model;
use rayon::prelude::*;

/// Most parameter columns of any model.
const MAX_PARAMS: usize = crate::model::ModelKind::MAX_PARAM_DIM;

/// The plain plan on the CPU engine ([`crate::backend::Backend::step`]): every active drone of
/// `batch` advanced by `steps` steps of `cfg` with its own state, parameters and input held, in
/// still air ([`Still`]), no controller; rayon over chunks of `chunk` drones (whole lane
/// groups). Checks after each step, as in [`crate::engine::reference::held`]: non-finite (the
/// drone keeps its last finite state) and the pitch guard (it keeps that state).
///
/// A lean loop of its own rather than [`LaneGroup::advance`](super::step::LaneGroup::advance):
/// the bare dynamics with nothing of the study's per-step work (faults, motor lag, impulses,
/// error statistics), so that `quadbatch bench` measures the integrator alone.
pub(crate) fn held(batch: &mut Batch<f32>, cfg: &StepConfig, steps: u32, chunk: usize) {
    dispatch!(
        batch.model(),
        cfg.integrator,
        held_with(batch, cfg, steps, chunk)
    )
}

/// `xdot` of every drone of `batch` in still air, SoA (`c * len + i`), widened to f64.
pub(crate) fn held_derivatives(batch: &Batch<f32>) -> Vec<f64> {
    with_model!(batch.model(), |N, M| held_derivatives_with::<N, M>(batch))
}

fn held_derivatives_with<const N: usize, M: Twin<N>>(batch: &Batch<f32>) -> Vec<f64> {
    let len = batch.len();
    let pd = batch.model().param_dim();
    let cols = batch.columns();
    let (state, input, params) = (cols.state, cols.input, cols.params);
    let mut out = vec![0.0; N * len];
    for i in 0..len {
        let x: [f32; N] = core::array::from_fn(|c| state[c * len + i]);
        let u: [f32; 4] = core::array::from_fn(|c| input[c * len + i]);
        let pr: [f32; MAX_PARAMS] =
            core::array::from_fn(|k| if k < pd { params[k * len + i] } else { 0.0 });
        let d = M::derivative(&x, &u, &M::params(&pr[..pd]), &Still);
        for c in 0..N {
            out[c * len + i] = d[c] as f64;
        }
    }
    out
}

/// Read-only inputs shared by every lane group of one call of the plain plan.
struct Held<'a> {
    len: usize,
    input: &'a [f32],
    params: &'a [f32],
    param_dim: usize,
    pitch: Option<usize>,
    dt: f32,
    pitch_limit: f32,
    steps: u32,
    base_step: u32,
}

fn held_with<const N: usize, M: Twin<N>, S: Scheme>(
    batch: &mut Batch<f32>,
    cfg: &StepConfig,
    steps: u32,
    chunk: usize,
) {
    let len = batch.len();
    if len == 0 || steps == 0 {
        return;
    }
    let model = batch.model();
    let base_step = batch.steps() as u32;
    let cols = batch.columns_mut();
    let shared = Held {
        len,
        input: cols.input,
        params: cols.params,
        param_dim: model.param_dim(),
        pitch: model.pitch_index(),
        dt: cfg.dt as f32,
        pitch_limit: cfg.pitch_limit as f32,
        steps,
        base_step,
    };
    // Per chunk, one mutable slice of each state column.
    let n_chunks = len.div_ceil(chunk);
    let mut per_chunk: Vec<Vec<&mut [f32]>> =
        (0..n_chunks).map(|_| Vec::with_capacity(N)).collect();
    for column in cols.state.chunks_mut(len) {
        for (k, part) in column.chunks_mut(chunk).enumerate() {
            per_chunk[k].push(part);
        }
    }
    per_chunk
        .into_par_iter()
        .zip(cols.status.par_chunks_mut(chunk))
        .zip(cols.event_step.par_chunks_mut(chunk))
        .enumerate()
        .for_each(|(k, ((mut xs, st), ev))| {
            let start = k * chunk;
            let n = st.len();
            let mut j = 0;
            while j + W <= n {
                held_group::<Wide, N, M, S>(&mut xs, j, start + j, st, ev, &shared);
                j += W;
            }
            while j < n {
                held_group::<f32, N, M, S>(&mut xs, j, start + j, st, ev, &shared);
                j += 1;
            }
        });
}

/// Integrates `R::WIDTH` drones of the plain plan (local index `j` in the chunk, global index
/// `g`) for all steps, holding their state in registers.
#[inline(always)]
fn held_group<R: Lane, const N: usize, M: Twin<N>, S: Scheme>(
    xs: &mut [&mut [f32]],
    j: usize,
    g: usize,
    st: &mut [u32],
    ev: &mut [u32],
    sh: &Held<'_>,
) {
    let mut active = [0.0f32; 16];
    for l in 0..R::WIDTH {
        active[l] = if st[j + l] == Status::Active.code() {
            1.0
        } else {
            0.0
        };
    }
    let mut alive = R::load(&active).eq(R::splat(1.0));
    if !R::any(alive) {
        return;
    }
    let len = sh.len;
    let mut x: [R; N] = core::array::from_fn(|c| R::load(&xs[c][j..]));
    let u: [R; 4] = core::array::from_fn(|c| R::load(&sh.input[c * len + g..]));
    let pr: [R; MAX_PARAMS] = core::array::from_fn(|k| {
        if k < sh.param_dim {
            R::load(&sh.params[k * len + g..])
        } else {
            R::splat(0.0)
        }
    });
    let p = M::params(&pr[..sh.param_dim]);
    let dt = R::splat(sh.dt);
    let limit = R::splat(sh.pitch_limit);
    let never = R::splat(0.0).eq(R::splat(1.0));
    for s in 0..sh.steps {
        let nx = S::step::<R, N, M, Still>(&x, &u, &p, &Still, dt);
        let mut finite = nx[0].finite();
        for v in &nx[1..] {
            finite = R::and(finite, v.finite());
        }
        let commit = R::and(alive, finite);
        for c in 0..N {
            x[c] = R::select(commit, nx[c], x[c]);
        }
        let guard = match sh.pitch {
            Some(t) => nx[t].abs().ge(limit),
            None => never,
        };
        let event = R::and(alive, R::or(R::not(finite), guard));
        if R::any(event) {
            for l in 0..R::WIDTH {
                if R::mask_lane(event, l) {
                    st[j + l] = if R::mask_lane(finite, l) {
                        Status::PitchGuard.code()
                    } else {
                        Status::Diverged.code()
                    };
                    ev[j + l] = sh.base_step + s + 1;
                }
            }
            alive = R::and(alive, R::not(event));
            if !R::any(alive) {
                break;
            }
        }
    }
    for c in 0..N {
        x[c].store(&mut xs[c][j..]);
    }
}
