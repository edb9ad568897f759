//! Files of a study: `summary.json` (results only, byte-identical for the same scenario, seed
//! and engine), `outcomes.parquet` (one row per drone), `run.json` (timings, host, backend), and
//! the merge of shard folders. Every file is written under a temporary name and renamed when
//! complete, so a killed run leaves nothing that looks finished.

use super::stats::{Accumulators, Study, Summary, fnv1a};
use super::{DroneOutcome, DroneSetup, EngineKind, McStatus, Plan};
use crate::error::{Error, Result};
use arrow_array::builder::{Float64Builder, StringBuilder, UInt8Builder};
use arrow_array::{ArrayRef, Float64Array, RecordBatch, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// File names inside an output folder.
pub const SUMMARY: &str = "summary.json";
/// One row per drone.
pub const OUTCOMES: &str = "outcomes.parquet";
/// Conditions and timings.
pub const RUN: &str = "run.json";

/// Rows per Parquet row group.
const ROW_GROUP: usize = 65_536;

/// The study header of `plan` run on `engine`.
pub fn study(plan: &Plan, engine: EngineKind) -> Study {
    Study {
        scenario_hash: fnv1a(&format!("{:?}", plan.scenario)),
        model: plan.model.name().into(),
        integrator: plan.integrator.name().into(),
        dt: plan.dt,
        steps: plan.steps,
        control_rate: plan.scenario.sim.control_rate,
        seed: plan.seed,
        drones_total: plan.drones,
        engine: engine.name().into(),
    }
}

/// Prepares `dir` for a run: creates it, or refuses a folder that already holds files unless
/// `overwrite`.
pub fn prepare_dir(dir: &Path, overwrite: bool) -> Result<()> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        if entries.next().is_some() && !overwrite {
            return Err(Error::invalid(
                "--out",
                dir.display(),
                "folder exists and is not empty; pass --overwrite to replace its results",
            ));
        }
        // Results of an earlier run would otherwise sit beside the new ones as if they were
        // part of them; other files are the user's and stay.
        for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let path = entry.map_err(|e| Error::io(dir, e))?.path();
            let name = path.file_name().unwrap_or_default().to_string_lossy();
            let files = [
                SUMMARY,
                OUTCOMES,
                RUN,
                super::record::PARQUET,
                super::record::NPZ,
            ];
            let ours = files.iter().any(|f| {
                name == *f || name.strip_suffix(".partial").is_some_and(|stem| stem == *f)
            });
            if ours {
                std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            } else if name == "plots" && path.is_dir() {
                std::fs::remove_dir_all(&path).map_err(|e| Error::io(&path, e))?;
            }
        }
    } else {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    Ok(())
}

fn tmp_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

/// Writes `bytes` to `path` through a temporary name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_name(path);
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

fn parquet_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Json {
        path: path.to_path_buf(),
        reason: format!("parquet: {e}"),
    }
}

/// Column names of `outcomes.parquet` for `plan`'s model.
fn schema(plan: &Plan) -> Arc<Schema> {
    let f = |n: &str| Field::new(n, DataType::Float64, false);
    let fo = |n: &str| Field::new(n, DataType::Float64, true);
    let mut fields = vec![
        Field::new("index", DataType::UInt64, false),
        Field::new("status", DataType::Utf8, false),
        fo("event_time_s"),
        f("rms_position_error_m"),
        f("max_position_error_m"),
        f("max_tilt_rad"),
    ];
    for n in crate::model::a::PARAM_NAMES {
        fields.push(f(&format!("param_{n}")));
    }
    for r in 1..=4 {
        fields.push(f(&format!("rotor_c_T_factor_{r}")));
    }
    for r in 1..=4 {
        fields.push(f(&format!("rotor_c_Q_factor_{r}")));
    }
    for n in ["rotor_failure", "loss_of_effectiveness", "stuck_motor"] {
        fields.push(Field::new(format!("{n}_rotor"), DataType::UInt8, true));
        fields.push(fo(&format!("{n}_time_s")));
    }
    fields.push(fo("loss_of_effectiveness_fraction"));
    for n in crate::model::a::STATE_NAMES {
        fields.push(f(&format!("initial_{n}")));
    }
    for n in plan.model.state_names() {
        fields.push(f(&format!("final_{n}")));
    }
    Arc::new(Schema::new(fields))
}

fn batch(
    plan: &Plan,
    schema: &Arc<Schema>,
    o: &[DroneOutcome],
    s: &[DroneSetup],
) -> std::result::Result<RecordBatch, arrow_schema::ArrowError> {
    let col = |f: &dyn Fn(usize) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values((0..o.len()).map(f)))
    };
    let mut cols: Vec<ArrayRef> = vec![Arc::new(UInt64Array::from_iter_values(
        o.iter().map(|o| o.index),
    ))];
    let mut st = StringBuilder::new();
    for x in o {
        st.append_value(x.status.name());
    }
    cols.push(Arc::new(st.finish()));
    let mut ev = Float64Builder::new();
    for x in o {
        ev.append_option((x.status != McStatus::Success).then_some(x.event_step as f64 * plan.dt));
    }
    cols.push(Arc::new(ev.finish()));
    cols.push(col(&|i| o[i].rms_error()));
    cols.push(col(&|i| o[i].max_error));
    cols.push(col(&|i| o[i].max_tilt()));
    for k in 0..14 {
        cols.push(col(&|i| s[i].params.to_array()[k]));
    }
    for r in 0..4 {
        cols.push(col(&|i| s[i].kt[r]));
    }
    for r in 0..4 {
        cols.push(col(&|i| s[i].kq[r]));
    }
    let faults: [fn(&DroneSetup) -> &super::FaultDraw; 3] =
        [|s| &s.failure, |s| &s.loss, |s| &s.stuck];
    for f in faults {
        let mut rotor = UInt8Builder::new();
        let mut time = Float64Builder::new();
        for d in s {
            let fd = f(d);
            rotor.append_option(fd.occurs().then_some(fd.rotor as u8 + 1));
            time.append_option(fd.occurs().then_some(fd.step as f64 * plan.dt));
        }
        cols.push(Arc::new(rotor.finish()));
        cols.push(Arc::new(time.finish()));
    }
    let mut frac = Float64Builder::new();
    for d in s {
        frac.append_option(d.loss.occurs().then_some(d.loss.fraction));
    }
    cols.push(Arc::new(frac.finish()));
    for c in 0..12 {
        cols.push(col(&|i| s[i].initial[c]));
    }
    for c in 0..plan.model.state_dim() {
        cols.push(col(&|i| o[i].state[c]));
    }
    RecordBatch::try_new(schema.clone(), cols)
}

fn writer_props(schema: &Schema) -> WriterProperties {
    // Dictionaries only for the status names: a randomised parameter's dictionary would hold
    // every value of the row group (all distinct) besides the indices into it, built by hashing
    // each value, where byte-stream-split pages let zstd find the exponents' redundancy (a
    // constant column compresses to nearly nothing either way).
    let floats = schema
        .fields()
        .iter()
        .filter(|f| f.data_type() == &DataType::Float64)
        .map(|f| parquet::schema::types::ColumnPath::from(f.name().as_str()));
    floats
        .fold(
            WriterProperties::builder()
                .set_compression(Compression::ZSTD(ZstdLevel::default()))
                .set_max_row_group_row_count(Some(ROW_GROUP))
                .set_dictionary_enabled(false)
                .set_column_dictionary_enabled("status".into(), true),
            |p, col| p.set_column_encoding(col, parquet::basic::Encoding::BYTE_STREAM_SPLIT),
        )
        .build()
}

/// Writes `outcomes.parquet` of drones `outcomes` of drones `range` into `out` and returns their
/// summary. One pass in row-group blocks: each block's draws are re-drawn from the plan once
/// and feed both the rows and the statistics, so they never all sit in memory; the
/// accumulators add up exactly, so the blocks change nothing.
pub fn write_outcomes_and_summarize(
    out: &Path,
    plan: &Plan,
    engine: EngineKind,
    range: [u64; 2],
    outcomes: &[DroneOutcome],
) -> Result<Summary> {
    let path = out.join(OUTCOMES);
    let tmp = tmp_name(&path);
    let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let schema = schema(plan);
    let mut w = ArrowWriter::try_new(file, schema.clone(), Some(writer_props(&schema)))
        .map_err(|e| parquet_err(&tmp, e))?;
    let mut acc = Accumulators::new(plan, &[], &[]);
    for chunk in outcomes.chunks(ROW_GROUP) {
        let setups = setups_of(plan, chunk)?;
        acc.merge(&Accumulators::new(plan, chunk, &setups))?;
        let b = batch(plan, &schema, chunk, &setups).map_err(|e| parquet_err(&tmp, e))?;
        w.write(&b).map_err(|e| parquet_err(&tmp, e))?;
    }
    w.close().map_err(|e| parquet_err(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
    Ok(Summary::new(study(plan, engine), range, acc))
}

/// The draws of the drones of `outcomes`, in parallel.
fn setups_of(plan: &Plan, outcomes: &[DroneOutcome]) -> Result<Vec<DroneSetup>> {
    use rayon::prelude::*;
    outcomes.par_iter().map(|o| plan.setup(o.index)).collect()
}

/// Reads a `summary.json`.
pub fn read_summary(path: &Path) -> Result<Summary> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// Merges shard folders `dirs` into `out`: the accumulators add up, the outcome rows are
/// concatenated in drone order. The shards must be of one study and cover a contiguous range.
pub fn merge(out: &Path, dirs: &[PathBuf], overwrite: bool) -> Result<Summary> {
    if dirs.is_empty() {
        return Err(Error::invalid(
            "DIR",
            "none",
            "give at least one shard folder",
        ));
    }
    let mut shards = dirs
        .iter()
        .map(|d| Ok((read_summary(&d.join(SUMMARY))?, d.clone())))
        .collect::<Result<Vec<_>>>()?;
    shards.sort_by_key(|(s, _)| s.drone_range[0]);
    let study = shards[0].0.study.clone();
    let mut acc = shards[0].0.accumulators.clone();
    let mut end = shards[0].0.drone_range[1];
    for (s, d) in &shards[1..] {
        if s.study != study {
            return Err(Error::invalid(
                "DIR",
                d.display(),
                "shard of a different study (scenario, seed, drones or engine differ)",
            ));
        }
        if s.drone_range[0] != end {
            return Err(Error::invalid(
                "DIR",
                d.display(),
                format!(
                    "shards must cover contiguous drones: expected a shard starting at {end}, found {}",
                    s.drone_range[0]
                ),
            ));
        }
        end = s.drone_range[1];
        acc.merge(&s.accumulators)?;
    }
    let range = [shards[0].0.drone_range[0], end];
    prepare_dir(out, overwrite)?;
    // Outcome rows: copied batch by batch, in drone order.
    let path = out.join(OUTCOMES);
    let tmp = tmp_name(&path);
    let mut writer: Option<ArrowWriter<File>> = None;
    for (_, d) in &shards {
        let src = d.join(OUTCOMES);
        let f = File::open(&src).map_err(|e| Error::io(&src, e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(f)
            .map_err(|e| parquet_err(&src, e))?
            .with_batch_size(ROW_GROUP)
            .build()
            .map_err(|e| parquet_err(&src, e))?;
        for b in reader {
            let b = b.map_err(|e| parquet_err(&src, e))?;
            if writer.is_none() {
                let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
                writer = Some(
                    ArrowWriter::try_new(file, b.schema(), Some(writer_props(&b.schema())))
                        .map_err(|e| parquet_err(&tmp, e))?,
                );
            }
            let w = writer.as_mut().expect("created above");
            w.write(&b).map_err(|e| parquet_err(&tmp, e))?;
        }
    }
    if let Some(w) = writer {
        w.close().map_err(|e| parquet_err(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
    }
    let summary = Summary::new(study, range, acc);
    write_atomic(&out.join(SUMMARY), summary.to_json().as_bytes())?;
    let run = serde_json::json!({
        "command": "merge",
        "shards": shards.iter().map(|(s, d)| serde_json::json!({
            "dir": d.display().to_string(),
            "drone_range": s.drone_range,
        })).collect::<Vec<_>>(),
    });
    write_atomic(
        &out.join(RUN),
        (serde_json::to_string_pretty(&run).expect("json") + "\n").as_bytes(),
    )?;
    Ok(summary)
}

/// The table printed at the end of `run` and `merge`.
pub fn format_table(s: &Summary) -> String {
    let mut t = String::new();
    let p = &s.success_probability;
    t.push_str(&format!(
        "drones {} (indices {}..{}), {} {} dt {} s, {} steps, engine {}\n",
        s.drones,
        s.drone_range[0],
        s.drone_range[1],
        s.study.model,
        s.study.integrator,
        s.study.dt,
        s.study.steps,
        s.study.engine
    ));
    t.push_str(&format!(
        "success probability {:.4}  (Wilson 95 % CI [{:.4}, {:.4}])\n",
        p.estimate, p.ci95[0], p.ci95[1]
    ));
    t.push_str("status:");
    for (k, v) in &s.status_counts {
        t.push_str(&format!("  {k} {v}"));
    }
    t.push('\n');
    t.push_str(&format!(
        "{:<24} {:>8} {:>11} {:>11} {:>11} {:>11} {:>11}\n",
        "metric", "count", "mean", "p50", "p90", "p99", "max"
    ));
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4e}"));
    for (k, m) in &s.metrics {
        t.push_str(&format!(
            "{:<24} {:>8} {:>11} {:>11} {:>11} {:>11} {:>11}\n",
            k,
            m.count,
            f(m.mean),
            f(m.p50),
            f(m.p90),
            f(m.p99),
            f(m.max)
        ));
    }
    for sens in &s.sensitivity {
        t.push_str(&format!("success rate by {}:", sens.parameter));
        for b in &sens.bins {
            t.push_str(&match b.success_rate {
                Some(r) => format!(" {r:.2}"),
                None => " -".into(),
            });
        }
        t.push('\n');
    }
    t
}
