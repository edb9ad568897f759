//! The fault-tolerant controller's relaxed hover (src/laws/fault_tolerant.rs,
//! docs/fault_tolerant.md): the equilibrium holds on the f64 reference engine, the shipped
//! scenarios carry the derived yaw drag, and the law flies on every engine.

use crate::common::scenario;
use nalgebra::{SVector, UnitQuaternion, Vector3, Vector4};
use quadbatch::Integrator;
use quadbatch::engine::Engine;
use quadbatch::integrator::reference::step;
use quadbatch::laws::fault_tolerant::{rate_residual, relaxed_hover, yaw_drag};
use quadbatch::model::a::reference::Env;
use quadbatch::model::q::ModelQ;
use quadbatch::params::ParamsA;
use quadbatch::scenario::Scenario;

/// Unit roundoff of f64.
const U: f64 = f64::EPSILON / 2.0;

/// The nominal vehicle and rotor thrust limit [N] of a shipped FTC scenario.
fn vehicle(name: &str) -> (ParamsA, f64) {
    let s = scenario(name);
    let p = s.nominal().unwrap();
    let w = s.actuator_max().unwrap();
    (p, p.c_t * w * w)
}

#[test]
fn scenarios_carry_the_derived_yaw_drag_to_their_printed_digits() {
    for (file, preset) in [
        ("rotor_failure_f450_ftc.toml", "f450"),
        ("rotor_failure_crazyflie2_ftc.toml", "crazyflie2"),
    ] {
        let (p, _) = vehicle(file);
        let d = yaw_drag(&ParamsA::preset(preset).unwrap());
        // Four significant digits in the file: half a unit of the fourth.
        let half_digit = 0.5 * 10f64.powf(d.log10().floor() - 3.0);
        assert!(
            (p.d_omega[2] - d).abs() <= half_digit,
            "{file}: D_omega[2] = {} against the derived {d}",
            p.d_omega[2]
        );
        assert_eq!(
            p.d_omega[..2],
            [0.0, 0.0],
            "{file}: roll and pitch drag stay 0"
        );
    }
}

/// The f64 reference (model Q, RK4, 1 ms), started at the relaxed hover of each shipped FTC
/// scenario's nominal vehicle with rotor 1 stopped, keeps its body rates and its primary axis
/// vertical over 5 s.
///
/// The bound. The equilibrium is a fixed point of the rate equation (SPEC eq. 7) up to the
/// solver's residual torque `r` (computed here); RK4 on a fixed point moves it by
/// `h I^-1 r` per step, plus the rounding of the update (`u |W|` per component) and of the
/// stage derivatives (each a sum of torques of size at most `T` = max(|tau|, |W x I W|,
/// |D W|), cancelling: at most 8 roundings, `8 u T / I_min`, times `h`). The rate
/// perturbation's linearised dynamics about the spin are the nutation mode, a rotation of
/// (p, q) at a constant norm (`I_xx = I_yy`) and the yaw drag's decay of r: nothing grows, so
/// the errors add: `B_w = N (u |W| + h (|I^-1 r| + 8 u T / I_min))`.
/// With the rates exactly `W` constant, RK4's quaternion update is a right multiplication by a
/// quaternion whose vector part is along `W` (a polynomial in the constant `Omega(W)`), which
/// leaves the body axis `n` along `W` where it was: `n` moves only by the rate error (at most
/// `h B_w` per step) and by the rounding of the quaternion update and its normalisation (the
/// 16 products and sums of each component and the norm: 36 `u` of the unit quaternion's
/// rotation, twice that of a vector): `B_n = N (72 u + h B_w)`.
#[test]
fn reference_engine_started_at_the_relaxed_hover_stays_there() {
    for file in [
        "rotor_failure_f450_ftc.toml",
        "rotor_failure_crazyflie2_ftc.toml",
    ] {
        let (p, f_max) = vehicle(file);
        let e = relaxed_hover(&p, 0, f_max).unwrap();
        let up = Vector3::new(0.0, 0.0, -1.0);
        let q0 = UnitQuaternion::rotation_between(&e.n, &up).unwrap();
        let mut x = SVector::<f64, 13>::zeros();
        x[2] = -20.0;
        x[6] = q0.i;
        x[7] = q0.j;
        x[8] = q0.k;
        x[9] = q0.w;
        x.fixed_rows_mut::<3>(10).copy_from(&e.rates);
        let u = Vector4::from(e.speed);
        let (h, n_steps) = (1e-3, 5000usize);
        let r = rate_residual(&p, &e.thrust, &e.rates);
        let i_min = p.ixx.min(p.iyy).min(p.izz);
        let iw = Vector3::new(p.ixx, p.iyy, p.izz).component_mul(&e.rates);
        let t_max = [
            quadbatch::laws::fault_tolerant::thrust_torque(&p, &e.thrust).amax(),
            e.rates.cross(&iw).amax(),
            Vector3::from(p.d_omega).component_mul(&e.rates).amax(),
        ]
        .into_iter()
        .fold(0.0, f64::max);
        let inv_i_r = Vector3::new(r[0] / p.ixx, r[1] / p.iyy, r[2] / p.izz).norm();
        let nf = n_steps as f64;
        let b_w = nf * (U * e.rates.norm() + h * (inv_i_r + 8.0 * U * t_max / i_min));
        let b_n = nf * (72.0 * U + h * b_w);
        let (mut dw, mut dn) = (0.0f64, 0.0f64);
        for _ in 0..n_steps {
            x = step::<13, ModelQ>(Integrator::Rk4, &x, &u, &p, &Env::still(), h);
            let w = Vector3::new(x[10], x[11], x[12]);
            let q =
                UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(x[9], x[6], x[7], x[8]));
            dw = dw.max((w - e.rates).norm());
            dn = dn.max((q * e.n - up).norm());
        }
        println!("{file}: |dW| {dw:.3e} (bound {b_w:.3e}), |dn| {dn:.3e} (bound {b_n:.3e}), {e:?}");
        assert!(dw <= b_w, "{file}: rates moved {dw:e} > {b_w:e}");
        assert!(dn <= b_n, "{file}: axis moved {dn:e} > {b_n:e}");
        // The spin is not trivially constant: the run turned the body many times.
        assert!(e.spin.abs() * h * nf > 2.0 * std::f64::consts::TAU);
    }
}

/// The f450 FTC study's text with `edit` applied, compiled: the error's text on failure.
fn plan_error(edit: impl Fn(String) -> String) -> String {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join("rotor_failure_f450_ftc.toml");
    let text = edit(std::fs::read_to_string(path).unwrap());
    match Scenario::from_toml(&text, "edited") {
        Err(e) => e.to_string(),
        Ok(s) => match quadbatch::mc::Plan::new(&s, Some(8), None) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("the edited scenario compiled:\n{text}"),
        },
    }
}

#[test]
fn bad_fault_tolerant_inputs_are_errors_naming_the_field() {
    let cases: [(&str, &str, &str); 5] = [
        (
            "D_omega = [0.0, 0.0, 0.01322]",
            "D_omega = [0.0, 0.0, 0.0]",
            "D_omega[2]",
        ),
        ("max = 1000.0", "max = 700.0", "actuators.max"),
        (
            "detection_delay = { dist = \"uniform\", min = 0.0, max = 0.2 }",
            "detection_delay = { dist = \"uniform\", min = -0.1, max = 0.2 }",
            "controller.detection_delay",
        ),
        (
            "detection_delay = { dist = \"uniform\", min = 0.0, max = 0.2 }",
            "detection_delay = 0.0\nrelaxed = { max_tilt = 2.0 }",
            "controller.relaxed.max_tilt",
        ),
        ("model = \"q\"", "model = \"b\"", "sim.model"),
    ];
    for (from, to, field) in cases {
        let e = plan_error(|t| {
            assert!(t.contains(from), "{from}");
            t.replace(from, to)
        });
        assert!(e.contains(field), "{to}: {e}");
        assert_eq!(e.lines().count(), 1, "one line: {e}");
    }
}

/// The drawn detection delay is a sensitivity input of the FTC study (the figure of
/// `quadbatch plot`), binned from the drones' own draws, and absent from a law without one.
#[test]
fn detection_delay_is_a_sensitivity_input_of_the_fault_tolerant_study_only() {
    use quadbatch::mc::{Plan, simulate, stats::Accumulators};
    let n = 16;
    for (s, expect) in ftc_and_pid(|t| t) {
        let plan = Plan::new(&s, Some(n), None).unwrap();
        let setups: Vec<_> = (0..n).map(|i| plan.setup(i).unwrap()).collect();
        let out = simulate(&plan, 0..n, &Engine::Cpu, &|_| {}, None).unwrap();
        let acc = Accumulators::new(&plan, &out, &setups);
        let bins = acc
            .sensitivity
            .iter()
            .find(|a| a.parameter == "controller.detection_delay");
        assert_eq!(bins.is_some(), expect, "{}", plan.law.name());
        if let Some(b) = bins {
            assert_eq!((b.lo, b.hi), (0.0, 0.2));
            // Every drone loses rotor 1, so every drone has a delay and is in one bin.
            assert_eq!(b.drones.iter().sum::<u64>(), n);
            for d in &setups {
                let delay = (d.detection_step - d.failure.step) as f64 * plan.dt;
                assert!((0.0..=0.2 + plan.dt).contains(&delay), "{delay}");
            }
        }
    }
}

/// The FTC study's text with `edit` applied, and the same study flown by the PID (no
/// detection): `(scenario, has detection)`.
fn ftc_and_pid(edit: impl Fn(String) -> String) -> [(Scenario, bool); 2] {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join("rotor_failure_f450_ftc.toml");
    let text = edit(std::fs::read_to_string(path).unwrap());
    let pid_text = text
        .replace("kind = \"fault_tolerant\"", "kind = \"pid\"")
        .lines()
        .filter(|l| !l.starts_with("detection_delay"))
        .collect::<Vec<_>>()
        .join("\n");
    [
        (Scenario::from_toml(&text, "ftc").unwrap(), true),
        (Scenario::from_toml(&pid_text, "pid").unwrap(), false),
    ]
}

/// The drawn detection is in the FTC study's files: `outcomes.parquet`'s `detection_delay_s`
/// and `detection_step`, the recorded draws' `detection_step`, each the drone's own draw and
/// null without a failure; a law without detection writes neither column.
#[test]
fn detection_is_a_column_of_the_outcomes_and_recorded_draws_of_the_fault_tolerant_study_only() {
    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, UInt32Type};
    use quadbatch::mc::{self, Plan, output, record};
    let read = |p: &std::path::Path| {
        let f = std::fs::File::open(p).unwrap();
        let r = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
            .unwrap()
            .build()
            .unwrap();
        let b: Vec<_> = r.map(|b| b.unwrap()).collect();
        arrow_select::concat::concat_batches(&b[0].schema(), &b).unwrap()
    };
    let n = 24;
    let cases = ftc_and_pid(|t| {
        // Half the drones lose the rotor, so that both nulls and values are written.
        t.replace("probability = 1.0", "probability = 0.5")
            .replace("duration = 10.0", "duration = 0.5")
            + "\n[record]\nevery = 250\n"
    });
    for (s, expect) in cases {
        let plan = Plan::new(&s, Some(n), None).unwrap();
        assert_eq!(plan.draws_detection(), expect);
        let dir = crate::common::TempDir::new("detection");
        mc::run_to_dir(
            &plan,
            &Engine::Cpu,
            dir.path(),
            &mc::RunOptions {
                range: 0..n,
                overwrite: true,
                ..mc::RunOptions::new(&plan)
            },
        )
        .unwrap();
        let out = read(&dir.path().join(output::OUTCOMES));
        let traj = read(&dir.path().join(record::PARQUET));
        let names = [
            out.column_by_name("detection_delay_s"),
            out.column_by_name("detection_step"),
            traj.column_by_name("detection_step"),
        ];
        if !expect {
            assert!(names.iter().all(Option::is_none), "{}", plan.law.name());
            continue;
        }
        let [Some(delay), Some(step), Some(drawn)] = names else {
            panic!("the FTC study's detection columns");
        };
        let (delay, step) = (
            delay.as_primitive::<Float64Type>(),
            step.as_primitive::<UInt32Type>(),
        );
        let drawn = drawn.as_primitive::<UInt32Type>();
        let (mut with, mut without) = (0, 0);
        for i in 0..n as usize {
            let d = plan.setup(i as u64).unwrap();
            // The trajectories' rows of step 0 come first, one per drone in index order.
            if d.failure.occurs() {
                with += 1;
                assert_eq!(step.value(i), d.detection_step, "drone {i}");
                assert_eq!(drawn.value(i), d.detection_step, "drone {i}");
                let want = (d.detection_step - d.failure.step) as f64 * plan.dt;
                assert_eq!(delay.value(i), want, "drone {i}");
                assert!((0.0..=0.2 + plan.dt).contains(&want), "drone {i}: {want}");
            } else {
                without += 1;
                assert!(
                    delay.is_null(i) && step.is_null(i) && drawn.is_null(i),
                    "drone {i}"
                );
            }
        }
        assert!(
            with > 0 && without > 0,
            "{with} with a failure, {without} without"
        );
        // Only the rows of step 0 carry the draw.
        assert_eq!(drawn.null_count(), traj.num_rows() - with);
    }
}
