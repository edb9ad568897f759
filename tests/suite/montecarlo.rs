//! Monte Carlo engine on every backend: the PID holds both presets, a waypoint task converges,
//! a dead rotor crashes the nominal vehicle, reruns and merged shards reproduce summary.json
//! byte for byte, CPU and GPU agree drone by drone, and the files are what they claim.
//!
//! GPU cases run on whatever adapter wgpu finds (lavapipe in CI) and print one line and return
//! without one, unless QUADBATCH_REQUIRE_GPU=1.

use crate::common::{TempDir, context, engines, lock, plan, scenario, sim};
use quadbatch::ModelKind;
use quadbatch::engine::Engine;
use quadbatch::mc::{self, DroneOutcome, Plan, Status, output};
use quadbatch::scenario::{Dist, Scenario};
use std::path::{Path, PathBuf};

fn fixed3(v: [f64; 3]) -> [Dist; 3] {
    v.map(Dist::fixed)
}

/// Position in NED of a final state of `model` (model B is Z up).
fn ned(model: ModelKind, x: &[f64]) -> [f64; 3] {
    match model {
        ModelKind::B => [x[0], -x[1], -x[2]],
        _ => [x[0], x[1], x[2]],
    }
}

const MODELS: [ModelKind; 3] = [ModelKind::Q, ModelKind::A, ModelKind::B];

#[test]
fn pid_holds_both_presets_within_1_cm_for_10_s_on_every_backend_and_model() {
    for (preset, model) in ["f450", "crazyflie2"]
        .into_iter()
        .flat_map(|p| MODELS.map(|m| (p, m)))
    {
        let mut s = scenario(&format!("hover_{preset}.toml"));
        s.sim.model = model;
        // Knock the vehicle off equilibrium so the controller has work to do: body rates and
        // a yaw away from the setpoint.
        s.initial.rates = fixed3([0.1, -0.1, 0.1]);
        s.initial.attitude = fixed3([0.0, 0.0, 0.2]);
        let p = plan(&s, 2);
        assert_eq!(p.steps, 10_000, "10 s at 1 ms");
        for engine in engines() {
            for o in sim(&p, &engine) {
                let name = format!("{preset}, model {model}, on {}", engine.name());
                assert_eq!(o.status, Status::Success, "{name}: {o:?}");
                assert!(o.max_error < 0.01, "{name}: max error {} m", o.max_error);
                // The perturbation is felt: a test that cannot see it could not fail.
                assert!(o.max_error > 1e-4, "{name}: {}", o.max_error);
            }
        }
    }
}

#[test]
fn waypoint_task_converges_on_every_backend_and_model() {
    let text = r#"
[sim]
duration = 15.0
drones = 2
[vehicle]
preset = "f450"
[initial]
position = [0.0, 0.0, -10.0]
[controller]
kind = "pid"
task = { type = "waypoints", points = [[0.0, 0.0, -10.0], [3.0, 0.0, -10.0], [3.0, 3.0, -12.0]], radius = 0.2 }
"#;
    let last = [3.0, 3.0, -12.0];
    for model in MODELS {
        let mut s = Scenario::from_toml(text, "waypoints").expect("valid");
        s.sim.model = model;
        let p = plan(&s, 2);
        for engine in engines() {
            let name = format!("model {model} on {}", engine.name());
            for o in sim(&p, &engine) {
                assert_eq!(o.status, Status::Success, "{name}: {o:?}");
                let x = ned(model, &o.state);
                let d = (0..3).map(|k| (x[k] - last[k]).powi(2)).sum::<f64>().sqrt();
                assert!(d < 0.2, "{name}: ends {d} m from the last waypoint");
            }
        }
    }
}

#[test]
fn rotor_failure_crashes_the_nominal_vehicle_on_every_backend_and_model() {
    for (preset, model) in ["f450", "crazyflie2"]
        .into_iter()
        .flat_map(|p| MODELS.map(|m| (p, m)))
    {
        let mut s = scenario(&format!("rotor_failure_{preset}.toml"));
        s.vehicle.m = None;
        s.sim.model = model;
        let p = plan(&s, 4);
        for engine in engines() {
            for o in sim(&p, &engine) {
                let t = o.event_step as f64 * p.dt;
                let name = format!("{preset}, model {model}, on {}", engine.name());
                assert_ne!(o.status, Status::Success, "{name}");
                // The scenario kills the rotor at t ~ U[2, 4] s: no crash before it.
                assert!(t > 2.0, "{name}: crashed at {t} s");
            }
        }
    }
}

fn statuses_agree(a: &[DroneOutcome], b: &[DroneOutcome]) -> usize {
    assert_eq!(a.len(), b.len(), "same drones");
    a.iter()
        .zip(b)
        .filter(|(x, y)| {
            assert_eq!(x.index, y.index, "index order");
            x.status == y.status
        })
        .count()
}

/// Hover with a spread of initial positions and rates: every drone succeeds.
fn benign() -> Scenario {
    let mut s = scenario("hover_f450.toml");
    s.sim.duration = 4.0;
    let u = |a: f64| Dist::Uniform { min: -a, max: a };
    s.initial.position = [
        u(0.5),
        u(0.5),
        Dist::Uniform {
            min: -10.5,
            max: -9.5,
        },
    ];
    s.initial.rates = [u(0.5), u(0.5), u(0.5)];
    s
}

/// The robustness study plus partial rotor losses, stuck motors on random rotors and random
/// impulses.
fn chaotic() -> Scenario {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/robustness_f450.toml");
    let base = std::fs::read_to_string(&path).expect("read robustness_f450.toml");
    let extra = r#"
[faults]
loss_of_effectiveness = { rotor = "random", time = { dist = "uniform", min = 1.0, max = 3.0 }, probability = 0.5, fraction = { dist = "uniform", min = 0.2, max = 0.9 } }
stuck_motor = { rotor = "random", time = { dist = "uniform", min = 0.5, max = 4.0 }, probability = 0.3 }
"#;
    let impulses = "impulses = { rate = 0.5, force = { dist = \"uniform\", min = 0.5, max = 4.0 }, \
                    torque = { dist = \"lognormal\", median = 0.02, sigma = 0.5 }, duration = 0.1 }\ngusts = {";
    let base = base.replacen("gusts = {", impulses, 1);
    let mut s = Scenario::from_toml(&format!("{base}\n{extra}"), "chaotic").expect("valid");
    s.sim.duration = 5.0;
    s
}

#[test]
fn cpu_and_reference_agree_benign_every_drone_chaotic_99_percent() {
    let p = plan(&benign(), 64);
    let r = sim(&p, &Engine::Reference);
    let c = sim(&p, &Engine::Cpu);
    assert!(
        r.iter().all(|o| o.status == Status::Success),
        "benign: every drone succeeds"
    );
    assert_eq!(statuses_agree(&r, &c), r.len(), "every status agrees");

    let mut s = chaotic();
    s.sim.duration = 3.0;
    let p = plan(&s, 256);
    let r = sim(&p, &Engine::Reference);
    let c = sim(&p, &Engine::Cpu);
    let failed = r.iter().filter(|o| o.status != Status::Success).count();
    let same = statuses_agree(&r, &c);
    println!("chaotic vs f64: {failed} of 256 fail; {same} statuses agree");
    assert!(failed >= 10, "only {failed} failures");
    assert!(same >= 254, "{} of 256 statuses differ", 256 - same);
}

#[test]
fn impulses_push_the_vehicle_on_every_backend() {
    let text = r#"
[sim]
duration = 3.0
drones = 64
[vehicle]
preset = "f450"
[initial]
position = [0.0, 0.0, -10.0]
[disturbances]
impulses = { rate = 2.0, force = { dist = "uniform", min = 2.0, max = 6.0 }, torque = 0.05, duration = 0.2 }
[outcome]
max_position_error = 0.5
"#;
    let s = Scenario::from_toml(text, "impulses").expect("valid");
    let p = plan(&s, 64);
    let mut counts = Vec::new();
    for engine in engines() {
        let out = sim(&p, &engine);
        // Without impulses the nominal hover has no error at all (see the hold test); a push of
        // 2-6 N for 0.2 s moves a 1.2 kg vehicle by decimetres.
        let pushed = out.iter().filter(|o| o.max_error > 0.1).count();
        assert!(
            pushed >= 48,
            "{}: only {pushed} of 64 pushed",
            engine.name()
        );
        counts.push(out.iter().filter(|o| o.status != Status::Success).count());
    }
    assert!(counts[0] > 0, "some pushes exceed the 0.5 m limit");
    for c in &counts[1..] {
        assert!(c.abs_diff(counts[0]) <= 2, "failure counts {counts:?}");
    }
}

#[test]
fn cpu_and_gpu_statuses_agree_benign_every_drone_chaotic_999_per_mille() {
    let Some(ctx) = context() else {
        crate::common::skip(crate::common::NO_ADAPTER);
        return;
    };
    let p = plan(&benign(), 512);
    let c = sim(&p, &Engine::Cpu);
    let g = sim(&p, &Engine::Gpu(ctx.clone()));
    assert_eq!(
        statuses_agree(&c, &g),
        c.len(),
        "benign: every status agrees"
    );

    for (model, n) in [
        (ModelKind::Q, 4096usize),
        (ModelKind::A, 1024),
        (ModelKind::B, 1024),
    ] {
        let mut s = chaotic();
        s.sim.model = model;
        let p = plan(&s, n as u64);
        let c = sim(&p, &Engine::Cpu);
        let g = sim(&p, &Engine::Gpu(ctx.clone()));
        let failed = c.iter().filter(|o| o.status != Status::Success).count();
        let same = statuses_agree(&c, &g);
        println!("chaotic, model {model}: {failed} of {n} fail on the CPU; {same} statuses agree");
        // The scenario must be chaotic enough to test anything.
        assert!(failed >= n / 100, "model {model}: only {failed} failures");
        assert!(
            same as f64 >= 0.999 * n as f64,
            "model {model}: {} of {n} statuses differ",
            n - same
        );
    }
}

#[test]
fn cpu_grouping_does_not_change_any_bit() {
    // The CPU engine groups drones into SIMD lanes by fault time: a sub-range regroups them.
    let mut s = chaotic();
    s.sim.duration = 1.5;
    let p = plan(&s, 100);
    let whole = quadbatch::engine::cpu::run(&p, 0..100, &|_| {}, None).expect("run");
    let tail = quadbatch::engine::cpu::run(&p, 37..100, &|_| {}, None).expect("run");
    assert_eq!(
        &whole[37..],
        &tail[..],
        "a drone's result does not depend on its lane group"
    );
    assert!(
        whole.iter().enumerate().all(|(i, o)| o.index == i as u64),
        "index order"
    );
}

#[test]
fn gpu_chunking_does_not_change_any_bit() {
    let Some(ctx) = context() else {
        crate::common::skip(crate::common::NO_ADAPTER);
        return;
    };
    let mut s = chaotic();
    s.sim.duration = 1.5;
    let p = plan(&s, 100);
    let _g = lock();
    let whole =
        quadbatch::engine::gpu::run_chunked(&ctx, &p, 0..100, None, &|_| {}, None).expect("run");
    let chunked = quadbatch::engine::gpu::run_chunked(&ctx, &p, 0..100, Some(37), &|_| {}, None)
        .expect("run");
    assert_eq!(
        whole, chunked,
        "outcomes in chunks of 37 equal the single chunk"
    );
    let tail = quadbatch::engine::gpu::run_chunked(&ctx, &p, 60..100, Some(16), &|_| {}, None)
        .expect("run");
    assert_eq!(
        &whole[60..],
        &tail[..],
        "a drone's result does not depend on its slice"
    );
}

fn run_dir(p: &Plan, range: std::ops::Range<u64>, engine: &Engine, dir: &Path) -> PathBuf {
    let _guard = engine.is_gpu().then(lock);
    let opts = mc::RunOptions {
        range,
        overwrite: true,
        ..mc::RunOptions::new(p)
    };
    mc::run_to_dir(p, engine, dir, &opts).unwrap_or_else(|e| panic!("run: {e}"));
    dir.join(output::SUMMARY)
}

#[test]
fn reruns_give_byte_identical_summaries() {
    let mut s = scenario("robustness_f450.toml");
    s.sim.duration = 2.0;
    let p = plan(&s, 96);
    let tmp = TempDir::new("rerun");
    let mut engines = vec![Engine::Cpu];
    if let Some(ctx) = context() {
        engines.push(Engine::Gpu(ctx));
    }
    for engine in &engines {
        let a = run_dir(&p, 0..96, engine, &tmp.path().join("a"));
        let b = run_dir(&p, 0..96, engine, &tmp.path().join("b"));
        let (a, b) = (std::fs::read(a).expect("a"), std::fs::read(b).expect("b"));
        assert!(!a.is_empty(), "summary written");
        assert!(
            a == b,
            "{}: reruns give different summary.json",
            engine.name()
        );
    }
}

fn read_parquet(path: &Path) -> Vec<arrow_array::RecordBatch> {
    let f = std::fs::File::open(path).expect("open parquet");
    parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .expect("parquet")
        .build()
        .expect("reader")
        .collect::<Result<Vec<_>, _>>()
        .expect("batches")
}

fn concat(b: &[arrow_array::RecordBatch]) -> arrow_array::RecordBatch {
    arrow_select::concat::concat_batches(&b[0].schema(), b).expect("concat")
}

#[test]
fn four_merged_shards_equal_the_whole_run() {
    let mut s = scenario("robustness_f450.toml");
    // More drones than one summary block (65 536), so that block sums are merged too.
    s.sim.duration = 0.2;
    let n = 70_003;
    let p = plan(&s, n);
    let tmp = TempDir::new("shards");
    let whole = run_dir(&p, 0..n, &Engine::Cpu, &tmp.path().join("whole"));
    let mut dirs = Vec::new();
    // Merge takes the shards in any order.
    for k in [2, 0, 3, 1] {
        let r = mc::shard_range(n, k, 4).expect("shard");
        let d = tmp.path().join(format!("shard{k}"));
        run_dir(&p, r, &Engine::Cpu, &d);
        dirs.push(d);
    }
    let merged = tmp.path().join("merged");
    output::merge(&merged, &dirs, false, false).expect("merge");
    let (w, m) = (
        std::fs::read_to_string(&whole).expect("whole"),
        std::fs::read_to_string(merged.join(output::SUMMARY)).expect("merged"),
    );
    if w != m {
        let _ = std::fs::write("/tmp/qb_whole.json", &w);
        let _ = std::fs::write("/tmp/qb_merged.json", &m);
    }
    assert!(w == m, "merged summary.json differs from the unsharded one");
    let a = concat(&read_parquet(
        &tmp.path().join("whole").join(output::OUTCOMES),
    ));
    let b = concat(&read_parquet(&merged.join(output::OUTCOMES)));
    assert_eq!(a.num_rows(), n as usize, "one row per drone");
    assert_eq!(a, b, "merged outcome rows equal the unsharded ones");
    check_outcome_encodings(&merged.join(output::OUTCOMES));
    // Shards 2 and 0 leave out shards 1 and 3: refused, naming both ranges ...
    let missing: Vec<[u64; 2]> = [1, 3]
        .map(|k| {
            let r = mc::shard_range(n, k, 4).expect("shard");
            [r.start, r.end]
        })
        .to_vec();
    let err = output::merge(&tmp.path().join("gap"), &dirs[..2], false, false)
        .expect_err("shards 2 and 0 leave a gap");
    for [a, b] in &missing {
        assert!(err.to_string().contains(&format!("{a}..{b}")), "{err}");
    }
    assert!(
        !tmp.path().join("gap").join(output::SUMMARY).exists(),
        "no summary of part of the study"
    );
    // ... and merged with --partial, which the summary says.
    let part = output::merge(&tmp.path().join("gap"), &dirs[..2], false, true).expect("partial");
    assert_eq!(part.missing_drone_ranges.as_deref(), Some(&missing[..]));
    let text = std::fs::read_to_string(tmp.path().join("gap").join(output::SUMMARY)).expect("read");
    assert!(text.contains("missing_drone_ranges"), "{text}");
    assert!(
        !w.contains("missing_drone_ranges"),
        "a complete study's summary lists nothing missing"
    );
}

/// The status names dictionary-encoded, every float column byte-stream split without a
/// dictionary (a dictionary of all-distinct draws is larger than the draws).
fn check_outcome_encodings(path: &Path) {
    use parquet::basic::{Encoding, Type};
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let r = SerializedFileReader::new(f).expect("parquet file");
    let mut floats = 0;
    for g in r.metadata().row_groups() {
        for c in g.columns() {
            let name = c.column_descr().name();
            let encodings: Vec<Encoding> = c.encodings().collect();
            if name == "status" {
                assert!(
                    c.dictionary_page_offset().is_some(),
                    "status names in a dictionary: {encodings:?}"
                );
            } else if c.column_type() == Type::DOUBLE {
                floats += 1;
                assert!(
                    c.dictionary_page_offset().is_none()
                        && encodings.contains(&Encoding::BYTE_STREAM_SPLIT),
                    "{name}: byte-stream split, no dictionary: {encodings:?}"
                );
            }
        }
    }
    assert!(floats > 40, "float columns checked: {floats}");
}

#[test]
fn outcomes_parquet_holds_one_row_per_drone_as_simulated() {
    let mut s = chaotic();
    s.sim.duration = 2.0;
    let p = plan(&s, 50);
    let tmp = TempDir::new("parquet");
    let outcomes = sim(&p, &Engine::Cpu);
    run_dir(&p, 0..50, &Engine::Cpu, tmp.path());
    let b = concat(&read_parquet(&tmp.path().join(output::OUTCOMES)));
    assert_eq!(b.num_rows(), 50, "rows");
    check_outcome_encodings(&tmp.path().join(output::OUTCOMES));
    let col = |name: &str| {
        b.column_by_name(name)
            .unwrap_or_else(|| panic!("column {name}"))
            .clone()
    };
    let index = col("index");
    let index = index
        .as_any()
        .downcast_ref::<arrow_array::UInt64Array>()
        .expect("u64");
    let status = col("status");
    let status = status
        .as_any()
        .downcast_ref::<arrow_array::StringArray>()
        .expect("utf8");
    let fz = col("final_z");
    let fz = fz
        .as_any()
        .downcast_ref::<arrow_array::Float64Array>()
        .expect("f64");
    let mass = col("param_m");
    let mass = mass
        .as_any()
        .downcast_ref::<arrow_array::Float64Array>()
        .expect("f64");
    for (i, o) in outcomes.iter().enumerate() {
        assert_eq!(index.value(i), o.index, "index");
        assert_eq!(status.value(i), o.status.name(), "status of drone {i}");
        assert_eq!(fz.value(i), o.state[2], "final z of drone {i}");
        let m = p.setup(o.index).expect("setup").params.m;
        assert_eq!(mass.value(i), m, "sampled mass of drone {i}");
    }
}

#[test]
fn run_refuses_a_used_folder_and_bad_plans_name_the_field() {
    let s = scenario("hover_f450.toml");
    let p = plan(&s, 4);
    let tmp = TempDir::new("refuse");
    std::fs::write(tmp.path().join("keep.txt"), b"x").expect("write");
    let e = mc::run_to_dir(
        &p,
        &Engine::Cpu,
        tmp.path(),
        &mc::RunOptions {
            range: 0..4,
            overwrite: false,
            ..mc::RunOptions::new(&p)
        },
    )
    .expect_err("non-empty folder without --overwrite");
    assert!(e.to_string().contains("--overwrite"), "{e}");
    assert!(
        !tmp.path().join(output::SUMMARY).exists(),
        "nothing written into a refused folder"
    );

    let mut b = s.clone();
    b.sim.model = ModelKind::A;
    b.outcome.max_tilt = 1.5;
    let e = Plan::new(&b, None, None).expect_err("model a at its singularity");
    assert!(e.to_string().contains("outcome.max_tilt"), "{e}");
    for bad in ["4/4", "1/0", "x/2", "3"] {
        let e = mc::parse_shard(bad).and_then(|(k, m)| mc::shard_range(10, k, m));
        assert!(e.is_err(), "--shard {bad} is refused");
    }
    assert_eq!(mc::shard_range(10, 3, 4).expect("ok"), 7..10, "last shard");
}

#[test]
fn kernel_rng_gives_the_cpu_bits() {
    let Some(ctx) = context() else {
        crate::common::skip(crate::common::NO_ADAPTER);
        return;
    };
    use wgpu::util::DeviceExt;
    let _g = lock();
    let src = format!(
        "{}{}
@group(0) @binding(0) var<storage, read> keys: array<u32>;
@group(0) @binding(1) var<storage, read_write> out: array<u32>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) g: vec3<u32>) {{
    let i = g.x;
    if (i >= arrayLength(&keys)) {{
        return;
    }}
    out[2u * i] = draw_keyed(keys[i], i * 7u);
    out[2u * i + 1u] = bitcast<u32>(normal_keyed(keys[i], i * 3u + 1000000u));
}}",
        quadbatch::engine::gpu::rng_prelude(),
        quadbatch::engine::gpu::RNG_WGSL
    );
    let n = 4096u32;
    let keys: Vec<u32> = (0..n as u64)
        .map(|i| quadbatch::rng::stream_key(11, i * 977, 104))
        .collect();
    let dev = &ctx.device;
    let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("rng test"),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    let pipeline = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("rng test"),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    let kb = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("keys"),
        contents: bytemuck::cast_slice(&keys),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let size = (2 * n * 4) as u64;
    let ob = dev.create_buffer(&wgpu::BufferDescriptor {
        label: Some("out"),
        size,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    let rb = dev.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let bg = ctx.bind_buffers(
        "rng test",
        &pipeline.get_bind_group_layout(0),
        &[("keys", 0), ("out", 1)],
        &[&kb, &ob],
    );
    let mut enc = dev.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(n / 64, 1, 1);
    }
    enc.copy_buffer_to_buffer(&ob, 0, &rb, 0, size);
    let idx = ctx.queue.submit([enc.finish()]);
    rb.map_async(wgpu::MapMode::Read, .., |r| r.expect("map"));
    ctx.wait(idx).expect("wait");
    let got: Vec<u32> = bytemuck::cast_slice(&rb.get_mapped_range(..).expect("view")).to_vec();
    for i in 0..n as usize {
        let c = i as u32;
        assert_eq!(
            got[2 * i],
            quadbatch::rng::draw_keyed(keys[i], c * 7),
            "draw {i}"
        );
        let z = quadbatch::rng::normal_keyed_f32(keys[i], c * 3 + 1_000_000);
        assert_eq!(got[2 * i + 1], z.to_bits(), "normal {i}: {z}");
    }
}

/// An open-loop f450 at rest 10 m up on `model` for `duration` s with `schedule` (TOML).
fn open_loop(model: ModelKind, duration: f64, schedule: &str) -> Plan {
    let text = format!(
        "[sim]\nmodel = \"{model}\"\nintegrator = \"rk4\"\ndt = 0.001\nduration = {duration}\n\
         control_rate = 500.0\ndrones = 3\nseed = 1\n\n[vehicle]\npreset = \"f450\"\n\n\
         [initial]\nposition = [0.0, 0.0, -10.0]\n\n[controller]\nkind = \"open_loop\"\n\
         schedule = {schedule}\n\n[outcome]\nground_altitude = 0.0\nmax_tilt = 1.2\n\
         max_position_error = 1000.0\n"
    );
    let s = Scenario::from_toml(&text, "open loop").unwrap_or_else(|e| panic!("{e}"));
    plan(&s, 3)
}

#[test]
fn open_loop_schedule_flies_through_the_law_registry_on_every_backend_and_model() {
    for model in MODELS {
        // Motors off: a fall from rest, never faster than free fall (drag only slows it), so
        // the ground comes no sooner than sqrt(2 h / g); every engine sees the same crossing
        // up to the step in which the f32 and f64 trajectories cross z = 0.
        let p = open_loop(model, 3.0, "[{ t = 0.0, u = [0.0, 0.0, 0.0, 0.0] }]");
        let free_fall = (2.0 * 10.0 / p.nominal.params.g).sqrt();
        let mut steps = Vec::new();
        for engine in engines() {
            for o in sim(&p, &engine) {
                let name = format!("model {model}, on {}", engine.name());
                assert_eq!(o.status, Status::Ground, "{name}");
                let t = o.event_step as f64 * p.dt;
                assert!(t >= free_fall, "{name}: ground at {t} s < {free_fall} s");
                steps.push((name, o.event_step));
            }
        }
        let first = steps[0].1;
        for (name, s) in &steps {
            assert!(
                s.abs_diff(first) <= 1,
                "{name}: ground at step {s}, reference {first}"
            );
        }
        // A second segment from 0.1 s asking far beyond the actuators: clamped to their
        // maximum, whose thrust exceeds the weight, so the drone climbs back above its
        // start within the second (unclamped, 1e9 rad/s would fly it past the 1 km limit
        // in the first step).
        let v = p.nominal;
        let t_max = 4.0 * v.params.c_t * v.w_max * v.w_max;
        let weight = v.params.m * v.params.g;
        let thrust_max = if model == ModelKind::B {
            4.0 * v.w_max
        } else {
            t_max
        };
        assert!(
            thrust_max > 1.5 * weight,
            "model {model}: the preset lifts its weight"
        );
        let p = open_loop(
            model,
            1.0,
            "[{ t = 0.0, u = [0.0, 0.0, 0.0, 0.0] }, { t = 0.1, u = [1e9, 1e9, 1e9, 1e9] }]",
        );
        for engine in engines() {
            for o in sim(&p, &engine) {
                let name = format!("model {model}, on {}", engine.name());
                assert_eq!(o.status, Status::Success, "{name}");
                let z = ned(model, &o.state)[2];
                assert!(z < -10.0, "{name}: ended at z = {z} m, below its start");
            }
        }
    }
}

#[test]
fn cancellable_run_writes_the_same_bytes_and_stops_when_asked() {
    use std::sync::atomic::{AtomicBool, Ordering};
    // 40 000 drones: three slices of the CPU engine (16 384 each), so the sliced path runs.
    let mut s = scenario("robustness_f450.toml");
    s.sim.duration = 0.05;
    let p = plan(&s, 40_000);
    let tmp = TempDir::new("cancel");
    let a = run_dir(&p, 0..40_000, &Engine::Cpu, &tmp.path().join("a"));
    let never = AtomicBool::new(false);
    let b = tmp.path().join("b");
    mc::run_to_dir(
        &p,
        &Engine::Cpu,
        &b,
        &mc::RunOptions {
            overwrite: true,
            cancel: Some(&never),
            ..mc::RunOptions::new(&p)
        },
    )
    .expect("run");
    for f in [output::SUMMARY, output::OUTCOMES] {
        assert_eq!(
            std::fs::read(a.with_file_name(f)).expect("read"),
            std::fs::read(b.join(f)).expect("read"),
            "{f}: slices give the bytes of one run"
        );
    }
    // Stopped from the progress callback during the first slice: an error, nothing published,
    // the earlier results kept.
    let stop = AtomicBool::new(false);
    let e = mc::run_to_dir(
        &p,
        &Engine::Cpu,
        &b,
        &mc::RunOptions {
            overwrite: true,
            progress: &|_| stop.store(true, Ordering::Relaxed),
            cancel: Some(&stop),
            ..mc::RunOptions::new(&p)
        },
    )
    .expect_err("stopped");
    assert!(matches!(e, quadbatch::Error::Interrupted), "{e}");
    assert_eq!(
        std::fs::read(a).expect("read"),
        std::fs::read(b.join(output::SUMMARY)).expect("read"),
        "the earlier summary stays"
    );
    let left: Vec<_> = std::fs::read_dir(&b)
        .expect("dir")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with(".quadbatch.lock"))
        .collect();
    assert_eq!(left.len(), 3, "no staging folder left: {left:?}");
}

/// The robustness study for 2 s with the gust intensity `intensity` [m/s].
fn gusty(intensity: Dist) -> Scenario {
    let mut s = scenario("robustness_f450.toml");
    s.disturbances.gusts.as_mut().expect("gusts").intensity = intensity;
    s.sim.duration = 2.0;
    s
}

#[test]
fn a_drawn_gust_intensity_is_the_one_each_drone_flies_and_reports_on_every_engine() {
    // Each drone of a study with a drawn intensity flies, bit for bit, as the same drone of the
    // study whose intensity is fixed at the value the first reports (every other draw is the
    // same: the intensity has a stream of its own), and not as with another intensity.
    let drawn = plan(&gusty(Dist::Uniform { min: 0.0, max: 3.0 }), 12);
    let tmp = TempDir::new("gust-intensity");
    let summary = crate::common::read_json(&run_dir(&drawn, 0..12, &Engine::Cpu, tmp.path()));
    let sens = summary["sensitivity"].as_array().expect("sensitivity");
    let entry = sens
        .iter()
        .find(|e| e["parameter"] == "disturbances.gusts.intensity")
        .unwrap_or_else(|| panic!("intensity in the sensitivity table: {sens:?}"));
    let bins = entry["bins"].as_array().expect("bins");
    assert_eq!(bins[0]["lo"].as_f64(), Some(0.0), "{entry}");
    assert_eq!(bins[bins.len() - 1]["hi"].as_f64(), Some(3.0), "{entry}");
    let n: u64 = bins
        .iter()
        .map(|b| b["drones"].as_u64().expect("drones"))
        .sum();
    assert_eq!(n, 12, "every drone in a bin");
    let b = concat(&read_parquet(&tmp.path().join(output::OUTCOMES)));
    let col = b
        .column_by_name("gust_intensity")
        .expect("gust_intensity column");
    let reported = col
        .as_any()
        .downcast_ref::<arrow_array::Float64Array>()
        .expect("f64");
    let fixed_plan = plan(&gusty(Dist::fixed(1.0)), 12);
    assert!(!fixed_plan.draws_gust_intensity() && drawn.draws_gust_intensity());
    for engine in engines() {
        let got = sim(&drawn, &engine);
        let mut values = Vec::new();
        for (i, o) in got.iter().enumerate() {
            let v = reported.value(i);
            assert_eq!(v, drawn.setup(i as u64).expect("setup").gust_intensity);
            assert!((0.0..3.0).contains(&v), "drone {i}: {v}");
            values.push(v);
            let one = |value: f64| {
                let p = plan(&gusty(Dist::fixed(value)), 12);
                let _guard = engine.is_gpu().then(lock);
                mc::simulate(&p, i as u64..i as u64 + 1, &engine, &|_| {}, None)
                    .expect("simulate")
                    .remove(0)
            };
            let same = one(v);
            assert_eq!(
                (same.status, &same.state),
                (o.status, &o.state),
                "{} drone {i} with its intensity {v} fixed",
                engine.name()
            );
            assert_ne!(
                one(v + 0.5).state,
                o.state,
                "{} drone {i}: another intensity flies otherwise",
                engine.name()
            );
        }
        values.sort_by(f64::total_cmp);
        values.dedup();
        assert_eq!(values.len(), 12, "every drone draws its own intensity");
    }
}
