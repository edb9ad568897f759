//! `quadbatch._quadbatch._run_study`: a study run into its folder on a worker thread, the
//! calling thread polling for Ctrl-C and the progress callback without the GIL.

use crate::{PyResultExt, engine_choice, invalid, py_err, scenario_of};
use pyo3::prelude::*;
use quadbatch::Error;
use quadbatch::engine::{Engine, EngineChoice};
use quadbatch::mc::{self, Plan};
use std::sync::atomic::{AtomicBool, Ordering};

/// Runs a study into `out` (the CLI's `run`): returns summary.json's text. Stops with
/// `KeyboardInterrupt` on Ctrl-C, leaving the folder as it was.
#[pyfunction]
#[pyo3(signature = (scenario, out, drones=None, seed=None, backend=None, overwrite=false, adapter=None, progress=None, shard=None))]
#[allow(clippy::too_many_arguments, reason = "the Python function's keywords")]
pub(crate) fn _run_study(
    py: Python<'_>,
    scenario: &Bound<'_, PyAny>,
    out: std::path::PathBuf,
    drones: Option<u64>,
    seed: Option<u64>,
    backend: Option<&str>,
    overwrite: bool,
    adapter: Option<String>,
    progress: Option<Py<PyAny>>,
    shard: Option<(u64, u64)>,
) -> PyResult<String> {
    let sc = scenario_of(scenario)?;
    let plan = Plan::new(&sc, drones, seed).py()?;
    let choice = match backend {
        Some(b) => engine_choice(b)?,
        None => EngineChoice::parse("sim.backend", &sc.sim.backend).py()?,
    };
    let (engine, _) = py
        .detach(|| Engine::select(choice, adapter.as_deref()))
        .py()?;
    let cancel = AtomicBool::new(false);
    let done = std::sync::atomic::AtomicU64::new(0);
    let range = match shard {
        Some((k, m)) => mc::shard_range(plan.drones, k, m).py()?,
        None => 0..plan.drones,
    };
    let extra = serde_json::json!({
        "shard": shard.map(|(k, m)| [k, m]),
        "command_line": ["python", "quadbatch.run_study"],
    });
    let result = std::thread::scope(|s| -> PyResult<quadbatch::Result<mc::RunReport>> {
        let h = s.spawn(|| {
            mc::run_to_dir(
                &plan,
                &engine,
                &out,
                &mc::RunOptions {
                    range: range.clone(),
                    overwrite,
                    progress: &|d| done.store(d, Ordering::Relaxed),
                    extra: extra.clone(),
                    cancel: Some(&cancel),
                },
            )
        });
        // The calling thread waits without the GIL and wakes every 50 ms for signals (Ctrl-C
        // raises KeyboardInterrupt here) and the progress callback.
        let mut signal: Option<PyErr> = None;
        while !h.is_finished() {
            py.detach(|| std::thread::sleep(std::time::Duration::from_millis(50)));
            if signal.is_none() {
                if let Err(e) = py.check_signals() {
                    cancel.store(true, Ordering::Relaxed);
                    signal = Some(e);
                } else if let Some(p) = &progress
                    && let Err(e) =
                        p.call1(py, (done.load(Ordering::Relaxed), range.end - range.start))
                {
                    cancel.store(true, Ordering::Relaxed);
                    signal = Some(e);
                }
            }
        }
        let r = py
            .detach(|| h.join())
            .map_err(|_| invalid("run_study", "engine", "the study's thread panicked"))?;
        match signal {
            Some(e) => Err(e),
            None => Ok(r),
        }
    })?;
    result.py()?;
    std::fs::read_to_string(out.join(mc::output::SUMMARY)).map_err(|e| {
        py_err(Error::Io {
            path: out.join(mc::output::SUMMARY),
            source: e,
        })
    })
}
