//! `quadbatch._quadbatch`: the Python face of the stepping API ([`quadbatch::sim::Sim`]), the
//! batched core of the Gymnasium environments (`_EnvCore`) and studies (`_run_study`).
//!
//! Every call that runs the engine releases the GIL; every error is a Python exception that
//! carries the library's one-line message (never a panic across the boundary: user input is
//! validated by the crate, and lengths and shapes here).
//!
//! This file registers the module and holds the helpers its parts share; `sim`, `env` and
//! `study` hold `Sim`, `_EnvCore` and `_run_study`.

use numpy::{PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};
use quadbatch::engine::{Engine, EngineChoice};
use quadbatch::scenario::Scenario;
use quadbatch::sim::{ACTION_WIDTH, ActionKind, SimOptions};
use quadbatch::{Error, Status};
use std::sync::{Mutex, MutexGuard};

mod env;
mod sim;
mod study;

create_exception!(
    _quadbatch,
    QuadbatchError,
    PyValueError,
    "Base of every quadbatch error: the library's one-line message, naming the field."
);
create_exception!(
    _quadbatch,
    InvalidParameterError,
    QuadbatchError,
    "A parameter, state, action or setting failed validation (`field`, `value`, `reason`)."
);
create_exception!(
    _quadbatch,
    LengthMismatchError,
    QuadbatchError,
    "Two lengths that must match do not (`field`)."
);
create_exception!(
    _quadbatch,
    ScenarioError,
    QuadbatchError,
    "A scenario has an unknown key or a value of the wrong type (`field`: its path)."
);
create_exception!(
    _quadbatch,
    StudyError,
    QuadbatchError,
    "A study folder cannot be used as asked (in use, incomplete, not matching its summary)."
);
create_exception!(
    _quadbatch,
    BackendUnavailableError,
    QuadbatchError,
    "The requested engine or GPU adapter is not available on this machine."
);
create_exception!(
    _quadbatch,
    BatchTooLargeError,
    QuadbatchError,
    "The batch does not fit the machine's or the device's memory."
);
create_exception!(
    _quadbatch,
    GpuError,
    QuadbatchError,
    "The GPU reported an error (validation, out of memory, device lost)."
);
create_exception!(
    _quadbatch,
    FileError,
    QuadbatchError,
    "Reading or writing a file failed, or a JSON file did not parse (`path`)."
);

/// The Python exception of a library error, with `field` (and `path`) set where the error
/// names one. [`Error::Interrupted`] becomes `KeyboardInterrupt`.
fn py_err(e: Error) -> PyErr {
    let msg = e.to_string();
    let (err, field, path): (PyErr, Option<String>, Option<String>) = match &e {
        Error::InvalidParameter { field, .. } => (
            InvalidParameterError::new_err(msg),
            Some(field.clone()),
            None,
        ),
        Error::LengthMismatch { field, .. } => {
            (LengthMismatchError::new_err(msg), Some(field.clone()), None)
        }
        Error::Scenario { field, file, .. } => (
            ScenarioError::new_err(msg),
            Some(field.clone()),
            Some(file.clone()),
        ),
        Error::Study { path, .. } => (
            StudyError::new_err(msg),
            None,
            Some(path.display().to_string()),
        ),
        Error::BackendUnavailable(_) => (BackendUnavailableError::new_err(msg), None, None),
        Error::BatchTooLarge { .. } => (BatchTooLargeError::new_err(msg), None, None),
        Error::Gpu(_) => (GpuError::new_err(msg), None, None),
        Error::Io { path, .. } | Error::Json { path, .. } => (
            FileError::new_err(msg),
            None,
            Some(path.display().to_string()),
        ),
        Error::Interrupted => (PyKeyboardInterrupt::new_err(msg), None, None),
        _ => (QuadbatchError::new_err(msg), None, None),
    };
    Python::attach(|py| {
        let v = err.value(py);
        let _ = v.setattr("field", field);
        let _ = v.setattr("path", path);
    });
    err
}

/// A library-style error for a field of this module's own arguments.
fn invalid(field: &str, value: impl std::fmt::Display, reason: impl Into<String>) -> PyErr {
    py_err(Error::InvalidParameter {
        field: field.into(),
        value: quadbatch::error::clip(&value.to_string()),
        reason: reason.into(),
    })
}

trait PyResultExt<T> {
    fn py(self) -> PyResult<T>;
}

impl<T> PyResultExt<T> for quadbatch::Result<T> {
    fn py(self) -> PyResult<T> {
        self.map_err(py_err)
    }
}

/// A scenario from a path (`str` or `os.PathLike`), TOML text (a `str` with a newline or an
/// `=`), or a dict (the TOML's tables as nested dicts).
fn scenario_of(obj: &Bound<'_, PyAny>) -> PyResult<Scenario> {
    let py = obj.py();
    if let Ok(d) = obj.cast::<PyDict>() {
        let json: String = py
            .import("json")?
            .call_method1("dumps", (d,))
            .map_err(|e| invalid("scenario", "dict", format!("not JSON-like: {e}")))?
            .extract()?;
        let v: serde_json::Value = serde_json::from_str(&json)
            .map_err(|e| invalid("scenario", "dict", format!("not TOML-like: {e}")))?;
        let text = toml::to_string(&v)
            .map_err(|e| invalid("scenario", "dict", format!("not TOML-like: {e}")))?;
        return Scenario::from_toml(&text, "<dict>").py();
    }
    if let Ok(s) = obj.cast::<PyString>() {
        let s = s.to_str()?;
        if s.contains('\n') || s.contains('=') {
            return Scenario::from_toml(s, "<string>").py();
        }
        return Scenario::load(s.as_ref()).py();
    }
    let path = py
        .import("os")?
        .call_method1("fspath", (obj,))
        .map_err(|_| {
            invalid(
                "scenario",
                obj.get_type().name().map_or("?".into(), |n| n.to_string()),
                "expected a path, TOML text or a dict",
            )
        })?;
    let path: std::path::PathBuf = path.extract()?;
    Scenario::load(&path).py()
}

fn engine_choice(backend: &str) -> PyResult<EngineChoice> {
    EngineChoice::parse("backend", backend).py()
}

fn sim_options(
    drones: Option<u64>,
    seed: Option<u64>,
    backend: &str,
    actions: &str,
    first_drone: u64,
    adapter: Option<String>,
) -> PyResult<SimOptions> {
    Ok(SimOptions {
        drones,
        seed,
        first_drone,
        backend: engine_choice(backend)?,
        adapter,
        actions: ActionKind::parse("actions", actions).py()?,
    })
}

/// Locks a mutex even if a thread panicked while holding it (the crate does not panic on
/// input; a poisoned lock still holds a consistent engine between calls).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The actions as one float32 slice of `want` values: a C-contiguous float32 array of shape
/// `(N, 4)` or `(N * 4,)` is read in place; anything else array-like is converted once.
fn with_actions<R>(
    py: Python<'_>,
    actions: Option<&Bound<'_, PyAny>>,
    drones: usize,
    width: usize,
    f: impl FnOnce(&[f32]) -> PyResult<R>,
) -> PyResult<R> {
    let want = drones * width;
    let Some(a) = actions.filter(|a| !a.is_none()) else {
        if want == 0 {
            return f(&[]);
        }
        return Err(invalid(
            "actions",
            "None",
            format!("expected a float32 array of shape ({drones}, {width})"),
        ));
    };
    let arr = match a.cast::<numpy::PyArrayDyn<f32>>() {
        Ok(arr) if arr.is_c_contiguous() => arr.clone(),
        _ => {
            let np = py.import("numpy")?;
            let conv = np
                .call_method1("ascontiguousarray", (a, "float32"))
                .map_err(|e| invalid("actions", "array", format!("not a float array: {e}")))?;
            conv.cast_into::<numpy::PyArrayDyn<f32>>()
                .map_err(|_| invalid("actions", "array", "not a float array"))?
        }
    };
    let shape = arr.shape().to_vec();
    let ok = match shape.as_slice() {
        [n, w] => *n == drones && *w == width,
        [n] => *n == want,
        [] => want == 0,
        _ => false,
    };
    if !(ok || (want == 0 && arr.len() == 0)) {
        return Err(invalid(
            "actions",
            format!("shape {shape:?}"),
            format!("expected ({drones}, {width})"),
        ));
    }
    let ro = arr
        .try_readonly()
        .map_err(|e| invalid("actions", "array", e.to_string()))?;
    let s = ro
        .as_slice()
        .map_err(|e| invalid("actions", "array", e.to_string()))?;
    f(s)
}

/// A boolean mask of one value per drone (`None`: every drone).
fn mask_of(mask: Option<&Bound<'_, PyAny>>, n: usize) -> PyResult<Vec<bool>> {
    let Some(m) = mask.filter(|m| !m.is_none()) else {
        return Ok(vec![true; n]);
    };
    let py = m.py();
    let arr = py
        .import("numpy")?
        .call_method1("asarray", (m, "bool"))
        .map_err(|e| invalid("mask", "array", format!("not a boolean array: {e}")))?;
    let arr: PyReadonlyArray1<bool> = arr.extract().map_err(|_| {
        invalid(
            "mask",
            "array",
            format!("expected one boolean per drone, shape ({n},)"),
        )
    })?;
    let v = arr
        .as_slice()
        .map_err(|e| invalid("mask", "array", e.to_string()))?;
    if v.len() != n {
        return Err(invalid(
            "mask",
            format!("{} values", v.len()),
            format!("expected one per drone ({n})"),
        ));
    }
    Ok(v.to_vec())
}

/// Status names in code order (`Status::ALL`): index an array of codes with it.
#[pyfunction]
fn status_names() -> Vec<&'static str> {
    Status::ALL.iter().map(|s| s.name()).collect()
}

/// The environment variable the binary sets before any thread exists for headless Vulkan
/// (see `quadbatch::backend::gpu::headless_vulkan_env`), for `quadbatch/__init__.py`.
#[pyfunction]
fn _headless_vulkan_env() -> Option<(&'static str, &'static str)> {
    quadbatch::backend::gpu::headless_vulkan_env()
}

/// Whether the GPU engine can run here (a wgpu adapter, software ones too).
#[pyfunction]
fn gpu_available(py: Python<'_>) -> bool {
    py.detach(|| Engine::select(EngineChoice::Gpu, None).is_ok())
}

#[pymodule]
fn _quadbatch(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    // Worker threads as the binary sizes them (RAYON_NUM_THREADS, Slurm's allocation).
    quadbatch::threads::init_from_env().py()?;
    m.add_class::<sim::PySim>()?;
    m.add_class::<env::EnvCore>()?;
    m.add_function(wrap_pyfunction!(status_names, m)?)?;
    m.add_function(wrap_pyfunction!(study::_run_study, m)?)?;
    m.add_function(wrap_pyfunction!(_headless_vulkan_env, m)?)?;
    m.add_function(wrap_pyfunction!(gpu_available, m)?)?;
    m.add("QuadbatchError", py.get_type::<QuadbatchError>())?;
    m.add(
        "InvalidParameterError",
        py.get_type::<InvalidParameterError>(),
    )?;
    m.add("LengthMismatchError", py.get_type::<LengthMismatchError>())?;
    m.add("ScenarioError", py.get_type::<ScenarioError>())?;
    m.add("StudyError", py.get_type::<StudyError>())?;
    m.add(
        "BackendUnavailableError",
        py.get_type::<BackendUnavailableError>(),
    )?;
    m.add("BatchTooLargeError", py.get_type::<BatchTooLargeError>())?;
    m.add("GpuError", py.get_type::<GpuError>())?;
    m.add("FileError", py.get_type::<FileError>())?;
    m.add("OBS_DIM", env::OBS)?;
    m.add("_NAME_LEN", env::NAME_LEN)?;
    m.add("ACTION_DIM", ACTION_WIDTH)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
