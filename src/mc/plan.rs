//! The compiled plan ([`Plan`], [`Plan::new`]) and the per-drone draws ([`DroneSetup`],
//! [`FaultDraw`]) of a study.

use super::record;
use super::{GustPlan, IMPULSE_TABLE, ImpulsePlan, TaskPlan, Trajectory};
use crate::control::ControlVehicle;
use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::laws::ControlLaw;
use crate::model::ModelKind;
use crate::params::ParamsA;
use crate::rng;
use crate::scenario::{Gains, RotorChoice, RotorFault, Scenario, Task, TaskKind};

/// No fault: the step at which it starts is never reached.
pub const NEVER: u32 = u32::MAX;

/// A fault of one drone: rotor (0-based) and the first physics step it acts on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaultDraw {
    /// Rotor index 0..4.
    pub rotor: u32,
    /// First step with the fault, or [`NEVER`].
    pub step: u32,
    /// Remaining effectiveness (loss of effectiveness only; 0 for a failure).
    pub fraction: f64,
}

impl FaultDraw {
    const NONE: FaultDraw = FaultDraw {
        rotor: 0,
        step: NEVER,
        fraction: 1.0,
    };

    /// True when the drone gets this fault at all.
    pub fn occurs(&self) -> bool {
        self.step != NEVER
    }
}

/// Everything drawn for one drone before the simulation.
#[derive(Clone, Debug, PartialEq)]
pub struct DroneSetup {
    /// Global drone index.
    pub index: u64,
    /// Vehicle parameters.
    pub params: ParamsA,
    /// Per-rotor thrust factors (manufacturing spread).
    pub kt: [f64; 4],
    /// Per-rotor torque factors.
    pub kq: [f64; 4],
    /// Total rotor failure.
    pub failure: FaultDraw,
    /// Partial loss of effectiveness.
    pub loss: FaultDraw,
    /// Stuck motor.
    pub stuck: FaultDraw,
    /// First step at which the law knows of the rotor failure: its step plus the law's drawn
    /// detection delay ([`crate::laws::Law::detection_delay`]); [`NEVER`] without a failure
    /// or for a law without detection.
    pub detection_step: u32,
    /// Initial state in model A layout (Euler angles).
    pub initial: [f64; 12],
    /// Key of the gust noise stream ([`rng::stream_key`]).
    pub gust_key: u32,
    /// Standard deviation of each gust component [m/s]: `disturbances.gusts.intensity` drawn
    /// from counter 0 of its own stream ([`Plan::gust_intensity`]); 0 without gusts.
    pub gust_intensity: f64,
    /// Key of the impulse stream.
    pub impulse_key: u32,
}

/// Why a tilt limit of at least `limit` is refused: the registry's models with that bound and
/// those without one ("models a and b need a tilt limit below 1.5 rad (...); use model q").
fn tilt_limit_reason(limit: f64) -> String {
    let names = |f: &dyn Fn(Option<f64>) -> bool| -> Vec<&str> {
        ModelKind::ALL
            .iter()
            .filter(|m| f(m.description().tilt_limit_below))
            .map(|m| m.name())
            .collect()
    };
    let bound = names(&|l| l == Some(limit));
    let free = names(&|l| l.is_none());
    let (models, need) = match bound.len() {
        1 => ("model", "needs"),
        _ => ("models", "need"),
    };
    let mut s = format!(
        "{models} {} {need} a tilt limit below {limit} rad (their Euler angles are singular at pi/2)",
        bound.join(" and ")
    );
    if !free.is_empty() {
        s.push_str(&format!("; use model {}", free.join(" or ")));
    }
    s
}

impl DroneSetup {
    /// The step at which the law knows of the rotor failure ([`Self::detection_step`]);
    /// `None` without a failure or for a law without detection.
    pub fn detected(&self) -> Option<u32> {
        (self.failure.occurs() && self.detection_step != NEVER).then_some(self.detection_step)
    }

    /// The initial state in the plan's model layout.
    pub fn initial_state(&self, model: ModelKind) -> Vec<f64> {
        (model.description().from_model_a)(&self.initial)
    }
}

/// Most waypoints / schedule segments (fixed-size tables in the kernel's uniforms).
pub const MAX_TABLE: usize = 16;

/// A scenario compiled for the engines: every time in steps, every derived constant computed
/// once in f64.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The scenario it came from.
    pub scenario: Scenario,
    /// Model (a or q).
    pub model: ModelKind,
    /// Integrator.
    pub integrator: Integrator,
    /// Physics step [s].
    pub dt: f64,
    /// Physics steps in the run.
    pub steps: u32,
    /// Physics steps per control period.
    pub per: u32,
    /// Control period [s].
    pub h: f64,
    /// The scenario's built-in controller.
    pub law: ControlLaw,
    /// What the law tracks; `None` for a law without a task, whose setpoint stays at each
    /// drone's initial position.
    pub task: Option<TaskPlan>,
    /// Lowest motor speed [rad/s].
    pub w_min: f64,
    /// Highest motor speed [rad/s].
    pub w_max: f64,
    /// Motor lag factor per physics step, `1 - exp(-dt/tau)` (1 without lag).
    pub motor_alpha: f64,
    /// Constant wind [m/s], inertial frame.
    pub wind: [f64; 3],
    /// Gusts: the decay per control period; each drone's gains from its drawn intensity
    /// ([`GustPlan::gains`]).
    pub gust: Option<GustPlan>,
    /// Random impulses.
    pub impulse: Option<ImpulsePlan>,
    /// Ground contact altitude [m] (altitude = -z).
    pub ground_altitude: f64,
    /// Cosine of the tilt limit.
    pub cos_max_tilt: f64,
    /// Position error limit [m].
    pub max_position_error: f64,
    /// Seed.
    pub seed: u64,
    /// Number of drones of the whole study.
    pub drones: u64,
    /// Trajectory recording, if any.
    pub record: Option<record::RecordPlan>,
    /// The vehicle the controllers assume (the scenario's nominal vehicle and actuator limits),
    /// also for an open-loop scenario flown by caller actions that use the built-in loops.
    pub nominal: ControlVehicle,
}

/// Streams of the counter RNG used by the engine (the scenario module uses 100..=102).
mod stream {
    pub(super) const FAULTS: u32 = 103;
    pub(super) const GUST: u32 = 104;
    pub(super) const IMPULSE: u32 = 105;
    // 106 is the recording's sample of drones (`record::STREAM_RECORD`).
    pub(super) const GUST_INTENSITY: u32 = 107;
}

/// First physics step at or after time `t` [s].
pub(crate) fn step_at(t: f64, dt: f64) -> u32 {
    let s = (t / dt - 1e-9).ceil().max(0.0);
    if s >= NEVER as f64 {
        NEVER - 1
    } else {
        s as u32
    }
}

impl Plan {
    /// Compiles `scenario` with optional overrides of drones and seed.
    pub fn new(scenario: &Scenario, drones: Option<u64>, seed: Option<u64>) -> Result<Self> {
        let s = scenario;
        let (dt, steps, per, drones) = times(s, drones)?;
        let vehicle = nominal_vehicle(s)?;
        let (law, task) = law_and_task(s, dt, per, vehicle)?;
        let tau = s.actuators.motor_time_constant;
        let motor_alpha = if tau > 0.0 {
            -(-dt / tau).exp_m1()
        } else {
            1.0
        };
        let h = per as f64 * dt;
        let (gust, impulse) = disturbances(s, h, dt)?;
        let o = &s.outcome;
        check_tilt(s)?;
        Ok(Plan {
            scenario: s.clone(),
            model: s.sim.model,
            integrator: s.sim.integrator,
            dt,
            steps,
            per,
            h,
            law,
            task,
            w_min: vehicle.w_min,
            w_max: vehicle.w_max,
            motor_alpha,
            wind: s.disturbances.wind,
            gust,
            impulse,
            ground_altitude: o.ground_altitude,
            cos_max_tilt: o.max_tilt.cos(),
            max_position_error: o.max_position_error,
            seed: seed.unwrap_or(s.sim.seed),
            drones,
            record: recording(s, steps)?,
            nominal: vehicle,
        })
    }

    fn fault(&self, seed: u64, f: &Option<RotorFault>, i: u64, base: u32) -> FaultDraw {
        let Some(f) = f else {
            return FaultDraw::NONE;
        };
        let u = |k: u32| rng::uniform(seed, i, stream::FAULTS, base + k);
        if u(0) >= f.probability {
            return FaultDraw::NONE;
        }
        let rotor = match f.rotor {
            RotorChoice::Fixed(r) => r as u32 - 1,
            RotorChoice::Random => ((u(1) * 4.0) as u32).min(3),
        };
        FaultDraw {
            rotor,
            step: step_at(f.time.sample(0.0, u(2)), self.dt),
            fraction: f.fraction.map_or(0.0, |d| d.sample(0.0, u(3))),
        }
    }

    /// The detection step of drone `i` with rotor failure `failure` ([`DroneSetup::detection_step`]):
    /// the law's delay drawn from counter 12 of the faults stream (the three faults use 0..12).
    fn detection_step(&self, seed: u64, i: u64, failure: &FaultDraw) -> u32 {
        match self.law.detection_delay() {
            Some(d) if failure.occurs() => {
                let u = rng::uniform(seed, i, stream::FAULTS, 12);
                let delay = step_at(d.sample(0.0, u), self.dt);
                failure.step.saturating_add(delay).min(NEVER - 1)
            }
            _ => NEVER,
        }
    }

    /// The gust intensity of drone `i` [m/s] ([`DroneSetup::gust_intensity`]): a stream of its
    /// own, so that no other draw moves when the intensity becomes a distribution; 0 without
    /// gusts.
    fn gust_intensity(&self, seed: u64, i: u64) -> f64 {
        match &self.scenario.disturbances.gusts {
            Some(g) => g
                .intensity
                .sample(0.0, rng::uniform(seed, i, stream::GUST_INTENSITY, 0)),
            None => 0.0,
        }
    }

    /// Whether the drones' gust intensities differ ([`DroneSetup::gust_intensity`] drawn from a
    /// distribution): only then do the outcomes and the recorded draws have a column for it,
    /// so that a plan with a fixed intensity writes the files it always wrote.
    pub fn draws_gust_intensity(&self) -> bool {
        self.scenario
            .disturbances
            .gusts
            .as_ref()
            .is_some_and(|g| !g.intensity.is_fixed())
    }

    /// Whether the law draws a detection delay ([`DroneSetup::detection_step`]): only then do
    /// the outcomes and the recorded draws have columns for it.
    pub fn draws_detection(&self) -> bool {
        self.law.detection_delay().is_some()
    }

    /// The vehicle and gains of the built-in loops: the PID's, or for an open-loop scenario the
    /// nominal vehicle with default gains (what caller actions other than motor commands use).
    pub fn control(&self) -> (ControlVehicle, Gains) {
        (
            self.nominal,
            self.law.loop_gains().cloned().unwrap_or_default(),
        )
    }

    /// The key the CPU engine groups a study's drones into lanes by: drones with the same key
    /// stop at about the same step. The detection delay in steps first (0 for laws without
    /// one): with a fault-tolerant law it decides whether a drone survives its failure at all,
    /// so drones of one delay share a fate; then the first fault step, which fixes when the
    /// crashing ones crash.
    pub fn lane_key(&self, i: u64) -> (u32, u32) {
        let first = self.first_fault_step(i);
        let failure = self.fault(self.seed, &self.scenario.faults.rotor_failure, i, 0);
        let delay = match self.detection_step(self.seed, i, &failure) {
            NEVER => 0,
            d => d - failure.step,
        };
        (delay, first)
    }

    /// First physics step at which drone `i` has any fault ([`NEVER`] without one).
    pub fn first_fault_step(&self, i: u64) -> u32 {
        let f = &self.scenario.faults;
        [
            self.fault(self.seed, &f.rotor_failure, i, 0).step,
            self.fault(self.seed, &f.loss_of_effectiveness, i, 4).step,
            self.fault(self.seed, &f.stuck_motor, i, 8).step,
        ]
        .into_iter()
        .min()
        .unwrap_or(NEVER)
    }

    /// Draws of drone `i` (global index): its first episode, the one a study flies.
    pub fn setup(&self, i: u64) -> Result<DroneSetup> {
        self.setup_episode(i, 0)
    }

    /// Draws of episode `episode` of drone `i`: a pure function of (seed, drone, episode);
    /// episode 0 is [`Plan::setup`].
    pub fn setup_episode(&self, i: u64, episode: u32) -> Result<DroneSetup> {
        self.setup_seeded(self.seed, i, episode)
    }

    /// [`Plan::setup_episode`] of the same scenario seeded `seed` instead of the plan's seed
    /// (the stepping API's drones with seeds of their own, [`crate::sim::Sim::reseed`]).
    pub fn setup_seeded(&self, seed: u64, i: u64, episode: u32) -> Result<DroneSetup> {
        let s = &self.scenario;
        let seed = episode_seed(seed, episode);
        let f = s.sample_rotor_factors(seed, i);
        let faults = &s.faults;
        let failure = self.fault(seed, &faults.rotor_failure, i, 0);
        Ok(DroneSetup {
            index: i,
            params: s.sample_vehicle(seed, i)?,
            kt: core::array::from_fn(|r| f[r][0]),
            kq: core::array::from_fn(|r| f[r][1]),
            failure,
            loss: self.fault(seed, &faults.loss_of_effectiveness, i, 4),
            stuck: self.fault(seed, &faults.stuck_motor, i, 8),
            detection_step: self.detection_step(seed, i, &failure),
            initial: s.sample_initial(seed, i),
            gust_key: rng::stream_key(seed, i, stream::GUST),
            gust_intensity: self.gust_intensity(seed, i),
            impulse_key: rng::stream_key(seed, i, stream::IMPULSE),
        })
    }
}

/// The error of field `f` with value `v`: `r`.
fn field(f: &str, v: &dyn std::fmt::Display, r: &str) -> Error {
    Error::invalid(f, v, r)
}

/// [`Plan::new`]'s times in steps: the physics step, the steps of the run and of a control
/// period; and the drones of the study (`drones` overriding the scenario's), 1 to 2^32 - 1.
fn times(s: &Scenario, drones: Option<u64>) -> Result<(f64, u32, u32, u64)> {
    let dt = s.sim.dt;
    let steps = (s.sim.duration / dt).round() as u32;
    let per = (1.0 / (dt * s.sim.control_rate)).round() as u32;
    let drones = drones.unwrap_or(s.sim.drones);
    if drones == 0 {
        return Err(field("drones", &0, "must be >= 1"));
    }
    if drones > u32::MAX as u64 {
        return Err(field(
            "drones",
            &drones,
            "at most 2^32 - 1 drones per study",
        ));
    }
    Ok((dt, steps, per, drones))
}

/// [`Plan::new`]'s nominal vehicle with the actuator limits ([`Plan::nominal`]).
fn nominal_vehicle(s: &Scenario) -> Result<ControlVehicle> {
    let nominal = s.nominal()?;
    let w_max = s
        .actuator_max()
        .ok_or_else(|| field("actuators.max", &"missing", "needed without a preset"))?;
    let w_min = s.actuators.min;
    Ok(ControlVehicle {
        params: nominal,
        w_min,
        w_max,
    })
}

/// [`Plan::new`]'s controller and its task ([`Plan::law`], [`Plan::task`]), compiled for the
/// nominal vehicle `vehicle`.
fn law_and_task(
    s: &Scenario,
    dt: f64,
    per: u32,
    vehicle: ControlVehicle,
) -> Result<(ControlLaw, Option<TaskPlan>)> {
    let ctx = crate::laws::LawContext {
        dt,
        per,
        h: per as f64 * dt,
        nominal: vehicle,
        model: s.sim.model,
    };
    Ok(match &s.controller {
        // Without [controller]: the PID with default gains holding the initial mean
        // position.
        None => (
            ControlLaw::Pid(crate::laws::pid::PidPlan {
                vehicle,
                gains: Gains::default(),
            }),
            Some(TaskPlan {
                kind: TaskKind::Hover,
                points: vec![core::array::from_fn(|k| s.initial.position[k].center(0.0))],
                switch_step: NEVER,
                radius: 0.2,
                yaw: 0.0,
                trajectory: None,
            }),
        ),
        Some(c) => {
            let cfg = c
                .law()
                .map_err(|(f, reason)| field(&f, &"given", &reason))?;
            let task = task(&c.task, &cfg, dt)?;
            (cfg.compile(&ctx)?, task)
        }
    })
}

/// [`Plan::new`]'s task of the law `cfg` from `[controller.task]`: `None` for a law without a
/// task, an error for a law with one and no section.
fn task(task: &Option<Task>, cfg: &crate::laws::LawConfig, dt: f64) -> Result<Option<TaskPlan>> {
    Ok(match (task, cfg.takes_task()) {
        (Some(t), true) => {
            let (points, switch_step) = match t.kind {
                TaskKind::Hover => (vec![t.position.expect("validated")], NEVER),
                TaskKind::Step => (
                    vec![t.from.expect("validated"), t.to.expect("validated")],
                    step_at(t.at.expect("validated"), dt),
                ),
                TaskKind::Waypoints => (t.points.clone().expect("validated"), NEVER),
                TaskKind::Circle | TaskKind::FigureEight => {
                    (vec![t.centre.expect("validated")], NEVER)
                }
            };
            let trajectory = if t.kind.is_trajectory() {
                Some(Trajectory::new(
                    t.kind,
                    t.centre.expect("validated"),
                    t.radius.expect("validated"),
                    t.period.expect("validated"),
                    dt,
                )?)
            } else {
                None
            };
            if points.len() > MAX_TABLE {
                return Err(field(
                    "controller.task.points",
                    &points.len(),
                    &format!("at most {MAX_TABLE} waypoints"),
                ));
            }
            Some(TaskPlan {
                kind: t.kind,
                points,
                switch_step,
                radius: t.radius_or_default(),
                yaw: t.yaw,
                trajectory,
            })
        }
        (None, true) => {
            return Err(field(
                "controller.task",
                &"missing",
                &format!("required for kind = \"{}\"", cfg.name()),
            ));
        }
        (_, false) => None,
    })
}

/// [`Plan::new`]'s gusts and impulses with control period `h` [s] and physics step `dt` [s].
fn disturbances(s: &Scenario, h: f64, dt: f64) -> Result<(Option<GustPlan>, Option<ImpulsePlan>)> {
    let gust = s.disturbances.gusts.as_ref().map(|g| {
        let a = (-h / g.time_constant).exp();
        GustPlan {
            a,
            root: (1.0 - a * a).sqrt(),
        }
    });
    let impulse = match &s.disturbances.impulses {
        None => None,
        Some(im) => {
            let p = im.rate * h;
            if p > 1.0 {
                return Err(field(
                    "disturbances.impulses.rate",
                    &im.rate,
                    &format!("rate x control period ({h} s) must be <= 1"),
                ));
            }
            let table = |d: &crate::scenario::Dist| {
                core::array::from_fn(|k| d.sample(f64::NAN, k as f64 / IMPULSE_TABLE as f64))
            };
            Some(ImpulsePlan {
                threshold: (p * 4_294_967_296.0).round().min(u32::MAX as f64) as u32,
                steps: step_at(im.duration, dt).max(1),
                force_q: table(&im.force),
                torque_q: table(&im.torque),
            })
        }
    };
    Ok((gust, impulse))
}

/// [`Plan::new`]'s check of the tilt limit against the model's singular attitudes.
fn check_tilt(s: &Scenario) -> Result<()> {
    let o = &s.outcome;
    if let Some(limit) = s.sim.model.description().tilt_limit_below
        && o.max_tilt >= limit
    {
        return Err(field(
            "outcome.max_tilt",
            &o.max_tilt,
            &tilt_limit_reason(limit),
        ));
    }
    Ok(())
}

/// [`Plan::new`]'s trajectory recording of a run of `steps` physics steps, if any.
fn recording(s: &Scenario, steps: u32) -> Result<Option<record::RecordPlan>> {
    Ok(match &s.record {
        Some(r) => Some(record::RecordPlan::new(r, steps)?),
        None => None,
    })
}

/// The seed of episode `episode` of a study seeded `seed`: the seed itself for episode 0, else
/// a SplitMix64 mix of the two, so every episode draws its own vehicles, faults and noise.
pub fn episode_seed(seed: u64, episode: u32) -> u64 {
    if episode == 0 {
        return seed;
    }
    let mut z = seed ^ (episode as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
