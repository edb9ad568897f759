//! The GPU backend: WGSL kernels on headless wgpu, any batch size.
//!
//! Device memory holds one chunk at a time, sized so each buffer stays within
//! `max_storage_buffer_binding_size` and `max_buffer_size`; the host batch (structure of
//! arrays) is streamed through it chunk by chunk. Within a chunk, the kernel runs all K steps
//! with the state in registers. Dispatches are 2D when a chunk needs more than
//! `max_compute_workgroups_per_dimension` workgroups.

mod context;
pub mod layout;
pub mod shaders;

pub use context::{AdapterReport, GpuContext, headless_vulkan_env, list_adapters};
pub use layout::{BINDINGS, GpuStepUniforms};
pub use shaders::{WORKGROUP_SIZE, shader_source};

use super::Backend;
use crate::batch::{Batch, INPUT_DIM, StepConfig};
use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::model::ModelKind;
use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::Arc;

/// Which entry point of a model's module.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Entry {
    Step(Integrator),
    Derivatives,
}

/// Device buffers for up to `cap` drones of one model.
struct Chunk {
    model: ModelKind,
    cap: usize,
    state: wgpu::Buffer,
    input: wgpu::Buffer,
    params: wgpu::Buffer,
    status: wgpu::Buffer,
    event: wgpu::Buffer,
    uniforms: wgpu::Buffer,
    readback: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
}

/// WGSL kernels on a wgpu device.
pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    bgl: wgpu::BindGroupLayout,
    layout: wgpu::PipelineLayout,
    pipelines: HashMap<(ModelKind, Entry), wgpu::ComputePipeline>,
    chunk: Option<Chunk>,
    max_chunk: Option<usize>,
    max_groups_x: Option<u32>,
    readback_bytes: usize,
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

impl GpuBackend {
    /// Opens the best adapter (or the one whose name contains `adapter`).
    pub fn new(adapter: Option<&str>) -> Result<Self> {
        Ok(Self::with_context(Arc::new(GpuContext::new(adapter)?)))
    }

    /// Uses an open device.
    pub fn with_context(ctx: Arc<GpuContext>) -> Self {
        let entries: Vec<wgpu::BindGroupLayoutEntry> = BINDINGS
            .iter()
            .map(|&(name, binding)| wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: match name {
                    "u" => wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: NonZeroU64::new(size_of::<GpuStepUniforms>() as u64),
                    },
                    _ => wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage {
                            read_only: matches!(name, "input" | "params"),
                        },
                        has_dynamic_offset: false,
                        min_binding_size: NonZeroU64::new(4),
                    },
                },
                count: None,
            })
            .collect();
        let bgl = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("quadbatch:bgl"),
                entries: &entries,
            });
        let layout = ctx
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("quadbatch:layout"),
                bind_group_layouts: &[Some(&bgl)],
                immediate_size: 0,
            });
        GpuBackend {
            ctx,
            bgl,
            layout,
            pipelines: HashMap::new(),
            chunk: None,
            max_chunk: None,
            max_groups_x: None,
            readback_bytes: READBACK_BYTES,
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
        self.chunk = None;
    }

    /// Sets the staging buffer size for readback [bytes, rounded down to a multiple of 4, at
    /// least 4]; tests force multi-round readback with a small one.
    pub fn set_readback_bytes(&mut self, bytes: Option<usize>) {
        self.readback_bytes = bytes.map_or(READBACK_BYTES, |b| (b / 4 * 4).max(4));
        self.chunk = None;
    }

    /// Caps the workgroups along x of one dispatch below the device limit (tests force the 2D
    /// dispatch path with this, which otherwise needs more than 4 M drones per chunk).
    pub fn set_max_workgroups_x(&mut self, groups: Option<u32>) {
        self.max_groups_x = groups.map(|g| g.max(1));
    }

    /// Most drones of `model` one chunk holds on this device: every buffer within
    /// `max_storage_buffer_binding_size` and `max_buffer_size`.
    pub fn chunk_capacity(&self, model: ModelKind) -> usize {
        let l = &self.ctx.limits;
        let limit = l.max_storage_buffer_binding_size.min(l.max_buffer_size);
        let widest = model.state_dim().max(model.param_dim()).max(INPUT_DIM) as u64 * 4;
        let dev = (limit / widest) as usize;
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

    fn pipeline(&mut self, model: ModelKind, entry: Entry) -> Result<()> {
        if self.pipelines.contains_key(&(model, entry)) {
            return Ok(());
        }
        let dev = &self.ctx.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(&format!("quadbatch:model_{}", model.name())),
            source: wgpu::ShaderSource::Wgsl(shader_source(model).into()),
        });
        let (name, constants): (&str, Vec<(&str, f64)>) = match entry {
            Entry::Step(i) => ("step", vec![("INTEGRATOR", i.code() as f64)]),
            Entry::Derivatives => ("derivatives", vec![]),
        };
        let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&format!("quadbatch:{name}_{}", model.name())),
            layout: Some(&self.layout),
            module: &module,
            entry_point: Some(name),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &constants,
                ..Default::default()
            },
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!(
                "pipeline {name} for model {model}: {e}"
            )));
        }
        self.ctx.take_errors()?;
        self.pipelines.insert((model, entry), pipeline);
        Ok(())
    }

    fn ensure_chunk(&mut self, model: ModelKind, cap: usize) -> Result<()> {
        if let Some(c) = &self.chunk
            && c.model == model
            && c.cap >= cap
        {
            return Ok(());
        }
        self.chunk = None;
        self.chunk = Some(self.alloc_chunk(model, cap)?);
        Ok(())
    }

    /// Buffers and bind group for `cap` drones; allocation failures come back typed.
    fn alloc_chunk(&self, model: ModelKind, cap: usize) -> Result<Chunk> {
        let dev = &self.ctx.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let storage = |label: &str, words: usize, extra: wgpu::BufferUsages| {
            dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: (words.max(1) * 4) as u64,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra,
                mapped_at_creation: false,
            })
        };
        let src = wgpu::BufferUsages::COPY_SRC;
        let state = storage("quadbatch:state", cap * model.state_dim(), src);
        let input = storage(
            "quadbatch:input",
            cap * INPUT_DIM,
            wgpu::BufferUsages::empty(),
        );
        let params = storage(
            "quadbatch:params",
            cap * model.param_dim(),
            wgpu::BufferUsages::empty(),
        );
        let status = storage("quadbatch:status", cap, src);
        let event = storage("quadbatch:event_step", cap, src);
        let uniforms = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:uniforms"),
            size: size_of::<GpuStepUniforms>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let readback = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:readback"),
            size: (cap * (model.state_dim() + 2) * 4).min(self.readback_bytes) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = self.ctx.bind_buffers(
            "quadbatch:bind_group",
            &self.bgl,
            &BINDINGS,
            &[&uniforms, &state, &input, &params, &status, &event],
        );
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: cap as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        self.ctx.take_errors()?;
        Ok(Chunk {
            model,
            cap,
            state,
            input,
            params,
            status,
            event,
            uniforms,
            readback,
            bind_group,
        })
    }

    /// Uploads drones `start..start + n` of `batch` into `chunk` (columns packed, stride n).
    fn write_chunk(&self, chunk: &Chunk, batch: &Batch<f32>, start: usize, n: usize) {
        let q = &self.ctx.queue;
        let len = batch.len();
        let cols = batch.columns();
        let put = |buf: &wgpu::Buffer, col: &[f32], ncols: usize| {
            for c in 0..ncols {
                let src = &col[c * len + start..c * len + start + n];
                q.write_buffer(buf, (c * n * 4) as u64, bytemuck::cast_slice(src));
            }
        };
        put(&chunk.state, cols.state, batch.model().state_dim());
        put(&chunk.input, cols.input, INPUT_DIM);
        put(&chunk.params, cols.params, batch.model().param_dim());
        q.write_buffer(
            &chunk.status,
            0,
            bytemuck::cast_slice(&cols.status[start..start + n]),
        );
        q.write_buffer(
            &chunk.event,
            0,
            bytemuck::cast_slice(&cols.event_step[start..start + n]),
        );
    }

    /// Records one dispatch of `entry` over the `uni.count` drones of `chunk`.
    fn encode_dispatch(
        &self,
        enc: &mut wgpu::CommandEncoder,
        chunk: &Chunk,
        entry: Entry,
        uni: GpuStepUniforms,
    ) {
        let n = uni.count as usize;
        self.ctx
            .queue
            .write_buffer(&chunk.uniforms, 0, bytemuck::bytes_of(&uni));
        let limit = self.ctx.limits.max_compute_workgroups_per_dimension;
        let per_dim = self.max_groups_x.map_or(limit, |m| m.min(limit));
        let wg = (n as u32).div_ceil(WORKGROUP_SIZE);
        let gx = wg.min(per_dim);
        let gy = wg.div_ceil(gx);
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("quadbatch:step"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipelines[&(chunk.model, entry)]);
        pass.set_bind_group(0, &chunk.bind_group, &[]);
        pass.dispatch_workgroups(gx, gy, 1);
    }

    fn encoder(&self) -> wgpu::CommandEncoder {
        self.ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("quadbatch:step"),
            })
    }

    fn wait(&self, idx: wgpu::SubmissionIndex) -> Result<()> {
        self.ctx.wait(idx)
    }

    /// Submits `enc`, then copies the chunk's state, status and event columns back through
    /// its staging buffer (in rounds of at most [`READBACK_BYTES`]) and returns them.
    fn finish_and_read(
        &self,
        enc: wgpu::CommandEncoder,
        chunk: &Chunk,
        n: usize,
    ) -> Result<(Vec<f32>, Vec<u32>, Vec<u32>)> {
        let sb = n * chunk.model.state_dim() * 4;
        let wb = n * 4;
        // The three columns as one virtual byte range: [state | status | event].
        let parts = [
            (&chunk.state, 0, sb),
            (&chunk.status, sb, wb),
            (&chunk.event, sb + wb, wb),
        ];
        let total = sb + 2 * wb;
        let round = chunk.readback.size() as usize;
        let mut bytes = Vec::with_capacity(total);
        let mut enc = Some(enc);
        let mut start = 0;
        while start < total {
            let len = round.min(total - start);
            let mut e = enc.take().unwrap_or_else(|| self.encoder());
            for &(buf, at, size) in &parts {
                let lo = at.max(start);
                let hi = (at + size).min(start + len);
                if lo < hi {
                    e.copy_buffer_to_buffer(
                        buf,
                        (lo - at) as u64,
                        &chunk.readback,
                        (lo - start) as u64,
                        (hi - lo) as u64,
                    );
                }
            }
            let idx = self.ctx.queue.submit([e.finish()]);
            let (tx, rx) = std::sync::mpsc::channel();
            chunk
                .readback
                .map_async(wgpu::MapMode::Read, 0..len as u64, move |r| {
                    let _ = tx.send(r);
                });
            self.wait(idx)?;
            rx.recv()
                .map_err(|_| Error::Gpu("map_async callback never ran".into()))?
                .map_err(|e| Error::Gpu(format!("map_async: {e}")))?;
            {
                let view = chunk
                    .readback
                    .get_mapped_range(0..len as u64)
                    .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
                bytes.extend_from_slice(&view);
            }
            chunk.readback.unmap();
            start += len;
        }
        Ok((
            bytemuck::allocation::pod_collect_to_vec(&bytes[..sb]),
            bytemuck::allocation::pod_collect_to_vec(&bytes[sb..sb + wb]),
            bytemuck::allocation::pod_collect_to_vec(&bytes[sb + wb..]),
        ))
    }

    /// Streams the batch through the device chunk by chunk: upload, dispatch `entry`, read
    /// back. For `Derivatives` the state columns come back holding xdot, returned SoA.
    fn run(
        &mut self,
        batch: &mut Batch<f32>,
        entry: Entry,
        cfg: &StepConfig,
        steps: u32,
    ) -> Result<Vec<f32>> {
        let model = batch.model();
        let len = batch.len();
        self.check_fits(model, len)?;
        let dim = model.state_dim();
        let mut out = if entry == Entry::Derivatives {
            vec![0.0f32; dim * len]
        } else {
            Vec::new()
        };
        if len == 0 {
            return Ok(out);
        }
        let cap = self.chunk_capacity(model).min(len);
        self.pipeline(model, entry)?;
        self.ensure_chunk(model, cap)?;
        let base_step = batch.steps() as u32;
        let mut start = 0;
        while start < len {
            let n = cap.min(len - start);
            let chunk = self.chunk.as_ref().expect("chunk allocated above");
            self.write_chunk(chunk, batch, start, n);
            let mut enc = self.encoder();
            self.encode_dispatch(
                &mut enc,
                chunk,
                entry,
                GpuStepUniforms::new(n, cfg, steps, base_step),
            );
            let (xs, st, ev) = self.finish_and_read(enc, chunk, n)?;
            if entry == Entry::Derivatives {
                for c in 0..dim {
                    out[c * len + start..c * len + start + n]
                        .copy_from_slice(&xs[c * n..(c + 1) * n]);
                }
            } else {
                scatter_chunk(batch, start, n, &xs, &st, &ev);
            }
            start += n;
        }
        Ok(out)
    }

    /// Uploads a batch to stay on the device (one buffer set per chunk), for runs that step
    /// many times between readbacks. Device memory: `len * 4 * (state + 4 + params + 2)` bytes
    /// plus at most 16 MiB of staging per chunk.
    pub fn upload(&mut self, batch: &Batch<f32>) -> Result<GpuBatch> {
        let model = batch.model();
        let len = batch.len();
        self.check_fits(model, len)?;
        let cap = self.chunk_capacity(model).min(len.max(1));
        let mut chunks = Vec::new();
        let mut start = 0;
        while start < len {
            let n = cap.min(len - start);
            let chunk = self.alloc_chunk(model, n)?;
            self.write_chunk(&chunk, batch, start, n);
            chunks.push((start, n, chunk));
            start += n;
        }
        Ok(GpuBatch {
            model,
            len,
            steps: batch.steps(),
            chunks,
        })
    }

    /// Advances a resident batch: every chunk's dispatch in one submission, then waits.
    pub fn step_resident(&mut self, gb: &mut GpuBatch, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate_f32()?;
        if gb.steps + steps as u64 > u32::MAX as u64 {
            return Err(Error::invalid(
                "steps",
                steps,
                "at most 2^32 - 1 steps in all",
            ));
        }
        let entry = Entry::Step(cfg.integrator);
        self.pipeline(gb.model, entry)?;
        let mut enc = self.encoder();
        for (_, n, chunk) in &gb.chunks {
            let uni = GpuStepUniforms::new(*n, cfg, steps, gb.steps as u32);
            self.encode_dispatch(&mut enc, chunk, entry, uni);
        }
        let idx = self.ctx.queue.submit([enc.finish()]);
        self.wait(idx)?;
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
        for (start, n, chunk) in &gb.chunks {
            let (xs, st, ev) = self.finish_and_read(self.encoder(), chunk, *n)?;
            scatter_chunk(batch, *start, *n, &xs, &st, &ev);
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
    chunks: Vec<(usize, usize, Chunk)>,
}

impl std::fmt::Debug for GpuBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBatch")
            .field("model", &self.model)
            .field("len", &self.len)
            .field("steps", &self.steps)
            .field("chunks", &self.chunks.len())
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
        self.chunks.len()
    }
}

fn scatter_chunk(
    batch: &mut Batch<f32>,
    start: usize,
    n: usize,
    xs: &[f32],
    st: &[u32],
    ev: &[u32],
) {
    let len = batch.len();
    let dim = batch.model().state_dim();
    let cols = batch.columns_mut();
    for c in 0..dim {
        cols.state[c * len + start..c * len + start + n].copy_from_slice(&xs[c * n..(c + 1) * n]);
    }
    cols.status[start..start + n].copy_from_slice(st);
    cols.event_step[start..start + n].copy_from_slice(ev);
}

impl Backend for GpuBackend {
    type Scalar = f32;

    fn describe(&self) -> String {
        format!("gpu {}", self.ctx.describe())
    }

    fn step(&mut self, batch: &mut Batch<f32>, cfg: &StepConfig, steps: u32) -> Result<()> {
        cfg.validate_f32()?;
        batch.check_step_budget(steps)?;
        self.run(batch, Entry::Step(cfg.integrator), cfg, steps)?;
        batch.advance_step_count(steps as u64);
        Ok(())
    }

    fn derivatives(&mut self, batch: &Batch<f32>) -> Result<Vec<f64>> {
        let cfg = StepConfig::new(Integrator::Rk4, 1.0);
        let mut copy = batch.clone();
        let d = self.run(&mut copy, Entry::Derivatives, &cfg, 0)?;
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
