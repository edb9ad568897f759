//! The plain plan (held inputs, still air) on the Monte Carlo kernel: its pipelines
//! ([`HeldEntry`]), the upload of a batch's columns and their read-back.

use super::GpuContext;
use super::chunk::{Chunk, mapped};
use super::kernel::Kernels;
use super::layout::{FLAG_EVENT_STEP, FLAG_STATUS, McUniforms};
use crate::control::twin::CtrlUniforms;
use crate::error::{Error, Result};
use crate::laws::LawKernel;
use crate::model::ModelKind;
use bytemuck::Zeroable;

/// The law the plain plan's kernel (and [`shader_source`]) is assembled with: the module needs
/// one, `HELD` never calls it. The PID's, whose uniform block also sizes the plain plan's bind
/// group layout.
pub(crate) fn held_law() -> LawKernel {
    crate::laws::kernels()
        .into_iter()
        .find(|k| k.name == "pid")
        .expect("the pid law is registered")
}

/// Which entry point of the plain plan's kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum HeldEntry {
    /// `mc_step` with `HELD`: steps of the integrator.
    Step(crate::integrator::Integrator),
    /// `mc_derivatives`: the state columns overwritten with `xdot`.
    Derivatives,
}

impl Chunk {
    /// The plain plan's step [s] and pitch guard [rad] for the next dispatches.
    pub(crate) fn set_held_step(&mut self, dt: f32, pitch_limit: f32) {
        self.u.dt = dt;
        self.u.pitch_limit = pitch_limit;
    }
}

impl<C: std::ops::Deref<Target = GpuContext>> Kernels<C> {
    /// The plain plan's kernel ([`HeldEntry`]) of `model` with `integrator`, on bind group
    /// layout `bgl` (the one of [`bind_group_layout`], so that one resident batch serves every
    /// integrator).
    pub(crate) fn held(
        ctx: C,
        bgl: wgpu::BindGroupLayout,
        model: ModelKind,
        entry: HeldEntry,
    ) -> Result<Self> {
        let (name, integrator) = match entry {
            HeldEntry::Step(i) => ("mc_step", i),
            HeldEntry::Derivatives => ("mc_derivatives", crate::integrator::Integrator::Rk4),
        };
        let constants = [("INTEGRATOR", integrator.code() as f64), ("HELD", 1.0)];
        let law = held_law();
        let ctrl = vec![0u8; size_of::<CtrlUniforms>() + law.uniforms_size];
        Self::build(ctx, bgl, model, &law, name, &constants, &ctrl)
    }

    /// Uploads `n` drones of the plain plan: `state` and `params` the model's own columns (SoA,
    /// stride `n`), `input` drone-major (4 per drone: the `actions` binding), `status` and
    /// `event` codes; the steps are of `dt` [s] with the pitch guard `pitch_limit` [rad].
    /// `max_groups_x` caps the workgroups along x of its dispatches below the device limit.
    #[allow(
        clippy::too_many_arguments,
        reason = "the plain plan's columns and constants"
    )]
    pub(crate) fn load_held(
        &self,
        n: usize,
        state: &[f32],
        params: &[f32],
        input: &[f32],
        status: &[u32],
        event: &[u32],
        dt: f32,
        pitch_limit: f32,
        max_groups_x: Option<u32>,
    ) -> Result<Chunk> {
        // Status then event step: columns FLAG_STATUS and FLAG_EVENT_STEP, the only flags the
        // plain plan reads.
        const _: () = assert!(
            FLAG_STATUS == 0 && FLAG_EVENT_STEP == 1,
            "the plain plan uploads status then event step"
        );
        let flags: Vec<u32> = status.iter().chain(event).copied().collect();
        let mut u = McUniforms::zeroed();
        u.dt = dt;
        u.pitch_limit = pitch_limit;
        self.chunk_from(
            n,
            [
                bytemuck::cast_slice(state),
                bytemuck::cast_slice(params),
                bytemuck::cast_slice(&flags),
                // Not read by the plain plan; bound for the layout.
                bytemuck::cast_slice(&[0u32]),
            ],
            Some(bytemuck::cast_slice(input)),
            (4, false, 0),
            u,
            Vec::new(),
            max_groups_x,
        )
    }

    /// Copies the first `nd` state columns and the status and event columns of the `n` drones
    /// of `c` back through a staging buffer of at most `round` bytes (several rounds for a
    /// larger chunk, so that device memory stays close to the chunk's own).
    pub(crate) fn read_held(
        &self,
        c: &Chunk,
        n: usize,
        nd: usize,
        round: usize,
    ) -> Result<(Vec<f32>, Vec<u32>, Vec<u32>)> {
        let dev = &self.ctx.device;
        let sb = n * nd * 4;
        let wb = n * 4;
        // The three columns as one virtual byte range: [state | status | event].
        let parts = [(&c.state, 0, 0, sb), (&c.flags, 0, sb, 2 * wb)];
        let total = sb + 2 * wb;
        let round = round.clamp(4, total.max(4)) / 4 * 4;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let staging = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("quadbatch:mc_held_staging"),
            size: round as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::BatchTooLarge {
                requested: n as u64,
                reason: format!("device allocation failed: {e}"),
            });
        }
        let mut bytes = Vec::with_capacity(total);
        let mut start = 0;
        while start < total {
            let len = round.min(total - start);
            let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("quadbatch:mc_held_readback"),
            });
            for &(buf, from, at, size) in &parts {
                let lo = at.max(start);
                let hi = (at + size).min(start + len);
                if lo < hi {
                    enc.copy_buffer_to_buffer(
                        buf,
                        (from + lo - at) as u64,
                        &staging,
                        (lo - start) as u64,
                        (hi - lo) as u64,
                    );
                }
            }
            let idx = self.ctx.queue.submit([enc.finish()]);
            let (tx, rx) = std::sync::mpsc::channel();
            staging.map_async(wgpu::MapMode::Read, 0..len as u64, move |r| {
                let _ = tx.send(r);
            });
            self.ctx.wait(idx)?;
            mapped(&rx)?;
            {
                let view = staging
                    .get_mapped_range(0..len as u64)
                    .map_err(|e| Error::Gpu(format!("get_mapped_range: {e}")))?;
                bytes.extend_from_slice(&view);
            }
            staging.unmap();
            start += len;
        }
        self.ctx.take_errors()?;
        Ok((
            bytemuck::allocation::pod_collect_to_vec(&bytes[..sb]),
            bytemuck::allocation::pod_collect_to_vec(&bytes[sb..sb + wb]),
            bytemuck::allocation::pod_collect_to_vec(&bytes[sb + wb..]),
        ))
    }

    /// Steps per dispatch of the plain plan for a chunk of `n` drones (the bound of studies).
    pub(crate) fn held_block(&self, n: usize) -> u32 {
        (self.dispatch_steps / n.max(1) as u64).clamp(1, u32::MAX as u64) as u32
    }
}

/// Drones of `model` one chunk of the plain plan holds on this device: every buffer (the
/// model's state and parameter columns, one input of 4 per drone) within
/// `max_storage_buffer_binding_size` and `max_buffer_size`.
pub(crate) fn held_capacity(ctx: &GpuContext, model: ModelKind) -> usize {
    let l = &ctx.limits;
    let limit = l.max_storage_buffer_binding_size.min(l.max_buffer_size);
    let widest = model
        .state_dim()
        .max(model.param_dim())
        .max(crate::mc::ACTION_WIDTH) as u64
        * 4;
    (limit / widest).min(u32::MAX as u64) as usize
}
