//! `quadbatch._quadbatch`: the Python face of the stepping API ([`quadbatch::sim::Sim`]), the
//! batched core of the Gymnasium environments (`_EnvCore`) and studies (`_run_study`).
//!
//! Every call that runs the engine releases the GIL; every error is a Python exception that
//! carries the library's one-line message (never a panic across the boundary: user input is
//! validated by the crate, and lengths and shapes here).

use numpy::ndarray::{ArrayView1, ArrayView2};
use numpy::npyffi::flags::NPY_ARRAY_WRITEABLE;
use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyUntypedArrayMethods, ToPyArray,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};
use quadbatch::backend::{EngineChoice, select_engine};
use quadbatch::mc::{self, Plan};
use quadbatch::scenario::{Scenario, TaskKind};
use quadbatch::sim::{ACTION_WIDTH, ActionKind, Sim, SimOptions};
use quadbatch::view::DroneState;
use quadbatch::{Error, Status};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};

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

/// A read-only NumPy view of `len` values at `ptr`, kept alive by `owner`.
///
/// # Safety
/// `ptr..ptr + rows * cols` must stay valid and never be reallocated while `owner` lives.
unsafe fn view2<'py, T: numpy::Element>(
    owner: Bound<'py, PyAny>,
    ptr: *const T,
    rows: usize,
    cols: usize,
) -> Bound<'py, PyArray2<T>> {
    let v = unsafe { ArrayView2::from_shape_ptr((rows, cols), ptr) };
    let a = unsafe { PyArray2::borrow_from_array(&v, owner) };
    unsafe { (*a.as_array_ptr()).fields.flags &= !NPY_ARRAY_WRITEABLE };
    a
}

/// [`view2`] for one dimension.
///
/// # Safety
/// As [`view2`].
unsafe fn view1<'py, T: numpy::Element>(
    owner: Bound<'py, PyAny>,
    ptr: *const T,
    len: usize,
) -> Bound<'py, PyArray1<T>> {
    let v = unsafe { ArrayView1::from_shape_ptr(len, ptr) };
    let a = unsafe { PyArray1::borrow_from_array(&v, owner) };
    unsafe { (*a.as_array_ptr()).fields.flags &= !NPY_ARRAY_WRITEABLE };
    a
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

/// The stepping API: a scenario's drones held on one engine, advanced one control period per
/// `step(actions)`.
#[pyclass(module = "quadbatch._quadbatch", name = "Sim", frozen)]
struct PySim {
    sim: Mutex<Sim>,
    /// Addresses of the lent buffers: fixed for the Sim's life (allocated once, never resized).
    state: usize,
    status: usize,
    steps: usize,
    episodes: usize,
    n: usize,
    dim: usize,
    width: usize,
}

impl PySim {
    fn from_sim(sim: Sim) -> Self {
        PySim {
            state: sim.state().as_ptr() as usize,
            status: sim.status_codes().as_ptr() as usize,
            steps: sim.steps().as_ptr() as usize,
            episodes: sim.episodes().as_ptr() as usize,
            n: sim.len(),
            dim: sim.state_dim(),
            width: sim.action_kind().width(),
            sim: Mutex::new(sim),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Sim> {
        lock(&self.sim)
    }
}

fn build_sim(py: Python<'_>, scenario: &Scenario, opts: &SimOptions) -> PyResult<Sim> {
    py.detach(|| Sim::new(scenario, opts)).py()
}

#[pymethods]
impl PySim {
    #[new]
    #[pyo3(signature = (scenario, drones=None, seed=None, backend="auto", actions="builtin", first_drone=0, adapter=None))]
    #[allow(
        clippy::too_many_arguments,
        reason = "the Python constructor's keyword arguments"
    )]
    fn new(
        py: Python<'_>,
        scenario: &Bound<'_, PyAny>,
        drones: Option<u64>,
        seed: Option<u64>,
        backend: &str,
        actions: &str,
        first_drone: u64,
        adapter: Option<String>,
    ) -> PyResult<Self> {
        let sc = scenario_of(scenario)?;
        let opts = sim_options(drones, seed, backend, actions, first_drone, adapter)?;
        Ok(PySim::from_sim(build_sim(py, &sc, &opts)?))
    }

    /// One control period of every flying drone.
    #[pyo3(signature = (actions=None))]
    fn step(&self, py: Python<'_>, actions: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        with_actions(py, actions, self.n, self.width, |a| {
            py.detach(|| self.lock().step(a)).py()
        })
    }

    /// New episodes for the drones where `mask` is true (every drone without a mask).
    #[pyo3(signature = (mask=None))]
    fn reset(&self, py: Python<'_>, mask: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let m = mask_of(mask, self.n)?;
        py.detach(|| self.lock().reset(&m)).py()
    }

    /// Resets every stopped drone; returns how many.
    fn reset_stopped(&self, py: Python<'_>) -> PyResult<usize> {
        py.detach(|| self.lock().reset_stopped()).py()
    }

    #[getter]
    fn state<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyArray2<f32>> {
        let s = slf.get();
        // SAFETY: the Sim's state buffer is allocated once and lives as long as `slf`.
        unsafe { view2(slf.clone().into_any(), s.state as *const f32, s.n, s.dim) }
    }

    #[getter]
    fn status<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyArray1<u32>> {
        let s = slf.get();
        // SAFETY: as `state`.
        unsafe { view1(slf.clone().into_any(), s.status as *const u32, s.n) }
    }

    #[getter]
    fn event_step<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyArray1<u32>> {
        let s = slf.get();
        // SAFETY: as `state`.
        unsafe { view1(slf.clone().into_any(), s.steps as *const u32, s.n) }
    }

    #[getter]
    fn episodes<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyArray1<u32>> {
        let s = slf.get();
        // SAFETY: as `state` (the episode counters are allocated once, one per drone).
        unsafe { view1(slf.clone().into_any(), s.episodes as *const u32, s.n) }
    }

    /// Outcome of every drone's current episode so far, as a dict of arrays.
    fn outcomes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let o = py.detach(|| self.lock().outcomes()).py()?;
        let d = PyDict::new(py);
        let idx: Vec<u64> = o.iter().map(|o| o.index).collect();
        let code: Vec<u32> = o.iter().map(|o| o.status.code()).collect();
        let ev: Vec<u32> = o.iter().map(|o| o.event_step).collect();
        let rms: Vec<f64> = o.iter().map(|o| o.rms_error()).collect();
        let maxe: Vec<f64> = o.iter().map(|o| o.max_error).collect();
        let tilt: Vec<f64> = o.iter().map(|o| o.max_tilt()).collect();
        d.set_item("drone", idx.to_pyarray(py))?;
        d.set_item("status", code.to_pyarray(py))?;
        d.set_item("event_step", ev.to_pyarray(py))?;
        d.set_item("rms_error", rms.to_pyarray(py))?;
        d.set_item("max_error", maxe.to_pyarray(py))?;
        d.set_item("max_tilt", tilt.to_pyarray(py))?;
        Ok(d)
    }

    #[getter]
    fn num_drones(&self) -> usize {
        self.n
    }

    fn __len__(&self) -> usize {
        self.n
    }

    #[getter]
    fn state_dim(&self) -> usize {
        self.dim
    }

    #[getter]
    fn state_names(&self) -> Vec<&'static str> {
        self.lock().model().state_names().to_vec()
    }

    #[getter]
    fn model(&self) -> String {
        self.lock().model().to_string()
    }

    #[getter]
    fn engine(&self) -> &'static str {
        self.lock().engine().name()
    }

    #[getter]
    fn description(&self) -> String {
        self.lock().describe().to_string()
    }

    #[getter]
    fn actions(&self) -> &'static str {
        self.lock().action_kind().name()
    }

    #[getter]
    fn action_fields(&self) -> Vec<&'static str> {
        let s = self.lock();
        match s.action_kind() {
            ActionKind::Builtin => Vec::new(),
            k => k.fields(s.model()).to_vec(),
        }
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.lock().plan().dt
    }

    #[getter]
    fn control_rate(&self) -> f64 {
        self.lock().periods_per_second()
    }

    #[getter]
    fn control_period(&self) -> f64 {
        self.lock().control_period()
    }

    #[getter]
    fn steps_per_period(&self) -> u32 {
        self.lock().steps_per_period()
    }

    #[getter]
    fn episode_steps(&self) -> u32 {
        self.lock().episode_steps()
    }

    #[getter]
    fn episode_periods(&self) -> u32 {
        let s = self.lock();
        s.episode_steps().div_ceil(s.steps_per_period())
    }

    #[getter]
    fn periods(&self) -> u64 {
        self.lock().periods()
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.lock().plan().seed
    }

    fn __repr__(&self) -> String {
        let s = self.lock();
        format!(
            "quadbatch.Sim({} drones, model {}, actions {}, {})",
            s.len(),
            s.model(),
            s.action_kind().name(),
            s.describe()
        )
    }
}

/// Status names in code order (`Status::ALL`): index an array of codes with it.
#[pyfunction]
fn status_names() -> Vec<&'static str> {
    Status::ALL.iter().map(|s| s.name()).collect()
}

/// Values per drone of an observation.
const OBS: usize = 16;

/// Frames of observations and actions: model A's NED / FRD, or the ENU / FLU view.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Frame {
    Ned,
    Enu,
}

/// How a drone's setpoint is chosen: the engine's own rule for the task (see
/// `mc::reference`'s control tick), replayed on the lent state.
#[derive(Clone)]
enum Task {
    Hover([f64; 3]),
    Step {
        from: [f64; 3],
        to: [f64; 3],
        switch_step: u32,
    },
    Waypoints {
        points: Vec<[f64; 3]>,
        radius: f64,
    },
    /// A circle or figure-eight: the setpoint at the drone's step (`mc::Trajectory`).
    Trajectory(quadbatch::mc::Trajectory),
    /// An open-loop scenario: the setpoint is where the episode started.
    Start,
}

impl Task {
    fn of(plan: &Plan) -> Task {
        // The plan's task (`None`: a law that tracks none, as the open-loop schedule).
        match &plan.task {
            Some(t) => match t.kind {
                TaskKind::Hover => Task::Hover(t.points[0]),
                TaskKind::Step => Task::Step {
                    from: t.points[0],
                    to: t.points[1],
                    switch_step: t.switch_step,
                },
                TaskKind::Waypoints => Task::Waypoints {
                    points: t.points.clone(),
                    radius: t.radius,
                },
                TaskKind::Circle | TaskKind::FigureEight => {
                    Task::Trajectory(t.trajectory.expect("a trajectory task's path"))
                }
            },
            None => Task::Start,
        }
    }
}

/// Scales of the normalised actions in `[-1, 1]` (documented in `quadbatch/env.py`).
#[derive(Clone, Copy)]
struct Scale {
    w_min: f64,
    w_max: f64,
    hover_thrust: f64,
    max_rate: f64,
    max_velocity: f64,
    max_offset: f64,
}

/// One drone's observation row: [`observe_q_ned`] for model Q in NED (every shipped scenario),
/// else [`observe_one`].
#[inline]
fn observe_row(
    model: quadbatch::ModelKind,
    x: &[f32],
    setpoint: [f64; 3],
    frame: Frame,
    out: &mut [f32],
) {
    if model == quadbatch::ModelKind::Q && frame == Frame::Ned && x.len() == 13 {
        observe_q_ned(x, setpoint, out);
    } else {
        observe_one(model, x, setpoint, frame, out);
    }
}

/// [`observe_one`] of a model Q state in NED, written out: the same operations in the same order
/// (`DroneState::from_state`'s quaternion `normalize`: `q * (1 / sqrt(((x x + y y) + z z) + w w))`
/// in f64, then the sign with `w >= 0`), so the same bits, without the generic path's calls and
/// copies, which cost as much as a third of the engine's period at N = 4096.
#[inline]
fn observe_q_ned(x: &[f32], setpoint: [f64; 3], out: &mut [f32]) {
    let f = |k: usize| x[k] as f64;
    let (qx, qy, qz, qw) = (f(6), f(7), f(8), f(9));
    let r = 1.0 / (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
    let (mut qx, mut qy, mut qz, mut qw) = (qx * r, qy * r, qz * r, qw * r);
    if qw < 0.0 {
        (qx, qy, qz, qw) = (-qx, -qy, -qz, -qw);
    }
    let row = [
        f(0),
        f(1),
        f(2),
        f(3),
        f(4),
        f(5),
        qx,
        qy,
        qz,
        qw,
        f(10),
        f(11),
        f(12),
        setpoint[0] - f(0),
        setpoint[1] - f(1),
        setpoint[2] - f(2),
    ];
    for (o, r) in out.iter_mut().zip(row) {
        *o = r as f32;
    }
}

/// One drone's observation row, through the model's typed view of its state.
fn observe_one(
    model: quadbatch::ModelKind,
    x: &[f32],
    setpoint: [f64; 3],
    frame: Frame,
    out: &mut [f32],
) {
    let mut xs = [0f64; 13];
    for (d, s) in xs.iter_mut().zip(x) {
        *d = *s as f64;
    }
    let Ok(s) = DroneState::from_state(model, &xs[..x.len()]) else {
        out.fill(f32::NAN);
        return;
    };
    let sp = glam::DVec3::from_array(setpoint);
    let e = sp - s.position;
    let (p, v, e, q, w) = match frame {
        Frame::Ned => (s.position, s.velocity, e, s.attitude, s.body_rates),
        Frame::Enu => {
            let t = |a: glam::DVec3| glam::DVec3::new(a.y, a.x, -a.z);
            // R_enu_flu = T R_ned_frd S with T: NED -> ENU, S: FLU -> FRD (diag(1, -1, -1)).
            let tm = glam::DMat3::from_cols(
                glam::DVec3::new(0.0, 1.0, 0.0),
                glam::DVec3::new(1.0, 0.0, 0.0),
                glam::DVec3::new(0.0, 0.0, -1.0),
            );
            let sm = glam::DMat3::from_diagonal(glam::DVec3::new(1.0, -1.0, -1.0));
            let r = tm * glam::DMat3::from_quat(s.attitude) * sm;
            let b = s.body_rates;
            (
                t(s.position),
                t(s.velocity),
                t(e),
                glam::DQuat::from_mat3(&r),
                glam::DVec3::new(b.x, -b.y, -b.z),
            )
        }
    };
    // One of the two signs of the quaternion: w >= 0.
    let q = if q.w < 0.0 { -q } else { q };
    let row = [
        p.x, p.y, p.z, v.x, v.y, v.z, q.x, q.y, q.z, q.w, w.x, w.y, w.z, e.x, e.y, e.z,
    ];
    for (o, r) in out.iter_mut().zip(row) {
        *o = r as f32;
    }
}

/// From this many drones the observation pass (about a quarter of the ~100 ns a drone that a
/// step spends around the engine) runs on the rayon workers, in chunks of at least half this:
/// below it a dispatch (a wake-up of the workers, on a loaded machine a wait for a descheduled
/// one) costs about what it saves.
const PAR_MIN: usize = 2048;

/// From this many drones the action scaling (a few ns a drone) runs on the rayon workers.
const SCALE_PAR_MIN: usize = 16384;

struct EnvState {
    sim: Sim,
    /// The engine picked at construction, reused by `reset(seed)` (one GPU context).
    engine: mc::EngineKind,
    gpu: Option<std::sync::Arc<quadbatch::backend::gpu::GpuContext>>,
    scenario: Scenario,
    opts: SimOptions,
    frame: Frame,
    same_step: bool,
    task: Task,
    scale: Scale,
    max_error: f64,
    /// Current waypoint of each drone (waypoint task).
    wp: Vec<u32>,
    /// Each drone's start position (open-loop scenarios' setpoint), NED.
    start: Vec<[f64; 3]>,
    /// Drones that ended in the last step and start again at this one (next-step autoreset).
    pending: Vec<bool>,
    /// Each drone's setpoint after the last observation, NED.
    setpoint: Vec<[f64; 3]>,
    obs: Vec<f32>,
    act: Vec<f32>,
    /// Which drones flew into the current step (kept between steps: no allocation per step).
    flying: Vec<bool>,
    first_reset_done: bool,
}

impl EnvState {
    fn new(
        sel: quadbatch::backend::EngineSelection,
        sim: Sim,
        scenario: Scenario,
        opts: SimOptions,
        frame: Frame,
        same_step: bool,
    ) -> Self {
        let n = sim.len();
        let plan = sim.plan();
        let (vehicle, gains) = plan.control();
        let scale = Scale {
            w_min: plan.w_min,
            w_max: plan.w_max,
            hover_thrust: vehicle.params.m * vehicle.params.g,
            max_rate: gains.max_rate,
            max_velocity: gains.max_velocity,
            max_offset: plan.max_position_error,
        };
        let mut e = EnvState {
            task: Task::of(plan),
            max_error: plan.max_position_error,
            scale,
            wp: vec![0; n],
            start: vec![[0.0; 3]; n],
            pending: vec![false; n],
            setpoint: vec![[0.0; 3]; n],
            obs: vec![0.0; n * OBS],
            act: vec![0.0; n * ACTION_WIDTH],
            flying: vec![true; n],
            sim,
            engine: sel.engine,
            gpu: sel.gpu,
            scenario,
            opts,
            frame,
            same_step,
            first_reset_done: false,
        };
        e.mark_starts(None);
        e
    }

    /// Records the start position and first waypoint of the drones in `mask` (all if `None`).
    fn mark_starts(&mut self, mask: Option<&[bool]>) {
        let model = self.sim.model();
        let dim = self.sim.state_dim();
        let st = self.sim.state();
        for i in 0..self.sim.len() {
            if mask.is_none_or(|m| m[i]) {
                self.wp[i] = 0;
                let x: Vec<f64> = st[i * dim..(i + 1) * dim]
                    .iter()
                    .map(|&v| v as f64)
                    .collect();
                self.start[i] = DroneState::from_state(model, &x)
                    .map(|s| s.position.to_array())
                    .unwrap_or([0.0; 3]);
            }
        }
    }

    /// Every drone's setpoint for the next control tick (the engine's rule for the task on the
    /// lent state), then every observation row, into `self.obs`.
    fn observe(&mut self) {
        let n = self.sim.len();
        // Every row is written: a buffer handed out by the last step is replaced, not copied.
        self.obs.resize(n * OBS, 0.0);
        self.observe_where(None);
    }

    /// [`EnvState::observe`] of the drones in `mask` only (all if `None`): the rows of drones
    /// reset in a step, so that the others' waypoints advance once per tick, as the engine's.
    fn observe_where(&mut self, mask: Option<&[bool]>) {
        let model = self.sim.model();
        let dim = self.sim.state_dim();
        let frame = self.frame;
        let st = self.sim.state();
        let steps = self.sim.steps();
        let n = self.sim.len();
        let task = &self.task;
        let start = &self.start;
        let wp = &mut self.wp;
        let setpoint = &mut self.setpoint;
        // Waypoints advance on the position at the tick, before the setpoint is read.
        let row = |i: usize, wp: &mut u32, sp: &mut [f64; 3], out: &mut [f32]| {
            let x = &st[i * dim..(i + 1) * dim];
            let target = match task {
                Task::Hover(p) => *p,
                Task::Start => start[i],
                Task::Step {
                    from,
                    to,
                    switch_step,
                } => {
                    if steps[i] >= *switch_step {
                        *to
                    } else {
                        *from
                    }
                }
                Task::Trajectory(tr) => tr.reference(steps[i]).0,
                Task::Waypoints { points, radius } => {
                    let k = *wp as usize;
                    if k + 1 < points.len() {
                        let mut xs = [0f64; 13];
                        for (d, s) in xs.iter_mut().zip(x) {
                            *d = *s as f64;
                        }
                        if let Ok(s) = DroneState::from_state(model, &xs[..dim])
                            && (s.position - glam::DVec3::from_array(points[k])).length() < *radius
                        {
                            *wp += 1;
                        }
                    }
                    points[*wp as usize]
                }
            };
            *sp = target;
            observe_row(model, x, target, frame, out);
        };
        if let Some(m) = mask {
            for i in (0..n).filter(|&i| m[i]) {
                row(
                    i,
                    &mut wp[i],
                    &mut setpoint[i],
                    &mut self.obs[i * OBS..(i + 1) * OBS],
                );
            }
        } else if n >= PAR_MIN {
            self.obs
                .par_chunks_mut(OBS)
                .zip(wp.par_iter_mut())
                .zip(setpoint.par_iter_mut())
                .enumerate()
                .with_min_len(PAR_MIN / 2)
                .for_each(|(i, ((o, w), sp))| row(i, w, sp, o));
        } else {
            for (i, ((o, w), sp)) in self
                .obs
                .chunks_mut(OBS)
                .zip(wp.iter_mut())
                .zip(setpoint.iter_mut())
                .enumerate()
            {
                row(i, w, sp, o);
            }
        }
    }

    /// The engine's actions from the normalised ones (clipped to `[-1, 1]`).
    fn scale_actions(&mut self, a: &[f32]) {
        let kind = self.sim.action_kind();
        let sc = self.scale;
        let frame = self.frame;
        let sp = &self.setpoint;
        let f = |i: usize, a: &[f32], out: &mut [f32]| {
            let c: [f64; 4] = core::array::from_fn(|k| (a[k] as f64).clamp(-1.0, 1.0));
            // Frame vectors back to NED / FRD.
            let to_ned = |v: [f64; 3]| match frame {
                Frame::Ned => v,
                Frame::Enu => [v[1], v[0], -v[2]],
            };
            let yaw = |u: f64| match frame {
                Frame::Ned => u * std::f64::consts::PI,
                // ENU yaw from east, counter-clockwise: NED yaw = pi/2 - yaw_enu.
                Frame::Enu => std::f64::consts::FRAC_PI_2 - u * std::f64::consts::PI,
            };
            let r: [f64; 4] = match kind {
                ActionKind::Motors => {
                    core::array::from_fn(|k| sc.w_min + 0.5 * (c[k] + 1.0) * (sc.w_max - sc.w_min))
                }
                ActionKind::ThrustRates => {
                    let w = match frame {
                        Frame::Ned => [c[1], c[2], c[3]],
                        Frame::Enu => [c[1], -c[2], -c[3]],
                    };
                    [
                        (c[0] + 1.0) * sc.hover_thrust,
                        w[0] * sc.max_rate,
                        w[1] * sc.max_rate,
                        w[2] * sc.max_rate,
                    ]
                }
                ActionKind::Velocity => {
                    let v = to_ned([c[0], c[1], c[2]]);
                    [
                        v[0] * sc.max_velocity,
                        v[1] * sc.max_velocity,
                        v[2] * sc.max_velocity,
                        yaw(c[3]),
                    ]
                }
                ActionKind::Position => {
                    let d = to_ned([c[0], c[1], c[2]]);
                    [
                        sp[i][0] + d[0] * sc.max_offset,
                        sp[i][1] + d[1] * sc.max_offset,
                        sp[i][2] + d[2] * sc.max_offset,
                        yaw(c[3]),
                    ]
                }
                ActionKind::Builtin => [0.0; 4],
            };
            for (o, v) in out.iter_mut().zip(r) {
                *o = v as f32;
            }
        };
        if kind == ActionKind::Builtin {
            return;
        }
        let n = self.sim.len();
        if n >= SCALE_PAR_MIN {
            self.act
                .par_chunks_mut(ACTION_WIDTH)
                .zip(a.par_chunks(ACTION_WIDTH))
                .enumerate()
                .for_each(|(i, (o, a))| f(i, a, o));
        } else {
            for (i, (o, a)) in self
                .act
                .chunks_mut(ACTION_WIDTH)
                .zip(a.chunks(ACTION_WIDTH))
                .enumerate()
            {
                f(i, a, o);
            }
        }
    }

    fn reset_all(&mut self, seed: Seeds) -> quadbatch::Result<()> {
        match seed {
            Seeds::One(s) => {
                let mut opts = self.opts.clone();
                opts.seed = Some(s);
                let sel = quadbatch::backend::EngineSelection {
                    engine: self.engine,
                    gpu: self.gpu.clone(),
                    description: self.sim.describe().to_string(),
                };
                self.sim = Sim::with_engine(&self.scenario, &opts, sel)?;
            }
            Seeds::Each(s) => self.sim.reseed(&s)?,
            Seeds::None if !self.first_reset_done => {}
            Seeds::None => {
                let all = vec![true; self.sim.len()];
                self.sim.reset(&all)?;
            }
        }
        self.first_reset_done = true;
        self.pending.fill(false);
        self.mark_starts(None);
        self.observe();
        Ok(())
    }
}

/// The seeds of a `reset`.
enum Seeds {
    /// Each drone's next episode (the first reset: the batch as built).
    None,
    /// A new batch drawn from one seed: drone `i` of the scenario seeded so.
    One(u64),
    /// One seed per drone: drone 0 of the scenario seeded so ([`Sim::reseed`]).
    Each(Vec<u64>),
}

/// Results of one step of the batched environment, before they become NumPy arrays (each
/// vector is handed to NumPy as it is, without a copy).
struct StepOut {
    /// Observations after the step (rows of reset drones: their new episode's first).
    obs: Vec<f32>,
    /// Observations after the step before any reset (same-step autoreset's final ones, and the
    /// reward function's input), when asked for or when a same-step autoreset happened.
    post: Option<Vec<f32>>,
    reward: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    /// Each drone's status name after the step (`active` for a drone reset in it), as
    /// [`NAME_LEN`] UCS-4 code points each: a NumPy `str` array's bytes.
    names: Vec<u32>,
    /// When some drone was reset in this call: which, and every drone's status code after the
    /// step before the resets.
    reset: Option<(Vec<bool>, Vec<u32>)>,
}

/// Characters of the longest status name: the width of `info["status"]`'s NumPy `str` dtype.
const NAME_LEN: usize = {
    let mut m = 0;
    let mut k = 0;
    while k < Status::ALL.len() {
        let l = Status::ALL[k].name().len();
        if l > m {
            m = l;
        }
        k += 1;
    }
    m
};

/// Each status code's name as [`NAME_LEN`] UCS-4 code points, zero-padded (NumPy's `str` layout).
fn name_table() -> Vec<[u32; NAME_LEN]> {
    Status::ALL
        .iter()
        .map(|s| {
            let mut row = [0u32; NAME_LEN];
            for (r, c) in row.iter_mut().zip(s.name().chars()) {
                *r = c as u32;
            }
            row
        })
        .collect()
}

/// The batched core of `quadbatch.VecEnv` and `quadbatch.Env`: actions in `[-1, 1]`, one
/// control period per step, observations, the default reward, terminations and autoreset.
#[pyclass(module = "quadbatch._quadbatch", name = "_EnvCore", frozen)]
struct EnvCore {
    inner: Mutex<EnvState>,
    n: usize,
    width: usize,
}

#[pymethods]
impl EnvCore {
    #[new]
    #[pyo3(signature = (scenario, num_envs=None, seed=None, backend="auto", actions="thrust_rates", frame="ned", autoreset="next_step", adapter=None))]
    #[allow(
        clippy::too_many_arguments,
        reason = "the Python constructor's keywords"
    )]
    fn new(
        py: Python<'_>,
        scenario: &Bound<'_, PyAny>,
        num_envs: Option<u64>,
        seed: Option<u64>,
        backend: &str,
        actions: &str,
        frame: &str,
        autoreset: &str,
        adapter: Option<String>,
    ) -> PyResult<Self> {
        let sc = scenario_of(scenario)?;
        let opts = sim_options(num_envs, seed, backend, actions, 0, adapter)?;
        let frame = match frame {
            "ned" => Frame::Ned,
            "enu" => Frame::Enu,
            f => return Err(invalid("frame", f, "expected ned or enu")),
        };
        let same_step = match autoreset {
            "next_step" => false,
            "same_step" => true,
            a => return Err(invalid("autoreset", a, "expected next_step or same_step")),
        };
        let (sel, sim) = py
            .detach(|| -> quadbatch::Result<_> {
                let sel = select_engine(opts.backend, opts.adapter.as_deref())?;
                let keep = quadbatch::backend::EngineSelection {
                    engine: sel.engine,
                    gpu: sel.gpu.clone(),
                    description: sel.description.clone(),
                };
                Ok((keep, Sim::with_engine(&sc, &opts, sel)?))
            })
            .py()?;
        let n = sim.len();
        let width = sim.action_kind().width();
        Ok(EnvCore {
            inner: Mutex::new(EnvState::new(sel, sim, sc, opts, frame, same_step)),
            n,
            width,
        })
    }

    /// Every drone starts a new episode: a new batch drawn from `seed` when given, drone `i`
    /// from `seeds[i]` when given (drone 0 of the scenario seeded so), else each drone's next
    /// episode. Returns the observations `(N, 16)`.
    #[pyo3(signature = (seed=None, seeds=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
        seeds: Option<Vec<u64>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let how = match (seed, seeds) {
            (Some(_), Some(_)) => {
                return Err(invalid("seed", "both", "give seed or seeds, not both"));
            }
            (Some(s), None) => Seeds::One(s),
            (None, Some(s)) => {
                if s.len() != self.n {
                    return Err(invalid(
                        "seed",
                        format!("a list of {}", s.len()),
                        format!("expected one seed per env ({})", self.n),
                    ));
                }
                Seeds::Each(s)
            }
            (None, None) => Seeds::None,
        };
        let obs = py
            .detach(|| {
                let mut e = lock(&self.inner);
                e.reset_all(how).map(|_| e.obs.clone())
            })
            .py()?;
        obs_array(py, obs, self.n)
    }

    /// One control period: returns `(obs, reward, terminated, truncated, names, final_obs,
    /// reset, status)`. `names`: the status names after the step as uint32 UCS-4 code points,
    /// `NAME_LEN` per drone (a `str` array once viewed so); `final_obs`: the observations before
    /// this step's resets when `want_post` or a same-step autoreset happened, else `None`;
    /// `reset`, `status`: the drones reset in this call and the status codes before the
    /// resets, `None` when no drone was reset.
    #[pyo3(signature = (actions, want_post=false))]
    #[allow(clippy::type_complexity, reason = "the tuple Python unpacks")]
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
        want_post: bool,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<u32>>,
        Option<Bound<'py, PyArray2<f32>>>,
        Option<Bound<'py, PyArray1<bool>>>,
        Option<Bound<'py, PyArray1<u32>>>,
    )> {
        let width = self.width.max(ACTION_WIDTH);
        let out = with_actions(py, Some(actions), self.n, width, |a| {
            py.detach(|| step_env(&mut lock(&self.inner), a, want_post))
                .py()
        })?;
        let (reset, status) = match out.reset {
            Some((r, s)) => (
                Some(PyArray1::from_vec(py, r)),
                Some(PyArray1::from_vec(py, s)),
            ),
            None => (None, None),
        };
        Ok((
            obs_array(py, out.obs, self.n)?,
            PyArray1::from_vec(py, out.reward),
            PyArray1::from_vec(py, out.terminated),
            PyArray1::from_vec(py, out.truncated),
            PyArray1::from_vec(py, out.names),
            out.post.map(|p| obs_array(py, p, self.n)).transpose()?,
            reset,
            status,
        ))
    }

    /// The lent Sim's state of the last call, `(N, state_dim)` (a copy).
    fn sim_state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let e = lock(&self.inner);
        let d = e.sim.state_dim();
        PyArray1::from_slice(py, e.sim.state()).reshape([self.n, d])
    }

    /// Each drone's setpoint of the next tick, NED [m] (a copy).
    fn setpoints<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let e = lock(&self.inner);
        let flat: Vec<f64> = e.setpoint.iter().flatten().copied().collect();
        PyArray1::from_vec(py, flat).reshape([self.n, 3])
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.n
    }

    #[getter]
    fn info(&self, py: Python<'_>) -> PyResult<Py<PyDict>> {
        let e = lock(&self.inner);
        let d = PyDict::new(py);
        let s = &e.sim;
        d.set_item("dt", s.plan().dt)?;
        d.set_item("control_rate", s.periods_per_second())?;
        d.set_item("steps_per_period", s.steps_per_period())?;
        d.set_item("episode_steps", s.episode_steps())?;
        d.set_item(
            "episode_periods",
            s.episode_steps().div_ceil(s.steps_per_period()),
        )?;
        d.set_item("model", s.model().to_string())?;
        d.set_item("engine", s.engine().name())?;
        d.set_item("description", s.describe())?;
        d.set_item("actions", s.action_kind().name())?;
        d.set_item(
            "action_fields",
            match s.action_kind() {
                ActionKind::Builtin => Vec::new(),
                k => k.fields(s.model()).to_vec(),
            },
        )?;
        d.set_item("seed", s.plan().seed)?;
        d.set_item("max_position_error", e.max_error)?;
        d.set_item("hover_thrust", e.scale.hover_thrust)?;
        d.set_item("max_rate", e.scale.max_rate)?;
        d.set_item("max_velocity", e.scale.max_velocity)?;
        d.set_item("motor_min", e.scale.w_min)?;
        d.set_item("motor_max", e.scale.w_max)?;
        d.set_item(
            "task",
            match e.task {
                Task::Hover(_) => "hover",
                Task::Step { .. } => "step",
                Task::Waypoints { .. } => "waypoints",
                Task::Trajectory(tr) => match tr.kind {
                    TaskKind::FigureEight => "figure_eight",
                    _ => "circle",
                },
                Task::Start => "open_loop",
            },
        )?;
        d.set_item("same_step", e.same_step)?;
        d.set_item(
            "frame",
            match e.frame {
                Frame::Ned => "ned",
                Frame::Enu => "enu",
            },
        )?;
        Ok(d.unbind())
    }
}

fn obs_array(py: Python<'_>, obs: Vec<f32>, n: usize) -> PyResult<Bound<'_, PyArray2<f32>>> {
    PyArray1::from_vec(py, obs).reshape([n, OBS])
}

fn step_env(e: &mut EnvState, actions: &[f32], want_post: bool) -> quadbatch::Result<StepOut> {
    let n = e.sim.len();
    if !e.first_reset_done {
        return Err(Error::InvalidParameter {
            field: "step".into(),
            value: "before reset".into(),
            reason: "call reset() first".into(),
        });
    }
    for (f, c) in e.flying.iter_mut().zip(e.sim.status_codes()) {
        *f = *c == Status::Active.code();
    }
    e.scale_actions(actions);
    let kind = e.sim.action_kind();
    if kind == ActionKind::Builtin {
        e.sim.step(&[])?;
    } else {
        let act = std::mem::take(&mut e.act);
        let r = e.sim.step(&act);
        e.act = act;
        r?;
    }
    e.observe();
    let table = name_table();
    let status = e.sim.status_codes();
    let mut terminated = vec![false; n];
    let mut truncated = vec![false; n];
    let mut reward = vec![0f32; n];
    let mut names = vec![0u32; n * NAME_LEN];
    let mut mask = vec![false; n];
    let mut any_reset = false;
    for i in 0..n {
        let done = e.flying[i] && status[i] != Status::Active.code();
        if done {
            if status[i] == Status::Success.code() {
                truncated[i] = true;
            } else {
                terminated[i] = true;
            }
        }
        if e.flying[i] && !terminated[i] {
            let o = &e.obs[i * OBS + 13..i * OBS + 16];
            let d = ((o[0] as f64).powi(2) + (o[1] as f64).powi(2) + (o[2] as f64).powi(2)).sqrt();
            reward[i] = (1.0 - (d / e.max_error).min(1.0)) as f32;
        }
        // Same-step: the drones that ended now start again now; next-step: those that ended in
        // the last step start now (`pending` becomes this step's ends).
        let ended = terminated[i] || truncated[i];
        let reset = if e.same_step {
            ended
        } else {
            std::mem::replace(&mut e.pending[i], ended)
        };
        mask[i] = reset;
        any_reset |= reset;
        // A drone reset in this call is flying its new episode.
        let code = if reset {
            Status::Active.code()
        } else {
            status[i]
        };
        // Codes index `Status::ALL` (a code the table lacks reads as `diverged`, as
        // `Sim::status_of`).
        let name = table
            .get(code as usize)
            .unwrap_or(&table[Status::Diverged.code() as usize]);
        names[i * NAME_LEN..(i + 1) * NAME_LEN].copy_from_slice(name);
    }
    let mut post = want_post.then(|| e.obs.clone());
    let reset = if any_reset {
        let codes = e.sim.status_codes().to_vec();
        if post.is_none() && e.same_step {
            post = Some(e.obs.clone());
        }
        e.sim.reset(&mask)?;
        e.mark_starts(Some(&mask));
        e.observe_where(Some(&mask));
        Some((mask, codes))
    } else {
        None
    };
    Ok(StepOut {
        obs: std::mem::take(&mut e.obs),
        post,
        reward,
        terminated,
        truncated,
        names,
        reset,
    })
}

/// Runs a study into `out` (the CLI's `run`): returns summary.json's text. Stops with
/// `KeyboardInterrupt` on Ctrl-C, leaving the folder as it was.
#[pyfunction]
#[pyo3(signature = (scenario, out, drones=None, seed=None, backend=None, overwrite=false, adapter=None, progress=None, shard=None))]
#[allow(clippy::too_many_arguments, reason = "the Python function's keywords")]
fn _run_study(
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
    let picked = py
        .detach(|| select_engine(choice, adapter.as_deref()))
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
            mc::run_to_dir_cancellable(
                &plan,
                range.clone(),
                picked.engine,
                picked.gpu.as_deref(),
                &out,
                overwrite,
                &|d| done.store(d, Ordering::Relaxed),
                &extra,
                &cancel,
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

/// The environment variable the binary sets before any thread exists for headless Vulkan
/// (see `quadbatch::backend::gpu::headless_vulkan_env`), for `quadbatch/__init__.py`.
#[pyfunction]
fn _headless_vulkan_env() -> Option<(&'static str, &'static str)> {
    quadbatch::backend::gpu::headless_vulkan_env()
}

/// Whether the GPU engine can run here (a wgpu adapter, software ones too).
#[pyfunction]
fn gpu_available(py: Python<'_>) -> bool {
    py.detach(|| select_engine(EngineChoice::Gpu, None).is_ok())
}

#[pymodule]
fn _quadbatch(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    // Worker threads as the binary sizes them (RAYON_NUM_THREADS, Slurm's allocation).
    quadbatch::threads::init_from_env().py()?;
    m.add_class::<PySim>()?;
    m.add_class::<EnvCore>()?;
    m.add_function(wrap_pyfunction!(status_names, m)?)?;
    m.add_function(wrap_pyfunction!(_run_study, m)?)?;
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
    m.add("OBS_DIM", OBS)?;
    m.add("_NAME_LEN", NAME_LEN)?;
    m.add("ACTION_DIM", ACTION_WIDTH)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
