//! The stepping API: a batch of drones from a scenario held on one engine and advanced one
//! control period at a time with the caller's commands, so that the caller's own controller or
//! policy flies the scenario's vehicles, faults, wind, gusts and motor lag, and is judged by its
//! outcome checks, exactly as `quadbatch run` judges the built-in PID.
//!
//! ```
//! use quadbatch::sim::{ActionKind, Sim, SimOptions};
//! use quadbatch::backend::EngineChoice;
//! let scenario = quadbatch::scenario::Scenario::load("scenarios/hover_f450.toml".as_ref())?;
//! let opts = SimOptions {
//!     drones: Some(64),
//!     backend: EngineChoice::Cpu,
//!     actions: ActionKind::Position,
//!     ..SimOptions::default()
//! };
//! let mut sim = Sim::new(&scenario, &opts)?;
//! // Hold every drone at 1 m below its start (NED: z down), yaw 0, for one second.
//! let setpoint: Vec<f32> = (0..sim.len())
//!     .flat_map(|i| {
//!         let x = sim.state_of(i);
//!         [x[0], x[1], x[2] + 1.0, 0.0]
//!     })
//!     .collect();
//! for _ in 0..sim.periods_per_second().round() as usize {
//!     sim.step(&setpoint)?;
//! }
//! assert!(sim.flying().all(|f| f));
//! # Ok::<(), quadbatch::Error>(())
//! ```
//!
//! Every drone runs on its own clock from its last reset: its faults, gust and impulse noise
//! and task follow the time of its episode, and an episode ends (with a success) when it has
//! flown the scenario's duration or at its first event (diverged, ground, tilt, position
//! error). A stopped drone stays frozen until [`Sim::reset`] starts it again with the draws of
//! its next episode, a pure function of (seed, drone, episode): reruns are bit-identical, and
//! episode 0 of drone `i` is drone `i` of `quadbatch run` with the same seed.

use crate::engine::{Engine, EngineChoice};
use crate::error::{Error, Result};
use crate::mc::{self, DroneOutcome, Plan, SimBuffers, SimCore, Status};
use crate::model::ModelKind;
use crate::scenario::Scenario;

pub use crate::mc::{ACTION_WIDTH, ActionKind};

/// How to build a [`Sim`]; `Default` takes the scenario's drones and seed, the best engine and
/// the scenario's own controller.
#[derive(Clone, Debug)]
pub struct SimOptions {
    /// Drones in the batch (the scenario's `sim.drones` when `None`).
    pub drones: Option<u64>,
    /// Seed (the scenario's `sim.seed` when `None`).
    pub seed: Option<u64>,
    /// Global index of the batch's first drone, so that several batches (processes, shards)
    /// fly disjoint drones of one study.
    pub first_drone: u64,
    /// Engine.
    pub backend: EngineChoice,
    /// GPU adapter name (substring), for `gpu` and `auto`.
    pub adapter: Option<String>,
    /// What [`Sim::step`] takes.
    pub actions: ActionKind,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            drones: None,
            seed: None,
            first_drone: 0,
            backend: EngineChoice::Auto,
            adapter: None,
            actions: ActionKind::Builtin,
        }
    }
}

/// A batch of drones held on an engine, advanced one control period per [`Sim::step`].
pub struct Sim {
    plan: Plan,
    engine: Engine,
    description: String,
    actions: ActionKind,
    core: Box<dyn SimCore>,
    buf: SimBuffers,
    episodes: Vec<u32>,
    /// Each drone's own seed after [`Sim::reseed`] (`None`: the plan's seed for every drone).
    seeds: Option<Vec<u64>>,
    first: u64,
    periods: u64,
}

impl std::fmt::Debug for Sim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sim")
            .field("drones", &self.len())
            .field("engine", &self.description)
            .field("actions", &self.actions)
            .field("periods", &self.periods)
            .finish()
    }
}

impl Sim {
    /// Builds the batch of `scenario` on the engine `opts` picks (the one rule of
    /// [`Engine::select`]).
    pub fn new(scenario: &Scenario, opts: &SimOptions) -> Result<Self> {
        let (engine, why) = Engine::select(opts.backend, opts.adapter.as_deref())?;
        let mut sim = Self::with_engine(scenario, opts, engine)?;
        sim.description = why;
        Ok(sim)
    }

    /// [`Sim::new`] on an engine already selected (`opts.backend` and `opts.adapter` are not
    /// read), e.g. to share one GPU context between batches.
    pub fn with_engine(scenario: &Scenario, opts: &SimOptions, engine: Engine) -> Result<Self> {
        let plan = Plan::new(scenario, opts.drones, opts.seed)?;
        let n = plan.drones;
        if opts
            .first_drone
            .checked_add(n)
            .is_none_or(|e| e > u32::MAX as u64 + 1)
        {
            return Err(Error::invalid(
                "first_drone",
                opts.first_drone,
                "first_drone + drones must stay within 2^32 drones",
            ));
        }
        let dim = plan.model.state_dim();
        // Before anything of the batch's size is allocated.
        mc::check_memory_sim(&plan, n, &engine)?;
        let mut buf = SimBuffers {
            state: vec![0.0; n as usize * dim],
            status: vec![Status::Active.code(); n as usize],
            steps: vec![0; n as usize],
        };
        let setups = (opts.first_drone..opts.first_drone + n)
            .map(|i| plan.setup(i))
            .collect::<Result<Vec<_>>>()?;
        let core = engine.resident(&plan, opts.actions, setups, &mut buf)?;
        Ok(Sim {
            description: engine.describe(),
            engine,
            actions: opts.actions,
            core,
            buf,
            episodes: vec![0; n as usize],
            seeds: None,
            first: opts.first_drone,
            periods: 0,
            plan,
        })
    }

    /// The same batch, with `line` as what [`Sim::describe`] says (how its engine was picked
    /// and why, as [`Engine::select`] said it).
    pub fn described_as(mut self, line: String) -> Self {
        self.description = line;
        self
    }

    /// [`Sim::new`] from a scenario file.
    pub fn from_path(path: impl AsRef<std::path::Path>, opts: &SimOptions) -> Result<Self> {
        Self::new(&Scenario::load(path.as_ref())?, opts)
    }

    /// [`Sim::new`] from scenario text (TOML); errors name the scenario `origin`.
    pub fn from_toml(text: &str, origin: &str, opts: &SimOptions) -> Result<Self> {
        Self::new(&Scenario::from_toml(text, origin)?, opts)
    }

    /// Drones in the batch.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// True for an empty batch (never: a batch has at least one drone).
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// The compiled scenario.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The model the drones fly.
    pub fn model(&self) -> ModelKind {
        self.plan.model
    }

    /// Values per drone in [`Sim::state`] (the model's state dimension).
    pub fn state_dim(&self) -> usize {
        self.plan.model.state_dim()
    }

    /// What [`Sim::step`] takes.
    pub fn action_kind(&self) -> ActionKind {
        self.actions
    }

    /// Values [`Sim::step`] takes: `len() * action_kind().width()`.
    pub fn action_len(&self) -> usize {
        self.len() * self.actions.width()
    }

    /// The engine that runs.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// One line saying what runs the numbers and, for `auto`, why.
    pub fn describe(&self) -> &str {
        &self.description
    }

    /// Control period [s]: the time one [`Sim::step`] advances.
    pub fn control_period(&self) -> f64 {
        self.plan.h
    }

    /// Control periods per second of simulated time.
    pub fn periods_per_second(&self) -> f64 {
        1.0 / self.plan.h
    }

    /// Physics steps per control period (run inside the engine, per call).
    pub fn steps_per_period(&self) -> u32 {
        self.plan.per
    }

    /// Physics steps of a whole episode (the scenario's duration).
    pub fn episode_steps(&self) -> u32 {
        self.plan.steps
    }

    /// Calls of [`Sim::step`] so far.
    pub fn periods(&self) -> u64 {
        self.periods
    }

    /// Advances every flying drone by one control period with `actions`: drone-major,
    /// [`ACTION_WIDTH`] values per drone in the units of [`ActionKind::fields`] (empty for
    /// [`ActionKind::Builtin`]). Stopped drones ignore theirs. On the GPU the period's physics
    /// steps run in one dispatch and the new states come back in one readback.
    pub fn step(&mut self, actions: &[f32]) -> Result<()> {
        let want = self.action_len();
        if actions.len() != want {
            return Err(Error::invalid(
                "actions",
                format!("{} values", actions.len()),
                format!(
                    "expected {want} ({} drones x {} for {})",
                    self.len(),
                    self.actions.width(),
                    self.actions.name()
                ),
            ));
        }
        if let Some(k) = first_non_finite(actions) {
            let w = self.actions.width();
            return Err(Error::invalid(
                format!("actions[{k}]"),
                actions[k],
                format!(
                    "drone {}, {}: must be finite",
                    k / w,
                    self.actions.fields(self.plan.model)[k % w]
                ),
            ));
        }
        self.core.step(actions, &mut self.buf)?;
        self.periods += 1;
        Ok(())
    }

    /// Starts the drones where `mask` is true again with the draws of their next episode
    /// (vehicle, rotor factors, faults, initial state, noise: a pure function of seed, drone
    /// and episode); the others go on untouched.
    pub fn reset(&mut self, mask: &[bool]) -> Result<()> {
        if mask.len() != self.len() {
            return Err(Error::invalid(
                "mask",
                format!("{} values", mask.len()),
                format!("expected one per drone ({})", self.len()),
            ));
        }
        let mut drones = Vec::new();
        for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
            let e = self.episodes[i]
                .checked_add(1)
                .ok_or_else(|| Error::invalid("mask", i, "drone has flown 2^32 - 1 episodes"))?;
            drones.push((i, self.draws(i, e)?));
        }
        for (i, _) in &drones {
            self.episodes[*i] += 1;
        }
        if !drones.is_empty() {
            self.core.reset(&drones, &mut self.buf)?;
        }
        Ok(())
    }

    /// Drone `i`'s draws of its episode `episode`: drone `first + i` of the plan's seed, or,
    /// after [`Sim::reseed`], drone 0 of its own seed (keeping its index in the batch).
    fn draws(&self, i: usize, episode: u32) -> Result<mc::DroneSetup> {
        let index = self.first + i as u64;
        match &self.seeds {
            None => self.plan.setup_episode(index, episode),
            Some(s) => {
                let mut d = self.plan.setup_seeded(s[i], 0, episode)?;
                d.index = index;
                Ok(d)
            }
        }
    }

    /// Starts every drone again at its first episode with a seed of its own: drone `i` draws
    /// what drone 0 of the scenario seeded `seeds[i]` draws (vehicle, rotor factors, faults,
    /// initial state, noise), in this episode and in every later one [`Sim::reset`] starts. A
    /// drone's draws depend on its seed alone, not on its place in the batch or the other
    /// seeds, so equal seeds give equal drones and a one-drone `Sim` seeded `seeds[i]` flies
    /// drone `i`'s episodes.
    pub fn reseed(&mut self, seeds: &[u64]) -> Result<()> {
        if seeds.len() != self.len() {
            return Err(Error::invalid(
                "seeds",
                format!("{} values", seeds.len()),
                format!("expected one per drone ({})", self.len()),
            ));
        }
        let old = self.seeds.replace(seeds.to_vec());
        let drones = (0..self.len())
            .map(|i| Ok((i, self.draws(i, 0)?)))
            .collect::<Result<Vec<_>>>();
        let drones = match drones {
            Ok(d) => d,
            Err(e) => {
                self.seeds = old;
                return Err(e);
            }
        };
        self.core.reset(&drones, &mut self.buf)?;
        self.episodes.fill(0);
        Ok(())
    }

    /// Resets every drone that has stopped; returns how many.
    pub fn reset_stopped(&mut self) -> Result<usize> {
        let mask: Vec<bool> = self.flying().map(|f| !f).collect();
        let n = mask.iter().filter(|m| **m).count();
        self.reset(&mask)?;
        Ok(n)
    }

    /// Every drone's state, drone-major (`state_dim()` values each, the model's own layout and
    /// units: [`ModelKind::state_names`]), as the last call left it. Lent, not copied.
    pub fn state(&self) -> &[f32] {
        &self.buf.state
    }

    /// Drone `i`'s state.
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn state_of(&self, i: usize) -> &[f32] {
        let d = self.state_dim();
        &self.buf.state[i * d..(i + 1) * d]
    }

    /// Status codes ([`Status::code`]): [`Status::Active`] (0) while flying, else the code of
    /// the stop: [`Status::Success`] after the scenario's whole duration, or the event that
    /// stopped the drone (frozen until reset). The same codes as the kernels' and the batches'.
    pub fn status_codes(&self) -> &[u32] {
        &self.buf.status
    }

    /// Drone `i`'s status (see [`Sim::status_codes`]).
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn status_of(&self, i: usize) -> Status {
        Status::from_code(self.buf.status[i]).unwrap_or(Status::Diverged)
    }

    /// Whether each drone is flying.
    pub fn flying(&self) -> impl Iterator<Item = bool> + '_ {
        self.buf.status.iter().map(|&c| c == Status::Active.code())
    }

    /// Physics steps each drone has flown in its episode (at its event for a stopped drone).
    pub fn steps(&self) -> &[u32] {
        &self.buf.steps
    }

    /// Episode counter of each drone (0 until its first reset).
    pub fn episodes(&self) -> &[u32] {
        &self.episodes
    }

    /// Global index of drone `i` of the batch.
    pub fn drone_index(&self, i: usize) -> u64 {
        self.first + i as u64
    }

    /// Each drone's outcome of its current episode so far: status (success while flying),
    /// event step, position-error statistics against the task's setpoint, smallest tilt
    /// cosine, final state. One readback on the GPU.
    pub fn outcomes(&mut self) -> Result<Vec<DroneOutcome>> {
        self.core.outcomes()
    }
}

/// Index of the first value of `v` that is not finite, if any.
///
/// Blocks of values are checked by the largest magnitude of their bits (a finite `f32` has
/// `|bits| < 0x7f80_0000`), a loop without a branch per value that the compiler vectorises;
/// only a block holding a non-finite value is searched value by value. rayon's
/// `position_first` per value, the check before, cost a third of a call's CPU time at
/// N = 1e5 with 10 physics steps per call (BENCHMARKS.md, "The caller-driven loop's actions
/// check").
fn first_non_finite(v: &[f32]) -> Option<usize> {
    // 16 KiB per block: few enough blocks that their bookkeeping is nothing beside the scan.
    const BLOCK: usize = 1 << 12;
    let bad =
        |b: &[f32]| b.iter().fold(0u32, |m, x| m.max(x.to_bits() & 0x7fff_ffff)) >= 0x7f80_0000;
    // Over every core at large N: the scan reads the whole buffer from memory.
    let k = if v.len() >= 1 << 16 {
        use rayon::prelude::*;
        v.par_chunks(BLOCK).position_first(bad)
    } else {
        v.chunks(BLOCK).position(bad)
    }?;
    let j = v[k * BLOCK..]
        .iter()
        .position(|x| !x.is_finite())
        .expect("the block holds a non-finite value");
    Some(k * BLOCK + j)
}

#[cfg(test)]
mod tests {
    use super::first_non_finite;

    #[test]
    fn the_first_non_finite_value_is_found_in_every_block_and_size() {
        for n in [0, 1, 7, 4096, 4097, 70_000, 300_001] {
            let v: Vec<f32> = (0..n).map(|i| (i as f32).sin() * 1e30).collect();
            assert_eq!(first_non_finite(&v), None, "n {n}");
            if n == 0 {
                continue;
            }
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN] {
                // The first of two: one late in the buffer, one earlier in another block.
                for (a, b) in [(n / 2, n - 1), (0, (n / 3 + 1).min(n - 1)), (n - 1, n - 1)] {
                    let mut w = v.clone();
                    w[b] = bad;
                    w[a] = bad;
                    let want = w.iter().position(|x| !x.is_finite());
                    assert_eq!(first_non_finite(&w), want, "n {n}, at {a} and {b}, {bad}");
                }
            }
        }
        // The largest finite magnitudes are finite.
        assert_eq!(first_non_finite(&[f32::MAX, f32::MIN, -0.0]), None);
    }
}
