//! `quadbatch`: command-line front end (simulate, validate).

use clap::{Parser, Subcommand, ValueEnum};
use quadbatch::validate::{self, Evaluator};
use quadbatch::{
    Backend, Batch, CpuBackend, GpuBackend, Integrator, ModelKind, ParamsA, ReferenceBackend,
    StepConfig,
};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// `print!` that survives a closed stdout (`quadbatch::console::say`).
macro_rules! out {
    ($($t:tt)*) => { quadbatch::console::say(format_args!($($t)*)) };
}

/// `println!` that survives a closed stdout (`quadbatch::console::say`).
macro_rules! outln {
    () => { quadbatch::console::say(format_args!("\n")) };
    ($($t:tt)*) => { quadbatch::console::say(format_args!("{}\n", format_args!($($t)*))) };
}

/// `eprintln!` that survives a closed stderr.
macro_rules! errln {
    ($($t:tt)*) => {{
        let _ = writeln!(std::io::stderr().lock(), $($t)*);
    }};
}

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

/// The engine of `run` and `simulate`: one engine, picked by the library's one rule.
use quadbatch::engine::EngineChoice as EngineArg;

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
    /// Engine: auto = a hardware GPU if there is one, else the CPU.
    #[arg(long, value_enum, default_value_t = EngineArg::Auto, env = "QUADBATCH_BACKEND")]
    backend: EngineArg,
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
    /// Engine (overrides sim.backend): auto = a hardware GPU if there is one, else the CPU.
    #[arg(long, value_enum, env = "QUADBATCH_BACKEND")]
    backend: Option<EngineArg>,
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
        /// Merge shards that leave part of the study out (summary.json then lists the missing
        /// drone ranges); without it such a merge fails naming them.
        #[arg(long)]
        partial: bool,
    },
    /// Draw the figures of a study folder (PNG and SVG into DIR/plots).
    Plot {
        /// Output folder of `quadbatch run`.
        dir: PathBuf,
        /// Trajectory figures of drones whose outcome is `success` only (from
        /// outcomes.parquet): a failure study's survivors.
        #[arg(long)]
        survivors: bool,
        /// Most drones drawn in the trajectory figures (1 to 20).
        #[arg(long, default_value_t = 20)]
        tracks: usize,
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
    /// Measure the stepping API against the built-in PID study of a scenario: the study, the
    /// API flown by the built-in PID, and by caller commands each control period.
    BenchLoop {
        /// The scenario (its dt and control_rate set the physics and command rates).
        scenario: PathBuf,
        /// Drones.
        #[arg(long, default_value_t = 100_000)]
        drones: u64,
        /// Engine: auto, gpu or cpu.
        #[arg(long, value_enum, default_value = "cpu")]
        backend: EngineArg,
        /// Physics step [s] (overrides sim.dt).
        #[arg(long)]
        dt: Option<f64>,
        /// Control (command) rate [Hz] (overrides sim.control_rate).
        #[arg(long)]
        control_rate: Option<f64>,
        /// Duration [s] (overrides sim.duration).
        #[arg(long)]
        duration: Option<f64>,
        /// Rounds: one timed run of each variant per round, in turn (medians reported, ratios to
        /// the study as the median of each round's own).
        #[arg(long, default_value_t = 3)]
        runs: usize,
        /// Variants to time (all when absent): study, builtin, position, thrust_rates.
        #[arg(long, value_delimiter = ',')]
        variants: Vec<String>,
        /// GPU adapter name (substring).
        #[arg(long)]
        adapter: Option<String>,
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
    let choice = match a.backend {
        Some(b) => b,
        None => quadbatch::backend::EngineChoice::parse("sim.backend", &scenario.sim.backend)?,
    };
    let (range, shard) = match &a.shard {
        Some(s) => {
            let (k, m) = mc::parse_shard(s)?;
            (mc::shard_range(plan.drones, k, m)?, Some([k, m]))
        }
        None => (0..plan.drones, None),
    };
    let (engine, why) = quadbatch::engine::Engine::select(choice, a.adapter.as_deref())?;
    if !a.quiet {
        outln!("backend: {why}");
        outln!(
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
    // A bar on stderr counting drones done (a recording run, whose drones advance together,
    // counts drones times the fraction of the run done); indicatif hides it when stderr is no
    // terminal.
    let n = range.end - range.start;
    let bar = if a.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(n);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:32} {percent:>3}% | {pos} of {len} drones | {per_sec} | ETA {eta}",
            )
            .expect("valid template"),
        );
        b
    };
    let extra = serde_json::json!({
        "shard": shard,
        "command_line": std::env::args().collect::<Vec<_>>(),
    });
    let report = mc::run_to_dir(
        &plan,
        &engine,
        &a.out,
        &mc::RunOptions {
            range: range.clone(),
            overwrite: a.overwrite,
            progress: &|done| bar.set_position(done),
            extra,
            cancel: None,
        },
    );
    bar.finish_and_clear();
    let report = report?;
    if !a.quiet {
        out!("{}", mc::output::format_table(&report.summary));
        let n = (range.end - range.start) as f64;
        outln!(
            "simulated in {:.2} s: {:.3e} drone-steps/s ({} drone-steps; {:.3e} nominal N x steps / s)",
            report.sim_seconds,
            report.drone_steps as f64 / report.sim_seconds,
            report.drone_steps,
            n * plan.steps as f64 / report.sim_seconds
        );
        if let Some((path, rows)) = &report.dataset {
            outln!("recorded {rows} rows into {}", path.display());
        }
        outln!("wrote {}", a.out.display());
    }
    if a.plots {
        let files = quadbatch::plot::plot_dir(&a.out)?;
        if !a.quiet {
            outln!(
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
    // Before anything runs on rayon: its threads follow the scheduler's allocation
    // (SLURM_CPUS_PER_TASK) unless RAYON_NUM_THREADS says otherwise.
    if let Err(e) = quadbatch::threads::init_from_env() {
        errln!("error: {e}");
        return ExitCode::from(2);
    }
    // Ctrl-C, SIGTERM (Slurm's scancel, a pod's deletion) or SIGHUP: the runs in progress remove
    // their staging folders (no .partial file stays, earlier results stay untouched), then exit
    // as a shell reports an interrupted command.
    let _ = ctrlc::set_handler(|| {
        quadbatch::mc::output::remove_staging_folders();
        errln!("quadbatch: interrupted; no partial file is left in the output folder");
        std::process::exit(130);
    });
    match run(cli) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            errln!("error: {e}");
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
            let (mut gpu, want_cpu) = match backend {
                BackendArg::Reference => {
                    return Err(quadbatch::Error::InvalidParameter {
                        field: "--backend".into(),
                        value: "reference".into(),
                        reason: "bench measures the f32 engines: gpu, cpu, auto or all".into(),
                    });
                }
                BackendArg::Gpu => (Some(GpuBackend::new(adapter.as_deref())?), false),
                BackendArg::Cpu => (None, true),
                // The one rule of every command: a hardware adapter, else the CPU.
                BackendArg::Auto => {
                    let (engine, why) =
                        quadbatch::engine::Engine::select(EngineArg::Auto, adapter.as_deref())?;
                    outln!("backend: {why}");
                    let g = engine.gpu().cloned().map(GpuBackend::with_context);
                    let cpu = g.is_none();
                    (g, cpu)
                }
                // Every engine there is, a software adapter too.
                BackendArg::All => (
                    GpuBackend::new(adapter.as_deref())
                        .map_err(|e| outln!("gpu: skipped ({e})"))
                        .ok(),
                    true,
                ),
            };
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
                outln!("wrote {}", p.display());
            }
            if let Some(p) = plot {
                quadbatch::bench::plot_svg(&p, &records)?;
                outln!("wrote {}", p.display());
            }
            Ok(true)
        }
        Command::BenchLoop {
            scenario,
            drones,
            backend,
            dt,
            control_rate,
            duration,
            runs,
            variants,
            adapter,
        } => {
            let mut s = quadbatch::scenario::Scenario::load(&scenario)?;
            if let Some(v) = dt {
                s.sim.dt = v;
            }
            if let Some(v) = control_rate {
                s.sim.control_rate = v;
            }
            if let Some(v) = duration {
                s.sim.duration = v;
            }
            s.validate()?;
            let r = quadbatch::bench::measure_loop(
                &s,
                drones,
                backend,
                adapter.as_deref(),
                runs,
                &variants,
            )?;
            quadbatch::bench::print_loop_records(&r);
            Ok(true)
        }
        Command::Run(a) => run_study(a),
        Command::Plot {
            dir,
            survivors,
            tracks,
        } => {
            let options = quadbatch::plot::PlotOptions { survivors, tracks };
            let files = quadbatch::plot::plot_dir_with(&dir, &options)?;
            for f in &files {
                outln!("wrote {}", f.display());
            }
            Ok(true)
        }
        Command::Merge {
            out,
            dirs,
            overwrite,
            partial,
        } => {
            let s = quadbatch::mc::output::merge(&out, &dirs, overwrite, partial)?;
            if let Some(m) = &s.missing_drone_ranges {
                let ranges: Vec<String> = m.iter().map(|[a, b]| format!("{a}..{b}")).collect();
                outln!(
                    "partial merge: drones {} of 0..{} are missing",
                    ranges.join(", "),
                    s.study.drones_total
                );
            }
            out!("{}", quadbatch::mc::output::format_table(&s));
            outln!("wrote {}", out.display());
            Ok(true)
        }
        Command::Check { scenario } => {
            let s = quadbatch::scenario::Scenario::load(&scenario)?;
            // What `run` would refuse (table sizes, impulse rate per tick, tilt limits) too.
            let plan = quadbatch::mc::Plan::new(&s, None, None)?;
            outln!("{}: ok", scenario.display());
            outln!(
                "  sim: model {}, {}, dt {} s, {} s, control {} Hz, {} drones, seed {}",
                s.sim.model,
                s.sim.integrator,
                s.sim.dt,
                s.sim.duration,
                s.sim.control_rate,
                s.sim.drones,
                s.sim.seed
            );
            outln!(
                "  {} physics steps, controller every {} steps, actuators [{}, {}] ({})",
                plan.steps,
                plan.per,
                plan.w_min,
                plan.w_max,
                plan.model.description().input.unit()
            );
            if let Some(r) = &plan.record {
                outln!(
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
            outln!("  drone 0 vehicle: {:?}", d.params);
            outln!("  drone 0 initial state (model A layout): {:?}", d.initial);
            Ok(true)
        }
        Command::Info => {
            let adapters = quadbatch::backend::gpu::list_adapters()?;
            if adapters.is_empty() {
                outln!("no wgpu adapter found: the cpu backend will be used");
            }
            for (k, a) in adapters.iter().enumerate() {
                let i = &a.info;
                outln!("adapter {k}: {}", i.name);
                outln!(
                    "  backend {:?}, type {:?}, vendor {:#06x}, device {:#06x}",
                    i.backend,
                    i.device_type,
                    i.vendor,
                    i.device
                );
                outln!("  driver {} ({})", i.driver, i.driver_info);
                let l = &a.limits;
                outln!(
                    "  limits: max_storage_buffer_binding_size {} B, max_buffer_size {} B, max_compute_workgroups_per_dimension {}, max_compute_invocations_per_workgroup {}, max_storage_buffers_per_shader_stage {}",
                    l.max_storage_buffer_binding_size,
                    l.max_buffer_size,
                    l.max_compute_workgroups_per_dimension,
                    l.max_compute_invocations_per_workgroup,
                    l.max_storage_buffers_per_shader_stage
                );
                outln!("  features: {:?}", a.features);
            }
            outln!("cpu backend: {}", CpuBackend::new().describe());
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
                BackendArg::Auto => auto_gpu(adapter.as_deref())?,
                BackendArg::All => match GpuBackend::new(adapter.as_deref()) {
                    Ok(g) => Some(g),
                    Err(e) => {
                        outln!("gpu: skipped ({e})");
                        None
                    }
                },
            };
            if let Some(g) = &gpu {
                outln!("gpu: {}", g.describe());
            }
            outln!(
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
            outln!(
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
                    outln!("gpu: {}", gpu.describe());
                    evs.push(Box::new(gpu));
                }
                BackendArg::Auto => match auto_gpu(adapter.as_deref())? {
                    Some(gpu) => evs.push(Box::new(gpu)),
                    None => evs.push(Box::new(CpuBackend::new())),
                },
                BackendArg::All => match GpuBackend::new(adapter.as_deref()) {
                    Ok(gpu) => {
                        outln!("gpu: {}", gpu.describe());
                        evs.push(Box::new(gpu));
                    }
                    Err(e) => outln!("gpu: skipped ({e})"),
                },
                _ => {}
            }
            let reports = validate::validate_dir(&golden, &mut evs)?;
            let ok = validate::print_reports(&reports);
            let failed = reports.iter().filter(|r| r.failures > 0).count();
            outln!(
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

/// The GPU backend when the library's rule for `auto` picks the GPU engine (a hardware adapter,
/// or the one named), printing what it picked and why.
fn auto_gpu(adapter: Option<&str>) -> quadbatch::Result<Option<GpuBackend>> {
    let (engine, why) = quadbatch::engine::Engine::select(EngineArg::Auto, adapter)?;
    outln!("backend: {why}");
    Ok(engine.gpu().cloned().map(GpuBackend::with_context))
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
    // An empty batch would print the extremes of nothing (min inf, max -inf).
    if drones == 0 {
        return Err(quadbatch::Error::InvalidParameter {
            field: "--drones".into(),
            value: "0".into(),
            reason: "must be >= 1".into(),
        });
    }
    if steps == 0 {
        return Err(quadbatch::Error::InvalidParameter {
            field: "--steps".into(),
            value: "0".into(),
            reason: "must be >= 1".into(),
        });
    }
    let pa = ParamsA::preset(&args.preset)?;
    let desc = model.description();
    let params = (desc.params.from_a)(&pa);
    let u = [(desc.params.hover_input)(&params); 4];
    let x0 = vec![0.0; model.state_dim()];
    let mut batch = Batch::<f64>::uniform(model, drones, &params, &x0, &u)?;
    // Deterministic spread of initial attitude: up to 0.3 rad of roll and pitch.
    for i in 0..drones {
        let r = |k: u32| quadbatch::rng::uniform_in(args.seed, i as u64, 0, k, -0.3, 0.3);
        let (phi, theta) = (r(0), r(1));
        let x = (desc.compose)(&quadbatch::model::description::StateParts {
            position: [0.0; 3],
            velocity: [0.0; 3],
            euler: (phi, theta, 0.0),
            rates: [0.0; 3],
        });
        batch.set_state(i, &x)?;
    }
    let cfg = StepConfig::new(integrator, dt);
    let (engine, why) = quadbatch::engine::Engine::select(backend, adapter)?;
    outln!("backend: {why}");
    // Timed: the backend's step only (for the GPU, upload and readback included); precision
    // conversions stay outside.
    let (desc, secs, out) = match engine {
        quadbatch::engine::Engine::Reference => {
            let mut b = ReferenceBackend::new();
            let t0 = Instant::now();
            b.step(&mut batch, &cfg, steps)?;
            (b.describe(), t0.elapsed().as_secs_f64(), batch)
        }
        quadbatch::engine::Engine::Gpu(ctx) => {
            let mut g = GpuBackend::with_context(ctx);
            let mut b32 = batch.convert::<f32>()?;
            let t0 = Instant::now();
            g.step(&mut b32, &cfg, steps)?;
            (
                g.describe(),
                t0.elapsed().as_secs_f64(),
                b32.convert::<f64>()?,
            )
        }
        quadbatch::engine::Engine::Cpu => {
            let mut c = CpuBackend::new();
            let mut b32 = batch.convert::<f32>()?;
            let t0 = Instant::now();
            c.step(&mut b32, &cfg, steps)?;
            (
                c.describe(),
                t0.elapsed().as_secs_f64(),
                b32.convert::<f64>()?,
            )
        }
    };
    let z_idx = 2;
    let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..out.len() {
        let z = out.state(i)[z_idx];
        zmin = zmin.min(z);
        zmax = zmax.max(z);
    }
    outln!(
        "{drones} drones x {steps} steps (model {model}, {integrator}, dt {dt} s) on {desc}: {:.3} s, {:.3e} drone-steps/s",
        secs,
        drones as f64 * steps as f64 / secs
    );
    outln!("final altitude coordinate z: min {zmin:.4} m, max {zmax:.4} m");
    for (code, n) in out.status_counts() {
        let name = quadbatch::Status::from_code(code).map_or("unknown", |s| s.step_name());
        outln!("status {name}: {n}");
    }
    Ok(true)
}
