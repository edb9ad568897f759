//! Your own controller in the loop: a PD hover law written here, on collective thrust and body
//! rates, flies 10 000 randomised f450s (`scenarios/robustness_f450.toml`: mass, inertia, arm,
//! rotor coefficients and drag spread, gusts, a spread of initial states) through the stepping
//! API, and its success probability is printed next to the built-in PID's on the same drones.
//!
//! ```text
//! cargo run --release --example custom_controller [-- DRONES]
//! QUADBATCH_BACKEND=cpu cargo run --release --example custom_controller
//! ```
//!
//! The engine is the best one found (a hardware GPU, else the CPU), or the one
//! `QUADBATCH_BACKEND` names, as for the command line.

use quadbatch::backend::EngineChoice;
use quadbatch::mc::{Status, stats};
use quadbatch::scenario::Scenario;
use quadbatch::sim::{ActionKind, Sim, SimOptions};
use quadbatch::view::DroneState;
use rayon::prelude::*;

/// Gains of the PD law: position [1/s^2], velocity [1/s], tilt [1/s], yaw [1/s].
const KP: f64 = 4.0;
const KD: f64 = 3.0;
const K_TILT: f64 = 8.0;
const K_YAW: f64 = 2.0;

/// Collective thrust [N] and FRD body rates [rad/s] that bring a drone of nominal mass `m`
/// [kg] back to `target` (NED [m]) at yaw 0.
fn pd_hover(s: &DroneState, target: glam::DVec3, m: f64, g: f64) -> [f32; 4] {
    // Wanted acceleration, NED (z down), then the specific force the rotors must give: thrust
    // acts along -z_B, so the body z axis must point along `g e3 - a`.
    let a = (target - s.position) * KP - s.velocity * KD;
    let mut f = glam::DVec3::new(0.0, 0.0, g) - a;
    // Never ask for less than a tenth of the weight, nor for a tilt beyond ~35 degrees.
    f.z = f.z.max(0.1 * g);
    let horiz = f.truncate().length();
    let max_h = f.z * 0.7;
    if horiz > max_h {
        let k = max_h / horiz;
        f.x *= k;
        f.y *= k;
    }
    let b3 = s.attitude * glam::DVec3::Z;
    let b3_want = f.normalize();
    // Rotate b3 onto b3_want: the inertial angular velocity K (b3 x b3_want), in body axes.
    let w = s.attitude.inverse() * (b3.cross(b3_want) * K_TILT);
    let (_, _, yaw) = s.euler();
    let thrust = m * f.dot(b3);
    [thrust as f32, w.x as f32, w.y as f32, (-K_YAW * yaw) as f32]
}

fn run() -> quadbatch::Result<()> {
    let drones: u64 = match std::env::args().nth(1) {
        Some(a) => a.parse().map_err(|_| quadbatch::Error::InvalidParameter {
            field: "DRONES".into(),
            value: a.clone(),
            reason: "expected a count of drones".into(),
        })?,
        None => 10_000,
    };
    let backend = match std::env::var("QUADBATCH_BACKEND") {
        Ok(v) => EngineChoice::parse("QUADBATCH_BACKEND", &v)?,
        Err(_) => EngineChoice::Auto,
    };
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/robustness_f450.toml");
    let scenario = Scenario::load(&path)?;
    let opts = SimOptions {
        drones: Some(drones),
        backend,
        actions: ActionKind::ThrustRates,
        ..SimOptions::default()
    };
    let mut sim = Sim::new(&scenario, &opts)?;
    println!(
        "{} drones of {} on {}",
        sim.len(),
        path.display(),
        sim.describe()
    );
    let (vehicle, _) = sim.plan().control();
    let (m, g) = (vehicle.params.m, vehicle.params.g);
    let target = glam::DVec3::new(0.0, 0.0, -10.0);
    let model = sim.model();
    let periods = sim.episode_steps().div_ceil(sim.steps_per_period());
    let t = std::time::Instant::now();
    let mut actions = vec![0f32; sim.action_len()];
    for _ in 0..periods {
        actions
            .par_chunks_mut(4)
            .zip(sim.state().par_chunks(sim.state_dim()))
            .for_each(|(a, x)| {
                let x: Vec<f64> = x.iter().map(|&v| v as f64).collect();
                // Every model's state has this view; stopped drones ignore their command.
                if let Ok(s) = DroneState::from_state(model, &x) {
                    a.copy_from_slice(&pd_hover(&s, target, m, g));
                }
            });
        sim.step(&actions)?;
    }
    let ours = count(&sim);
    let secs = t.elapsed().as_secs_f64();
    let mut pid = Sim::new(
        &scenario,
        &SimOptions {
            actions: ActionKind::Builtin,
            ..opts
        },
    )?;
    for _ in 0..periods {
        pid.step(&[])?;
    }
    let theirs = count(&pid);
    let n = sim.len() as u64;
    for (name, k) in [
        ("PD on thrust + rates (this example)", ours),
        ("built-in cascaded PID", theirs),
    ] {
        let (lo, hi) = stats::wilson_95(k, n);
        println!(
            "{name:>36}: success {:.4} (95 % CI {lo:.4} - {hi:.4}), {k} of {n}",
            k as f64 / n as f64
        );
    }
    println!(
        "caller loop: {periods} control periods of {:.0} ms in {secs:.1} s",
        sim.control_period() * 1e3
    );
    Ok(())
}

/// Drones whose episode ended with a success.
fn count(sim: &Sim) -> u64 {
    (0..sim.len())
        .filter(|&i| sim.status_of(i) == Status::Success)
        .count() as u64
}

fn main() {
    if let Some((key, value)) = quadbatch::backend::gpu::headless_vulkan_env() {
        // SAFETY: first statement of main, before any thread exists (as the binary does).
        unsafe { std::env::set_var(key, value) };
    }
    if let Err(e) = run() {
        eprintln!("custom_controller: {e}");
        std::process::exit(2);
    }
}
