//! Studies on the device: drones streamed through it in chunks ([`run`], [`run_chunked`],
//! [`run_split`]), and the recorded run that reads the rows back block by block.

use super::GpuContext;
use super::chunk::{Chunk, MapReceiver, RecCopy, chunk_capacity, map_read, mapped};
use super::kernel::{Kernels, device_row};
use super::layout::REC_NONE;
use crate::error::{Error, Result};
use crate::mc::{DroneOutcome, DroneSetup, Plan};
use rayon::prelude::*;

impl<C: std::ops::Deref<Target = GpuContext>> Kernels<C> {
    /// Runs chunk `c` from step 0 to the end, without recording.
    fn run_chunk(&self, plan: &Plan, c: &mut Chunk, progress: &dyn Fn(f64)) -> Result<()> {
        let block = self.block(plan, c.setups.len());
        let mut s = 0u32;
        let mut last = None;
        while s < plan.steps {
            let end = s.saturating_add(block).min(plan.steps);
            let idx = self.dispatch(c, s, end, REC_NONE, None);
            // Wait on the previous dispatch: one in flight while the next is recorded.
            if let Some(prev) = last.replace(idx) {
                self.ctx.wait(prev)?;
                progress(s as f64 / plan.steps as f64);
            }
            s = end;
        }
        if let Some(prev) = last {
            self.ctx.wait(prev)?;
        }
        Ok(())
    }
}

/// Simulates drones `range` on the GPU, in chunks of at most `max_chunk` drones (the device's
/// capacity when `None`).
pub fn run_chunked(
    ctx: &GpuContext,
    plan: &Plan,
    range: core::ops::Range<u64>,
    max_chunk: Option<usize>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    run_split(ctx, plan, range, max_chunk, None, progress, sink)
}

/// [`run_chunked`] with at most `dispatch_steps` drone-steps per dispatch (default 2^26), so
/// that a sample's steps span several dispatches.
pub fn run_split(
    ctx: &GpuContext,
    plan: &Plan,
    range: core::ops::Range<u64>,
    max_chunk: Option<usize>,
    dispatch_steps: Option<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    let mut engine = Kernels::new(ctx, plan, sink.is_some())?;
    if let Some(d) = dispatch_steps {
        engine.dispatch_steps = d.max(1);
    }
    let mut cap = chunk_capacity(ctx, plan.model) as u64;
    if sink.is_some() {
        // A chunk's recording buffer holds at least one sample of all its drones.
        let row = (device_row(plan).len() * 4) as u64;
        cap = cap.min(ctx.limits.max_storage_buffer_binding_size / row);
    }
    if cap == 0 {
        return Err(Error::BatchTooLarge {
            requested: range.end - range.start,
            reason: "the device cannot bind one drone's columns".into(),
        });
    }
    let cap = max_chunk.map_or(cap, |m| (m as u64).clamp(1, cap));
    let starts: Vec<u64> = (range.start..range.end).step_by(cap as usize).collect();
    let setups_of = |first: u64| -> Result<Vec<DroneSetup>> {
        let last = (first + cap).min(range.end);
        (first..last)
            .into_par_iter()
            .map(|i| plan.setup(i))
            .collect()
    };
    let total = range.end - range.start;
    let Some(sink) = sink else {
        let mut out = Vec::with_capacity(total as usize);
        for &first in &starts {
            let setups = setups_of(first)?;
            let len = setups.len() as u64;
            let none = vec![REC_NONE; setups.len()];
            let mut c = engine.load(plan, setups, &none, 0)?;
            let done = first - range.start;
            engine.run_chunk(plan, &mut c, &|f| progress(done + (f * len as f64) as u64))?;
            out.extend(engine.outcomes(plan, &c)?);
            progress(done + len);
        }
        return Ok(out);
    };
    run_recorded(&engine, plan, &range, &starts, &setups_of, progress, sink)
}

/// Every chunk resident at once, advanced one block of samples at a time (dispatches of up to
/// [`Kernels::block`] steps, each writing the rows of the sample steps it flies), the block's
/// rows ([`device_row`]) copied to one of two staging buffers and read back, in the raw
/// layout and in the CPU engine's blocks, while the device runs the next.
fn run_recorded(
    engine: &Kernels<&GpuContext>,
    plan: &Plan,
    range: &core::ops::Range<u64>,
    starts: &[u64],
    setups_of: &dyn Fn(u64) -> Result<Vec<DroneSetup>>,
    progress: &(dyn Fn(u64) + Sync),
    sink: &mut crate::mc::record::Sink,
) -> Result<Vec<DroneOutcome>> {
    let r = plan
        .record
        .as_ref()
        .expect("sink only with a recording plan");
    let raw = crate::mc::record::raw_width(plan.model);
    // The kernel's rows hold the values the writer reads (and the environment's rest).
    let row = device_row(plan);
    let dw = row.len();
    let mut chunks = Vec::with_capacity(starts.len());
    let mut recorded = 0usize;
    let mut loaded = Vec::new();
    for &first in starts {
        let setups = setups_of(first)?;
        let mut j = 0u32;
        let index: Vec<u32> = setups
            .iter()
            .map(|d| {
                if plan.is_recorded(d.index) {
                    j += 1;
                    j - 1
                } else {
                    REC_NONE
                }
            })
            .collect();
        recorded += j as usize;
        loaded.push((setups, index, j as usize));
    }
    let binding = engine.ctx.limits.max_storage_buffer_binding_size as usize;
    let widest = loaded.iter().map(|l| l.2).max().unwrap_or(0).max(1);
    // The writer gets the blocks the CPU engine hands over (`block_bytes` of raw values, so the
    // same row groups and the same memory bound); the device runs `per_block` samples between
    // two read-backs, a whole number of those when the binding allows: `block_bytes` of its
    // own rows, which hold only what the writer reads (fewer dispatches, each of which costs
    // a CPU adapter every drone's loads and stores).
    let host_block = crate::mc::record::samples_per_block(plan, recorded);
    let bound = (binding / (widest * dw * 4)).max(1) as u32;
    let device = crate::mc::record::samples_per_block_of(plan, recorded, dw).min(bound);
    let per_block = if device >= host_block {
        device / host_block * host_block
    } else {
        device
    };
    let host_block = host_block.min(per_block);
    for (setups, index, _) in loaded {
        chunks.push(engine.load(plan, setups, &index, per_block)?);
    }
    let offsets: Vec<usize> = chunks
        .iter()
        .scan(0, |o, c| {
            let at = *o;
            *o += c.rec_count;
            Some(at)
        })
        .collect();
    let n = range.end - range.start;
    // (first sample, samples, staging index, map receivers, last submission) of the block in
    // flight.
    type Pending = (
        u32,
        u32,
        usize,
        Vec<MapReceiver>,
        Option<wgpu::SubmissionIndex>,
    );
    let mut pending: Option<Pending> = None;
    let mut spare = None;
    let mut drain = |p: Pending, chunks: &[Chunk]| -> Result<()> {
        let (first, samples, k, rxs, idx) = p;
        // Waits for this block only; the next one is already queued behind it.
        if let Some(idx) = idx {
            engine.ctx.wait(idx)?;
        }
        // Every chunk's staging buffer mapped for the whole block.
        let mut views = Vec::with_capacity(chunks.len());
        for ((c, rx), &off) in chunks.iter().zip(&rxs).zip(&offsets) {
            if c.rec_count == 0 {
                continue;
            }
            mapped(rx)?;
            let view = c.rec_staging[k]
                .get_mapped_range(..)
                .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
            views.push((view, c.rec_count, off));
        }
        engine.ctx.take_errors()?;
        let mut p0 = 0u32;
        while p0 < samples {
            let ps = host_block.min(samples - p0);
            let mut data =
                crate::mc::record::block_buffer(spare.take(), recorded * ps as usize * raw);
            for (view, rc, off) in &views {
                let (rc, off) = (*rc, *off);
                let v: &[f32] = bytemuck::cast_slice(view);
                // The chunk's drones are one run of each (sample, value) row of the block:
                // value `d` of the kernel's row is raw value `row[d]`.
                data.par_chunks_mut(raw * recorded)
                    .zip(v.par_chunks(dw * rc).skip(p0 as usize))
                    .take(ps as usize)
                    .for_each(|(out, src)| {
                        for (&f, src) in row.iter().zip(src.chunks_exact(rc)) {
                            out[f * recorded + off..][..rc].copy_from_slice(src);
                        }
                    });
            }
            spare = sink(crate::mc::record::RawBlock {
                first: first + p0,
                samples: ps,
                data,
            })?;
            p0 += ps;
        }
        drop(views);
        for c in chunks.iter().filter(|c| c.rec_count > 0) {
            c.rec_staging[k].unmap();
        }
        Ok(())
    };
    let mut first = 0u32;
    let mut k = 0usize;
    while first < r.samples {
        let samples = per_block.min(r.samples - first);
        let mut rxs = Vec::with_capacity(chunks.len());
        let mut idx = None;
        for c in chunks.iter_mut() {
            let block = engine.block(plan, c.setups.len());
            // Dispatches of up to `block` steps across the block's samples, each writing the
            // rows of the sample steps it flies: on a CPU adapter every dispatch pays each
            // drone's loads, stores and set-up (one per sample cost lavapipe 4x the
            // unrecorded run at every 10th step).
            let (b0, b1) = (r.step_of(first), r.step_of(first + samples));
            let mut s = b0;
            while s < b1 {
                let e = s.saturating_add(block).min(b1);
                let last = e == b1 && c.rec_count > 0;
                // Samples fall on multiples of `every` (`RecordPlan::step_of`).
                let slot = s.div_ceil(r.every) - first;
                let copy = RecCopy {
                    staging: k,
                    samples,
                    width: row.len(),
                };
                idx = Some(engine.dispatch(c, s, e, slot, last.then_some(copy)));
                s = e;
            }
            if c.rec_count > 0 {
                rxs.push(map_read(&c.rec_staging[k]));
            } else {
                let (tx, rx) = std::sync::mpsc::channel();
                let _ = tx.send(Ok(()));
                rxs.push(rx);
            }
        }
        if let Some(p) = pending.take() {
            drain(p, &chunks)?;
        }
        let until = r.step_of(first + samples);
        progress((n as f64 * until as f64 / plan.steps.max(1) as f64) as u64);
        pending = Some((first, samples, k, rxs, idx));
        first += samples;
        k ^= 1;
    }
    if let Some(p) = pending.take() {
        drain(p, &chunks)?;
    }
    let mut out = Vec::with_capacity(n as usize);
    for c in &chunks {
        out.extend(engine.outcomes(plan, c)?);
    }
    Ok(out)
}

/// Simulates drones `range` (global indices) on the GPU, in index order; with `sink`, hands
/// the recorded rows over block by block.
pub fn run(
    ctx: &GpuContext,
    plan: &Plan,
    range: core::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    sink: Option<&mut crate::mc::record::Sink>,
) -> Result<Vec<DroneOutcome>> {
    run_chunked(ctx, plan, range, None, progress, sink)
}
