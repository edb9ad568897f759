//! The Slurm path of docs/montecarlo.md ("Beyond one machine"): deploy/slurm/submit.sh, which
//! submits montecarlo.sbatch as an array (one task per shard) and merge.sbatch after it.
//!
//! - When a Slurm controller answers (`scontrol ping`; `.ci/start-slurm` starts a single-node
//!   one), the documented commands are submitted for real: a study of 3 shards whose shard 1 is
//!   cancelled, the merge that then fails naming it, the documented retry of that one shard and
//!   the merge again, whose `summary.json` must equal the unsharded run's byte for byte. Without
//!   a controller that test prints one line and passes, unless `QUADBATCH_REQUIRE_SLURM=1`.
//!   The test's temporary folder must be visible to the compute node (true on one node).
//! - Everywhere: the scripts' own checks (the array against SHARDS, the recorded study), run
//!   against a stand-in `sbatch`, and the thread count following `SLURM_CPUS_PER_TASK`.

use crate::common::{TempDir, read_json};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const QUADBATCH: &str = env!("CARGO_BIN_EXE_quadbatch");
/// Settings the scripts read; cleared from every child so that the test's own environment (a CI
/// job, a user's shell) cannot leak into a study.
const STUDY_VARS: [&str; 9] = [
    "SHARDS",
    "SCENARIO",
    "OUT",
    "DRONES",
    "SEED",
    "BACKEND",
    "QUADBATCH",
    "QUADBATCH_BACKEND",
    "RAYON_NUM_THREADS",
];

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// `bash SCRIPT ARGS` with the study settings `env` (and no other study setting).
fn bash(script: &Path, env: &[(&str, &str)], args: &[&str]) -> Command {
    let mut c = Command::new("bash");
    c.arg(script).args(args);
    for v in STUDY_VARS {
        c.env_remove(v);
    }
    c.envs(env.iter().copied());
    c
}

fn run(mut c: Command) -> Output {
    c.output().expect("cannot run bash")
}

/// The unsharded run of the study the Slurm tests shard.
fn unsharded(scenario: &str, drones: &str, out: &Path) {
    let o = Command::new(QUADBATCH)
        .args([
            "run",
            scenario,
            "--drones",
            drones,
            "--backend",
            "cpu",
            "--quiet",
        ])
        .args(["--out", s(out)])
        .output()
        .expect("run quadbatch");
    assert!(o.status.success(), "unsharded run: {}", text(&o.stderr));
}

// ---------------------------------------------------------------------------------------------
// On a real Slurm.

/// Whether `scontrol ping` says a controller is up, within 15 s: with Slurm installed but no
/// controller (or no configuration) scontrol retries its connection and DNS lookups for a
/// minute, far longer than an answering controller (milliseconds) ever takes.
fn slurm_answers() -> bool {
    let Ok(mut child) = Command::new("scontrol")
        .arg("ping")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
    else {
        return false;
    };
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(15) {
        if let Ok(Some(_)) = child.try_wait() {
            return child
                .wait_with_output()
                .is_ok_and(|o| o.status.success() && text(&o.stdout).contains("is UP"));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    false
}

/// True (after printing one line) when no Slurm answers; panics instead under
/// `QUADBATCH_REQUIRE_SLURM=1`.
fn skip_without_slurm() -> bool {
    if slurm_answers() {
        return false;
    }
    assert!(
        std::env::var("QUADBATCH_REQUIRE_SLURM").as_deref() != Ok("1"),
        "QUADBATCH_REQUIRE_SLURM=1 but no Slurm controller answers `scontrol ping` \
         (.ci/start-slurm starts one)"
    );
    println!(
        "skipped: no Slurm controller answers `scontrol ping` (set QUADBATCH_REQUIRE_SLURM=1 to fail instead)"
    );
    true
}

/// Cancels, when dropped, every job the test submitted: a failed assertion leaves none behind.
struct Jobs(Vec<String>);

impl Drop for Jobs {
    fn drop(&mut self) {
        if !self.0.is_empty() {
            let _ = Command::new("scancel").args(&self.0).output();
        }
    }
}

fn slurm(args: &[&str]) -> String {
    let o = Command::new(args[0])
        .args(&args[1..])
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", args[0]));
    assert!(
        o.status.success(),
        "`{}` failed: {}",
        args.join(" "),
        text(&o.stderr)
    );
    text(&o.stdout)
}

/// Runs submit.sh and returns the (array, merge) job ids it prints.
fn submit(env: &[(&str, &str)], args: &[&str], jobs: &mut Jobs) -> (String, String) {
    let o = run(bash(&repo("deploy/slurm/submit.sh"), env, args));
    let out = text(&o.stdout);
    assert!(
        o.status.success(),
        "submit.sh {args:?}: {out}{}",
        text(&o.stderr)
    );
    let id = |what: &str| -> String {
        let line = out
            .lines()
            .find_map(|l| l.strip_prefix(what))
            .unwrap_or_else(|| panic!("submit.sh printed no `{what}` line: {out}"));
        line.split(':').next().expect("an id").trim().to_string()
    };
    let (array, merge) = (id("array job "), id("merge job "));
    jobs.0.extend([array.clone(), merge.clone()]);
    (array, merge)
}

/// One record of `scontrol show job -o`: (array task id or "", JobState, ExitCode).
fn records(job: &str) -> Vec<(String, String, String)> {
    let field = |rec: &str, key: &str| -> String {
        rec.split_whitespace()
            .find_map(|kv| kv.strip_prefix(key))
            .unwrap_or_default()
            .to_string()
    };
    slurm(&["scontrol", "show", "job", "-o", job])
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|r| {
            (
                field(r, "ArrayTaskId="),
                field(r, "JobState="),
                field(r, "ExitCode="),
            )
        })
        .collect()
}

/// Waits until every task of `job` has ended and returns its records. A study shard here takes
/// well under a second and this scheduler starts jobs within seconds of an event, so 120 s
/// means a job is stuck (pending on resources that never come, a dependency that never holds):
/// the failure shows the job states and the logs.
fn wait_ended(job: &str, logs: &Path) -> Vec<(String, String, String)> {
    const ENDED: [&str; 9] = [
        "COMPLETED",
        "FAILED",
        "CANCELLED",
        "TIMEOUT",
        "NODE_FAIL",
        "OUT_OF_MEMORY",
        "PREEMPTED",
        "BOOT_FAIL",
        "DEADLINE",
    ];
    let start = Instant::now();
    loop {
        let recs = records(job);
        if !recs.is_empty() && recs.iter().all(|(_, st, _)| ENDED.contains(&st.as_str())) {
            return recs;
        }
        if start.elapsed() > Duration::from_secs(120) {
            panic!(
                "job {job} has not ended after 120 s:\n{}\nlogs:\n{}",
                slurm(&["scontrol", "show", "job", job]),
                read_logs(logs)
            );
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn read_logs(dir: &Path) -> String {
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    names.sort();
    names
        .iter()
        .map(|p| {
            format!(
                "== {}\n{}",
                p.display(),
                std::fs::read_to_string(p).unwrap_or_default()
            )
        })
        .collect()
}

fn state_of<'a>(recs: &'a [(String, String, String)], task: &str) -> &'a str {
    recs.iter()
        .find(|(t, _, _)| t == task)
        .map_or("(no such task)", |(_, st, _)| st)
}

#[test]
fn slurm_study_merges_to_the_unsharded_run_after_retrying_a_cancelled_shard() {
    if skip_without_slurm() {
        return;
    }
    let tmp = TempDir::new("slurm");
    let scenario = s(&repo("scenarios/robustness_f450.toml")).to_string();
    // 3 shards of 60 drones of the robustness study: slices of 20 drones, under a second each.
    let (drones, shards) = ("60", 3);
    let whole = tmp.path().join("whole");
    unsharded(&scenario, drones, &whole);

    let out = tmp.path().join("study");
    let logs = out.join("logs");
    let shards_s = shards.to_string();
    let mut jobs = Jobs(Vec::new());
    let study = [
        ("SHARDS", shards_s.as_str()),
        ("OUT", s(&out)),
        ("SCENARIO", &scenario),
        ("DRONES", drones),
        ("QUADBATCH", QUADBATCH),
    ];
    // More CPUs per task than any node has (the largest node's count, plus one): sbatch itself
    // would accept it and leave the tasks pending forever; submit.sh refuses it at once.
    let most = slurm(&["sinfo", "-h", "-o", "%c"])
        .lines()
        .filter_map(|l| l.trim().trim_end_matches('+').parse::<u64>().ok())
        .max()
        .expect("sinfo lists the nodes' CPUs");
    let o = run(bash(
        &repo("deploy/slurm/submit.sh"),
        &study,
        &[&format!("--cpus-per-task={}", most + 1)],
    ));
    // Were it submitted, its jobs are cancelled on the way out.
    jobs.0.extend(
        text(&o.stdout)
            .lines()
            .filter_map(|l| l.split_whitespace().nth(2))
            .map(|id| id.trim_end_matches(':').to_string()),
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(
        text(&o.stderr).contains("no node can run these tasks"),
        "{}",
        text(&o.stderr)
    );
    assert!(!out.join("study.env").exists(), "nothing recorded");
    // The documented first submission, plus: 1 CPU per task (so the thread count below is the
    // allocation's, not the machine's) and --hold, so that shard 1 is cancelled before it can run.
    let (array, merge) = submit(&study, &["--hold", "--cpus-per-task=1"], &mut jobs);
    slurm(&["scancel", &format!("{array}_1")]);
    slurm(&["scontrol", "release", &array]);
    let recs = wait_ended(&array, &logs);
    for task in ["0", "2"] {
        assert_eq!(
            state_of(&recs, task),
            "COMPLETED",
            "array task {task}: {recs:?}\n{}",
            read_logs(&logs)
        );
    }
    // A task cancelled before it started leaves no record of its own (Slurm drops it from the
    // array's pending set); one that had started shows CANCELLED.
    assert!(
        matches!(state_of(&recs, "1"), "(no such task)" | "CANCELLED"),
        "array task 1 was cancelled: {recs:?}"
    );
    // afterany: the merge runs although a task was cancelled (afterok would leave it pending
    // forever), and fails naming the shard that is missing.
    let m = wait_ended(&merge, &logs);
    assert_eq!(m[0].1, "FAILED", "merge job {m:?}\n{}", read_logs(&logs));
    let merge_log = std::fs::read_to_string(logs.join(format!("quadbatch-mc-merge-{merge}.log")))
        .expect("the merge's log is in OUT/logs");
    assert!(
        merge_log.contains(s(&out.join("shard-1"))),
        "the failed merge names the missing shard-1:\n{merge_log}"
    );
    assert!(!out.join("merged/summary.json").exists(), "nothing merged");
    // Each task ran as many threads as Slurm gave it CPUs.
    for k in [0, 2] {
        let r = read_json(&out.join(format!("shard-{k}/run.json")));
        assert_eq!(r["threads"], 1, "shard {k} threads (--cpus-per-task=1)");
    }

    // The documented retry of one shard: SHARDS again, the rest from OUT/study.env.
    let (array2, merge2) = submit(
        &[
            ("SHARDS", &shards_s),
            ("OUT", s(&out)),
            ("QUADBATCH", QUADBATCH),
        ],
        &["--array=1", "--cpus-per-task=1"],
        &mut jobs,
    );
    let recs = wait_ended(&array2, &logs);
    assert_eq!(
        state_of(&recs, "1"),
        "COMPLETED",
        "retry: {recs:?}\n{}",
        read_logs(&logs)
    );
    let m = wait_ended(&merge2, &logs);
    assert_eq!(m[0].1, "COMPLETED", "merge {m:?}\n{}", read_logs(&logs));
    let read = |d: &Path| std::fs::read(d.join("summary.json")).expect("summary.json");
    assert!(
        read(&out.join("merged")) == read(&whole),
        "merged summary.json differs from the unsharded run's"
    );
}

// ---------------------------------------------------------------------------------------------
// Without Slurm: the scripts' checks, against a stand-in sbatch.

/// A folder holding an `sbatch` that logs its arguments and the study settings it was given
/// to `sbatch.log` and answers job ids 101, 102, ... as `sbatch --parsable` does. A
/// `--test-only` call is logged to `test-only.log` and fails, as Slurm's does, when it asks
/// for 99 CPUs per task.
fn fake_sbatch(dir: &Path) -> PathBuf {
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).expect("mkdir");
    let script = format!(
        "#!/bin/sh\n\
         case \"$*\" in *--test-only*) echo \"$*\" >> {d}/test-only.log\n\
           case \"$*\" in *--cpus-per-task=99*) echo 'allocation failure: Requested node configuration is not available' >&2; exit 1;; esac\n\
           echo 'sbatch: Job 1 to start at now' >&2; exit 0;; esac\n\
         n=$(($(cat {d}/n 2>/dev/null || echo 100) + 1)); echo $n > {d}/n\n\
         echo \"$* | SHARDS=$SHARDS SCENARIO=$SCENARIO DRONES=$DRONES SEED=$SEED BACKEND=$BACKEND QUADBATCH=$QUADBATCH OUT=$OUT\" >> {d}/sbatch.log\n\
         echo $n\n",
        d = dir.display()
    );
    let p = bin.join("sbatch");
    std::fs::write(&p, script).expect("write sbatch");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    bin
}

#[test]
fn submit_checks_the_array_against_the_shard_count_and_keeps_the_study() {
    let tmp = TempDir::new("slurm-submit");
    let bin = fake_sbatch(tmp.path());
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = tmp.path().join("study");
    let scenario = s(&repo("scenarios/hover_f450.toml")).to_string();
    let log = tmp.path().join("sbatch.log");
    let calls = || std::fs::read_to_string(&log).unwrap_or_default();
    let submit = |env: &[(&str, &str)], args: &[&str]| {
        let mut c = bash(&repo("deploy/slurm/submit.sh"), env, args);
        c.env("PATH", &path).env("OUT", &out);
        run(c)
    };
    let refused = |o: &Output, want: &str| {
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "refused: {err}");
        assert!(err.contains(want), "`{want}` in: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    };
    let base = [
        ("SCENARIO", scenario.as_str()),
        ("DRONES", "40"),
        ("QUADBATCH", QUADBATCH),
    ];
    let with = |extra: &[(&'static str, &'static str)]| -> Vec<(&str, &str)> {
        base.iter().chain(extra).copied().collect()
    };

    // Refused before anything is submitted.
    refused(&submit(&with(&[]), &[]), "set SHARDS");
    refused(
        &submit(&with(&[("SHARDS", "4")]), &["--array=0-3:2"]),
        "no steps",
    );
    refused(
        &submit(&with(&[("SHARDS", "4")]), &["--array=0-4"]),
        "index 4 is past the last shard",
    );
    refused(
        &submit(&with(&[("SHARDS", "4")]), &["--array", "2,5"]),
        "index 5 is past the last shard",
    );
    refused(
        &submit(
            &[
                ("SHARDS", "4"),
                ("SCENARIO", &scenario),
                ("QUADBATCH", "no-such-quadbatch"),
            ],
            &[],
        ),
        "QUADBATCH=no-such-quadbatch: not found",
    );
    refused(
        &submit(&with(&[("SHARDS", "4")]), &["--cpus-per-task=99"]),
        "no node can run these tasks: sbatch --test-only says 'allocation failure: Requested node configuration is not available'",
    );
    assert_eq!(calls(), "", "nothing submitted");

    // The study: the array 0..3 with logs under OUT/logs, then the merge after it, whatever
    // its tasks' outcome (afterany), with the same settings.
    let o = submit(&with(&[("SHARDS", "4")]), &["--cpus-per-task=8"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let c = calls();
    let lines: Vec<&str> = c.lines().collect();
    assert_eq!(lines.len(), 2, "{c}");
    let o_ = s(&out);
    for want in [
        "--array=0-3 ".to_string(),
        format!("--output={o_}/logs/"),
        "--cpus-per-task=8".to_string(),
        "deploy/slurm/montecarlo.sbatch |".to_string(),
        format!("SHARDS=4 SCENARIO={scenario} DRONES=40 SEED= BACKEND=cpu"),
    ] {
        assert!(
            lines[0].contains(&want),
            "array call lacks `{want}`: {}",
            lines[0]
        );
    }
    for want in [
        "--dependency=afterany:101 ".to_string(),
        format!("--output={o_}/logs/"),
        "deploy/slurm/merge.sbatch |".to_string(),
        format!("SHARDS=4 SCENARIO={scenario}"),
    ] {
        assert!(
            lines[1].contains(&want),
            "merge call lacks `{want}`: {}",
            lines[1]
        );
    }
    assert!(
        !lines[1].contains("--cpus-per-task=8"),
        "the array's options stay off the merge"
    );
    assert!(
        out.join("logs").is_dir(),
        "OUT/logs exists before the jobs start"
    );
    // The controller was asked first, with the array's own options.
    let probes = std::fs::read_to_string(tmp.path().join("test-only.log")).unwrap_or_default();
    let probe = probes.lines().last().unwrap_or_default();
    assert!(
        probe.contains("--array=0-3 ") && probe.contains("--cpus-per-task=8"),
        "--test-only with the array's options: {probes}"
    );

    // A retry of one shard: SHARDS must be the study's, the rest comes from OUT/study.env.
    refused(
        &submit(&[("SHARDS", "8"), ("QUADBATCH", QUADBATCH)], &["--array=3"]),
        "records SHARDS=4, not 8",
    );
    refused(
        &submit(
            &[("SHARDS", "4"), ("DRONES", "41"), ("QUADBATCH", QUADBATCH)],
            &["--array=3"],
        ),
        "records DRONES=40, not 41",
    );
    let o = submit(&[("SHARDS", "4"), ("QUADBATCH", QUADBATCH)], &["--array=3"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let c = calls();
    let retry: Vec<&str> = c.lines().skip(2).collect();
    assert_eq!(retry.len(), 2, "{c}");
    assert!(
        retry[0].contains("--array=3 ")
            && retry[0].contains(&format!("SHARDS=4 SCENARIO={scenario} DRONES=40 ")),
        "{}",
        retry[0]
    );
    assert!(
        retry[1].contains("--dependency=afterany:103 "),
        "{}",
        retry[1]
    );
}

/// Runs montecarlo.sbatch by hand as Slurm would start task `id` of an array, with a stand-in
/// binary (`true`) so that only the script's own checks can fail it.
fn task(id: &str, min: &str, max: &str, step: &str, shards: Option<&str>) -> Output {
    let mut c = bash(&repo("deploy/slurm/montecarlo.sbatch"), &[], &[]);
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("SLURM_")) {
        c.env_remove(k);
    }
    c.env("QUADBATCH", "true")
        .env("SLURM_ARRAY_TASK_ID", id)
        .env("SLURM_ARRAY_TASK_MIN", min)
        .env("SLURM_ARRAY_TASK_MAX", max)
        .env("SLURM_ARRAY_TASK_STEP", step);
    if let Some(m) = shards {
        c.env("SHARDS", m);
    }
    run(c)
}

#[test]
fn the_array_script_refuses_tasks_that_are_not_shards_of_the_study() {
    let ok = task("3", "3", "3", "1", Some("4"));
    assert!(
        ok.status.success(),
        "a retry of shard 3 of 4: {}",
        text(&ok.stderr)
    );
    for (o, want) in [
        (task("0", "0", "6", "2", Some("8")), "a step of 2"),
        (task("4", "0", "4", "1", Some("4")), "past the last shard"),
        (task("1", "0", "7", "1", Some("4")), "past the last shard"),
        (task("0", "0", "3", "1", None), "SHARDS"),
        (task("0", "0", "3", "1", Some("0")), "SHARDS=0"),
    ] {
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(want), "`{want}` in: {err}");
    }
}

#[test]
fn the_merge_script_names_every_shard_and_no_stale_one() {
    let tmp = TempDir::new("slurm-merge");
    let out = tmp.path().join("study");
    // A stale folder of an earlier study with more shards: a glob would take it.
    for k in 0..5 {
        std::fs::create_dir_all(out.join(format!("shard-{k}"))).expect("mkdir");
    }
    let echo = tmp.path().join("echo-args");
    std::fs::write(&echo, "#!/bin/sh\nprintf '%s\\n' \"$@\"\n").expect("write");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&echo, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let o = run(bash(
        &repo("deploy/slurm/merge.sbatch"),
        &[("SHARDS", "4"), ("OUT", s(&out)), ("QUADBATCH", s(&echo))],
        &[],
    ));
    assert!(o.status.success(), "{}", text(&o.stderr));
    let got = text(&o.stdout);
    let mut want = vec!["merge".to_string(), s(&out.join("merged")).to_string()];
    want.extend((0..4).map(|k| s(&out.join(format!("shard-{k}"))).to_string()));
    want.push("--overwrite".to_string());
    assert_eq!(got.lines().collect::<Vec<_>>(), want);
}

// ---------------------------------------------------------------------------------------------
// The thread count follows the allocation.

#[test]
fn threads_follow_slurm_cpus_per_task_and_rayon_num_threads_wins() {
    let tmp = TempDir::new("slurm-threads");
    // A count no machine's default gives (one more than its CPUs), so the test fails wherever the
    // variable is ignored; oversubscribing a short run is harmless.
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (alloc, explicit) = ((cpus + 1).to_string(), (cpus + 2).to_string());
    let threads = |env: &[(&str, &str)]| -> (Output, PathBuf) {
        let out = tmp.path().join(format!("r{}", env.len()));
        let mut c = Command::new(QUADBATCH);
        c.args([
            "run",
            s(&repo("scenarios/hover_f450.toml")),
            "--drones",
            "8",
        ])
        .args([
            "--backend",
            "cpu",
            "--quiet",
            "--overwrite",
            "--out",
            s(&out),
        ])
        .env_remove("RAYON_NUM_THREADS")
        .env_remove("SLURM_CPUS_PER_TASK")
        .envs(env.iter().copied());
        (c.output().expect("run quadbatch"), out)
    };
    let (o, out) = threads(&[("SLURM_CPUS_PER_TASK", &alloc)]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert_eq!(
        read_json(&out.join("run.json"))["threads"].to_string(),
        alloc,
        "SLURM_CPUS_PER_TASK={alloc}"
    );
    let (o, out) = threads(&[
        ("SLURM_CPUS_PER_TASK", &alloc),
        ("RAYON_NUM_THREADS", &explicit),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert_eq!(
        read_json(&out.join("run.json"))["threads"].to_string(),
        explicit,
        "RAYON_NUM_THREADS={explicit} over SLURM_CPUS_PER_TASK={alloc}"
    );
    let (o, _) = threads(&[("SLURM_CPUS_PER_TASK", "0")]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("SLURM_CPUS_PER_TASK") && err.trim_end().lines().count() == 1,
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// The Kubernetes manifest's two shell commands, run by hand.

/// The `args: - |` block of the container `name` in the manifest, unindented.
fn container_script(manifest: &str, name: &str) -> String {
    let from = manifest
        .find(&format!("- name: {name}\n"))
        .unwrap_or_else(|| panic!("no container `{name}`"));
    let rest = &manifest[from..];
    let at = rest.find("args:\n").expect("the container has args") + "args:\n".len();
    let mut lines = rest[at..].lines();
    let head = lines.next().expect("an args item");
    assert_eq!(head.trim(), "- |", "args is one literal block");
    let indent = head.len() - head.trim_start().len() + 2;
    lines
        .take_while(|l| l.trim().is_empty() || l.len() - l.trim_start().len() >= indent)
        .map(|l| l.get(indent..).unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn kubernetes_shard_and_merge_commands_reproduce_the_unsharded_run() {
    let manifest =
        std::fs::read_to_string(repo("deploy/k8s/montecarlo-job.yaml")).expect("read the manifest");
    for want in [
        "- name: BACKEND\n              value: cpu\n",
        "- name: DRONES\n",
        "- name: SEED\n",
        "imagePullPolicy: IfNotPresent",
    ] {
        assert!(manifest.contains(want), "manifest lacks `{want}`");
    }
    assert!(!manifest.contains(":latest"), "a fixed image tag");
    let (shard, merge) = (
        container_script(&manifest, "shard"),
        container_script(&manifest, "merge"),
    );

    let tmp = TempDir::new("k8s");
    // `quadbatch` on PATH, as in the image.
    let bin = tmp.path().join("bin");
    std::fs::create_dir_all(&bin).expect("mkdir");
    std::os::unix::fs::symlink(QUADBATCH, bin.join("quadbatch")).expect("symlink");
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = tmp.path().join("study");
    let scenario = s(&repo("scenarios/robustness_f450.toml")).to_string();
    let sh = |script: &str, env: &[(&str, &str)]| {
        let mut c = Command::new("sh");
        c.args(["-c", script]).env("PATH", &path);
        for v in STUDY_VARS {
            c.env_remove(v);
        }
        let o = c.envs(env.iter().copied()).output().expect("run sh");
        assert!(o.status.success(), "{script}\n{}", text(&o.stderr));
    };
    // A stale shard of an earlier study with more shards: the merge must not take it.
    std::fs::create_dir_all(out.join("shard-2")).expect("mkdir");
    for k in ["0", "1"] {
        sh(
            &shard,
            &[
                ("JOB_COMPLETION_INDEX", k),
                ("SHARDS", "2"),
                ("SCENARIO", &scenario),
                ("OUT", s(&out)),
                ("DRONES", "30"),
                ("SEED", "11"),
                ("BACKEND", "cpu"),
            ],
        );
    }
    sh(&merge, &[("SHARDS", "2"), ("OUT", s(&out))]);

    let whole = tmp.path().join("whole");
    let o = Command::new(QUADBATCH)
        .args([
            "run",
            &scenario,
            "--drones",
            "30",
            "--seed",
            "11",
            "--backend",
            "cpu",
        ])
        .args(["--quiet", "--out", s(&whole)])
        .output()
        .expect("run quadbatch");
    assert!(o.status.success(), "unsharded run: {}", text(&o.stderr));
    let read = |d: &Path| std::fs::read(d.join("summary.json")).expect("summary.json");
    assert!(
        read(&out.join("merged")) == read(&whole),
        "merged summary.json differs from the unsharded run's"
    );
}
