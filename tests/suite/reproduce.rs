//! A dataset alone reproduces its dynamics (issue #14): every recorded row of a gusted,
//! impulsed, motor-lagged study with rotor faults, re-integrated one step with the f64
//! reference from nothing but the file (its state, motor speeds, disturbance and rotor-factor
//! columns, its own per-drone draws and metadata), lands on the next row within the bound the
//! f32 storage derives; with the disturbance zeroed, or the faults left out of the rotor
//! factors, it does not. On every engine and both file formats.
//!
//! GPU cases run on whatever adapter wgpu finds (lavapipe in CI) and print one line and return
//! without one, unless QUADBATCH_REQUIRE_GPU=1.

use crate::common::{TempDir, context, lock};
use arrow_array::{Array, Float32Array, Float64Array, UInt8Array, UInt32Array};
use quadbatch::ModelKind;
use quadbatch::engine::Engine;
use quadbatch::integrator::Integrator;
use quadbatch::mc::{self, Plan, Status};
use quadbatch::model::a::reference::Env;
use quadbatch::params::ParamsA;
use quadbatch::scenario::{FieldGroup, Record, RecordCompression, RecordFormat, Scenario};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

/// The robustness study (per-drone vehicles and rotor spread, motor lag, wind and gusts) with
/// frequent random impulses, a rotor failure or a partial loss for about half the drones each
/// within the run, every step recorded with the groups a re-integration needs.
fn study(model: ModelKind, format: RecordFormat) -> Scenario {
    let faults = r#"
rotor_failure = { rotor = "random", time = { dist = "uniform", min = 0.05, max = 0.2 }, probability = 0.5 }
loss_of_effectiveness = { rotor = "random", time = { dist = "uniform", min = 0.02, max = 0.2 }, fraction = { dist = "uniform", min = 0.3, max = 0.8 }, probability = 0.5 }
"#;
    let mut s = crate::common::robustness_with(20.0, 0.02, faults, "reproduce");
    s.sim.model = model;
    s.sim.duration = 0.25;
    s.record = Some(Record {
        every: 1,
        fraction: 1.0,
        format,
        fields: vec![
            FieldGroup::State,
            FieldGroup::MotorSpeeds,
            FieldGroup::Wind,
            FieldGroup::Impulse,
            FieldGroup::RotorFactors,
        ],
        compression: RecordCompression::Zstd,
        zstd_level: None,
    });
    s
}

/// What a trajectories file holds, whatever its format: rows in (sample, drone) order.
struct Dataset {
    meta: serde_json::Value,
    drones: usize,
    samples: usize,
    drone: Vec<u64>,
    status: Vec<u8>,
    /// f32 columns by name, one value per row.
    cols: HashMap<String, Vec<f32>>,
    /// Per-drone columns by name, one value per recorded drone (NaN: absent).
    draws: HashMap<String, Vec<f64>>,
}

impl Dataset {
    fn col(&self, name: &str) -> &[f32] {
        self.cols
            .get(name)
            .unwrap_or_else(|| panic!("the dataset has no column {name}"))
    }

    fn draw(&self, name: &str, j: usize) -> f64 {
        self.draws
            .get(name)
            .unwrap_or_else(|| panic!("the dataset has no per-drone column {name}"))[j]
    }

    fn model(&self) -> ModelKind {
        let name = self.meta["model"].as_str().expect("model in the metadata");
        [ModelKind::A, ModelKind::B, ModelKind::Q]
            .into_iter()
            .find(|m| m.name() == name)
            .unwrap_or_else(|| panic!("model {name}"))
    }
}

fn read_parquet(path: &Path) -> Dataset {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let b = ParquetRecordBatchReaderBuilder::try_new(f).expect("parquet reader");
    let meta: serde_json::Value = b
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == "quadbatch"))
        .and_then(|k| k.value.as_deref())
        .map(|t| serde_json::from_str(t).expect("metadata is JSON"))
        .expect("quadbatch metadata");
    let batches: Vec<_> = b
        .build()
        .expect("reader")
        .collect::<Result<_, _>>()
        .expect("batches");
    let names: Vec<String> = meta["columns"]
        .as_array()
        .expect("columns")
        .iter()
        .map(|c| c["name"].as_str().expect("name").to_string())
        .collect();
    let draw_names: Vec<String> = meta["draw_columns"]
        .as_array()
        .expect("draw_columns")
        .iter()
        .map(|c| c["name"].as_str().expect("name").to_string())
        .collect();
    let (mut drone, mut status, mut step) = (Vec::new(), Vec::new(), Vec::new());
    let mut cols: HashMap<String, Vec<f32>> = HashMap::new();
    // Per-drone values as read on every row (null: NaN), kept on the rows of step 0 below.
    let mut by_row: HashMap<String, Vec<f64>> = HashMap::new();
    for b in &batches {
        let get = |n: &str| b.column_by_name(n).unwrap_or_else(|| panic!("column {n}"));
        let d = get("drone")
            .as_any()
            .downcast_ref::<UInt32Array>()
            .expect("u32");
        drone.extend(d.values().iter().map(|&v| v as u64));
        let s = get("status")
            .as_any()
            .downcast_ref::<UInt8Array>()
            .expect("u8");
        status.extend_from_slice(s.values());
        let st = get("step")
            .as_any()
            .downcast_ref::<UInt32Array>()
            .expect("u32");
        step.extend_from_slice(st.values());
        for n in &names {
            let c = get(n).as_any().downcast_ref::<Float32Array>().expect("f32");
            cols.entry(n.clone())
                .or_default()
                .extend_from_slice(c.values());
        }
        for n in &draw_names {
            let a = get(n);
            let v: Vec<f64> = if let Some(c) = a.as_any().downcast_ref::<Float64Array>() {
                c.iter().map(|v| v.unwrap_or(f64::NAN)).collect()
            } else if let Some(c) = a.as_any().downcast_ref::<UInt32Array>() {
                c.iter().map(|v| v.map_or(f64::NAN, f64::from)).collect()
            } else if let Some(c) = a.as_any().downcast_ref::<UInt8Array>() {
                c.iter().map(|v| v.map_or(f64::NAN, f64::from)).collect()
            } else {
                panic!("per-drone column {n} has type {}", a.data_type())
            };
            by_row.entry(n.clone()).or_default().extend(v);
        }
    }
    let drones = meta["drones_recorded"].as_u64().expect("drones") as usize;
    let samples = meta["samples"].as_u64().expect("samples") as usize;
    assert_eq!(drone.len(), drones * samples, "rows");
    // The per-drone values sit on the rows of step 0 (the first `drones` rows) only.
    for (n, v) in &by_row {
        for (r, x) in v.iter().enumerate().skip(drones) {
            assert!(
                x.is_nan(),
                "{n}: null after the rows of step 0 (row {r}, step {})",
                step[r]
            );
        }
    }
    let draws = by_row
        .into_iter()
        .map(|(n, v)| (n, v[..drones].to_vec()))
        .collect();
    Dataset {
        meta,
        drones,
        samples,
        drone,
        status,
        cols,
        draws,
    }
}

fn zip_entry(path: &Path, name: &str) -> Vec<u8> {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut z = zip::ZipArchive::new(f).expect("a zip archive");
    let mut e = z.by_name(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let mut v = Vec::new();
    e.read_to_end(&mut v).expect("read entry");
    v
}

/// Header dict and payload of an NPY file.
fn npy(bytes: &[u8]) -> (String, &[u8]) {
    assert_eq!(&bytes[..6], b"\x93NUMPY", "NPY magic");
    let len = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
    let header = String::from_utf8(bytes[12..12 + len].to_vec()).expect("ascii header");
    (header, &bytes[12 + len..])
}

/// A numpy `<U` string array's items.
fn npy_strings(bytes: &[u8]) -> Vec<String> {
    let (h, data) = npy(bytes);
    let w: usize = h
        .split("'<U")
        .nth(1)
        .and_then(|t| t.split('\'').next())
        .and_then(|t| t.parse().ok())
        .expect("a <U array");
    data.chunks_exact(4 * w)
        .map(|item| {
            item.chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
                .take_while(|&c| c != 0)
                .map(|c| char::from_u32(c).expect("a char"))
                .collect()
        })
        .collect()
}

fn read_npz(path: &Path) -> Dataset {
    let meta_s = npy_strings(&zip_entry(path, "metadata.npy"));
    let meta: serde_json::Value = serde_json::from_str(&meta_s[0]).expect("metadata is JSON");
    let drones = meta["drones_recorded"].as_u64().expect("drones") as usize;
    let samples = meta["samples"].as_u64().expect("samples") as usize;
    let fields = npy_strings(&zip_entry(path, "fields.npy"));
    let bytes = zip_entry(path, "data.npy");
    let (h, data) = npy(&bytes);
    assert!(
        h.contains(&format!("({samples}, {drones}, {})", fields.len())),
        "data shape: {h}"
    );
    let data: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let nf = fields.len();
    let mut cols: HashMap<String, Vec<f32>> = HashMap::new();
    for (f, n) in fields.iter().enumerate() {
        cols.insert(
            n.clone(),
            data.iter().skip(f).step_by(nf).copied().collect(),
        );
    }
    let status = cols
        .remove("status")
        .expect("status field")
        .iter()
        .map(|&v| v as u8)
        .collect();
    let dbytes = zip_entry(path, "drone.npy");
    let ids: Vec<u64> = npy(&dbytes)
        .1
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    let drone = (0..samples).flat_map(|_| ids.iter().copied()).collect();
    let draw_fields = npy_strings(&zip_entry(path, "draw_fields.npy"));
    let wbytes = zip_entry(path, "draws.npy");
    let (h, w) = npy(&wbytes);
    assert!(
        h.contains("'<f8'") && h.contains(&format!("({drones}, {})", draw_fields.len())),
        "draws header: {h}"
    );
    let w: Vec<f64> = w
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    let k = draw_fields.len();
    let draws = draw_fields
        .iter()
        .enumerate()
        .map(|(c, n)| (n.clone(), w.iter().skip(c).step_by(k).copied().collect()))
        .collect();
    Dataset {
        meta,
        drones,
        samples,
        drone,
        status,
        cols,
        draws,
    }
}

/// One f32 ulp at 1.
const U: f64 = f32::EPSILON as f64;

/// What the re-integration takes from the file.
#[derive(Clone, Copy, PartialEq)]
enum Use {
    /// Every column as recorded.
    All,
    /// Wind plus gust and the impulse zeroed.
    NoDisturbance,
    /// Rotor factors rebuilt from the per-drone spread alone (faults ignored).
    NoFaults,
}

/// Worst residual / bound over every re-integrated row, and the rows checked.
fn reintegrate(ds: &Dataset, what: Use) -> (f64, usize, String) {
    let model = ds.model();
    let integrator: Integrator =
        serde_json::from_value(ds.meta["integrator"].clone()).expect("integrator");
    let dt = ds.meta["dt_s"].as_f64().expect("dt");
    let nd = model.state_dim();
    let state: Vec<&[f32]> = model
        .state_names()
        .iter()
        .map(|n| ds.col(&format!("state_{n}")))
        .collect();
    let speeds: Vec<&[f32]> = (1..=4).map(|r| ds.col(&format!("motor_{r}"))).collect();
    let wind: Vec<&[f32]> = ["n", "e", "d"]
        .iter()
        .map(|c| ds.col(&format!("wind_{c}")))
        .collect();
    let force: Vec<&[f32]> = ["x", "y", "z"]
        .iter()
        .map(|c| ds.col(&format!("impulse_force_{c}")))
        .collect();
    let torque: Vec<&[f32]> = ["x", "y", "z"]
        .iter()
        .map(|c| ds.col(&format!("impulse_torque_{c}")))
        .collect();
    let kt: Vec<&[f32]> = (1..=4)
        .map(|r| ds.col(&format!("thrust_factor_{r}")))
        .collect();
    let kq: Vec<&[f32]> = (1..=4)
        .map(|r| ds.col(&format!("torque_factor_{r}")))
        .collect();
    let n = ds.drones;
    let (mut worst, mut checked, mut at) = (0.0f64, 0usize, String::new());
    for j in 0..n {
        let params = ParamsA::from_array(
            &quadbatch::model::a::PARAM_NAMES.map(|p| ds.draw(&format!("param_{p}"), j)),
        );
        let spread_t: [f64; 4] =
            core::array::from_fn(|r| ds.draw(&format!("rotor_c_T_factor_{}", r + 1), j));
        let spread_q: [f64; 4] =
            core::array::from_fn(|r| ds.draw(&format!("rotor_c_Q_factor_{}", r + 1), j));
        for k in 0..ds.samples - 1 {
            let (r0, r1) = (k * n + j, (k + 1) * n + j);
            // A flying row whose next row is the state after its step: flying, or frozen at
            // an event of that step (a diverged drone keeps its last finite state instead).
            if ds.status[r0] != 0 || ds.status[r1] == Status::Diverged as u8 {
                continue;
            }
            let x: Vec<f64> = state.iter().map(|c| c[r0] as f64).collect();
            let next: Vec<f64> = state.iter().map(|c| c[r1] as f64).collect();
            let u: [f64; 4] = core::array::from_fn(|r| speeds[r][r0] as f64);
            let v3 = |c: &[&[f32]]| {
                nalgebra::Vector3::new(c[0][r0] as f64, c[1][r0] as f64, c[2][r0] as f64)
            };
            let v4 = |c: &[&[f32]]| nalgebra::Vector4::from_fn(|r, _| c[r][r0] as f64);
            let mut env = Env {
                kt: v4(&kt),
                kq: v4(&kq),
                wind: v3(&wind),
                force: v3(&force),
                torque: v3(&torque),
            };
            match what {
                Use::All => {}
                Use::NoDisturbance => {
                    env.wind = nalgebra::Vector3::zeros();
                    env.force = nalgebra::Vector3::zeros();
                    env.torque = nalgebra::Vector3::zeros();
                }
                Use::NoFaults => {
                    env.kt = nalgebra::Vector4::from(spread_t);
                    env.kq = nalgebra::Vector4::from(spread_q);
                }
            }
            let got =
                quadbatch::engine::reference::step(model, integrator, &params, &env, &x, &u, dt);
            // Scale of the terms the derivative sums, per component (SPEC sec. 6's
            // error_scale): everything but the rotors, and each rotor alone.
            let d0 = quadbatch::engine::reference::derivative(model, &params, &env, &x, &[0.0; 4]);
            let mut scale: Vec<f64> = d0.iter().map(|v| v.abs()).collect();
            for r in 0..4 {
                let mut ur = [0.0; 4];
                ur[r] = u[r];
                let dr = quadbatch::engine::reference::derivative(model, &params, &env, &x, &ur);
                for (s, (a, b)) in scale.iter_mut().zip(dr.iter().zip(&d0)) {
                    *s += (a - b).abs();
                }
            }
            for i in 0..nd {
                // The bound, per component, with U one f32 ulp at 1 (a stored value is within
                // U/2 of its magnitude):
                // - the row's state and the next row's, each rounded to f32 for storage (the
                //   f64 engine's) or the f32 engine's own last roundings of the step (the
                //   update x + dt k, and model q's renormalisation: a sum of squares, a square
                //   root and a division): U/2 |x_k| + U/2 |x_k+1| + 2 U |x_k+1|;
                // - the derivative evaluated from f32-rounded state, speeds, disturbance and
                //   factors (and, in the f32 engines, parameters and arithmetic): SPEC 7.1
                //   measures at most 3.3e-7 < 3 U of the summed terms' scale; one more U for
                //   the rounding of the increment dt k: 4 U dt scale.
                let bound = U * (0.5 * x[i].abs() + 2.5 * next[i].abs()) + 4.0 * U * dt * scale[i];
                let r = (got[i] - next[i]).abs() / bound;
                let r = if r.is_nan() { f64::INFINITY } else { r };
                if r > worst {
                    worst = r;
                    at = format!(
                        "drone {} step {k} component {i}: {:e} vs bound {bound:e}",
                        ds.drone[r0],
                        (got[i] - next[i]).abs()
                    );
                }
                checked += 1;
            }
        }
    }
    (worst, checked, at)
}

/// The per-drone columns match the rows: the initial state is the first row's, and the
/// recorded rotor factors are the spread times the fault in effect the columns describe.
fn check_draws(ds: &Dataset) {
    let model = ds.model();
    let n = ds.drones;
    let init_names = quadbatch::model::a::STATE_NAMES;
    let mut faulted = 0;
    for j in 0..n {
        let a: Vec<f64> = init_names
            .iter()
            .map(|c| ds.draw(&format!("initial_{c}"), j))
            .collect();
        let x0: Vec<f64> = match model {
            ModelKind::A => a.clone(),
            ModelKind::Q => quadbatch::model::q::from_model_a(&a).to_vec(),
            ModelKind::B => quadbatch::model::b::from_model_a(&a).to_vec(),
        };
        for (c, name) in model.state_names().iter().enumerate() {
            let got = ds.col(&format!("state_{name}"))[j];
            assert_eq!(
                got.to_bits(),
                (x0[c] as f32).to_bits(),
                "drone {}: state_{name} of step 0 is its initial state",
                ds.drone[j]
            );
        }
        let fault = |f: &str| {
            let rotor = ds.draw(&format!("{f}_rotor"), j);
            let step = ds.draw(&format!("{f}_step"), j);
            assert_eq!(
                rotor.is_nan(),
                step.is_nan(),
                "{f}: rotor and step together"
            );
            (!rotor.is_nan()).then(|| (rotor as usize - 1, step as usize))
        };
        let failure = fault("rotor_failure");
        let loss = fault("loss_of_effectiveness");
        let fraction = ds.draw("loss_of_effectiveness_fraction", j);
        assert_eq!(loss.is_none(), fraction.is_nan(), "a loss has its fraction");
        faulted += usize::from(failure.is_some() || loss.is_some());
        for k in 0..ds.samples {
            let row = k * n + j;
            if ds.status[row] != 0 {
                continue;
            }
            for (c, name) in ["T", "Q"].iter().enumerate() {
                for r in 0..4 {
                    let mut want = ds.draw(&format!("rotor_c_{name}_factor_{}", r + 1), j);
                    if failure.is_some_and(|(fr, fs)| fr == r && k >= fs) {
                        want = 0.0;
                    }
                    if let Some((lr, ls)) = loss
                        && lr == r
                        && k >= ls
                    {
                        want *= fraction;
                    }
                    let col = if c == 0 { "thrust" } else { "torque" };
                    let got = ds.col(&format!("{col}_factor_{}", r + 1))[row] as f64;
                    // Three f32 roundings at most (the spread, the fraction, their product in
                    // the f32 engines), U/2 each of the value.
                    assert!(
                        (got - want).abs() <= 1.5 * U * want.abs(),
                        "drone {} step {k}: {col}_factor_{} = {got}, the draws give {want}",
                        ds.drone[row],
                        r + 1
                    );
                }
            }
        }
    }
    assert!(
        faulted > 0 && faulted < n,
        "{faulted} of {n} drones with a fault"
    );
}

fn check(engine: &Engine, model: ModelKind, format: RecordFormat) {
    let s = study(model, format);
    let p = Plan::new(&s, Some(24), None).expect("plan");
    let dir = TempDir::new("reproduce");
    let report = {
        let _guard = engine.is_gpu().then(lock);
        mc::run_to_dir(
            &p,
            engine,
            dir.path(),
            &mc::RunOptions {
                range: 0..24,
                overwrite: false,
                ..mc::RunOptions::new(&p)
            },
        )
        .unwrap_or_else(|e| panic!("{}: {e}", engine.name()))
    };
    let (path, _) = report.dataset.expect("a dataset");
    let ds = match format {
        RecordFormat::Parquet => read_parquet(&path),
        RecordFormat::Npy => read_npz(&path),
    };
    let what = format!("{} model {} {}", engine.name(), model.name(), format.name());
    check_draws(&ds);
    let (worst, checked, at) = reintegrate(&ds, Use::All);
    assert!(checked > 0, "{what}: rows re-integrated");
    assert!(
        worst <= 1.0,
        "{what}: one-step residual beyond the f32 storage bound ({worst:.2}x), {at}"
    );
    // The same check without the disturbance columns, or without the faults in the rotor
    // factors, fails: the columns carry what the dynamics depend on.
    for missing in [Use::NoDisturbance, Use::NoFaults] {
        let (w, _, _) = reintegrate(&ds, missing);
        assert!(
            w > 1.0,
            "{what}: a re-integration without {} stays within the bound ({w:.2}x)",
            match missing {
                Use::NoDisturbance => "the disturbance",
                _ => "the faults",
            }
        );
    }
}

#[test]
fn a_dataset_reproduces_its_own_dynamics_on_cpu_and_reference() {
    for model in [ModelKind::Q, ModelKind::A, ModelKind::B] {
        check(&Engine::Cpu, model, RecordFormat::Parquet);
    }
    check(&Engine::Cpu, ModelKind::Q, RecordFormat::Npy);
    check(&Engine::Reference, ModelKind::Q, RecordFormat::Parquet);
    check(&Engine::Reference, ModelKind::A, RecordFormat::Npy);
}

#[test]
fn a_dataset_reproduces_its_own_dynamics_on_gpu() {
    let Some(ctx) = context() else {
        println!("skipped: no wgpu adapter (set QUADBATCH_REQUIRE_GPU=1 to fail instead)");
        return;
    };
    let gpu = Engine::Gpu(ctx);
    check(&gpu, ModelKind::Q, RecordFormat::Parquet);
    check(&gpu, ModelKind::A, RecordFormat::Npy);
}

#[test]
fn a_shard_file_holds_its_own_drones_draws() {
    // A shard of drones 10..24 writes the draws of its own drones, under their global
    // indices, equal to the whole study's for the same drones; in both formats.
    for format in [RecordFormat::Parquet, RecordFormat::Npy] {
        let p = Plan::new(&study(ModelKind::Q, format), Some(24), None).expect("plan");
        let read = |range: core::ops::Range<u64>| {
            let dir = TempDir::new("reproduce-shard");
            let report = mc::run_to_dir(
                &p,
                &Engine::Cpu,
                dir.path(),
                &mc::RunOptions {
                    range,
                    overwrite: false,
                    ..mc::RunOptions::new(&p)
                },
            )
            .expect("run");
            let (path, _) = report.dataset.expect("a dataset");
            match format {
                RecordFormat::Parquet => read_parquet(&path),
                RecordFormat::Npy => read_npz(&path),
            }
        };
        let (whole, shard) = (read(0..24), read(10..24));
        assert_eq!(
            shard.drone[..shard.drones],
            (10..24).collect::<Vec<u64>>(),
            "global indices"
        );
        assert_eq!(
            whole.draws.len(),
            shard.draws.len(),
            "same per-drone columns"
        );
        for (name, v) in &shard.draws {
            for (j, x) in v.iter().enumerate() {
                let w = whole.draws[name][10 + j];
                assert!(
                    x.to_bits() == w.to_bits(),
                    "{}: drone {} {name}: shard {x}, whole study {w}",
                    format.name(),
                    10 + j
                );
            }
        }
        check_draws(&shard);
    }
}
