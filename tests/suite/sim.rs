//! The stepping API (`quadbatch::sim::Sim`) on every engine: the built-in controller stepped one
//! control period at a time gives a study's outcomes bit for bit; a position action equal to
//! the task's setpoint is the built-in PID; every drone runs on its own clock, so a reset drone
//! flies the same episode whenever it is reset; reruns are bit-identical; caller commands of
//! every kind fly; each drone flies its own action row wherever it sits in the lane groups;
//! bad input is refused naming the field; and `Backend::step` (the plain plan) computes what
//! the study's loop computes for the same drone with nothing else in it.

use crate::common::{engines, lock, scenario, stepper};
use quadbatch::engine::Engine;
use quadbatch::mc::{self, Plan, Status};
use quadbatch::scenario::Scenario;
use quadbatch::sim::{ActionKind, Sim, SimOptions};
use std::path::Path;

fn build(s: &Scenario, drones: u64, acts: ActionKind, engine: &Engine) -> Sim {
    let opts = SimOptions {
        drones: Some(drones),
        actions: acts,
        ..SimOptions::default()
    };
    stepper(s, &opts, engine)
}

/// A short robustness study (gusts, impulses, motor lag, spreads) with rotor failures, so that
/// drones stop at different steps.
fn faulty(seconds: f64) -> Scenario {
    let mut s = scenario("robustness_f450.toml");
    s.sim.duration = seconds;
    let f = scenario("rotor_failure_f450.toml");
    s.faults = f.faults;
    s
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn builtin_stepping_gives_the_study_outcomes_bit_for_bit_on_every_engine() {
    let s = faulty(3.0);
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        let n = 40;
        let plan = Plan::new(&s, Some(n), None).unwrap();
        let study = mc::simulate(&plan, 0..n, &engine, &|_| {}, None).unwrap();
        let mut sim = build(&s, n, ActionKind::Builtin, &engine);
        let periods = plan.steps.div_ceil(plan.per);
        for _ in 0..periods {
            sim.step(&[]).unwrap();
        }
        assert!(
            sim.flying().all(|f| !f),
            "{}: every episode ended",
            engine.name()
        );
        let got = sim.outcomes().unwrap();
        let mut stopped = 0;
        for (a, b) in study.iter().zip(&got) {
            let what = format!("{} drone {}", engine.name(), a.index);
            assert_eq!(a.status, b.status, "{what}");
            assert_eq!(a.event_step, b.event_step, "{what}");
            assert_eq!(bits(&a.state), bits(&b.state), "{what}: final state");
            assert_eq!(a.sum_sq_error.to_bits(), b.sum_sq_error.to_bits(), "{what}");
            assert_eq!(a.max_error.to_bits(), b.max_error.to_bits(), "{what}");
            assert_eq!(a.min_cos_tilt.to_bits(), b.min_cos_tilt.to_bits(), "{what}");
            stopped += usize::from(a.status != Status::Success);
        }
        // The comparison covers drones stopped by events and drones that flew the whole run.
        assert!(
            stopped > 0 && stopped < n as usize,
            "{}: {stopped}",
            engine.name()
        );
        for (i, o) in study.iter().enumerate() {
            let want = match o.status {
                Status::Success => plan.steps,
                _ => o.event_step,
            };
            assert_eq!(sim.steps()[i], want, "{} drone {i}: steps", engine.name());
            assert_eq!(sim.status_of(i), o.status);
            let x: Vec<f32> = o.state.iter().map(|&v| v as f32).collect();
            assert_eq!(
                sim.state_of(i),
                &x[..],
                "{} drone {i}: lent state",
                engine.name()
            );
        }
    }
}

#[test]
fn a_position_action_at_the_task_setpoint_is_the_builtin_pid() {
    // hover_f450 holds (0, 0, -10) (exact in f32, so the f64 reference sees the same setpoint)
    // at yaw 0, with a spread initial state.
    let s = scenario("hover_f450.toml");
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        let n = 24;
        let mut a = build(&s, n, ActionKind::Builtin, &engine);
        let mut b = build(&s, n, ActionKind::Position, &engine);
        let p_ref = match &b.plan().task {
            Some(t) => [t.points[0][0], t.points[0][1], t.points[0][2], t.yaw].map(|v| v as f32),
            None => unreachable!("hover is a pid task"),
        };
        assert_eq!(p_ref.map(|v| v as f64), [0.0, 0.0, -10.0, 0.0]);
        let act: Vec<f32> = (0..n).flat_map(|_| p_ref).collect();
        for _ in 0..500 {
            a.step(&[]).unwrap();
            b.step(&act).unwrap();
        }
        assert_eq!(a.state(), b.state(), "{}", engine.name());
        assert_eq!(a.status_codes(), b.status_codes(), "{}", engine.name());
    }
}

/// Steps `sim` with commands from `f(sim)` for `periods` periods.
fn fly(sim: &mut Sim, periods: usize, f: &dyn Fn(&Sim) -> Vec<f32>) {
    for _ in 0..periods {
        let a = f(sim);
        sim.step(&a).unwrap();
    }
}

#[test]
fn a_reset_drone_flies_the_same_episode_whenever_it_is_reset() {
    let s = faulty(2.0);
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        let n = 16;
        let builtin = |_: &Sim| Vec::new();
        let mut a = build(&s, n, ActionKind::Builtin, &engine);
        let mut b = build(&s, n, ActionKind::Builtin, &engine);
        let mask: Vec<bool> = (0..n).map(|i| i % 3 == 1).collect();
        // a resets at period 10, b at period 37; then both fly past the end of every episode.
        let periods = a.episode_steps().div_ceil(a.steps_per_period()) as usize + 50;
        fly(&mut a, 10, &builtin);
        a.reset(&mask).unwrap();
        fly(&mut a, periods, &builtin);
        fly(&mut b, 37, &builtin);
        b.reset(&mask).unwrap();
        fly(&mut b, periods, &builtin);
        let mut moved = 0;
        for i in (0..n as usize).filter(|&i| mask[i]) {
            assert_eq!(a.episodes()[i], 1);
            assert_eq!(a.state_of(i), b.state_of(i), "{} drone {i}", engine.name());
            assert_eq!(
                a.status_of(i),
                b.status_of(i),
                "{} drone {i}",
                engine.name()
            );
            assert_eq!(a.steps()[i], b.steps()[i], "{} drone {i}", engine.name());
            moved += usize::from(a.steps()[i] > 0);
        }
        assert!(moved > 0);
        // The others were not reset: they ended their first episode as a study would.
        let plan = Plan::new(&s, Some(n), None).unwrap();
        let study = mc::simulate(&plan, 0..n, &engine, &|_| {}, None).unwrap();
        let oa = a.outcomes().unwrap();
        for i in (0..n as usize).filter(|&i| !mask[i]) {
            assert_eq!(a.episodes()[i], 0);
            assert_eq!(
                bits(&oa[i].state),
                bits(&study[i].state),
                "{} drone {i}",
                engine.name()
            );
            assert_eq!(oa[i].event_step, study[i].event_step);
        }
        // Episode 1 draws another vehicle than episode 0.
        let e0 = plan.setup(1).unwrap();
        let e1 = plan.setup_episode(1, 1).unwrap();
        assert_ne!(e0.params, e1.params);
        assert_eq!(plan.setup_episode(1, 1).unwrap(), e1);
    }
}

/// Hover commands of every kind for every drone, from its lent state: thrust of the nominal
/// weight and zero rates, zero velocity at yaw 0, the start position, or the nominal hover
/// speed on every motor.
fn hover_commands(sim: &Sim, kind: ActionKind, start: &[f32]) -> Vec<f32> {
    let (veh, _) = sim.plan().control();
    let p = veh.params;
    let d = sim.state_dim();
    (0..sim.len())
        .flat_map(|i| match kind {
            ActionKind::ThrustRates => [(p.m * p.g) as f32, 0.0, 0.0, 0.0],
            ActionKind::Velocity => [0.0; 4],
            ActionKind::Position => [start[i * d], start[i * d + 1], start[i * d + 2], 0.0],
            ActionKind::Motors => [p.hover_speed() as f32; 4],
            ActionKind::Builtin => unreachable!(),
        })
        .collect()
}

#[test]
fn caller_commands_of_every_kind_fly_the_nominal_vehicle_on_every_engine() {
    // The nominal f450 in still air, no spread: every kind of hover command keeps it up for
    // 2 s. Motor speeds are open loop (the attitude drifts from rounding only), the others close
    // the loop in the built-in rate, attitude or position loops.
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/hover_f450.toml"),
    )
    .unwrap();
    let mut s = Scenario::from_toml(&text, "hover_f450.toml").unwrap();
    s.sim.duration = 2.0;
    s.initial = Default::default();
    s.initial.position = [-0.0, 0.0, -10.0].map(quadbatch::scenario::Dist::fixed);
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        for kind in [
            ActionKind::Motors,
            ActionKind::ThrustRates,
            ActionKind::Velocity,
            ActionKind::Position,
        ] {
            let mut sim = build(&s, 8, kind, &engine);
            let start = sim.state().to_vec();
            let cmd = hover_commands(&sim, kind, &start);
            let periods = (2.0 * sim.periods_per_second()).round() as usize;
            fly(&mut sim, periods, &|_| cmd.clone());
            for i in 0..sim.len() {
                assert_eq!(
                    sim.status_of(i),
                    Status::Success,
                    "{} {}: drone {i}",
                    engine.name(),
                    kind.name()
                );
                // NED altitude within 5 cm of the start after 2 s: a 0.5 % thrust error alone
                // would move it 10 cm in that time (g t^2 / 2 x 0.005).
                let z = sim.state_of(i)[2];
                assert!(
                    (z + 10.0).abs() < 0.05,
                    "{} {}: z {z}",
                    engine.name(),
                    kind.name()
                );
            }
        }
    }
}

#[test]
fn bad_input_is_refused_naming_the_field() {
    let s = scenario("hover_f450.toml");
    let mut sim = build(&s, 4, ActionKind::ThrustRates, &Engine::Cpu);
    let e = sim.step(&[0.0; 15]).unwrap_err().to_string();
    assert!(e.contains("actions") && e.contains("expected 16"), "{e}");
    let mut a = vec![15.0f32; 16];
    a[6] = f32::NAN;
    let e = sim.step(&a).unwrap_err().to_string();
    assert!(
        e.contains("actions[6]") && e.contains("drone 1") && e.contains("pitch rate"),
        "{e}"
    );
    let e = sim.reset(&[true; 3]).unwrap_err().to_string();
    assert!(
        e.contains("mask") && e.contains("expected one per drone (4)"),
        "{e}"
    );
    assert_eq!(sim.periods(), 0, "refused calls change nothing");
    let mut b = build(&s, 4, ActionKind::Builtin, &Engine::Cpu);
    assert!(b.step(&[1.0]).is_err());
    // A batch that cannot fit is refused before anything of its size is allocated.
    let opts = SimOptions {
        drones: Some(u32::MAX as u64),
        backend: quadbatch::backend::EngineChoice::Cpu,
        ..SimOptions::default()
    };
    let e = Sim::new(&s, &opts).unwrap_err().to_string();
    assert!(
        e.contains("does not fit") || e.contains("host memory"),
        "{e}"
    );
    let opts = SimOptions {
        drones: Some(4),
        first_drone: u32::MAX as u64,
        backend: quadbatch::backend::EngineChoice::Cpu,
        ..SimOptions::default()
    };
    let e = Sim::new(&s, &opts).unwrap_err().to_string();
    assert!(e.contains("first_drone"), "{e}");
}

#[test]
fn reruns_are_bit_identical() {
    let s = faulty(1.0);
    let run = || {
        let mut sim = build(&s, 30, ActionKind::Velocity, &Engine::Cpu);
        let mut log = Vec::new();
        for k in 0..300 {
            let a: Vec<f32> = (0..sim.len())
                .flat_map(|i| {
                    let x = sim.state_of(i);
                    [-x[0], -x[1], -10.0 - x[2], 0.0]
                })
                .collect();
            sim.step(&a).unwrap();
            if k % 50 == 49 {
                let m: Vec<bool> = sim.flying().map(|f| !f).collect();
                sim.reset(&m).unwrap();
            }
            log.extend_from_slice(sim.state());
        }
        log.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn a_reseeded_drone_flies_drone_0_of_its_seed_wherever_it_sits() {
    let s = faulty(0.4);
    let seeds = [7u64, 3, 7, 11, 5, 3, 2, 9, 4, 13];
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        let n = seeds.len() as u64;
        let mut batch = build(&s, n, ActionKind::Builtin, &engine);
        fly(&mut batch, 3, &|_| Vec::new());
        batch.reseed(&seeds).unwrap();
        assert!(batch.episodes().iter().all(|&e| e == 0));
        // Past the end of the first episode, then a reset: the second episode too.
        let periods = batch.episode_steps().div_ceil(batch.steps_per_period()) as usize + 2;
        fly(&mut batch, periods, &|_| Vec::new());
        batch.reset(&vec![true; n as usize]).unwrap();
        fly(&mut batch, 5, &|_| Vec::new());
        for (i, &seed) in seeds.iter().enumerate() {
            let opts = SimOptions {
                drones: Some(1),
                seed: Some(seed),
                actions: ActionKind::Builtin,
                ..SimOptions::default()
            };
            let mut one = stepper(&s, &opts, &engine);
            fly(&mut one, periods, &|_| Vec::new());
            one.reset(&[true]).unwrap();
            fly(&mut one, 5, &|_| Vec::new());
            let e = engine.name();
            assert_eq!(batch.state_of(i), one.state_of(0), "{e} drone {i}");
            assert_eq!(batch.status_of(i), one.status_of(0), "{e} drone {i}");
            assert_eq!(batch.steps()[i], one.steps()[0], "{e} drone {i}");
        }
        assert_eq!(batch.state_of(0), batch.state_of(2));
        assert_ne!(batch.state_of(0), batch.state_of(1));
        let e = batch.reseed(&seeds[1..]).unwrap_err().to_string();
        assert!(
            e.contains("seeds") && e.contains("expected one per drone (10)"),
            "{e}"
        );
    }
}

#[test]
fn each_drone_flies_its_own_action_row_wherever_it_sits() {
    // Distinct thrust + rates per drone and period, in a batch of whole lane groups and a
    // tail (on 8 and 16 lanes alike): each drone must fly exactly as alone in a batch of one
    // (the same global index), so a row read from another drone, group or period shows.
    let s = faulty(0.3);
    let n = 2 * quadbatch::backend::CpuBackend::LANES.max(16) + 3;
    // Around the nominal hover thrust (0.468 kg f450: 4.6 N of at most 9.2), far from the
    // motors' limits, where a clamp would hide which row was read.
    let hover = {
        let v = crate::common::plan(&s, 1).nominal;
        (v.params.m * v.params.g) as f32
    };
    let act = move |i: usize, period: usize| -> [f32; 4] {
        let (i, k) = (i as f32, period as f32);
        [
            hover * (0.9 + 0.004 * i + 0.01 * k),
            0.02 * (i - 10.0),
            -0.05 * (k - 3.0),
            0.01 * i,
        ]
    };
    let periods = 12;
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        let mut batch = build(&s, n as u64, ActionKind::ThrustRates, &engine);
        for k in 0..periods {
            let a: Vec<f32> = (0..n).flat_map(|i| act(i, k)).collect();
            batch.step(&a).unwrap();
        }
        for i in 0..n {
            let opts = SimOptions {
                drones: Some(1),
                first_drone: i as u64,
                actions: ActionKind::ThrustRates,
                ..SimOptions::default()
            };
            let mut one = stepper(&s, &opts, &engine);
            for k in 0..periods {
                one.step(&act(i, k)).unwrap();
            }
            let e = engine.name();
            assert_eq!(batch.state_of(i), one.state_of(0), "{e} drone {i}");
            assert_eq!(batch.status_of(i), one.status_of(0), "{e} drone {i}");
            assert_eq!(batch.steps()[i], one.steps()[0], "{e} drone {i}");
        }
        // The commands differ enough to tell the drones apart.
        assert_ne!(batch.state_of(0), batch.state_of(1), "{}", engine.name());
    }
}

#[test]
fn the_plain_plan_is_the_studys_loop_with_nothing_in_it() {
    // `Backend::step` (held inputs, still air, no controller) against the study's own step
    // loop flying the same drone: an open-loop schedule holding the same motor speeds, no lag,
    // no disturbances, no rotor spread, limits out of reach, one control period of 200 steps
    // through the stepping API. Nothing the study adds may change a value: the motors start
    // at the command (lag factor 1 moves them by `1 * 0`), the rotor factors are 1, the wind,
    // gust and impulse 0. So the lean loops of the plain plan compute the study's numbers, on
    // the reference and the CPU engine equal value for value. On the GPU the two are separate
    // pipelines of the kernel (`HELD` on or off), which its compiler may contract into fused
    // multiply-adds differently, so they are held to the tight GPU-vs-CPU bound of
    // `quadbatch validate` (`crosscheck::compare_tight`: the same f32 algorithm).
    use quadbatch::backend::{Backend, CpuBackend, GpuBackend, ReferenceBackend};
    use quadbatch::batch::{Batch, StepConfig};
    use quadbatch::crosscheck::{ACCEL_SCALE, GPU_CPU_RTOL_PER_STEP};
    use quadbatch::params::ParamsA;
    let p = ParamsA::f450();
    let w = p.hover_speed();
    let u = [w * 1.01, w * 0.995, w * 0.99, w * 1.005];
    let x0 = [
        0.0, 0.0, -10.0, 1.0, -0.5, 0.2, 0.1, -0.15, 0.3, 0.5, -0.8, 0.3,
    ];
    let steps = 200u32;
    let text = format!(
        "[sim]\nmodel = \"a\"\nintegrator = \"rk4\"\ndt = 0.001\nduration = 1.0\n\
         control_rate = 5.0\ndrones = 1\nseed = 1\n\n[vehicle]\npreset = \"f450\"\n\n\
         [initial]\nposition = [{:?}, {:?}, {:?}]\nvelocity = [{:?}, {:?}, {:?}]\n\
         attitude = [{:?}, {:?}, {:?}]\nrates = [{:?}, {:?}, {:?}]\n\n\
         [controller]\nkind = \"open_loop\"\nschedule = [{{ t = 0.0, u = [{:?}, {:?}, {:?}, {:?}] }}]\n\n\
         [outcome]\nground_altitude = -1000000.0\nmax_tilt = 1.4\nmax_position_error = 1000000.0\n",
        x0[0],
        x0[1],
        x0[2],
        x0[3],
        x0[4],
        x0[5],
        x0[6],
        x0[7],
        x0[8],
        x0[9],
        x0[10],
        x0[11],
        u[0],
        u[1],
        u[2],
        u[3]
    );
    let s = Scenario::from_toml(&text, "plain as a study").unwrap_or_else(|e| panic!("{e}"));
    let cfg = StepConfig::new(quadbatch::Integrator::Rk4, 1e-3);
    for engine in engines() {
        let _guard = engine.is_gpu().then(lock);
        let opts = SimOptions {
            drones: Some(1),
            actions: ActionKind::Builtin,
            ..SimOptions::default()
        };
        let mut study = stepper(&s, &opts, &engine);
        assert_eq!(study.steps_per_period(), steps);
        study.step(&[]).unwrap();
        assert_eq!(study.status_of(0), Status::Active, "{}", engine.name());
        let e = engine.name();
        let got: Vec<f64> = match engine {
            Engine::Reference => {
                let mut b =
                    Batch::<f64>::uniform(quadbatch::ModelKind::A, 1, &p.to_array(), &x0, &u)
                        .expect("valid drone");
                ReferenceBackend::new()
                    .step(&mut b, &cfg, steps)
                    .expect("step");
                b.state(0)
            }
            _ => {
                let mut b =
                    Batch::<f32>::uniform(quadbatch::ModelKind::A, 1, &p.to_array(), &x0, &u)
                        .expect("valid drone");
                match &engine {
                    Engine::Cpu => CpuBackend::new().step(&mut b, &cfg, steps),
                    _ => GpuBackend::with_context(engine.gpu().expect("context").clone())
                        .step(&mut b, &cfg, steps),
                }
                .expect("step");
                b.state(0)
            }
        };
        let want: Vec<f64> = study.state_of(0).iter().map(|&v| v as f64).collect();
        assert_eq!(got.len(), want.len());
        let moved = (0..12).filter(|&c| got[c] != x0[c] as f32 as f64).count();
        assert_eq!(moved, 12, "{e}: every component moved");
        let theta = [x0[7], got[7], want[7]].map(f64::abs);
        let margin = std::f64::consts::FRAC_PI_2 - theta.into_iter().fold(0.0, f64::max);
        for c in 0..12 {
            match engine {
                // The stepping API's state is f32 on every engine: the reference's f64 rounded.
                Engine::Reference => {
                    assert_eq!(got[c] as f32 as f64, want[c], "{e}: component {c}")
                }
                Engine::Cpu => assert_eq!(got[c], want[c], "{e}: component {c}"),
                _ => {
                    let rtol = GPU_CPU_RTOL_PER_STEP * steps as f64;
                    let scale = got[c].abs().max(want[c].abs()) + (got[c] - x0[c]).abs() / margin;
                    let bound = rtol * (1e-3 * ACCEL_SCALE + scale);
                    let d = (got[c] - want[c]).abs();
                    assert!(
                        d <= bound,
                        "{e}: component {c}: |{} - {}| = {d:e} > {bound:e}",
                        got[c],
                        want[c]
                    );
                }
            }
        }
    }
}
