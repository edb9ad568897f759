//! Trajectory recording: on every engine a recorded sample is the state a run stopped at that
//! step ends with (bit for bit), recording changes no outcome, the Parquet file reads back equal
//! to the rows the engine produced, the NPZ arrays have the documented header and shape, the
//! recorded sample does not depend on shards, and a failing disk is a typed error naming the
//! file while nothing appears under the final name.
//!
//! GPU cases run on whatever adapter wgpu finds (lavapipe in CI) and print one line and return
//! without one, unless QUADBATCH_REQUIRE_GPU=1.

use crate::common::{TempDir, context, lock};
use arrow_array::{Array, Float32Array, Float64Array, RecordBatch, UInt8Array, UInt32Array};
use quadbatch::ModelKind;
use quadbatch::backend::gpu::GpuContext;
use quadbatch::engine::Engine;
use quadbatch::mc::record::{self, RawBlock};
use quadbatch::mc::{self, DroneOutcome, Plan, Status};
use quadbatch::scenario::{FieldGroup, Record, RecordCompression, RecordFormat, Scenario};
use std::io::Read;
use std::path::Path;

/// The robustness study with a dead rotor for a third of the drones and random impulses, so
/// that rows after events (frozen drones) are exercised.
fn study(model: ModelKind, every: u32, fraction: f64, format: RecordFormat) -> Scenario {
    let faults = r#"rotor_failure = { rotor = "random", time = { dist = "uniform", min = 0.2, max = 0.8 }, probability = 0.35 }"#;
    let mut s = crate::common::robustness_with(1.0, 0.05, faults, "recorded");
    s.sim.model = model;
    s.sim.duration = 1.2;
    s.record = Some(Record {
        every,
        fraction,
        format,
        fields: FieldGroup::ALL.to_vec(),
        compression: RecordCompression::Zstd,
        zstd_level: None,
    });
    s
}

fn plan(s: &Scenario, drones: u64) -> Plan {
    Plan::new(s, Some(drones), None).unwrap_or_else(|e| panic!("plan: {e}"))
}

/// `plan` with blocks of at most `bytes` of raw values, so that a run spans many blocks.
fn plan_blocks(s: &Scenario, drones: u64, bytes: usize) -> Plan {
    let mut p = plan(s, drones);
    p.record.as_mut().expect("recording plan").block_bytes = bytes;
    p
}

/// Outcomes and the recorded raw rows, assembled `[drone][sample][raw]`.
fn record_run(p: &Plan, engine: &Engine) -> (Vec<DroneOutcome>, Vec<f32>) {
    let _guard = engine.is_gpu().then(lock);
    record_with(p, |sink| {
        mc::simulate(p, 0..p.drones, engine, &|_| {}, Some(sink))
            .unwrap_or_else(|e| panic!("{}: {e}", engine.name()))
    })
}

/// The outcomes of `run` (a run of `p` handing its blocks to the sink it is given) and the
/// recorded raw rows, assembled `[drone][sample][raw]`. Every block gets a recycled buffer full
/// of NaN: a value the engine fails to write shows.
fn record_with(
    p: &Plan,
    run: impl FnOnce(&mut record::Sink<'_>) -> Vec<DroneOutcome>,
) -> (Vec<DroneOutcome>, Vec<f32>) {
    let mut blocks: Vec<RawBlock> = Vec::new();
    let mut sink = |b: RawBlock| {
        let spare = vec![f32::NAN; b.data.len()];
        blocks.push(b);
        Ok(Some(spare))
    };
    let out = run(&mut sink);
    let r = p.record.as_ref().expect("recording plan");
    let raw = record::raw_width(p.model);
    let drones = p.recorded_in(0..p.drones).len();
    let samples = r.samples as usize;
    let mut all = vec![f32::NAN; drones * samples * raw];
    let mut next = 0;
    for b in &blocks {
        assert_eq!(b.first, next, "blocks arrive in sample order");
        let bs = b.samples as usize;
        assert_eq!(b.data.len(), drones * bs * raw, "block size");
        // Blocks are [sample][value][drone]; `all` is [drone][sample][value].
        for j in 0..drones {
            for k in 0..bs {
                for f in 0..raw {
                    all[(j * samples + b.first as usize + k) * raw + f] =
                        b.data[(k * raw + f) * drones + j];
                }
            }
        }
        next += b.samples;
    }
    assert_eq!(next, r.samples, "every sample arrived");
    (out, all)
}

/// Asserts that some chunk of 4 of drones `0..n` of `p` has no recorded drone (the GPU skips
/// such a chunk's copy; the cases that split into chunks of 4 cover it).
fn assert_a_chunk_of_4_records_nothing(p: &Plan, n: u64) {
    let ids = p.recorded_in(0..n);
    assert!(
        (0..n)
            .step_by(4)
            .any(|c| !ids.iter().any(|&i| i / 4 == c / 4)),
        "some chunk of 4 has no recorded drone"
    );
}

fn run_plain(p: &Plan, engine: &Engine) -> Vec<DroneOutcome> {
    let _guard = engine.is_gpu().then(lock);
    mc::simulate(p, 0..p.drones, engine, &|_| {}, None)
        .unwrap_or_else(|e| panic!("{}: {e}", engine.name()))
}

/// Sample `k` of a run is what a run of `k every` steps ends with: same engine, same bits.
fn check_samples_against_short_runs(model: ModelKind, engine: &Engine) {
    // 1200 steps: 18 samples, the last 10 steps short; blocks of 4 samples (the last of 2).
    let every = 70;
    let s = study(model, every, 0.6, RecordFormat::Parquet);
    let raw = record::raw_width(model);
    let p = plan_blocks(&s, 48, 4 * 48 * raw * 4);
    let (outcomes, rows) = record_run(&p, engine);
    assert_eq!(
        outcomes,
        run_plain(&p, engine),
        "{}: recording changes no outcome",
        engine.name()
    );
    let failed = outcomes
        .iter()
        .filter(|o| o.status != Status::Success)
        .count();
    assert!(failed > 0, "the study has events (got none of 48)");
    let ids = p.recorded_in(0..p.drones);
    let r = p.record.as_ref().expect("recording plan");
    assert_eq!(r.samples, 18, "ceil(1200 / 70) samples");
    let nd = model.state_dim();
    let samples = r.samples as usize;
    // Sample 0 is the initial state; the motors start at the first command, so the speed
    // equals it.
    for (j, &i) in ids.iter().enumerate() {
        let row = &rows[j * samples * raw..(j * samples + 1) * raw];
        let x0 = p.setup(i).expect("setup").initial_state(model);
        for (c, (got, want)) in row[..nd].iter().zip(&x0).enumerate() {
            assert_eq!(
                got.to_bits(),
                (*want as f32).to_bits(),
                "drone {i} sample 0 state[{c}]"
            );
        }
        for m in 0..4 {
            assert_eq!(
                row[nd + record::RAW_CMD + m].to_bits(),
                row[nd + record::RAW_ACT + m].to_bits(),
                "drone {i} sample 0: speed {m} = command"
            );
        }
    }
    for k in [1u32, 7, 15, r.samples - 1] {
        let mut short = s.clone();
        short.sim.duration = (k * every) as f64 * s.sim.dt;
        short.record = None;
        let sp = plan(&short, 48);
        assert_eq!(sp.steps, k * every, "short run length");
        let end = run_plain(&sp, engine);
        for (j, &i) in ids.iter().enumerate() {
            let row = &rows[(j * samples + k as usize) * raw..(j * samples + k as usize + 1) * raw];
            let o = &end[i as usize];
            for (c, (got, want)) in row[..nd].iter().zip(&o.state).enumerate() {
                assert_eq!(
                    got.to_bits(),
                    (*want as f32).to_bits(),
                    "{} model {model}: drone {i} sample {k} state[{c}]",
                    engine.name()
                );
            }
            // A drone that flew the short run to its end (a success there) is still flying at
            // that sample of the long run: the dataset's code 0.
            let want = match o.status {
                Status::Success => Status::Active,
                s => s,
            };
            assert_eq!(
                row[nd + record::RAW_STATUS] as u32,
                want.code(),
                "{} model {model}: drone {i} sample {k} status",
                engine.name()
            );
        }
    }
}

#[test]
fn recorded_samples_are_the_states_of_shorter_runs_on_cpu_and_reference() {
    for model in [ModelKind::Q, ModelKind::A, ModelKind::B] {
        check_samples_against_short_runs(model, &Engine::Cpu);
    }
    check_samples_against_short_runs(ModelKind::Q, &Engine::Reference);
}

#[test]
fn recorded_samples_are_the_states_of_shorter_runs_on_gpu() {
    let Some(ctx) = context() else {
        crate::common::skip(crate::common::NO_ADAPTER);
        return;
    };
    for model in [ModelKind::Q, ModelKind::A, ModelKind::B] {
        check_samples_against_short_runs(model, &Engine::Gpu(ctx.clone()));
    }
}

#[test]
fn gpu_recording_in_chunks_and_blocks_changes_no_bit() {
    let Some(ctx) = context() else {
        crate::common::skip(crate::common::NO_ADAPTER);
        return;
    };
    let s = study(ModelKind::Q, 10, 0.3, RecordFormat::Parquet);
    let raw = record::raw_width(ModelKind::Q);
    let p = plan_blocks(&s, 70, 5 * 70 * raw * 4);
    assert_a_chunk_of_4_records_nothing(&p, 70);
    let ids = p.recorded_in(0..70);
    let (whole, rows) = record_run(&p, &Engine::Gpu(ctx.clone()));
    let _g = lock();
    let mut blocks: Vec<RawBlock> = Vec::new();
    let mut sink = |b: RawBlock| {
        blocks.push(b);
        Ok(None)
    };
    // Chunks of 4 drones, 12 drone-steps per dispatch: 3 steps of a chunk per dispatch, so
    // each 10-step sample spans 4 dispatches and only the first may write its row.
    let chunked = quadbatch::engine::gpu::run_split(
        &ctx,
        &p,
        0..70,
        Some(4),
        Some(12),
        &|_| {},
        Some(&mut sink),
    )
    .expect("chunked run");
    assert_eq!(
        whole, chunked,
        "outcomes in chunks of 4, 3 steps per dispatch"
    );
    let samples = p.record.as_ref().expect("plan").samples as usize;
    let n = ids.len();
    assert!(blocks.len() > 1, "several blocks");
    for b in &blocks {
        for j in 0..n {
            for k in 0..b.samples as usize {
                for f in 0..raw {
                    let got = b.data[(k * raw + f) * n + j];
                    let want = rows[(j * samples + b.first as usize + k) * raw + f];
                    assert_eq!(
                        got.to_bits(),
                        want.to_bits(),
                        "drone {j} sample {} value {f} in chunks of 4, split dispatches",
                        b.first as usize + k
                    );
                }
            }
        }
    }
}

fn read_parquet(path: &Path) -> (Vec<RecordBatch>, serde_json::Value) {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let b = ParquetRecordBatchReaderBuilder::try_new(f).expect("parquet reader");
    let meta = b
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == "quadbatch"))
        .and_then(|k| k.value.clone())
        .expect("quadbatch metadata");
    let batches = b
        .build()
        .expect("reader")
        .collect::<Result<Vec<_>, _>>()
        .expect("batches");
    (
        batches,
        serde_json::from_str(&meta).expect("metadata is JSON"),
    )
}

/// The codec of every column chunk of the Parquet file at `path`.
fn parquet_codecs(path: &Path) -> Vec<parquet::basic::Compression> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let r = SerializedFileReader::new(f).expect("parquet file");
    r.metadata()
        .row_groups()
        .iter()
        .flat_map(|g| g.columns().iter().map(|c| c.compression()))
        .collect()
}

#[test]
fn the_zstd_level_reaches_the_encoder_and_changes_no_value() {
    // A fast level skips the entropy coding of literals (a larger file), a high one searches
    // harder (a smaller one); the rows read back the same at every level.
    let s = study(ModelKind::Q, 5, 0.5, RecordFormat::Parquet);
    let mut files = Vec::new();
    for level in [-5, 1, 19] {
        let mut s = s.clone();
        s.record.as_mut().expect("record").zstd_level = Some(level);
        let p = plan(&s, 64);
        let dir = TempDir::new("record-zstd-level");
        let report = mc::run_to_dir(
            &p,
            &Engine::Cpu,
            dir.path(),
            &mc::RunOptions {
                range: 0..64,
                overwrite: false,
                ..mc::RunOptions::new(&p)
            },
        )
        .expect("run");
        let (path, _) = report.dataset.expect("a dataset");
        let bytes = std::fs::metadata(&path).expect("file").len();
        let (batches, _) = read_parquet(&path);
        files.push((level, bytes, batches, dir));
    }
    for w in files.windows(2) {
        assert!(
            w[0].1 > w[1].1,
            "level {} ({} B) larger than level {} ({} B)",
            w[0].0,
            w[0].1,
            w[1].0,
            w[1].1
        );
        assert_eq!(
            w[0].2, w[1].2,
            "levels {} and {}: same rows",
            w[0].0, w[1].0
        );
    }
}

fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> &'a T {
    b.column_by_name(name)
        .unwrap_or_else(|| panic!("column {name}"))
        .as_any()
        .downcast_ref()
        .unwrap_or_else(|| panic!("column {name} has another type"))
}

fn f32_col<'a>(b: &'a RecordBatch, name: &str) -> &'a Float32Array {
    col(b, name)
}

#[test]
fn parquet_reads_back_equal_to_the_engine_rows() {
    let dir = TempDir::new("record-parquet");
    let s = study(ModelKind::Q, 25, 0.5, RecordFormat::Parquet);
    let p = plan(&s, 100);
    let (_, rows) = record_run(&p, &Engine::Cpu);
    let report = mc::run_to_dir(
        &p,
        &Engine::Cpu,
        dir.path(),
        &mc::RunOptions {
            range: 0..100,
            overwrite: false,
            ..mc::RunOptions::new(&p)
        },
    )
    .expect("run");
    let (path, n_rows) = report.dataset.expect("a dataset");
    assert_eq!(path, dir.path().join(record::PARQUET), "file name");
    let ids = p.recorded_in(0..100);
    let r = p.record.as_ref().expect("plan");
    let samples = r.samples as usize;
    assert_eq!(
        n_rows,
        (ids.len() * samples) as u64,
        "rows = drones x samples"
    );
    let (batches, meta) = read_parquet(&path);
    assert_eq!(
        meta["scenario_toml"], s.source,
        "scenario text in the metadata"
    );
    assert_eq!(meta["seed"], p.seed, "seed");
    assert_eq!(
        meta["quadbatch_version"],
        env!("CARGO_PKG_VERSION"),
        "version"
    );
    assert_eq!(meta["backend"], "cpu", "backend");
    assert!(
        meta["git_revision"].as_str().is_some_and(|g| !g.is_empty()),
        "git revision: {}",
        meta["git_revision"]
    );
    let raw = record::raw_width(p.model);
    let nd = p.model.state_dim();
    let eps = f32::EPSILON;
    let mut row = 0usize;
    for b in &batches {
        let step: &UInt32Array = col(b, "step");
        let time: &Float64Array = col(b, "time_s");
        let drone: &UInt32Array = col(b, "drone");
        let status: &UInt8Array = col(b, "status");
        let state: Vec<&Float32Array> = p
            .model
            .state_names()
            .iter()
            .map(|n| f32_col(b, &format!("state_{n}")))
            .collect();
        let quat = ["quat_w", "quat_x", "quat_y", "quat_z"].map(|n| f32_col(b, n));
        let pos = ["pos_n", "pos_e", "pos_d"].map(|n| f32_col(b, n));
        let cmd =
            ["motor_cmd_1", "motor_cmd_2", "motor_cmd_3", "motor_cmd_4"].map(|n| f32_col(b, n));
        let act = ["motor_1", "motor_2", "motor_3", "motor_4"].map(|n| f32_col(b, n));
        let sp = ["setpoint_n", "setpoint_e", "setpoint_d"].map(|n| f32_col(b, n));
        let tilt = f32_col(b, "tilt");
        for i in 0..b.num_rows() {
            let (k, j) = (row / ids.len(), row % ids.len());
            assert_eq!(
                step.value(i),
                k as u32 * r.every,
                "row {row}: (sample, drone) order"
            );
            assert_eq!(
                time.value(i),
                (k as u32 * r.every) as f64 * p.dt,
                "row {row}: time"
            );
            assert_eq!(drone.value(i) as u64, ids[j], "row {row}: drone");
            let src = &rows[(j * samples + k) * raw..(j * samples + k + 1) * raw];
            for c in 0..nd {
                assert_eq!(
                    state[c].value(i).to_bits(),
                    src[c].to_bits(),
                    "row {row} state[{c}]"
                );
            }
            for c in 0..3 {
                assert_eq!(
                    pos[c].value(i),
                    src[c],
                    "row {row}: model q's position is its state"
                );
                assert_eq!(
                    sp[c].value(i),
                    src[nd + record::RAW_SETPOINT + c],
                    "row {row} setpoint"
                );
            }
            for m in 0..4 {
                assert_eq!(
                    cmd[m].value(i),
                    src[nd + record::RAW_CMD + m],
                    "row {row} command"
                );
                assert_eq!(
                    act[m].value(i),
                    src[nd + record::RAW_ACT + m],
                    "row {row} speed"
                );
            }
            assert_eq!(
                status.value(i) as f32,
                src[nd + record::RAW_STATUS],
                "row {row} status"
            );
            // The quaternion goes through a rotation matrix in f64 and back: a few f32
            // roundings of unit-size values; the sign is fixed by w >= 0.
            // Model q stores (qx, qy, qz, qw); the columns are (w, x, y, z).
            let q: [f32; 4] = [src[9], src[6], src[7], src[8]];
            let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
            for m in 0..4 {
                assert!(
                    (quat[m].value(i) - sign * q[m]).abs() <= 8.0 * eps,
                    "row {row} quaternion[{m}]: {} vs {}",
                    quat[m].value(i),
                    sign * q[m]
                );
            }
            // acos is ill-conditioned near 0: compare cosines (body z against the vertical).
            let cos_tilt = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]);
            assert!(
                (tilt.value(i).cos() - cos_tilt).abs() <= 8.0 * eps,
                "row {row} tilt"
            );
            row += 1;
        }
    }
    assert_eq!(row as u64, n_rows, "every row read back");
}

fn zip_entry(path: &Path, name: &str) -> Vec<u8> {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut z = zip::ZipArchive::new(f).expect("a zip archive");
    let mut e = z.by_name(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let mut v = Vec::new();
    e.read_to_end(&mut v).expect("read entry");
    v
}

/// Header dict and data offset of an NPY file.
fn npy_header(bytes: &[u8]) -> (String, usize) {
    assert_eq!(&bytes[..6], b"\x93NUMPY", "NPY magic");
    assert_eq!(bytes[6], 2, "NPY format version 2");
    let len = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
    assert_eq!((12 + len) % 64, 0, "the data starts 64-byte aligned");
    (
        String::from_utf8(bytes[12..12 + len].to_vec()).expect("ascii header"),
        12 + len,
    )
}

#[test]
fn npz_has_the_documented_header_shape_and_values() {
    // Copy-only groups: the NPZ transpose (one piece at a time) and the Parquet column runs,
    // at one of zstd's fast levels (no entropy coding of literals).
    check_npz_against_parquet(
        ModelKind::A,
        vec![
            FieldGroup::State,
            FieldGroup::MotorCommands,
            FieldGroup::Setpoint,
        ],
        Some(-5),
    );
    // Every group, on every model: copies of the state (model B: sign flips of it) where the
    // NED view takes the state as it is, the rest of the views computed row by row, a piece
    // per thread in the NPZ writer, column-major pieces for Parquet, at the default level.
    for model in [ModelKind::A, ModelKind::B, ModelKind::Q] {
        check_npz_against_parquet(model, FieldGroup::ALL.to_vec(), None);
    }
    // Copies and sign flips only (model B's Z-up position and velocity), nothing per row: the
    // NPZ transpose and the Parquet columns negate on the way.
    check_npz_against_parquet(
        ModelKind::B,
        vec![
            FieldGroup::Position,
            FieldGroup::Velocity,
            FieldGroup::MotorSpeeds,
        ],
        None,
    );
}

/// The NPZ file of a study of `model` recording `fields`: header, shape, indices, values equal
/// to [`record::row_values`] of the engine's raw rows and to the Parquet file of the same
/// study. 400 samples of ~24 drones (41 or 42 raw values a row) in blocks of 1 MiB (~6300
/// rows): two blocks, the first written as two pieces of rows (4096 each at most), piece and
/// block ends inside a sample. The Parquet file is written at `zstd_level`.
fn check_npz_against_parquet(model: ModelKind, fields: Vec<FieldGroup>, zstd_level: Option<i32>) {
    let mut s = study(model, 3, 0.4, RecordFormat::Npy);
    s.record.as_mut().expect("record").fields = fields.clone();
    let p = plan_blocks(&s, 60, 1 << 20);
    assert_eq!(p.record.as_ref().expect("plan").samples, 400, "samples");
    let rows_per_block = (1 << 20) / (record::raw_width(model) * 4);
    assert!(
        (4096..400 * p.recorded_in(0..60).len()).contains(&rows_per_block),
        "more than one piece per block, more than one block"
    );
    let dir = TempDir::new("record-npz");
    mc::run_to_dir(
        &p,
        &Engine::Cpu,
        dir.path(),
        &mc::RunOptions {
            range: 0..60,
            overwrite: false,
            ..mc::RunOptions::new(&p)
        },
    )
    .expect("run");
    let mut sp = s.clone();
    sp.record.as_mut().expect("record").format = RecordFormat::Parquet;
    sp.record.as_mut().expect("record").zstd_level = zstd_level;
    let pp = plan_blocks(&sp, 60, 1 << 20);
    let dir2 = TempDir::new("record-npz-parquet");
    mc::run_to_dir(
        &pp,
        &Engine::Cpu,
        dir2.path(),
        &mc::RunOptions {
            range: 0..60,
            overwrite: false,
            ..mc::RunOptions::new(&pp)
        },
    )
    .expect("run");
    let path = dir.path().join(record::NPZ);
    let ids = p.recorded_in(0..60);
    let samples = p.record.as_ref().expect("plan").samples as usize;
    let cols = record::columns(&p);
    let data = zip_entry(&path, "data.npy");
    let (h, at) = npy_header(&data);
    let shape = format!("({}, {}, {})", samples, ids.len(), cols.len() + 1);
    assert!(h.contains("'descr': '<f4'"), "f32 little-endian: {h}");
    assert!(h.contains("'fortran_order': False"), "C order: {h}");
    assert!(
        h.contains(&format!("'shape': {shape}")),
        "shape {shape}: {h}"
    );
    assert!(h.ends_with('\n'), "header ends with a newline");
    assert_eq!(
        data.len() - at,
        samples * ids.len() * (cols.len() + 1) * 4,
        "data bytes"
    );
    let (fh, _) = npy_header(&zip_entry(&path, "fields.npy"));
    assert!(
        fh.contains(&format!("'shape': ({},)", cols.len() + 1)),
        "fields: {fh}"
    );
    let (dh, dat) = npy_header(&zip_entry(&path, "drone.npy"));
    assert!(dh.contains("'descr': '<u8'"), "drone indices u64: {dh}");
    let drones = zip_entry(&path, "drone.npy");
    let got: Vec<u64> = drones[dat..]
        .chunks(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    assert_eq!(got, ids, "drone indices");
    // Same values as the Parquet file of the same run, row for row.
    let pq_path = dir2.path().join(record::PARQUET);
    let (batches, _) = read_parquet(&pq_path);
    assert!(
        parquet_codecs(&pq_path)
            .iter()
            .all(|c| matches!(c, parquet::basic::Compression::ZSTD(_))),
        "zstd pages"
    );
    let values: Vec<f32> = data[at..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let width = cols.len() + 1;
    // Every row is the row-by-row definition of its raw values.
    let (_, raw_rows) = record_run(&p, &Engine::Cpu);
    let raw = record::raw_width(model);
    for k in 0..samples {
        for j in 0..ids.len() {
            let want = record::row_values(&p, &raw_rows[(j * samples + k) * raw..][..raw]);
            let row = &values[(k * ids.len() + j) * width..][..width];
            for (c, col) in cols.iter().enumerate() {
                assert_eq!(
                    row[c].to_bits(),
                    want[c].to_bits(),
                    "{model:?} sample {k} drone {j} {}",
                    col.name
                );
            }
        }
    }
    // Copy-only groups are the engine's raw values: which raw value each column copies,
    // spelled out here independently of the writer's mapping.
    let nd = model.state_dim();
    let copied: Option<Vec<usize>> = fields
        .iter()
        .map(|g| match g {
            FieldGroup::State => Some((0..nd).collect::<Vec<_>>()),
            FieldGroup::MotorCommands => Some((0..4).map(|m| nd + record::RAW_CMD + m).collect()),
            FieldGroup::MotorSpeeds => Some((0..4).map(|m| nd + record::RAW_ACT + m).collect()),
            FieldGroup::Setpoint => Some((0..3).map(|m| nd + record::RAW_SETPOINT + m).collect()),
            _ => None,
        })
        .collect::<Option<Vec<_>>>()
        .map(|v| v.concat());
    if let Some(src) = copied {
        for k in 0..samples {
            for j in 0..ids.len() {
                let r = &raw_rows[(j * samples + k) * raw..][..raw];
                let row = &values[(k * ids.len() + j) * width..][..width];
                for (c, &f) in src.iter().enumerate() {
                    assert_eq!(
                        row[c].to_bits(),
                        r[f].to_bits(),
                        "sample {k} drone {j} column {c}"
                    );
                }
                assert_eq!(row[cols.len()], r[nd + record::RAW_STATUS], "status");
            }
        }
    }
    let mut row = 0usize;
    for b in &batches {
        let status: &UInt8Array = col(b, "status");
        for i in 0..b.num_rows() {
            for (c, col) in cols.iter().enumerate() {
                assert_eq!(
                    values[row * width + c].to_bits(),
                    f32_col(b, &col.name).value(i).to_bits(),
                    "row {row} {}",
                    col.name
                );
            }
            assert_eq!(
                values[row * width + cols.len()],
                status.value(i) as f32,
                "status"
            );
            row += 1;
        }
    }
    assert_eq!(row, samples * ids.len(), "rows");
}

#[test]
fn recorded_speeds_follow_the_motor_lag_of_their_step() {
    // Every step recorded: each row's speed is the previous row's moved by the lag towards
    // this row's command, in the twin's f32 arithmetic (the study has no stuck motor).
    let s = study(ModelKind::Q, 1, 0.2, RecordFormat::Parquet);
    let mut s = s;
    s.sim.duration = 0.3;
    let p = plan(&s, 32);
    let (_, rows) = record_run(&p, &Engine::Cpu);
    let raw = record::raw_width(p.model);
    let nd = p.model.state_dim();
    let samples = p.record.as_ref().expect("plan").samples as usize;
    let alpha = p.motor_alpha as f32;
    let ids = p.recorded_in(0..32);
    assert!(!ids.is_empty(), "some drone recorded");
    let mut checked = 0;
    for (j, &i) in ids.iter().enumerate() {
        for k in 1..samples {
            let prev = &rows[(j * samples + k - 1) * raw..][..raw];
            let row = &rows[(j * samples + k) * raw..][..raw];
            if row[nd + record::RAW_STATUS] != 0.0 {
                break;
            }
            for m in 0..4 {
                let (w0, cmd) = (
                    prev[nd + record::RAW_ACT + m],
                    row[nd + record::RAW_CMD + m],
                );
                assert_eq!(
                    row[nd + record::RAW_ACT + m].to_bits(),
                    (w0 + alpha * (cmd - w0)).to_bits(),
                    "drone {i} step {k} motor {m}"
                );
            }
            checked += 1;
        }
    }
    assert!(checked > 100, "rows checked: {checked}");
}

#[test]
fn the_recorded_sample_does_not_depend_on_shards() {
    let s = study(ModelKind::Q, 10, 0.25, RecordFormat::Parquet);
    let p = plan(&s, 20_000);
    let all = p.recorded_in(0..20_000);
    let mut parts = Vec::new();
    for k in 0..3 {
        parts.extend(p.recorded_in(mc::shard_range(20_000, k, 3).expect("shard")));
    }
    assert_eq!(all, parts, "shards record the same drones");
    // Binomial(20000, 0.25): sd 61; 5 sd either side.
    let n = all.len() as f64;
    assert!(
        (n - 5000.0).abs() < 5.0 * 61.3,
        "about a quarter recorded: {n}"
    );
}

#[test]
fn a_full_disk_is_an_io_error_naming_the_file_and_nothing_gets_the_final_name() {
    let dir = TempDir::new("record-full");
    let s = study(ModelKind::Q, 1, 1.0, RecordFormat::Parquet);
    let p = plan(&s, 64);
    let tmp = dir.path().join(format!("{}.partial", record::PARQUET));
    std::os::unix::fs::symlink("/dev/full", &tmp).expect("symlink to /dev/full");
    let ids = p.recorded_in(0..64);
    let meta = serde_json::json!({});
    let mut w = record::DatasetWriter::create(dir.path(), &p, ids, &meta).expect("create");
    let raw = record::raw_width(p.model);
    let per = 4u32;
    let mut first = 0;
    let mut err = None;
    while first < p.record.as_ref().expect("plan").samples {
        let b = RawBlock {
            first,
            samples: per,
            data: vec![0.5; 64 * per as usize * raw],
        };
        if let Err(e) = w.write(b) {
            err = Some(e);
            break;
        }
        first += per;
    }
    let err = match err {
        Some(e) => {
            drop(w);
            e
        }
        None => w.finish().expect_err("writing to a full disk fails"),
    };
    assert!(
        std::fs::symlink_metadata(&tmp).is_err(),
        "the failed writer removed its temporary file"
    );
    match &err {
        quadbatch::Error::Io { path, source } => {
            assert_eq!(path, &tmp, "names the file: {err}");
            assert_eq!(source.raw_os_error(), Some(28), "ENOSPC: {err}");
        }
        other => panic!("expected an Io error, got {other}"),
    }
    assert!(
        !dir.path().join(record::PARQUET).exists(),
        "no final-named file"
    );
    // NPZ of 10 000 drones: its 80 kB drone index array overflows the 64 KiB buffer while
    // the writer is still being created.
    let s = study(ModelKind::Q, 1, 1.0, RecordFormat::Npy);
    let p = plan(&s, 10_000);
    let tmp = dir.path().join(format!("{}.partial", record::NPZ));
    std::os::unix::fs::symlink("/dev/full", &tmp).expect("symlink to /dev/full");
    let err = record::DatasetWriter::create(dir.path(), &p, p.recorded_in(0..10_000), &meta)
        .err()
        .expect("creating on a full disk fails");
    assert!(
        matches!(&err, quadbatch::Error::Io { path, .. } if path == &tmp),
        "an Io error naming the file: {err}"
    );
    assert!(
        std::fs::symlink_metadata(&tmp).is_err(),
        "the failed creation removed its temporary file"
    );
    assert!(
        !dir.path().join(record::NPZ).exists(),
        "no final-named file"
    );
}

/// Recorded rows `[drone][sample][raw]` of `p` on the GPU in chunks of 4 drones and 12
/// drone-steps per dispatch (3 steps of a chunk: a sample's steps span several dispatches),
/// over NaN-filled recycled buffers.
fn record_run_chunked(p: &Plan, ctx: &GpuContext) -> (Vec<DroneOutcome>, Vec<f32>) {
    let _g = lock();
    record_with(p, |sink| {
        quadbatch::engine::gpu::run_split(
            ctx,
            p,
            0..p.drones,
            Some(4),
            Some(12),
            &|_| {},
            Some(sink),
        )
        .expect("chunked run")
    })
}

/// A recording of fewer fields on `engine` writes every value the writer reads (the state,
/// the status and each group of `RecordPlan::reads_extras`) equal to the full recording's,
/// over recycled NaN-filled buffers and many blocks, the last one short; on the GPU, whose
/// kernel writes rows of those values only (`device_row`), also in chunks of 4 drones (some
/// without a recorded drone) with split dispatches. Lanes that crash mid-run take the CPU
/// engine's per-lane path, the others the lane-run path.
fn check_lean_recordings(engine: &Engine, model: ModelKind) {
    let full = study(model, 23, 0.3, RecordFormat::Parquet);
    let pf = plan_blocks(&full, 80, 16 << 10);
    let (of, rf) = record_run(&pf, engine);
    assert!(
        of.iter().any(|o| o.status != Status::Success),
        "some drones crash, exercising the rows after events"
    );
    assert_a_chunk_of_4_records_nothing(&pf, 80);
    let ids = pf.recorded_in(0..80);
    let samples = pf.record.as_ref().expect("plan").samples;
    assert_ne!(
        samples % record::samples_per_block(&pf, ids.len()),
        0,
        "the last block is short"
    );
    let raw = record::raw_width(model);
    let nd = model.state_dim();
    use FieldGroup as F;
    let sets = [
        vec![F::State, F::Setpoint],
        vec![F::State, F::MotorCommands],
        vec![F::Position, F::MotorSpeeds, F::Wind],
        vec![F::Euler, F::RotorFactors],
        vec![F::Tilt, F::Impulse, F::MotorCommands],
    ];
    // Model Q all five; the others the first two (the state sizes differ).
    let count = if model == ModelKind::Q { sets.len() } else { 2 };
    for fields in sets.into_iter().take(count) {
        let mut lean = full.clone();
        lean.record.as_mut().expect("record").fields = fields.clone();
        let pl = plan_blocks(&lean, 80, 16 << 10);
        let reads = pl.record.as_ref().expect("plan").reads_extras();
        assert!(!reads.iter().all(|&r| r), "{fields:?}: a lean recording");
        let read: Vec<usize> = (0..nd)
            .chain([nd + record::RAW_STATUS])
            .chain(
                record::RAW_GROUPS
                    .iter()
                    .zip(reads)
                    .filter(|(_, r)| *r)
                    .flat_map(|(&(_, at, count), _)| nd + at..nd + at + count),
            )
            .collect();
        let mut runs = vec![("whole", record_run(&pl, engine))];
        if let Some(ctx) = engine.gpu() {
            runs.push(("chunks of 4", record_run_chunked(&pl, ctx)));
        }
        for (how, (ol, rl)) in runs {
            assert_eq!(
                of, ol,
                "{fields:?} {how}: recording fields change no outcome"
            );
            assert_eq!(rf.len(), rl.len(), "{fields:?} {how}: rows");
            for (i, (a, b)) in rf.chunks(raw).zip(rl.chunks(raw)).enumerate() {
                for &f in &read {
                    assert_eq!(
                        a[f].to_bits(),
                        b[f].to_bits(),
                        "{} {fields:?} {how}: row {i}, raw value {f}",
                        engine.name()
                    );
                }
            }
        }
    }
}

#[test]
fn a_lean_recording_writes_every_value_its_fields_read() {
    check_lean_recordings(&Engine::Cpu, ModelKind::Q);
}

#[test]
fn a_lean_recording_writes_every_value_its_fields_read_on_gpu() {
    let Some(ctx) = context() else {
        crate::common::skip(crate::common::NO_ADAPTER);
        return;
    };
    for model in [ModelKind::Q, ModelKind::A] {
        check_lean_recordings(&Engine::Gpu(ctx.clone()), model);
    }
}

#[test]
fn drone_indices_past_2_pow_31_read_back_unsigned_with_unsigned_statistics() {
    // Parquet stores UInt32 as INT32 bit patterns: indices from 2^31 on are negative there, and
    // only the schema's unsigned logical type makes readers (and the chunk statistics) see them
    // right. A plan of 2^32 - 1 drones, five of them recorded, the largest index among them.
    let s = study(ModelKind::Q, 100, 1.0, RecordFormat::Parquet);
    let p = plan(&s, u32::MAX as u64);
    let ids: Vec<u64> = vec![0, 1, (1 << 31) - 1, 1 << 31, u32::MAX as u64 - 1];
    let dir = TempDir::new("record-large-index");
    let meta = serde_json::json!({});
    let mut w = record::DatasetWriter::create(dir.path(), &p, ids.clone(), &meta).expect("create");
    let raw = record::raw_width(p.model);
    let samples = p.record.as_ref().expect("plan").samples;
    assert!(samples > 1, "several samples: {samples}");
    w.write(RawBlock {
        first: 0,
        samples,
        data: vec![0.5; ids.len() * samples as usize * raw],
    })
    .expect("write");
    let (path, rows) = w.finish().expect("finish").publish().expect("publish");
    assert_eq!(rows, ids.len() as u64 * samples as u64, "rows");
    let (batches, _) = read_parquet(&path);
    let drones: Vec<u32> = batches
        .iter()
        .flat_map(|b| {
            let c = b.column_by_name("drone").expect("drone column");
            let c = c.as_any().downcast_ref::<UInt32Array>().expect("UInt32");
            c.values().to_vec()
        })
        .collect();
    let want: Vec<u32> = (0..samples)
        .flat_map(|_| ids.iter().map(|&d| d as u32))
        .collect();
    assert_eq!(drones, want, "drone indices in (sample, drone) order");
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::file::statistics::Statistics;
    let f = std::fs::File::open(&path).expect("file");
    let r = SerializedFileReader::new(f).expect("parquet file");
    let col = r.metadata().row_group(0).column(2);
    assert_eq!(col.column_descr().name(), "drone", "column 2");
    match col.statistics() {
        Some(Statistics::Int32(st)) => {
            let (min, max) = (st.min_opt().expect("min"), st.max_opt().expect("max"));
            assert_eq!(
                (*min as u32, *max as u32),
                (0, u32::MAX - 1),
                "unsigned min and max (a signed comparison gives 2^31 and 2^31 - 1)"
            );
        }
        other => panic!("INT32 statistics on the drone column, got {other:?}"),
    }
}

#[test]
fn parquet_pages_are_bounded_by_size_not_by_row_count() {
    // 30 drones x 1200 samples in one row group: 36 000 rows, 144 kB a float column, one page
    // under the 1 MiB size bound (parquet's default row limit of 20 000 would make two).
    let s = study(ModelKind::Q, 1, 1.0, RecordFormat::Parquet);
    let p = plan_blocks(&s, 30, 8 << 20);
    let rows = 30 * p.record.as_ref().expect("plan").samples as usize;
    assert!(
        rows > 20_000,
        "more rows than the default page row limit: {rows}"
    );
    let dir = TempDir::new("record-pages");
    let report = mc::run_to_dir(
        &p,
        &Engine::Cpu,
        dir.path(),
        &mc::RunOptions {
            range: 0..30,
            overwrite: false,
            ..mc::RunOptions::new(&p)
        },
    )
    .expect("run");
    let (path, _) = report.dataset.expect("a dataset");
    use parquet::column::page::Page;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let f = std::fs::File::open(&path).expect("file");
    let r = SerializedFileReader::new(f).expect("parquet file");
    assert_eq!(r.metadata().num_row_groups(), 1, "one block");
    let g = r.get_row_group(0).expect("row group");
    for c in 0..g.num_columns() {
        let pages = g
            .get_column_page_reader(c)
            .expect("pages")
            .map(|p| p.expect("page"))
            .filter(|p| matches!(p, Page::DataPage { .. } | Page::DataPageV2 { .. }))
            .count();
        assert_eq!(pages, 1, "column {c}: one data page for {rows} rows");
    }
}
