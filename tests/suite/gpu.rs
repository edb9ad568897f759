//! GPU backend on whatever adapter wgpu finds (lavapipe in CI): golden files, random drones
//! element-wise against the CPU twin and the f64 reference, chunking and 2D dispatch, flags.
//!
//! Without an adapter each test prints one line and returns, unless QUADBATCH_REQUIRE_GPU=1,
//! which CI sets: then a missing adapter fails.

use crate::common::{context, lock};
use quadbatch::crosscheck::{self, run_random};
use quadbatch::validate::{Evaluator, check_file, default_golden_dir};
use quadbatch::{
    Backend, Batch, CpuBackend, GpuBackend, Integrator, ModelKind, ParamsA, Status, StepConfig,
};

fn gpu_or_skip() -> Option<GpuBackend> {
    match context() {
        Some(c) => Some(GpuBackend::with_context(c)),
        None => {
            crate::common::skip(crate::common::NO_ADAPTER);
            None
        }
    }
}

#[test]
fn golden_files_pass_on_gpu() {
    let _g = lock();
    let Some(mut gpu) = gpu_or_skip() else { return };
    let dir = default_golden_dir();
    let files = quadbatch::oracle::json_files(&dir)
        .unwrap_or_else(|e| panic!("golden folder {} unreadable: {e}", dir.display()));
    let mut checked = 0;
    for f in files {
        let Some(results) =
            check_file(&f, &mut gpu as &mut dyn Evaluator).expect("golden file runs")
        else {
            continue;
        };
        assert!(!results.is_empty(), "{} yielded no checks", f.display());
        let failed: Vec<String> = results
            .iter()
            .filter(|r| !r.pass())
            .map(|r| {
                format!(
                    "{} {} metric {:e} > bound {:e}",
                    r.id, r.group, r.metric, r.bound
                )
            })
            .collect();
        assert!(failed.is_empty(), "{}: {}", f.display(), failed.join("\n"));
        checked += results.len();
    }
    assert!(checked > 0, "no golden case ran on the GPU");
}

fn assert_random_passes(model: ModelKind, integrator: Integrator, n: usize, steps: u32) {
    let Some(mut gpu) = gpu_or_skip() else { return };
    let cmp =
        run_random(model, integrator, n, steps, 1e-3, 11, Some(&mut gpu)).expect("random run");
    assert_eq!(
        cmp.len(),
        3,
        "gpu vs cpu, cpu vs reference, gpu vs reference"
    );
    for c in &cmp {
        assert!(
            c.pass(),
            "model {model} {integrator}: {} failed: {:?}",
            c.label,
            c.blocks
        );
    }
}

#[test]
fn hundred_thousand_random_drones_model_a_rk4() {
    let _g = lock();
    assert_random_passes(ModelKind::A, Integrator::Rk4, 100_000, 10);
}

#[test]
fn random_drones_every_model_and_integrator() {
    let _g = lock();
    for model in [ModelKind::A, ModelKind::B, ModelKind::Q] {
        for integrator in [
            Integrator::Euler,
            Integrator::SemiImplicitEuler,
            Integrator::Rk4,
        ] {
            assert_random_passes(model, integrator, 10_000, 20);
        }
    }
}

fn run_gpu(gpu: &mut GpuBackend, b: &Batch<f32>, cfg: &StepConfig, steps: u32) -> Batch<f32> {
    let mut out = b.clone();
    gpu.step(&mut out, cfg, steps).expect("gpu step");
    out
}

#[test]
fn chunked_and_2d_dispatch_equal_single_dispatch_bit_for_bit() {
    let _g = lock();
    let Some(mut gpu) = gpu_or_skip() else { return };
    let cfg = StepConfig::new(Integrator::Rk4, 1e-3);
    for model in [ModelKind::A, ModelKind::B, ModelKind::Q] {
        let b = crosscheck::random_batch(model, 2_500, 5)
            .and_then(|b| b.convert::<f32>())
            .expect("batch");
        let whole = run_gpu(&mut gpu, &b, &cfg, 25);
        // 3 chunks, the last one partial.
        gpu.set_max_chunk(Some(1_000));
        let chunked = run_gpu(&mut gpu, &b, &cfg, 25);
        gpu.set_max_chunk(None);
        // 40 workgroups of 64 spread over a 7-wide 2D grid.
        gpu.set_max_workgroups_x(Some(7));
        let two_d = run_gpu(&mut gpu, &b, &cfg, 25);
        gpu.set_max_workgroups_x(None);
        // Resident on the device in 3 chunks, stepped 10 + 15 steps, read back once.
        gpu.set_max_chunk(Some(1_000));
        let mut resident = gpu.upload(&b).expect("upload");
        assert_eq!(resident.chunks(), 3, "three resident chunks");
        gpu.step_resident(&mut resident, &cfg, 10)
            .expect("resident step");
        gpu.step_resident(&mut resident, &cfg, 15)
            .expect("resident step");
        let mut back = b.clone();
        gpu.download(&resident, &mut back).expect("download");
        gpu.set_max_chunk(None);
        // 10 + 15 steps equal 25: the kernel restarts from the stored state exactly.
        assert_eq!(whole, back, "model {model}: resident result differs");
        // Readback through a 1000-byte staging buffer: many rounds per chunk.
        gpu.set_readback_bytes(Some(1_000));
        let small_staging = run_gpu(&mut gpu, &b, &cfg, 25);
        gpu.set_readback_bytes(None);
        assert_eq!(
            whole, small_staging,
            "model {model}: multi-round readback differs"
        );
        // 25 steps in dispatches of 4 (the last of 1): each restarts from the stored state,
        // status and event step.
        gpu.set_dispatch_steps(Some(4 * 2_500));
        let split = run_gpu(&mut gpu, &b, &cfg, 25);
        gpu.set_dispatch_steps(None);
        assert_eq!(whole, split, "model {model}: split dispatches differ");
        assert_eq!(whole, chunked, "model {model}: chunked result differs");
        assert_eq!(whole, two_d, "model {model}: 2D dispatch result differs");
        assert_eq!(whole.steps(), 25, "step count");
    }
}

/// `n` model-A f450s hovering 10 m up at the hover speed, and that hover state.
fn f450_hover(n: usize) -> (Batch<f64>, [f64; 12]) {
    let p = ParamsA::f450();
    let mut hover = [0.0; 12];
    hover[2] = -10.0;
    let b = Batch::<f64>::uniform(
        ModelKind::A,
        n,
        &p.to_array(),
        &hover,
        &[p.hover_speed(); 4],
    )
    .expect("batch");
    (b, hover)
}

#[test]
fn flags_and_freezing_match_cpu() {
    let _g = lock();
    let Some(mut gpu) = gpu_or_skip() else { return };
    let (mut b, hover) = f450_hover(3);
    // Drone 1 pitches up fast towards the singularity; drone 2 gets absurd motor speeds.
    let mut tilt = hover;
    tilt[7] = 1.4;
    tilt[10] = 10.0;
    b.set_state(1, &tilt).expect("state");
    b.set_input(2, &[1e19, 0.0, 1e19, 0.0]).expect("input");
    let b32 = b.convert::<f32>().expect("f32");
    let cfg = StepConfig::new(Integrator::Rk4, 1e-3);
    let g = run_gpu(&mut gpu, &b32, &cfg, 200);
    let mut c = b32.clone();
    CpuBackend::new().step(&mut c, &cfg, 200).expect("cpu");
    assert_eq!(g.status(0), Status::Active, "hovering drone continues");
    assert_eq!(g.status(1), Status::PitchGuard, "pitch guard flagged");
    assert_eq!(g.status(2), Status::Diverged, "overflow flagged");
    for i in 0..3 {
        assert_eq!(
            g.status(i),
            c.status(i),
            "drone {i}: same status on cpu and gpu"
        );
        assert_eq!(
            g.event_step(i),
            c.event_step(i),
            "drone {i}: same event step"
        );
        assert!(
            g.state(i).iter().all(|v| v.is_finite()),
            "drone {i}: finite frozen state"
        );
    }
    assert!(
        g.event_step(1) > 0 && g.event_step(1) < 200,
        "guard hit during the run"
    );
    // Frozen drones stay frozen.
    let again = run_gpu(&mut gpu, &g, &cfg, 10);
    for i in 1..3 {
        assert_eq!(again.state(i), g.state(i), "drone {i} frozen");
    }
}

#[test]
fn oversized_batch_is_a_typed_error_before_allocation() {
    let _g = lock();
    let Some(gpu) = gpu_or_skip() else { return };
    // u32 indices in WGSL: 2^32 - 1 drones cannot be addressed, whatever the device.
    let err = gpu
        .check_fits(ModelKind::A, u32::MAX as usize)
        .expect_err("2^32 - 1 drones must not fit");
    assert!(
        matches!(err, quadbatch::Error::BatchTooLarge { .. }),
        "typed BatchTooLarge, got {err}"
    );
    // A batch of that size is refused before any buffer exists: the check needs no batch.
    assert!(
        gpu.check_fits(ModelKind::A, 1_000_000).is_ok(),
        "1e6 drones fit in chunks"
    );
}

#[test]
fn sin_cos_in_every_quadrant_matches_the_cpu_twin_bit_for_bit() {
    let _g = lock();
    let Some(mut gpu) = gpu_or_skip() else { return };
    // Model A's derivative evaluates sin_cos of all three Euler angles. Angles spread over
    // +-40 rad put every quadrant count, positive and negative, through the kernel's integer
    // quadrant logic and the CPU twin's; no FMA on either side, so the bits must agree.
    let n = 4099;
    let (mut b, hover) = f450_hover(n);
    for i in 0..n {
        let t = i as f64 / (n - 1) as f64;
        let mut x = hover;
        x[6] = -40.0 + 80.0 * t;
        x[7] = 40.0 - 80.0 * ((t * 7.0) % 1.0);
        x[8] = -40.0 + 80.0 * ((t * 13.0) % 1.0);
        x[9..12].copy_from_slice(&[0.3, -0.2, 0.1]);
        b.set_state(i, &x).expect("state");
    }
    // Far outside sin_cos's accurate range, where the quadrant count leaves i32: the
    // conversion's clamp must still agree.
    for (i, a) in [4e9, -4e9, 3e10, -3e10, 1e20, -1e20, 3.4e38]
        .into_iter()
        .enumerate()
    {
        let mut x = hover;
        x[6] = a;
        x[8] = a;
        b.set_state(i, &x).expect("state");
    }
    let b32 = b.convert::<f32>().expect("f32");
    let g = Backend::derivatives(&mut gpu, &b32).expect("gpu derivatives");
    let c = Backend::derivatives(&mut CpuBackend::new(), &b32).expect("cpu derivatives");
    assert_eq!(g.len(), c.len());
    for (k, (a, e)) in g.iter().zip(&c).enumerate() {
        assert_eq!(
            a.to_bits(),
            e.to_bits(),
            "drone {}, component {}: gpu {a} cpu {e}",
            k / 12,
            k % 12
        );
    }
}
