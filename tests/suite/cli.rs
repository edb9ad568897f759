//! The `quadbatch` binary: `validate` on the golden folder, on a corrupted copy and on a
//! missing folder, and a small `simulate` run.

use crate::common::golden_dir;
use std::process::{Command, Output};

fn quadbatch(args: &[&str]) -> Output {
    let exe = env!("CARGO_BIN_EXE_quadbatch");
    Command::new(exe)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {exe}: {e}"))
}

fn text(b: &[u8]) -> String {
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
