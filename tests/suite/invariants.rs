//! Physical invariants: equilibria, closed-form free fall, conservation laws, the equivalence
//! of the three models, and the per-drone status machinery (pitch guard, non-finite).

use crate::common::{Lcg, bits_equal, golden_file, max_diff, subset};
use nalgebra::{Matrix3, SVector, Vector3, Vector4};
use quadbatch::model::{a, b, q};
use quadbatch::oracle::{self, GoldenFile, InputSegment};
use quadbatch::{
    Backend, Batch, CpuBackend, Integrator, ModelKind, ParamsA, ParamsB, ReferenceBackend, Status,
    StepConfig,
};

/// f32 unit roundoff, 2^-24.
const U32: f64 = 5.960_464_477_539_063e-8;

fn rk4(dt: f64) -> StepConfig {
    StepConfig::new(Integrator::Rk4, dt)
}

/// One drone on the reference backend: `steps` steps of `cfg` from `x0` with input `u`.
fn run_ref(
    model: ModelKind,
    params: &[f64],
    x0: &[f64],
    u: &[f64],
    cfg: &StepConfig,
    steps: u32,
) -> Vec<f64> {
    let mut batch = Batch::<f64>::uniform(model, 1, params, x0, u).expect("valid drone");
    ReferenceBackend::new()
        .step(&mut batch, cfg, steps)
        .expect("valid step");
    assert_eq!(batch.status(0), Status::Active, "drone left Active");
    batch.state(0)
}

/// Runs piecewise-constant `inputs` (oracle segments) on the reference backend.
fn run_segments_ref(
    model: ModelKind,
    params: &[f64],
    x0: &[f64],
    inputs: &[InputSegment],
    cfg: &StepConfig,
    n_steps: u64,
) -> Vec<f64> {
    assert_eq!(inputs[0].start_step, 0, "first segment starts at step 0");
    let mut batch = Batch::<f64>::uniform(model, 1, params, x0, &inputs[0].u).expect("valid drone");
    let mut be = ReferenceBackend::new();
    for (k, seg) in inputs.iter().enumerate() {
        let end = inputs
            .get(k + 1)
            .map_or(n_steps, |s| s.start_step)
            .min(n_steps);
        if end > seg.start_step {
            batch.set_input(0, &seg.u).expect("finite input");
            be.step(&mut batch, cfg, (end - seg.start_step) as u32)
                .expect("valid step");
        }
    }
    assert_eq!(batch.steps(), n_steps, "segments cover the horizon");
    assert_eq!(batch.status(0), Status::Active, "drone left Active");
    batch.state(0)
}

fn presets() -> [(&'static str, ParamsA); 2] {
    [
        ("crazyflie2", ParamsA::crazyflie2()),
        ("f450", ParamsA::f450()),
    ]
}

fn no_drag(mut p: ParamsA) -> ParamsA {
    p.d_v = [0.0; 3];
    p.d_omega = [0.0; 3];
    p
}

/// Hover states and inputs for the three models: position off the origin and a yaw of 0.7 rad
/// (hover holds for any yaw, SPEC 1.5); z = 0 so that f32 position increments are resolved.
fn hover_case(model: ModelKind, pa: &ParamsA) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let xa = [1.5, -2.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.7, 0.0, 0.0, 0.0];
    match model {
        ModelKind::A => (
            pa.to_array().to_vec(),
            xa.to_vec(),
            vec![pa.hover_speed(); 4],
        ),
        ModelKind::Q => (
            pa.to_array().to_vec(),
            q::from_model_a(&xa).to_vec(),
            vec![pa.hover_speed(); 4],
        ),
        ModelKind::B => {
            let pb = pa.to_b();
            let xb = [1.5, 2.25, 0.0, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
            (
                pb.to_array().to_vec(),
                xb.to_vec(),
                vec![pb.hover_thrust(); 4],
            )
        }
    }
}

/// Index of the vertical velocity in the state.
fn vz_index(model: ModelKind) -> usize {
    match model {
        ModelKind::A | ModelKind::Q => 5,
        ModelKind::B => 8,
    }
}

const ALL_MODELS: [ModelKind; 3] = [ModelKind::A, ModelKind::B, ModelKind::Q];

#[test]
fn hover_stays_put_on_reference() {
    // In f64 the hover residual g - 4 c_T w_h^2 / m is a few ulps of g (~1e-15 m/s^2), and
    // every torque is exactly 0 (equal rotors), so over t = 2 s the drift is ~g eps t^2 ~ 1e-14;
    // the spec's absolute bound for closed-form cases, 1e-9 (SPEC 7.4), is far above that.
    let cfg = rk4(1e-3);
    for (name, pa) in presets() {
        for model in ALL_MODELS {
            let (p, x0, u) = hover_case(model, &pa);
            let x = run_ref(model, &p, &x0, &u, &cfg, 2000);
            let d = max_diff(&x, &x0);
            assert!(
                d <= quadbatch::validate::ANALYTIC_ABS,
                "{name} model {model}: hover drifted by {d:e} in 2 s (bound 1e-9)"
            );
        }
    }
}

#[test]
fn hover_stays_put_on_cpu_f32() {
    // f32 hover residual a_r = g - c_T (w^2 + w^2 + w^2 + w^2) / m. With every input rounded to
    // f32 (relative error u = 2^-24 each: w counts twice, c_T, m, g once) and the f32 operations
    // (w*w, *c_T, the 2f + f sum, 3f + f, /m: at most 4.75 u relative to F_l), the residual is
    // at most (5 + 4.75) u g = 9.75 u g. g - a is exact (Sterbenz), so a_r is an integer
    // multiple of ulp(g) = 2^-20 m/s^2, |a_r| <= 9.75 * 9.81 / 16 ulp(g) < 6 ulp(g). (SPEC 7.3
    // measured 1 ulp for both presets with numpy.)
    //
    // Everything else in the derivative is an exact zero (v = omega = 0, sin(0) = 0 exactly,
    // equal rotors cancel exactly), so only vz and z move: vz(t) = a_r t and z(t) = a_r t^2 / 2
    // (minus a drag term that only shrinks |vz|). With n = 2000 f32 additions the accumulated
    // relative rounding is at most 2 n u; a rounded position update moves z by at most twice
    // its increment, hence |dz| <= |a_r| t^2 (1 + 1/n)(1 + 2 n u) and
    // |dvz| <= |a_r| t (1 + 2 n u). Model Q's quaternion has zero derivative and is only
    // renormalised: the f32-rounded unit quaternion has | |q| - 1 | <= 2u, so the first
    // renormalisation moves each component by at most | n - 1 | + u <= 3u; a unit quaternion
    // is then (measured) a fixed point of the f32 renormalisation. Bound 4u: any step-by-step
    // drift of the normalisation would exceed it within a few of the 2000 steps.
    let ulp_g = 2f64.powi(-20);
    let n = 2000u32;
    let t = n as f64 * 1e-3;
    let slack = 1.0 + 2.0 * n as f64 * U32;
    let cfg = rk4(1e-3);
    for (name, pa) in presets() {
        for model in ALL_MODELS {
            let (p, x0, u) = hover_case(model, &pa);
            // One SIMD group and one scalar tail drone.
            let n_drones = CpuBackend::LANES + 1;
            let mut batch = Batch::<f32>::uniform(model, n_drones, &p, &x0, &u).expect("valid");
            let x0_32 = batch.state(0);
            let d = CpuBackend::new().derivatives(&batch).expect("derivatives");
            let vz = vz_index(model);
            let a_r = d[vz * n_drones];
            println!(
                "{name} model {model}: f32 hover residual {a_r:e} m/s^2 = {} ulp(g)",
                a_r / ulp_g
            );
            assert!(
                a_r.abs() <= 6.0 * ulp_g,
                "{name} model {model}: f32 hover residual {a_r:e} exceeds 6 ulp(g)"
            );
            CpuBackend::new().step(&mut batch, &cfg, n).expect("step");
            let z = 2; // z (A, Q) or Z (B)
            for i in 0..n_drones {
                let x = batch.state(i);
                assert_eq!(batch.status(i), Status::Active, "{name} {model} drone {i}");
                for (k, (&xk, &x0k)) in x.iter().zip(&x0_32).enumerate() {
                    let bound = if k == z {
                        a_r.abs() * t * t * (1.0 + 1.0 / n as f64) * slack
                    } else if k == vz {
                        a_r.abs() * t * slack
                    } else if model == ModelKind::Q && (6..10).contains(&k) {
                        4.0 * U32
                    } else {
                        0.0
                    };
                    let dk = crate::common::diff(xk, x0k);
                    assert!(
                        dk <= bound,
                        "{name} model {model} drone {i}: state[{k}] moved by {dk:e} > {bound:e}"
                    );
                }
            }
        }
    }
}

#[test]
fn free_fall_is_a_parabola() {
    // Zero input, zero drag: the translational acceleration is exactly g (down), so the
    // position is quadratic in t and RK4 integrates it exactly; only f64 rounding remains
    // (~2000 steps x 1e-15 m), far below the analytic bound 1e-9 m (SPEC 7.4). A tumbling
    // attitude must not leak into the translation.
    let cfg = rk4(1e-3);
    let steps = 2000u32;
    let t = steps as f64 * 1e-3;
    let pa = no_drag(ParamsA::f450());
    let g = pa.g;
    let xa = [
        1.0, -2.0, -30.0, 0.5, -0.25, -1.0, 0.3, -0.2, 0.4, 2.0, -1.5, 3.0,
    ];
    let expect_a = [
        xa[0] + xa[3] * t,
        xa[1] + xa[4] * t,
        xa[2] + xa[5] * t + 0.5 * g * t * t,
        xa[3],
        xa[4],
        xa[5] + g * t,
    ];
    let u0 = [0.0; 4];
    let x = run_ref(ModelKind::A, &pa.to_array(), &xa, &u0, &cfg, steps);
    let d = max_diff(&x[..6], &expect_a);
    assert!(d <= 1e-9, "model A free fall off the parabola by {d:e}");

    let xq = q::from_model_a(&xa);
    let x = run_ref(ModelKind::Q, &pa.to_array(), &xq, &u0, &cfg, steps);
    let d = max_diff(&x[..6], &expect_a);
    assert!(d <= 1e-9, "model Q free fall off the parabola by {d:e}");

    // Model B: Z up, Z(t) = Z0 + Zd0 t - g t^2 / 2.
    let pb = pa.to_b();
    // The same tumble as A's (mapped by SPEC 2.5), so that |theta| stays clear of the guard.
    let xb = a_to_b_state(&xa);
    let x = run_ref(ModelKind::B, &pb.to_array(), &xb, &u0, &cfg, steps);
    let want = [
        xb[0] + xb[6] * t,
        xb[1] + xb[7] * t,
        xb[2] + xb[8] * t - 0.5 * g * t * t,
    ];
    let wantv = [xb[6], xb[7], xb[8] - g * t];
    let d = max_diff(&x[..3], &want).max(max_diff(&x[6..9], &wantv));
    assert!(d <= 1e-9, "model B free fall off the parabola by {d:e}");
}

/// Energy and angular momentum of a state of `model`.
fn invariants(model: ModelKind, x: &[f64], pa: &ParamsA) -> (f64, Vector3<f64>) {
    match model {
        ModelKind::A => {
            let s = SVector::<f64, 12>::from_column_slice(x);
            (
                a::reference::energy(&s, pa),
                a::reference::angular_momentum(&s, pa),
            )
        }
        ModelKind::B => {
            let s = SVector::<f64, 12>::from_column_slice(x);
            let pb = pa.to_b();
            (
                b::reference::energy(&s, &pb),
                b::reference::angular_momentum(&s, &pb),
            )
        }
        ModelKind::Q => {
            let s = SVector::<f64, 13>::from_column_slice(x);
            (
                q::reference::energy(&s, pa),
                q::reference::angular_momentum(&s, pa),
            )
        }
    }
}

/// Rotational kinetic energy `w.I w / 2` from body rates.
fn rot_energy(w: &Vector3<f64>, pa: &ParamsA) -> f64 {
    0.5 * (pa.ixx * w[0] * w[0] + pa.iyy * w[1] * w[1] + pa.izz * w[2] * w[2])
}

/// T = diag(1, -1, -1), the map between B's (Z up, FLU) and A's (z down, FRD) frames.
fn t_map(v: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v[0], -v[1], -v[2])
}

/// SPEC 2.5: model B state -> model A state.
fn b_to_a_state(xb: &[f64]) -> [f64; 12] {
    let w = b::reference::euler_rate_matrix(xb[4], xb[5]);
    let omega_a = t_map(w * Vector3::new(xb[9], xb[10], xb[11]));
    [
        xb[0], -xb[1], -xb[2], xb[6], -xb[7], -xb[8], xb[5], -xb[4], -xb[3], omega_a[0],
        omega_a[1], omega_a[2],
    ]
}

/// SPEC 2.5 inverted: model A state -> model B state (Euler rates through W^-1).
fn a_to_b_state(xa: &[f64]) -> [f64; 12] {
    let (phi, theta, psi) = (xa[6], -xa[7], -xa[8]);
    let w = b::reference::euler_rate_matrix(theta, phi);
    let omega_b = t_map(Vector3::new(xa[9], xa[10], xa[11]));
    let qa_dot = w.try_inverse().expect("W is invertible off cos(theta) = 0") * omega_b;
    [
        xa[0], -xa[1], -xa[2], psi, theta, phi, xa[3], -xa[4], -xa[5], qa_dot[0], qa_dot[1],
        qa_dot[2],
    ]
}

#[test]
fn energy_and_momentum_conserved_while_tumbling() {
    // Zero input, zero drag. Energy drift is measured relative to the initial rotational
    // kinetic energy E_rot, the part RK4 does not integrate exactly (the translational part is
    // a parabola, exact up to rounding, and starts at 0 with v = 0, z = 0): stricter than
    // relative to |E|. Momentum drift is relative to |L(0)|.
    //
    // Bounds from RK4 truncation: SPEC 1.5 measures RK4 at dt = 1 ms over 5 s of tumbling free
    // fall at 1.6e-12 (energy) and 7.8e-9 (momentum). The global RK4 error grows like
    // (|w| dt)^4 |w| t; here |w| = 4.4 rad/s over t = 2 s. The bounds 1e-9 and 1e-6 keep more
    // than 100x over the spec's figures for the different rates, inertia and attitude path
    // (the momentum depends on the Euler angles, integrated through tan and 1/cos(theta); the
    // test asserts |theta| < 1.2 throughout), and stay orders of magnitude below the O(1)
    // effect of a formula error (a wrong gyroscopic sign changes E and L by O(1) within a
    // second). Measured: energy ~6e-11, dominated by f64 rounding of the free-fall position
    // and velocity updates (the same for A, B and Q); momentum ~1e-11.
    let steps_per_check = 10u32;
    let checks = 200u32;
    let cfg = rk4(1e-3);
    let base = no_drag(ParamsA::f450());
    let mut asym = base;
    asym.iyy *= 1.5; // Ixx < Iyy < Izz: all gyroscopic terms nonzero.
    let xa0 = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2, -0.3, 0.5, 1.5, -1.0, 4.0];
    for (vehicle, pa) in [("f450", base), ("f450 asymmetric", asym)] {
        for model in ALL_MODELS {
            let (params, x0): (Vec<f64>, Vec<f64>) = match model {
                ModelKind::A => (pa.to_array().to_vec(), xa0.to_vec()),
                ModelKind::B => (pa.to_b().to_array().to_vec(), a_to_b_state(&xa0).to_vec()),
                ModelKind::Q => (pa.to_array().to_vec(), q::from_model_a(&xa0).to_vec()),
            };
            let (e0, l0) = invariants(model, &x0, &pa);
            let er = rot_energy(&Vector3::new(xa0[9], xa0[10], xa0[11]), &pa);
            let mut batch =
                Batch::<f64>::uniform(model, 1, &params, &x0, &[0.0; 4]).expect("valid drone");
            let mut be = ReferenceBackend::new();
            let (mut de, mut dl, mut th) = (0.0f64, 0.0f64, 0.0f64);
            for _ in 0..checks {
                be.step(&mut batch, &cfg, steps_per_check).expect("step");
                let x = batch.state(0);
                let (e, l) = invariants(model, &x, &pa);
                de = de.max(crate::common::diff(e, e0) / er);
                dl = dl.max(max_diff(l.as_slice(), l0.as_slice()) / l0.norm());
                let theta = match model {
                    ModelKind::A => x[7],
                    ModelKind::B => x[4],
                    ModelKind::Q => q::to_model_a(&x)[7],
                };
                th = th.max(theta.abs());
            }
            println!(
                "{vehicle} model {model}: relative energy drift {de:e}, momentum drift {dl:e}, \
                 max |theta| {th:.3}"
            );
            assert_eq!(
                batch.status(0),
                Status::Active,
                "{vehicle} {model} left Active"
            );
            assert!(
                th < 1.2,
                "{vehicle} model {model}: |theta| reached {th}, too close to pi/2"
            );
            assert!(
                de <= 1e-9,
                "{vehicle} model {model}: relative energy drift {de:e} > 1e-9"
            );
            assert!(
                dl <= 1e-6,
                "{vehicle} model {model}: relative momentum drift {dl:e} > 1e-6"
            );
        }
    }
}

/// `dW/dt` of `W(theta, phi)` (B's Euler-rate matrix), differentiated entry by entry.
fn euler_rate_matrix_dot(theta: f64, phi: f64, thd: f64, phid: f64) -> Matrix3<f64> {
    let (sth, cth) = theta.sin_cos();
    let (sph, cph) = phi.sin_cos();
    Matrix3::new(
        -cth * thd,
        0.0,
        0.0,
        -sth * thd * sph + cth * cph * phid,
        -sph * phid,
        0.0,
        -sth * thd * cph - cth * sph * phid,
        -cph * phid,
        0.0,
    )
}

/// `max |a - b| / max|b|` over a block (NaN fails).
fn rel_block(a: &[f64], b: &[f64]) -> f64 {
    let scale = b.iter().fold(f64::MIN_POSITIVE, |m, v| m.max(v.abs()));
    max_diff(a, b) / scale
}

#[test]
fn models_a_and_b_agree_on_equivalent_wrenches() {
    // SPEC 2.5: with D = 0, model A fed the wrench (F_S, T tau_B) reproduces model B's
    // accelerations mapped by T (checks: max relative difference 5.4e-13 over 2000 cases with
    // rates up to 30 rad/s). The bound 1e-12 is that figure rounded up; both sides are f64
    // evaluations of O(1)-conditioned formulas (|theta| <= 1.2 keeps 1/cos(theta) <= 2.8).
    let mut rng = Lcg::new(2025);
    let mut worst = [0.0f64; 4];
    for case in 0..400 {
        let pa = no_drag(if case % 2 == 0 {
            ParamsA::crazyflie2()
        } else {
            ParamsA::f450()
        });
        let pb = pa.to_b();
        let xb = [
            rng.sym(10.0),
            rng.sym(10.0),
            rng.sym(10.0),
            rng.sym(std::f64::consts::PI),
            rng.sym(1.2),
            rng.sym(1.2),
            rng.sym(5.0),
            rng.sym(5.0),
            rng.sym(5.0),
            rng.sym(3.0),
            rng.sym(3.0),
            rng.sym(3.0),
        ];
        let fh = pb.hover_thrust();
        let ub = Vector4::from_fn(|_, _| fh * (1.0 + rng.sym(0.2)));
        // A's wrench must be (F_S, T tau_B). With s_i = c_T w_i^2 and k = c_Q / c_T:
        //   s1 + s2 + s3 + s4 = F, l (s2 - s4) = tau_phi, l (s1 - s3) = tau_theta,
        //   k (s1 - s2 + s3 - s4) = tau_psi.
        let f = ub.sum();
        let tau_a = t_map(b::reference::body_torque(&ub, &pb));
        let k = pa.c_q / pa.c_t;
        let (odd, even) = ((f + tau_a[2] / k) / 2.0, (f - tau_a[2] / k) / 2.0);
        let s = [
            (odd + tau_a[1] / pa.l) / 2.0,
            (even + tau_a[0] / pa.l) / 2.0,
            (odd - tau_a[1] / pa.l) / 2.0,
            (even - tau_a[0] / pa.l) / 2.0,
        ];
        assert!(
            s.iter().all(|&si| si >= 0.0),
            "case {case}: B thrusts {ub:?} need negative A rotor thrusts {s:?}"
        );
        let ua = Vector4::from_fn(|i, _| (s[i] / pa.c_t).sqrt());
        // The wrench A sees, through its own rotor model.
        let (fa, ta) = a::reference::rotor_forces(&ua, &pa);
        let tau_seen = a::reference::body_torque(&fa, &ta, &pa);
        // The test's own wrench algebra: about ten f64 roundings (u = 1.1e-16) of terms of
        // size F, so <= ~1e-15 relative; 1e-14 leaves 10x.
        let wrench_err = (fa.sum() - f).abs() / f + (tau_seen - tau_a).amax() / (pa.l * f);
        assert!(
            wrench_err <= 1e-14,
            "case {case}: A's wrench differs from B's mapped wrench by {wrench_err:e}"
        );

        let xa = SVector::<f64, 12>::from_column_slice(&b_to_a_state(&xb));
        let da = a::reference::derivative(&xa, &ua, &pa, &a::reference::Env::still());
        let db = b::reference::derivative(
            &SVector::<f64, 12>::from_column_slice(&xb),
            &ub,
            &pb,
            &a::reference::Env::still(),
        );
        // Position rates: v_A = T rdot_B. Velocity rates: v_dot_A = T r_ddot_B.
        let want_v = t_map(Vector3::new(xb[6], xb[7], xb[8]));
        let want_acc = t_map(Vector3::new(db[6], db[7], db[8]));
        // Angle rates: (phi, theta, psi)_A = (phi, -theta, -psi)_B.
        let want_eta = [xb[11], -xb[10], -xb[9]];
        // Body-rate rates: omega_A = T W qa_dot, so omega_dot_A = T (W qa_ddot + Wdot qa_dot).
        let w = b::reference::euler_rate_matrix(xb[4], xb[5]);
        let wd = euler_rate_matrix_dot(xb[4], xb[5], xb[10], xb[11]);
        let qa_dot = Vector3::new(xb[9], xb[10], xb[11]);
        let qa_ddot = Vector3::new(db[9], db[10], db[11]);
        let want_wdot = t_map(w * qa_ddot + wd * qa_dot);
        let errs = [
            rel_block(&da.as_slice()[0..3], want_v.as_slice()),
            rel_block(&da.as_slice()[3..6], want_acc.as_slice()),
            rel_block(&da.as_slice()[6..9], &want_eta),
            rel_block(&da.as_slice()[9..12], want_wdot.as_slice()),
        ];
        for (wk, e) in worst.iter_mut().zip(errs) {
            *wk = wk.max(e);
        }
        assert!(
            errs.iter().all(|&e| e <= 1e-12),
            "case {case}: A vs mapped B, relative block errors {errs:?} > 1e-12\n \
             x_B = {xb:?}\n u_B = {ub:?}"
        );
    }
    println!("A vs mapped B, worst relative block errors (xi, v, eta, omega): {worst:?}");
}

#[test]
fn model_b_newton_euler_matches_lagrangian_on_golden_cases() {
    // SPEC 7.4 row 2: an f64 Lagrangian solve of model B is within 1e-13 + 1e-16 / margin^2
    // (scaled metric) of the exact derivative; the Newton-Euler route (the implementation) is
    // within 1e-13. Restricted to margin >= 0.1, where the solve is well conditioned.
    let path = golden_file("derivatives_model_b.json");
    let Some(GoldenFile::Derivatives { model, cases }) =
        oracle::load(&path).expect("golden B derivatives parse")
    else {
        panic!("{}: not a derivative file", path.display());
    };
    assert_eq!(model, ModelKind::B, "{}: model", path.display());
    let mut n = 0;
    let mut worst = 0.0f64;
    for c in &cases {
        let margin = c.aux["pitch_margin"]
            .as_f64()
            .unwrap_or_else(|| panic!("case {}: aux.pitch_margin", c.id));
        if margin < 0.1 {
            continue;
        }
        let p = ParamsB::from_array(
            &oracle::params_from_json(ModelKind::B, &c.params, &path, &c.id).expect("params"),
        );
        let x = SVector::<f64, 12>::from_column_slice(&c.x);
        let u = Vector4::from_column_slice(&c.u);
        let ne = b::reference::derivative(&x, &u, &p, &b::reference::Env::still());
        let lag = b::reference::derivative_lagrangian(&x, &u, &p)
            .unwrap_or_else(|| panic!("case {}: M_rot singular at margin {margin}", c.id));
        let e = quadbatch::validate::scaled(ne.as_slice(), lag.as_slice(), &c.error_scale);
        let bound = 1e-13 + 1e-16 / (margin * margin);
        assert!(
            e <= bound,
            "case {}: Newton-Euler vs Lagrangian scaled {e:e} > {bound:e} (margin {margin})",
            c.id
        );
        worst = worst.max(e);
        n += 1;
    }
    assert!(n > 0, "no golden B case with margin >= 0.1");
    println!("B Newton-Euler vs Lagrangian: {n} cases, worst scaled {worst:e}");
}

/// Mixed metric (SPEC 6) of two model-A states with the three angles compared modulo 2 pi.
fn mixed_a_mod_2pi(a: &[f64], b: &[f64]) -> [f64; 4] {
    let wrap = |d: f64| {
        let tau = std::f64::consts::TAU;
        d - tau * (d / tau).round()
    };
    let mut out = [0.0; 4];
    for (k, o) in out.iter_mut().enumerate() {
        let r = 3 * k..3 * k + 3;
        let scale = b[r.clone()].iter().fold(1.0f64, |m, v| m.max(v.abs()));
        let err = r.fold(0.0f64, |m, i| {
            let d = if k == 2 {
                crate::common::diff(wrap(a[i] - b[i]), 0.0)
            } else {
                crate::common::diff(a[i], b[i])
            };
            m.max(d)
        });
        *o = err / scale;
    }
    out
}

#[test]
fn model_q_agrees_with_model_a_on_golden_rk4_trajectories() {
    // Q and A are the same ODE in different attitude coordinates; each RK4 has its own
    // truncation error against the exact (DOP853) solution. The case's
    // `integrator_vs_reference_final_block_mixed` is A's RK4 truncation error, the scale of the
    // discretisation error at that dt and on that path. Q's RK4 error is a different O(dt^4)
    // constant times the same path, the same order of magnitude for |theta| <= 1.45 where the
    // Euler coordinates are smooth: the bound allows 10x A's truncation (the ratio is measured
    // and printed: 2.5 at most on the golden cases) plus the f64 trajectory floor 1e-10
    // (SPEC 7.4) for cases where A's truncation is at rounding level (hover).
    let path = golden_file("trajectories_model_a.json");
    let Some(GoldenFile::Trajectories { model, cases }) =
        oracle::load(&path).expect("golden A trajectories parse")
    else {
        panic!("{}: not a trajectory file", path.display());
    };
    assert_eq!(model, ModelKind::A, "{}: model", path.display());
    let mut n = 0;
    let mut max_ratio = 0.0f64;
    let mut worst_case = String::new();
    let mut failures = Vec::new();
    for c in cases.iter().filter(|c| c.integrator == "rk4") {
        let params = oracle::params_from_json(ModelKind::A, &c.params, &path, &c.id).expect("p");
        let xq0 = q::from_model_a(&c.x0);
        let xq = run_segments_ref(
            ModelKind::Q,
            &params,
            &xq0,
            &c.inputs,
            &rk4(c.dt),
            c.n_steps,
        );
        let xa = q::to_model_a(&xq);
        let eq = mixed_a_mod_2pi(&xa, &c.reference.x_final);
        let ea = &c.errors.integrator_vs_reference_final_block_mixed;
        let eq_max = eq.iter().fold(0.0f64, |m, v| m.max(*v));
        let ea_max = ea.iter().fold(0.0f64, |m, v| m.max(*v));
        // The ratio only means something where A's truncation is above f64 rounding.
        let meaningful = ea_max > 1e-12;
        let ratio = eq_max / ea_max;
        if meaningful {
            println!(
                "{}: Q mixed error {eq_max:.3e}, A truncation {ea_max:.3e}, ratio {ratio:.3}",
                c.id
            );
        } else {
            println!(
                "{}: Q mixed error {eq_max:.3e}, A truncation {ea_max:.3e} (rounding level)",
                c.id
            );
        }
        if meaningful && ratio > max_ratio {
            max_ratio = ratio;
            worst_case = c.id.clone();
        }
        let bound = 10.0 * ea_max + quadbatch::validate::F64_TRAJECTORY_MIXED;
        // Written so that a NaN error fails.
        if eq_max.is_nan() || eq_max > bound {
            failures.push(format!(
                "{}: Q error {eq_max:e} (blocks {eq:?}) > {bound:e}",
                c.id
            ));
        }
        n += 1;
    }
    println!(
        "Q vs A: {n} rk4 cases, max ratio Q error / A truncation {max_ratio:.3} ({worst_case})"
    );
    assert!(n > 0, "no rk4 case in {}", path.display());
    assert!(
        failures.is_empty(),
        "model Q off the DOP853 reference:\n{}",
        failures.join("\n")
    );
}

#[test]
fn model_q_quaternion_stays_unit_on_cpu() {
    // The quaternion is renormalised after every step, so |q| - 1 stays at a few f32 ulps
    // whatever the motion; 1e-5 is the conventional bound (STYLE: "|q| stays within 1e-5 after
    // 10^4 steps"). The test also checks that the drones did tumble.
    let pa = ParamsA::f450();
    let n = CpuBackend::LANES + 1; // one SIMD group and a scalar tail drone
    let mut batch = Batch::<f32>::uniform(
        ModelKind::Q,
        n,
        &pa.to_array(),
        &q::from_model_a(&[0.0; 12]),
        &[0.0; 4],
    )
    .expect("valid");
    for i in 0..n {
        let s = 1.0 + 0.1 * i as f64;
        let xa = [
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.1 * s,
            -0.2,
            0.3,
            10.0 * s,
            -7.0,
            15.0 / s,
        ];
        batch.set_state(i, &q::from_model_a(&xa)).expect("finite");
    }
    let q0: Vec<Vec<f64>> = (0..n).map(|i| batch.state(i)[6..10].to_vec()).collect();
    let mut be = CpuBackend::new();
    let cfg = rk4(1e-3);
    let mut moved = vec![0.0f64; n];
    for _ in 0..10 {
        be.step(&mut batch, &cfg, 1000).expect("step");
        for i in 0..n {
            let x = batch.state(i);
            assert_eq!(batch.status(i), Status::Active, "drone {i}");
            let norm = x[6..10].iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!(
                crate::common::diff(norm, 1.0) <= 1e-5,
                "drone {i}: |q| = {norm} after {} steps",
                batch.steps()
            );
            moved[i] = moved[i].max(max_diff(&x[6..10], &q0[i]));
        }
    }
    assert_eq!(batch.steps(), 10_000, "10^4 steps");
    assert!(
        moved.iter().all(|&m| m > 0.5),
        "the drones should have tumbled: max quaternion change {moved:?}"
    );
}

/// Builds a model-A batch of one SIMD group plus a 3-drone scalar tail of hovering Crazyflies
/// at distinct positions and yaws, with `special` drones at indices 2 (SIMD lane) and
/// `LANES + 1` (scalar tail) given `(state, input)`.
fn mixed_batch<T: quadbatch::batch::Scalar>(
    special: &([f64; 12], [f64; 4]),
) -> (Batch<T>, Vec<usize>) {
    let pa = ParamsA::crazyflie2();
    let n = CpuBackend::LANES + 3;
    let hover = [pa.hover_speed(); 4];
    let mut batch =
        Batch::<T>::uniform(ModelKind::A, n, &pa.to_array(), &[0.0; 12], &hover).expect("valid");
    let mut hovering = Vec::new();
    for i in 0..n {
        if i == 2 || i == CpuBackend::LANES + 1 {
            batch.set_state(i, &special.0).expect("finite");
            batch.set_input(i, &special.1).expect("finite");
        } else {
            let f = i as f64;
            let x = [
                f,
                -0.5 * f,
                -1.0 - f,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.3 * f,
                0.0,
                0.0,
                0.0,
            ];
            batch.set_state(i, &x).expect("finite");
            hovering.push(i);
        }
    }
    (batch, hovering)
}

/// Status checks shared by the pitch-guard and non-finite tests, for one backend.
fn check_flagged<B: Backend>(
    be: &mut B,
    special: &([f64; 12], [f64; 4]),
    status: Status,
    first_steps: u32,
) {
    let cfg = rk4(1e-3);
    let (mut batch, hovering) = mixed_batch::<B::Scalar>(special);
    let mut alone = subset(&batch, &hovering);
    let mut lone = subset(&batch, &[2]);
    be.step(&mut batch, &cfg, first_steps).expect("step");
    be.step(&mut alone, &cfg, first_steps).expect("step");
    let name = be.describe();
    for i in [2, CpuBackend::LANES + 1] {
        assert_eq!(batch.status(i), status, "{name}: drone {i}");
        let ev = batch.event_step(i);
        assert!(
            ev >= 1 && ev <= first_steps,
            "{name}: drone {i} event step {ev} outside 1..={first_steps}"
        );
        let x = batch.state(i);
        assert!(
            x.iter().all(|v| v.is_finite()),
            "{name}: drone {i} kept a non-finite state {x:?}"
        );
    }
    // The event step is the first step at which the flagged condition holds: step a lone copy
    // one step at a time up to it.
    let ev = batch.event_step(2);
    for s in 1..ev {
        be.step(&mut lone, &cfg, 1).expect("step");
        assert_eq!(
            lone.status(0),
            Status::Active,
            "{name}: flagged before step {s}"
        );
    }
    be.step(&mut lone, &cfg, 1).expect("step");
    assert_eq!(lone.status(0), status, "{name}: lone copy at step {ev}");
    assert_eq!(lone.event_step(0), ev, "{name}: lone copy event step");
    assert!(
        bits_equal(&lone.state(0), &batch.state(2)),
        "{name}: frozen state differs from the lone copy's"
    );
    // Frozen: further steps change nothing about the flagged drones.
    let frozen: Vec<(Vec<f64>, u32)> = [2, CpuBackend::LANES + 1]
        .iter()
        .map(|&i| (batch.state(i), batch.event_step(i)))
        .collect();
    be.step(&mut batch, &cfg, 50).expect("step");
    be.step(&mut alone, &cfg, 50).expect("step");
    for (k, &i) in [2, CpuBackend::LANES + 1].iter().enumerate() {
        assert_eq!(
            batch.status(i),
            status,
            "{name}: drone {i} after more steps"
        );
        assert!(
            bits_equal(&batch.state(i), &frozen[k].0),
            "{name}: flagged drone {i} moved after being frozen"
        );
        assert_eq!(
            batch.event_step(i),
            frozen[k].1,
            "{name}: event step of drone {i} changed"
        );
    }
    // Neighbours: untouched, bit for bit the same as without the flagged drones.
    for (j, &i) in hovering.iter().enumerate() {
        assert_eq!(batch.status(i), Status::Active, "{name}: neighbour {i}");
        assert!(
            bits_equal(&batch.state(i), &alone.state(j)),
            "{name}: neighbour {i} differs from the batch without flagged drones:\n {:?}\n {:?}",
            batch.state(i),
            alone.state(j)
        );
    }
}

#[test]
fn pitch_guard_freezes_only_the_offending_drone() {
    // theta = 1.4 with a pitch rate of 8 rad/s crosses the default guard (1.5 rad) after about
    // 0.1 / 8 s = 13 steps of 1 ms; 100 steps are plenty.
    let mut x = [0.0; 12];
    x[2] = -5.0;
    x[7] = 1.4;
    x[10] = 8.0;
    let w = ParamsA::crazyflie2().hover_speed();
    let special = (x, [w; 4]);
    check_flagged(
        &mut ReferenceBackend::new(),
        &special,
        Status::PitchGuard,
        100,
    );
    check_flagged(&mut CpuBackend::new(), &special, Status::PitchGuard, 100);
    // The frozen state is the first one at or past the guard.
    for cpu in [false, true] {
        let theta = if cpu {
            let (mut b32, _) = mixed_batch::<f32>(&special);
            CpuBackend::new()
                .step(&mut b32, &rk4(1e-3), 100)
                .expect("s");
            b32.state(2)[7]
        } else {
            let (mut b64, _) = mixed_batch::<f64>(&special);
            ReferenceBackend::new()
                .step(&mut b64, &rk4(1e-3), 100)
                .expect("s");
            b64.state(2)[7]
        };
        let limit = quadbatch::batch::DEFAULT_PITCH_LIMIT;
        // f32: the guard compares against the limit rounded to f32 (relative u).
        let limit_seen = if cpu { limit * (1.0 - U32) } else { limit };
        assert!(
            theta >= limit_seen && theta < limit + 0.1,
            "frozen theta {theta} should be just past the guard {limit} (cpu: {cpu})"
        );
    }
}

#[test]
fn non_finite_drone_is_flagged_and_keeps_a_finite_state() {
    // Motor speeds whose squares overflow: 1e30^2 = 1e60 > f32::MAX, 1e200^2 > f64::MAX. The
    // first derivative is already non-finite, so the event step is 1 and the kept state is x0.
    let mut x = [0.0; 12];
    x[2] = -5.0;
    check_flagged(
        &mut ReferenceBackend::new(),
        &(x, [1e200; 4]),
        Status::Diverged,
        10,
    );
    check_flagged(
        &mut CpuBackend::new(),
        &(x, [1e30; 4]),
        Status::Diverged,
        10,
    );
    let (mut b32, _) = mixed_batch::<f32>(&(x, [1e30; 4]));
    CpuBackend::new().step(&mut b32, &rk4(1e-3), 10).expect("s");
    assert_eq!(b32.event_step(2), 1, "overflow in the first step");
    assert!(
        bits_equal(&b32.state(2), &x),
        "kept state is the last finite one, x0"
    );
}
