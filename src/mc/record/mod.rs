//! Trajectory recording: which drones and steps are sampled, the raw rows the engines produce,
//! and the writers of `trajectories.parquet` / `trajectories.npz`, streamed from a thread of
//! their own while the engine simulates the next block.
//!
//! Sample `k` is taken at physics step `s = k every` (time `s dt`), for `s < steps`: the state
//! at the start of step `s`, the motor commands and speeds held over step `s` (after the
//! controller tick and the motor lag of that step), the setpoint of the controller at `s`, and
//! the environment of step `s` (wind plus gust, impulse force and torque, effective rotor
//! factors). A drone with an event keeps its last state, commands, setpoint and environment
//! from then on; its status column says which event. Rows come in the order (sample, drone
//! index). Each file also holds its drones' draws ([`draw_columns`]), so that it alone
//! describes the dynamics of its rows.

use super::Plan;
use crate::engine::Engine;
use crate::error::Result;
use crate::model::ModelKind;
use crate::rng;
use crate::scenario::{FieldGroup, Record, RecordCompression, RecordFormat};
use rayon::prelude::*;

mod npz;
mod parquet;
mod writer;

pub use writer::{DatasetWriter, Finished};

/// zstd level of `trajectories.parquet` unless the scenario gives one: Arrow's default, and
/// zstd's fastest level that still entropy-codes literals (here the floats' sign and exponent
/// bytes, split apart by the byte-stream-split encoding); BENCHMARKS.md has the trade.
pub const DEFAULT_ZSTD_LEVEL: i32 = 1;

/// Raw values per row after the model state: commands (4), speeds (4), setpoint (3), status,
/// then the disturbance and rotors in effect over the step: wind plus gust (3), impulse force
/// (3) and torque (3), thrust factors (4), torque factors (4).
pub const RAW_EXTRA: usize = 29;
/// Offset of the motor commands after the state in a raw row.
pub const RAW_CMD: usize = 0;
/// Offset of the motor speeds.
pub const RAW_ACT: usize = 4;
/// Offset of the setpoint (NED) [m].
pub const RAW_SETPOINT: usize = 8;
/// Offset of the status code (as f32).
pub const RAW_STATUS: usize = 11;
/// Offset of the air velocity disturbance, wind plus gust [m/s] (NED).
pub const RAW_WIND: usize = 12;
/// Offset of the impulse force [N] (the model's inertial frame).
pub const RAW_FORCE: usize = 15;
/// Offset of the impulse torque [N m] (the model's body frame).
pub const RAW_TORQUE: usize = 18;
/// Offset of the effective thrust factors [1].
pub const RAW_KT: usize = 21;
/// Offset of the effective torque factors [1].
pub const RAW_KQ: usize = 25;
/// The field groups of the raw values after the state other than the status, in
/// [`RecordPlan::reads_extras`] order, each with its offset and count.
pub const RAW_GROUPS: [(FieldGroup, usize, usize); 6] = [
    (FieldGroup::MotorCommands, RAW_CMD, 4),
    (FieldGroup::MotorSpeeds, RAW_ACT, 4),
    (FieldGroup::Setpoint, RAW_SETPOINT, 3),
    (FieldGroup::Wind, RAW_WIND, 3),
    (FieldGroup::Impulse, RAW_FORCE, 6),
    (FieldGroup::RotorFactors, RAW_KT, 8),
];

/// Raw values per row for `model`.
pub const fn raw_width(model: ModelKind) -> usize {
    model.state_dim() + RAW_EXTRA
}

/// Bytes of raw values per block the engines hand over by default; a block holds at least one
/// sample of every recorded drone.
pub const BLOCK_BYTES: usize = 32 << 20;

/// Stream of the counter RNG that picks the recorded drones.
const STREAM_RECORD: u32 = 106;

/// File names.
pub const PARQUET: &str = "trajectories.parquet";
/// Dense arrays.
pub const NPZ: &str = "trajectories.npz";

/// A `[record]` section compiled for the engines.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordPlan {
    /// Physics steps between samples.
    pub every: u32,
    /// Fraction of the drones recorded.
    pub fraction: f64,
    /// File format.
    pub format: RecordFormat,
    /// Field groups, in column order, without repeats.
    pub fields: Vec<FieldGroup>,
    /// Parquet compression.
    pub compression: RecordCompression,
    /// zstd level (with [`RecordCompression::Zstd`]).
    pub zstd_level: i32,
    /// Bytes of raw values per block ([`BLOCK_BYTES`]); smaller blocks, less memory, more
    /// dispatches and row groups.
    pub block_bytes: usize,
    /// Samples per drone: `ceil(steps / every)`.
    pub samples: u32,
    /// Physics steps of the run.
    pub steps: u32,
}

impl RecordPlan {
    /// Compiles `r` for a run of `steps` physics steps.
    pub fn new(r: &Record, steps: u32) -> Result<Self> {
        r.validate()?;
        let mut fields: Vec<FieldGroup> = FieldGroup::ALL
            .into_iter()
            .filter(|g| r.fields.contains(g))
            .collect();
        fields.dedup();
        Ok(RecordPlan {
            every: r.every,
            fraction: r.fraction,
            format: r.format,
            fields,
            compression: r.compression,
            zstd_level: r.zstd_level.unwrap_or(DEFAULT_ZSTD_LEVEL),
            block_bytes: BLOCK_BYTES,
            samples: steps.div_ceil(r.every),
            steps,
        })
    }

    /// Physics step of sample `k`; `samples` (one past the last) maps to the run's end, so
    /// that sample `k` covers steps `step_of(k)..step_of(k + 1)`.
    pub fn step_of(&self, k: u32) -> u32 {
        if k >= self.samples {
            self.steps
        } else {
            k * self.every
        }
    }

    /// Whether the writer reads each group of raw values of [`RAW_GROUPS`] (motor commands,
    /// speeds, setpoint, wind, impulse, rotor factors) of a block; the state and the status it
    /// always reads. An engine may leave the others unwritten: in a lean recording, fewer
    /// writes per row is most of what recording costs the simulation.
    pub fn reads_extras(&self) -> [bool; 6] {
        RAW_GROUPS.map(|(g, _, _)| self.fields.contains(&g))
    }
}

impl Plan {
    /// Whether drone `i` is recorded: all with fraction 1, otherwise a draw of its own, so
    /// the sample does not depend on N, shards or the engine.
    pub fn is_recorded(&self, i: u64) -> bool {
        match &self.record {
            None => false,
            Some(r) if r.fraction >= 1.0 => true,
            Some(r) => rng::uniform(self.seed, i, STREAM_RECORD, 0) < r.fraction,
        }
    }

    /// Number of recorded drones in `range`.
    pub fn recorded_count(&self, range: core::ops::Range<u64>) -> u64 {
        if self.record.is_none() {
            return 0;
        }
        range
            .into_par_iter()
            .filter(|&i| self.is_recorded(i))
            .count() as u64
    }

    /// Recorded drones of `range`, in index order.
    pub fn recorded_in(&self, range: core::ops::Range<u64>) -> Vec<u64> {
        if self.record.is_none() {
            return Vec::new();
        }
        range
            .into_par_iter()
            .filter(|&i| self.is_recorded(i))
            .collect()
    }
}

/// Which of [`RecordPlan::reads_extras`] raw value `RAW_CMD + c` (`c` < [`RAW_EXTRA`], not
/// [`RAW_STATUS`]) belongs to.
pub(crate) fn extra_group(c: usize) -> usize {
    RAW_GROUPS
        .iter()
        .position(|&(_, at, count)| (at..at + count).contains(&c))
        .expect("a raw value of a group")
}

/// Samples per block for `drones` recorded drones of `model`.
pub fn samples_per_block(plan: &Plan, drones: usize) -> u32 {
    samples_per_block_of(plan, drones, raw_width(plan.model))
}

/// Samples per block for `drones` recorded drones, rows of `width` values (an engine's own
/// layout: the GPU kernel writes only what the writer reads).
pub(crate) fn samples_per_block_of(plan: &Plan, drones: usize, width: usize) -> u32 {
    let Some(r) = &plan.record else { return 0 };
    let per = r.block_bytes / (width * 4 * drones.max(1));
    (per.max(1) as u32).min(r.samples.max(1))
}

/// Raw values of samples `first..first + samples` of every recorded drone, laid out
/// `[sample][raw value][drone]`: value `f` of recorded drone `j` in the block's sample `k` at
/// `(k * raw_width + f) * drones + j` (f32, the model state in its own layout). Each value is a
/// column slice per sample, as Parquet stores them (the GPU kernel writes the same slices for
/// the values read only, `engine::gpu::device_row`). Values the plan's fields do not read
/// ([`RecordPlan::reads_extras`]) may hold anything.
#[derive(Clone, Debug, Default)]
pub struct RawBlock {
    /// First sample.
    pub first: u32,
    /// Samples in the block.
    pub samples: u32,
    /// Values.
    pub data: Vec<f32>,
}

/// A block buffer that lane groups fill in parallel, each group its own drones.
pub(crate) struct BlockOut<'a> {
    ptr: *mut f32,
    len: usize,
    drones: usize,
    raw: usize,
    first: u32,
    _buf: core::marker::PhantomData<&'a mut [f32]>,
}

// SAFETY: the pointer comes from a `&mut [f32]` held for `'a`; `put` checks its bounds, and the
// engine writes each (sample, value, drone) index from one thread only (a lane group owns its
// drones), so no two threads touch the same element.
unsafe impl Send for BlockOut<'_> {}
unsafe impl Sync for BlockOut<'_> {}

impl<'a> BlockOut<'a> {
    /// A view of `data` holding samples from `first` of `drones` recorded drones.
    pub(crate) fn new(data: &'a mut [f32], drones: usize, raw: usize, first: u32) -> Self {
        BlockOut {
            ptr: data.as_mut_ptr(),
            len: data.len(),
            drones,
            raw,
            first,
            _buf: core::marker::PhantomData,
        }
    }

    /// Writes value `f` of recorded drones `j..j + v.len()` at sample `k` (global index).
    ///
    /// # Safety
    /// No other thread may write the same indices concurrently.
    #[inline(always)]
    pub(crate) unsafe fn put_run(&self, k: u32, f: usize, j: usize, v: &[f32]) {
        let i = ((k - self.first) as usize * self.raw + f) * self.drones + j;
        assert!(i + v.len() <= self.len, "block run in bounds");
        // SAFETY: in bounds (checked above); exclusive per index by the caller's contract.
        unsafe { core::ptr::copy_nonoverlapping(v.as_ptr(), self.ptr.add(i), v.len()) };
    }

    /// Writes value `f` of recorded drone `j` at sample `k` (global sample index).
    ///
    /// # Safety
    /// No other thread may write the same `(k, f, j)` concurrently.
    #[inline(always)]
    pub(crate) unsafe fn put(&self, k: u32, f: usize, j: usize, v: f32) {
        let i = ((k - self.first) as usize * self.raw + f) * self.drones + j;
        assert!(i < self.len, "block index in bounds");
        // SAFETY: in bounds (checked above); exclusive per index by the caller's contract.
        unsafe { *self.ptr.add(i) = v };
    }
}

/// One output column: name and unit.
#[derive(Clone, Debug, PartialEq)]
pub struct Column {
    /// Column name.
    pub name: String,
    /// Unit, `1` for dimensionless.
    pub unit: &'static str,
}

/// The f32 columns of `plan`'s recording, after `step`, `time_s`, `drone` and `status`.
pub fn columns(plan: &Plan) -> Vec<Column> {
    let Some(r) = &plan.record else {
        return Vec::new();
    };
    let desc = plan.model.description();
    let motor = desc.input.unit();
    let mut out = Vec::new();
    let mut push = |names: &[&str], unit: &'static str| {
        for n in names {
            out.push(Column {
                name: (*n).to_string(),
                unit,
            });
        }
    };
    for g in &r.fields {
        match g {
            FieldGroup::State => {
                for (n, u) in desc.state_names.iter().zip(desc.state_units) {
                    push(&[&format!("state_{n}")], u);
                }
            }
            FieldGroup::Position => push(&["pos_n", "pos_e", "pos_d"], "m"),
            FieldGroup::Velocity => push(&["vel_n", "vel_e", "vel_d"], "m/s"),
            FieldGroup::Quaternion => push(&["quat_w", "quat_x", "quat_y", "quat_z"], "1"),
            FieldGroup::Euler => push(&["roll", "pitch", "yaw"], "rad"),
            FieldGroup::BodyRates => push(&["rate_x", "rate_y", "rate_z"], "rad/s"),
            FieldGroup::Tilt => push(&["tilt"], "rad"),
            FieldGroup::MotorCommands => push(
                &["motor_cmd_1", "motor_cmd_2", "motor_cmd_3", "motor_cmd_4"],
                motor,
            ),
            FieldGroup::MotorSpeeds => push(&["motor_1", "motor_2", "motor_3", "motor_4"], motor),
            FieldGroup::Setpoint => push(&["setpoint_n", "setpoint_e", "setpoint_d"], "m"),
            FieldGroup::Wind => push(&["wind_n", "wind_e", "wind_d"], "m/s"),
            FieldGroup::Impulse => {
                push(
                    &["impulse_force_x", "impulse_force_y", "impulse_force_z"],
                    "N",
                );
                push(
                    &["impulse_torque_x", "impulse_torque_y", "impulse_torque_z"],
                    "N m",
                );
            }
            FieldGroup::RotorFactors => {
                push(
                    &[
                        "thrust_factor_1",
                        "thrust_factor_2",
                        "thrust_factor_3",
                        "thrust_factor_4",
                    ],
                    "1",
                );
                push(
                    &[
                        "torque_factor_1",
                        "torque_factor_2",
                        "torque_factor_3",
                        "torque_factor_4",
                    ],
                    "1",
                );
            }
        }
    }
    out
}

/// The output columns of one row of `plan`'s recording (after the four index columns),
/// computed from its raw values group by group through the controller's NED view: the
/// definition that the writers' copies, sign flips and pieces equal bit for bit.
///
/// # Panics
/// If `raw` holds fewer than [`raw_width`] values.
pub fn row_values(plan: &Plan, raw: &[f32]) -> Vec<f32> {
    assert!(
        raw.len() >= raw_width(plan.model),
        "a raw row of model {} has {} values, got {}",
        plan.model.name(),
        raw_width(plan.model),
        raw.len()
    );
    let mut out = vec![0.0; columns(plan).len()];
    if let Some(r) = &plan.record {
        fill_row(plan.model, &r.fields, raw, &mut out);
    }
    out
}

/// Fills `out` (one value per column) from a raw row.
fn fill_row(model: ModelKind, fields: &[FieldGroup], raw: &[f32], out: &mut [f32]) {
    let nd = model.state_dim();
    let derived = fields.iter().any(|g| {
        matches!(
            g,
            FieldGroup::Position
                | FieldGroup::Velocity
                | FieldGroup::Quaternion
                | FieldGroup::Euler
                | FieldGroup::BodyRates
                | FieldGroup::Tilt
        )
    });
    let view = derived.then(|| {
        let mut x = [0f64; crate::model::ModelKind::MAX_STATE_DIM];
        for (d, &v) in x.iter_mut().zip(&raw[..nd]) {
            *d = v as f64;
        }
        super::reference::ned_view(model, &x[..nd])
    });
    let mut k = 0;
    let mut put = |v: f64| {
        out[k] = v as f32;
        k += 1;
    };
    for g in fields {
        match g {
            FieldGroup::State => raw[..nd].iter().for_each(|&v| put(v as f64)),
            FieldGroup::MotorCommands => raw[nd + RAW_CMD..nd + RAW_CMD + 4]
                .iter()
                .for_each(|&v| put(v as f64)),
            FieldGroup::MotorSpeeds => raw[nd + RAW_ACT..nd + RAW_ACT + 4]
                .iter()
                .for_each(|&v| put(v as f64)),
            FieldGroup::Setpoint => raw[nd + RAW_SETPOINT..nd + RAW_SETPOINT + 3]
                .iter()
                .for_each(|&v| put(v as f64)),
            FieldGroup::Wind => raw[nd + RAW_WIND..nd + RAW_WIND + 3]
                .iter()
                .for_each(|&v| put(v as f64)),
            FieldGroup::Impulse => raw[nd + RAW_FORCE..nd + RAW_FORCE + 6]
                .iter()
                .for_each(|&v| put(v as f64)),
            FieldGroup::RotorFactors => raw[nd + RAW_KT..nd + RAW_KT + 8]
                .iter()
                .for_each(|&v| put(v as f64)),
            g => {
                let v = view.as_ref().expect("derived fields need the view");
                match g {
                    FieldGroup::Position => v.p.iter().for_each(|&c| put(c)),
                    FieldGroup::Velocity => v.v.iter().for_each(|&c| put(c)),
                    FieldGroup::BodyRates => v.w.iter().for_each(|&c| put(c)),
                    FieldGroup::Tilt => put(v.r[(2, 2)].clamp(-1.0, 1.0).acos()),
                    FieldGroup::Quaternion => {
                        let rot = nalgebra::Rotation3::from_matrix_unchecked(v.r);
                        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&rot);
                        // One sign for one attitude: w >= 0.
                        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
                        [q.w, q.i, q.j, q.k].iter().for_each(|&c| put(s * c));
                    }
                    FieldGroup::Euler => {
                        let rot = nalgebra::Rotation3::from_matrix_unchecked(v.r);
                        let (roll, pitch, yaw) = rot.euler_angles();
                        [roll, pitch, yaw].iter().for_each(|&c| put(c));
                    }
                    _ => unreachable!("handled above"),
                }
            }
        }
    }
}

/// How a per-drone column ([`draw_columns`]) is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DrawKind {
    /// A real value (Parquet Float64, NPZ f8).
    Real,
    /// A rotor number 1..=4 (Parquet UInt8), absent without the fault.
    Rotor,
    /// A physics step (Parquet UInt32), absent without the fault.
    Step,
}

/// One per-drone column of a trajectories file: name, unit and storage.
#[derive(Clone, Debug, PartialEq)]
pub struct DrawColumn {
    /// Column name (the names of `outcomes.parquet` where it has the value).
    pub name: String,
    /// Unit, `1` for dimensionless.
    pub unit: &'static str,
    /// Storage.
    pub kind: DrawKind,
}

/// The faults of a drone as the per-drone columns name them.
const FAULT_NAMES: [&str; 3] = ["rotor_failure", "loss_of_effectiveness", "stuck_motor"];

/// The per-drone columns of a trajectories file, after its `drone` index: everything drawn for
/// the drone before the run ([`super::DroneSetup`]) that its dynamics depend on. Vehicle
/// parameters in model A's set (model B takes them through `ParamsA::to_b`), manufacturing
/// spread of each rotor's thrust and torque coefficients, each fault's rotor and first step,
/// the remaining fraction of a loss of effectiveness, the initial state in model A's layout
/// (Euler angles); then, only for plans that draw them, the step at which the law detects the
/// rotor failure ([`Plan::draws_detection`]) and the gust intensity
/// ([`Plan::draws_gust_intensity`]).
pub fn draw_columns(plan: &Plan) -> Vec<DrawColumn> {
    let real = |name: String, unit| DrawColumn {
        name,
        unit,
        kind: DrawKind::Real,
    };
    // The draws are in model A's set and layout whatever the model.
    let a = ModelKind::A.description();
    let mut out: Vec<DrawColumn> = a
        .params
        .names
        .iter()
        .zip(a.params.units)
        .map(|(n, u)| real(format!("param_{n}"), u))
        .collect();
    for c in ["T", "Q"] {
        out.extend((1..=4).map(|r| real(format!("rotor_c_{c}_factor_{r}"), "1")));
    }
    for f in FAULT_NAMES {
        for (what, kind) in [("rotor", DrawKind::Rotor), ("step", DrawKind::Step)] {
            out.push(DrawColumn {
                name: format!("{f}_{what}"),
                unit: "1",
                kind,
            });
        }
    }
    out.push(real("loss_of_effectiveness_fraction".into(), "1"));
    if plan.draws_detection() {
        out.push(DrawColumn {
            name: "detection_step".into(),
            unit: "1",
            kind: DrawKind::Step,
        });
    }
    for (n, u) in a.state_names.iter().zip(a.state_units) {
        out.push(real(format!("initial_{n}"), u));
    }
    if plan.draws_gust_intensity() {
        out.push(real("gust_intensity".into(), "m/s"));
    }
    out
}

/// The values of [`draw_columns`] for drone `d`; `None` for a fault the drone does not get
/// (its rotor, step and, for a loss of effectiveness, fraction).
pub fn draw_values(plan: &Plan, d: &super::DroneSetup) -> Vec<Option<f64>> {
    let mut out: Vec<Option<f64>> = d.params.to_array().iter().map(|&v| Some(v)).collect();
    out.extend(d.kt.iter().chain(&d.kq).map(|&v| Some(v)));
    for f in [&d.failure, &d.loss, &d.stuck] {
        out.push(f.occurs().then_some(f.rotor as f64 + 1.0));
        out.push(f.occurs().then_some(f.step as f64));
    }
    out.push(d.loss.occurs().then_some(d.loss.fraction));
    if plan.draws_detection() {
        out.push(d.detected().map(f64::from));
    }
    out.extend(d.initial.iter().map(|&v| Some(v)));
    if plan.draws_gust_intensity() {
        out.push(Some(d.gust_intensity));
    }
    out
}

/// What the dataset files carry about the run.
pub fn metadata(
    plan: &Plan,
    engine: &Engine,
    range: &core::ops::Range<u64>,
    drones: usize,
) -> serde_json::Value {
    let r = plan.record.as_ref().expect("recording plan");
    serde_json::json!({
        "quadbatch_version": env!("CARGO_PKG_VERSION"),
        "git_revision": env!("QUADBATCH_GIT_REVISION"),
        "scenario_toml": plan.scenario.source,
        "seed": plan.seed,
        "backend": engine.name(),
        "adapter": engine.gpu().map(|g| g.describe()),
        "precision": match engine {
            Engine::Reference => "f64, stored as f32",
            _ => "f32",
        },
        "model": plan.model.name(),
        "integrator": plan.integrator.name(),
        "dt_s": plan.dt,
        "steps": plan.steps,
        "drones_total": plan.drones,
        "drone_range": [range.start, range.end],
        "drones_recorded": drones,
        "record_every_steps": r.every,
        "record_fraction": r.fraction,
        "samples": r.samples,
        "row_order": "sample (step), then drone index",
        "sample_semantics": "state at the start of the step; motor commands and speeds held over it; the controller's setpoint; the wind plus gust, impulse force and torque and rotor factors in effect over it; status 0 while flying, else the event code (1 diverged, 2 ground, 3 tilt, 4 position_error) with the state frozen at the event",
        "columns": columns(plan).iter().map(|c| serde_json::json!({"name": c.name, "unit": c.unit})).collect::<Vec<_>>(),
        "draw_columns": draw_columns(plan).iter().map(|c| serde_json::json!({"name": c.name, "unit": c.unit})).collect::<Vec<_>>(),
        "draw_semantics": "per-drone draws: Parquet columns non-null on each drone's row of step 0 only (null elsewhere, and for a fault the drone does not get); NPZ draws.npy [drones, draw_fields] (NaN for a fault the drone does not get), rows in drone.npy order. Fault rotors 1..4, steps the first physics step the fault acts on; detection_step (a law that detects the rotor failure) the first physics step at which the law knows of it",
    })
}

/// The sink the engines hand their blocks to; it may hand back a spent block's buffer for the
/// next block, so that the engine does not fault in fresh pages for every block.
pub type Sink<'a> = dyn FnMut(RawBlock) -> Result<Option<Vec<f32>>> + 'a;

/// A buffer of `len` values for the next block: `spare` when the sink returned one. The engine
/// writes every value the writer reads ([`RecordPlan::reads_extras`]); the others keep whatever
/// the buffer held.
pub fn block_buffer(spare: Option<Vec<f32>>, len: usize) -> Vec<f32> {
    match spare {
        Some(mut v) => {
            v.resize(len, 0.0);
            v
        }
        // Zeroed by the allocator (fresh pages, untouched until written): an engine may
        // write only some rows of a block (the GPU: those the writer reads).
        None => vec![0.0; len],
    }
}
