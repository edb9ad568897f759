//! What a study folder promises: one writer at a time (a lock naming the holder), results
//! replaced only by complete ones, nothing of the user's removed, no temporary file left by a
//! failure or an interruption, merges of whole studies only, and commands that survive a closed
//! stdout. Each test fails with its mechanism removed.

use crate::cli::{quadbatch, scenario_path, text};
use crate::common::TempDir;
use quadbatch::engine::Engine;
use quadbatch::mc::{self, Plan, output};
use quadbatch::scenario::Scenario;
use std::path::Path;
use std::process::{Command, Stdio};

/// A short hover study of `n` drones (0.1 s).
fn short(n: u64) -> Plan {
    short_of("hover_f450.toml", n)
}

/// Scenario `name` of `scenarios/` shortened to 0.1 s, `n` drones.
fn short_of(name: &str, n: u64) -> Plan {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name);
    let mut s = Scenario::load(&path).expect("scenario");
    s.sim.duration = 0.1;
    Plan::new(&s, Some(n), None).expect("plan")
}

fn run(
    p: &Plan,
    range: std::ops::Range<u64>,
    dir: &Path,
    overwrite: bool,
) -> quadbatch::Result<()> {
    mc::run_to_dir(
        p,
        &Engine::Cpu,
        dir,
        &mc::RunOptions {
            range,
            overwrite,
            ..mc::RunOptions::new(p)
        },
    )
    .map(|_| ())
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Every entry of `dir` but the lock file.
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .expect("read_dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n != output::LOCK)
        .collect();
    v.sort();
    v
}

#[test]
fn a_second_writer_fails_at_once_naming_the_holder() {
    let tmp = TempDir::new("lock");
    let dir = tmp.path().join("study");
    let held = output::StudyDir::open(&dir, false, "run").expect("first writer");
    let e = run(&short(4), 0..4, &dir, true).expect_err("the folder is held");
    let msg = e.to_string();
    assert!(msg.contains("in use by quadbatch run"), "{msg}");
    assert!(
        msg.contains(&format!("pid {}", std::process::id())),
        "names the holder: {msg}"
    );
    // A reader (merge, plot) is refused too while the writer holds it.
    let e = output::lock_for_reading(&dir).expect_err("held for writing");
    assert!(e.to_string().contains("in use"), "{e}");
    drop(held);
    run(&short(4), 0..4, &dir, true).expect("free again once the holder is gone");
    assert!(dir.join(output::SUMMARY).is_file());
}

#[test]
fn a_failed_overwrite_keeps_the_earlier_results_and_the_users_files() {
    let tmp = TempDir::new("keep");
    let dir = tmp.path().join("study");
    // Randomised vehicles: figures of the success rate against each parameter.
    let p = short_of("robustness_f450.toml", 8);
    run(&p, 0..8, &dir, false).expect("first run");
    quadbatch::plot::plot_dir(&dir).expect("figures");
    let plots = dir.join("plots");
    std::fs::write(plots.join("my_notes.txt"), b"mine").expect("user file in plots/");
    std::fs::write(dir.join("README.txt"), b"mine").expect("user file");
    let before: Vec<(String, Vec<u8>)> = [output::SUMMARY, output::OUTCOMES, output::RUN]
        .iter()
        .map(|f| (f.to_string(), std::fs::read(dir.join(f)).expect("read")))
        .collect();
    let figures = entries(&plots);
    assert!(figures.len() > 2, "figures drawn: {figures:?}");

    // A run stopped before its first drone fails after the folder is taken (an engine's error
    // comes at the same point): nothing may change.
    let stopped = std::sync::atomic::AtomicBool::new(true);
    let opts = mc::RunOptions {
        range: 0..8,
        overwrite: true,
        cancel: Some(&stopped),
        ..mc::RunOptions::new(&p)
    };
    let e = mc::run_to_dir(&p, &Engine::Cpu, &dir, &opts).expect_err("stopped");
    assert!(matches!(e, quadbatch::Error::Interrupted), "{e}");
    for (f, bytes) in &before {
        assert!(
            &std::fs::read(dir.join(f)).expect("still there") == bytes,
            "{f} kept as it was"
        );
    }
    assert_eq!(entries(&plots), figures, "figures kept");
    assert!(
        !dir.join(output::STAGING).exists(),
        "no staging folder after a failure"
    );

    // A complete rerun replaces our files only: the figures go (stale), the user's stay.
    let mut s = p.scenario.clone();
    s.sim.seed = 99;
    let p2 = Plan::new(&s, Some(8), None).expect("plan");
    run(&p2, 0..8, &dir, true).expect("rerun");
    assert!(
        read(&dir.join(output::SUMMARY)) != String::from_utf8_lossy(&before[0].1),
        "new results published"
    );
    assert_eq!(
        entries(&plots),
        vec!["my_notes.txt".to_string()],
        "only quadbatch's figures removed"
    );
    assert_eq!(read(&dir.join("README.txt")), "mine");
    assert_eq!(
        entries(&dir),
        vec![
            "README.txt",
            output::OUTCOMES,
            "plots",
            output::RUN,
            output::SUMMARY
        ],
        "nothing else left"
    );
}

#[test]
fn merges_cover_the_whole_study_from_matching_files_into_a_folder_of_their_own() {
    let tmp = TempDir::new("merge-checks");
    let p = short(40);
    let dirs: Vec<_> = (0..4)
        .map(|k| {
            let d = tmp.path().join(format!("shard-{k}"));
            run(&p, mc::shard_range(40, k, 4).expect("shard"), &d, false).expect("shard run");
            d
        })
        .collect();
    // One shard alone: the rest is named.
    let e = output::merge(&tmp.path().join("m1"), &dirs[1..2], false, false)
        .expect_err("one shard of four");
    assert!(
        e.to_string().contains("0..10, 20..40"),
        "names the missing ranges: {e}"
    );
    // Overlapping shards (a shard of a 2-way split beside one of the 4-way split).
    let half = tmp.path().join("half-0");
    run(&p, mc::shard_range(40, 0, 2).expect("shard"), &half, false).expect("half");
    let e = output::merge(
        &tmp.path().join("m2"),
        &[
            half.clone(),
            dirs[1].clone(),
            dirs[2].clone(),
            dirs[3].clone(),
        ],
        false,
        false,
    )
    .expect_err("overlap");
    assert!(e.to_string().contains("overlap"), "{e}");
    // OUT equal to, or inside, an input: refused before anything is touched.
    let shard0 = read(&dirs[0].join(output::SUMMARY));
    let detour = tmp.path().join("new").join("..").join("shard-0");
    for out in [dirs[0].clone(), dirs[0].join("merged"), detour] {
        let e = output::merge(&out, &dirs, true, false).expect_err("out inside an input");
        assert!(e.to_string().contains("inside"), "{e}");
    }
    assert_eq!(read(&dirs[0].join(output::SUMMARY)), shard0, "shard kept");
    assert!(!dirs[0].join("merged").exists(), "nothing created");
    assert!(
        !tmp.path().join("new").exists(),
        "nothing created on the detour"
    );
    // A partial merge is no shard: its own gaps would pass unseen.
    let part = tmp.path().join("part");
    output::merge(&part, &[dirs[0].clone(), dirs[2].clone()], false, true).expect("partial");
    let e = output::merge(
        &tmp.path().join("m5"),
        &[part, dirs[1].clone(), dirs[3].clone()],
        false,
        false,
    )
    .expect_err("a partial merge as a shard");
    assert!(e.to_string().contains("partial merge"), "{e}");
    // A shard whose outcomes.parquet was copied from another run of the same drones (another
    // seed): the rows' indices match, the summary they were written with does not.
    let mut other = p.scenario.clone();
    other.sim.seed = 7;
    let other = Plan::new(&other, Some(40), None).expect("plan");
    let elsewhere = tmp.path().join("other-3");
    run(
        &other,
        mc::shard_range(40, 3, 4).expect("shard"),
        &elsewhere,
        false,
    )
    .expect("run");
    std::fs::copy(
        elsewhere.join(output::OUTCOMES),
        dirs[3].join(output::OUTCOMES),
    )
    .expect("copy");
    let e = output::merge(&tmp.path().join("m3"), &dirs, false, false)
        .expect_err("a copied outcomes file");
    assert!(e.to_string().contains("shard-3"), "names the shard: {e}");
    assert!(
        e.to_string().contains("summary.json"),
        "says what does not match: {e}"
    );
    // A folder without summary.json (a run still going or killed) is not a shard.
    std::fs::remove_file(dirs[3].join(output::SUMMARY)).expect("rm");
    let e = output::merge(&tmp.path().join("m4"), &dirs, false, false)
        .expect_err("an incomplete shard");
    assert!(e.to_string().contains("no summary.json"), "{e}");
}

#[test]
fn merge_checks_the_rows_against_the_summary() {
    let tmp = TempDir::new("merge-rows");
    let p = short(20);
    let d0 = tmp.path().join("a");
    let d1 = tmp.path().join("b");
    run(&p, 0..10, &d0, false).expect("a");
    run(&p, 10..20, &d1, false).expect("b");
    // Shard b's summary swapped in with a matching hash but rows of a: the hash check alone
    // would pass a file written with that summary, so the rows' indices are checked too.
    // Simulated here by rewriting b's file with a's rows and b's summary hash.
    let rows = {
        let f = std::fs::File::open(d0.join(output::OUTCOMES)).expect("open");
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
            .expect("reader")
            .build()
            .expect("build")
            .collect::<Result<Vec<_>, _>>()
            .expect("rows")
    };
    let hash = quadbatch::mc::stats::fnv1a(&read(&d1.join(output::SUMMARY)));
    let schema = std::sync::Arc::new(
        rows[0]
            .schema()
            .as_ref()
            .clone()
            .with_metadata(std::collections::HashMap::new()),
    );
    let f = std::fs::File::create(d1.join(output::OUTCOMES)).expect("create");
    let mut w = parquet::arrow::ArrowWriter::try_new(f, schema.clone(), None).expect("writer");
    for b in &rows {
        w.write(&b.clone().with_schema(schema.clone()).expect("schema"))
            .expect("write");
    }
    w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
        output::SUMMARY_HASH_KEY.into(),
        hash,
    ));
    w.close().expect("close");
    let e = output::merge(&tmp.path().join("m"), &[d0, d1], false, false)
        .expect_err("rows of another range");
    assert!(
        e.to_string().contains("drone 0 where drone 10 was due"),
        "{e}"
    );
}

#[test]
fn a_plan_too_large_for_memory_is_refused_with_the_figure_before_anything_exists() {
    let p = short(u32::MAX as u64);
    let Some(avail) = mc::available_memory() else {
        println!("skipped: no /proc/meminfo to compare with");
        return;
    };
    let need = p.drones * mc::host_bytes_per_drone(&p, &Engine::Cpu);
    assert!(
        need > avail,
        "2^32 - 1 drones need {need} B, more than {avail} B"
    );
    let tmp = TempDir::new("memory");
    let dir = tmp.path().join("study");
    let e = run(&p, 0..p.drones, &dir, false).expect_err("too large");
    let msg = e.to_string();
    assert!(msg.contains("GiB") && msg.contains("--shard"), "{msg}");
    assert!(!dir.exists(), "nothing created for a plan that cannot run");
}

#[test]
fn outcomes_hold_the_steps_of_faults_and_events() {
    use arrow_array::Array;
    use arrow_array::cast::AsArray;
    use arrow_array::types::UInt32Type;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/rotor_failure_f450.toml");
    let mut s = Scenario::load(&path).expect("scenario");
    s.sim.duration = 3.0;
    let p = Plan::new(&s, Some(16), None).expect("plan");
    let tmp = TempDir::new("steps");
    let dir = tmp.path().join("study");
    run(&p, 0..16, &dir, false).expect("run");
    let f = std::fs::File::open(dir.join(output::OUTCOMES)).expect("open");
    let rows = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .expect("reader")
        .build()
        .expect("build")
        .next()
        .expect("a batch")
        .expect("rows");
    let steps = rows
        .column_by_name("rotor_failure_step")
        .expect("rotor_failure_step")
        .as_primitive::<UInt32Type>();
    let events = rows
        .column_by_name("event_step")
        .expect("event_step")
        .as_primitive::<UInt32Type>();
    let status = rows
        .column_by_name("status")
        .expect("status")
        .as_string::<i32>();
    let outcomes = mc::simulate(&p, 0..16, &Engine::Cpu, &|_| {}, None).expect("sim");
    let mut faults = 0;
    for (i, o) in outcomes.iter().enumerate() {
        let d = p.setup(i as u64).expect("setup");
        match d.failure.occurs() {
            true => {
                faults += 1;
                assert_eq!(steps.value(i), d.failure.step, "drone {i}");
            }
            false => assert!(steps.is_null(i), "drone {i} has no failure"),
        }
        assert_eq!(status.value(i), o.status.name());
        if o.status == mc::Status::Success {
            assert!(events.is_null(i));
        } else {
            assert_eq!(events.value(i), o.event_step, "drone {i}");
        }
    }
    assert!(faults > 0, "the study has failures to check");
}

#[test]
fn commands_that_cannot_measure_anything_are_refused() {
    for (args, field) in [
        (vec!["validate", "--random", "0"], "--random"),
        (vec!["bench", "--runs", "0", "--sizes", "10"], "--runs"),
        (vec!["simulate", "--drones", "0"], "--drones"),
    ] {
        let o = quadbatch(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?} refused");
        assert!(
            text(&o.stderr).contains(field),
            "{args:?}: {}",
            text(&o.stderr)
        );
        assert!(!text(&o.stdout).contains("PASS"), "{args:?} printed PASS");
    }
    // `all` is a set of backends: one study runs on one engine.
    let tmp = TempDir::new("all");
    let out = tmp.path().join("s");
    let o = quadbatch(&[
        "run",
        &scenario_path("hover_f450.toml"),
        "--backend",
        "all",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(2), "run --backend all refused");
    assert!(text(&o.stderr).contains("all"), "{}", text(&o.stderr));
    assert!(!out.exists(), "nothing created");
}

#[test]
fn an_unwritable_out_fails_before_anything_runs() {
    // /proc takes no new folders or files, for root too: a folder that cannot be created, and
    // an existing one that cannot be written into.
    for out in ["/proc/quadbatch-study", "/proc/self"] {
        let o = quadbatch(&[
            "run",
            &scenario_path("hover_f450.toml"),
            "--backend",
            "cpu",
            "--overwrite",
            "--out",
            out,
        ]);
        assert_eq!(o.status.code(), Some(2), "{out}: {}", text(&o.stderr));
        assert!(
            text(&o.stderr).contains(out),
            "names the folder: {}",
            text(&o.stderr)
        );
        assert!(
            !text(&o.stdout).contains("simulated in"),
            "nothing simulated: {}",
            text(&o.stdout)
        );
    }
}

#[test]
fn a_closed_stdout_ends_the_output_not_the_run() {
    let tmp = TempDir::new("pipe");
    let out = tmp.path().join("s");
    let mut child = Command::new(env!("CARGO_BIN_EXE_quadbatch"))
        .args([
            "run",
            &scenario_path("hover_f450.toml"),
            "--drones",
            "8",
            "--backend",
            "cpu",
            "--plots",
            "--out",
            out.to_str().expect("utf-8"),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start");
    // The reader goes away before the first line: every write of the run meets a closed pipe.
    drop(child.stdout.take());
    let o = child.wait_with_output().expect("wait");
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status,
        text(&o.stderr)
    );
    assert!(out.join(output::SUMMARY).is_file(), "results written");
    assert!(
        out.join("plots").join(output::PLOTS_MANIFEST).is_file(),
        "figures drawn"
    );
    // The library's own tables (bench, validate) write through the same guard.
    for args in [
        vec![
            "bench",
            "--backend",
            "cpu",
            "--sizes",
            "16",
            "--steps",
            "2",
            "--runs",
            "1",
        ],
        vec!["validate", "--random", "16", "--backend", "cpu"],
    ] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_quadbatch"))
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start");
        drop(child.stdout.take());
        let o = child.wait_with_output().expect("wait");
        assert!(
            o.status.success(),
            "{args:?}: {:?} {}",
            o.status,
            text(&o.stderr)
        );
    }
}

/// Sends `signal` to `pid` with kill(1).
fn signal(pid: u32, signal: &str) {
    let s = Command::new("kill")
        .args([signal, &pid.to_string()])
        .status()
        .expect("kill(1)");
    assert!(s.success(), "kill {signal} {pid}");
}

#[test]
fn an_interrupted_run_leaves_the_earlier_results_and_no_partial_file() {
    let tmp = TempDir::new("interrupt");
    let out = tmp.path().join("s");
    let o = quadbatch(&[
        "run",
        &scenario_path("hover_f450.toml"),
        "--drones",
        "8",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        out.to_str().expect("utf-8"),
    ]);
    assert!(o.status.success(), "first run: {}", text(&o.stderr));
    let before = read(&out.join(output::SUMMARY));
    for sig in ["-INT", "-TERM"] {
        let child = crate::cli::start_long_recording(&out, &["--overwrite"]);
        signal(child.id(), sig);
        let o = child.wait_with_output().expect("wait");
        assert_eq!(o.status.code(), Some(130), "{sig}: {}", text(&o.stderr));
        assert!(
            !out.join(output::STAGING).exists(),
            "{sig}: the staging folder and its .partial file are gone"
        );
        assert_eq!(
            read(&out.join(output::SUMMARY)),
            before,
            "{sig}: results kept"
        );
    }
}

#[test]
fn a_full_disk_fails_the_rerun_and_keeps_the_earlier_results() {
    // A small tmpfs of our own, in a mount namespace of our own (unshare -rm: no privileges
    // needed where user namespaces are allowed, and none outside the namespace touched).
    let probe = Command::new("unshare")
        .args(["-rm", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"])
        .output();
    if !probe.as_ref().is_ok_and(|o| o.status.success()) {
        println!("skipped: cannot mount a small tmpfs in a mount namespace (unshare -rm)");
        return;
    }
    let tmp = TempDir::new("full");
    let disk = tmp.path().join("disk");
    let seen = tmp.path().join("seen");
    std::fs::create_dir_all(&disk).expect("mount point");
    std::fs::create_dir_all(&seen).expect("seen");
    // Run 1 fits; run 2 records far more than the 4 MiB and fails. Inside the namespace, the
    // folder's listing and summary after each run are copied out for the checks below.
    let script = r#"
        set -u
        mount -t tmpfs -o size=4m tmpfs "$DISK" || exit 97
        "$QB" run "$HOVER" --drones 8 --backend cpu --quiet --out "$DISK/s"; echo $? > "$SEEN/rc1"
        cp "$DISK/s/summary.json" "$SEEN/summary1.json"
        "$QB" run "$ROBUST" --drones 200 --backend cpu --quiet --record-every 1 --overwrite \
            --out "$DISK/s" 2> "$SEEN/stderr2"; echo $? > "$SEEN/rc2"
        ls -A "$DISK/s" > "$SEEN/listing2"
        cp "$DISK/s/summary.json" "$SEEN/summary2.json"
    "#;
    let o = Command::new("unshare")
        .args(["-rm", "sh", "-c", script])
        .env("DISK", &disk)
        .env("SEEN", &seen)
        .env("QB", env!("CARGO_BIN_EXE_quadbatch"))
        .env("HOVER", scenario_path("hover_f450.toml"))
        .env("ROBUST", scenario_path("robustness_f450.toml"))
        .output()
        .expect("unshare");
    assert!(o.status.success(), "script: {}", text(&o.stderr));
    let r = |f: &str| read(&seen.join(f));
    assert_eq!(r("rc1").trim(), "0", "the first run fits");
    assert_eq!(r("rc2").trim(), "2", "the rerun fails: {}", r("stderr2"));
    assert!(
        r("stderr2").contains("No space left"),
        "says why: {}",
        r("stderr2")
    );
    assert_eq!(
        r("summary2.json"),
        r("summary1.json"),
        "the earlier results are kept"
    );
    let listing: Vec<String> = r("listing2").lines().map(str::to_string).collect();
    assert_eq!(
        listing,
        [output::LOCK, output::OUTCOMES, output::RUN, output::SUMMARY],
        "no staging folder, no .partial file, no half-published file"
    );
}

#[test]
fn a_publish_that_fails_midway_keeps_the_new_results_and_names_them() {
    let tmp = TempDir::new("publish");
    let dir = tmp.path().join("study");
    let p = short(4);
    run(&p, 0..4, &dir, false).expect("first run");
    // run.json replaced by a non-empty folder: the rename of the new run.json fails after the
    // old summary.json is gone.
    std::fs::remove_file(dir.join(output::RUN)).expect("rm");
    std::fs::create_dir_all(dir.join(output::RUN).join("x")).expect("a folder in the way");
    let e = run(&p, 0..4, &dir, true).expect_err("the rename fails");
    let msg = e.to_string();
    assert!(
        msg.contains(output::STAGING),
        "names where the results are: {msg}"
    );
    let staged = dir.join(output::STAGING);
    assert!(
        staged.join(output::SUMMARY).is_file(),
        "the new summary.json is kept in the staging folder"
    );
    assert!(
        !dir.join(output::SUMMARY).exists(),
        "the folder does not claim a complete study"
    );
}
