//! `quadbatch._quadbatch.Sim`: the stepping API ([`quadbatch::sim::Sim`]) behind a lock, its
//! lent buffers as read-only NumPy views, the GIL released in every engine call.

use crate::{PyResultExt, lock, mask_of, scenario_of, sim_options, with_actions};
use numpy::ndarray::{ArrayView1, ArrayView2};
use numpy::npyffi::flags::NPY_ARRAY_WRITEABLE;
use numpy::{PyArray1, PyArray2, PyUntypedArrayMethods, ToPyArray};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use quadbatch::scenario::Scenario;
use quadbatch::sim::{ActionKind, Sim, SimOptions};
use std::sync::{Mutex, MutexGuard};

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

/// The stepping API: a scenario's drones held on one engine, advanced one control period per
/// `step(actions)`.
#[pyclass(module = "quadbatch._quadbatch", name = "Sim", frozen)]
pub(crate) struct PySim {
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
