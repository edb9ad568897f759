//! The resident engine of the stepping API ([`resident`]): every chunk held on the device
//! between calls, and the reset scatter kernel (`mc_reset.wgsl`).

use super::GpuContext;
use super::chunk::{Chunk, chunk_capacity, host_columns, map_read, mapped};
use super::kernel::Kernels;
use super::layout::{
    DYN_COLUMNS, FAULT_COLUMNS, FLAG_COLUMNS, FLAG_EVENT_STEP, FLAG_ORIGIN, FLAG_STATUS,
    PARAM_COLUMNS, REC_NONE,
};
use super::shaders::{self, WORKGROUP_SIZE};
use crate::error::{Error, Result};
use crate::mc::{ActionKind, DroneOutcome, DroneSetup, Plan, Status};
use bytemuck::{Pod, Zeroable};
use rayon::prelude::*;
use std::num::NonZeroU64;

/// Binding numbers of mc_reset.wgsl.
pub const RESET_BINDINGS: [(&str, u32); 6] = [
    ("r", 0),
    ("state", 1),
    ("params", 2),
    ("flags", 3),
    ("faults", 4),
    ("rows", 5),
];

/// Per-dispatch constants of mc_reset.wgsl; field for field `ResetUniforms` there.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct ResetUniforms {
    /// Drones to reset.
    pub count: u32,
    /// Column stride of the chunk's buffers.
    pub stride: u32,
    /// Columns of `state`.
    pub state_cols: u32,
    /// Columns of `params`.
    pub param_cols: u32,
    /// Columns of `flags`.
    pub flag_cols: u32,
    /// Columns of `faults`.
    pub fault_cols: u32,
    /// Workgroups along x.
    pub groups_x: u32,
    /// Padding.
    pub _pad: u32,
}

/// Name and byte offset of every field of [`ResetUniforms`], in order (checked against the
/// WGSL struct by a naga test).
pub const RESET_UNIFORMS_FIELDS: [(&str, usize); 8] = [
    ("count", core::mem::offset_of!(ResetUniforms, count)),
    ("stride", core::mem::offset_of!(ResetUniforms, stride)),
    (
        "state_cols",
        core::mem::offset_of!(ResetUniforms, state_cols),
    ),
    (
        "param_cols",
        core::mem::offset_of!(ResetUniforms, param_cols),
    ),
    ("flag_cols", core::mem::offset_of!(ResetUniforms, flag_cols)),
    (
        "fault_cols",
        core::mem::offset_of!(ResetUniforms, fault_cols),
    ),
    ("groups_x", core::mem::offset_of!(ResetUniforms, groups_x)),
    ("_pad", core::mem::offset_of!(ResetUniforms, _pad)),
];

const _: () = assert!(size_of::<ResetUniforms>() == 32, "ResetUniforms size");

const MC_RESET: &str = include_str!("../../../shaders/mc_reset.wgsl");

/// The complete WGSL module of the reset scatter kernel (entry point `mc_reset`).
pub fn reset_shader_source() -> String {
    let mut s = shaders::prelude();
    s.push('\n');
    s.push_str(MC_RESET);
    s
}

/// The GPU engine held between calls of the stepping API: every chunk resident on the device,
/// one dispatch per control period and chunk, the model state and flags read back once per
/// call; resets scattered on the device by `mc_reset.wgsl`.
struct Resident {
    plan: Plan,
    acts: ActionKind,
    engine: Kernels<std::sync::Arc<GpuContext>>,
    chunks: Vec<Chunk>,
    /// Batch index of each chunk's first drone.
    starts: Vec<usize>,
    /// Read-back buffer of each chunk: model state columns, then the flags.
    staging: Vec<wgpu::Buffer>,
    reset_pipeline: wgpu::ComputePipeline,
    reset_bgl: wgpu::BindGroupLayout,
    /// Global step (the group clock every drone's episode origin is measured on).
    clock: u32,
}

impl Resident {
    fn read_back(&mut self, out: &mut crate::mc::SimBuffers) -> Result<()> {
        let ctx = &self.engine.ctx;
        let nd = self.plan.model.state_dim();
        let mut rxs = Vec::with_capacity(self.chunks.len());
        let mut last = None;
        for (c, st) in self.chunks.iter().zip(&self.staging) {
            let n = c.setups.len() as u64;
            let state_bytes = nd as u64 * n * 4;
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("quadbatch:sim_readback"),
                });
            // Columns 0..nd of the SoA state are one contiguous run.
            enc.copy_buffer_to_buffer(&c.state, 0, st, 0, state_bytes);
            enc.copy_buffer_to_buffer(&c.flags, 0, st, state_bytes, FLAG_COLUMNS as u64 * n * 4);
            last = Some(ctx.queue.submit([enc.finish()]));
            rxs.push(map_read(st));
        }
        if let Some(idx) = last {
            ctx.wait(idx)?;
        }
        let now = self.clock;
        for ((c, st), (rx, &b)) in self
            .chunks
            .iter()
            .zip(&self.staging)
            .zip(rxs.iter().zip(&self.starts))
        {
            mapped(rx)?;
            let n = c.setups.len();
            {
                let view = st
                    .get_mapped_range(..)
                    .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
                let words: &[u32] = bytemuck::cast_slice(&view);
                let (x, fl) = words.split_at(nd * n);
                out.state[b * nd..(b + n) * nd]
                    .par_chunks_mut(nd)
                    .enumerate()
                    .for_each(|(i, row)| {
                        for (k, v) in row.iter_mut().enumerate() {
                            *v = f32::from_bits(x[k * n + i]);
                        }
                    });
                for i in 0..n {
                    let (code, origin) = (fl[FLAG_STATUS * n + i], fl[FLAG_ORIGIN * n + i]);
                    out.status[b + i] = code;
                    out.steps[b + i] = if code == Status::Active.code() {
                        now - origin
                    } else {
                        fl[FLAG_EVENT_STEP * n + i]
                    };
                }
            }
            st.unmap();
        }
        ctx.take_errors()
    }
}

impl crate::mc::SimCore for Resident {
    fn step(&mut self, actions: &[f32], out: &mut crate::mc::SimBuffers) -> Result<()> {
        let per = self.plan.per;
        let s0 = self.clock;
        let s1 = s0
            .checked_add(per)
            .ok_or_else(|| Error::invalid("step", s0, "the batch has flown 2^32 physics steps"))?;
        let w = crate::mc::ACTION_WIDTH;
        let mut last = None;
        for (c, &b) in self.chunks.iter_mut().zip(&self.starts) {
            let n = c.setups.len();
            if self.acts != ActionKind::Builtin {
                self.engine.ctx.queue.write_buffer(
                    &c.actions,
                    0,
                    bytemuck::cast_slice(&actions[b * w..(b + n) * w]),
                );
            }
            let block = self.engine.block(&self.plan, n);
            let mut s = s0;
            while s < s1 {
                let e = s.saturating_add(block).min(s1);
                last = Some(self.engine.dispatch(c, s, e, REC_NONE, None));
                s = e;
            }
            c.clock = Some(s1);
        }
        if let Some(idx) = last {
            self.engine.ctx.wait(idx)?;
        }
        self.clock = s1;
        self.read_back(out)
    }

    fn reset(
        &mut self,
        drones: &[(usize, DroneSetup)],
        out: &mut crate::mc::SimBuffers,
    ) -> Result<()> {
        use wgpu::util::DeviceExt;
        let ctx = self.engine.ctx.clone();
        let plan = &self.plan;
        let nd = plan.model.state_dim();
        let (sc, pc, fc, qc) = (nd + DYN_COLUMNS, PARAM_COLUMNS, FLAG_COLUMNS, FAULT_COLUMNS);
        let width = 1 + sc + pc + fc + qc;
        let mut last = None;
        for (k, c) in self.chunks.iter_mut().enumerate() {
            let b = self.starts[k];
            let n = c.setups.len();
            let mut rows: Vec<u32> = Vec::new();
            for (i, d) in drones.iter().filter(|(i, _)| (b..b + n).contains(i)) {
                let mut d = d.clone();
                for f in [&mut d.failure, &mut d.loss, &mut d.stuck] {
                    if f.step != crate::mc::NEVER {
                        f.step = f.step.saturating_add(self.clock).min(crate::mc::NEVER - 1);
                    }
                }
                if d.detection_step != crate::mc::NEVER {
                    d.detection_step = d
                        .detection_step
                        .saturating_add(self.clock)
                        .min(crate::mc::NEVER - 1);
                }
                let h = host_columns(plan, std::slice::from_ref(&d), &[REC_NONE]);
                rows.push((i - b) as u32);
                rows.extend(h.state.iter().map(|v| v.to_bits()));
                rows.extend(h.params.iter().map(|v| v.to_bits()));
                let mut fl = h.flags.clone();
                fl[FLAG_ORIGIN] = self.clock;
                rows.extend(fl);
                rows.extend(h.faults.iter().copied());
                for (o, v) in out.state[i * nd..(i + 1) * nd].iter_mut().zip(&h.state) {
                    *o = *v;
                }
                out.status[*i] = Status::Active.code();
                out.steps[*i] = 0;
                c.setups[i - b] = d;
            }
            if rows.is_empty() {
                continue;
            }
            let count = (rows.len() / width) as u32;
            let limit = ctx.limits.max_compute_workgroups_per_dimension;
            let wg = count.div_ceil(WORKGROUP_SIZE);
            let gx = wg.min(limit);
            let u = ResetUniforms {
                count,
                stride: n as u32,
                state_cols: sc as u32,
                param_cols: pc as u32,
                flag_cols: fc as u32,
                fault_cols: qc as u32,
                groups_x: gx,
                _pad: 0,
            };
            let dev = &ctx.device;
            let ubuf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("quadbatch:mc_reset_uniforms"),
                contents: bytemuck::bytes_of(&u),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let rbuf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("quadbatch:mc_reset_rows"),
                contents: bytemuck::cast_slice(&rows),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let bg = ctx.bind_buffers(
                "quadbatch:mc_reset_bind_group",
                &self.reset_bgl,
                &RESET_BINDINGS,
                &[&ubuf, &c.state, &c.params, &c.flags, &c.faults, &rbuf],
            );
            let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("quadbatch:mc_reset"),
            });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("quadbatch:mc_reset"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&self.reset_pipeline);
                pass.set_bind_group(0, &bg, &[]);
                pass.dispatch_workgroups(gx, wg.div_ceil(gx), 1);
            }
            last = Some(ctx.queue.submit([enc.finish()]));
        }
        if let Some(idx) = last {
            ctx.wait(idx)?;
        }
        Ok(())
    }

    fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        let mut out = Vec::with_capacity(self.starts.len());
        for c in &self.chunks {
            out.extend(self.engine.outcomes(&self.plan, c)?);
        }
        Ok(out)
    }
}

fn reset_pipeline(ctx: &GpuContext) -> Result<(wgpu::ComputePipeline, wgpu::BindGroupLayout)> {
    let dev = &ctx.device;
    let entries: Vec<wgpu::BindGroupLayoutEntry> = RESET_BINDINGS
        .iter()
        .map(|&(name, binding)| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: if name == "r" {
                    wgpu::BufferBindingType::Uniform
                } else {
                    wgpu::BufferBindingType::Storage {
                        read_only: name == "rows",
                    }
                },
                has_dynamic_offset: false,
                min_binding_size: NonZeroU64::new(if name == "r" {
                    size_of::<ResetUniforms>() as u64
                } else {
                    4
                }),
            },
            count: None,
        })
        .collect();
    let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
    let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("quadbatch:mc_reset_bgl"),
        entries: &entries,
    });
    let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("quadbatch:mc_reset_layout"),
        bind_group_layouts: &[Some(&bgl)],
        immediate_size: 0,
    });
    let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("quadbatch:mc_reset"),
        source: wgpu::ShaderSource::Wgsl(reset_shader_source().into()),
    });
    let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("quadbatch:mc_reset"),
        layout: Some(&layout),
        module: &module,
        entry_point: Some("mc_reset"),
        compilation_options: Default::default(),
        cache: None,
    });
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(Error::Gpu(format!("reset pipeline: {e}")));
    }
    ctx.take_errors()?;
    Ok((pipeline, bgl))
}

/// The GPU engine for the stepping API: the drones `setups` (in order) resident on `ctx`'s
/// device in chunks that fit its limits, commands from `acts`; their initial states written
/// into `out`.
pub(crate) fn resident(
    ctx: std::sync::Arc<GpuContext>,
    plan: &Plan,
    acts: ActionKind,
    setups: Vec<DroneSetup>,
    out: &mut crate::mc::SimBuffers,
) -> Result<Box<dyn crate::mc::SimCore>> {
    let mut plan = plan.clone();
    plan.record = None;
    let (reset_pipeline, reset_bgl) = reset_pipeline(&ctx)?;
    let engine = Kernels::with_actions(ctx.clone(), &plan, false, acts)?;
    let cap = chunk_capacity(&ctx, plan.model);
    if cap == 0 {
        return Err(Error::BatchTooLarge {
            requested: setups.len() as u64,
            reason: "the device cannot bind one drone's columns".into(),
        });
    }
    let nd = plan.model.state_dim();
    let mut chunks = Vec::new();
    let mut starts = Vec::new();
    let mut staging = Vec::new();
    let mut b = 0usize;
    let mut rest = setups;
    while !rest.is_empty() {
        let tail = rest.split_off(cap.min(rest.len()));
        let part = std::mem::replace(&mut rest, tail);
        let n = part.len();
        for (i, d) in part.iter().enumerate() {
            let x = d.initial_state(plan.model);
            for (o, v) in out.state[(b + i) * nd..(b + i + 1) * nd].iter_mut().zip(&x) {
                *o = *v as f32;
            }
        }
        let none = vec![REC_NONE; n];
        chunks.push(engine.load(&plan, part, &none, 0)?);
        staging.push(ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:sim_staging"),
            size: ((nd + FLAG_COLUMNS) * n * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        }));
        starts.push(b);
        b += n;
    }
    for c in chunks.iter_mut() {
        c.clock = Some(0);
    }
    Ok(Box::new(Resident {
        plan,
        acts,
        engine,
        chunks,
        starts,
        staging,
        reset_pipeline,
        reset_bgl,
        clock: 0,
    }))
}
