//! Throughput of the CPU and GPU backends in drone-steps/s (criterion `Throughput::Elements`
//! counts drone-steps), per backend x model x integrator. `QUADBATCH_BENCH_SMOKE=1` shrinks
//! every size so CI can run it cheaply.
//!
//! Conditions: dt = 1 ms, per-drone parameters (every drone has its own parameter columns),
//! f32, batches from `crosscheck::benign_batch` (no drone freezes; checked after each bench).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use quadbatch::{Backend, Batch, CpuBackend, GpuBackend, Integrator, ModelKind, StepConfig};

const MODELS: [ModelKind; 3] = [ModelKind::A, ModelKind::B, ModelKind::Q];
const INTEGRATORS: [Integrator; 3] = [
    Integrator::Euler,
    Integrator::SemiImplicitEuler,
    Integrator::Rk4,
];

fn smoke() -> bool {
    std::env::var_os("QUADBATCH_BENCH_SMOKE").is_some()
}

fn batch(model: ModelKind, n: usize) -> Batch<f32> {
    quadbatch::crosscheck::benign_batch(model, n, 7)
        .and_then(|b| b.convert::<f32>())
        .expect("benchmark batch is valid")
}

/// A frozen drone costs nothing, so a benchmark whose drones froze would overstate throughput.
fn assert_all_active(b: &Batch<f32>) {
    let active = b.status_counts().get(&0).copied().unwrap_or(0);
    assert_eq!(active, b.len(), "every benchmarked drone must stay active");
}

/// Steps per iteration: ~0.05-0.5 s of work at 1e8 drone-steps/s.
fn steps_for(n: usize) -> u32 {
    if smoke() {
        2
    } else {
        (10_000_000 / n).clamp(10, 1000) as u32
    }
}

fn cpu(c: &mut Criterion) {
    let sizes: &[usize] = if smoke() {
        &[1_000]
    } else {
        &[1_000, 100_000, 1_000_000]
    };
    let mut backend = CpuBackend::new();
    for model in MODELS {
        for integrator in INTEGRATORS {
            let mut g = c.benchmark_group(format!("cpu/model_{model}/{integrator}"));
            g.sample_size(10);
            let cfg = StepConfig::new(integrator, 1e-3);
            for &n in sizes {
                let steps = steps_for(n);
                g.throughput(Throughput::Elements(n as u64 * steps as u64));
                let mut b = batch(model, n);
                g.bench_with_input(BenchmarkId::from_parameter(n), &n, |bench, _| {
                    bench.iter(|| backend.step(&mut b, &cfg, steps).expect("cpu step"))
                });
                assert_all_active(&b);
            }
            g.finish();
        }
    }
}

fn gpu(c: &mut Criterion) {
    let mut backend = match GpuBackend::new(std::env::var("QUADBATCH_ADAPTER").ok().as_deref()) {
        Ok(b) => b,
        Err(e) => {
            println!("gpu benches skipped: {e}");
            return;
        }
    };
    println!("gpu adapter: {}", backend.describe());
    let sizes: &[usize] = if smoke() {
        &[1_000]
    } else {
        &[1_000, 100_000, 1_000_000]
    };
    for model in MODELS {
        for integrator in INTEGRATORS {
            let mut g = c.benchmark_group(format!("gpu/model_{model}/{integrator}"));
            g.sample_size(10);
            let cfg = StepConfig::new(integrator, 1e-3);
            for &n in sizes {
                let steps: u32 = if smoke() { 2 } else { 100 };
                g.throughput(Throughput::Elements(n as u64 * steps as u64));
                let mut b = batch(model, n);
                // Kernel only: the batch stays on the device between iterations.
                let mut resident = backend.upload(&b).expect("upload");
                g.bench_with_input(BenchmarkId::new("resident", n), &n, |bench, _| {
                    bench.iter(|| {
                        backend
                            .step_resident(&mut resident, &cfg, steps)
                            .expect("gpu step")
                    })
                });
                backend.download(&resident, &mut b).expect("download");
                assert_all_active(&b);
                // Upload, kernels and readback per iteration.
                if model == ModelKind::A && integrator == Integrator::Rk4 {
                    g.bench_with_input(BenchmarkId::new("streamed", n), &n, |bench, _| {
                        bench.iter(|| backend.step(&mut b, &cfg, steps).expect("gpu step"))
                    });
                    assert_all_active(&b);
                }
            }
            g.finish();
        }
    }
}

criterion_group!(benches, cpu, gpu);
criterion_main!(benches);
