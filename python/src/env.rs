//! `quadbatch._quadbatch._EnvCore`, the batched core of the Gymnasium environments: action
//! scaling, observations, the task's setpoint replayed on the lent state, the default reward,
//! terminations and both autoreset modes, in one call per step.

use crate::{PyResultExt, invalid, lock, scenario_of, sim_options, with_actions};
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use quadbatch::engine::Engine;
use quadbatch::mc::Plan;
use quadbatch::scenario::{Scenario, TaskKind};
use quadbatch::sim::{ACTION_WIDTH, ActionKind, Sim, SimOptions};
use quadbatch::view::DroneState;
use quadbatch::{Error, Status};
use rayon::prelude::*;
use std::sync::Mutex;

/// Values per drone of an observation.
pub(crate) const OBS: usize = 16;

/// Frames of observations and actions: model A's NED / FRD, or the ENU / FLU view.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Frame {
    Ned,
    Enu,
}

/// How a drone's setpoint is chosen: the engine's own rule for the task (see
/// `engine::reference`'s control tick), replayed on the lent state.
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
    engine: Engine,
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
        engine: Engine,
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
            engine,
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
                let why = self.sim.describe().to_string();
                self.sim =
                    Sim::with_engine(&self.scenario, &opts, self.engine.clone())?.described_as(why);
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
pub(crate) const NAME_LEN: usize = {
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
pub(crate) struct EnvCore {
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
        let (engine, sim) = py
            .detach(|| -> quadbatch::Result<_> {
                let (engine, why) = Engine::select(opts.backend, opts.adapter.as_deref())?;
                let sim = Sim::with_engine(&sc, &opts, engine.clone())?.described_as(why);
                Ok((engine, sim))
            })
            .py()?;
        let n = sim.len();
        let width = sim.action_kind().width();
        Ok(EnvCore {
            inner: Mutex::new(EnvState::new(engine, sim, sc, opts, frame, same_step)),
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
