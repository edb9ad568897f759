//! `quadbatch::plot::plot_dir` on a study folder written by the library plus a synthetic
//! `trajectories.parquet`: every figure is there as a decodable PNG and an SVG with its axis
//! labels, missing columns skip their figures, and bad folders give errors naming the file.

use crate::common::TempDir;
use arrow_array::{
    ArrayRef, Float32Array, Float64Array, RecordBatch, UInt8Array, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use quadbatch::Error;
use quadbatch::engine::Engine;
use quadbatch::mc::{self, Plan, output};
use quadbatch::plot::plot_dir;
use quadbatch::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A short robustness study (randomised vehicle and initial states) on the CPU engine, with
/// `extra` TOML appended to the scenario file.
fn study_with(dir: &Path, extra: &str) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/robustness_f450.toml");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut s = Scenario::from_toml(&format!("{text}\n{extra}"), "robustness_f450.toml")
        .unwrap_or_else(|e| panic!("scenario: {e}"));
    s.sim.duration = 0.5;
    let plan = Plan::new(&s, Some(64), None).unwrap_or_else(|e| panic!("plan: {e}"));
    mc::run_to_dir(
        &plan,
        &Engine::Cpu,
        dir,
        &mc::RunOptions {
            range: 0..64,
            overwrite: true,
            ..mc::RunOptions::new(&plan)
        },
    )
    .unwrap_or_else(|e| panic!("run: {e}"));
}

fn study(dir: &Path) {
    study_with(dir, "");
}

/// Which optional column groups the synthetic file carries.
struct Columns {
    position: bool,
    tilt: bool,
}

/// Five drones on helices of different radii, 200 samples at 10 ms, rows ordered by step
/// then drone as the recorder writes them; drone 3 hits the ground at sample 120 and is
/// frozen there. Small row groups, so the reader crosses several.
fn write_trajectories(path: &Path, cols: &Columns) {
    const DRONES: u64 = 5;
    const SAMPLES: u32 = 200;
    let crash = |d: u64, k: u32| d == 3 && k >= 120;
    let mut step = Vec::new();
    let mut time = Vec::new();
    let mut drone = Vec::new();
    let mut status = Vec::new();
    let (mut n, mut e, mut dn, mut tilt) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 0..SAMPLES {
        for d in 0..DRONES {
            // Drone 3 keeps its state from the event on, as the engines freeze it.
            let kk = if crash(d, k) { 120 } else { k };
            let t = f64::from(kk) * 0.01;
            let r = 1.0 + d as f64 * 0.5;
            let w = 2.0 + d as f64 * 0.3;
            step.push(k * 10);
            time.push(f64::from(k) * 0.01);
            drone.push(d);
            status.push(if crash(d, k) { 2u8 } else { 0 });
            n.push((r * (w * t).cos()) as f32);
            e.push((r * (w * t).sin()) as f32);
            // Drone 3 falls and touches the ground at 1.2 s.
            let alt = if d == 3 {
                10.0 * (1.0 - (t / 1.2).powi(2))
            } else {
                10.0 + 0.5 * d as f64 * t
            };
            dn.push(-alt as f32);
            tilt.push((0.05 + 0.02 * d as f64 + 0.01 * (5.0 * t).sin()) as f32);
        }
    }
    let mut fields = vec![
        Field::new("step", DataType::UInt32, false),
        Field::new("time_s", DataType::Float64, false),
        Field::new("drone", DataType::UInt64, false),
        Field::new("status", DataType::UInt8, false),
    ];
    let mut arrays: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from(step)),
        Arc::new(Float64Array::from(time)),
        Arc::new(UInt64Array::from(drone)),
        Arc::new(UInt8Array::from(status)),
    ];
    let mut f32_col = |name: &str, v: Vec<f32>| {
        fields.push(Field::new(name, DataType::Float32, false));
        arrays.push(Arc::new(Float32Array::from(v)));
    };
    if cols.position {
        f32_col("pos_n", n);
        f32_col("pos_e", e);
        f32_col("pos_d", dn);
    }
    if cols.tilt {
        f32_col("tilt", tilt);
    }
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), arrays).expect("batch");
    let props = WriterProperties::builder()
        .set_max_row_group_row_count(Some(128))
        .build();
    let file = std::fs::File::create(path).expect("create trajectories");
    let mut w = ArrowWriter::try_new(file, schema, Some(props)).expect("writer");
    w.write(&batch).expect("write");
    w.close().expect("close");
}

fn names(paths: &[PathBuf]) -> Vec<String> {
    let mut v: Vec<String> = paths
        .iter()
        .map(|p| {
            p.file_name()
                .expect("file name")
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    v.sort();
    v
}

/// Asserts `path` is a 1024x640 PNG that is not blank.
fn check_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
        "{}: PNG signature",
        path.display()
    );
    let mut reader = png::Decoder::new(bytes.as_slice())
        .read_info()
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!((info.width, info.height), (1024, 640), "{}", path.display());
    let inked = buf[..info.buffer_size()]
        .chunks(3)
        .filter(|p| p.iter().any(|&c| c < 200))
        .count();
    // Text, axes and data: well over the few hundred pixels of a frame alone.
    assert!(inked > 5000, "{}: only {inked} dark pixels", path.display());
}

fn svg(dir: &Path, name: &str) -> String {
    let p = dir.join("plots").join(format!("{name}.svg"));
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn plot_dir_draws_every_figure_as_png_and_svg() {
    let tmp = TempDir::new("plot");
    let dir = tmp.path();
    study(dir);
    write_trajectories(
        &dir.join("trajectories.parquet"),
        &Columns {
            position: true,
            tilt: true,
        },
    );
    let written = plot_dir(dir).unwrap_or_else(|e| panic!("plot_dir: {e}"));

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(output::SUMMARY)).expect("summary"))
            .expect("summary json");
    let params = summary["sensitivity"]
        .as_array()
        .expect("sensitivity")
        .len();
    assert!(
        params > 10,
        "the robustness study randomises many parameters"
    );
    let got = names(&written);
    for n in [
        "trajectories_top",
        "altitude",
        "tilt",
        "success_vs_vehicle.m",
        "success_vs_vehicle.D_v_0",
    ] {
        for ext in ["png", "svg"] {
            assert!(got.contains(&format!("{n}.{ext}")), "{n}.{ext} in {got:?}");
        }
    }
    for m in [
        "rms_position_error_m",
        "max_position_error_m",
        "max_tilt_rad",
    ] {
        assert!(
            got.contains(&format!("hist_{m}.png")),
            "hist_{m} in {got:?}"
        );
    }
    let success = got.iter().filter(|n| n.starts_with("success_vs_")).count();
    assert_eq!(
        success,
        2 * params,
        "one figure per randomised parameter: {got:?}"
    );

    for p in &written {
        assert!(p.starts_with(dir.join("plots")), "{}", p.display());
        let len = std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "{} is empty", p.display());
        match p.extension().and_then(|e| e.to_str()) {
            Some("png") => check_png(p),
            Some("svg") => {
                let s = std::fs::read_to_string(p).expect("svg");
                assert!(s.starts_with("<svg"), "{}", p.display());
            }
            e => panic!("unexpected file {} ({e:?})", p.display()),
        }
    }
    let leftovers: Vec<_> = std::fs::read_dir(dir.join("plots"))
        .expect("plots")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".partial"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");

    // Axis labels name quantity and unit.
    for (fig, labels) in [
        ("trajectories_top", &["east [m]", "north [m]"][..]),
        ("altitude", &["time [s]", "altitude [m]"]),
        ("tilt", &["time [s]", "tilt [deg]"]),
        (
            "success_vs_vehicle.m",
            &["vehicle.m [kg]", "success rate [%]"],
        ),
        (
            "success_vs_initial.velocity_1",
            &["initial.velocity[1] (east) [m/s]"],
        ),
        ("hist_max_tilt_rad", &["max tilt [deg]", "drones per bin"]),
        ("hist_rms_position_error_m", &["rms position error [m]"]),
    ] {
        let s = svg(dir, fig);
        for l in labels {
            assert!(s.contains(l), "{fig}.svg lacks the label {l:?}");
        }
        assert!(
            s.contains("model q, rk4, 64 drones"),
            "{fig}.svg names the study"
        );
    }
    // The crashed drone's end is marked with its status.
    let alt = svg(dir, "altitude").replace('\n', "");
    assert!(alt.contains(">ground<"), "crash marker label");

    // A second run replaces the figures in place.
    let again = plot_dir(dir).unwrap_or_else(|e| panic!("plot_dir again: {e}"));
    assert_eq!(names(&again), got);
}

#[test]
fn plot_dir_reads_the_trajectories_a_run_records() {
    let tmp = TempDir::new("plot-rec");
    let dir = tmp.path();
    study_with(dir, "[record]\nevery = 25\nfraction = 0.25\n");
    assert!(
        dir.join("trajectories.parquet").is_file(),
        "the run records"
    );
    let got = names(&plot_dir(dir).unwrap_or_else(|e| panic!("plot_dir: {e}")));
    for n in ["trajectories_top", "altitude", "tilt"] {
        assert!(got.contains(&format!("{n}.png")), "{n} in {got:?}");
        check_png(&dir.join("plots").join(format!("{n}.png")));
    }
    // Only the recorded drones are drawn, each named in the legend.
    let s = svg(dir, "altitude").replace('\n', "");
    let drawn = s.matches(">drone ").count();
    assert!((1..=20).contains(&drawn), "{drawn} drones in the legend");
}

#[test]
fn trajectories_without_position_columns_skip_those_figures() {
    let tmp = TempDir::new("plot-nopos");
    let dir = tmp.path();
    study(dir);
    write_trajectories(
        &dir.join("trajectories.parquet"),
        &Columns {
            position: false,
            tilt: true,
        },
    );
    let got = names(&plot_dir(dir).unwrap_or_else(|e| panic!("plot_dir: {e}")));
    assert!(got.contains(&"tilt.png".to_string()), "{got:?}");
    for n in ["trajectories_top", "altitude"] {
        assert!(
            !got.iter().any(|g| g.starts_with(n)),
            "{n} drawn without pos columns: {got:?}"
        );
        assert!(
            !dir.join("plots").join(format!("{n}.png")).exists(),
            "{n}.png"
        );
    }

    // Neither position nor tilt: no trajectory figure at all, the summary's still drawn.
    write_trajectories(
        &dir.join("trajectories.parquet"),
        &Columns {
            position: false,
            tilt: false,
        },
    );
    let tmp2 = TempDir::new("plot-nocols");
    for f in [output::SUMMARY, "trajectories.parquet"] {
        std::fs::copy(dir.join(f), tmp2.path().join(f)).expect("copy");
    }
    let got = names(&plot_dir(tmp2.path()).unwrap_or_else(|e| panic!("plot_dir: {e}")));
    assert!(
        got.iter()
            .all(|g| g.starts_with("success_vs_") || g.starts_with("hist_")),
        "{got:?}"
    );
    assert!(!got.is_empty(), "summary figures drawn");
}

#[test]
fn without_trajectories_only_summary_figures_are_drawn() {
    let tmp = TempDir::new("plot-notraj");
    study(tmp.path());
    let got = names(&plot_dir(tmp.path()).unwrap_or_else(|e| panic!("plot_dir: {e}")));
    assert!(
        got.contains(&"hist_max_tilt_rad.svg".to_string()),
        "{got:?}"
    );
    assert!(
        !got.iter()
            .any(|g| g.starts_with("tilt") || g.starts_with("altitude")),
        "{got:?}"
    );
}

#[test]
fn bad_folders_give_errors_naming_the_file() {
    let tmp = TempDir::new("plot-bad");
    let dir = tmp.path();
    let summary = dir.join(output::SUMMARY);

    let e = plot_dir(dir).expect_err("no summary.json");
    assert!(
        matches!(e, Error::Io { ref path, .. } if *path == summary),
        "{e:?}"
    );
    assert!(e.to_string().contains("summary.json"), "{e}");

    std::fs::write(&summary, "{ not json").expect("write");
    let e = plot_dir(dir).expect_err("corrupt summary.json");
    assert!(
        matches!(e, Error::Json { ref path, .. } if *path == summary),
        "{e:?}"
    );

    std::fs::write(
        &summary,
        r#"{"sensitivity": [{"parameter": "vehicle.m", "bins": [{"lo": "x"}]}]}"#,
    )
    .expect("write");
    let e = plot_dir(dir).expect_err("wrong type");
    assert!(e.to_string().contains("sensitivity[0].bins[0].lo"), "{e}");

    // A trajectories file that is not Parquet names that file.
    std::fs::write(&summary, "{}").expect("write");
    let traj = dir.join("trajectories.parquet");
    std::fs::write(&traj, b"not parquet").expect("write");
    let e = plot_dir(dir).expect_err("corrupt trajectories.parquet");
    assert!(e.to_string().contains("trajectories.parquet"), "{e}");

    // An empty but valid summary draws nothing and says so with an empty list.
    std::fs::remove_file(&traj).expect("rm");
    let got = plot_dir(dir).unwrap_or_else(|e| panic!("empty summary: {e}"));
    assert!(got.is_empty(), "{got:?}");
}

/// Drone numbers named in the legend of figure `name`.
fn legend_drones(dir: &Path, name: &str) -> Vec<u64> {
    svg(dir, name)
        .replace('\n', "")
        .split(">drone ")
        .skip(1)
        .map(|s| {
            let digits: String = s.chars().take_while(char::is_ascii_digit).collect();
            digits.parse().expect("a drone number")
        })
        .collect()
}

#[test]
fn survivors_are_drawn_with_their_failure_and_detection_marked() {
    use quadbatch::plot::{PlotOptions, plot_dir_with};
    let tmp = TempDir::new("plot-survivors");
    let dir = tmp.path();
    // The FTC study with the failure early and every drone recorded: drones whose detection
    // comes late crash within the run, the others survive.
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/rotor_failure_f450_ftc.toml");
    let text = std::fs::read_to_string(&p)
        .expect("scenario")
        .replace("min = 2.0, max = 4.0", "min = 0.2, max = 0.4")
        + "\n[record]\nevery = 25\n";
    let mut s = Scenario::from_toml(&text, "ftc").unwrap_or_else(|e| panic!("{e}"));
    s.sim.duration = 2.0;
    let plan = Plan::new(&s, Some(40), None).expect("plan");
    let out = mc::simulate(&plan, 0..40, &Engine::Cpu, &|_| {}, None).expect("run");
    mc::run_to_dir(
        &plan,
        &Engine::Cpu,
        dir,
        &mc::RunOptions {
            range: 0..40,
            overwrite: true,
            ..mc::RunOptions::new(&plan)
        },
    )
    .expect("run");
    let ok: Vec<u64> = out
        .iter()
        .filter(|o| o.status == mc::Status::Success)
        .map(|o| o.index)
        .collect();
    assert!(
        ok.len() >= 5 && ok.len() < 35,
        "{} survivors of 40",
        ok.len()
    );
    // By default the first 20 recorded drones, crashed ones among them.
    plot_dir(dir).expect("plot");
    let all = legend_drones(dir, "altitude");
    assert_eq!(all, (0..20).collect::<Vec<_>>());
    // The survivors only, at most `tracks` of them, in index order; the markers' legend.
    let options = PlotOptions {
        survivors: true,
        tracks: 5,
    };
    plot_dir_with(dir, &options).expect("plot survivors");
    for name in ["altitude", "trajectories_top"] {
        assert_eq!(legend_drones(dir, name), ok[..5], "{name}");
        let s = svg(dir, name);
        for label in ["surviving drones", "rotor failure", "failure detected"] {
            assert!(s.contains(label), "{name}: {label}");
        }
    }
    // Bad options name the field; survivors need the outcomes.
    for tracks in [0, 21] {
        let e = plot_dir_with(
            dir,
            &PlotOptions {
                survivors: false,
                tracks,
            },
        )
        .expect_err("tracks out of range");
        assert!(e.to_string().contains("tracks"), "{e}");
    }
    std::fs::remove_file(dir.join(output::OUTCOMES)).expect("remove");
    let e = plot_dir_with(dir, &options).expect_err("no outcomes");
    assert!(e.to_string().contains("outcomes.parquet"), "{e}");
}
