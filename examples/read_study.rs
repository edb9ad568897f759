//! Reads a study folder written by `quadbatch run` as any user program would, with
//! `serde_json`, `parquet` and `arrow` only: the success probability with its 95 % interval and
//! the outcome counts from `summary.json`, and the five drones with the largest position error
//! from `outcomes.parquet`.
//!
//! ```sh
//! cargo run --release -- run scenarios/robustness_f450.toml --out results/robustness --drones 1000
//! cargo run --example read_study -- results/robustness
//! ```
//!
//! Any problem (missing folder or file, malformed JSON, a missing column) is one line on stderr
//! naming the file, and exit status 1; no argument prints the usage and exits 2.

use arrow_array::{Array, Float64Array, RecordBatch, StringArray, UInt64Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Rows of the worst-drones table.
const WORST: usize = 5;

/// One drone's row of `outcomes.parquet`, the columns this example reads.
struct Row {
    index: u64,
    status: String,
    /// Largest distance to the setpoint [m].
    max_error_m: f64,
    /// RMS distance to the setpoint [m].
    rms_error_m: f64,
    /// Largest tilt [rad].
    max_tilt_rad: f64,
}

/// An error message naming the file it is about.
fn at(path: &Path, what: impl std::fmt::Display) -> String {
    format!("{}: {what}", path.display())
}

/// `summary.json`: success probability line and the outcome counts.
fn read_summary(path: &Path) -> Result<String, String> {
    let text = std::fs::read_to_string(path).map_err(|e| at(path, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| at(path, format!("not JSON: {e}")))?;
    let num = |ptr: &str| {
        v.pointer(ptr)
            .and_then(Value::as_f64)
            .ok_or_else(|| at(path, format!("no number at {ptr}")))
    };
    let p = num("/success_probability/estimate")?;
    let (lo, hi) = (
        num("/success_probability/ci95/0")?,
        num("/success_probability/ci95/1")?,
    );
    let drones = num("/drones")?;
    let counts = v
        .get("status_counts")
        .and_then(Value::as_object)
        .ok_or_else(|| at(path, "no status_counts object"))?;
    let mut out = format!(
        "success probability {:.4} (95 % interval {lo:.4} .. {hi:.4}) over {drones} drones\noutcomes:",
        p
    );
    for (status, n) in counts {
        let n = n
            .as_u64()
            .ok_or_else(|| at(path, format!("status_counts.{status} is not a count")))?;
        out.push_str(&format!("\n  {status:<16} {n}"));
    }
    Ok(out)
}

/// Every row of `outcomes.parquet`, the columns of [`Row`].
fn read_outcomes(path: &Path) -> Result<Vec<Row>, String> {
    let file = std::fs::File::open(path).map_err(|e| at(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| at(path, format!("not a Parquet file: {e}")))?;
    let mut rows = Vec::new();
    for batch in reader {
        let b = batch.map_err(|e| at(path, e))?;
        let index = column::<UInt64Array>(&b, "index", path)?;
        let status = column::<StringArray>(&b, "status", path)?;
        let max_e = column::<Float64Array>(&b, "max_position_error_m", path)?;
        let rms_e = column::<Float64Array>(&b, "rms_position_error_m", path)?;
        let tilt = column::<Float64Array>(&b, "max_tilt_rad", path)?;
        for i in 0..b.num_rows() {
            rows.push(Row {
                index: index.value(i),
                status: status.value(i).to_string(),
                max_error_m: max_e.value(i),
                rms_error_m: rms_e.value(i),
                max_tilt_rad: tilt.value(i),
            });
        }
    }
    Ok(rows)
}

/// Column `name` of `b` as an `A`, or an error naming the file and the column.
fn column<'a, A: Array + 'static>(
    b: &'a RecordBatch,
    name: &str,
    path: &Path,
) -> Result<&'a A, String> {
    b.column_by_name(name)
        .ok_or_else(|| at(path, format!("no column {name}")))?
        .as_any()
        .downcast_ref::<A>()
        .ok_or_else(|| at(path, format!("column {name} has an unexpected type")))
}

/// The report of study folder `dir`.
fn report(dir: &Path) -> Result<String, String> {
    if !dir.is_dir() {
        return Err(at(dir, "not a folder"));
    }
    let mut out = read_summary(&dir.join("summary.json"))?;
    let mut rows = read_outcomes(&dir.join("outcomes.parquet"))?;
    // Largest error first; a NaN (never written for a finished drone) sorts last.
    rows.sort_by(|a, b| b.max_error_m.total_cmp(&a.max_error_m));
    out.push_str(&format!(
        "\nworst {} of {} drones by max position error:\n{:>10}  {:<16} {:>12} {:>12} {:>13}",
        WORST.min(rows.len()),
        rows.len(),
        "drone",
        "status",
        "max err [m]",
        "rms err [m]",
        "max tilt [°]"
    ));
    for r in rows.iter().take(WORST) {
        out.push_str(&format!(
            "\n{:>10}  {:<16} {:>12.4} {:>12.4} {:>13.2}",
            r.index,
            r.status,
            r.max_error_m,
            r.rms_error_m,
            r.max_tilt_rad.to_degrees()
        ));
    }
    Ok(out)
}

fn main() -> ExitCode {
    let Some(dir) = std::env::args_os().nth(1).map(PathBuf::from) else {
        eprintln!(
            "usage: cargo run --example read_study -- STUDY_FOLDER (written by quadbatch run)"
        );
        return ExitCode::from(2);
    };
    match report(&dir) {
        Ok(text) => {
            println!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("read_study: {e}");
            ExitCode::FAILURE
        }
    }
}
