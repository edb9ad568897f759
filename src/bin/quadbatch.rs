//! `quadbatch`: command-line front end (simulate, validate).

use clap::{Parser, Subcommand, ValueEnum};
use quadbatch::validate::{self, Evaluator};
use quadbatch::{
    Backend, Batch, CpuBackend, GpuBackend, Integrator, ModelKind, ParamsA, ReferenceBackend,
    StepConfig,
};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "quadbatch",
    version,
    about = "Batched quadrotor simulation on GPU (wgpu) or CPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum BackendArg {
    /// Best available: GPU adapter if any, else the CPU backend.
    Auto,
    /// WGSL kernels on a wgpu adapter.
    Gpu,
    /// f32 SIMD CPU backend.
    Cpu,
    /// f64 nalgebra reference.
    Reference,
    /// Every backend available.
    All,
}

#[derive(clap::Args)]
struct SimulateArgs {
    /// Number of drones.
    #[arg(long, default_value_t = 100_000)]
    drones: usize,
    /// Steps.
    #[arg(long, default_value_t = 1000)]
    steps: u32,
    /// Step [s].
    #[arg(long, default_value_t = 1e-3)]
    dt: f64,
    /// Model: a, b or q.
    #[arg(long, default_value = "q")]
    model: ModelKind,
    /// euler, semi_implicit_euler or rk4.
    #[arg(long, default_value = "rk4")]
    integrator: Integrator,
    /// Vehicle preset: crazyflie2 or f450.
    #[arg(long, default_value = "f450")]
    preset: String,
    /// Seed of the initial attitude spread.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Backend.
    #[arg(long, value_enum, default_value_t = BackendArg::Auto, env = "QUADBATCH_BACKEND")]
    backend: BackendArg,
    /// Adapter name (substring, case-insensitive) for the GPU backend.
    #[arg(long, env = "QUADBATCH_ADAPTER")]
    adapter: Option<String>,
}

#[derive(clap::Args)]
struct RunArgs {
    /// The scenario (TOML, see docs/scenario.md).
    scenario: PathBuf,
    /// Output folder: summary.json, outcomes.parquet, run.json.
    #[arg(long)]
    out: PathBuf,
    /// Drones in the study (overrides sim.drones).
    #[arg(long)]
    drones: Option<u64>,
    /// Seed (overrides sim.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Backend (overrides sim.backend): auto = a hardware GPU if there is one, else the CPU.
    #[arg(long, value_enum, env = "QUADBATCH_BACKEND")]
    backend: Option<BackendArg>,
    /// Adapter name (substring, case-insensitive) for the GPU backend.
    #[arg(long, env = "QUADBATCH_ADAPTER")]
    adapter: Option<String>,
    /// Simulate only shard k of M (k from 0): a contiguous slice of the drone indices.
    #[arg(long)]
    shard: Option<String>,
    /// Replace the results in an existing output folder.
    #[arg(long)]
    overwrite: bool,
    /// Print nothing but errors.
    #[arg(long)]
    quiet: bool,
    /// Record every K-th physics step into a dataset (overrides record.every; adds a
    /// [record] section with every field group when the scenario has none).
    #[arg(long, value_name = "K")]
    record_every: Option<u32>,
    /// Fraction of the drones recorded, a deterministic sample (overrides record.fraction).
    #[arg(long, value_name = "F")]
    record_fraction: Option<f64>,
    /// Dataset format (overrides record.format): trajectories.parquet or trajectories.npz.
    #[arg(long, value_enum)]
    format: Option<FormatArg>,
    /// Draw the figures into OUT/plots afterwards (as `quadbatch plot OUT`).
    #[arg(long)]
    plots: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum FormatArg {
    Parquet,
    Npy,
}

#[derive(Subcommand)]
enum Command {
    /// Run a Monte Carlo study from a scenario file into an output folder.
    Run(RunArgs),
    /// Merge shard folders of one study into OUT (equal to the unsharded run, byte for byte).
    Merge {
        /// Output folder.
        out: PathBuf,
        /// Shard folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Replace the results in an existing output folder.
        #[arg(long)]
        overwrite: bool,
    },
    /// Draw the figures of a study folder (PNG and SVG into DIR/plots).
    Plot {
        /// Output folder of `quadbatch run`.
        dir: PathBuf,
    },
    /// Simulate a batch of drones around hover with randomised initial tilt and print a summary.
    Simulate(SimulateArgs),
    /// Check every oracle-schema JSON file in a folder (`--golden`), or N random drones
    /// element-wise on GPU, CPU and the f64 reference (`--random`).
    Validate {
        /// Folder of golden files; without it (and without --random), the repository's copy
        /// `tests/data/golden` of the checkout the binary was built from.
        #[arg(long, conflicts_with = "random")]
        golden: Option<PathBuf>,
        /// Number of random drones.
        #[arg(long)]
        random: Option<usize>,
        /// Steps for --random.
        #[arg(long, default_value_t = 10)]
        steps: u32,
        /// Step [s] for --random.
        #[arg(long, default_value_t = 1e-3)]
        dt: f64,
        /// Model for --random: a, b or q.
        #[arg(long, default_value = "a")]
        model: ModelKind,
        /// Integrator for --random.
        #[arg(long, default_value = "rk4")]
        integrator: Integrator,
        /// Seed for --random.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Backend(s) to check.
        #[arg(long, value_enum, default_value_t = BackendArg::All, env = "QUADBATCH_BACKEND")]
        backend: BackendArg,
        /// Adapter name (substring, case-insensitive) for the GPU backend.
        #[arg(long, env = "QUADBATCH_ADAPTER")]
        adapter: Option<String>,
    },
    /// List every wgpu adapter with its backend, type, driver, limits and features.
    Info,
    /// Parse and validate a scenario file (errors name the field path); print what it sets.
    Check {
        /// The scenario (TOML, see docs/scenario.md).
        scenario: PathBuf,
    },
    /// Measure throughput (drone-steps/s) against N: median of several runs per size.
    Bench {
        /// Backend: gpu, cpu, or auto/all for both where available.
        #[arg(long, value_enum, default_value_t = BackendArg::All, env = "QUADBATCH_BACKEND")]
        backend: BackendArg,
        /// Model: a, b or q.
        #[arg(long, default_value = "a")]
        model: ModelKind,
        /// Integrator.
        #[arg(long, default_value = "rk4")]
        integrator: Integrator,
        /// Batch sizes, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "1000,10000,100000,1000000"
        )]
        sizes: Vec<usize>,
        /// Steps per timed run (substeps per dispatch on the GPU).
        #[arg(long, default_value_t = 100)]
        steps: u32,
        /// Step [s].
        #[arg(long, default_value_t = 1e-3)]
        dt: f64,
        /// Timed runs per size (the median is reported).
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Write the records as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Draw throughput against N as SVG.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Adapter name (substring, case-insensitive) for the GPU backend.
        #[arg(long, env = "QUADBATCH_ADAPTER")]
        adapter: Option<String>,
    },
}

/// The Monte Carlo engine `backend` names, with its GPU context. `auto` takes a hardware
/// adapter and falls back to the CPU engine, which is faster than a software rasteriser
/// (llvmpipe) on the same cores.
fn pick_engine(
    backend: BackendArg,
    adapter: Option<&str>,
) -> quadbatch::Result<(
    quadbatch::mc::EngineKind,
    Option<quadbatch::backend::gpu::GpuContext>,
    String,
)> {
    use quadbatch::backend::gpu::GpuContext;
    use quadbatch::mc::EngineKind;
    Ok(match backend {
        BackendArg::Reference => (EngineKind::Reference, None, "f64 reference".into()),
        BackendArg::Cpu => (EngineKind::Cpu, None, CpuBackend::new().describe()),
        BackendArg::Gpu => {
            let g = GpuContext::new(adapter)?;
            let d = g.describe();
            (EngineKind::Gpu, Some(g), d)
        }
        BackendArg::Auto | BackendArg::All => match GpuContext::new(adapter) {
            Ok(g) if g.info.device_type != wgpu::DeviceType::Cpu || adapter.is_some() => {
                let d = format!("auto picked {}", g.describe());
                (EngineKind::Gpu, Some(g), d)
            }
            Ok(g) => (
                EngineKind::Cpu,
                None,
                format!(
                    "auto picked {} (the only adapter, {}, is a software one)",
                    CpuBackend::new().describe(),
                    g.info.name
                ),
            ),
            Err(e) => (
                EngineKind::Cpu,
                None,
                format!("auto picked {} (no GPU: {e})", CpuBackend::new().describe()),
            ),
        },
    })
}

fn run_study(a: RunArgs) -> quadbatch::Result<bool> {
    use quadbatch::mc;
    use quadbatch::scenario::{FieldGroup, Record, RecordCompression, RecordFormat};
    let mut scenario = quadbatch::scenario::Scenario::load(&a.scenario)?;
    if a.record_every.is_some() || a.record_fraction.is_some() || a.format.is_some() {
        let mut r = match (scenario.record.take(), a.record_every) {
            (Some(r), _) => r,
            (None, Some(every)) => Record {
                every,
                fraction: 1.0,
                format: RecordFormat::Parquet,
                fields: FieldGroup::ALL.to_vec(),
                compression: RecordCompression::Zstd,
                zstd_level: None,
            },
            (None, None) => {
                return Err(quadbatch::Error::InvalidParameter {
                    field: "--record-every".into(),
                    value: "missing".into(),
                    reason: "the scenario has no [record] section; say how often to record".into(),
                });
            }
        };
        if let Some(k) = a.record_every {
            r.every = k;
        }
        if let Some(f) = a.record_fraction {
            r.fraction = f;
        }
        if let Some(f) = a.format {
            r.format = match f {
                FormatArg::Parquet => RecordFormat::Parquet,
                FormatArg::Npy => RecordFormat::Npy,
            };
        }
        r.validate()?;
        scenario.record = Some(r);
    }
    let plan = mc::Plan::new(&scenario, a.drones, a.seed)?;
    let backend = match a.backend {
        Some(b) => b,
        None => match scenario.sim.backend.as_str() {
            "gpu" => BackendArg::Gpu,
            "cpu" => BackendArg::Cpu,
            "reference" => BackendArg::Reference,
            _ => BackendArg::Auto,
        },
    };
    let range = match &a.shard {
        Some(s) => {
            let (k, m) = mc::parse_shard(s)?;
            mc::shard_range(plan.drones, k, m)?
        }
        None => 0..plan.drones,
    };
    let (engine, ctx, described) = pick_engine(backend, a.adapter.as_deref())?;
    if !a.quiet {
        println!("backend: {described}");
        println!(
            "{}: drones {}..{} of {}, {} steps of {} s ({} s), model {}, {}",
            a.scenario.display(),
            range.start,
            range.end,
            plan.drones,
            plan.steps,
            plan.dt,
            plan.steps as f64 * plan.dt,
            plan.model,
            plan.integrator
        );
    }
    // A bar on stderr counting nominal drone-steps (simulated time, rate, ETA); indicatif
    // hides it when stderr is no terminal.
    let n = range.end - range.start;
    let duration = plan.steps as f64 * plan.dt;
    let bar = if a.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(n * plan.steps as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:32} {percent:>3}% | simulated {sim} | {rate} drone-steps/s | ETA {eta}",
            )
            .expect("valid template")
            .with_key(
                "sim",
                move |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(
                        w,
                        "{:.2} of {duration:.2} s",
                        s.fraction() as f64 * duration
                    );
                },
            )
            .with_key(
                "rate",
                |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.2e}", s.per_sec());
                },
            ),
        );
        b
    };
    let steps = plan.steps as u64;
    let report = mc::run_to_dir(
        &plan,
        range.clone(),
        engine,
        ctx.as_ref(),
        &a.out,
        a.overwrite,
        &|done| bar.set_position(done * steps),
    );
    bar.finish_and_clear();
    let report = report?;
    if !a.quiet {
        print!("{}", mc::output::format_table(&report.summary));
        let n = (range.end - range.start) as f64;
        println!(
            "simulated in {:.2} s: {:.3e} drone-steps/s ({} drone-steps; {:.3e} nominal N x steps / s)",
            report.sim_seconds,
            report.drone_steps as f64 / report.sim_seconds,
            report.drone_steps,
            n * plan.steps as f64 / report.sim_seconds
        );
        if let Some((path, rows)) = &report.dataset {
            println!("recorded {rows} rows into {}", path.display());
        }
        println!("wrote {}", a.out.display());
    }
    if a.plots {
        let files = quadbatch::plot::plot_dir(&a.out)?;
        if !a.quiet {
            println!(
                "drew {} figures into {}",
                files.len(),
                a.out.join("plots").display()
            );
        }
    }
    Ok(true)
}

fn main() -> ExitCode {
    if let Some((key, value)) = quadbatch::backend::gpu::headless_vulkan_env() {
        // SAFETY: first statement of main, before any thread exists, so no other thread can
        // read or write the environment concurrently.
        unsafe { std::env::set_var(key, value) };
    }
    let cli = Cli::parse();
    match run(cli) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> quadbatch::Result<bool> {
    match cli.command {
        Command::Bench {
            backend,
            model,
            integrator,
            sizes,
            steps,
            dt,
            runs,
            json,
            plot,
            adapter,
        } => {
            use quadbatch::bench::{Target, measure};
            let mut records = Vec::new();
            let want_gpu = !matches!(backend, BackendArg::Cpu | BackendArg::Reference);
            let mut gpu = match backend {
                BackendArg::Gpu => Some(GpuBackend::new(adapter.as_deref())?),
                _ if want_gpu => GpuBackend::new(adapter.as_deref())
                    .map_err(|e| println!("gpu: skipped ({e})"))
                    .ok(),
                _ => None,
            };
            let want_cpu = !matches!(backend, BackendArg::Gpu)
                && (backend != BackendArg::Auto || gpu.is_none());
            let mut cpu = CpuBackend::new();
            for &n in &sizes {
                if let Some(g) = gpu.as_mut() {
                    records.push(measure(
                        &mut Target::Gpu(g),
                        model,
                        integrator,
                        n,
                        steps,
                        dt,
                        runs,
                    )?);
                }
                if want_cpu {
                    records.push(measure(
                        &mut Target::Cpu(&mut cpu),
                        model,
                        integrator,
                        n,
                        steps,
                        dt,
                        runs,
                    )?);
                }
            }
            quadbatch::bench::print_records(&records);
            if let Some(p) = json {
                quadbatch::bench::write_json(&p, &records)?;
                println!("wrote {}", p.display());
            }
            if let Some(p) = plot {
                quadbatch::bench::plot_svg(&p, &records)?;
                println!("wrote {}", p.display());
            }
            Ok(true)
        }
        Command::Run(a) => run_study(a),
        Command::Plot { dir } => {
            let files = quadbatch::plot::plot_dir(&dir)?;
            for f in &files {
                println!("wrote {}", f.display());
            }
            Ok(true)
        }
        Command::Merge {
            out,
            dirs,
            overwrite,
        } => {
            let s = quadbatch::mc::output::merge(&out, &dirs, overwrite)?;
            print!("{}", quadbatch::mc::output::format_table(&s));
            println!("wrote {}", out.display());
            Ok(true)
        }
        Command::Check { scenario } => {
            let s = quadbatch::scenario::Scenario::load(&scenario)?;
            // What `run` would refuse (table sizes, impulse rate per tick, tilt limits) too.
            let plan = quadbatch::mc::Plan::new(&s, None, None)?;
            println!("{}: ok", scenario.display());
            println!(
                "  sim: model {}, {}, dt {} s, {} s, control {} Hz, {} drones, seed {}",
                s.sim.model,
                s.sim.integrator,
                s.sim.dt,
                s.sim.duration,
                s.sim.control_rate,
                s.sim.drones,
                s.sim.seed
            );
            println!(
                "  {} physics steps, controller every {} steps, actuators [{}, {}] ({})",
                plan.steps,
                plan.per,
                plan.w_min,
                plan.w_max,
                if plan.model == ModelKind::B {
                    "N"
                } else {
                    "rad/s"
                }
            );
            if let Some(r) = &plan.record {
                println!(
                    "  record: every {} steps ({} samples per drone), fraction {}, {} ({} drones of {}), groups {:?}",
                    r.every,
                    r.samples,
                    r.fraction,
                    r.format.name(),
                    plan.recorded_count(0..plan.drones),
                    plan.drones,
                    r.fields
                );
            }
            let d = plan.setup(0)?;
            println!("  drone 0 vehicle: {:?}", d.params);
            println!("  drone 0 initial state (model A layout): {:?}", d.initial);
            Ok(true)
        }
        Command::Info => {
            let adapters = quadbatch::backend::gpu::list_adapters()?;
            if adapters.is_empty() {
                println!("no wgpu adapter found: the cpu backend will be used");
            }
            for (k, a) in adapters.iter().enumerate() {
                let i = &a.info;
                println!("adapter {k}: {}", i.name);
                println!(
                    "  backend {:?}, type {:?}, vendor {:#06x}, device {:#06x}",
                    i.backend, i.device_type, i.vendor, i.device
                );
                println!("  driver {} ({})", i.driver, i.driver_info);
                let l = &a.limits;
                println!(
                    "  limits: max_storage_buffer_binding_size {} B, max_buffer_size {} B, max_compute_workgroups_per_dimension {}, max_compute_invocations_per_workgroup {}, max_storage_buffers_per_shader_stage {}",
                    l.max_storage_buffer_binding_size,
                    l.max_buffer_size,
                    l.max_compute_workgroups_per_dimension,
                    l.max_compute_invocations_per_workgroup,
                    l.max_storage_buffers_per_shader_stage
                );
                println!("  features: {:?}", a.features);
            }
            println!("cpu backend: {}", CpuBackend::new().describe());
            Ok(true)
        }
        Command::Validate {
            golden: None,
            random: Some(n),
            steps,
            dt,
            model,
            integrator,
            seed,
            backend,
            adapter,
        } => {
            let mut gpu = match backend {
                BackendArg::Cpu | BackendArg::Reference => None,
                BackendArg::Gpu => Some(GpuBackend::new(adapter.as_deref())?),
                BackendArg::Auto | BackendArg::All => match GpuBackend::new(adapter.as_deref()) {
                    Ok(g) => Some(g),
                    Err(e) => {
                        println!("gpu: skipped ({e})");
                        None
                    }
                },
            };
            if let Some(g) = &gpu {
                println!("gpu: {}", g.describe());
            }
            println!(
                "{n} random drones, model {model}, {integrator}, {steps} steps of {dt} s, seed {seed}"
            );
            let t0 = Instant::now();
            let cmp = quadbatch::crosscheck::run_random(
                model,
                integrator,
                n,
                steps,
                dt,
                seed,
                gpu.as_mut(),
            )?;
            let ok = quadbatch::crosscheck::print_comparisons(model, &cmp);
            println!(
                "{:.1} s: {}",
                t0.elapsed().as_secs_f64(),
                if ok { "PASS" } else { "FAIL" }
            );
            Ok(ok)
        }
        Command::Validate {
            golden,
            backend,
            adapter,
            ..
        } => {
            let golden = match golden {
                Some(g) => g,
                None => {
                    let dir = validate::default_golden_dir();
                    if !dir.is_dir() {
                        return Err(quadbatch::Error::InvalidParameter {
                            field: "--golden".into(),
                            value: dir.display().to_string(),
                            reason: "not given, and the repository's copy is missing: give --golden DIR or --random N".into(),
                        });
                    }
                    println!("golden: {}", dir.display());
                    dir
                }
            };
            let mut evs: Vec<Box<dyn Evaluator>> = Vec::new();
            if matches!(backend, BackendArg::Reference | BackendArg::All) {
                evs.push(Box::new(ReferenceBackend::new()));
            }
            if matches!(backend, BackendArg::Cpu | BackendArg::All) {
                evs.push(Box::new(CpuBackend::new()));
            }
            match backend {
                BackendArg::Gpu => {
                    let gpu = GpuBackend::new(adapter.as_deref())?;
                    println!("gpu: {}", gpu.describe());
                    evs.push(Box::new(gpu));
                }
                BackendArg::Auto => match GpuBackend::new(adapter.as_deref()) {
                    Ok(gpu) => {
                        println!("backend: auto picked {}", gpu.describe());
                        evs.push(Box::new(gpu));
                    }
                    Err(e) => {
                        let cpu = CpuBackend::new();
                        println!("backend: auto picked {} (no GPU: {e})", cpu.describe());
                        evs.push(Box::new(cpu));
                    }
                },
                BackendArg::All => match GpuBackend::new(adapter.as_deref()) {
                    Ok(gpu) => {
                        println!("gpu: {}", gpu.describe());
                        evs.push(Box::new(gpu));
                    }
                    Err(e) => println!("gpu: skipped ({e})"),
                },
                _ => {}
            }
            let reports = validate::validate_dir(&golden, &mut evs)?;
            let ok = validate::print_reports(&reports);
            let failed = reports.iter().filter(|r| r.failures > 0).count();
            println!(
                "{} groups, {} failed: {}",
                reports.len(),
                failed,
                if ok { "PASS" } else { "FAIL" }
            );
            Ok(ok)
        }
        Command::Simulate(args) => simulate(&args),
    }
}

fn simulate(args: &SimulateArgs) -> quadbatch::Result<bool> {
    let &SimulateArgs {
        drones,
        steps,
        dt,
        model,
        integrator,
        backend,
        ..
    } = args;
    let adapter = args.adapter.as_deref();
    let pa = ParamsA::preset(&args.preset)?;
    let (params, u): (Vec<f64>, [f64; 4]) = match model {
        ModelKind::A | ModelKind::Q => (pa.to_array().to_vec(), [pa.hover_speed(); 4]),
        ModelKind::B => {
            let pb = pa.to_b();
            (pb.to_array().to_vec(), [pb.hover_thrust(); 4])
        }
    };
    let x0 = vec![0.0; model.state_dim()];
    let mut batch = Batch::<f64>::uniform(model, drones, &params, &x0, &u)?;
    // Deterministic spread of initial attitude: up to 0.3 rad of roll and pitch.
    for i in 0..drones {
        let r = |k: u32| quadbatch::rng::uniform_in(args.seed, i as u64, 0, k, -0.3, 0.3);
        let (phi, theta) = (r(0), r(1));
        let mut x = vec![0.0; model.state_dim()];
        match model {
            ModelKind::A => {
                x[6] = phi;
                x[7] = theta;
            }
            ModelKind::B => {
                x[5] = phi;
                x[4] = theta;
            }
            ModelKind::Q => {
                let q = quadbatch::model::q::quaternion_from_euler(phi, theta, 0.0);
                x[6..10].copy_from_slice(&q);
            }
        }
        batch.set_state(i, &x)?;
    }
    let cfg = StepConfig::new(integrator, dt);
    let mut gpu_error = None;
    let gpu = match backend {
        BackendArg::Gpu => Some(GpuBackend::new(adapter)?),
        BackendArg::Auto | BackendArg::All => GpuBackend::new(adapter)
            .map_err(|e| gpu_error = Some(e))
            .ok(),
        _ => None,
    };
    // Timed: the backend's step only (for the GPU, upload and readback included); precision
    // conversions stay outside.
    let (desc, secs, out) = if backend == BackendArg::Reference {
        let mut b = ReferenceBackend::new();
        println!("backend: {}", b.describe());
        let t0 = Instant::now();
        b.step(&mut batch, &cfg, steps)?;
        (b.describe(), t0.elapsed().as_secs_f64(), batch)
    } else {
        let mut b32 = batch.convert::<f32>()?;
        let (desc, secs) = match gpu {
            Some(mut g) => {
                let auto = if backend == BackendArg::Gpu {
                    ""
                } else {
                    "auto picked "
                };
                println!("backend: {auto}{}", g.describe());
                let t0 = Instant::now();
                g.step(&mut b32, &cfg, steps)?;
                (g.describe(), t0.elapsed().as_secs_f64())
            }
            None => {
                let mut c = CpuBackend::new();
                match &gpu_error {
                    Some(e) => println!("backend: auto picked {} (no GPU: {e})", c.describe()),
                    None => println!("backend: {}", c.describe()),
                }
                let t0 = Instant::now();
                c.step(&mut b32, &cfg, steps)?;
                (c.describe(), t0.elapsed().as_secs_f64())
            }
        };
        (desc, secs, b32.convert::<f64>()?)
    };
    let z_idx = 2;
    let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..out.len() {
        let z = out.state(i)[z_idx];
        zmin = zmin.min(z);
        zmax = zmax.max(z);
    }
    println!(
        "{drones} drones x {steps} steps (model {model}, {integrator}, dt {dt} s) on {desc}: {:.3} s, {:.3e} drone-steps/s",
        secs,
        drones as f64 * steps as f64 / secs
    );
    println!("final altitude coordinate z: min {zmin:.4} m, max {zmax:.4} m");
    for (code, n) in out.status_counts() {
        let name = quadbatch::Status::from_code(code).map_or("unknown", |s| s.name());
        println!("status {name}: {n}");
    }
    Ok(true)
}
