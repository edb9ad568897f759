//! Files of a study: `summary.json` (results only, byte-identical for the same scenario, seed
//! and engine), `outcomes.parquet` (one row per drone), `run.json` (timings, host, backend), and
//! the merge of shard folders. Every file is written under a temporary name and renamed when
//! complete, so a killed run leaves nothing that looks finished.

use super::stats::{Accumulators, Study, Summary, fnv1a};
use super::{DroneOutcome, DroneSetup, Plan, Status};
use crate::engine::Engine;
use crate::error::{Error, Result};
use arrow_array::builder::{Float64Builder, StringBuilder, UInt8Builder, UInt32Builder};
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
pub fn study(plan: &Plan, engine: &Engine) -> Study {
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

/// The advisory lock file of an output folder. A run or merge holds it exclusively from start
/// to end (its text names the holder); readers of a folder take it shared. The OS releases it
/// when the process ends, so a killed run never blocks the next one.
pub const LOCK: &str = ".quadbatch.lock";
/// The folder inside an output folder where a run writes its files until all are complete.
pub const STAGING: &str = ".quadbatch-staging";
/// The list of figures `quadbatch plot` wrote into `plots/`, so that a new study removes
/// those and nothing else of the user's.
pub const PLOTS_MANIFEST: &str = ".quadbatch-plots";

/// Every file name a study can publish, `summary.json` last: it is the completion marker, so a
/// folder without it holds no study (readers and `merge` refuse it).
pub const RESULT_FILES: [&str; 5] = [
    OUTCOMES,
    super::record::PARQUET,
    super::record::NPZ,
    RUN,
    SUMMARY,
];

/// Staging folders of this process, removed by [`remove_staging_folders`] when the process is
/// interrupted (Ctrl-C, SIGTERM): the signal handler cannot unwind the threads that own them.
static LIVE_STAGING: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Removes the staging folders of the runs in progress in this process, for a signal handler
/// that is about to end the process: an interrupted run leaves no `.partial` file behind and
/// the published results of the folder untouched. Files still being written by other threads
/// are unlinked with their folder. A publish in progress holds the list's lock and takes its
/// folder off the list first: the handler waits for it and then leaves its results alone.
pub fn remove_staging_folders() {
    let dirs = match LIVE_STAGING.lock() {
        Ok(d) => d,
        Err(p) => p.into_inner(),
    };
    for d in dirs.iter() {
        // A writer thread may create a file while the folder is being removed: retry a little.
        for _ in 0..8 {
            if std::fs::remove_dir_all(d).is_ok() || !d.exists() {
                break;
            }
        }
    }
    // Held until the process exits: no publish starts after the folders are gone.
    std::mem::forget(dirs);
}

/// Who holds a lock, as written into the lock file.
fn holder_text(command: &str) -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown host".into());
    format!(
        "quadbatch {command} (pid {} on {host}, started {})\n",
        std::process::id(),
        humantime::format_rfc3339_seconds(std::time::SystemTime::now())
    )
}

/// The holder named in lock file `path`, for an error message.
fn holder_of(path: &Path) -> String {
    match std::fs::read_to_string(path) {
        Ok(t) if !t.trim().is_empty() => t.trim().chars().take(200).collect(),
        _ => "another quadbatch process".into(),
    }
}

/// True for an error saying the file system has no `flock` (Lustre without `-o flock`, some
/// FUSE and SMB mounts): such a folder cannot be locked at all.
fn no_locks_here(e: &std::io::Error) -> bool {
    matches!(e.raw_os_error(), Some(38 | 95 | 37)) // ENOSYS, EOPNOTSUPP, ENOLCK
        || e.kind() == std::io::ErrorKind::Unsupported
}

/// Tries the lock on open file `f` (`path`, of folder `dir`): `Ok(true)` when held, `Ok(false)`
/// when the file system has no locks, an error naming the holder when another process has it.
fn try_lock(f: &File, path: &Path, dir: &Path, exclusive: bool) -> Result<bool> {
    let locked = if exclusive {
        f.try_lock()
    } else {
        f.try_lock_shared()
    };
    match locked {
        Ok(()) => Ok(true),
        Err(std::fs::TryLockError::WouldBlock) => {
            Err(Error::study(dir, format!("in use by {}", holder_of(path))))
        }
        Err(std::fs::TryLockError::Error(e)) if no_locks_here(&e) => Ok(false),
        Err(std::fs::TryLockError::Error(e)) => Err(Error::io(path, e)),
    }
}

/// The lock on a study folder's lock file, released explicitly when dropped. Closing the file
/// alone does not release it while a child process that another thread spawned meanwhile still
/// holds a copy of the descriptor (between its fork and its exec, which closes it): the folder
/// then stayed "in use" by this very process for a moment after its run had returned (seen in
/// the test suite, whose CLI tests spawn processes beside in-process runs). Unlocking releases
/// the lock of the open file description, so for every copy of it at once.
#[derive(Debug)]
pub struct DirLock(File);

impl Drop for DirLock {
    fn drop(&mut self) {
        // Nothing to release on a file system without locks: the error is ignored.
        let _ = self.0.unlock();
    }
}

/// Opens (creating it) and locks the lock file of `dir` exclusively for writer `command`, never
/// waiting, and writes the holder into it. On a file system without locks the folder goes
/// unlocked (nothing can lock it).
fn lock_dir(dir: &Path, command: &str) -> Result<DirLock> {
    use std::io::Write;
    let path = dir.join(LOCK);
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| Error::io(&path, e))?;
    if try_lock(&f, &path, dir, true)? {
        f.set_len(0).map_err(|e| Error::io(&path, e))?;
        f.write_all(holder_text(command).as_bytes())
            .map_err(|e| Error::io(&path, e))?;
    }
    Ok(DirLock(f))
}

/// Takes a shared lock on study folder `dir` for as long as the returned file lives: it fails
/// at once, naming the holder, while a run or merge writes into that folder. Reading needs no
/// write access: an existing lock file is opened read-only; where there is none and none can be
/// made (a colleague's folder, a read-only mount), no quadbatch process can be writing there
/// either, and the folder is read without a lock (`None`).
pub fn lock_for_reading(dir: &Path) -> Result<Option<DirLock>> {
    if !dir.is_dir() {
        return Err(Error::study(dir, "not a folder"));
    }
    let path = dir.join(LOCK);
    let opened = File::open(&path).or_else(|e| match e.kind() {
        std::io::ErrorKind::NotFound => std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path),
        _ => Err(e),
    });
    let f = match opened {
        Ok(f) => f,
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem
            ) =>
        {
            return Ok(None);
        }
        Err(e) => return Err(Error::io(&path, e)),
    };
    Ok(try_lock(&f, &path, dir, false)?.then_some(DirLock(f)))
}

/// True for the files and folders quadbatch itself keeps in an output folder besides results.
fn is_bookkeeping(name: &str) -> bool {
    name == LOCK || name == STAGING
}

/// True for a file name a study publishes, or its temporary name.
fn is_result(name: &str) -> bool {
    RESULT_FILES
        .iter()
        .any(|f| name == *f || name.strip_suffix(".partial").is_some_and(|stem| stem == *f))
}

/// An output folder held for one run or merge: locked exclusively from [`StudyDir::open`] on,
/// with a staging folder that receives every file; [`StudyDir::publish`] moves them in when all
/// are complete. Dropped unpublished (an error, a panic), it removes the staging folder and
/// leaves the folder's earlier results as they were.
#[derive(Debug)]
pub struct StudyDir {
    dir: PathBuf,
    staging: PathBuf,
    overwrite: bool,
    published: bool,
    _lock: DirLock,
}

impl StudyDir {
    /// Creates `dir` if needed and locks it for `command` (`run`, `merge`). Refuses a folder that
    /// holds anything but quadbatch's own bookkeeping unless `overwrite`, a folder another
    /// process holds (naming it), and a folder it cannot write into (before anything runs).
    pub fn open(dir: &Path, overwrite: bool, command: &str) -> Result<Self> {
        if dir.exists() && !dir.is_dir() {
            return Err(Error::study(dir, "exists and is not a folder"));
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let lock = lock_dir(dir, command)?;
        let non_empty = std::fs::read_dir(dir)
            .map_err(|e| Error::io(dir, e))?
            .filter_map(|e| e.ok())
            .any(|e| !is_bookkeeping(&e.file_name().to_string_lossy()));
        if non_empty && !overwrite {
            return Err(Error::study(
                dir,
                "folder exists and is not empty; pass --overwrite to replace its results",
            ));
        }
        // Left by a killed run: ours, and nobody else's now that we hold the lock.
        let staging = dir.join(STAGING);
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        }
        std::fs::create_dir(&staging).map_err(|e| Error::io(&staging, e))?;
        if let Ok(mut live) = LIVE_STAGING.lock() {
            live.push(staging.clone());
        }
        Ok(StudyDir {
            dir: dir.to_path_buf(),
            staging,
            overwrite,
            published: false,
            _lock: lock,
        })
    }

    /// The output folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Where the run writes its files.
    pub fn staging(&self) -> &Path {
        &self.staging
    }

    /// Replaces the folder's results by the staged files, all of them complete: the old
    /// `summary.json` goes first (from then on the folder holds no study), earlier results the
    /// new study does not replace go next, then the new files move in (a rename replaces a file
    /// in one step), `summary.json` last; the figures `quadbatch plot` listed go at the end,
    /// stale by then. Files that are not quadbatch's stay. A failure once the old summary is
    /// gone keeps the staging folder, which the error names: the new results are not lost.
    /// Signals wait for it: it holds the staging list's lock throughout.
    pub fn publish(mut self) -> Result<()> {
        let mut live = match LIVE_STAGING.lock() {
            Ok(l) => l,
            Err(p) => p.into_inner(),
        };
        live.retain(|d| d != &self.staging);
        let moved = self.move_in();
        drop(live);
        match moved {
            Ok(()) => {
                self.published = true;
                let _ = std::fs::remove_dir_all(&self.staging);
                if self.overwrite {
                    // Best effort: a figure that cannot be removed is stale, not lost data.
                    let _ = remove_listed_plots(&self.dir.join(crate::plot::PLOTS));
                }
                Ok(())
            }
            Err((e, false)) => Err(e),
            Err((e, true)) => {
                // Kept: the complete new results that did not move in are only there now.
                self.published = true;
                Err(Error::study(
                    &self.dir,
                    format!(
                        "publishing the results failed ({e}); the folder holds no complete study, the new results that did not move in are in {}",
                        self.staging.display()
                    ),
                ))
            }
        }
    }

    /// The moves of [`StudyDir::publish`]; an error says whether the old summary was gone.
    fn move_in(&self) -> std::result::Result<(), (Error, bool)> {
        let early = |e| (e, false);
        let staged: Vec<String> = std::fs::read_dir(&self.staging)
            .map_err(|e| early(Error::io(&self.staging, e)))?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        if let Some(f) = staged.iter().find(|f| !RESULT_FILES.contains(&f.as_str())) {
            return Err(early(Error::study(
                &self.staging,
                format!("unexpected file {f} among the staged results"),
            )));
        }
        if !staged.iter().any(|f| f == SUMMARY) {
            return Err(early(Error::study(
                &self.staging,
                "no summary.json staged: the study is incomplete",
            )));
        }
        let late = |e| (e, true);
        remove_if_present(&self.dir.join(SUMMARY)).map_err(early)?;
        if self.overwrite {
            for entry in std::fs::read_dir(&self.dir).map_err(|e| late(Error::io(&self.dir, e)))? {
                let path = entry.map_err(|e| late(Error::io(&self.dir, e)))?.path();
                let name = path.file_name().unwrap_or_default().to_string_lossy();
                if is_result(&name) && !staged.iter().any(|f| *f == name) && path.is_file() {
                    remove_if_present(&path).map_err(late)?;
                }
            }
        }
        for name in RESULT_FILES {
            if staged.iter().any(|f| f == name) {
                let (from, to) = (self.staging.join(name), self.dir.join(name));
                std::fs::rename(&from, &to).map_err(|e| late(Error::io(&to, e)))?;
            }
        }
        Ok(())
    }

    fn remove_staging(&self) {
        let _ = std::fs::remove_dir_all(&self.staging);
        if let Ok(mut live) = LIVE_STAGING.lock() {
            live.retain(|d| d != &self.staging);
        }
    }
}

impl Drop for StudyDir {
    fn drop(&mut self) {
        if !self.published {
            self.remove_staging();
        }
    }
}

fn remove_if_present(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// Removes the figures listed in `plots/.quadbatch-plots` (what `quadbatch plot` wrote), the
/// list, and the folder if nothing else is left in it: the user's own files there stay.
fn remove_listed_plots(plots: &Path) -> Result<()> {
    let manifest = plots.join(PLOTS_MANIFEST);
    let Ok(text) = std::fs::read_to_string(&manifest) else {
        return Ok(());
    };
    for name in text.lines().map(str::trim).filter(|n| !n.is_empty()) {
        // Only plain names inside plots/: a list edited to point elsewhere removes nothing.
        if Path::new(name).components().count() == 1 && !name.starts_with('.') {
            remove_if_present(&plots.join(name))?;
        }
    }
    remove_if_present(&manifest)?;
    let _ = std::fs::remove_dir(plots); // only succeeds when empty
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
        Field::new("event_step", DataType::UInt32, true),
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
        fields.push(Field::new(format!("{n}_step"), DataType::UInt32, true));
    }
    fields.push(fo("loss_of_effectiveness_fraction"));
    // Only for a law that detects the failure: the other studies keep their columns.
    if plan.draws_detection() {
        fields.push(fo("detection_delay_s"));
        fields.push(Field::new("detection_step", DataType::UInt32, true));
    }
    for n in crate::model::a::STATE_NAMES {
        fields.push(f(&format!("initial_{n}")));
    }
    // Only where the drones' intensities differ: a fixed one adds no column.
    if plan.draws_gust_intensity() {
        fields.push(f("gust_intensity"));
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
        ev.append_option((x.status != Status::Success).then_some(x.event_step as f64 * plan.dt));
    }
    cols.push(Arc::new(ev.finish()));
    let mut es = UInt32Builder::new();
    for x in o {
        es.append_option((x.status != Status::Success).then_some(x.event_step));
    }
    cols.push(Arc::new(es.finish()));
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
        let mut step = UInt32Builder::new();
        for d in s {
            let fd = f(d);
            rotor.append_option(fd.occurs().then_some(fd.rotor as u8 + 1));
            time.append_option(fd.occurs().then_some(fd.step as f64 * plan.dt));
            step.append_option(fd.occurs().then_some(fd.step));
        }
        cols.push(Arc::new(rotor.finish()));
        cols.push(Arc::new(time.finish()));
        cols.push(Arc::new(step.finish()));
    }
    let mut frac = Float64Builder::new();
    for d in s {
        frac.append_option(d.loss.occurs().then_some(d.loss.fraction));
    }
    cols.push(Arc::new(frac.finish()));
    if plan.draws_detection() {
        let mut delay = Float64Builder::new();
        let mut step = UInt32Builder::new();
        for d in s {
            let at = d.detected();
            delay.append_option(at.map(|k| (k - d.failure.step) as f64 * plan.dt));
            step.append_option(at);
        }
        cols.push(Arc::new(delay.finish()));
        cols.push(Arc::new(step.finish()));
    }
    for c in 0..12 {
        cols.push(col(&|i| s[i].initial[c]));
    }
    if plan.draws_gust_intensity() {
        cols.push(col(&|i| s[i].gust_intensity));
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
    engine: &Engine,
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
    let summary = Summary::new(study(plan, engine), range, acc);
    w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
        SUMMARY_HASH_KEY.into(),
        fnv1a(&summary.to_json()),
    ));
    w.close().map_err(|e| parquet_err(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
    Ok(summary)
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

/// Key of `outcomes.parquet`'s metadata holding the FNV-1a hash of the `summary.json` written
/// with it: `merge` checks each shard's pair against it (a file copied from another shard or run
/// is refused).
pub const SUMMARY_HASH_KEY: &str = "quadbatch.summary_fnv1a";

/// Index ranges `[start, end)` of `0..total` that `covered` (sorted by start, not overlapping)
/// leaves out.
fn gaps(covered: &[[u64; 2]], total: u64) -> Vec<[u64; 2]> {
    let mut out = Vec::new();
    let mut at = 0;
    for r in covered {
        if r[0] > at {
            out.push([at, r[0]]);
        }
        at = at.max(r[1]);
    }
    if at < total {
        out.push([at, total]);
    }
    out
}

/// `a..b, c..d` for a message.
fn ranges_text(r: &[[u64; 2]]) -> String {
    r.iter()
        .map(|[a, b]| format!("{a}..{b}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The canonical form of `p`, also for a path that does not exist yet: its deepest existing
/// ancestor canonicalised, the rest appended with `.` and `..` resolved lexically.
fn canonical(p: &Path) -> PathBuf {
    use std::path::Component;
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let parts: Vec<Component<'_>> = abs.components().collect();
    for k in (1..=parts.len()).rev() {
        let head: PathBuf = parts[..k].iter().collect();
        if let Ok(mut c) = head.canonicalize() {
            for part in &parts[k..] {
                match part {
                    Component::ParentDir => {
                        c.pop();
                    }
                    Component::CurDir => {}
                    other => c.push(other),
                }
            }
            return c;
        }
    }
    abs
}

/// One shard folder read for a merge, held under a shared lock.
struct Shard {
    dir: PathBuf,
    summary: Summary,
    _lock: Option<DirLock>,
}

/// Reads shard folder `d`: its lock (shared), `summary.json` (the completion marker) and the
/// check that its `outcomes.parquet` was written with that summary.
fn read_shard(d: &Path) -> Result<Shard> {
    let lock = lock_for_reading(d)?;
    let path = d.join(SUMMARY);
    if !path.is_file() {
        return Err(Error::study(
            d,
            "holds no summary.json: not a complete study (a run still going, failed or killed)",
        ));
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let summary: Summary = serde_json::from_str(&text).map_err(|e| Error::Json {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    if let Some(m) = &summary.missing_drone_ranges {
        return Err(Error::study(
            d,
            format!(
                "is a partial merge (drones {} missing): merge its shards with the others instead",
                ranges_text(m)
            ),
        ));
    }
    let src = d.join(OUTCOMES);
    let f = File::open(&src).map_err(|e| Error::io(&src, e))?;
    let meta = parquet::file::reader::FileReader::metadata(
        &parquet::file::reader::SerializedFileReader::new(f).map_err(|e| parquet_err(&src, e))?,
    )
    .file_metadata()
    .key_value_metadata()
    .and_then(|kv| kv.iter().find(|k| k.key == SUMMARY_HASH_KEY))
    .and_then(|k| k.value.clone());
    if meta.as_deref() != Some(fnv1a(&text).as_str()) {
        return Err(Error::study(
            src,
            "was not written with this folder's summary.json (copied from another shard or run?)",
        ));
    }
    Ok(Shard {
        dir: d.to_path_buf(),
        summary,
        _lock: lock,
    })
}

/// Merges shard folders `dirs` into `out`: the accumulators add up, the outcome rows are
/// concatenated in drone order. The shards must be of one study, must not overlap, and must
/// cover every drone of it (`0..drones_total`) unless `partial`, which the summary then
/// records (`missing_drone_ranges`). `out` may not be, or lie inside, any of the shards; it is
/// written like a run's folder: locked, staged, published when complete.
pub fn merge(out: &Path, dirs: &[PathBuf], overwrite: bool, partial: bool) -> Result<Summary> {
    if dirs.is_empty() {
        return Err(Error::invalid(
            "DIR",
            "none",
            "give at least one shard folder",
        ));
    }
    let out_c = canonical(out);
    for d in dirs {
        if out_c.starts_with(canonical(d)) {
            return Err(Error::study(
                out,
                format!(
                    "is, or lies inside, the shard folder {}: merge into a folder of its own",
                    d.display()
                ),
            ));
        }
    }
    let mut shards = dirs
        .iter()
        .map(|d| read_shard(d))
        .collect::<Result<Vec<_>>>()?;
    shards.sort_by_key(|s| s.summary.drone_range);
    let study = shards[0].summary.study.clone();
    let mut acc = shards[0].summary.accumulators.clone();
    for (prev, s) in shards.iter().zip(&shards[1..]) {
        if s.summary.study != study {
            return Err(Error::study(
                &s.dir,
                format!(
                    "shard of a different study than {} (scenario, seed, drones or engine differ)",
                    shards[0].dir.display()
                ),
            ));
        }
        let (a, b) = (prev.summary.drone_range, s.summary.drone_range);
        if b[0] < a[1] {
            return Err(Error::study(
                &s.dir,
                format!(
                    "drones {}..{} overlap {}..{} of {}: each drone must come from one shard",
                    b[0],
                    b[1],
                    a[0],
                    a[1],
                    prev.dir.display()
                ),
            ));
        }
        acc.merge(&s.summary.accumulators)?;
    }
    let covered: Vec<[u64; 2]> = shards.iter().map(|s| s.summary.drone_range).collect();
    let missing = gaps(&covered, study.drones_total);
    if !missing.is_empty() && !partial {
        return Err(Error::invalid(
            "DIR",
            format!("{} folder(s)", shards.len()),
            format!(
                "the shards leave out drones {} of 0..{}; run the missing shards, or pass --partial to merge part of the study",
                ranges_text(&missing),
                study.drones_total
            ),
        ));
    }
    let range = [covered[0][0], covered[covered.len() - 1][1]];
    let target = StudyDir::open(out, overwrite, "merge")?;
    let staging = target.staging().to_path_buf();
    let mut summary = Summary::new(study, range, acc);
    summary.missing_drone_ranges = (!missing.is_empty()).then_some(missing);
    let summary_text = summary.to_json();
    // Outcome rows: copied batch by batch, in drone order, each shard's indices checked to be
    // exactly its range.
    let path = staging.join(OUTCOMES);
    let tmp = tmp_name(&path);
    let mut writer: Option<ArrowWriter<File>> = None;
    for s in &shards {
        let src = s.dir.join(OUTCOMES);
        let f = File::open(&src).map_err(|e| Error::io(&src, e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(f)
            .map_err(|e| parquet_err(&src, e))?
            .with_batch_size(ROW_GROUP)
            .build()
            .map_err(|e| parquet_err(&src, e))?;
        let [start, end] = s.summary.drone_range;
        let mut next = start;
        for b in reader {
            let b = b.map_err(|e| parquet_err(&src, e))?;
            let index = b
                .column_by_name("index")
                .and_then(|c| c.as_any().downcast_ref::<UInt64Array>())
                .ok_or_else(|| parquet_err(&src, "no UInt64 column `index`"))?;
            for &i in index.values() {
                if i != next || i >= end {
                    return Err(Error::study(
                        src,
                        format!(
                            "row for drone {i} where drone {next} was due: the file does not hold drones {start}..{end} of its summary.json in order"
                        ),
                    ));
                }
                next += 1;
            }
            // The shard's own file metadata (its summary hash) stays behind.
            let schema = Arc::new(
                b.schema()
                    .as_ref()
                    .clone()
                    .with_metadata(std::collections::HashMap::new()),
            );
            let b = b.with_schema(schema).map_err(|e| parquet_err(&src, e))?;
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
        if next != end {
            return Err(Error::study(
                src,
                format!(
                    "holds drones {start}..{next}, its summary.json {start}..{end}: the file is incomplete"
                ),
            ));
        }
    }
    let mut w = writer.ok_or_else(|| parquet_err(&tmp, "no rows in any shard"))?;
    w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
        SUMMARY_HASH_KEY.into(),
        fnv1a(&summary_text),
    ));
    w.close().map_err(|e| parquet_err(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
    let run = serde_json::json!({
        "command": "merge",
        "partial": summary.missing_drone_ranges.is_some(),
        "shards": shards.iter().map(|s| serde_json::json!({
            "dir": s.dir.display().to_string(),
            "drone_range": s.summary.drone_range,
        })).collect::<Vec<_>>(),
    });
    write_atomic(
        &staging.join(RUN),
        (serde_json::to_string_pretty(&run).expect("json") + "\n").as_bytes(),
    )?;
    write_atomic(&staging.join(SUMMARY), summary_text.as_bytes())?;
    target.publish()?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dropped_lock_is_released_while_a_copy_of_its_descriptor_lives() {
        // A copy of the descriptor stands for a child process spawned between the lock and its
        // release (it holds one until its exec): the folder must be free once the lock drops.
        let dir = std::env::temp_dir().join(format!("quadbatch-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let lock = lock_dir(&dir, "run").expect("lock");
        let copy = lock.0.try_clone().expect("a copy of the descriptor");
        let e = lock_for_reading(&dir).expect_err("held for writing");
        assert!(e.to_string().contains("in use"), "{e}");
        drop(lock);
        let read = lock_for_reading(&dir).expect("free once the lock is dropped");
        assert!(read.is_some(), "a shared lock taken");
        drop((read, copy));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
