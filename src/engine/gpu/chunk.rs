//! One chunk of drones on the device: its host columns, the allocation of its buffers with
//! the out-of-memory check, the capacity of a chunk, upload and the read-back of outcomes.

use super::GpuContext;
use super::kernel::{Kernels, device_row};
use super::layout::{
    DYN_COLUMNS, DYN_MAX_E2, DYN_MIN_COS, DYN_P_REF, DYN_SUM_SQ, FAULT_COLUMNS, FAULT_DETECT_STEP,
    FAULT_FAIL_ROTOR, FAULT_FAIL_STEP, FAULT_GUST_KEY, FAULT_IMPULSE_KEY, FAULT_LOSS_ROTOR,
    FAULT_LOSS_STEP, FAULT_REC_INDEX, FAULT_STUCK_ROTOR, FAULT_STUCK_STEP, FLAG_COLUMNS,
    FLAG_EVENT_STEP, FLAG_ORIGIN, FLAG_STATUS, MC_BINDINGS, McUniforms, PARAM_COLUMNS,
    PARAM_GUST_B, PARAM_GUST_SIGMA, PARAM_KQ, PARAM_KT, PARAM_LOSS, REC_NONE, uniforms,
};
use super::shaders::WORKGROUP_SIZE;
use crate::engine::cpu::McTwin;
use crate::error::{Error, Result};
use crate::mc::{DroneOutcome, DroneSetup, Plan, Status};
use crate::model::{ModelKind, with_model};

/// Drones per chunk the device can hold for `model`.
pub fn chunk_capacity(ctx: &GpuContext, model: ModelKind) -> usize {
    let widest = (model.state_dim() + DYN_COLUMNS).max(PARAM_COLUMNS) as u64 * 4;
    let binding = ctx.limits.max_storage_buffer_binding_size;
    let buffer = ctx.limits.max_buffer_size;
    // The staging buffer holds the state and flag columns together.
    let staging = (model.state_dim() + DYN_COLUMNS + FLAG_COLUMNS) as u64 * 4;
    (binding / widest)
        .min(buffer / staging)
        .min(u32::MAX as u64) as usize
}

fn initial_cos_tilt(model: ModelKind, x: &[f32]) -> f32 {
    with_model!(model, |N, M| M::cos_tilt::<f32>(&core::array::from_fn(
        |c| x[c]
    )))
}

pub(super) struct Host {
    pub(super) state: Vec<f32>,
    pub(super) params: Vec<f32>,
    pub(super) flags: Vec<u32>,
    pub(super) faults: Vec<u32>,
}

pub(super) fn host_columns(plan: &Plan, setups: &[DroneSetup], rec_index: &[u32]) -> Host {
    let n = setups.len();
    let nd = plan.model.state_dim();
    let mut h = Host {
        state: vec![0.0; n * (nd + DYN_COLUMNS)],
        params: vec![0.0; n * PARAM_COLUMNS],
        flags: vec![0; n * FLAG_COLUMNS],
        faults: vec![0; n * FAULT_COLUMNS],
    };
    for (i, d) in setups.iter().enumerate() {
        let x: Vec<f32> = d
            .initial_state(plan.model)
            .iter()
            .map(|&v| v as f32)
            .collect();
        for (c, &v) in x.iter().enumerate() {
            h.state[c * n + i] = v;
        }
        // The setpoint starts at the initial position, NED (model A layout) for every model.
        for (k, &v) in d.initial.iter().take(3).enumerate() {
            h.state[(nd + DYN_P_REF + k) * n + i] = v as f32;
        }
        h.state[(nd + DYN_MIN_COS) * n + i] = initial_cos_tilt(plan.model, &x);
        let p = (plan.model.description().params.from_a)(&d.params);
        for (c, &v) in p.iter().enumerate() {
            h.params[c * n + i] = v as f32;
        }
        for r in 0..4 {
            h.params[(PARAM_KT + r) * n + i] = d.kt[r] as f32;
            h.params[(PARAM_KQ + r) * n + i] = d.kq[r] as f32;
        }
        h.params[PARAM_LOSS * n + i] = d.loss.fraction as f32;
        if let Some(gp) = plan.gust {
            // Rounded once from f64, as the CPU twin's lanes are.
            let (b, sigma) = gp.gains(d.gust_intensity);
            h.params[PARAM_GUST_B * n + i] = b as f32;
            h.params[PARAM_GUST_SIGMA * n + i] = sigma as f32;
        }
        let f = [
            (FAULT_FAIL_ROTOR, d.failure.rotor),
            (FAULT_FAIL_STEP, d.failure.step),
            (FAULT_LOSS_ROTOR, d.loss.rotor),
            (FAULT_LOSS_STEP, d.loss.step),
            (FAULT_STUCK_ROTOR, d.stuck.rotor),
            (FAULT_STUCK_STEP, d.stuck.step),
            (FAULT_GUST_KEY, d.gust_key),
            (FAULT_IMPULSE_KEY, d.impulse_key),
            (FAULT_REC_INDEX, rec_index[i]),
            (FAULT_DETECT_STEP, d.detection_step),
        ];
        for (c, v) in f {
            h.faults[c * n + i] = v;
        }
    }
    h
}

/// The copy of a recorded block to a staging buffer at the end of its last dispatch.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RecCopy {
    /// Staging buffer.
    pub staging: usize,
    /// Samples in the block.
    pub samples: u32,
    /// Values per row ([`device_row`]).
    pub width: usize,
}

/// One chunk of drones resident on the device.
pub(crate) struct Chunk {
    pub(super) setups: Vec<DroneSetup>,
    pub(super) state: wgpu::Buffer,
    pub(super) params: wgpu::Buffer,
    pub(super) flags: wgpu::Buffer,
    pub(super) faults: wgpu::Buffer,
    pub(super) actions: wgpu::Buffer,
    pub(super) rec: wgpu::Buffer,
    pub(super) ubuf: wgpu::Buffer,
    pub(super) bind_group: wgpu::BindGroup,
    pub(super) u: McUniforms,
    pub(super) groups: (u32, u32),
    /// Recorded drones in the chunk.
    pub(super) rec_count: usize,
    /// Read-back buffers of the recording, used in turn.
    pub(super) rec_staging: Vec<wgpu::Buffer>,
    /// The stepping API's current step (`None` in a study).
    pub(super) clock: Option<u32>,
}

/// Where a `map_async` callback reports.
pub(super) type MapReceiver =
    std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>;

pub(super) fn map_read(buf: &wgpu::Buffer) -> MapReceiver {
    let (tx, rx) = std::sync::mpsc::channel();
    buf.map_async(wgpu::MapMode::Read, .., move |r| {
        let _ = tx.send(r);
    });
    rx
}

pub(super) fn mapped(rx: &MapReceiver) -> Result<()> {
    rx.recv()
        .map_err(|_| Error::Gpu("map_async callback never ran".into()))?
        .map_err(|e| Error::Gpu(format!("map_async: {e}")))
}

impl<C: std::ops::Deref<Target = GpuContext>> Kernels<C> {
    /// Uploads a chunk; `rec_index[i]` is drone `i`'s row in the recording, `rec_slots` the
    /// samples its recording buffer holds (0 without recording).
    pub(super) fn load(
        &self,
        plan: &Plan,
        setups: Vec<DroneSetup>,
        rec_index: &[u32],
        rec_slots: u32,
    ) -> Result<Chunk> {
        let n = setups.len();
        let host = host_columns(plan, &setups, rec_index);
        let rec_count = rec_index.iter().filter(|&&j| j != REC_NONE).count();
        let rec_bytes = (rec_slots as usize * device_row(plan).len() * rec_count * 4).max(4) as u64;
        let mut u = uniforms(plan);
        u.rec_count = rec_count as u32;
        self.chunk_from(
            n,
            [
                bytemuck::cast_slice(&host.state),
                bytemuck::cast_slice(&host.params),
                bytemuck::cast_slice(&host.flags),
                bytemuck::cast_slice(&host.faults),
            ],
            None,
            (rec_bytes, rec_slots > 0, rec_count),
            u,
            setups,
            None,
        )
    }

    /// A chunk of `n` drones from the bytes of its `state`, `params`, `flags` and `faults`
    /// buffers, `actions` (or a zeroed buffer of one action per drone), a recording buffer of
    /// `rec.0` bytes (`rec.1`: with two staging buffers; `rec.2` drones recorded), uniforms
    /// `u`; one implementation of the device allocation and its out-of-memory check.
    #[allow(clippy::too_many_arguments, reason = "one chunk's buffers")]
    pub(super) fn chunk_from(
        &self,
        n: usize,
        [state, params, flags, faults]: [&[u8]; 4],
        actions: Option<&[u8]>,
        (rec_bytes, rec_staged, rec_count): (u64, bool, usize),
        mut u: McUniforms,
        setups: Vec<DroneSetup>,
        max_groups_x: Option<u32>,
    ) -> Result<Chunk> {
        use wgpu::util::DeviceExt;
        let dev = &self.ctx.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let storage = |label: &str, bytes: &[u8], extra: wgpu::BufferUsages| {
            dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage: wgpu::BufferUsages::STORAGE | extra,
            })
        };
        let src = wgpu::BufferUsages::COPY_SRC;
        let state = storage("quadbatch:mc_state", state, src);
        let params = storage("quadbatch:mc_params", params, wgpu::BufferUsages::empty());
        let flags = storage("quadbatch:mc_flags", flags, src);
        let faults = storage("quadbatch:mc_faults", faults, wgpu::BufferUsages::empty());
        // One action per drone (the stepping API writes them before each dispatch; the plain
        // plan's inputs).
        let actions = match actions {
            Some(a) => storage("quadbatch:mc_actions", a, wgpu::BufferUsages::COPY_DST),
            None => dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("quadbatch:mc_actions"),
                size: (n * crate::mc::ACTION_WIDTH * 4).max(16) as u64,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
        };
        let rec = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_rec"),
            size: rec_bytes,
            usage: wgpu::BufferUsages::STORAGE | src,
            mapped_at_creation: false,
        });
        let rec_staging = if rec_staged {
            (0..2)
                .map(|_| {
                    dev.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("quadbatch:mc_rec_staging"),
                        size: rec_bytes,
                        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    })
                })
                .collect()
        } else {
            Vec::new()
        };
        let ubuf = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_uniforms"),
            size: size_of::<McUniforms>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = self.ctx.bind_buffers(
            "quadbatch:mc_bind_group",
            &self.bgl,
            &MC_BINDINGS,
            &[
                &ubuf, &state, &params, &flags, &faults, &rec, &self.cbuf, &actions,
            ],
        );
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: n as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        u.count = n as u32;
        u.stride = n as u32;
        let device_limit = self.ctx.limits.max_compute_workgroups_per_dimension;
        let limit = max_groups_x.map_or(device_limit, |m| m.clamp(1, device_limit));
        let wg = (n as u32).div_ceil(WORKGROUP_SIZE);
        let gx = wg.min(limit).max(1);
        Ok(Chunk {
            setups,
            state,
            params,
            flags,
            faults,
            actions,
            rec,
            ubuf,
            bind_group,
            u,
            groups: (gx, wg.div_ceil(gx)),
            rec_count,
            rec_staging,
            clock: None,
        })
    }

    /// Reads chunk `c`'s final states and flags back as outcomes.
    pub(super) fn outcomes(&self, plan: &Plan, chunk: &Chunk) -> Result<Vec<DroneOutcome>> {
        let dev = &self.ctx.device;
        let c = chunk;
        let n = c.setups.len();
        let nd = plan.model.state_dim();
        let state_bytes = (n * (nd + DYN_COLUMNS) * 4) as u64;
        let flag_bytes = (n * FLAG_COLUMNS * 4) as u64;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let staging = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_staging"),
            size: state_bytes + flag_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: n as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("quadbatch:mc_readback"),
        });
        enc.copy_buffer_to_buffer(&c.state, 0, &staging, 0, state_bytes);
        enc.copy_buffer_to_buffer(&c.flags, 0, &staging, state_bytes, flag_bytes);
        let idx = self.ctx.queue.submit([enc.finish()]);
        let rx = map_read(&staging);
        self.ctx.wait(idx)?;
        mapped(&rx)?;
        let (st, fl): (Vec<f32>, Vec<u32>) = {
            let view = staging
                .get_mapped_range(..)
                .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
            let sb = state_bytes as usize;
            (
                bytemuck::allocation::pod_collect_to_vec(&view[..sb]),
                bytemuck::allocation::pod_collect_to_vec(&view[sb..]),
            )
        };
        staging.unmap();
        (0..n)
            .map(|i| {
                let code = fl[FLAG_STATUS * n + i];
                let status = Status::from_code(code).ok_or_else(|| {
                    Error::Gpu(format!("kernel returned unknown status code {code}"))
                })?;
                let event_step = match (status, chunk.clock) {
                    // Still flying: at the end of a study, or the steps of its episode so far.
                    (Status::Active, None) => plan.steps,
                    (Status::Active, Some(now)) => now - fl[FLAG_ORIGIN * n + i],
                    _ => fl[FLAG_EVENT_STEP * n + i],
                };
                let c = |k: usize| st[k * n + i];
                Ok(DroneOutcome {
                    index: chunk.setups[i].index,
                    // Still flying (a stepping-API episode so far): a success so far.
                    status: match status {
                        Status::Active => Status::Success,
                        s => s,
                    },
                    event_step,
                    sum_sq_error: c(nd + DYN_SUM_SQ) as f64,
                    max_error: (c(nd + DYN_MAX_E2) as f64).sqrt(),
                    min_cos_tilt: c(nd + DYN_MIN_COS) as f64,
                    state: (0..nd).map(|k| c(k) as f64).collect(),
                })
            })
            .collect()
    }
}
