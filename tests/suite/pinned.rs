//! Pinned results (issue #25): a few shipped studies at small N, on every engine, against the
//! files they produced when the pins were written (`tests/data/pinned/`). The check is per
//! `summary.json` key (path by path, values exactly equal) and per `outcomes.parquet` column
//! (type and every value, bit for bit), and per recorded trajectory column (row count and an
//! FNV-1a digest of every value's bits): a change that moves one existing bit by accident
//! fails naming the key, column and row, while a new key or column passes.
//!
//! The pins are the engines' own past output, not an independent truth: they guard against
//! accidental change (a refactor, a new stage that is off by default). An intended change of
//! results rewrites them on purpose: `QUADBATCH_WRITE_PINS=1 cargo test --test suite pinned`,
//! then the diff of `tests/data/pinned/` is reviewed and committed with the change that moved
//! them, saying why. A missing pin file fails the test.
//!
//! The GPU pins are lavapipe's (`llvmpipe`, the adapter of CI): another adapter may round a
//! transcendental differently, so there the GPU case prints one skip line and is checked by the
//! GPU-vs-CPU suites instead. Without an adapter it skips with one line unless
//! QUADBATCH_REQUIRE_GPU=1.

use crate::common::{TempDir, context, lock, read_json, scenario, skip, write_json};
use arrow_array::{Array, RecordBatch};
use quadbatch::ModelKind;
use quadbatch::engine::Engine;
use quadbatch::mc::{self};
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// One pinned study: a shipped scenario, optionally flown by another model, at `drones`.
struct Case {
    /// Pin file stem.
    name: &'static str,
    /// File of `scenarios/`.
    scenario: &'static str,
    /// The model that flies it instead of the scenario's (the three models' adapters).
    model: Option<ModelKind>,
    drones: u64,
}

/// The PID study with per-drone vehicles, rotor spread, motor lag, wind and gusts (on each
/// model), the fault-tolerant law with drawn detection, the geometric law on a circle, and the
/// recorded dataset. 37 drones: not a multiple of the CPU engine's 8 or 16 lanes (idle lanes).
const CASES: &[Case] = &[
    Case {
        name: "robustness_f450",
        scenario: "robustness_f450.toml",
        model: None,
        drones: 37,
    },
    Case {
        name: "robustness_f450_model_a",
        scenario: "robustness_f450.toml",
        model: Some(ModelKind::A),
        drones: 37,
    },
    Case {
        name: "robustness_f450_model_b",
        scenario: "robustness_f450.toml",
        model: Some(ModelKind::B),
        drones: 37,
    },
    Case {
        name: "rotor_failure_f450_ftc",
        scenario: "rotor_failure_f450_ftc.toml",
        model: None,
        drones: 37,
    },
    Case {
        name: "circle_crazyflie2",
        scenario: "circle_crazyflie2.toml",
        model: None,
        drones: 37,
    },
    Case {
        name: "dataset_f450",
        scenario: "dataset_f450.toml",
        model: None,
        drones: 11,
    },
];

fn pin_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pinned")
}

fn writing() -> bool {
    std::env::var("QUADBATCH_WRITE_PINS").as_deref() == Ok("1")
}

/// A float as JSON: the number when finite (serde_json's float_roundtrip keeps every bit), its
/// name otherwise.
fn float(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        json!(format!("{v}"))
    }
}

/// Every value of column `a` as JSON (null where null), with its Arrow type's name.
fn column_values(a: &dyn Array) -> (String, Vec<Value>) {
    use arrow_array::cast::AsArray;
    use arrow_array::types::*;
    use arrow_schema::DataType as D;
    let ty = format!("{:?}", a.data_type());
    let vals = (0..a.len())
        .map(|i| {
            if a.is_null(i) {
                return Value::Null;
            }
            match a.data_type() {
                D::Float32 => float(a.as_primitive::<Float32Type>().value(i) as f64),
                D::Float64 => float(a.as_primitive::<Float64Type>().value(i)),
                D::UInt8 => json!(a.as_primitive::<UInt8Type>().value(i)),
                D::UInt16 => json!(a.as_primitive::<UInt16Type>().value(i)),
                D::UInt32 => json!(a.as_primitive::<UInt32Type>().value(i)),
                D::UInt64 => json!(a.as_primitive::<UInt64Type>().value(i)),
                D::Int32 => json!(a.as_primitive::<Int32Type>().value(i)),
                D::Int64 => json!(a.as_primitive::<Int64Type>().value(i)),
                D::Boolean => json!(a.as_boolean().value(i)),
                D::Utf8 => json!(a.as_string::<i32>().value(i)),
                other => panic!("pinned: no reading of column type {other:?}"),
            }
        })
        .collect();
    (ty, vals)
}

fn read_parquet(path: &Path) -> RecordBatch {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let batches = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .expect("parquet")
        .build()
        .expect("reader")
        .collect::<Result<Vec<_>, _>>()
        .expect("batches");
    arrow_select::concat::concat_batches(&batches[0].schema(), &batches).expect("concat")
}

/// `{column: {type, values}}` of every column of `b`.
fn columns(b: &RecordBatch) -> Map<String, Value> {
    b.schema()
        .fields()
        .iter()
        .zip(b.columns())
        .map(|(f, c)| {
            let (ty, vals) = column_values(c.as_ref());
            (f.name().clone(), json!({ "type": ty, "values": vals }))
        })
        .collect()
}

/// FNV-1a over the JSON text of every value of each column: `{column: {type, rows, fnv}}`.
/// A digest rather than the values: a recording is thousands of rows per drone.
fn digests(b: &RecordBatch) -> Map<String, Value> {
    columns(b)
        .into_iter()
        .map(|(name, c)| {
            let text = serde_json::to_string(&c["values"]).expect("json");
            let rows = c["values"].as_array().map_or(0, Vec::len);
            let d = json!({ "type": c["type"], "rows": rows, "fnv": mc::stats::fnv1a(&text) });
            (name, d)
        })
        .collect()
}

/// Runs `case` on `engine` into a fresh folder and gathers what is pinned of it.
fn produce(case: &Case, engine: &Engine) -> Value {
    let mut s = scenario(case.scenario);
    if let Some(m) = case.model {
        s.sim.model = m;
    }
    let plan = crate::common::plan(&s, case.drones);
    let dir = TempDir::new("pinned");
    let out = dir.path().join("study");
    mc::run_to_dir(&plan, engine, &out, &mc::RunOptions::new(&plan))
        .unwrap_or_else(|e| panic!("{} on {}: {e}", case.name, engine.name()));
    let mut pin = json!({
        "summary": read_json(&out.join("summary.json")),
        "outcomes": columns(&read_parquet(&out.join("outcomes.parquet"))),
    });
    let traj = out.join("trajectories.parquet");
    if traj.is_file() {
        pin["trajectories"] = Value::Object(digests(&read_parquet(&traj)));
    }
    pin
}

/// Every difference of `new` from the pinned `old` under `path`: keys of `old` missing or
/// with another value; keys only in `new` are allowed.
fn differences(path: &str, old: &Value, new: &Value, out: &mut Vec<String>) {
    match (old, new) {
        (Value::Object(o), Value::Object(n)) => {
            for (k, ov) in o {
                let p = format!("{path}.{k}");
                match n.get(k) {
                    Some(nv) => differences(&p, ov, nv, out),
                    None => out.push(format!("{p}: missing (pinned {})", brief(ov))),
                }
            }
        }
        (Value::Array(o), Value::Array(n)) if o.len() == n.len() => {
            for (i, (ov, nv)) in o.iter().zip(n).enumerate() {
                differences(&format!("{path}[{i}]"), ov, nv, out);
            }
        }
        (o, n) if o == n => {}
        (o, n) => out.push(format!("{path}: pinned {}, now {}", brief(o), brief(n))),
    }
}

fn brief(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 120 {
        format!("{}... ({} chars)", &s[..120], s.len())
    } else {
        s
    }
}

/// Checks (or with QUADBATCH_WRITE_PINS=1 writes) every case on `engine`.
fn check_engine(engine: &Engine, label: &str) {
    let mut failures = Vec::new();
    for case in CASES {
        let file = pin_dir().join(format!("{}.{label}.json", case.name));
        let new = produce(case, engine);
        if writing() {
            std::fs::create_dir_all(pin_dir()).expect("pin folder");
            write_json(&file, &new);
            continue;
        }
        assert!(
            file.is_file(),
            "pin {} is missing: write the pins with QUADBATCH_WRITE_PINS=1 (tests/data/pinned/README.md)",
            file.display()
        );
        let old = read_json(&file);
        let mut diffs = Vec::new();
        differences(case.name, &old, &new, &mut diffs);
        // A pin that holds nothing would pass anything.
        assert!(
            old["outcomes"]["status"]["values"]
                .as_array()
                .is_some_and(|v| v.len() == case.drones as usize),
            "pin {} holds no outcome rows",
            file.display()
        );
        if !diffs.is_empty() {
            failures.push(format!(
                "{} ({} differences, first ones):\n  {}",
                file.display(),
                diffs.len(),
                diffs[..diffs.len().min(8)].join("\n  ")
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "results moved on the {label} engine:\n{}",
        failures.join("\n")
    );
}

#[test]
fn pinned_studies_are_unchanged_on_the_reference_engine() {
    check_engine(&Engine::Reference, "reference");
}

#[test]
fn pinned_studies_are_unchanged_on_the_cpu_engine() {
    check_engine(&Engine::Cpu, "cpu");
}

#[test]
fn pinned_studies_are_unchanged_on_the_gpu_engine() {
    let Some(ctx) = context() else {
        skip(crate::common::NO_ADAPTER);
        return;
    };
    if !ctx.describe().contains("llvmpipe") {
        skip(&format!(
            "the GPU pins are lavapipe's; adapter here: {}",
            ctx.describe()
        ));
        return;
    }
    let _guard = lock();
    check_engine(&Engine::Gpu(ctx), "gpu");
}

/// The comparison itself can fail: a moved value, a missing key and a missing column are
/// reported; a new key or column is not.
#[test]
fn the_pin_comparison_reports_moved_and_missing_values_only() {
    let old =
        json!({"summary": {"a": 1.5, "b": [1, 2]}, "outcomes": {"x": {"values": [0.1, 0.2]}}});
    let mut diffs = Vec::new();
    differences("t", &old, &old, &mut diffs);
    assert!(diffs.is_empty(), "equal values differ: {diffs:?}");
    let mut new = old.clone();
    new["summary"]["c"] = json!(3);
    new["outcomes"]["y"] = json!({"values": [1]});
    differences("t", &old, &new, &mut diffs);
    assert!(diffs.is_empty(), "a new key is a difference: {diffs:?}");
    new["outcomes"]["x"]["values"][1] = json!(f64::from_bits(0.2f64.to_bits() + 1));
    new["summary"].as_object_mut().expect("object").remove("b");
    differences("t", &old, &new, &mut diffs);
    assert_eq!(
        diffs.len(),
        2,
        "one moved bit and one missing key: {diffs:?}"
    );
    assert!(
        diffs
            .iter()
            .any(|d| d.starts_with("t.outcomes.x.values[1]")),
        "{diffs:?}"
    );
    assert!(
        diffs.iter().any(|d| d.starts_with("t.summary.b: missing")),
        "{diffs:?}"
    );
}
