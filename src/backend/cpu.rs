use super::Backend;
use crate::batch::{Batch, StepConfig};
use crate::error::{Error, Result};
use crate::lane::Lane;
use std::sync::Arc;

pub(crate) use crate::engine::cpu::Wide;

/// The f32 CPU backend: the plain plan (held inputs, still air) on the CPU Monte Carlo engine
/// ([`crate::engine::cpu`]), eight (AVX-512: sixteen) drones per SIMD lane group, drones split over
/// all cores in cache-sized chunks, K steps per call inside the inner loop.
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
        crate::engine::cpu::describe(self.threads())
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
        self.install(|| crate::engine::cpu::held(batch, cfg, steps, chunk));
        batch.advance_step_count(steps as u64);
        Ok(())
    }

    fn derivatives(&mut self, batch: &Batch<f32>) -> Result<Vec<f64>> {
        Ok(crate::engine::cpu::held_derivatives(batch))
    }
}
