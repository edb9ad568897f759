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

use super::{EngineKind, Plan};
use crate::error::{Error, Result};
use crate::model::ModelKind;
use crate::rng;
use crate::scenario::{FieldGroup, Record, RecordCompression, RecordFormat};
use arrow_schema::{DataType, Field, Schema};
use bytes::Bytes;
use parquet::arrow::ArrowSchemaConverter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::column::writer::{ColumnCloseResult, ColumnWriter, get_column_writer};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::{SerializedFileWriter, SerializedPageWriter, TrackedWrite};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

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
/// the values read only, `mc::gpu::device_row`). Values the plan's fields do not read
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
        let mut x = [0f64; 13];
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
    engine: EngineKind,
    adapter: Option<String>,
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
        "adapter": adapter,
        "precision": if engine == EngineKind::Reference { "f64, stored as f32" } else { "f32" },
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

fn tmp_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

/// A dataset writer: receives blocks in sample order, converts them and writes them.
pub struct DatasetWriter {
    path: PathBuf,
    model: ModelKind,
    // Where each output column comes from, and the groups computed row by row ([`sources`]).
    src: Vec<Src>,
    derived: Vec<FieldGroup>,
    ncols: usize,
    drones: Vec<u64>,
    dt: f64,
    every: u32,
    samples: u32,
    // Fields drop in order: the file is closed before `tmp` removes it (Windows cannot remove
    // an open file) when the writer is dropped unfinished.
    kind: Kind,
    tmp: TmpFile,
    rows: u64,
}

enum Kind {
    Parquet {
        writer: Box<SerializedFileWriter<BufWriter<File>>>,
        props: Arc<WriterProperties>,
        // The drone column of one sample (UInt32 as INT32 bits), written once per sample.
        drone: Vec<i32>,
        // The per-drone columns ([`draw_columns`]), one value per recorded drone, written on
        // the rows of step 0 (the first block's first sample).
        draws: Vec<Vec<Option<f64>>>,
        // The encoded column chunks' buffers, one per column, kept from one row group to the
        // next: fresh buffers of this size would be faulted in page by page every block. Empty
        // until the first block.
        chunks: Vec<Vec<u8>>,
    },
    Npz(Box<Npz>),
}

/// The NPZ archive being written. Dropped unfinished (an error in the engine or the writer), or
/// failing to complete, it abandons its file before the zip writer's own drop completes the
/// archive: that would write a central directory into a file about to be removed, and on a
/// full disk print its failure to stderr.
struct Npz {
    zip: Option<zip::ZipWriter<NpzFile>>,
    state: Arc<AtomicU8>,
}

/// [`NpzFile`] states: writing through, completing the archive (the first error abandons the
/// file), abandoned.
const LIVE: u8 = 0;
const FINISHING: u8 = 1;
const GONE: u8 = 2;

impl Npz {
    fn new(file: BufWriter<File>) -> Self {
        let state = Arc::new(AtomicU8::new(LIVE));
        let file = NpzFile {
            file,
            state: state.clone(),
            pos: 0,
            end: 0,
        };
        Npz {
            zip: Some(zip::ZipWriter::new(file)),
            state,
        }
    }

    fn zip(&mut self) -> &mut zip::ZipWriter<NpzFile> {
        self.zip.as_mut().expect("an archive until finished")
    }

    /// Completes the archive and flushes it to the file. On an error the zip writer, dropped
    /// inside `finish`, would try again: the file is abandoned by then.
    fn finish(&mut self, tmp: &Path) -> Result<()> {
        self.state.store(FINISHING, Ordering::Relaxed);
        let zip = self.zip.take().expect("an archive until finished");
        let mut inner = zip.finish().map_err(|e| zip_err(tmp, e))?;
        inner.flush().map_err(|e| Error::io(tmp, e))
    }
}

impl Drop for Npz {
    fn drop(&mut self) {
        self.state.store(GONE, Ordering::Relaxed);
    }
}

/// The NPZ archive's file. Once abandoned it takes the zip writer's writes and seeks without
/// touching the file, following the position they would have left.
struct NpzFile {
    file: BufWriter<File>,
    state: Arc<AtomicU8>,
    // The zip writer's position, and the length it has written.
    pos: u64,
    end: u64,
}

impl NpzFile {
    fn gone(&self) -> bool {
        self.state.load(Ordering::Relaxed) == GONE
    }

    /// Passes `r` on; an error while the archive is being completed abandons the file.
    fn check<T>(&self, r: std::io::Result<T>) -> std::io::Result<T> {
        if let Err(e) = &r
            && e.kind() != std::io::ErrorKind::Interrupted
        {
            let _ =
                self.state
                    .compare_exchange(FINISHING, GONE, Ordering::Relaxed, Ordering::Relaxed);
        }
        r
    }
}

impl Write for NpzFile {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = match self.gone() {
            true => b.len(),
            false => {
                let r = self.file.write(b);
                self.check(r)?
            }
        };
        self.pos += n as u64;
        self.end = self.end.max(self.pos);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self.gone() {
            true => Ok(()),
            false => {
                let r = self.file.flush();
                self.check(r)
            }
        }
    }
}

impl Seek for NpzFile {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = match self.gone() {
            false => {
                let r = self.file.seek(to);
                self.check(r)?
            }
            true => match to {
                SeekFrom::Start(p) => Some(p),
                SeekFrom::Current(d) => self.pos.checked_add_signed(d),
                SeekFrom::End(d) => self.end.checked_add_signed(d),
            }
            .ok_or(std::io::ErrorKind::InvalidInput)?,
        };
        Ok(self.pos)
    }

    // Exact in both states, and without the flush a seek of the BufWriter costs.
    fn stream_position(&mut self) -> std::io::Result<u64> {
        Ok(self.pos)
    }
}

/// An encoded column chunk in memory, lent to the row group's `append_column` so that its
/// buffer stays ours for the next row group (`Bytes` would take it).
struct Chunk<'a>(&'a [u8]);

impl parquet::file::reader::Length for Chunk<'_> {
    fn len(&self) -> u64 {
        self.0.len() as u64
    }
}

impl<'a> parquet::file::reader::ChunkReader for Chunk<'a> {
    type T = &'a [u8];

    fn get_read(&self, start: u64) -> parquet::errors::Result<&'a [u8]> {
        self.0
            .get(start as usize..)
            .ok_or_else(|| parquet::errors::ParquetError::EOF(format!("chunk offset {start}")))
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        let at = start as usize;
        self.0
            .get(at..at.saturating_add(length))
            .map(Bytes::copy_from_slice)
            .ok_or_else(|| {
                parquet::errors::ParquetError::EOF(format!("chunk range {start}+{length}"))
            })
    }
}

/// Most values of a row: 59 for model Q with every field group and the status (field groups
/// are deduplicated by the plan); also bounds a raw row (42 values for model Q).
const MAX_ROW: usize = 64;

/// Rows of an NPY piece transposed at a time: 16 rows of at most [`MAX_ROW`] values (4 KiB)
/// stay in L1.
const TILE_ROWS: usize = 16;

/// Rows per conversion piece: a piece of NPY rows (at most [`MAX_ROW`] f32 each) stays in L2.
const PIECE_ROWS: usize = 4096;

/// Where an output column comes from: raw value `f` of the row, its negation (exact in f32),
/// or column `i` of the values computed row by row ([`fill_row`] over the derived groups).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Src {
    Raw(usize),
    Neg(usize),
    Derived(usize),
}

/// Converted rows of one piece of a block.
struct Piece {
    len: usize,
    values: Vec<f32>,
}

fn parquet_io(path: &Path, e: parquet::errors::ParquetError) -> Error {
    // Disk full and permission errors surface as the operating system's error on the path.
    if let parquet::errors::ParquetError::External(inner) = e {
        return match inner.downcast::<std::io::Error>() {
            Ok(io) => Error::io(path, *io),
            Err(other) => Error::Json {
                path: path.to_path_buf(),
                reason: format!("parquet: {other}"),
            },
        };
    }
    Error::Json {
        path: path.to_path_buf(),
        reason: format!("parquet: {e}"),
    }
}

fn zip_err(path: &Path, e: zip::result::ZipError) -> Error {
    match e {
        zip::result::ZipError::Io(io) => Error::io(path, io),
        other => Error::Json {
            path: path.to_path_buf(),
            reason: format!("npz: {other}"),
        },
    }
}

/// The NPY v2 header of an array (`descr` as numpy spells it), padded to 64 bytes.
fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [] => String::new(),
        [n] => format!("{n},"),
        s => s
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", "),
    };
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({dims}), }}");
    let mut h = b"\x93NUMPY\x02\x00".to_vec();
    let unpadded = h.len() + 4 + dict.len() + 1;
    let pad = unpadded.div_ceil(64) * 64 - unpadded;
    let len = (dict.len() + pad + 1) as u32;
    h.extend_from_slice(&len.to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.extend(std::iter::repeat_n(b' ', pad));
    h.push(b'\n');
    h
}

/// A numpy unicode array (`<U{width}`) of `items`.
fn npy_strings(items: &[&str], scalar: bool) -> Vec<u8> {
    let width = items
        .iter()
        .map(|s| s.chars().count())
        .max()
        .unwrap_or(1)
        .max(1);
    let shape: Vec<usize> = if scalar { vec![] } else { vec![items.len()] };
    let mut out = npy_header(&format!("<U{width}"), &shape);
    for s in items {
        let mut n = 0;
        for c in s.chars() {
            out.extend_from_slice(&(c as u32).to_le_bytes());
            n += 1;
        }
        for _ in n..width {
            out.extend_from_slice(&0u32.to_le_bytes());
        }
    }
    out
}

/// Where each output column comes from, and the groups computed row by row (in column
/// order). Position, velocity and body rates are copies or sign flips of state components
/// where the model's description says so ([`crate::model::description::NedCopies`]: the state's
/// own values for models A and Q, sign flips for model B's Z-up position and velocity): the
/// controller's NED view takes them as they are, so copying them gives the same bits as
/// computing the view, for a fraction of the work.
fn sources(model: ModelKind, fields: &[FieldGroup]) -> (Vec<Src>, Vec<FieldGroup>) {
    let nd = model.state_dim();
    let ned = model.description().ned;
    let copy = |axes: [crate::model::description::Axis; 3]| -> Vec<Src> {
        axes.iter()
            .map(|a| {
                if a.negate {
                    Src::Neg(a.index)
                } else {
                    Src::Raw(a.index)
                }
            })
            .collect()
    };
    let mut src = Vec::new();
    let mut derived = Vec::new();
    let mut nder = 0;
    let raw = |from: usize, count: usize| (from..from + count).map(Src::Raw).collect();
    for &g in fields {
        let cols: Vec<Src> = match g {
            FieldGroup::State => raw(0, nd),
            FieldGroup::MotorCommands => raw(nd + RAW_CMD, 4),
            FieldGroup::MotorSpeeds => raw(nd + RAW_ACT, 4),
            FieldGroup::Setpoint => raw(nd + RAW_SETPOINT, 3),
            FieldGroup::Wind => raw(nd + RAW_WIND, 3),
            FieldGroup::Impulse => raw(nd + RAW_FORCE, 6),
            FieldGroup::RotorFactors => raw(nd + RAW_KT, 8),
            FieldGroup::Position => copy(ned.position),
            FieldGroup::Velocity => copy(ned.velocity),
            FieldGroup::BodyRates if ned.body_rates.is_some() => {
                copy(ned.body_rates.expect("checked"))
            }
            // Numbered below, in column order.
            FieldGroup::BodyRates | FieldGroup::Euler => vec![Src::Derived(0); 3],
            FieldGroup::Quaternion => vec![Src::Derived(0); 4],
            FieldGroup::Tilt => vec![Src::Derived(0)],
        };
        if matches!(cols[0], Src::Derived(_)) {
            derived.push(g);
            for _ in &cols {
                src.push(Src::Derived(nder));
                nder += 1;
            }
        } else {
            src.extend(cols);
        }
    }
    (src, derived)
}

impl DatasetWriter {
    /// Creates the writer of `plan`'s recording of `drones` (global indices) in `dir`; the
    /// drones' draws ([`draw_columns`]) are drawn again here from the plan, for the file's
    /// per-drone table.
    ///
    /// # Panics
    /// If a row has 64 columns or more, which a plan from [`RecordPlan::new`] (field groups
    /// deduplicated, 59 at most) never has.
    pub fn create(
        dir: &Path,
        plan: &Plan,
        drones: Vec<u64>,
        meta: &serde_json::Value,
    ) -> Result<Self> {
        let r = plan.record.as_ref().expect("recording plan");
        let cols = columns(plan);
        // The conversion's row buffers hold a row and its status.
        assert!(cols.len() < MAX_ROW, "{} columns: a row fits", cols.len());
        let name = match r.format {
            RecordFormat::Parquet => PARQUET,
            RecordFormat::Npy => NPZ,
        };
        let path = dir.join(name);
        // Checked before the file exists: a bad level leaves nothing behind.
        let compression = match r.compression {
            RecordCompression::Zstd => {
                Compression::ZSTD(ZstdLevel::try_new(r.zstd_level).map_err(|_| {
                    Error::invalid("record.zstd_level", r.zstd_level, "not a zstd level")
                })?)
            }
            RecordCompression::Lz4 => Compression::LZ4_RAW,
            RecordCompression::None => Compression::UNCOMPRESSED,
        };
        // Declared before the file so that it goes after it: an error below (a full disk while
        // the NPZ index arrays are written) leaves no temporary file either.
        let guard = TmpFile(Some(tmp_name(&path)));
        let tmp = guard.path();
        // Gathers the small writes (headers, Parquet page headers); pages and NPY pieces are
        // larger and pass straight through to the file.
        let file =
            BufWriter::with_capacity(64 << 10, File::create(tmp).map_err(|e| Error::io(tmp, e))?);
        let meta_text = serde_json::to_string(meta).expect("json");
        // The per-drone table, one row per recorded drone, in index order.
        let draw_cols = draw_columns(plan);
        let draw_rows: Vec<Vec<Option<f64>>> = drones
            .par_iter()
            .map(|&i| plan.setup(i).map(|d| draw_values(plan, &d)))
            .collect::<Result<_>>()?;
        let kind = match r.format {
            RecordFormat::Parquet => {
                let mut fields = vec![
                    Field::new("step", DataType::UInt32, false),
                    Field::new("time_s", DataType::Float64, false),
                    Field::new("drone", DataType::UInt32, false),
                    Field::new("status", DataType::UInt8, false),
                ];
                for c in &cols {
                    fields.push(Field::new(&c.name, DataType::Float32, false));
                }
                // Nullable: only the rows of step 0 carry them.
                for c in &draw_cols {
                    let t = match c.kind {
                        DrawKind::Real => DataType::Float64,
                        DrawKind::Rotor => DataType::UInt8,
                        DrawKind::Step => DataType::UInt32,
                    };
                    fields.push(Field::new(&c.name, t, true));
                }
                let schema = Arc::new(Schema::new(fields));
                // Floats as byte-stream-split pages: zstd then finds the exponents' redundancy;
                // dictionaries would be tried and dropped on every page of floats.
                // Index columns: step, drone and status as delta-packed integers (constant or
                // counting runs pack to a few bits a row, cheaper to encode than a dictionary's
                // hashing), time like the floats.
                let index = |p: parquet::file::properties::WriterPropertiesBuilder, name: &str| {
                    let col = parquet::schema::types::ColumnPath::from(name);
                    let enc = match name {
                        "time_s" => parquet::basic::Encoding::BYTE_STREAM_SPLIT,
                        _ => parquet::basic::Encoding::DELTA_BINARY_PACKED,
                    };
                    p.set_column_encoding(col, enc)
                };
                // Pages bounded by their size alone (1 MiB), not also by parquet's default of
                // 20 000 rows: that limit serves page indexes, which these columns do not get
                // (statistics per chunk at most), and zstd compresses a byte-stream-split page
                // better the longer its planes are.
                let props = WriterProperties::builder()
                    .set_compression(compression)
                    .set_dictionary_enabled(false)
                    .set_data_page_row_count_limit(usize::MAX);
                let props = ["step", "time_s", "drone", "status"]
                    .into_iter()
                    .fold(props, index)
                    .set_statistics_enabled(EnabledStatistics::Chunk)
                    .set_key_value_metadata(Some(vec![KeyValue::new(
                        "quadbatch".to_string(),
                        meta_text,
                    )]));
                // Chunk statistics where readers filter (step, time, drone, status); on the
                // float columns they cost ~20 % of the writer's time and serve little.
                let props = cols
                    .iter()
                    .fold(props, |p, c| {
                        let col = parquet::schema::types::ColumnPath::from(c.name.as_str());
                        p.set_column_encoding(
                            col.clone(),
                            parquet::basic::Encoding::BYTE_STREAM_SPLIT,
                        )
                        .set_column_statistics_enabled(col, EnabledStatistics::None)
                    })
                    .build();
                let props = Arc::new(props);
                let pschema = ArrowSchemaConverter::new()
                    .with_coerce_types(props.coerce_types())
                    .convert(&schema)
                    .map_err(|e| parquet_io(tmp, e))?;
                let writer =
                    SerializedFileWriter::new(file, pschema.root_schema_ptr(), props.clone())
                        .map_err(|e| parquet_io(tmp, e))?;
                // Plans hold at most 2^32 - 1 drones.
                let drone = drones.iter().map(|&d| d as u32 as i32).collect();
                let draws = (0..draw_cols.len())
                    .map(|c| draw_rows.iter().map(|row| row[c]).collect())
                    .collect();
                Kind::Parquet {
                    writer: Box::new(writer),
                    props,
                    drone,
                    draws,
                    chunks: Vec::new(),
                }
            }
            RecordFormat::Npy => {
                // Wrapped first: a failure below drops it abandoned.
                let mut npz = Box::new(Npz::new(file));
                let z = npz.zip();
                let opts = zip::write::SimpleFileOptions::default()
                    .compression_method(zip::CompressionMethod::Stored)
                    .large_file(true);
                let s = r.samples as usize;
                let mut entry = |name: &str, bytes: &[u8]| -> Result<()> {
                    z.start_file(name, opts).map_err(|e| zip_err(tmp, e))?;
                    z.write_all(bytes).map_err(|e| Error::io(tmp, e))
                };
                let mut b = npy_header("<u4", &[s]);
                (0..r.samples).for_each(|k| b.extend_from_slice(&r.step_of(k).to_le_bytes()));
                entry("step.npy", &b)?;
                let mut b = npy_header("<f8", &[s]);
                (0..r.samples).for_each(|k| {
                    b.extend_from_slice(&(r.step_of(k) as f64 * plan.dt).to_le_bytes())
                });
                entry("time_s.npy", &b)?;
                let mut b = npy_header("<u8", &[drones.len()]);
                drones
                    .iter()
                    .for_each(|d| b.extend_from_slice(&d.to_le_bytes()));
                entry("drone.npy", &b)?;
                let mut names: Vec<&str> = cols.iter().map(|c| c.name.as_str()).collect();
                names.push("status");
                entry("fields.npy", &npy_strings(&names, false))?;
                let mut units: Vec<&str> = cols.iter().map(|c| c.unit).collect();
                units.push("1");
                entry("units.npy", &npy_strings(&units, false))?;
                entry("metadata.npy", &npy_strings(&[&meta_text], true))?;
                // The per-drone table: NaN for a fault the drone does not get.
                let mut b = npy_header("<f8", &[drones.len(), draw_cols.len()]);
                for v in draw_rows.iter().flatten() {
                    b.extend_from_slice(&v.unwrap_or(f64::NAN).to_le_bytes());
                }
                entry("draws.npy", &b)?;
                let names: Vec<&str> = draw_cols.iter().map(|c| c.name.as_str()).collect();
                entry("draw_fields.npy", &npy_strings(&names, false))?;
                let units: Vec<&str> = draw_cols.iter().map(|c| c.unit).collect();
                entry("draw_units.npy", &npy_strings(&units, false))?;
                z.start_file("data.npy", opts)
                    .map_err(|e| zip_err(tmp, e))?;
                z.write_all(&npy_header("<f4", &[s, drones.len(), cols.len() + 1]))
                    .map_err(|e| Error::io(tmp, e))?;
                Kind::Npz(npz)
            }
        };
        let (src, derived) = sources(plan.model, &r.fields);
        Ok(DatasetWriter {
            path,
            model: plan.model,
            src,
            derived,
            ncols: cols.len(),
            drones,
            dt: plan.dt,
            every: r.every,
            samples: r.samples,
            kind,
            tmp: guard,
            rows: 0,
        })
    }

    /// Computes the derived columns of block `b` in parallel, as pieces of [`PIECE_ROWS`]
    /// rows in (sample, drone) order, column by column.
    fn convert(&self, b: &RawBlock) -> Vec<Piece> {
        let total = b.samples as usize * self.drones.len();
        (0..total.div_ceil(PIECE_ROWS))
            .into_par_iter()
            .map(|p| self.piece(b, p, false, Vec::new()))
            .collect()
    }

    /// Piece `p` of block `b`: rows `p * PIECE_ROWS..` in (sample, drone) order, either the
    /// derived columns only, column by column (Parquet: the others go straight from the
    /// block), or `row_major`, every column row by row with the status last (NPY); its values
    /// in `reuse`'s allocation.
    fn piece(&self, b: &RawBlock, p: usize, row_major: bool, reuse: Vec<f32>) -> Piece {
        let (src, derived) = (&self.src, &self.derived);
        let nd = self.model.state_dim();
        let raw = raw_width(self.model);
        let n = self.drones.len();
        let nc = self.ncols;
        let total = b.samples as usize * n;
        let r0 = p * PIECE_ROWS;
        let len = PIECE_ROWS.min(total - r0);
        // Output column of each derived value.
        let der_at: Vec<usize> = (0..src.len())
            .filter(|&c| matches!(src[c], Src::Derived(_)))
            .collect();
        // Every value of the piece is written below: a reused buffer needs no zeroing.
        let mut values = reuse;
        let width = if row_major { nc + 1 } else { der_at.len() };
        values.truncate(len * width);
        values.resize(len * width, 0.0);
        let (k0, j0) = (r0 / n, r0 % n);
        // Rows (k, j) of the piece, in runs of one sample.
        let runs = {
            let mut v = Vec::new();
            let (mut k, mut j, mut t) = (k0, j0, 0);
            while t < len {
                let m = (n - j).min(len - t);
                v.push((k, j, t, m));
                t += m;
                (k, j) = (k + 1, 0);
            }
            v
        };
        if row_major {
            // The copies are a transpose: each value's run is read contiguously and spread
            // over a tile of rows in L1 (stores spread over the whole piece would each go to
            // L2), copied out whole; the derived values' slots get theirs below. The status
            // is the last value.
            let status = Src::Raw(nd + RAW_STATUS);
            let copies: Vec<(usize, usize, f32)> = src
                .iter()
                .chain([&status])
                .enumerate()
                .filter_map(|(c, s)| match *s {
                    Src::Raw(f) => Some((c, f, 1.0)),
                    Src::Neg(f) => Some((c, f, -1.0)),
                    Src::Derived(_) => None,
                })
                .collect();
            let mut tile = [0f32; TILE_ROWS * MAX_ROW];
            for &(k, j, t, m) in &runs {
                for q0 in (0..m).step_by(TILE_ROWS) {
                    let tm = TILE_ROWS.min(m - q0);
                    let tile = &mut tile[..tm * width];
                    for &(c, f, sign) in &copies {
                        let from = &b.data[(k * raw + f) * n + j + q0..][..tm];
                        for (row, &v) in tile.chunks_exact_mut(width).zip(from) {
                            row[c] = sign * v;
                        }
                    }
                    values[(t + q0) * width..][..tm * width].copy_from_slice(tile);
                }
            }
        }
        if !der_at.is_empty() {
            let mut rawrow = [0f32; MAX_ROW];
            let mut row = [0f32; MAX_ROW];
            let nder = der_at.len();
            for &(k, j, t, m) in &runs {
                for q in 0..m {
                    for (f, v) in rawrow[..raw].iter_mut().enumerate() {
                        *v = b.data[(k * raw + f) * n + j + q];
                    }
                    fill_row(self.model, derived, &rawrow[..raw], &mut row[..nder]);
                    let tt = t + q;
                    for (i, &c) in der_at.iter().enumerate() {
                        if row_major {
                            values[tt * width + c] = row[i];
                        } else {
                            values[i * len + tt] = row[i];
                        }
                    }
                }
            }
        }
        Piece { len, values }
    }

    /// Converts and writes one block: one Parquet row group, its columns encoded in parallel,
    /// or the next rows of the NPY array. Returns the block's buffer, for the engine to fill
    /// with a later block.
    pub fn write(&mut self, b: RawBlock) -> Result<Vec<f32>> {
        let raw = raw_width(self.model);
        let n = self.drones.len();
        let s = b.samples as usize;
        if b.data.len() != n * s * raw {
            return Err(Error::LengthMismatch {
                field: "recorded block".into(),
                expected: n * s * raw,
                got: b.data.len(),
            });
        }
        let total = s * n;
        if matches!(self.kind, Kind::Npz(_)) {
            // Rows are written a few pieces at a time, each while it is still in cache, through
            // recycled buffers, straight past the BufWriter (pieces exceed its capacity):
            // converting the whole block first costs more memory traffic than the conversion.
            // Copies are a transpose, cheap enough for the writer thread alone; the derived
            // NED / FRD views (f64 trigonometry per row) take a piece per thread.
            let batch = match self.derived.is_empty() {
                true => 1,
                false => rayon::current_num_threads().max(1),
            };
            let count = total.div_ceil(PIECE_ROWS);
            let mut spare: Vec<Vec<f32>> = Vec::new();
            for first in (0..count).step_by(batch) {
                let ids: Vec<(usize, Vec<f32>)> = (first..count.min(first + batch))
                    .map(|p| (p, spare.pop().unwrap_or_default()))
                    .collect();
                let make = |(p, buf)| self.piece(&b, p, true, buf);
                // A lone piece stays on the writer thread, off the simulation's pool.
                let pieces: Vec<Piece> = if ids.len() == 1 {
                    ids.into_iter().map(make).collect()
                } else {
                    ids.into_par_iter().map(make).collect()
                };
                let Kind::Npz(z) = &mut self.kind else {
                    unreachable!("checked above")
                };
                for piece in pieces {
                    z.zip()
                        .write_all(bytemuck::cast_slice(&piece.values))
                        .map_err(|e| Error::io(self.tmp.path(), e))?;
                    spare.push(piece.values);
                }
            }
            self.rows += total as u64;
            return Ok(b.data);
        }
        // Parquet. Copies go straight from the block into the column writers; the derived
        // columns through pieces computed in parallel.
        let pieces = match self.derived.is_empty() {
            true => Vec::new(),
            false => self.convert(&b),
        };
        let nd = self.model.state_dim();
        let (every, dt, first) = (self.every, self.dt, b.first);
        let step_of = |k: usize| (first + k as u32) * every;
        let Kind::Parquet {
            writer,
            props,
            drone,
            draws,
            chunks,
        } = &mut self.kind
        else {
            unreachable!("NPY rows are written above")
        };
        let src = &self.src;
        let data = &b.data;
        let run = |k: usize, f: usize| &data[(k * raw + f) * n..][..n];
        let status: Vec<i32> = (0..s)
            .flat_map(|k| run(k, nd + RAW_STATUS).iter())
            .map(|&x| x as i32)
            .collect();
        // Every column chunk of the row group encoded in parallel into memory, straight from
        // the block's runs of one sample (or the pieces' column slices): typed column writers
        // take the slices as they are, where Arrow arrays would first gather every value
        // through an index vector.
        let descr = writer.schema_descr();
        let tmp = self.tmp.path();
        // None yet at the first block (or lost by an earlier error): those start empty.
        let mut bufs = std::mem::take(chunks);
        let first_draw = 4 + self.ncols;
        bufs.resize_with(first_draw + draws.len(), Vec::new);
        let draws = &*draws;
        // Only the block of sample 0 (step 0) carries the per-drone values, on its first `n`
        // rows; every other row holds nulls, one definition level each.
        let nulls = vec![0i16; n];
        let encoded = bufs
            .into_par_iter()
            .enumerate()
            .map(
                |(c, mut buf)| -> parquet::errors::Result<(Vec<u8>, ColumnCloseResult)> {
                    // Room for the chunk uncompressed: growing by doubling would copy it again.
                    let width = if c == 1 { 8 } else { 4 };
                    buf.clear();
                    buf.reserve(total * width + (64 << 10));
                    let mut sink = TrackedWrite::new(buf);
                    let close = {
                        let pages = Box::new(SerializedPageWriter::new(&mut sink));
                        let mut w = get_column_writer(descr.column(c), props.clone(), pages);
                        match (c, &mut w) {
                            (c, w) if c >= first_draw => {
                                let v = &draws[c - first_draw];
                                let k0 = match first {
                                    0 => {
                                        let def: Vec<i16> =
                                            v.iter().map(|x| i16::from(x.is_some())).collect();
                                        let present = v.iter().flatten();
                                        match w {
                                            ColumnWriter::DoubleColumnWriter(w) => {
                                                let x: Vec<f64> = present.copied().collect();
                                                w.write_batch(&x, Some(&def), None)?;
                                            }
                                            ColumnWriter::Int32ColumnWriter(w) => {
                                                // Rotor (UInt8) or step (UInt32) as INT32 bits.
                                                let x: Vec<i32> =
                                                    present.map(|&x| x as u32 as i32).collect();
                                                w.write_batch(&x, Some(&def), None)?;
                                            }
                                            _ => unreachable!("the schema built in create"),
                                        }
                                        1
                                    }
                                    _ => 0,
                                };
                                for _ in k0..s {
                                    match w {
                                        ColumnWriter::DoubleColumnWriter(w) => {
                                            w.write_batch(&[], Some(&nulls), None)?;
                                        }
                                        ColumnWriter::Int32ColumnWriter(w) => {
                                            w.write_batch(&[], Some(&nulls), None)?;
                                        }
                                        _ => unreachable!("the schema built in create"),
                                    }
                                }
                            }
                            (0, ColumnWriter::Int32ColumnWriter(w)) => {
                                // UInt32 as its INT32 bit pattern, as Parquet stores it.
                                for k in 0..s {
                                    w.write_batch(&vec![step_of(k) as i32; n], None, None)?;
                                }
                            }
                            (1, ColumnWriter::DoubleColumnWriter(w)) => {
                                for k in 0..s {
                                    w.write_batch(&vec![step_of(k) as f64 * dt; n], None, None)?;
                                }
                            }
                            (2, ColumnWriter::Int32ColumnWriter(w)) => {
                                for _ in 0..s {
                                    w.write_batch(drone, None, None)?;
                                }
                            }
                            (3, ColumnWriter::Int32ColumnWriter(w)) => {
                                w.write_batch(&status, None, None)?;
                            }
                            (_, ColumnWriter::FloatColumnWriter(w)) => match src[c - 4] {
                                Src::Raw(f) => {
                                    for k in 0..s {
                                        w.write_batch(run(k, f), None, None)?;
                                    }
                                }
                                Src::Neg(f) => {
                                    let mut v = vec![0f32; n];
                                    for k in 0..s {
                                        v.iter_mut().zip(run(k, f)).for_each(|(o, &x)| *o = -x);
                                        w.write_batch(&v, None, None)?;
                                    }
                                }
                                Src::Derived(i) => {
                                    for p in &pieces {
                                        let v = &p.values[i * p.len..(i + 1) * p.len];
                                        w.write_batch(v, None, None)?;
                                    }
                                }
                            },
                            _ => unreachable!("the schema built in create"),
                        }
                        w.close()?
                    };
                    Ok((sink.into_inner()?, close))
                },
            )
            .collect::<parquet::errors::Result<Vec<_>>>()
            .map_err(|e| parquet_io(tmp, e))?;
        drop(pieces);
        let mut rg = writer.next_row_group().map_err(|e| parquet_io(tmp, e))?;
        for (buf, close) in encoded {
            rg.append_column(&Chunk(&buf), close)
                .map_err(|e| parquet_io(tmp, e))?;
            chunks.push(buf);
        }
        rg.close().map_err(|e| parquet_io(tmp, e))?;
        self.rows += total as u64;
        Ok(b.data)
    }

    /// Completes the file under its temporary name; [`Finished::publish`] gives it its final
    /// name once the rest of the run has succeeded. A writer that did not get every row returns
    /// an error. The file is not synced: the rename protects against a killed run, and an fsync
    /// would tie every run to the disk's speed (313 MB/s here against 4 GB/s into the page
    /// cache). On an error the temporary file is removed (as it is when the writer is dropped
    /// unfinished); only a killed run leaves one behind.
    pub fn finish(self) -> Result<Finished> {
        let expected = self.drones.len() as u64 * self.samples as u64;
        if self.rows != expected {
            return Err(Error::LengthMismatch {
                field: format!("{} rows", self.path.display()),
                expected: expected as usize,
                got: self.rows as usize,
            });
        }
        let tmp = self.tmp.path();
        match self.kind {
            Kind::Parquet { writer, .. } => {
                let mut inner = writer.into_inner().map_err(|e| parquet_io(tmp, e))?;
                inner.flush().map_err(|e| Error::io(tmp, e))?;
            }
            Kind::Npz(mut z) => z.finish(tmp)?,
        }
        Ok(Finished {
            tmp: self.tmp,
            path: self.path,
            rows: self.rows,
        })
    }
}

/// A temporary file, removed when dropped unless [`Self::keep`] has taken it: an unfinished
/// or unpublished dataset (an error in the engine, the writer or the rest of the run) leaves no
/// temporary file; only a killed run does.
#[derive(Debug)]
struct TmpFile(Option<PathBuf>);

impl TmpFile {
    fn path(&self) -> &Path {
        self.0.as_deref().expect("a temporary file until kept")
    }

    fn keep(mut self) {
        self.0 = None;
    }
}

impl Drop for TmpFile {
    fn drop(&mut self) {
        if let Some(p) = &self.0 {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// A complete dataset still under its temporary name.
#[derive(Debug)]
pub struct Finished {
    tmp: TmpFile,
    path: PathBuf,
    rows: u64,
}

impl Finished {
    /// Rows written (drones x samples).
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Renames the file to its final name; returns that path and the row count.
    pub fn publish(self) -> Result<(PathBuf, u64)> {
        std::fs::rename(self.tmp.path(), &self.path).map_err(|e| Error::io(&self.path, e))?;
        self.tmp.keep();
        Ok((self.path, self.rows))
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> zip::write::SimpleFileOptions {
        zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(true)
    }

    #[test]
    fn a_failed_completion_abandons_the_archive() {
        // On a full disk: starting or writing the data array fails, and so does completing the
        // archive; by then the file is abandoned, so the zip writer's drop (inside its
        // `finish`) does not try again on the file and print its failure.
        let path = Path::new("/dev/full");
        let file = File::options().write(true).open(path).expect("/dev/full");
        let mut npz = Npz::new(BufWriter::with_capacity(4096, file));
        let started = npz.zip().start_file("data.npy", opts());
        let written = started
            .map_err(std::io::Error::other)
            .and_then(|()| npz.zip().write_all(&[0u8; 1 << 16]));
        assert!(written.is_err(), "the disk is full");
        let err = npz
            .finish(path)
            .expect_err("completing on a full disk fails");
        assert!(
            matches!(&err, Error::Io { path: p, .. } if p == path),
            "an Io error naming the file: {err}"
        );
        assert_eq!(
            npz.state.load(Ordering::Relaxed),
            GONE,
            "abandoned by the failure"
        );
    }

    #[test]
    fn an_archive_dropped_unfinished_writes_no_directory() {
        let path = std::env::temp_dir().join(format!("quadbatch-npz-drop-{}", std::process::id()));
        let file = File::create(&path).expect("temporary file");
        let mut npz = Npz::new(BufWriter::new(file));
        npz.zip().start_file("data.npy", opts()).expect("start");
        npz.zip().write_all(&[7u8; 1000]).expect("write");
        drop(npz);
        let bytes = std::fs::read(&path).expect("read back");
        std::fs::remove_file(&path).expect("remove");
        let has = |sig: &[u8]| bytes.windows(sig.len()).any(|w| w == sig);
        assert!(has(b"PK\x03\x04"), "the entry's local header was written");
        assert!(
            !has(b"PK\x01\x02") && !has(b"PK\x05\x06"),
            "no central directory after an unfinished archive's drop"
        );
    }
}
