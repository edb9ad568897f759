//! Scenario files: every shipped file parses; errors name the key or field path; per-drone
//! draws are deterministic, depend only on (seed, drone), and follow their distributions.

use quadbatch::Error;
use quadbatch::scenario::{Dist, Scenario};
use std::path::PathBuf;

fn shipped() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

const MINIMAL: &str = r#"
[sim]
duration = 1.0
drones = 10
[vehicle]
preset = "f450"
"#;

/// Parses MINIMAL with `extra` appended and returns the error text.
fn error_of(extra: &str) -> String {
    let text = format!("{MINIMAL}\n{extra}");
    match Scenario::from_toml(&text, "test.toml") {
        Ok(_) => panic!("scenario with `{extra}` must be rejected"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn every_shipped_scenario_parses_and_validates() {
    let files = shipped();
    let names: Vec<String> = files
        .iter()
        .map(|p| p.file_stem().expect("name").to_string_lossy().into_owned())
        .collect();
    for want in ["hover", "robustness", "rotor_failure"] {
        for v in ["f450", "crazyflie2"] {
            let n = format!("{want}_{v}");
            assert!(names.contains(&n), "scenarios/{n}.toml is missing");
        }
    }
    for f in files {
        let s = Scenario::load(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        // And `run` accepts it.
        quadbatch::mc::Plan::new(&s, None, None).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    }
}

#[test]
fn minimal_scenario_takes_documented_defaults() {
    let s = Scenario::from_toml(MINIMAL, "test.toml").expect("minimal parses");
    assert_eq!(s.sim.model, quadbatch::ModelKind::Q, "default model");
    assert_eq!(
        s.sim.integrator,
        quadbatch::Integrator::Rk4,
        "default integrator"
    );
    assert_eq!(s.sim.dt, 1e-3, "default dt");
    assert_eq!(s.sim.control_rate, 500.0, "default control rate");
    assert_eq!(
        s.actuator_max(),
        quadbatch::params::preset_max_speed("f450"),
        "motor limit from the preset"
    );
}

#[test]
fn unknown_keys_are_errors_naming_the_key_and_its_path() {
    let e = error_of("mas = 0.5");
    // `mas` lands in [vehicle], the last table opened.
    assert!(e.contains("mas") && e.contains("vehicle"), "{e}");
    let e = error_of("[outcome]\nmax_tilit = 1.0");
    assert!(e.contains("max_tilit") && e.contains("outcome"), "{e}");
    let e = error_of("[vehicle.m]\ndist = \"uniform\"\nmin = 0.4\nmax = 0.5\nmean = 0.45");
    assert!(e.contains("mean") && e.contains("vehicle.m"), "{e}");
}

#[test]
fn bad_values_name_their_field() {
    let cases = [
        (
            "[initial]\nposition = [{ dist = \"uniform\", min = 1.0, max = -1.0 }, 0.0, 0.0]",
            "initial.position[0].max",
        ),
        (
            "[actuators]\nmotor_time_constant = -0.01",
            "actuators.motor_time_constant",
        ),
        (
            "[faults]\nrotor_failure = { rotor = 1, time = 2.0, probability = 1.5 }",
            "faults.rotor_failure.probability",
        ),
        (
            "[faults]\nrotor_failure = { rotor = 5, time = 2.0 }",
            "faults.rotor_failure.rotor",
        ),
        (
            "[disturbances]\ngusts = { intensity = 1.0, time_constant = 0.0 }",
            "disturbances.gusts.time_constant",
        ),
        ("[record]\nevery = 10\nzstd_level = 23", "record.zstd_level"),
        ("[record]\nevery = 10\nzstd_level = 0", "record.zstd_level"),
        (
            "[record]\nevery = 10\ncompression = \"lz4\"\nzstd_level = 3",
            "record.zstd_level",
        ),
    ];
    for (extra, field) in cases {
        let e = error_of(extra);
        assert!(e.contains(field), "`{extra}` should name {field}: {e}");
    }
    // A vehicle spread that can reach a non-physical mass is refused up front.
    let text = MINIMAL.replace(
        "preset = \"f450\"",
        "preset = \"f450\"\nm = { dist = \"uniform\", min = -0.1, max = 0.5 }",
    );
    let e = Scenario::from_toml(&text, "t")
        .expect_err("negative mass reachable")
        .to_string();
    assert!(e.contains(".m"), "{e}");
    // An inverted range in the vehicle names the field.
    let text = MINIMAL.replace(
        "preset = \"f450\"",
        "preset = \"f450\"\nm = { dist = \"uniform\", min = 0.6, max = 0.4 }",
    );
    let e = Scenario::from_toml(&text, "t")
        .expect_err("inverted")
        .to_string();
    assert!(e.contains("vehicle.m.max"), "{e}");
    // A control rate that does not divide the physics rate.
    let text = MINIMAL.replace("drones = 10", "drones = 10\ncontrol_rate = 300.0");
    let e = Scenario::from_toml(&text, "t")
        .expect_err("300 Hz at 1 kHz")
        .to_string();
    assert!(e.contains("sim.control_rate"), "{e}");
    // Paths survive inside the controller table.
    let pid =
        "[controller]\nkind = \"pid\"\ntask = { type = \"hover\", position = [0.0, 0.0, -1.0] }\n";
    let e = error_of(&format!("{pid}gains = {{ rate_pp = 1.0 }}"));
    assert!(e.contains("controller.gains.rate_pp"), "{e}");
    let e = error_of(
        "[controller]\nkind = \"pid\"\ntask = { type = \"hover\", position = [0.0, \"x\", -1.0] }",
    );
    assert!(e.contains("controller.task.position"), "{e}");
    let e = error_of("[controller]\nkind = \"pid\"\ntask = { type = \"hover\" }");
    assert!(
        e.contains("controller.task.position"),
        "missing hover position: {e}"
    );
    let e = error_of(
        "[controller]\nkind = \"pid\"\ntask = { type = \"hover\", position = [0.0, 0.0, -1.0], yaw = 100.0 }",
    );
    assert!(e.contains("controller.task.yaw"), "{e}");
    // The actuator floor must stay below the preset's ceiling (880 rad/s for the F450).
    let e = error_of("[actuators]\nmin = 1000.0");
    assert!(e.contains("actuators.min"), "{e}");
    // Validation errors carry the file name like parse errors do.
    assert!(e.contains("test.toml"), "{e}");
    // Syntax errors are errors too, never panics.
    assert!(
        matches!(Scenario::from_toml("[sim", "t"), Err(Error::Json { .. })),
        "syntax error"
    );
}

#[test]
fn draws_depend_only_on_seed_and_drone() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenarios/robustness_f450.toml");
    let s = Scenario::load(&path).expect("robustness");
    let a = s.sample_vehicle(7, 12345).expect("vehicle");
    let b = s.sample_vehicle(7, 12345).expect("vehicle");
    assert_eq!(a, b, "same seed and drone: same vehicle");
    assert_ne!(
        a,
        s.sample_vehicle(8, 12345).expect("vehicle"),
        "another seed differs"
    );
    assert_ne!(
        a,
        s.sample_vehicle(7, 12346).expect("vehicle"),
        "another drone differs"
    );
    assert_eq!(
        s.sample_initial(7, 5),
        s.sample_initial(7, 5),
        "initial state deterministic"
    );
    let nominal = quadbatch::ParamsA::f450();
    for i in 0..2000 {
        let p = s.sample_vehicle(7, i).expect("vehicle");
        assert!(
            (p.m / nominal.m - 1.0).abs() <= 0.2,
            "mass within the +-20 % spread"
        );
        let x = s.sample_initial(7, i);
        assert!((-11.0..=-9.0).contains(&x[2]), "z within its uniform range");
        assert!((-2.0..=2.0).contains(&x[3]), "vx within its truncation");
    }
}

#[test]
fn distributions_have_their_moments() {
    // Mean of n draws on an evenly spaced grid of u: within the grid's discretisation of the
    // exact mean (the inverse-CDF transforms are monotone, so the grid mean converges as 1/n).
    let n = 4096;
    let grid = |d: &Dist| {
        (0..n)
            .map(|k| d.sample(1.0, (k as f64 + 0.5) / n as f64))
            .sum::<f64>()
            / n as f64
    };
    let u = Dist::Uniform { min: 2.0, max: 4.0 };
    assert!((grid(&u) - 3.0).abs() < 1e-9, "uniform mean");
    let tn = Dist::TruncatedNormal {
        mean: 1.0,
        std: 0.5,
        min: 1.0,
        max: 10.0,
    };
    // Half-normal above the mean: mean + std * sqrt(2/pi).
    let want = 1.0 + 0.5 * (2.0 / std::f64::consts::PI).sqrt();
    assert!(
        (grid(&tn) - want).abs() < 1e-3,
        "truncated normal mean {} vs {want}",
        grid(&tn)
    );
    let ln = Dist::LogNormal {
        median: 2.0,
        sigma: 0.25,
    };
    let want = 2.0 * (0.25f64 * 0.25 / 2.0).exp();
    assert!(
        (grid(&ln) - want).abs() < 1e-3 * want,
        "lognormal mean {} vs {want}",
        grid(&ln)
    );
    let r = Dist::Relative { spread: 0.2 };
    assert!(
        (grid(&r) - 1.0).abs() < 1e-9,
        "relative mean is the nominal"
    );
    for k in 0..n {
        let x = tn.sample(0.0, k as f64 / n as f64);
        assert!(
            (1.0..=10.0).contains(&x),
            "truncated normal inside its window: {x}"
        );
    }
}
