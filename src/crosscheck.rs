//! `quadbatch validate --random`: N random drones on the GPU, the CPU backend and the f64
//! reference, compared element by element.
//!
//! * GPU vs CPU run the same f32 algorithm, so they are compared tightly, per element:
//!   `|g - c| <= K GPU_CPU_RTOL_PER_STEP (dt ACCEL_SCALE + S)` with the scale
//!   `S = max(|g|, |c|) + |g - x0| / margin`: the value itself plus the distance it travelled,
//!   whose increments carry the rounding, amplified near the Euler singularity by
//!   `1 / margin`, `margin = pi/2 - max |theta|` (SPEC 7.3: an absolute error e in theta is a
//!   relative error e / margin in cos theta). For model Q the margin is 1.
//! * A drone that one side froze at the pitch guard while the other went on (or froze a step
//!   later) is a discontinuous decision, not arithmetic error, when its |theta| at the freeze
//!   lies within the f32 budget of the limit: such drones are counted and left out.
//! * Both against the reference with the spec's f32 budget on the mixed metric, per drone and
//!   per state block: `K (F32_PER_STEP_MIXED + F32_DERIV_PER_MARGIN / margin)` (SPEC 7.2: the
//!   rounding of the state update grows about linearly, ~5e-7 per step; SPEC 7.3-7.4: near the
//!   Euler singularity each step adds the derivative's `2e-7 / margin`).

use crate::backend::{Backend, CpuBackend, GpuBackend, ReferenceBackend};
use crate::batch::{Batch, Status, StepConfig};
use crate::error::Result;
use crate::integrator::Integrator;
use crate::model::ModelKind;
use crate::model::description::StateParts;
use crate::params::ParamsA;
use crate::rng::uniform_in;
use crate::validate::{F32_DERIV_PER_MARGIN, F32_PER_STEP_MIXED, abs_diff};

/// Relative GPU-vs-CPU tolerance per step: 8 f32 ulps (2^-23 each). Both run the same
/// operations; they may differ by FMA contraction (one rounding per fused pair) and by
/// division/sqrt, which Vulkan allows to be 2.5 ulp off, in the few operations that feed each
/// state component within one step.
pub const GPU_CPU_RTOL_PER_STEP: f64 = 8.0 * f32::EPSILON as f64;
/// Magnitude of the largest terms summed into one derivative component for the vehicles of
/// [`random_batch`] [m/s^2 or rad/s^2]: thrust/m up to ~4 g, torque/I of a Crazyflie up to
/// ~100 rad/s^2, gyroscopic terms at 20 rad/s rates. A component whose value and travel are
/// both near zero (a cancellation such as `g - F/m`) still carries the rounding of those terms,
/// `GPU_CPU_RTOL_PER_STEP * dt * ACCEL_SCALE` per step: the absolute floor of the bound.
pub const ACCEL_SCALE: f64 = 100.0;

/// Block names per model, in [`ModelKind::blocks`] order (from its description).
pub fn block_names(model: ModelKind) -> Vec<&'static str> {
    model
        .description()
        .block_kinds
        .iter()
        .map(|k| k.name())
        .collect()
}

// Streams of the counter-based RNG used for the random drones.
const S_PARAMS: u32 = 1;
const S_STATE: u32 = 2;
const S_INPUT: u32 = 3;

/// N drones with physical parameters (Crazyflie or F450 class, +-20 % on mass, inertia, arm and
/// rotor coefficients, drag 0..2x), states over wide ranges (pitch up to 1.45 rad, rates up to
/// 20 rad/s: fast spins and near-singular pitch for A and B, any attitude for Q) and inputs
/// within +-20 % of hover speed. Drone i depends only on (seed, i).
pub fn random_batch(model: ModelKind, n: usize, seed: u64) -> Result<Batch<f64>> {
    let desc = model.description();
    let p0 = (desc.params.from_a)(&ParamsA::f450());
    let x0 = vec![0.0; model.state_dim()];
    let mut batch = Batch::<f64>::uniform(model, n, &p0, &x0, &[0.0; 4])?;
    for i in 0..n {
        let d = i as u64;
        let r = |stream: u32, k: u32, lo: f64, hi: f64| uniform_in(seed, d, stream, k, lo, hi);
        let mut pa = if r(S_PARAMS, 0, 0.0, 1.0) < 0.5 {
            ParamsA::crazyflie2()
        } else {
            ParamsA::f450()
        };
        pa.m *= r(S_PARAMS, 1, 0.8, 1.2);
        pa.ixx *= r(S_PARAMS, 2, 0.8, 1.2);
        pa.iyy *= r(S_PARAMS, 3, 0.8, 1.2);
        pa.izz *= r(S_PARAMS, 4, 0.8, 1.2);
        pa.l *= r(S_PARAMS, 5, 0.8, 1.2);
        pa.c_t *= r(S_PARAMS, 6, 0.8, 1.2);
        pa.c_q *= r(S_PARAMS, 7, 0.8, 1.2);
        for k in 0..3 {
            pa.d_v[k] *= r(S_PARAMS, 8 + k as u32, 0.0, 2.0);
        }
        let inertia = [pa.ixx, pa.iyy, pa.izz];
        for (k, (d, i)) in pa.d_omega.iter_mut().zip(inertia).enumerate() {
            *d = r(S_PARAMS, 11 + k as u32, 0.0, 0.1) * i;
        }
        let w_h = pa.hover_speed();
        let w: Vec<f64> = (0..4).map(|k| w_h * r(S_INPUT, k, 0.8, 1.2)).collect();
        let pos: Vec<f64> = (0..3).map(|k| r(S_STATE, k, -50.0, 50.0)).collect();
        let vel: Vec<f64> = (0..3).map(|k| r(S_STATE, 3 + k, -10.0, 10.0)).collect();
        let rates: Vec<f64> = (0..3).map(|k| r(S_STATE, 6 + k, -20.0, 20.0)).collect();
        let phi = r(S_STATE, 9, -3.0, 3.0);
        let psi = r(S_STATE, 10, -3.0, 3.0);
        // Without an Euler singularity, any pitch.
        let theta_max = if desc.pitch_index.is_none() {
            std::f64::consts::FRAC_PI_2
        } else {
            1.45
        };
        let theta = r(S_STATE, 11, -theta_max, theta_max);
        let x = (desc.compose)(&StateParts {
            position: [pos[0], pos[1], pos[2]],
            velocity: [vel[0], vel[1], vel[2]],
            euler: (phi, theta, psi),
            rates: [rates[0], rates[1], rates[2]],
        });
        let u: Vec<f64> = w
            .iter()
            .map(|&w| desc.input.from_speed(w, pa.c_t))
            .collect();
        batch.set_params(i, &(desc.params.from_a)(&pa))?;
        batch.set_state(i, &x)?;
        batch.set_input(i, &u)?;
    }
    Ok(batch)
}

/// N drones near hover for throughput measurements: the per-drone parameters of
/// [`random_batch`], tilts up to 0.2 rad, velocities up to 1 m/s, zero rates and equal motor
/// speeds at each drone's hover: no torque acts, so the attitude holds for any duration and a
/// benchmark never skips frozen drones, while every step still evaluates the full equations.
pub fn benign_batch(model: ModelKind, n: usize, seed: u64) -> Result<Batch<f64>> {
    let mut batch = random_batch(model, n, seed)?;
    for i in 0..n {
        let d = i as u64;
        let r = |k: u32, lo: f64, hi: f64| uniform_in(seed, d, S_STATE + 100, k, lo, hi);
        let p = batch.params(i);
        let (phi, theta, psi) = (r(0, -0.2, 0.2), r(1, -0.2, 0.2), r(2, -3.0, 3.0));
        let vel = [r(3, -1.0, 1.0), r(4, -1.0, 1.0), r(5, -1.0, 1.0)];
        let rates = [0.0; 3];
        let pos = [r(9, -50.0, 50.0), r(10, -50.0, 50.0), r(11, -50.0, 50.0)];
        let spread = [1.0; 4];
        let desc = model.description();
        let x = (desc.compose)(&StateParts {
            position: pos,
            velocity: vel,
            euler: (phi, theta, psi),
            rates,
        });
        let hover = (desc.params.hover_input)(&p);
        let u: Vec<f64> = spread.iter().map(|s| s * hover).collect();
        batch.set_state(i, &x)?;
        batch.set_input(i, &u)?;
    }
    Ok(batch)
}

/// Statistics of one comparison for one state block.
#[derive(Clone, Debug, Default)]
pub struct BlockStats {
    /// Largest error (metric of the comparison).
    pub max: f64,
    /// 99th percentile over drones.
    pub p99: f64,
    /// Drone with the largest error.
    pub worst_drone: usize,
    /// Component index (in the state vector) of that error.
    pub worst_field: usize,
    /// Values compared at the worst element (`a`, `b`).
    pub values: (f64, f64),
    /// Elements (or drones) over the bound.
    pub violations: usize,
}

/// One comparison of two backends over the batch.
#[derive(Clone, Debug)]
pub struct Comparison {
    /// What against what (`gpu vs cpu`).
    pub label: String,
    /// The metric and bound, in words.
    pub metric: String,
    /// Bound per element / drone.
    pub bound: f64,
    /// Per block.
    pub blocks: Vec<BlockStats>,
    /// Drones whose status differs (guard-boundary drones aside).
    pub status_mismatches: usize,
    /// Guard-boundary drones left out of the comparison (module docs).
    pub boundary_excluded: usize,
}

impl Comparison {
    /// True when nothing exceeds the bound and every status agrees.
    pub fn pass(&self) -> bool {
        self.status_mismatches == 0 && self.blocks.iter().all(|b| b.violations == 0)
    }
}

fn percentile99(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() as f64) * 0.99).floor() as usize;
    let k = k.min(v.len() - 1);
    let (_, x, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *x
}

fn compare_status(a: &Batch<f64>, b: &Batch<f64>, excluded: &[bool]) -> usize {
    (0..a.len())
        .filter(|&i| !excluded[i])
        .filter(|&i| a.status(i) != b.status(i) || a.event_step(i) != b.event_step(i))
        .count()
}

/// `pi/2 - max |theta|` over the given states, in (0, 1]; 1 for model Q (no singularity).
fn pitch_margin(model: ModelKind, states: [&[f64]; 3]) -> f64 {
    match model.pitch_index() {
        Some(t) => {
            let th = states.iter().fold(0.0f64, |m, x| m.max(x[t].abs()));
            (std::f64::consts::FRAC_PI_2 - th).clamp(f64::MIN_POSITIVE, 1.0)
        }
        None => 1.0,
    }
}

/// Drone `i` froze at the pitch guard on one side first (or alone) with |theta| within `tol`
/// (relative, floor 1) of `limit`: see the module docs.
fn guard_boundary(a: &Batch<f64>, b: &Batch<f64>, i: usize, limit: f64, tol: f64) -> bool {
    let Some(t) = a.model().pitch_index() else {
        return false;
    };
    if a.status(i) == b.status(i) && a.event_step(i) == b.event_step(i) {
        return false;
    }
    let froze_at = |x: &Batch<f64>| match x.status(i) {
        Status::Active => u32::MAX,
        _ => x.event_step(i),
    };
    let first = if froze_at(a) <= froze_at(b) { a } else { b };
    let th = first.state(i)[t].abs();
    first.status(i) == Status::PitchGuard && th - limit <= tol * th.max(1.0)
}

/// One pass over the drones not `excluded`: `err(i, a_i, b_i)` gives every component's error
/// for drone `i`; per state block the largest, the p99 of the per-drone maxima, the worst
/// element with both values, and the violations: elements above 1 (`drone_bound` = None) or
/// drones whose block maximum exceeds `drone_bound`.
fn block_stats(
    a: &Batch<f64>,
    b: &Batch<f64>,
    excluded: &[bool],
    drone_bound: Option<f64>,
    err: impl Fn(usize, &[f64], &[f64]) -> Vec<f64>,
) -> Vec<BlockStats> {
    let blocks = a.model().blocks();
    let mut stats = vec![BlockStats::default(); blocks.len()];
    let mut worst = vec![-1.0f64; blocks.len()];
    let mut per_drone: Vec<Vec<f64>> = vec![Vec::with_capacity(a.len()); blocks.len()];
    for i in (0..a.len()).filter(|&i| !excluded[i]) {
        let (xa, xb) = (a.state(i), b.state(i));
        let e = err(i, &xa, &xb);
        for (k, r) in blocks.iter().enumerate() {
            let st = &mut stats[k];
            let mut drone_max = 0.0f64;
            for c in r.clone() {
                if drone_bound.is_none() && e[c] > 1.0 {
                    st.violations += 1;
                }
                drone_max = drone_max.max(e[c]);
                if e[c] > worst[k] {
                    worst[k] = e[c];
                    st.worst_drone = i;
                    st.worst_field = c;
                    st.values = (xa[c], xb[c]);
                }
            }
            if drone_bound.is_some_and(|bd| drone_max > bd) {
                st.violations += 1;
            }
            per_drone[k].push(drone_max);
        }
    }
    for (k, st) in stats.iter_mut().enumerate() {
        st.max = worst[k].max(0.0);
        st.p99 = percentile99(std::mem::take(&mut per_drone[k]));
    }
    stats
}

/// Per element, tight: `|a - b| / (K rtol (dt ACCEL_SCALE + S))` (module docs), violation
/// above 1. `start` is the batch before the steps.
pub fn compare_tight(
    label: &str,
    start: &Batch<f64>,
    a: &Batch<f64>,
    b: &Batch<f64>,
    cfg: &StepConfig,
    steps: u32,
) -> Comparison {
    let model = a.model();
    let k = steps.max(1) as f64;
    let rtol = GPU_CPU_RTOL_PER_STEP * k;
    let atol = rtol * cfg.dt * ACCEL_SCALE;
    let boundary_tol = F32_PER_STEP_MIXED * k;
    let excluded: Vec<bool> = (0..a.len())
        .map(|i| guard_boundary(a, b, i, cfg.pitch_limit, boundary_tol))
        .collect();
    let blocks = block_stats(a, b, &excluded, None, |i, xa, xb| {
        let x0 = start.state(i);
        let m = pitch_margin(model, [&x0, xa, xb]);
        (0..xa.len())
            .map(|c| {
                let scale = xa[c].abs().max(xb[c].abs()) + (xa[c] - x0[c]).abs() / m;
                abs_diff(xa[c], xb[c]) / (atol + rtol * scale)
            })
            .collect()
    });
    Comparison {
        label: label.to_string(),
        metric: format!(
            "|a-b| / (K {atol_step:.2e} + K {GPU_CPU_RTOL_PER_STEP:.2e} (max|a|,|b| + |a-x0|/margin)), K = {steps}",
            atol_step = atol / k
        ),
        bound: 1.0,
        blocks,
        status_mismatches: compare_status(a, b, &excluded),
        boundary_excluded: excluded.iter().filter(|&&e| e).count(),
    }
}

/// Per drone and block, the mixed metric against the reference over its bound
/// `K (F32_PER_STEP_MIXED + F32_DERIV_PER_MARGIN / margin)`: the spec's linear f32 growth
/// (SPEC 7.2) plus, each step, the f32 derivative error that the rounding of theta causes near
/// the Euler singularity (SPEC 7.3 and the `2e-7 / margin` term of 7.4), `margin = pi/2 -
/// max |theta|` over start and end (1 for model Q). Violation above 1.
pub fn compare_reference(
    label: &str,
    start: &Batch<f64>,
    a: &Batch<f64>,
    reference: &Batch<f64>,
    cfg: &StepConfig,
    steps: u32,
) -> Comparison {
    let model = a.model();
    let k = steps.max(1) as f64;
    let bound_of = |m: f64| k * (F32_PER_STEP_MIXED + F32_DERIV_PER_MARGIN / m);
    let excluded: Vec<bool> = (0..a.len())
        .map(|i| guard_boundary(a, reference, i, cfg.pitch_limit, F32_PER_STEP_MIXED * k))
        .collect();
    let blocks = block_stats(a, reference, &excluded, Some(1.0), |i, xa, xr| {
        let bound = bound_of(pitch_margin(model, [&start.state(i), xa, xr]));
        let mut e = vec![0.0; xa.len()];
        for r in model.blocks() {
            let scale = xr[r.clone()].iter().fold(1.0f64, |m, v| m.max(v.abs()));
            for c in r.clone() {
                e[c] = abs_diff(xa[c], xr[c]) / scale / bound;
            }
        }
        e
    });
    Comparison {
        label: label.to_string(),
        metric: format!(
            "mixed vs f64 per drone / (K ({F32_PER_STEP_MIXED:.0e} + {F32_DERIV_PER_MARGIN:.0e}/margin)), K = {steps}"
        ),
        bound: 1.0,
        blocks,
        status_mismatches: compare_status(a, reference, &excluded),
        boundary_excluded: excluded.iter().filter(|&&e| e).count(),
    }
}

/// Runs the random cross-check; `gpu` is optional (no adapter).
pub fn run_random(
    model: ModelKind,
    integrator: Integrator,
    n: usize,
    steps: u32,
    dt: f64,
    seed: u64,
    gpu: Option<&mut GpuBackend>,
) -> Result<Vec<Comparison>> {
    // Nothing compared would print PASS for a check that checked nothing.
    if n == 0 {
        return Err(crate::Error::invalid(
            "--random",
            0,
            "must be >= 1 (drones to compare)",
        ));
    }
    if steps == 0 {
        return Err(crate::Error::invalid(
            "--steps",
            0,
            "must be >= 1 (steps to compare)",
        ));
    }
    let cfg = StepConfig::new(integrator, dt);
    cfg.validate()?;
    // Every backend starts from the same f32-rounded values.
    let start32 = random_batch(model, n, seed)?.convert::<f32>()?;
    let start = start32.convert::<f64>()?;
    let mut reference = start.clone();
    ReferenceBackend::new().step(&mut reference, &cfg, steps)?;
    let mut cpu32 = start32.clone();
    CpuBackend::new().step(&mut cpu32, &cfg, steps)?;
    let cpu = cpu32.convert::<f64>()?;
    drop(cpu32);
    let mut out = vec![compare_reference(
        "cpu vs reference",
        &start,
        &cpu,
        &reference,
        &cfg,
        steps,
    )];
    if let Some(g) = gpu {
        let mut gpu32 = start32;
        g.step(&mut gpu32, &cfg, steps)?;
        let gpu = gpu32.convert::<f64>()?;
        drop(gpu32);
        out.insert(
            0,
            compare_tight("gpu vs cpu", &start, &gpu, &cpu, &cfg, steps),
        );
        out.push(compare_reference(
            "gpu vs reference",
            &start,
            &gpu,
            &reference,
            &cfg,
            steps,
        ));
    }
    Ok(out)
}

/// Prints the comparisons; returns true when all pass.
pub fn print_comparisons(model: ModelKind, cmp: &[Comparison]) -> bool {
    let names = block_names(model);
    let fields = model.state_names();
    let mut ok = true;
    for c in cmp {
        crate::console::outln!("{} ({}):", c.label, c.metric);
        crate::console::outln!(
            "  {:<14} {:>10} {:>10} {:>10} {:>10}  worst drone / field: a vs b",
            "block",
            "max",
            "p99",
            "bound",
            "violations"
        );
        for (b, s) in c.blocks.iter().enumerate() {
            crate::console::outln!(
                "  {:<14} {:>10.3e} {:>10.3e} {:>10.3e} {:>10}  drone {} {}: {:.9e} vs {:.9e}",
                names[b],
                s.max,
                s.p99,
                c.bound,
                s.violations,
                s.worst_drone,
                fields[s.worst_field],
                s.values.0,
                s.values.1
            );
        }
        crate::console::outln!(
            "  status mismatches: {}; guard-boundary drones left out: {}",
            c.status_mismatches,
            c.boundary_excluded
        );
        crate::console::outln!("  => {}", if c.pass() { "pass" } else { "FAIL" });
        ok &= c.pass();
    }
    ok
}
