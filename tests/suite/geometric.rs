//! The geometric SE(3) controller (`kind = "geometric"`, `quadbatch::laws::geometric`) and the
//! trajectory tasks (`circle`, `figure_eight`) on every engine: hover converges from an offset,
//! the shipped circle is tracked within the error the linearised loop predicts, the
//! trajectory's setpoints are the twins of the reference's, and bad keys name their field.
//! The drone-by-drone agreement of the engines within the derived closed-loop bounds is in
//! `closed_loop.rs` (its geometric cases).
//!
//! GPU cases run on whatever adapter wgpu finds (lavapipe in CI) and print one line and return
//! without one, unless QUADBATCH_REQUIRE_GPU=1.

use crate::common::{engines, lock, plan, scenario, sim, stepper};
use quadbatch::ModelKind;
use quadbatch::laws::ControlLaw;
use quadbatch::mc::{Plan, Status, Trajectory};
use quadbatch::scenario::{Scenario, TaskKind};
use std::path::Path;

/// Position in NED of a final state of `model` (model B is Z up).
fn ned(model: ModelKind, x: &[f64]) -> [f64; 3] {
    match model {
        ModelKind::B => [x[0], -x[1], -x[2]],
        _ => [x[0], x[1], x[2]],
    }
}

const MODELS: [ModelKind; 3] = [ModelKind::Q, ModelKind::A, ModelKind::B];

/// The hover scenario of `preset` flown by the geometric controller from an offset of
/// (0.3, -0.2, -0.25) m, 0.3 rad of yaw and body rates of 0.2 rad/s.
fn geometric_hover(preset: &str, model: ModelKind) -> Scenario {
    let text = format!(
        r#"
[sim]
model = "{model}"
integrator = "rk4"
dt = 0.001
duration = 10.0
control_rate = 500.0
drones = 2
seed = 1

[vehicle]
preset = "{preset}"

[initial]
position = [0.3, -0.2, -10.25]
attitude = [0.0, 0.0, 0.3]
rates = [0.2, -0.2, 0.2]

[controller]
kind = "geometric"
task = {{ type = "hover", position = [0.0, 0.0, -10.0] }}

[outcome]
ground_altitude = 0.0
max_tilt = 1.2
max_position_error = 5.0
"#,
        model = model.name()
    );
    Scenario::from_toml(&text, "geometric hover").unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn geometric_hover_converges_from_an_offset_on_every_engine_model_and_preset() {
    // The offset's largest term, k_x,z e_z = 15 x 0.25 = 3.75 m/s^2 downward, stays below g
    // (the law's domain, F . e3 > 0). Linearised, the error decays at least as fast as the
    // slowest pole of e'' + k_v e' + k_x e = 0: horizontal -k_v/2 = -2/s (complex pair),
    // vertical (9 - sqrt(81 - 60)) / 2 = 2.2/s; after 10 s the offset of 0.43 m is below
    // 0.43 (1 + 2.55 x 10) e^-20 = 2e-8 m. The f32 engines stop short of that: a position
    // near 10 m moves only if |v dt| exceeds half its ulp (2^-20 m), so a velocity below
    // ulp / (2 dt) = 4.8e-4 m/s leaves it in place, and the law balances it with a position
    // error of (k_v / k_x) v: a dead band of at most max(k_v / k_x) ulp / (2 dt) = 2.9e-4 m per
    // axis. The bound: the linear decay plus the dead band on each of the three axes.
    let offset = (0.3f64 * 0.3 + 0.2 * 0.2 + 0.25 * 0.25).sqrt();
    let ulp10 = (2.0f64).powi(-20);
    for preset in ["crazyflie2", "f450"] {
        for model in MODELS {
            let p = plan(&geometric_hover(preset, model), 2);
            let ControlLaw::Geometric(g) = &p.law else {
                panic!("the law flown");
            };
            let ratio = (0..3).map(|k| g.k_v[k] / g.k_x[k]).fold(0.0, f64::max);
            let t = p.steps as f64 * p.dt;
            let bound = offset * (1.0 + 2.55 * t) * (-2.0 * t).exp()
                + 3f64.sqrt() * ratio * ulp10 / (2.0 * p.dt);
            for engine in engines() {
                for o in sim(&p, &engine) {
                    let name = format!("{preset}, model {model}, on {}", engine.name());
                    assert_eq!(o.status, Status::Success, "{name}: {o:?}");
                    let x = ned(model, &o.state);
                    let e = (x[0] * x[0] + x[1] * x[1] + (x[2] + 10.0) * (x[2] + 10.0)).sqrt();
                    assert!(e < bound, "{name}: final error {e} m > {bound} m");
                    // The offset is seen: a test that cannot see it could not fail.
                    assert!(
                        o.max_error >= 0.99 * offset,
                        "{name}: max error {} m",
                        o.max_error
                    );
                    println!(
                        "geometric hover {name}: rms {:.4e} m, max {:.4e} m, final {e:.3e} m",
                        o.rms_error(),
                        o.max_error
                    );
                }
            }
        }
    }
}

/// The steady tracking error of a horizontal circle of radius `r` [m] at `w` [rad/s] by the
/// geometric controller with horizontal gains `k_x`, `k_v` and attitude gains `k_r`, `k_w`
/// on a vehicle of linear drag `d/m` [1/s] (docs/scenario.md, "Tracking error on a circle"):
/// two unmodelled accelerations along the path rotate with the setpoint,
/// * drag, `(d/m) r w` against the motion;
/// * the attitude's lag: with `W_d = 0` the loop settles at `e_R = -(k_W / k_R) W`, so the
///   thrust axis, tilted `th` and precessing at `w`, trails by `(k_W / k_R) w sin th`, and the
///   specific thrust `sqrt(g^2 + a^2)` tipped by it gives `a w k_W / k_R = r w^3 k_W / k_R`
///   along the motion.
///
/// The position error answers `e'' + k_v e' + k_x e = d(t)` at `w`: amplitude
/// `|d| / |k_x - w^2 + i k_v w|`.
fn predicted_circle_error(r: f64, w: f64, drag: f64, k: (f64, f64, f64, f64)) -> f64 {
    let (k_x, k_v, k_r, k_w) = k;
    let d = drag * r * w - r * w.powi(3) * k_w / k_r;
    d.abs() / ((k_x - w * w).powi(2) + (k_v * w).powi(2)).sqrt()
}

#[test]
fn the_shipped_circle_is_tracked_within_the_predicted_error_on_every_engine() {
    let s = scenario("circle_crazyflie2.toml");
    let p = plan(&s, 2);
    let ControlLaw::Geometric(g) = &p.law else {
        panic!("the circle is flown by the geometric controller");
    };
    let tr = p
        .task
        .as_ref()
        .and_then(|t| t.trajectory)
        .expect("a circle");
    assert_eq!(tr.kind, TaskKind::Circle);
    let w = tr.speed / tr.radius;
    let pa = p.nominal.params;
    let steady = predicted_circle_error(
        tr.radius,
        w,
        pa.d_v[0] / pa.m,
        (g.k_x[0], g.k_v[0], g.k_r, g.k_w),
    );
    // What the linear prediction leaves out, each bounded:
    // * the setpoint held over each control period trails the path by up to |v| h (3.1 mm);
    // * second-order terms of the tilt (the vertical coupling the projection F . R e3 restores,
    //   sin th against th): relative th^2 (6 %);
    // * the start: the run begins on the path at its speed, attitude level while the path
    //   already turns, a transient that dies within the loops' slowest time constant
    //   (1 / (k_v / 2) = 0.5 s); it adds at most max_error^2 (1 s / T) to the mean square.
    let hold = tr.speed * p.h;
    let th2 = (tr.accel / pa.g).atan().powi(2);
    let duration = p.steps as f64 * p.dt;
    let (end, _, _) = tr.reference(p.steps);
    for engine in engines() {
        for o in sim(&p, &engine) {
            let name = format!("circle on {}", engine.name());
            assert_eq!(o.status, Status::Success, "{name}: {o:?}");
            let x = &o.state;
            let fin = (0..3).map(|k| (x[k] - end[k]).powi(2)).sum::<f64>().sqrt();
            println!(
                "{name}: rms {:.4e} m, max {:.4e} m, final {fin:.4e} m (predicted steady {steady:.4e} m, hold {hold:.2e} m)",
                o.rms_error(),
                o.max_error
            );
            // The final error is the steady error, against the path's own setpoint.
            assert!(
                (fin - steady).abs() <= th2 * steady + hold,
                "{name}: final {fin} m against {steady} m"
            );
            let hi =
                ((steady * (1.0 + th2) + hold).powi(2) + o.max_error.powi(2) / duration).sqrt();
            let lo = steady * (1.0 - th2) - hold;
            assert!(
                (lo..=hi).contains(&o.rms_error()),
                "{name}: rms {} m outside [{lo}, {hi}]",
                o.rms_error()
            );
        }
    }
}

/// The reference's trajectory is the path it claims: positions on the circle (or lemniscate),
/// velocities and accelerations its derivatives (central differences over one step, error
/// `O(dt^2)` of the third derivative), a lap in `period` within the phase's rounding, and the
/// f32 twin within f32 rounding of it at any time (the phase is an exact integer, so the
/// twin's error does not grow with the clock).
#[test]
fn trajectory_setpoints_are_the_path_its_derivatives_and_their_f32_twin() {
    let dt = 0.001;
    for kind in [TaskKind::Circle, TaskKind::FigureEight] {
        let tr = Trajectory::new(kind, [1.0, -2.0, -10.0], 1.5, 4.0, dt).expect("a path");
        let w = 2.0 * core::f64::consts::PI / 4.0;
        assert!(
            (tr.speed / tr.radius - w).abs() < 1e-6 * w,
            "{kind:?}: rate"
        );
        // One lap: 4000 steps return the phase to within the 2^-32-turn rounding per step.
        let (p0, _, _) = tr.reference(0);
        let (p1, _, _) = tr.reference(4000);
        let d: f64 = (0..3).map(|k| (p1[k] - p0[k]).powi(2)).sum::<f64>().sqrt();
        assert!(d < 1e-5, "{kind:?}: a lap returns: {d} m");
        for s in [1u32, 777, 123_456, 3_000_000_000] {
            let (pm, _, _) = tr.reference(s - 1);
            let (p, v, a) = tr.reference(s);
            let (pp, _, _) = tr.reference(s + 1);
            // Central differences: error r w^3 dt^2 / 6 (velocity), r w^4 dt^2 / 12
            // (acceleration), times the lemniscate's factor 8 of its second harmonic.
            let (j, q) = (tr.radius * w.powi(3), tr.radius * w.powi(4));
            for k in 0..3 {
                let v_fd = (pp[k] - pm[k]) / (2.0 * dt);
                let a_fd = (pp[k] - 2.0 * p[k] + pm[k]) / (dt * dt);
                assert!(
                    (v_fd - v[k]).abs() <= 8.0 * j * dt * dt / 6.0 + 1e-12 / dt,
                    "{kind:?} step {s}: v[{k}] {} vs {v_fd}",
                    v[k]
                );
                // The second difference of positions of magnitude 10 m loses 10 u64 / dt^2.
                assert!(
                    (a_fd - a[k]).abs()
                        <= 16.0 * q * dt * dt / 12.0 + 4.0 * 11.0 * f64::EPSILON / (dt * dt),
                    "{kind:?} step {s}: a[{k}] {} vs {a_fd}",
                    a[k]
                );
            }
            if kind == TaskKind::Circle {
                let rr = ((p[0] - 1.0).powi(2) + (p[1] + 2.0).powi(2)).sqrt();
                assert!((rr - 1.5).abs() < 1e-12, "on the circle: {rr}");
            }
            // The f32 twin: the angle rounds to 2^-24 of pi, the products to a few u of
            // their magnitudes (<= 12 m, 2.4 m/s, 3.8 m/s^2 here).
            let (pt, vt, at) = tr.twin(tr.phase(s) as f32);
            let u = f32::EPSILON as f64 / 2.0;
            for k in 0..3 {
                let th_err = 4.0 * u * core::f64::consts::PI;
                assert!((pt[k] as f64 - p[k]).abs() <= 8.0 * u * 12.0 + 2.0 * tr.radius * th_err);
                assert!(
                    (vt[k] as f64 - v[k]).abs()
                        <= 8.0 * u * 3.0 * tr.speed + 2.0 * tr.speed * th_err
                );
                assert!(
                    (at[k] as f64 - a[k]).abs()
                        <= 8.0 * u * 4.0 * tr.accel + 4.0 * tr.accel * th_err
                );
            }
        }
    }
}

/// Parses a scenario of the hover preset with `controller` as its `[controller]` table and
/// compiles it: the error text.
fn error_of(controller: &str) -> String {
    let text = format!(
        "[sim]\nduration = 1.0\ndrones = 2\n[vehicle]\npreset = \"f450\"\n[controller]\n{controller}\n"
    );
    match Scenario::from_toml(&text, "geo.toml").and_then(|s| Plan::new(&s, None, None)) {
        Ok(_) => panic!("`{controller}` must be rejected"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_geometric_keys_and_trajectory_tasks_name_their_field() {
    let hover = "task = { type = \"hover\", position = [0.0, 0.0, -1.0] }";
    let circle =
        |keys: &str| format!("kind = \"geometric\"\ntask = {{ type = \"circle\", {keys} }}");
    let cases = [
        (
            format!("kind = \"geometric\"\n{hover}\ngains = {{ k_x = [6.5, -1.0, 15.0] }}"),
            "controller.gains.k_x[1]",
        ),
        (
            format!("kind = \"geometric\"\n{hover}\ngains = {{ k_v = [4.0, 4.0] }}"),
            "controller.gains.k_v",
        ),
        (
            format!("kind = \"geometric\"\n{hover}\ngains = {{ k_R = nan }}"),
            "controller.gains.k_R",
        ),
        (
            format!("kind = \"geometric\"\n{hover}\ngains = {{ k_W = 0.0 }}"),
            "controller.gains.k_W",
        ),
        (
            format!("kind = \"geometric\"\n{hover}\ngains = {{ k_r = 1.0 }}"),
            "controller.gains.k_r",
        ),
        (
            format!("kind = \"geometric\"\n{hover}\nschedule = []"),
            "controller.schedule",
        ),
        ("kind = \"geometric\"".to_string(), "controller.task"),
        (
            circle("radius = 1.0, period = 4.0"),
            "controller.task.centre",
        ),
        (
            circle("centre = [0.0, 0.0, -1.0], period = 4.0"),
            "controller.task.radius",
        ),
        (
            circle("centre = [0.0, 0.0, -1.0], radius = 1.0"),
            "controller.task.period",
        ),
        (
            circle("centre = [0.0, 0.0, -1.0], radius = -1.0, period = 4.0"),
            "controller.task.radius",
        ),
        (
            circle("centre = [0.0, 0.0, -1.0], radius = 1.0, period = 0.0"),
            "controller.task.period",
        ),
        (
            circle("centre = [0.0, 0.0, -1.0], radius = 1.0, period = 0.002"),
            "controller.task.period",
        ),
        (
            circle("centre = [0.0, inf, -1.0], radius = 1.0, period = 4.0"),
            "controller.task.centre[1]",
        ),
        (
            circle("centre = [0.0, 0.0], radius = 1.0, period = 4.0"),
            "controller.task.centre",
        ),
        (
            circle("centre = [0.0, 0.0, -1.0], radius = 1.0, period = 4.0, position = [0.0, 0.0, -1.0]"),
            "controller.task.position",
        ),
        (
            "kind = \"pid\"\ntask = { type = \"hover\", position = [0.0, 0.0, -1.0], period = 4.0 }"
                .to_string(),
            "controller.task.period",
        ),
        (
            "kind = \"pid\"\ntask = { type = \"figure_eight\", centre = [0.0, 0.0, -1.0], radius = 1.0, period = 4.0, at = 1.0 }"
                .to_string(),
            "controller.task.at",
        ),
    ];
    for (controller, field) in cases {
        let e = error_of(&controller);
        assert!(e.contains(field), "`{controller}` should name {field}: {e}");
        assert!(!e.contains('\n'), "one line: {e}");
    }
    // The keys of each type, and the PID on a trajectory, are accepted.
    for controller in [
        circle("centre = [0.0, 0.0, -1.0], radius = 1.0, period = 4.0, yaw = 0.5"),
        "kind = \"pid\"\ntask = { type = \"figure_eight\", centre = [0.0, 0.0, -1.0], radius = 1.0, period = 4.0 }".to_string(),
        format!("kind = \"geometric\"\n{hover}\ngains = {{ k_x = [1.0, 2.0, 3.0], k_v = [1.0, 1.0, 1.0], k_R = 100.0, k_W = 20.0 }}"),
    ] {
        let text = format!(
            "[sim]\nduration = 1.0\ndrones = 2\n[vehicle]\npreset = \"f450\"\n[controller]\n{controller}\n"
        );
        let s = Scenario::from_toml(&text, "geo.toml").unwrap_or_else(|e| panic!("{e}"));
        Plan::new(&s, None, None).unwrap_or_else(|e| panic!("{controller}: {e}"));
    }
    // A vehicle whose motors cannot lift it has no default attitude gains: the limit is named.
    let text = "[sim]\nduration = 1.0\ndrones = 2\n[vehicle]\npreset = \"f450\"\n[actuators]\nmax = 300.0\n[controller]\nkind = \"geometric\"\ntask = { type = \"hover\", position = [0.0, 0.0, -1.0] }\n";
    let e = Scenario::from_toml(text, "geo.toml")
        .and_then(|s| Plan::new(&s, None, None))
        .expect_err("300 rad/s does not lift an f450")
        .to_string();
    assert!(e.contains("actuators.max"), "{e}");
}

/// The shipped circle's text with its task line replaced by `task` and the drone started at
/// rest at the centre (each edit checked, so that a changed file fails here).
fn circle_with_task(task: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/circle_crazyflie2.toml");
    let mut text = std::fs::read_to_string(&path).expect("the shipped circle");
    for (from, to) in [
        (
            "task = { type = \"circle\", centre = [0.0, 0.0, -10.0], radius = 1.0, period = 4.0 }",
            task,
        ),
        (
            "position = [1.0, 0.0, -10.0]",
            "position = [0.0, 0.0, -10.0]",
        ),
        (
            "velocity = [0.0, 1.5707963267948966, 0.0]",
            "velocity = [0.0, 0.0, 0.0]",
        ),
    ] {
        assert!(
            text.contains(from),
            "circle_crazyflie2.toml has no `{from}`"
        );
        text = text.replace(from, to);
    }
    text
}

/// The figure-eight, started at rest at its centre (the path leaves at `r w` = 0.785 m/s, so
/// the drone starts behind it), flies on every engine and model within the scenario's 0.5 m
/// position-error limit (a `Success` status: the check runs every step).
#[test]
fn figure_eight_flies_on_every_engine_and_model() {
    let text = circle_with_task(
        "task = { type = \"figure_eight\", centre = [0.0, 0.0, -10.0], radius = 1.0, period = 8.0 }",
    )
    .replace("duration = 10.0", "duration = 4.0");
    for model in MODELS {
        let mut s = Scenario::from_toml(&text, "eight").unwrap_or_else(|e| panic!("{e}"));
        s.sim.model = model;
        let tr = Plan::new(&s, Some(1), None)
            .expect("plan")
            .task
            .and_then(|t| t.trajectory)
            .expect("a path");
        assert_eq!(tr.kind, TaskKind::FigureEight, "the task replaced");
        let p = plan(&s, 2);
        for engine in engines() {
            for o in sim(&p, &engine) {
                let name = format!("figure-eight, model {model}, on {}", engine.name());
                assert_eq!(o.status, Status::Success, "{name}: {o:?}");
                // The start behind the path is seen.
                assert!(o.max_error > 1e-3, "{name}: {}", o.max_error);
                println!(
                    "{name}: rms {:.4e} m, max {:.4e} m",
                    o.rms_error(),
                    o.max_error
                );
            }
        }
    }
}

/// A waypoint square (0.5 m legs, acceptance radius 0.1 m) flown by the geometric controller on
/// every engine and model: every drone succeeds and ends at the last waypoint, which becomes
/// its setpoint only after the three before it were reached in order. Each leg starts as a
/// 0.5 m step of the setpoint (k_x 0.5 = 3.25 m/s^2, a tilt of 18 degrees), inside the law's
/// domain. "At the last waypoint": within 1 cm, a tenth of the acceptance radius (the last leg,
/// begun within the first 6 s, has decayed at >= 2/s for 4 s to below 0.5 (1 + 2.55 x 4) e^-8
/// = 2 mm, plus the f32 engines' dead band of 0.5 mm, see the hover test).
#[test]
fn geometric_waypoints_are_visited_in_order_on_every_engine_and_model() {
    let last = [0.0, 0.0, -10.0];
    let text = circle_with_task(
        "task = { type = \"waypoints\", points = [[0.5, 0.0, -10.0], [0.5, 0.5, -10.0], [0.0, 0.5, -10.0], [0.0, 0.0, -10.0]], radius = 0.1 }",
    )
        // The first setpoint is 0.5 m away by construction.
        .replace("max_position_error = 0.5", "max_position_error = 2.0");
    for model in MODELS {
        let mut s = Scenario::from_toml(&text, "square").unwrap_or_else(|e| panic!("{e}"));
        s.sim.model = model;
        let p = plan(&s, 2);
        assert_eq!(p.task.as_ref().map(|t| t.kind), Some(TaskKind::Waypoints));
        for engine in engines() {
            for o in sim(&p, &engine) {
                let name = format!("square, model {model}, on {}", engine.name());
                assert_eq!(o.status, Status::Success, "{name}: {o:?}");
                let x = ned(model, &o.state);
                let e = (0..3).map(|k| (x[k] - last[k]).powi(2)).sum::<f64>().sqrt();
                assert!(e < 0.01, "{name}: ends {e} m from the last waypoint");
                // The first leg is seen.
                assert!(o.max_error >= 0.5, "{name}: max error {}", o.max_error);
                println!(
                    "{name}: rms {:.4e} m, max {:.4e} m, final {e:.3e} m",
                    o.rms_error(),
                    o.max_error
                );
            }
        }
    }
}

/// The trajectory runs on each drone's own clock: a drone of the stepping API reset after 10
/// or after 37 control periods flies its new episode of the shipped circle as the same drone of the
/// study flies it, bit for bit, on every engine (a task read from the global clock would start
/// the reset drone elsewhere on the circle; the scenario draws nothing at random, so episode 1
/// is episode 0).
#[test]
fn a_reset_drone_flies_the_circle_from_its_own_start_on_every_engine() {
    use quadbatch::sim::{ActionKind, SimOptions};
    let mut s = scenario("circle_crazyflie2.toml");
    s.sim.duration = 1.0;
    let n = 3u64;
    let plan = plan(&s, n);
    for engine in engines() {
        let study = sim(&plan, &engine);
        let _guard = engine.is_gpu().then(lock);
        for first in [10usize, 37] {
            let opts = SimOptions {
                drones: Some(n),
                actions: ActionKind::Builtin,
                ..SimOptions::default()
            };
            let mut sim = stepper(&s, &opts, &engine);
            for _ in 0..first {
                sim.step(&[]).unwrap();
            }
            sim.reset(&[false, true, false]).unwrap();
            let periods = sim.episode_steps().div_ceil(sim.steps_per_period()) as usize;
            for _ in 0..periods {
                sim.step(&[]).unwrap();
            }
            let out = sim.outcomes().unwrap();
            let name = format!("{} reset after {first} periods", engine.name());
            assert_eq!(sim.episodes()[1], 1, "{name}");
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&out[1].state),
                bits(&study[1].state),
                "{name}: final state"
            );
            assert_eq!(
                out[1].max_error.to_bits(),
                study[1].max_error.to_bits(),
                "{name}: max error"
            );
        }
    }
}
