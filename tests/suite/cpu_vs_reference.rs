//! The f32 CPU twin against the f64 reference on large random batches, lane-width
//! independence of the SIMD backend, and the convergence order of the integrators.

use crate::common::{Lcg, bits_equal, subset};
use quadbatch::model::q;
use quadbatch::validate::{F32_PER_STEP_MIXED, mixed};
use quadbatch::{
    Backend, Batch, CpuBackend, Integrator, ModelKind, ParamsA, ReferenceBackend, Status,
    StepConfig,
};

const MODELS: [ModelKind; 3] = [ModelKind::A, ModelKind::B, ModelKind::Q];
const INTEGRATORS: [Integrator; 3] = [
    Integrator::Euler,
    Integrator::SemiImplicitEuler,
    Integrator::Rk4,
];

/// A random vehicle near one of the presets: every physical constant within +-20 %, angular
/// drag with a damping time of at least 2 s.
fn random_params_a(rng: &mut Lcg, i: usize) -> ParamsA {
    let mut p = if i.is_multiple_of(2) {
        ParamsA::crazyflie2()
    } else {
        ParamsA::f450()
    };
    let mut jitter = |v: f64| v * (1.0 + rng.sym(0.2));
    p.m = jitter(p.m);
    p.ixx = jitter(p.ixx);
    p.iyy = jitter(p.iyy);
    p.izz = jitter(p.izz);
    p.l = jitter(p.l);
    p.c_t = jitter(p.c_t);
    p.c_q = jitter(p.c_q);
    p.d_v = p.d_v.map(&mut jitter);
    p.d_omega = [
        p.ixx * rng.range(0.0, 0.5),
        p.iyy * rng.range(0.0, 0.5),
        p.izz * rng.range(0.0, 0.5),
    ];
    p
}

/// Random drone of `model`: tilts |phi|, |theta| <= 0.5 rad, any yaw, rates with norm <= 5
/// rad/s (each component <= 5/sqrt(3)), speeds <= 3 m/s per axis, positions within 10 m, and
/// rotor thrusts within +-20 % of hover (motor speeds w_h sqrt(1 +- 0.2) for A and Q).
fn random_drone(model: ModelKind, rng: &mut Lcg, i: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let pa = random_params_a(rng, i);
    let r = 5.0 / 3f64.sqrt();
    let pos = [rng.sym(10.0), rng.sym(10.0), rng.sym(10.0)];
    let vel = [rng.sym(3.0), rng.sym(3.0), rng.sym(3.0)];
    let (phi, theta, psi) = (rng.sym(0.5), rng.sym(0.5), rng.sym(std::f64::consts::PI));
    let rates = [rng.sym(r), rng.sym(r), rng.sym(r)];
    let thrust: Vec<f64> = (0..4).map(|_| 1.0 + rng.sym(0.2)).collect();
    let xa = [
        pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], phi, theta, psi, rates[0], rates[1],
        rates[2],
    ];
    match model {
        ModelKind::A => (
            pa.to_array().to_vec(),
            xa.to_vec(),
            thrust.iter().map(|f| pa.hover_speed() * f.sqrt()).collect(),
        ),
        ModelKind::Q => (
            pa.to_array().to_vec(),
            q::from_model_a(&xa).to_vec(),
            thrust.iter().map(|f| pa.hover_speed() * f.sqrt()).collect(),
        ),
        ModelKind::B => {
            let pb = pa.to_b();
            let xb = [
                pos[0], pos[1], pos[2], psi, theta, phi, vel[0], vel[1], vel[2], rates[0],
                rates[1], rates[2],
            ];
            (
                pb.to_array().to_vec(),
                xb.to_vec(),
                thrust.iter().map(|f| pb.hover_thrust() * f).collect(),
            )
        }
    }
}

fn random_batch(model: ModelKind, n: usize, seed: u64) -> Batch<f32> {
    let mut rng = Lcg::new(seed);
    let (p, x, u) = random_drone(model, &mut rng, 0);
    let mut batch = Batch::<f32>::uniform(model, n, &p, &x, &u).expect("valid drone");
    for i in 1..n {
        let (p, x, u) = random_drone(model, &mut rng, i);
        batch.set_params(i, &p).expect("valid params");
        batch.set_state(i, &x).expect("finite state");
        batch.set_input(i, &u).expect("finite input");
    }
    batch
}

/// 8 k + 3 drones: 625 full 8-wide SIMD groups and a 3-drone scalar tail (the CPU backend's
/// chunks of 1024 are multiples of 8, so only the last 3 drones take the scalar path).
const N: usize = 8 * 625 + 3;
const STEPS: u32 = 100;

#[test]
fn cpu_matches_reference_on_random_batches() {
    // SPEC 7.2: the f32 error is dominated by the rounding of the state update and grows about
    // linearly, ~5e-7 (mixed) per step: bound F32_PER_STEP_MIXED * steps for every drone.
    let bound = F32_PER_STEP_MIXED * STEPS as f64;
    let mut summary = Vec::new();
    for (m, &model) in MODELS.iter().enumerate() {
        for (k, &integrator) in INTEGRATORS.iter().enumerate() {
            let cfg = StepConfig::new(integrator, 1e-3);
            let mut b32 = random_batch(model, N, 100 + (3 * m + k) as u64);
            // The reference runs exactly the f32-rounded initial data.
            let mut b64 = b32.convert::<f64>().expect("f32 values are valid f64");
            CpuBackend::new()
                .step(&mut b32, &cfg, STEPS)
                .expect("cpu step");
            ReferenceBackend::new()
                .step(&mut b64, &cfg, STEPS)
                .expect("reference step");
            let mut worst = (0.0f64, 0usize);
            let mut errs = Vec::with_capacity(N);
            for i in 0..N {
                assert_eq!(
                    (b64.status(i), b32.status(i)),
                    (Status::Active, Status::Active),
                    "model {model} {integrator} drone {i}: the random ranges must keep every \
                     drone away from the pitch guard"
                );
                let e = mixed(model, &b32.state(i), &b64.state(i));
                assert!(
                    e <= bound,
                    "model {model} {integrator} drone {i}: mixed error {e:e} > {bound:e}\n \
                     cpu {:?}\n ref {:?}",
                    b32.state(i),
                    b64.state(i)
                );
                if e > worst.0 {
                    worst = (e, i);
                }
                errs.push(e);
            }
            errs.sort_by(f64::total_cmp);
            summary.push(format!(
                "model {model} {integrator:<19}: mixed error p50 {:.2e} p99 {:.2e} max {:.2e} \
                 (drone {}), bound {bound:.1e}",
                errs[N / 2],
                errs[N * 99 / 100],
                worst.0,
                worst.1
            ));
        }
    }
    println!("{}", summary.join("\n"));
}

#[test]
fn cpu_results_do_not_depend_on_lane_position() {
    // The SIMD path (CpuBackend::LANES wide) and the scalar path perform the same IEEE operations in the same
    // order (no fused multiply-add, no reassociation), so a drone's result must not depend on
    // where it sits in a batch: bit for bit.
    for (m, &model) in MODELS.iter().enumerate() {
        for (k, &integrator) in INTEGRATORS.iter().enumerate() {
            let cfg = StepConfig::new(integrator, 1e-3);
            let big0 = random_batch(model, N, 900 + (3 * m + k) as u64);
            let tail = [N - 3, N - 2, N - 1];
            // The tail on its own (scalar path), and the tail in lanes 0..3 of one SIMD group
            // filled up with drones from the start of the batch (SIMD path).
            let mut own = subset(&big0, &tail);
            let lane_idx: Vec<usize> = tail
                .iter()
                .copied()
                .chain(0..CpuBackend::LANES - 3)
                .collect();
            let mut lanes = subset(&big0, &lane_idx);
            // A SIMD drone of the big batch, run alone (scalar path).
            let mut first = subset(&big0, &[5]);
            let mut big = big0.clone();
            let mut be = CpuBackend::new();
            for b in [&mut big, &mut own, &mut lanes, &mut first] {
                be.step(b, &cfg, STEPS).expect("cpu step");
            }
            for (j, &i) in tail.iter().enumerate() {
                let want = big.state(i);
                assert!(
                    bits_equal(&own.state(j), &want),
                    "model {model} {integrator}: tail drone {i} alone differs:\n {:?}\n {want:?}",
                    own.state(j)
                );
                assert!(
                    bits_equal(&lanes.state(j), &want),
                    "model {model} {integrator}: tail drone {i} in a SIMD lane differs:\n \
                     {:?}\n {want:?}",
                    lanes.state(j)
                );
            }
            assert!(
                bits_equal(&first.state(0), &big.state(5)),
                "model {model} {integrator}: SIMD drone 5 alone differs"
            );
            // The batches must have moved, or the comparison proves nothing.
            assert!(
                !bits_equal(&big.state(N - 1), &big0.state(N - 1)),
                "model {model} {integrator}: the state did not change"
            );
        }
    }
}

/// A smooth 0.5 s maneuver of an F450 (model A, drag on): tilted, rotating, constant slightly
/// unequal motor speeds. Returns the final state of `steps` steps of `integrator`.
fn maneuver(integrator: Integrator, dt: f64, steps: u32) -> Vec<f64> {
    let p = ParamsA::f450();
    let w = p.hover_speed();
    let x0 = [
        0.0, 0.0, -10.0, 1.0, -0.5, 0.2, 0.1, -0.15, 0.3, 0.5, -0.8, 0.3,
    ];
    let u = [w * 1.01, w * 0.995, w * 0.99, w * 1.005];
    let mut b = Batch::<f64>::uniform(ModelKind::A, 1, &p.to_array(), &x0, &u).expect("valid");
    ReferenceBackend::new()
        .step(&mut b, &StepConfig::new(integrator, dt), steps)
        .expect("step");
    assert_eq!(b.status(0), Status::Active, "maneuver left Active");
    assert!(b.state(0)[7].abs() < 1.0, "maneuver keeps |theta| < 1");
    b.state(0)
}

/// Error ratio e(dt) / e(dt / 2) of `integrator` on the maneuver, against RK4 at `dt / 64`.
fn convergence_ratio(integrator: Integrator, dt: f64) -> (f64, f64, f64) {
    let t = 0.5;
    let n = (t / dt).round() as u32;
    let fine = maneuver(Integrator::Rk4, dt / 64.0, 64 * n);
    let e1 = mixed(ModelKind::A, &maneuver(integrator, dt, n), &fine);
    let e2 = mixed(ModelKind::A, &maneuver(integrator, dt / 2.0, 2 * n), &fine);
    (e1, e2, e1 / e2)
}

#[test]
fn semi_implicit_euler_is_first_order() {
    // Global error C dt + O(dt^2): halving dt halves it, ratio 2 up to the O(dt) correction.
    // The fine solution (RK4 at dt/64) is ~10^8 times more accurate than either run.
    let (e1, e2, r) = convergence_ratio(Integrator::SemiImplicitEuler, 2e-3);
    println!("semi-implicit Euler: e(2 ms) {e1:e}, e(1 ms) {e2:e}, ratio {r}");
    assert!(
        (1.6..=2.5).contains(&r),
        "semi-implicit Euler error ratio {r} (errors {e1:e}, {e2:e}) is not first order"
    );
}

#[test]
fn rk4_is_fourth_order() {
    // Global error C dt^4 + O(dt^5): ratio 2^4 = 16 up to the O(dt) correction. At dt = 10 ms
    // and 5 ms the errors (~1e-9..1e-8) are far above f64 rounding (~1e-15) and above the fine
    // solution's own error (RK4 at dt/64, 64^4 ~ 1.7e7 times smaller than at dt).
    let (e1, e2, r) = convergence_ratio(Integrator::Rk4, 1e-2);
    println!("RK4: e(10 ms) {e1:e}, e(5 ms) {e2:e}, ratio {r}");
    assert!(
        (12.0..=20.0).contains(&r),
        "RK4 error ratio {r} (errors {e1:e}, {e2:e}) is not fourth order"
    );
}
