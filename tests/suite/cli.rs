//! The `quadbatch` binary: `validate` on the golden folder, on a corrupted copy and on a
//! missing folder, and a small `simulate` run.

use crate::common::golden_dir;
use std::process::{Command, Output};

pub(crate) fn quadbatch(args: &[&str]) -> Output {
    let exe = env!("CARGO_BIN_EXE_quadbatch");
    Command::new(exe)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {exe}: {e}"))
}

pub(crate) fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn validate_passes_on_the_golden_folder() {
    let dir = golden_dir();
    let out = quadbatch(&[
        "validate",
        "--golden",
        dir.to_str().expect("utf-8 path"),
        "--backend",
        "all",
    ]);
    let stdout = text(&out.stdout);
    assert!(
        out.status.success(),
        "validate failed ({:?}):\n{stdout}\n{}",
        out.status,
        text(&out.stderr)
    );
    let last = stdout.lines().last().unwrap_or_default();
    assert!(
        last.ends_with("PASS") && last.contains(" 0 failed"),
        "summary line: {last}"
    );
    assert!(!stdout.contains("FAIL"), "no group may fail:\n{stdout}");
    // One line per group for every golden file with a case schema, on both backends.
    for f in quadbatch::oracle::json_files(&dir).expect("golden folder lists") {
        if quadbatch::oracle::load(&f)
            .expect("golden file parses")
            .is_none()
        {
            continue;
        }
        let name = f.file_name().expect("file name").to_string_lossy();
        for backend in ["reference", "cpu"] {
            assert!(
                stdout.lines().any(|l| {
                    let mut w = l.split_whitespace();
                    w.next() == Some(&*name) && w.next() == Some(backend)
                }),
                "no result line for {name} on {backend}:\n{stdout}"
            );
        }
    }
}

#[test]
fn validate_fails_on_a_corrupted_file() {
    let (tmp, _path, id, _) = crate::golden::corrupt_derivative_a();
    let out = quadbatch(&[
        "validate",
        "--golden",
        tmp.path().to_str().expect("utf-8 path"),
        "--backend",
        "reference",
    ]);
    let stdout = text(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(1),
        "a failing check exits 1:\n{stdout}\n{}",
        text(&out.stderr)
    );
    let last = stdout.lines().last().unwrap_or_default();
    assert!(last.ends_with("FAIL"), "summary line: {last}");
    assert!(
        stdout
            .lines()
            .any(|l| l.contains("FAIL") && l.trim_end().ends_with(&id)),
        "the failing group names the corrupted case {id}:\n{stdout}"
    );
}

#[test]
fn validate_names_a_missing_folder() {
    let dir = std::env::temp_dir().join("quadbatch-suite-no-such-golden-folder");
    let shown = dir.to_str().expect("utf-8 path");
    let out = quadbatch(&["validate", "--golden", shown, "--backend", "all"]);
    let stderr = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "a missing folder is a usage error (exit 2): {stderr}"
    );
    assert!(stderr.contains(shown), "the error names {shown}: {stderr}");
}

#[test]
fn simulate_runs_on_cpu() {
    let out = quadbatch(&[
        "simulate",
        "--drones",
        "1000",
        "--steps",
        "100",
        "--backend",
        "cpu",
    ]);
    let stdout = text(&out.stdout);
    assert!(
        out.status.success(),
        "simulate failed ({:?}):\n{stdout}\n{}",
        out.status,
        text(&out.stderr)
    );
    assert!(
        stdout.contains("1000 drones x 100 steps"),
        "summary line missing:\n{stdout}"
    );
    // Tilts of at most 0.3 rad around hover for 0.1 s: every drone stays active.
    assert!(
        stdout.lines().any(|l| l.trim() == "status active: 1000"),
        "all 1000 drones should stay active:\n{stdout}"
    );
}

pub(crate) fn scenario_path(name: &str) -> String {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name)
        .to_str()
        .expect("utf-8 path")
        .to_string()
}

#[test]
fn run_writes_its_files_refuses_to_overwrite_and_merge_reproduces_it() {
    let tmp = crate::common::TempDir::new("cli-run");
    let dir = |n: &str| tmp.path().join(n).to_str().expect("utf-8").to_string();
    let hover = scenario_path("hover_f450.toml");
    let whole = dir("whole");
    let args = [
        "run",
        &hover,
        "--drones",
        "40",
        "--backend",
        "cpu",
        "--out",
        &whole,
    ];
    let out = quadbatch(&args);
    let stdout = text(&out.stdout);
    assert!(
        out.status.success(),
        "run failed:\n{stdout}\n{}",
        text(&out.stderr)
    );
    assert!(stdout.contains("success probability 1.0000"), "{stdout}");
    for f in ["summary.json", "outcomes.parquet", "run.json"] {
        assert!(tmp.path().join("whole").join(f).is_file(), "{f} written");
    }
    let again = quadbatch(&args);
    assert_eq!(
        again.status.code(),
        Some(2),
        "second run into the same folder is refused"
    );
    assert!(
        text(&again.stderr).contains("--overwrite"),
        "{}",
        text(&again.stderr)
    );

    // Two shards through the Slurm script, with the variables Slurm sets for tasks 0 and 1 of
    // `--array=0-1` (tests/suite/slurm.rs submits it to a real Slurm), then merge.
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/slurm/montecarlo.sbatch");
    for k in ["0", "1"] {
        let out = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", k)
            .env("SLURM_ARRAY_TASK_COUNT", "2")
            .env("SLURM_ARRAY_TASK_MIN", "0")
            .env("SLURM_ARRAY_TASK_MAX", "1")
            .env("SLURM_ARRAY_TASK_STEP", "1")
            .env("SHARDS", "2")
            .env("SCENARIO", &hover)
            .env("OUT", dir("study"))
            .env("DRONES", "40")
            .env("BACKEND", "cpu")
            .env("QUADBATCH", env!("CARGO_BIN_EXE_quadbatch"))
            .output()
            .expect("bash");
        assert!(out.status.success(), "task {k}: {}", text(&out.stderr));
    }
    let merged = dir("merged");
    let shard0 = format!("{}/shard-0", dir("study"));
    let shard1 = format!("{}/shard-1", dir("study"));
    let out = quadbatch(&["merge", &merged, &shard1, &shard0]);
    assert!(out.status.success(), "merge: {}", text(&out.stderr));
    let read = |d: &str| std::fs::read_to_string(format!("{d}/summary.json")).expect("summary");
    assert!(
        read(&whole) == read(&merged),
        "merged shards equal the whole run"
    );
}

#[test]
fn kubernetes_job_runs_one_shard_per_index() {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s/montecarlo-job.yaml");
    let y = std::fs::read_to_string(&p).expect("read the manifest");
    for want in [
        "completionMode: Indexed",
        "completions: 16",
        "parallelism: 16",
        "value: \"16\"",
        "--shard \"$JOB_COMPLETION_INDEX/$SHARDS\"",
        "quadbatch merge",
    ] {
        assert!(y.contains(want), "manifest lacks `{want}`");
    }
}

/// The Python block of docs/datasets.md.
fn datasets_snippet() -> String {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/datasets.md");
    let doc = std::fs::read_to_string(&path).expect("read docs/datasets.md");
    let start = doc.find("```python\n").expect("a python block") + "```python\n".len();
    let len = doc[start..].find("```").expect("the block ends");
    doc[start..start + len].to_string()
}

#[test]
fn the_datasets_doc_snippet_reads_both_formats() {
    let probe = Command::new("python3")
        .args(["-c", "import numpy, pandas, polars, pyarrow"])
        .output();
    if !probe.as_ref().is_ok_and(|o| o.status.success()) {
        assert!(
            std::env::var("QUADBATCH_REQUIRE_PYTHON").as_deref() != Ok("1"),
            "QUADBATCH_REQUIRE_PYTHON=1 but python3 with numpy, pandas, polars and pyarrow is missing"
        );
        crate::common::skip(
            "python3 with numpy, pandas, polars, pyarrow not found (set QUADBATCH_REQUIRE_PYTHON=1 to fail instead)",
        );
        return;
    }
    let dir = crate::common::TempDir::new("datasets-doc");
    let pq_dir = dir.path().join("parquet");
    let npz_dir = dir.path().join("npz");
    let scenario = scenario_path("dataset_f450.toml");
    for (out, extra) in [
        (&pq_dir, vec![]),
        (
            &npz_dir,
            vec![
                "--format",
                "npy",
                "--record-fraction",
                "0.25",
                "--record-every",
                "20",
            ],
        ),
    ] {
        let mut args = vec![
            "run",
            scenario.as_str(),
            "--drones",
            "200",
            "--backend",
            "cpu",
            "--quiet",
            "--out",
            out.to_str().expect("utf-8 path"),
        ];
        args.extend(extra);
        let o = quadbatch(&args);
        assert!(o.status.success(), "run failed: {}", text(&o.stderr));
    }
    let o = Command::new("python3")
        .arg("-c")
        .arg(datasets_snippet())
        .arg(&pq_dir)
        .arg(&npz_dir)
        .output()
        .expect("run python3");
    assert!(
        o.status.success(),
        "the docs snippet failed:\n{}\n{}",
        text(&o.stdout),
        text(&o.stderr)
    );
    let out = text(&o.stdout);
    assert!(
        out.contains("samples of 200 drones"),
        "parquet part ran: {out}"
    );
    assert!(out.contains("largest tilt"), "npz part ran: {out}");
}

/// Starts a long recording study into `out` (100 000 drones, every step, `extra` flags added)
/// and returns it once its dataset's temporary file holds data: the run is well underway,
/// however slow the machine.
pub(crate) fn start_long_recording(out: &std::path::Path, extra: &[&str]) -> std::process::Child {
    let exe = env!("CARGO_BIN_EXE_quadbatch");
    let mut child = Command::new(exe)
        .args([
            "run",
            &scenario_path("robustness_f450.toml"),
            "--drones",
            "100000",
            "--backend",
            "cpu",
            "--record-every",
            "1",
            "--quiet",
            "--out",
            out.to_str().expect("utf-8 path"),
        ])
        .args(extra)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start quadbatch");
    let partial = out
        .join(quadbatch::mc::output::STAGING)
        .join("trajectories.parquet.partial");
    let t0 = std::time::Instant::now();
    while !(partial.exists() && std::fs::metadata(&partial).is_ok_and(|m| m.len() > 0)) {
        assert!(
            child.try_wait().expect("poll child").is_none(),
            "the run ended before it could be stopped"
        );
        assert!(t0.elapsed().as_secs() < 300, "no partial file after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child
}

#[test]
fn a_killed_recording_run_leaves_no_final_named_file() {
    let dir = crate::common::TempDir::new("killed");
    let out = dir.path().join("study");
    let partial = out
        .join(quadbatch::mc::output::STAGING)
        .join("trajectories.parquet.partial");
    let mut child = start_long_recording(&out, &[]);
    child.kill().expect("kill");
    child.wait().expect("reap");
    for name in [
        "trajectories.parquet",
        "summary.json",
        "outcomes.parquet",
        "run.json",
    ] {
        assert!(!out.join(name).exists(), "{name} exists after the kill");
    }
    let hover = |extra: &[&str]| {
        let mut args = vec![
            "run",
            "--drones",
            "16",
            "--backend",
            "cpu",
            "--quiet",
            "--out",
            out.to_str().expect("utf-8 path"),
        ];
        args.extend_from_slice(extra);
        let scenario = scenario_path("hover_f450.toml");
        args.insert(1, &scenario);
        quadbatch(&args)
    };
    // The killed run's lock went with it, and it left no results, only its staging folder:
    // the next run needs no --overwrite, and removes that folder.
    let o = hover(&[]);
    assert!(o.status.success(), "rerun: {}", text(&o.stderr));
    assert!(!partial.exists(), "the stale partial file is gone");
    assert!(
        !out.join(quadbatch::mc::output::STAGING).exists(),
        "the stale staging folder is gone"
    );
    assert!(out.join("summary.json").exists(), "a complete run's files");
}

/// `examples/read_study.rs` through cargo (examples have no `CARGO_BIN_EXE_*`), in this
/// checkout and profile.
fn read_study(dir: &std::path::Path) -> Output {
    let cargo = env!("CARGO");
    Command::new(cargo)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["run", "--quiet", "--example", "read_study", "--"])
        .arg(dir)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cargo}: {e}"))
}

#[test]
fn read_study_example_reports_a_small_study_and_names_a_missing_file() {
    use arrow_array::{Float64Array, UInt64Array};
    let tmp = crate::common::TempDir::new("read-study");
    // The robustness study, 2 s: some drones fail, so the counts and the table have content.
    let base = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/robustness_f450.toml"),
    )
    .expect("read robustness_f450.toml");
    let scenario = tmp.path().join("short.toml");
    std::fs::write(&scenario, base.replace("duration = 10.0", "duration = 2.0")).expect("write");
    let study = tmp.path().join("study");
    let o = quadbatch(&[
        "run",
        scenario.to_str().expect("utf-8 path"),
        "--drones",
        "40",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        study.to_str().expect("utf-8 path"),
    ]);
    assert!(o.status.success(), "run failed: {}", text(&o.stderr));

    let o = read_study(&study);
    let stdout = text(&o.stdout);
    assert!(o.status.success(), "read_study failed: {}", text(&o.stderr));
    // The figures are the files' own, read here independently.
    let summary = crate::common::read_json(&study.join("summary.json"));
    let p = summary["success_probability"]["estimate"]
        .as_f64()
        .expect("estimate");
    let ci = &summary["success_probability"]["ci95"];
    let (lo, hi) = (ci[0].as_f64().expect("lo"), ci[1].as_f64().expect("hi"));
    assert!(
        stdout.contains(&format!(
            "success probability {p:.4} (95 % interval {lo:.4} .. {hi:.4}) over 40 drones"
        )),
        "{stdout}"
    );
    for (status, n) in summary["status_counts"].as_object().expect("counts") {
        let n = n.as_u64().expect("count");
        assert!(
            stdout
                .lines()
                .any(|l| l.split_whitespace().eq([status.as_str(), &n.to_string()])),
            "count line of {status}: {stdout}"
        );
    }
    let f = std::fs::File::open(study.join("outcomes.parquet")).expect("open");
    let batches = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .and_then(|b| b.build())
        .expect("parquet");
    let mut rows: Vec<(f64, u64)> = Vec::new();
    for b in batches {
        let b = b.expect("batch");
        let col = |n: &str| b.column_by_name(n).unwrap_or_else(|| panic!("{n}")).clone();
        let e = col("max_position_error_m");
        let e = e.as_any().downcast_ref::<Float64Array>().expect("f64");
        let i = col("index");
        let i = i.as_any().downcast_ref::<UInt64Array>().expect("u64");
        rows.extend((0..b.num_rows()).map(|k| (e.value(k), i.value(k))));
    }
    rows.sort_by(|a, b| b.0.total_cmp(&a.0));
    let table: Vec<&str> = stdout
        .lines()
        .skip_while(|l| !l.starts_with("worst 5 of 40 drones"))
        .skip(2)
        .collect();
    assert_eq!(table.len(), 5, "five rows: {stdout}");
    for (line, (e, i)) in table.iter().zip(&rows) {
        let w: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(w[0], i.to_string(), "drone of row {line}");
        assert_eq!(w[2], format!("{e:.4}"), "max error of row {line}");
    }

    // A folder without outcomes.parquet: one line naming that file, exit status 1.
    std::fs::remove_file(study.join("outcomes.parquet")).expect("remove");
    let o = read_study(&study);
    let stderr = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
    assert!(
        stderr.contains("outcomes.parquet"),
        "names the file: {stderr}"
    );
}
