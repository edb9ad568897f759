//! Bad input gives a typed error that names the field at fault, never a panic.

use quadbatch::{
    Backend, Batch, CpuBackend, Error, Integrator, ModelKind, ParamsA, ParamsB, ReferenceBackend,
    StepConfig,
};

fn hover_a() -> (ParamsA, [f64; 12], [f64; 4]) {
    let p = ParamsA::f450();
    (p, [0.0; 12], [p.hover_speed(); 4])
}

/// Asserts `r` is an `InvalidParameter` error whose text names `field`.
#[track_caller]
fn assert_invalid<T: std::fmt::Debug>(r: quadbatch::Result<T>, field: &str) {
    let e = r.expect_err("invalid input must be rejected");
    let text = e.to_string();
    assert!(
        matches!(e, Error::InvalidParameter { .. }),
        "expected InvalidParameter naming `{field}`, got {e:?}"
    );
    assert!(
        text.contains(&format!("`{field}`")),
        "error text should name `{field}`: {text}"
    );
}

fn a_batch_with(edit: impl Fn(&mut ParamsA)) -> quadbatch::Result<Batch<f64>> {
    let (mut p, x, u) = hover_a();
    edit(&mut p);
    Batch::<f64>::uniform(ModelKind::A, 4, &p.to_array(), &x, &u)
}

#[test]
fn nan_mass_is_rejected() {
    assert_invalid(a_batch_with(|p| p.m = f64::NAN), "params.m");
    // The text also says what the value was.
    let e = a_batch_with(|p| p.m = f64::NAN).expect_err("NaN mass");
    assert!(e.to_string().contains("NaN"), "value shown: {e}");
}

#[test]
fn negative_mass_is_rejected() {
    assert_invalid(a_batch_with(|p| p.m = -0.5), "params.m");
    assert_invalid(a_batch_with(|p| p.m = 0.0), "params.m");
}

#[test]
fn zero_inertia_is_rejected() {
    // A zero principal inertia makes I singular (Euler's equations divide by it).
    assert_invalid(a_batch_with(|p| p.ixx = 0.0), "params.Ixx");
    assert_invalid(a_batch_with(|p| p.iyy = 0.0), "params.Iyy");
    assert_invalid(a_batch_with(|p| p.izz = 0.0), "params.Izz");
    let mut pb = ParamsB::f450();
    pb.izz = 0.0;
    assert_invalid(
        Batch::<f64>::uniform(ModelKind::B, 1, &pb.to_array(), &[0.0; 12], &[1.0; 4]),
        "params.Izz",
    );
}

#[test]
fn negative_coefficients_are_rejected() {
    assert_invalid(a_batch_with(|p| p.c_t = -1e-6), "params.c_T");
    assert_invalid(a_batch_with(|p| p.c_q = -1e-9), "params.c_Q");
    assert_invalid(a_batch_with(|p| p.d_v[1] = -0.1), "params.D_v[1]");
    assert_invalid(
        a_batch_with(|p| p.d_omega[2] = f64::NAN),
        "params.D_omega[2]",
    );
    assert_invalid(a_batch_with(|p| p.l = f64::INFINITY), "params.l");
    let mut pb = ParamsB::crazyflie2();
    pb.k_q = -1.0;
    assert_invalid(pb.validate("params"), "params.k_Q");
    // Model Q shares model A's parameters and their validation.
    let (mut p, _, u) = hover_a();
    p.d_v[1] = -0.1;
    assert_invalid(
        Batch::<f32>::uniform(
            ModelKind::Q,
            1,
            &p.to_array(),
            &quadbatch::model::q::from_model_a(&[0.0; 12]),
            &u,
        ),
        "params.D_v[1]",
    );
}

#[test]
fn per_drone_setters_name_the_drone() {
    let mut b = a_batch_with(|_| {}).expect("valid batch");
    let (mut p, _, _) = hover_a();
    p.d_v[1] = -0.1;
    assert_invalid(b.set_params(3, &p.to_array()), "params[3].D_v[1]");
    let mut x = [0.0; 12];
    x[7] = f64::NAN;
    assert_invalid(b.set_state(1, &x), "state[1][7]");
    assert_invalid(
        b.set_input(2, &[1.0, f64::INFINITY, 1.0, 1.0]),
        "input[2][1]",
    );
    assert_invalid(b.set_state(4, &[0.0; 12]), "drone index");
    // A rejected update leaves the batch as it was.
    assert_eq!(
        b,
        a_batch_with(|_| {}).expect("valid batch"),
        "a failed setter must not modify the batch"
    );
}

#[test]
fn bad_dt_is_rejected_by_validate_and_step() {
    for dt in [0.0, -1e-3, f64::NAN, f64::INFINITY] {
        let cfg = StepConfig::new(Integrator::Rk4, dt);
        assert_invalid(cfg.validate(), "dt");
        let mut b64 = a_batch_with(|_| {}).expect("valid batch");
        let before = b64.clone();
        assert_invalid(ReferenceBackend::new().step(&mut b64, &cfg, 10), "dt");
        assert_eq!(
            b64, before,
            "a rejected step must not modify the batch (dt {dt})"
        );
        let mut b32 = before.convert::<f32>().expect("valid in f32");
        let before32 = b32.clone();
        assert_invalid(CpuBackend::new().step(&mut b32, &cfg, 10), "dt");
        assert_eq!(
            b32, before32,
            "a rejected step must not modify the batch (dt {dt})"
        );
    }
    let mut cfg = StepConfig::new(Integrator::Rk4, 1e-3);
    cfg.pitch_limit = 2.0;
    assert_invalid(cfg.validate(), "pitch_limit");
}

#[test]
fn mismatched_lengths_are_rejected() {
    let (p, x, u) = hover_a();
    let check = |r: quadbatch::Result<Batch<f64>>, field: &str, expected: usize, got: usize| {
        let e = r.expect_err("a length mismatch must be rejected");
        match &e {
            Error::LengthMismatch {
                field: f,
                expected: ex,
                got: g,
            } => {
                assert_eq!(f, field, "field of {e}");
                assert_eq!((*ex, *g), (expected, got), "lengths of {e}");
            }
            other => panic!("expected LengthMismatch for `{field}`, got {other:?}"),
        }
        assert!(e.to_string().contains(field), "text names `{field}`: {e}");
    };
    check(
        Batch::<f64>::uniform(ModelKind::A, 2, &p.to_array()[..13], &x, &u),
        "params",
        14,
        13,
    );
    check(
        Batch::<f64>::uniform(ModelKind::A, 2, &p.to_array(), &x[..11], &u),
        "state",
        12,
        11,
    );
    check(
        Batch::<f64>::uniform(ModelKind::A, 2, &p.to_array(), &x, &u[..3]),
        "input",
        4,
        3,
    );
    // Model Q's state has 13 components: a model-A state is too short.
    check(
        Batch::<f64>::uniform(ModelKind::Q, 2, &p.to_array(), &x, &u),
        "state",
        13,
        12,
    );
    check(
        Batch::<f64>::uniform(ModelKind::B, 2, &p.to_array(), &x, &u),
        "params",
        8,
        14,
    );
}

#[test]
fn mass_that_rounds_to_zero_in_f32_is_rejected() {
    let (mut p, x, u) = hover_a();
    p.m = 1e-50; // positive in f64, 0 in f32
    let params = p.to_array();
    let b64 = Batch::<f64>::uniform(ModelKind::A, 3, &params, &x, &u)
        .expect("a 1e-50 kg mass is valid in f64");
    assert_invalid(
        Batch::<f32>::uniform(ModelKind::A, 3, &params, &x, &u),
        "params.m",
    );
    assert_invalid(b64.convert::<f32>(), "params[0].m");
}

#[test]
fn unknown_names_are_rejected() {
    assert_invalid(ParamsA::preset("tello"), "preset");
    assert_invalid(ParamsB::preset(""), "preset");
    let e = ParamsA::preset("tello").expect_err("unknown preset");
    assert!(
        e.to_string().contains("crazyflie2") && e.to_string().contains("f450"),
        "the error lists the known presets: {e}"
    );
    assert_invalid("x".parse::<ModelKind>(), "model");
    assert_invalid("rk5".parse::<Integrator>(), "integrator");
}

#[test]
fn missing_golden_folder_is_an_io_error_naming_it() {
    let dir = std::env::temp_dir().join("quadbatch-suite-surely-missing-folder");
    let e = quadbatch::validate::validate_dir(&dir, &mut [])
        .expect_err("a missing folder must be an error");
    assert!(matches!(e, Error::Io { .. }), "expected Io, got {e:?}");
    assert!(
        e.to_string().contains(&dir.display().to_string()),
        "the error names the folder: {e}"
    );
}

#[test]
fn dt_that_vanishes_or_overflows_in_f32_is_rejected_by_f32_backends() {
    let (p, x, u) = hover_a();
    let mut b = Batch::<f32>::uniform(ModelKind::A, 3, &p.to_array(), &x, &u).expect("valid");
    let before = b.clone();
    for dt in [1e-50, 1e39] {
        let cfg = StepConfig::new(Integrator::Rk4, dt);
        // Valid in f64, so the reference accepts it...
        assert!(cfg.validate().is_ok(), "dt {dt} is a valid f64 step");
        // ...but f32 would step by 0 or by infinity.
        assert_invalid(CpuBackend::new().step(&mut b, &cfg, 1), "dt");
    }
    assert_eq!(b, before, "a rejected step leaves the batch unchanged");
}

#[test]
fn step_count_beyond_u32_is_rejected() {
    let (p, x, u) = hover_a();
    let mut b = Batch::<f64>::uniform(ModelKind::A, 1, &p.to_array(), &x, &u).expect("valid");
    // Event steps are u32 on every backend (WGSL included): the total must stay below 2^32.
    b.advance_step_count(u32::MAX as u64 - 1);
    let cfg = StepConfig::new(Integrator::Euler, 1e-3);
    assert_invalid(ReferenceBackend::new().step(&mut b, &cfg, 2), "steps");
    let mut b32 = b.convert::<f32>().expect("f32");
    assert_invalid(CpuBackend::new().step(&mut b32, &cfg, 2), "steps");
}

#[test]
fn malformed_golden_file_is_a_json_error_not_a_panic() {
    let dir = crate::common::TempDir::new("malformed_golden");
    let mut v = crate::common::read_json(&crate::common::golden_file("derivatives_model_a.json"));
    // Drop one component of one case's xdot.
    v["cases"][0]["xdot"].as_array_mut().expect("xdot").pop();
    let path = dir.path().join("short.json");
    crate::common::write_json(&path, &v);
    let err = quadbatch::validate::check_file(&path, &mut ReferenceBackend::new())
        .expect_err("a short xdot must be rejected");
    assert!(
        matches!(err, Error::Json { .. }),
        "typed Json error, got {err:?}"
    );
    assert!(err.to_string().contains("xdot"), "names the field: {err}");
}

#[test]
fn long_values_are_cut_to_one_readable_line() {
    let huge = "y".repeat(1 << 20);
    let e = ParamsA::preset(&huge)
        .expect_err("no such preset")
        .to_string();
    assert!(
        e.len() < quadbatch::error::MAX_VALUE_CHARS + 200,
        "cut: {} chars",
        e.len()
    );
    assert!(
        e.contains(&format!("... ({} chars)", huge.len())),
        "ellipsis and length: {e}"
    );
    // A value with line breaks stays on one line.
    let e = ParamsA::preset("a\nb")
        .expect_err("no such preset")
        .to_string();
    assert!(!e.contains('\n') && e.contains("a\\nb"), "escaped: {e}");
    // Short values are shown whole, without an ellipsis.
    let short = "z".repeat(quadbatch::error::MAX_VALUE_CHARS);
    assert_eq!(quadbatch::error::clip(&short), short, "at the limit: whole");
    // Quoted segments of a parser message are cut one by one; the rest stays.
    let msg = format!("unknown variant `{huge}`, expected `a` or `b`");
    let cut = quadbatch::error::clip_quoted(&msg);
    assert!(
        cut.starts_with("unknown variant `yyy") && cut.ends_with("`, expected `a` or `b`"),
        "{cut}"
    );
}

#[test]
fn commands_that_open_vulkan_print_nothing_about_wayland() {
    // Mesa's device-selection layer asks libwayland for a display, which prints this line
    // when XDG_RUNTIME_DIR is unset (a headless machine, CI, a batch job).
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_quadbatch"))
        .arg("info")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("NODEVICE_SELECT")
        .output()
        .expect("run quadbatch info");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "info failed: {stderr}");
    assert!(!stderr.contains("XDG_RUNTIME_DIR"), "stderr: {stderr}");
    if !stdout.contains("backend Vulkan") {
        crate::common::skip("no Vulkan adapter: the layer that printed the line never loads");
    }
}
