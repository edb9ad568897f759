//! What the trajectory figures draw, read from `trajectories.parquet` (and, for the
//! survivors, `outcomes.parquet`): the samples of the first drones, in bounded memory.

use super::parquet_err;
use crate::error::{Error, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, UInt8Type, UInt32Type, UInt64Type};
use arrow_array::{Array, ArrayRef, BooleanArray, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ArrowPredicateFn, ParquetRecordBatchReaderBuilder, RowFilter};
use std::path::Path;

/// Points kept per drone and line; a longer record is thinned by halving (see [`Track::push`]).
const MAX_POINTS: usize = 4096;

/// One kept sample of a drone: time [s] (or step), north, east, down [m], tilt [rad].
#[derive(Clone, Copy)]
pub(super) struct Sample {
    pub(super) t: f64,
    pub(super) n: f64,
    pub(super) e: f64,
    pub(super) d: f64,
    pub(super) tilt: f64,
}

/// The kept samples of one drone, thinned to at most `2 MAX_POINTS` whatever the record's
/// length, ending at the drone's event (or its last sample).
pub(super) struct Track {
    pub(super) drone: u64,
    /// First physics step of the rotor failure and of its detection by the law, from the
    /// file's per-drone draws (`rotor_failure_step`, `detection_step`), where it has them.
    failure_step: Option<u64>,
    detection_step: Option<u64>,
    /// The first samples at or after those steps (kept whatever the thinning).
    pub(super) at_failure: Option<Sample>,
    pub(super) at_detection: Option<Sample>,
    pub(super) samples: Vec<Sample>,
    /// Keep every `stride`-th sample; doubles each time the buffer fills.
    stride: u64,
    seen: u64,
    pub(super) last: Option<Sample>,
    /// Status code of the event that ended the drone, if any.
    pub(super) event: Option<u8>,
}

impl Track {
    fn new(drone: u64) -> Self {
        Track {
            drone,
            failure_step: None,
            detection_step: None,
            at_failure: None,
            at_detection: None,
            samples: Vec::new(),
            stride: 1,
            seen: 0,
            last: None,
            event: None,
        }
    }

    fn push(&mut self, s: Sample, status: u8, step: Option<u64>) {
        if self.event.is_some() {
            // The engines freeze a drone at its event; later rows repeat the frozen state.
            return;
        }
        if let Some(k) = step {
            if self.at_failure.is_none() && self.failure_step.is_some_and(|f| k >= f) {
                self.at_failure = Some(s);
            }
            if self.at_detection.is_none() && self.detection_step.is_some_and(|f| k >= f) {
                self.at_detection = Some(s);
            }
        }
        if self.seen.is_multiple_of(self.stride) {
            self.samples.push(s);
            if self.samples.len() >= 2 * MAX_POINTS {
                let mut k = 0;
                self.samples.retain(|_| {
                    k += 1;
                    k % 2 == 1
                });
                self.stride *= 2;
            }
        }
        self.seen += 1;
        self.last = Some(s);
        if status != 0 {
            self.event = Some(status);
        }
    }

    /// The kept samples, the last one included even where thinning skipped it.
    pub(super) fn points(&self) -> Vec<Sample> {
        let mut v = self.samples.clone();
        if self.seen > 0 && !(self.seen - 1).is_multiple_of(self.stride) {
            v.extend(self.last);
        }
        v
    }
}

/// Trajectories of the drawn drones and which figures their columns allow.
pub(super) struct Tracks {
    pub(super) tracks: Vec<Track>,
    /// "surviving" or "recorded": which drones the figures show.
    pub(super) which: &'static str,
    /// x-axis label of the time figures.
    pub(super) time_label: &'static str,
    pub(super) has_top: bool,
    pub(super) has_alt: bool,
    pub(super) has_tilt: bool,
    pub(super) has_status: bool,
}

/// A numeric column of `batch` as f64 (null -> NaN); `None` where it is absent.
fn column_f64(path: &Path, batch: &RecordBatch, name: &str) -> Result<Option<Vec<f64>>> {
    let Some(c) = batch.column_by_name(name) else {
        return Ok(None);
    };
    let get = |i: usize, v: f64| if c.is_null(i) { f64::NAN } else { v };
    let v: Vec<f64> = match c.data_type() {
        DataType::Float32 => {
            let a = c.as_primitive::<Float32Type>();
            (0..a.len())
                .map(|i| get(i, f64::from(a.value(i))))
                .collect()
        }
        DataType::Float64 => {
            let a = c.as_primitive::<Float64Type>();
            (0..a.len()).map(|i| get(i, a.value(i))).collect()
        }
        DataType::UInt32 => {
            let a = c.as_primitive::<UInt32Type>();
            (0..a.len())
                .map(|i| get(i, f64::from(a.value(i))))
                .collect()
        }
        t => {
            return Err(Error::invalid(
                format!("{}: column `{name}`", path.display()),
                t,
                "expected a Float32, Float64 or UInt32 column",
            ));
        }
    };
    Ok(Some(v))
}

/// Drone indices of a `drone` column (UInt32 or UInt64, checked against the schema before).
fn drone_ids(c: &ArrayRef) -> Vec<Option<u64>> {
    match c.data_type() {
        DataType::UInt32 => c
            .as_primitive::<UInt32Type>()
            .iter()
            .map(|v| v.map(u64::from))
            .collect(),
        DataType::UInt64 => c.as_primitive::<UInt64Type>().iter().collect(),
        _ => vec![None; c.len()],
    }
}

/// Indices of the drones whose status is `success` in the outcomes file `path`, sorted.
pub(super) fn successes(path: &Path) -> Result<Vec<u64>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| parquet_err(path, e))?;
    let projection = ProjectionMask::columns(builder.parquet_schema(), ["index", "status"]);
    let reader = builder
        .with_projection(projection)
        .build()
        .map_err(|e| parquet_err(path, e))?;
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| parquet_err(path, e))?;
        let (Some(index), Some(status)) = (
            batch.column_by_name("index"),
            batch.column_by_name("status"),
        ) else {
            return Err(parquet_err(path, "needs the columns `index` and `status`"));
        };
        let (Some(index), Some(status)) = (
            index.as_primitive_opt::<UInt64Type>(),
            status.as_string_opt::<i32>(),
        ) else {
            return Err(parquet_err(
                path,
                "`index` must be UInt64 and `status` Utf8",
            ));
        };
        for (i, st) in index.iter().zip(status.iter()) {
            if let (Some(i), Some("success")) = (i, st) {
                out.push(i);
            }
        }
    }
    out.sort_unstable();
    Ok(out)
}

/// Reads the trajectories of the first `max` drones of `path` (of those in `only`, sorted,
/// when given): only the columns the figures use, and only those drones' rows (a row filter
/// on `drone`), so a file of 1e8 rows streams through in bounded memory. `None` where the file
/// lacks `drone` or a time column, or holds none of `only`.
pub(super) fn read_tracks(
    path: &Path,
    dt: Option<f64>,
    max: usize,
    only: Option<&[u64]>,
) -> Result<Option<Tracks>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| parquet_err(path, e))?;
    let schema = builder.schema().clone();
    let has = |c: &str| schema.column_with_name(c).is_some();
    // Without `time_s` the step times the study's dt is the time; without dt, the step.
    let time_label = match (has("time_s"), has("step"), dt) {
        (true, _, _) | (false, true, Some(_)) => "time [s]",
        (false, true, None) => "step",
        (false, false, _) => return Ok(None),
    };
    // Without drone indices the rows cannot be told apart into trajectories.
    match schema.field_with_name("drone").map(|f| f.data_type()) {
        Ok(DataType::UInt32 | DataType::UInt64) => {}
        Ok(t) => {
            return Err(Error::invalid(
                format!("{}: column `drone`", path.display()),
                t,
                "expected UInt32 or UInt64",
            ));
        }
        Err(_) => return Ok(None),
    }
    let has_status = matches!(
        schema.field_with_name("status").map(|f| f.data_type()),
        Ok(DataType::UInt8)
    );
    let (has_top, has_alt, has_tilt) = (has("pos_n") && has("pos_e"), has("pos_d"), has("tilt"));
    if !(has_top || has_alt || has_tilt) {
        return Ok(None);
    }
    // The fault's and the detection's steps (per-drone draws, on the rows of step 0) are
    // marked where the file has them; they are met against each row's step.
    let marks = has("step") && (has("rotor_failure_step") || has("detection_step"));
    let wanted: Vec<&str> = [
        "drone",
        "time_s",
        "step",
        "status",
        "pos_n",
        "pos_e",
        "pos_d",
        "tilt",
        "rotor_failure_step",
        "detection_step",
    ]
    .into_iter()
    .filter(|c| {
        has(c) && (*c != "step" || !has("time_s") || marks) && (*c != "status" || has_status)
    })
    .collect();
    let pschema = builder.parquet_schema();
    let projection = ProjectionMask::columns(pschema, wanted.iter().copied());
    // Rows are sorted by step then drone, so the first distinct drones are met at the first
    // samples; the predicate keeps them and skips every other drone's rows undecoded.
    let mut chosen: Vec<u64> = Vec::with_capacity(max);
    let survivors = only.is_some();
    let only = only.map(<[u64]>::to_vec);
    let predicate = ArrowPredicateFn::new(
        ProjectionMask::columns(pschema, ["drone"]),
        move |b: RecordBatch| {
            Ok(BooleanArray::from_iter(
                drone_ids(b.column(0)).into_iter().map(|d| {
                    let keep = d.is_some_and(|v| {
                        let allowed = only.as_ref().is_none_or(|o| o.binary_search(&v).is_ok());
                        let keep = chosen.contains(&v) || (chosen.len() < max && allowed);
                        if keep && !chosen.contains(&v) {
                            chosen.push(v);
                        }
                        keep
                    });
                    Some(keep)
                }),
            ))
        },
    );
    let reader = builder
        .with_projection(projection)
        .with_row_filter(RowFilter::new(vec![Box::new(predicate)]))
        .build()
        .map_err(|e| parquet_err(path, e))?;

    let mut tracks: Vec<Track> = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| parquet_err(path, e))?;
        let rows = batch.num_rows();
        let nan = || vec![f64::NAN; rows];
        let drone = batch
            .column_by_name("drone")
            .map(drone_ids)
            .ok_or_else(|| parquet_err(path, "column `drone` missing from a batch"))?;
        let t = match column_f64(path, &batch, "time_s")? {
            Some(t) => t,
            None => {
                let s = column_f64(path, &batch, "step")?.unwrap_or_else(nan);
                s.into_iter().map(|s| s * dt.unwrap_or(1.0)).collect()
            }
        };
        let n = column_f64(path, &batch, "pos_n")?.unwrap_or_else(nan);
        let e = column_f64(path, &batch, "pos_e")?.unwrap_or_else(nan);
        let d = column_f64(path, &batch, "pos_d")?.unwrap_or_else(nan);
        let tilt = column_f64(path, &batch, "tilt")?.unwrap_or_else(nan);
        let step = column_f64(path, &batch, "step")?;
        let fail = column_f64(path, &batch, "rotor_failure_step")?;
        let detect = column_f64(path, &batch, "detection_step")?;
        let status = batch
            .column_by_name("status")
            .map(|c| c.as_primitive::<UInt8Type>().clone());
        for i in 0..rows {
            // The row filter passed no null index.
            let Some(id) = drone[i] else { continue };
            let k = match tracks.iter().position(|t| t.drone == id) {
                Some(k) => k,
                None => {
                    tracks.push(Track::new(id));
                    tracks.len() - 1
                }
            };
            let st = status
                .as_ref()
                .map_or(0, |s| if s.is_null(i) { 0 } else { s.value(i) });
            let s = Sample {
                t: t[i],
                n: n[i],
                e: e[i],
                d: d[i],
                tilt: tilt[i],
            };
            // Null (NaN) on every row but the drone's first.
            let whole = |c: &Option<Vec<f64>>| {
                c.as_ref()
                    .map(|v| v[i])
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .map(|x| x as u64)
            };
            let tr = &mut tracks[k];
            tr.failure_step = tr.failure_step.or(whole(&fail));
            tr.detection_step = tr.detection_step.or(whole(&detect));
            tr.push(s, st, whole(&step));
        }
    }
    if tracks.is_empty() {
        return Ok(None);
    }
    tracks.sort_by_key(|t| t.drone);
    Ok(Some(Tracks {
        which: if survivors { "surviving" } else { "recorded" },
        tracks,
        time_label,
        has_top,
        has_alt,
        has_tilt,
        has_status,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::{ArrayRef, Float32Array, UInt64Array};
    use arrow_schema::{Field, Schema};
    use std::sync::Arc;

    use super::super::MAX_DRONES;
    use crate::mc::record::PARQUET as TRAJECTORIES;

    /// 25 drones x 20 000 samples: the reader keeps the first 20 drones, each thinned to at
    /// most `2 MAX_POINTS` samples that still span the whole record.
    #[test]
    fn read_tracks_keeps_twenty_drones_in_bounded_memory() {
        const DRONES: u64 = 25;
        const SAMPLES: usize = 20_000;
        let dir = std::env::temp_dir().join(format!("quadbatch-plot-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join(TRAJECTORIES);
        let schema = Arc::new(Schema::new(vec![
            Field::new("time_s", DataType::Float64, false),
            // Drone indices are not contiguous in a sampled record.
            Field::new("drone", DataType::UInt64, false),
            Field::new("tilt", DataType::Float32, false),
        ]));
        let rows = SAMPLES * DRONES as usize;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(arrow_array::Float64Array::from_iter_values(
                (0..rows).map(|r| (r / DRONES as usize) as f64 * 1e-3),
            )),
            Arc::new(UInt64Array::from_iter_values(
                (0..rows).map(|r| 3 * (r as u64 % DRONES)),
            )),
            Arc::new(Float32Array::from_iter_values((0..rows).map(|r| r as f32))),
        ];
        let batch = RecordBatch::try_new(schema.clone(), cols).expect("batch");
        let file = std::fs::File::create(&path).expect("create");
        let mut w = parquet::arrow::ArrowWriter::try_new(file, schema, None).expect("writer");
        w.write(&batch).expect("write");
        w.close().expect("close");

        let t = read_tracks(&path, None, MAX_DRONES, None)
            .expect("read")
            .expect("time and drone columns present");
        let _ = std::fs::remove_dir_all(&dir);
        assert!(
            !t.has_top && !t.has_alt && t.has_tilt,
            "only tilt is present"
        );
        let ids: Vec<u64> = t.tracks.iter().map(|tr| tr.drone).collect();
        assert_eq!(
            ids,
            (0..MAX_DRONES as u64).map(|d| 3 * d).collect::<Vec<_>>()
        );
        for tr in &t.tracks {
            let p = tr.points();
            assert_eq!(
                tr.seen, SAMPLES as u64,
                "drone {}: every row seen",
                tr.drone
            );
            assert!(
                p.len() <= 2 * MAX_POINTS + 1,
                "drone {}: {} points",
                tr.drone,
                p.len()
            );
            assert!(
                p.len() >= MAX_POINTS,
                "drone {}: {} points",
                tr.drone,
                p.len()
            );
            assert_eq!(
                p[0].t, 0.0,
                "drone {}: starts at the first sample",
                tr.drone
            );
            let last = (SAMPLES - 1) as f64 * 1e-3;
            assert_eq!(
                p[p.len() - 1].t,
                last,
                "drone {}: ends at the last",
                tr.drone
            );
            assert!(
                p.windows(2).all(|w| w[0].t < w[1].t),
                "drone {}: in order",
                tr.drone
            );
        }
    }
}
