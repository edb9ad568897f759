//! `quadbatch bench`: throughput sweeps over N with every condition recorded. Each figure is
//! the median of several timed runs of K steps on a batch that stays active throughout
//! ([`crate::crosscheck::benign_batch`]); on the GPU, upload and readback are timed apart from
//! the kernels (the batch stays resident between runs).

use crate::backend::{Backend, CpuBackend, GpuBackend};
use crate::batch::{Batch, StepConfig};
use crate::error::{Error, Result};
use crate::integrator::Integrator;
use crate::model::ModelKind;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// One measured size.
#[derive(Clone, Debug, Serialize)]
pub struct BenchRecord {
    /// `cpu` or `gpu`.
    pub backend: String,
    /// Adapter and driver (GPU) or lane width and threads (CPU).
    pub device: String,
    /// Host CPU model.
    pub cpu_model: String,
    /// Model name.
    pub model: String,
    /// Integrator name.
    pub integrator: String,
    /// Arithmetic precision.
    pub precision: String,
    /// Host threads used.
    pub threads: usize,
    /// Drones.
    pub n: usize,
    /// Steps per timed run (substeps per dispatch on the GPU).
    pub steps: u32,
    /// Step [s].
    pub dt: f64,
    /// Timed runs.
    pub runs: usize,
    /// Median drone-steps/s of the step (kernel) time.
    pub drone_steps_per_s: f64,
    /// Slowest run's drone-steps/s.
    pub drone_steps_per_s_min: f64,
    /// Fastest run's drone-steps/s.
    pub drone_steps_per_s_max: f64,
    /// Median step time [s].
    pub step_s_median: f64,
    /// Upload time [s] (GPU), 0 on the CPU.
    pub upload_s: f64,
    /// Readback time [s] (GPU), 0 on the CPU.
    pub readback_s: f64,
}

/// The host CPU's model name, where the OS says.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// CPU time [s] this process's live threads have run so far (user and system), from the
/// scheduler's per-thread counters (`/proc/self/task/*/schedstat`, nanoseconds); `None` where
/// they cannot be read. On a machine shared with other work the wall time of a run swings
/// with the load, its CPU time much less.
pub fn process_cpu_seconds() -> Option<f64> {
    let mut ns = 0u64;
    for t in std::fs::read_dir("/proc/self/task").ok()? {
        let s = std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok()?;
        ns += s.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(ns as f64 * 1e-9)
}

fn batch(model: ModelKind, n: usize) -> Result<Batch<f32>> {
    crate::crosscheck::benign_batch(model, n, 7)?.convert::<f32>()
}

fn check_active(b: &Batch<f32>) -> Result<()> {
    let active = b.status_counts().get(&0).copied().unwrap_or(0);
    if active == b.len() {
        Ok(())
    } else {
        // A frozen drone costs nothing: a figure with frozen drones would overstate speed.
        Err(Error::invalid(
            "bench batch",
            b.len() - active,
            "drones froze during the benchmark",
        ))
    }
}

fn summarize(times: &mut [f64], work: f64) -> (f64, f64, f64, f64) {
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    (
        med,
        work / med,
        work / times[times.len() - 1],
        work / times[0],
    )
}

/// Backend to measure.
#[derive(Debug)]
pub enum Target<'a> {
    /// The CPU backend.
    Cpu(&'a mut CpuBackend),
    /// The GPU backend.
    Gpu(&'a mut GpuBackend),
}

/// Measures `runs` runs of `steps` steps at size `n` (one untimed warm-up run first).
pub fn measure(
    target: &mut Target<'_>,
    model: ModelKind,
    integrator: Integrator,
    n: usize,
    steps: u32,
    dt: f64,
    runs: usize,
) -> Result<BenchRecord> {
    // A median of no run, or of no work, would be a figure nobody measured.
    if runs == 0 {
        return Err(crate::Error::invalid(
            "--runs",
            0,
            "must be >= 1 (timed runs per size)",
        ));
    }
    if n == 0 {
        return Err(crate::Error::invalid(
            "--sizes",
            0,
            "every batch size must be >= 1",
        ));
    }
    if steps == 0 {
        return Err(crate::Error::invalid(
            "--steps",
            0,
            "must be >= 1 (steps per timed run)",
        ));
    }
    let cfg = StepConfig::new(integrator, dt);
    let mut b = batch(model, n)?;
    let work = n as f64 * steps as f64;
    let mut times = Vec::with_capacity(runs);
    let (backend, device, threads, upload_s, readback_s) = match target {
        Target::Cpu(cpu) => {
            cpu.step(&mut b, &cfg, steps)?;
            for _ in 0..runs {
                let t = Instant::now();
                cpu.step(&mut b, &cfg, steps)?;
                times.push(t.elapsed().as_secs_f64());
            }
            ("cpu", cpu.describe(), cpu.threads(), 0.0, 0.0)
        }
        Target::Gpu(gpu) => {
            let t = Instant::now();
            let mut resident = gpu.upload(&b)?;
            let upload_s = t.elapsed().as_secs_f64();
            gpu.step_resident(&mut resident, &cfg, steps)?;
            for _ in 0..runs {
                let t = Instant::now();
                gpu.step_resident(&mut resident, &cfg, steps)?;
                times.push(t.elapsed().as_secs_f64());
            }
            let t = Instant::now();
            gpu.download(&resident, &mut b)?;
            let readback_s = t.elapsed().as_secs_f64();
            (
                "gpu",
                gpu.describe(),
                rayon::current_num_threads(),
                upload_s,
                readback_s,
            )
        }
    };
    check_active(&b)?;
    let (med, rate, lo, hi) = summarize(&mut times, work);
    Ok(BenchRecord {
        backend: backend.into(),
        device,
        cpu_model: cpu_model(),
        model: model.name().into(),
        integrator: integrator.name().into(),
        precision: "f32".into(),
        threads,
        n,
        steps,
        dt,
        runs,
        drone_steps_per_s: rate,
        drone_steps_per_s_min: lo,
        drone_steps_per_s_max: hi,
        step_s_median: med,
        upload_s,
        readback_s,
    })
}

/// Prints records as a table.
pub fn print_records(records: &[BenchRecord]) {
    if let Some(r) = records.first() {
        crate::console::outln!(
            "model {}, {}, dt {} s, {}, host CPU {}",
            r.model,
            r.integrator,
            r.dt,
            r.precision,
            r.cpu_model
        );
    }
    crate::console::outln!(
        "{:<4} {:>10} {:>6} {:>5} {:>13} {:>23} {:>10} {:>9} {:>9}  device",
        "be",
        "N",
        "K",
        "runs",
        "median /s",
        "min - max /s",
        "step [s]",
        "up [s]",
        "down [s]"
    );
    for r in records {
        crate::console::outln!(
            "{:<4} {:>10} {:>6} {:>5} {:>13.3e} {:>11.3e} - {:>9.3e} {:>10.4} {:>9.4} {:>9.4}  {} ({} threads)",
            r.backend,
            r.n,
            r.steps,
            r.runs,
            r.drone_steps_per_s,
            r.drone_steps_per_s_min,
            r.drone_steps_per_s_max,
            r.step_s_median,
            r.upload_s,
            r.readback_s,
            r.device,
            r.threads
        );
    }
}

/// Writes records as JSON, to a temporary name first, then renamed: never half-written.
pub fn write_json(path: &Path, records: &[BenchRecord]) -> Result<()> {
    let text = serde_json::to_string_pretty(records).map_err(|e| Error::Json {
        path: path.into(),
        reason: e.to_string(),
    })?;
    let tmp = path.with_extension("json.partial");
    std::fs::write(&tmp, text).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Draws throughput against N (log-log), one line per backend, as SVG; written to a temporary
/// name, then renamed.
pub fn plot_svg(path: &Path, records: &[BenchRecord]) -> Result<()> {
    use plotters::prelude::*;
    let err = |e: String| Error::Io {
        path: path.into(),
        source: std::io::Error::other(e),
    };
    crate::plot::register_font()?;
    if records.is_empty() {
        return Err(Error::invalid(
            "--plot",
            path.display(),
            "no records to plot",
        ));
    }
    let (n_lo, n_hi) = records.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), r| {
        (lo.min(r.n as f64), hi.max(r.n as f64))
    });
    let (r_lo, r_hi) = records.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), r| {
        (
            lo.min(r.drone_steps_per_s_min),
            hi.max(r.drone_steps_per_s_max),
        )
    });
    let tmp = path.with_extension("svg.partial");
    {
        let root = SVGBackend::new(&tmp, (900, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let first = &records[0];
        let title = format!(
            "model {}, {}, dt {} s, K = {}, {}",
            first.model, first.integrator, first.dt, first.steps, first.precision
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(
                (n_lo * 0.8..n_hi * 1.25).log_scale(),
                (r_lo * 0.7..r_hi * 1.4).log_scale(),
            )
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("drones N")
            .y_desc("drone-steps / s")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        let mut backends: Vec<&str> = records.iter().map(|r| r.backend.as_str()).collect();
        backends.dedup();
        backends.sort_unstable();
        backends.dedup();
        for (k, b) in backends.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let pts: Vec<(f64, f64)> = records
                .iter()
                .filter(|r| r.backend == *b)
                .map(|r| (r.n as f64, r.drone_steps_per_s))
                .collect();
            let label = records
                .iter()
                .find(|r| r.backend == *b)
                .map_or(b.to_string(), |r| r.device.clone());
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))
                .map_err(|e| err(e.to_string()))?;
        }
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.9))
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// One timed variant of [`measure_loop`].
#[derive(Clone, Debug, Serialize)]
pub struct LoopRecord {
    /// What ran: `study` (the built-in PID study, each lane group start to end), `sim builtin`
    /// (the stepping API with the built-in PID), `sim position` / `sim thrust_rates` (caller
    /// commands each control period).
    pub variant: String,
    /// Engine description.
    pub device: String,
    /// Host CPU model.
    pub cpu_model: String,
    /// Drones.
    pub n: u64,
    /// Physics steps of the run.
    pub steps: u32,
    /// Physics step [s].
    pub dt: f64,
    /// Physics steps per control period.
    pub per: u32,
    /// Timed runs.
    pub runs: usize,
    /// Median drone-steps/s (`n * steps / wall time`).
    pub drone_steps_per_s: f64,
    /// Slowest run.
    pub drone_steps_per_s_min: f64,
    /// Fastest run.
    pub drone_steps_per_s_max: f64,
    /// Median drone-steps per CPU-second of the process's threads (`n * steps / CPU time`,
    /// [`process_cpu_seconds`]); `None` where the CPU time cannot be read. Spin-waiting
    /// rayon workers count as CPU time.
    pub drone_steps_per_cpu_s: Option<f64>,
    /// Median over the rounds of the study's wall time over this variant's in the same round
    /// (its throughput against the study's; `None` without a study).
    pub ratio_to_study: Option<f64>,
    /// The same from CPU times (`None` without a study or CPU times).
    pub cpu_ratio_to_study: Option<f64>,
}

/// Times the built-in PID study of `scenario` against the stepping API flown by the built-in
/// PID and by caller commands (position setpoints at the task's point, and hover thrust with
/// zero body rates), each `runs` times on one engine. The caller's own work is part of the
/// loop's time: writing each drone's command every control period. The variants take turns,
/// one run of each per round, so that a change of the machine's load between rounds moves
/// every variant of a round alike; the ratios to the study are medians over the rounds of the
/// round's own ratio.
pub fn measure_loop(
    scenario: &crate::scenario::Scenario,
    drones: u64,
    choice: crate::backend::EngineChoice,
    adapter: Option<&str>,
    runs: usize,
    variants: &[String],
) -> Result<Vec<LoopRecord>> {
    use crate::mc::{ActionKind, Plan};
    use crate::sim::{Sim, SimOptions};
    if runs == 0 {
        return Err(Error::invalid("--runs", 0, "must be >= 1"));
    }
    let kinds = [
        ActionKind::Builtin,
        ActionKind::Position,
        ActionKind::ThrustRates,
    ];
    for v in variants {
        if v != "study" && !kinds.iter().any(|k| k.name() == v) {
            return Err(Error::invalid(
                "--variants",
                v,
                "known: study, builtin, position, thrust_rates",
            ));
        }
    }
    let wanted = |name: &str| variants.is_empty() || variants.iter().any(|v| v == name);
    // `None` is the study.
    let chosen: Vec<Option<ActionKind>> = std::iter::once(None)
        .filter(|_| wanted("study"))
        .chain(kinds.into_iter().filter(|k| wanted(k.name())).map(Some))
        .collect();
    let (engine, why) = crate::engine::Engine::select(choice, adapter)?;
    let plan = Plan::new(scenario, Some(drones), None)?;
    let work = drones as f64 * plan.steps as f64;
    let periods = plan.steps.div_ceil(plan.per);
    let (vehicle, _) = plan.control();
    let hover_thrust = (vehicle.params.m * vehicle.params.g) as f32;
    let setpoint = match &plan.task {
        Some(t) => [t.points[0][0], t.points[0][1], t.points[0][2], t.yaw].map(|v| v as f32),
        None => [0.0, 0.0, -10.0, 0.0],
    };
    // CPU seconds since `c0`.
    let cpu_since = |c0: Option<f64>| Some(process_cpu_seconds()? - c0?);
    // One timed run of a variant: wall and CPU seconds.
    let run = |kind: Option<ActionKind>| -> Result<(f64, Option<f64>)> {
        let Some(kind) = kind else {
            let c0 = process_cpu_seconds();
            let t = Instant::now();
            engine.run(&plan, 0..drones, &|_| {}, None)?;
            return Ok((t.elapsed().as_secs_f64(), cpu_since(c0)));
        };
        let opts = SimOptions {
            drones: Some(drones),
            actions: kind,
            ..SimOptions::default()
        };
        let mut sim = Sim::with_engine(scenario, &opts, engine.clone())?;
        let mut actions = vec![0f32; sim.action_len()];
        let c0 = process_cpu_seconds();
        let t = Instant::now();
        for _ in 0..periods {
            // The caller writes every drone's command each period, as a policy would; as
            // fixed-size rows, one store each (a `copy_from_slice` per drone called `memcpy`
            // per drone: ~4 % of a call's CPU time on the calling thread alone).
            let (rows, _) = actions.as_chunks_mut::<{ crate::mc::ACTION_WIDTH }>();
            for a in rows {
                match kind {
                    ActionKind::Position => *a = setpoint,
                    ActionKind::ThrustRates => *a = [hover_thrust, 0.0, 0.0, 0.0],
                    _ => {}
                }
            }
            sim.step(&actions)?;
        }
        Ok((t.elapsed().as_secs_f64(), cpu_since(c0)))
    };
    // Per variant, per round.
    let mut wall = vec![Vec::with_capacity(runs); chosen.len()];
    let mut cpu = vec![Vec::with_capacity(runs); chosen.len()];
    for _ in 0..runs {
        for (v, &kind) in chosen.iter().enumerate() {
            let (w, c) = run(kind)?;
            wall[v].push(w);
            cpu[v].push(c);
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // Median over the rounds of the study's time over the variant's (`None` without a study
    // or a time).
    let study = chosen.iter().position(Option::is_none);
    let paired = |base: Option<&Vec<Option<f64>>>, own: &[Option<f64>]| {
        let r: Option<Vec<f64>> = base?
            .iter()
            .zip(own)
            .map(|(&b, &o)| Some(b? / o?))
            .collect();
        Some(median(r?))
    };
    let wall_some: Vec<Vec<Option<f64>>> = wall
        .iter()
        .map(|w| w.iter().copied().map(Some).collect())
        .collect();
    Ok(chosen
        .iter()
        .enumerate()
        .map(|(v, kind)| {
            let cpu_all: Option<Vec<f64>> = cpu[v].iter().copied().collect();
            LoopRecord {
                variant: kind.map_or("study".into(), |k| format!("sim {}", k.name())),
                device: why.clone(),
                cpu_model: cpu_model(),
                n: drones,
                steps: plan.steps,
                dt: plan.dt,
                per: plan.per,
                runs,
                drone_steps_per_s: work / median(wall[v].clone()),
                drone_steps_per_s_min: work / wall[v].iter().copied().fold(0.0, f64::max),
                drone_steps_per_s_max: work / wall[v].iter().copied().fold(f64::MAX, f64::min),
                drone_steps_per_cpu_s: cpu_all.map(|c| work / median(c)),
                ratio_to_study: paired(study.map(|s| &wall_some[s]), &wall_some[v]),
                cpu_ratio_to_study: paired(study.map(|s| &cpu[s]), &cpu[v]),
            }
        })
        .collect())
}

/// Prints [`measure_loop`]'s records, each with its ratios to the study where it was measured.
pub fn print_loop_records(records: &[LoopRecord]) {
    let Some(base) = records.first() else {
        return;
    };
    crate::console::say(format_args!(
        "{} drones, {} steps of {} s, {} physics steps per control period, {} rounds; {}; CPU {}\n",
        base.n, base.steps, base.dt, base.per, base.runs, base.device, base.cpu_model
    ));
    for r in records {
        let ratio = r
            .ratio_to_study
            .map_or(String::new(), |x| format!(", {x:.2}x the study"));
        let cpu = r.drone_steps_per_cpu_s.map_or(String::new(), |c| {
            let ratio = r
                .cpu_ratio_to_study
                .map_or(String::new(), |x| format!(", {x:.2}x"));
            format!("; {c:.3e} per CPU-second{ratio}")
        });
        crate::console::say(format_args!(
            "{:>18}: {:.3e} drone-steps/s (min {:.3e}, max {:.3e}){ratio}{cpu}\n",
            r.variant, r.drone_steps_per_s, r.drone_steps_per_s_min, r.drone_steps_per_s_max,
        ));
    }
}
