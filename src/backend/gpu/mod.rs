//! The GPU backend: the plain plan (held inputs, still air) on the Monte Carlo kernel of
//! [`crate::engine::gpu`] (`mc_step` with `HELD`, `mc_derivatives`), any batch size.
//!
//! Device memory holds one chunk at a time, sized so each buffer stays within
//! `max_storage_buffer_binding_size` and `max_buffer_size`; the host batch (structure of
//! arrays) is streamed through it chunk by chunk. Within a chunk, the kernel runs the steps
//! with the state in registers, in dispatches of at most the engine's drone-steps. Dispatches
//! are 2D when a chunk needs more than `max_compute_workgroups_per_dimension` workgroups.

pub use crate::engine::gpu::shaders;

pub use crate::engine::gpu::{AdapterReport, GpuContext, headless_vulkan_env, list_adapters};
pub use shaders::WORKGROUP_SIZE;

use super::Backend;
use crate::batch::{Batch, INPUT_DIM, StepConfig};
use crate::engine::gpu::{Chunk, HeldEntry, Kernels, REC_NONE};
use crate::error::{Error, Result};
use crate::model::ModelKind;
use std::collections::HashMap;
use std::sync::Arc;

/// The plain plan on a wgpu device: the Monte Carlo kernel's held-input pipelines.
pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    bgl: wgpu::BindGroupLayout,
    engines: HashMap<(ModelKind, HeldEntry), Kernels<Arc<GpuContext>>>,
    max_chunk: Option<usize>,
    max_groups_x: Option<u32>,
    readback_bytes: usize,
    dispatch_steps: Option<u64>,
}

impl std::fmt::Debug for GpuBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBackend")
            .field("ctx", &self.ctx)
            .finish()
    }
}

/// Largest staging buffer for readback [bytes]: larger results come back in several rounds,
/// so device memory stays close to the bytes of state, inputs and parameters.
const READBACK_BYTES: usize = 16 << 20;

/// One chunk of a batch on the device: its first drone, its drones and its buffers.
struct Part {
    start: usize,
    n: usize,
    chunk: Chunk,
}

impl GpuBackend {
    /// Opens the best adapter (or the one whose name contains `adapter`).
    pub fn new(adapter: Option<&str>) -> Result<Self> {
        Ok(Self::with_context(Arc::new(GpuContext::new(adapter)?)))
    }

    /// Uses an open device.
    pub fn with_context(ctx: Arc<GpuContext>) -> Self {
        let bgl = crate::engine::gpu::bind_group_layout(&ctx, &crate::engine::gpu::held_law());
        GpuBackend {
            ctx,
            bgl,
            engines: HashMap::new(),
            max_chunk: None,
            max_groups_x: None,
            readback_bytes: READBACK_BYTES,
            dispatch_steps: None,
        }
    }

    /// The device.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Caps the drones per chunk below what the device allows (tests force the multi-chunk
    /// path with this).
    pub fn set_max_chunk(&mut self, drones: Option<usize>) {
        self.max_chunk = drones.map(|d| d.max(1));
    }

    /// Sets the staging buffer size for readback [bytes, rounded down to a multiple of 4, at
    /// least 4]; tests force multi-round readback with a small one.
    pub fn set_readback_bytes(&mut self, bytes: Option<usize>) {
        self.readback_bytes = bytes.map_or(READBACK_BYTES, |b| (b / 4 * 4).max(4));
    }

    /// Caps the workgroups along x of one dispatch below the device limit (tests force the 2D
    /// dispatch path with this, which otherwise needs more than 4 M drones per chunk).
    pub fn set_max_workgroups_x(&mut self, groups: Option<u32>) {
        self.max_groups_x = groups.map(|g| g.max(1));
    }

    /// Caps the drone-steps of one dispatch below the engine's (2^26); tests split a call's
    /// steps over several dispatches with this.
    pub fn set_dispatch_steps(&mut self, drone_steps: Option<u64>) {
        self.dispatch_steps = drone_steps.map(|d| d.max(1));
    }

    /// Most drones of `model` one chunk holds on this device: every buffer within
    /// `max_storage_buffer_binding_size` and `max_buffer_size`.
    pub fn chunk_capacity(&self, model: ModelKind) -> usize {
        let dev = crate::engine::gpu::held_capacity(&self.ctx, model);
        self.max_chunk.map_or(dev, |m| m.min(dev))
    }

    /// Checks that a batch of `len` drones can be processed at all, before anything is
    /// allocated: `Err(BatchTooLarge)` naming the limit otherwise.
    pub fn check_fits(&self, model: ModelKind, len: usize) -> Result<()> {
        let cap = self.chunk_capacity(model);
        if cap == 0 {
            return Err(Error::BatchTooLarge {
                requested: len as u64,
                reason: "the device's storage-buffer limit cannot hold one drone".into(),
            });
        }
        // Indices are u32 in WGSL: c * stride + i must not wrap.
        if (len.min(cap) as u64) * model.state_dim() as u64 >= u32::MAX as u64 {
            return Err(Error::BatchTooLarge {
                requested: len as u64,
                reason: "chunk index range exceeds u32".into(),
            });
        }
        let wg = (len.min(cap) as u64).div_ceil(WORKGROUP_SIZE as u64);
        let per_dim = self.ctx.limits.max_compute_workgroups_per_dimension as u64;
        if wg > per_dim * per_dim {
            return Err(Error::BatchTooLarge {
                requested: len as u64,
                reason: format!("{wg} workgroups exceed {per_dim}^2"),
            });
        }
        if len as u64 >= u32::MAX as u64 {
            return Err(Error::BatchTooLarge {
                requested: len as u64,
                reason: "drone indices are u32".into(),
            });
        }
        Ok(())
    }

    /// The kernel of `entry` for `model`, built on first use.
    fn engine(&mut self, model: ModelKind, entry: HeldEntry) -> Result<&Kernels<Arc<GpuContext>>> {
        if !self.engines.contains_key(&(model, entry)) {
            let e = Kernels::held(self.ctx.clone(), self.bgl.clone(), model, entry)?;
            self.engines.insert((model, entry), e);
        }
        Ok(&self.engines[&(model, entry)])
    }

    /// Uploads drones `start..start + n` of `batch` as one chunk (columns packed, stride `n`;
    /// the inputs drone-major, as the kernel's `actions`).
    fn load(
        &self,
        engine: &Kernels<Arc<GpuContext>>,
        batch: &Batch<f32>,
        cfg: &StepConfig,
        start: usize,
        n: usize,
    ) -> Result<Part> {
        let len = batch.len();
        let model = batch.model();
        let cols = batch.columns();
        let packed = |col: &[f32], ncols: usize| -> Vec<f32> {
            (0..ncols)
                .flat_map(|c| col[c * len + start..c * len + start + n].iter().copied())
                .collect()
        };
        let input: Vec<f32> = (0..n)
            .flat_map(|i| (0..INPUT_DIM).map(move |c| cols.input[c * len + start + i]))
            .collect();
        let chunk = engine.load_held(
            n,
            &packed(cols.state, model.state_dim()),
            &packed(cols.params, model.param_dim()),
            &input,
            &cols.status[start..start + n],
            &cols.event_step[start..start + n],
            cfg.dt as f32,
            cfg.pitch_limit as f32,
            self.max_groups_x,
        )?;
        Ok(Part { start, n, chunk })
    }

    /// Submits steps `base..base + steps` of `part` in the engine's blocks; the last
    /// submission.
    fn dispatch(
        &self,
        engine: &Kernels<Arc<GpuContext>>,
        part: &mut Part,
        base: u32,
        steps: u32,
    ) -> Option<wgpu::SubmissionIndex> {
        let block = match self.dispatch_steps {
            Some(d) => (d / part.n.max(1) as u64).clamp(1, u32::MAX as u64) as u32,
            None => engine.held_block(part.n),
        };
        let end = base + steps;
        let mut last = None;
        let mut s = base;
        while s < end {
            let e = s.saturating_add(block).min(end);
            last = Some(engine.dispatch(&mut part.chunk, s, e, REC_NONE, None));
            s = e;
        }
        last
    }

    /// Reads `part` back into `batch` (its state, status and event columns); with `xdot`, the
    /// state columns (holding the derivatives) go there instead, SoA over the whole batch.
    fn read(
        &self,
        engine: &Kernels<Arc<GpuContext>>,
        part: &Part,
        batch: &mut Batch<f32>,
        xdot: Option<&mut Vec<f32>>,
    ) -> Result<()> {
        let len = batch.len();
        let dim = batch.model().state_dim();
        let (start, n) = (part.start, part.n);
        let (xs, st, ev) = engine.read_held(&part.chunk, n, dim, self.readback_bytes)?;
        if let Some(out) = xdot {
            for c in 0..dim {
                out[c * len + start..c * len + start + n].copy_from_slice(&xs[c * n..(c + 1) * n]);
            }
            return Ok(());
        }
        let cols = batch.columns_mut();
        for c in 0..dim {
            cols.state[c * len + start..c * len + start + n]
                .copy_from_slice(&xs[c * n..(c + 1) * n]);
        }
        cols.status[start..start + n].copy_from_slice(&st);
        cols.event_step[start..start + n].copy_from_slice(&ev);
        Ok(())
    }

    /// Streams the batch through the device chunk by chunk: upload, dispatch `entry`, read
    /// back. For `Derivatives` the state columns come back holding xdot, returned SoA.
    fn run(
        &mut self,
        batch: &mut Batch<f32>,
        entry: HeldEntry,
        cfg: &StepConfig,
        steps: u32,
    ) -> Result<Vec<f32>> {
        let model = batch.model();
        let len = batch.len();
        self.check_fits(model, len)?;
        let mut out = if entry == HeldEntry::Derivatives {
            vec![0.0f32; model.state_dim() * len]
        } else {
            Vec::new()
        };
        if len == 0 {
            return Ok(out);
        }
        let cap = self.chunk_capacity(model).min(len);
        self.engine(model, entry)?;
        let engine = &self.engines[&(model, entry)];
        let base = batch.steps() as u32;
        let mut start = 0;
        while start < len {
            let n = cap.min(len - start);
            let mut part = self.load(engine, batch, cfg, start, n)?;
            match entry {
                HeldEntry::Step(_) => {
                    self.dispatch(engine, &mut part, base, steps);
                    self.read(engine, &part, batch, None)?;
                }
                HeldEntry::Derivatives => {
                    engine.dispatch(&mut part.chunk, 0, 0, REC_NONE, None);
                    self.read(engine, &part, batch, Some(&mut out))?;
                }
            }
            start += n;
        }
        Ok(out)
    }

    /// Uploads a batch to stay on the device (one buffer set per chunk), for runs that step
    /// many times between readbacks. Device memory: `len * 4 * (state + 4 + params + 2)` bytes
    /// plus at most 16 MiB of staging per chunk while reading back.
    pub fn upload(&mut self, batch: &Batch<f32>) -> Result<GpuBatch> {
        let model = batch.model();
        let len = batch.len();
        self.check_fits(model, len)?;
        let cap = self.chunk_capacity(model).min(len.max(1));
        // Any integrator's kernel binds the same layout: the chunks serve every one.
        let cfg = StepConfig::new(crate::Integrator::Rk4, 1.0);
        let entry = HeldEntry::Derivatives;
        self.engine(model, entry)?;
        let engine = &self.engines[&(model, entry)];
        let mut parts = Vec::new();
        let mut start = 0;
        while start < len {
            let n = cap.min(len - start);
            parts.push(self.load(engine, batch, &cfg, start, n)?);
            start += n;
        }
        Ok(GpuBatch {
            model,
            len,
            steps: batch.steps(),
            parts,
        })
    }

    /// Advances a resident batch: every chunk's dispatches submitted, then waits.
    pub fn step_resident(&mut self, gb: &mut GpuBatch, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate_f32()?;
        if gb.steps + steps as u64 > u32::MAX as u64 {
            return Err(Error::invalid(
                "steps",
                steps,
                "at most 2^32 - 1 steps in all",
            ));
        }
        let entry = HeldEntry::Step(cfg.integrator);
        self.engine(gb.model, entry)?;
        let engine = &self.engines[&(gb.model, entry)];
        let mut last = None;
        for part in &mut gb.parts {
            part.chunk
                .set_held_step(cfg.dt as f32, cfg.pitch_limit as f32);
            last = self.dispatch(engine, part, gb.steps as u32, steps).or(last);
        }
        if let Some(idx) = last {
            self.ctx.wait(idx)?;
        }
        self.ctx.take_errors()?;
        gb.steps += steps as u64;
        Ok(())
    }

    /// Reads a resident batch back into `batch` (same model and length as uploaded).
    pub fn download(&mut self, gb: &GpuBatch, batch: &mut Batch<f32>) -> Result<()> {
        if batch.model() != gb.model || batch.len() != gb.len {
            return Err(Error::LengthMismatch {
                field: "download batch".into(),
                expected: gb.len,
                got: batch.len(),
            });
        }
        let entry = HeldEntry::Derivatives;
        self.engine(gb.model, entry)?;
        let engine = &self.engines[&(gb.model, entry)];
        for part in &gb.parts {
            self.read(engine, part, batch, None)?;
        }
        let done = gb.steps.saturating_sub(batch.steps());
        batch.advance_step_count(done);
        Ok(())
    }
}

/// A batch resident on the device (see [`GpuBackend::upload`]).
pub struct GpuBatch {
    model: ModelKind,
    len: usize,
    steps: u64,
    parts: Vec<Part>,
}

impl std::fmt::Debug for GpuBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBatch")
            .field("model", &self.model)
            .field("len", &self.len)
            .field("steps", &self.steps)
            .field("chunks", &self.parts.len())
            .finish()
    }
}

impl GpuBatch {
    /// Drones.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Chunks (buffer sets) on the device.
    pub fn chunks(&self) -> usize {
        self.parts.len()
    }
}

impl Backend for GpuBackend {
    type Scalar = f32;

    fn describe(&self) -> String {
        format!("gpu {}", self.ctx.describe())
    }

    fn step(&mut self, batch: &mut Batch<f32>, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate_f32()?;
        batch.check_step_budget(steps)?;
        self.run(batch, HeldEntry::Step(cfg.integrator), cfg, steps)?;
        batch.advance_step_count(steps as u64);
        Ok(())
    }

    fn derivatives(&mut self, batch: &Batch<f32>) -> Result<Vec<f64>> {
        let cfg = StepConfig::new(crate::Integrator::Rk4, 1.0);
        let mut copy = batch.clone();
        let d = self.run(&mut copy, HeldEntry::Derivatives, &cfg, 0)?;
        Ok(d.into_iter().map(f64::from).collect())
    }
}

impl crate::validate::Evaluator for GpuBackend {
    fn name(&self) -> &'static str {
        "gpu"
    }
    fn is_f64(&self) -> bool {
        false
    }
    fn derivatives(&mut self, batch: &Batch<f64>) -> Result<Vec<f64>> {
        Backend::derivatives(self, &batch.convert::<f32>()?)
    }
    fn advance(&mut self, batch: &mut Batch<f64>, cfg: &StepConfig, steps: u32) -> Result<()> {
        crate::validate::advance_f32(self, batch, cfg, steps)
    }
}
