//! 10 000 F450-class drones with +-20 % mass, all commanded with the nominal hover speed for
//! 2 s on the best backend: heavier vehicles sink, lighter ones climb. Prints the altitude
//! change against the mass ratio, which for constant thrust is
//! `dz = (g - 4 c_T w_h^2 / m) t^2 / 2` (z down) without drag.
//!
//! `cargo run --release --example mass_spread`

use quadbatch::{
    Backend, Batch, CpuBackend, GpuBackend, Integrator, ModelKind, ParamsA, StepConfig,
};

fn main() -> quadbatch::Result<()> {
    let nominal = ParamsA::f450();
    let w_h = nominal.hover_speed();
    let n = 10_000;
    let x0 = [0.0; 13];
    let mut x0q = x0;
    x0q[9] = 1.0; // identity quaternion [qx, qy, qz, qw]
    let mut batch = Batch::<f32>::uniform(ModelKind::Q, n, &nominal.to_array(), &x0q, &[w_h; 4])?;
    let ratio = |i: usize| 0.8 + 0.4 * i as f64 / (n - 1) as f64;
    for i in 0..n {
        let mut p = nominal;
        p.m *= ratio(i);
        p.d_v = [0.0; 3];
        batch.set_params(i, &p.to_array())?;
    }
    let cfg = StepConfig::new(Integrator::Rk4, 1e-3);
    match GpuBackend::new(None) {
        Ok(mut gpu) => {
            println!("backend: {}", gpu.describe());
            gpu.step(&mut batch, &cfg, 2000)?;
        }
        Err(e) => {
            let mut cpu = CpuBackend::new();
            println!("backend: {} ({e})", cpu.describe());
            cpu.step(&mut batch, &cfg, 2000)?;
        }
    }
    let t: f64 = 2.0;
    println!(
        "{:>10} {:>14} {:>14}",
        "m / m0", "dz sim [m]", "dz exact [m]"
    );
    for i in (0..n).step_by(n / 10).chain([n - 1]) {
        let m = nominal.m * ratio(i);
        let exact = (nominal.g - 4.0 * nominal.c_t * w_h * w_h / m) * t * t / 2.0;
        println!(
            "{:>10.3} {:>14.6} {:>14.6}",
            ratio(i),
            batch.state(i)[2],
            exact
        );
    }
    Ok(())
}
