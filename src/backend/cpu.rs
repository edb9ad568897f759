use super::Backend;
use crate::batch::{Batch, Status, StepConfig};
use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::integrator::twin::{Euler, Rk4, Scheme, SemiImplicitEuler};
use crate::lane::Lane;
use crate::model::a::ModelA;
use crate::model::b::ModelB;
use crate::model::q::ModelQ;
use crate::model::{ModelKind, Twin};
use rayon::prelude::*;
use std::sync::Arc;

/// Wide lane type of the CPU backend: 16 drones per instruction on AVX-512, 8 elsewhere
/// (where `wide::f32x16` would be emulated with two or four narrower registers).
#[cfg(target_feature = "avx512f")]
pub(crate) type Wide = wide::f32x16;
#[cfg(not(target_feature = "avx512f"))]
pub(crate) type Wide = wide::f32x8;
/// Most parameter columns of any model.
const MAX_PARAMS: usize = 14;

/// The f32 CPU backend: the twin of the WGSL kernels, eight drones per SIMD lane group, drones
/// split over all cores in cache-sized chunks, K steps per call inside the inner loop.
#[derive(Clone, Debug)]
pub struct CpuBackend {
    pool: Option<Arc<rayon::ThreadPool>>,
    chunk: usize,
}

impl Default for CpuBackend {
    fn default() -> Self {
        Self::new()
    }
}

impl CpuBackend {
    /// Drones per SIMD lane group (16 with AVX-512, else 8); batches are processed in groups of
    /// this many plus a scalar tail.
    pub const LANES: usize = Wide::WIDTH;

    /// Drones per rayon task: 13 columns x 4 B x 1024 = 52 KiB of state, about L2-sized.
    pub const DEFAULT_CHUNK: usize = 1024;

    /// Uses rayon's global pool (all cores, or `RAYON_NUM_THREADS`).
    pub fn new() -> Self {
        CpuBackend {
            pool: None,
            chunk: Self::DEFAULT_CHUNK,
        }
    }

    /// Uses a private pool of `threads` threads.
    pub fn with_threads(threads: usize) -> Result<Self> {
        if threads == 0 {
            return Err(Error::invalid("threads", threads, "must be >= 1"));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| Error::BackendUnavailable(format!("rayon pool: {e}")))?;
        Ok(CpuBackend {
            pool: Some(Arc::new(pool)),
            chunk: Self::DEFAULT_CHUNK,
        })
    }

    /// Threads that will run the steps.
    pub fn threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or_else(rayon::current_num_threads, |p| p.current_num_threads())
    }

    fn install<F: FnOnce() + Send>(&self, f: F) {
        match &self.pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }
}

impl Backend for CpuBackend {
    type Scalar = f32;

    fn describe(&self) -> String {
        format!(
            "cpu (f32, {} lanes, {} threads)",
            Wide::WIDTH,
            self.threads()
        )
    }

    fn step(&mut self, batch: &mut Batch<f32>, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate_f32()?;
        batch.check_step_budget(steps)?;
        // Small batches: split so every thread gets lane groups (4 tasks per thread), in
        // whole lane groups.
        let per_task = batch
            .len()
            .div_ceil(4 * self.threads())
            .div_ceil(Wide::WIDTH)
            * Wide::WIDTH;
        let chunk = self.chunk.min(per_task.max(Wide::WIDTH));
        self.install(|| match (batch.model(), cfg.integrator) {
            (ModelKind::A, Integrator::Euler) => run::<12, ModelA, Euler>(batch, cfg, steps, chunk),
            (ModelKind::A, Integrator::SemiImplicitEuler) => {
                run::<12, ModelA, SemiImplicitEuler>(batch, cfg, steps, chunk)
            }
            (ModelKind::A, Integrator::Rk4) => run::<12, ModelA, Rk4>(batch, cfg, steps, chunk),
            (ModelKind::B, Integrator::Euler) => run::<12, ModelB, Euler>(batch, cfg, steps, chunk),
            (ModelKind::B, Integrator::SemiImplicitEuler) => {
                run::<12, ModelB, SemiImplicitEuler>(batch, cfg, steps, chunk)
            }
            (ModelKind::B, Integrator::Rk4) => run::<12, ModelB, Rk4>(batch, cfg, steps, chunk),
            (ModelKind::Q, Integrator::Euler) => run::<13, ModelQ, Euler>(batch, cfg, steps, chunk),
            (ModelKind::Q, Integrator::SemiImplicitEuler) => {
                run::<13, ModelQ, SemiImplicitEuler>(batch, cfg, steps, chunk)
            }
            (ModelKind::Q, Integrator::Rk4) => run::<13, ModelQ, Rk4>(batch, cfg, steps, chunk),
        });
        batch.advance_step_count(steps as u64);
        Ok(())
    }

    fn derivatives(&mut self, batch: &Batch<f32>) -> Result<Vec<f64>> {
        Ok(match batch.model() {
            ModelKind::A => derivs::<12, ModelA>(batch),
            ModelKind::B => derivs::<12, ModelB>(batch),
            ModelKind::Q => derivs::<13, ModelQ>(batch),
        })
    }
}

fn derivs<const N: usize, M: Twin<N>>(batch: &Batch<f32>) -> Vec<f64> {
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
        let d = M::derivative(&x, &u, &M::params(&pr[..pd]));
        for c in 0..N {
            out[c * len + i] = d[c] as f64;
        }
    }
    out
}

/// Read-only inputs shared by every lane group of one call.
struct Shared<'a> {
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

fn run<const N: usize, M: Twin<N>, S: Scheme>(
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
    let shared = Shared {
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
            while j + Wide::WIDTH <= n {
                lane_group::<Wide, N, M, S>(&mut xs, j, start + j, st, ev, &shared);
                j += Wide::WIDTH;
            }
            while j < n {
                lane_group::<f32, N, M, S>(&mut xs, j, start + j, st, ev, &shared);
                j += 1;
            }
        });
}

/// Integrates `R::WIDTH` drones (local index `j` in the chunk, global index `g`) for all steps,
/// holding their state in registers.
#[inline(always)]
fn lane_group<R: Lane, const N: usize, M: Twin<N>, S: Scheme>(
    xs: &mut [&mut [f32]],
    j: usize,
    g: usize,
    st: &mut [u32],
    ev: &mut [u32],
    sh: &Shared<'_>,
) {
    let mut active = [0.0f32; 16];
    for l in 0..R::WIDTH {
        active[l] = if st[j + l] == Status::Active as u32 {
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
        let nx = S::step::<R, N, M>(&x, &u, &p, dt);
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
                        Status::PitchGuard as u32
                    } else {
                        Status::Diverged as u32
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
