//! A study run into its folder ([`run_to_dir`], [`RunOptions`], [`RunReport`]) and shards.

use super::{DroneOutcome, Plan, check_memory, output, record, stats};
use crate::engine::Engine;
use crate::error::{Error, Result};

/// The drones of shard `k` of `m` of a study of `n`: a contiguous slice
/// `[floor(k n / m), floor((k + 1) n / m))`.
pub fn shard_range(n: u64, k: u64, m: u64) -> Result<core::ops::Range<u64>> {
    if m == 0 || k >= m {
        return Err(Error::invalid(
            "--shard",
            format!("{k}/{m}"),
            "expected k/M with 0 <= k < M",
        ));
    }
    if m > n {
        return Err(Error::invalid(
            "--shard",
            format!("{k}/{m}"),
            format!("more shards than drones ({n})"),
        ));
    }
    let at = |j: u64| ((j as u128 * n as u128) / m as u128) as u64;
    Ok(at(k)..at(k + 1))
}

/// Parses `k/M`.
pub fn parse_shard(s: &str) -> Result<(u64, u64)> {
    let bad = || Error::invalid("--shard", s, "expected k/M, e.g. 0/4 (k counts from 0)");
    let (k, m) = s.split_once('/').ok_or_else(bad)?;
    Ok((
        k.trim().parse().map_err(|_| bad())?,
        m.trim().parse().map_err(|_| bad())?,
    ))
}

/// What a finished study reports besides its files.
#[derive(Clone, Debug)]
pub struct RunReport {
    /// The summary written to `summary.json`.
    pub summary: stats::Summary,
    /// Wall time of the simulation alone [s].
    pub sim_seconds: f64,
    /// Physics steps simulated (frozen drones stop counting).
    pub drone_steps: u64,
    /// The dataset written, with its row count (drones x samples).
    pub dataset: Option<(std::path::PathBuf, u64)>,
}

/// How a study runs into its folder ([`run_to_dir`]): which drones, whether it may replace the
/// folder's earlier results, its progress callback, what `run.json` keeps besides the run's
/// conditions, and a flag that stops it.
pub struct RunOptions<'a> {
    /// The drones to simulate (a shard's range; the whole study by default).
    pub range: core::ops::Range<u64>,
    /// Replace the folder's earlier results (only once every new file is complete).
    pub overwrite: bool,
    /// Called with the drones done now and then.
    pub progress: &'a (dyn Fn(u64) + Sync),
    /// An object merged into `run.json` (the shard `[k, M]`, the command line), or null.
    pub extra: serde_json::Value,
    /// When it becomes true (a signal handler, another thread) the run stops within one slice
    /// of drones and returns [`Error::Interrupted`], leaving the folder as an error does
    /// (earlier results untouched, no temporary file). Without a `[record]` section the drones
    /// run in slices of the range, each drone's outcome a function of its own draws only, so
    /// the files are the same bits as an uncancellable run's; a recording run checks the flag
    /// at each block of rows.
    pub cancel: Option<&'a std::sync::atomic::AtomicBool>,
}

impl RunOptions<'_> {
    /// Every drone of `plan`, no overwrite, no progress, nothing extra, no stop.
    pub fn new(plan: &Plan) -> Self {
        RunOptions {
            range: 0..plan.drones,
            overwrite: false,
            progress: &|_| {},
            extra: serde_json::Value::Null,
            cancel: None,
        }
    }
}

/// Simulates drones `opts.range` of `plan` on `engine` and writes `summary.json`,
/// `outcomes.parquet` and `run.json` (and the dataset, if the plan records one) into `out`.
///
/// The folder is locked for the whole run ([`output::StudyDir`]): another run into it fails at
/// once naming this one. Writability and memory are checked before anything runs. Every file is
/// written into a staging folder and published only when all are complete, replacing the
/// folder's earlier results (`opts.overwrite`) only then; an error or an interruption leaves
/// those as they were and no temporary file.
pub fn run_to_dir(
    plan: &Plan,
    engine: &Engine,
    out: &std::path::Path,
    opts: &RunOptions<'_>,
) -> Result<RunReport> {
    let RunOptions {
        range,
        overwrite,
        progress,
        extra,
        cancel,
    } = opts;
    let (range, overwrite, progress, cancel) = (range.clone(), *overwrite, *progress, *cancel);
    // A plan the machine cannot hold fails before any folder is created or taken.
    check_memory(plan, &range, engine)?;
    let target = output::StudyDir::open(out, overwrite, "run")?;
    let stage = target.staging().to_path_buf();
    let stage = stage.as_path();
    let t0 = std::time::Instant::now();
    let (outcomes, dataset) = match &plan.record {
        None => (
            simulate_cancellable(plan, range.clone(), engine, progress, cancel)?,
            None,
        ),
        Some(_) => {
            let drones = plan.recorded_in(range.clone());
            let meta = record::metadata(plan, engine, &range, drones.len());
            let writer = record::DatasetWriter::create(stage, plan, drones, &meta)?;
            // Up to three blocks alive: one being written, one waiting in the channel, one being
            // filled; spent buffers go back to the engine.
            let (tx, rx) = std::sync::mpsc::sync_channel::<record::RawBlock>(1);
            let (back_tx, back_rx) = std::sync::mpsc::channel::<Vec<f32>>();
            let handle = std::thread::Builder::new()
                .name("quadbatch-writer".into())
                .spawn(move || -> Result<record::Finished> {
                    let mut w = writer;
                    for block in rx {
                        let _ = back_tx.send(w.write(block)?);
                    }
                    w.finish()
                })
                .map_err(|e| Error::io(out, e))?;
            let stopped = std::cell::Cell::new(false);
            let mut sink = |b: record::RawBlock| -> Result<Option<Vec<f32>>> {
                if cancel.is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed)) {
                    return Err(Error::Interrupted);
                }
                // A closed channel means the writer failed; its error comes from join below.
                tx.send(b).map_err(|_| {
                    stopped.set(true);
                    Error::invalid("record", "writer", "the dataset writer stopped")
                })?;
                Ok(back_rx.try_recv().ok())
            };
            let sim = engine.run(plan, range.clone(), progress, Some(&mut sink));
            drop(tx);
            let written = handle
                .join()
                .map_err(|_| Error::invalid("record", "writer", "the dataset writer panicked"))?;
            // The writer's own error (disk full, permissions) when it is why the run stopped;
            // otherwise the engine's.
            match (sim, written) {
                (Ok(o), Ok(w)) => (o, Some(w)),
                (Err(_), Err(w)) if stopped.get() => return Err(w),
                (Err(e), _) | (Ok(_), Err(e)) => return Err(e),
            }
        }
    };
    let sim_seconds = t0.elapsed().as_secs_f64();
    let drone_steps = outcomes.iter().map(|o| o.event_step as u64).sum();
    let summary = output::write_outcomes_and_summarize(
        stage,
        plan,
        engine,
        [range.start, range.end],
        &outcomes,
    )?;
    // The dataset under its final name inside the staging folder; it moves out with the rest.
    let dataset = dataset.map(|d| d.publish()).transpose()?;
    let mut info = serde_json::json!({
        "quadbatch_version": env!("CARGO_PKG_VERSION"),
        "engine": engine.name(),
        "adapter": engine.gpu().map(|g| g.describe()),
        "threads": rayon::current_num_threads(),
        "drone_range": [range.start, range.end],
        "drones_total": plan.drones,
        "steps": plan.steps,
        "dt_s": plan.dt,
        "integrator": plan.integrator.name(),
        "model": plan.model.name(),
        "precision": engine.precision(),
        "sim_seconds": sim_seconds,
        "drone_steps_simulated": drone_steps,
        "drone_steps_per_s": drone_steps as f64 / sim_seconds,
        "nominal_drone_steps_per_s": (range.end - range.start) as f64 * plan.steps as f64 / sim_seconds,
        "total_seconds": t0.elapsed().as_secs_f64(),
        "dataset": dataset.as_ref().map(|(p, rows)| serde_json::json!({
            "file": p.file_name().map(|n| n.to_string_lossy().into_owned()),
            "rows": rows,
        })),
    });
    if let (Some(info), Some(extra)) = (info.as_object_mut(), extra.as_object()) {
        info.extend(extra.clone());
    }
    output::write_atomic(
        &stage.join(output::RUN),
        (serde_json::to_string_pretty(&info).expect("json") + "\n").as_bytes(),
    )?;
    output::write_atomic(&stage.join(output::SUMMARY), summary.to_json().as_bytes())?;
    target.publish()?;
    Ok(RunReport {
        summary,
        sim_seconds,
        drone_steps,
        dataset: dataset.map(|(p, rows)| (out.join(p.file_name().unwrap_or_default()), rows)),
    })
}

/// Drones of one slice of a cancellable run: enough to keep every engine's workers busy
/// (the GPU's chunks hold up to about a million drones), and at most 1/32 of the range so that
/// a stop waits for about 3 % of the run.
fn cancel_slice(engine: &Engine, n: u64) -> u64 {
    let floor = match engine {
        Engine::Reference => 256,
        Engine::Cpu => 16_384,
        Engine::Gpu(_) => 1 << 20,
    };
    n.div_ceil(32).max(floor)
}

/// `simulate` over `range`, in slices that check `cancel` between them when there is one.
fn simulate_cancellable(
    plan: &Plan,
    range: core::ops::Range<u64>,
    engine: &Engine,
    progress: &(dyn Fn(u64) + Sync),
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> Result<Vec<DroneOutcome>> {
    let Some(cancel) = cancel else {
        return engine.run(plan, range, progress, None);
    };
    let slice = cancel_slice(engine, range.end - range.start);
    let mut outcomes = Vec::with_capacity((range.end - range.start) as usize);
    let mut start = range.start;
    while start < range.end {
        if cancel.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(Error::Interrupted);
        }
        let end = (start + slice).min(range.end);
        let done = start - range.start;
        outcomes.extend(engine.run(plan, start..end, &|d| progress(done + d), None)?);
        start = end;
    }
    if cancel.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(Error::Interrupted);
    }
    Ok(outcomes)
}
