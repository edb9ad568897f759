//! Every golden file on every backend, with the SPEC 7.4 bounds of `quadbatch::validate`, and
//! proof that the checks bite: a corrupted copy of a file fails exactly at the corrupted case.

use crate::common::{TempDir, golden_dir, golden_file, read_json, write_json};
use quadbatch::validate::{self, CaseResult, Evaluator, F32_TRAJECTORY_MIXED};
use quadbatch::{CpuBackend, ReferenceBackend};
use std::collections::BTreeSet;
use std::path::Path;

/// Case ids of a golden file with a case schema (`quadrotor-oracle/...` and a `cases` array),
/// read straight from the JSON so that a reader which silently drops cases is caught.
fn case_ids(path: &Path) -> Option<BTreeSet<String>> {
    let v = read_json(path);
    let schema = v.get("schema")?.as_str()?;
    if !schema.starts_with("quadrotor-oracle/") {
        return None;
    }
    let cases = v.get("cases")?.as_array()?;
    Some(
        cases
            .iter()
            .map(|c| {
                c.get("id")
                    .and_then(|i| i.as_str())
                    .unwrap_or_else(|| panic!("{}: a case without an id", path.display()))
                    .to_string()
            })
            .collect(),
    )
}

fn failures(results: &[CaseResult]) -> Vec<&CaseResult> {
    results.iter().filter(|r| !r.pass()).collect()
}

fn describe(rs: &[&CaseResult]) -> String {
    rs.iter()
        .map(|r| {
            format!(
                "  {} [{}]: metric {:e} > bound {:e}",
                r.id, r.group, r.metric, r.bound
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn check_all_files(ev: &mut dyn Evaluator) {
    let dir = golden_dir();
    let files = quadbatch::oracle::json_files(&dir)
        .unwrap_or_else(|e| panic!("cannot list golden folder {}: {e}", dir.display()));
    let mut with_cases = 0;
    let mut report = String::new();
    for f in &files {
        let expected = case_ids(f);
        let results = validate::check_file(f, ev)
            .unwrap_or_else(|e| panic!("{} on {}: {e}", f.display(), ev.name()));
        match (expected, results) {
            (None, None) => {}
            (Some(ids), Some(results)) => {
                with_cases += 1;
                assert!(
                    !ids.is_empty(),
                    "{}: a case schema with no cases",
                    f.display()
                );
                assert!(
                    !results.is_empty(),
                    "{} on {}: check_file returned no results for {} cases",
                    f.display(),
                    ev.name(),
                    ids.len()
                );
                let checked: BTreeSet<String> = results.iter().map(|r| r.id.clone()).collect();
                let unchecked: Vec<&String> = ids.difference(&checked).collect();
                assert!(
                    unchecked.is_empty(),
                    "{} on {}: cases never checked: {unchecked:?}",
                    f.display(),
                    ev.name()
                );
                let bad = failures(&results);
                if !bad.is_empty() {
                    report.push_str(&format!(
                        "{} on {}: {} of {} checks fail:\n{}\n",
                        f.display(),
                        ev.name(),
                        bad.len(),
                        results.len(),
                        describe(&bad)
                    ));
                }
                println!(
                    "{} on {}: {} checks of {} cases pass",
                    f.display(),
                    ev.name(),
                    results.len(),
                    ids.len()
                );
            }
            (Some(_), None) => panic!(
                "{}: has a case schema but check_file on {} treated it as having none",
                f.display(),
                ev.name()
            ),
            (None, Some(r)) => panic!(
                "{}: has no case schema but check_file on {} returned {} results",
                f.display(),
                ev.name(),
                r.len()
            ),
        }
    }
    // The oracle ships derivative, trajectory and analytic files for both models (README):
    // at least those five must have been found and checked.
    assert!(
        with_cases >= 5,
        "only {with_cases} golden files with cases in {}",
        dir.display()
    );
    assert!(report.is_empty(), "golden checks failed:\n{report}");
}

#[test]
fn golden_files_pass_on_reference() {
    check_all_files(&mut ReferenceBackend::new());
}

#[test]
fn golden_files_pass_on_cpu() {
    check_all_files(&mut CpuBackend::new());
}

/// Copies a golden file into a fresh temp dir, applies `edit` to one case (chosen by `pick`)
/// and returns the folder, the copy's path and the corrupted case's id.
pub(crate) fn corrupted_copy(
    name: &str,
    pick: impl Fn(&serde_json::Value) -> bool,
    edit: impl Fn(&mut serde_json::Value),
) -> (TempDir, std::path::PathBuf, String) {
    let mut v = read_json(&golden_file(name));
    let cases = v
        .get_mut("cases")
        .and_then(|c| c.as_array_mut())
        .unwrap_or_else(|| panic!("{name}: no `cases` array"));
    let case = cases
        .iter_mut()
        .find(|c| pick(c))
        .unwrap_or_else(|| panic!("{name}: no case suitable for the corruption"));
    let id = case["id"].as_str().expect("case id").to_string();
    edit(case);
    let tmp = TempDir::new("corrupt");
    let path = tmp.path().join(name);
    write_json(&path, &v);
    (tmp, path, id)
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().expect("a number")
}

/// The derivative corruption used here and by the CLI test: `xdot[3]` of the first `generic`
/// case whose `|xdot[3]|` is at least 1e-3 of its block scale, scaled by (1 + 1e-6). The
/// scaled metric then moves by >= 1e-9, four orders above the f64 bound of 1e-13.
pub(crate) fn corrupt_derivative_a() -> (TempDir, std::path::PathBuf, String, f64) {
    let pick = |c: &serde_json::Value| {
        let generic = c["tags"]
            .as_array()
            .is_some_and(|t| t.iter().any(|s| s == "generic"));
        generic && num(&c["xdot"][3]).abs() >= 1e-3 * num(&c["error_scale"][1])
    };
    let (tmp, path, id) = corrupted_copy("derivatives_model_a.json", pick, |c| {
        let x = num(&c["xdot"][3]);
        c["xdot"][3] = serde_json::json!(x * (1.0 + 1e-6));
    });
    // The metric shift the corruption must produce: |x * 1e-6| / error_scale[1].
    let v = read_json(&path);
    let c = v["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .find(|c| c["id"] == id.as_str())
        .expect("the corrupted case");
    let shift = num(&c["xdot"][3]).abs() * 1e-6 / (1.0 + 1e-6) / num(&c["error_scale"][1]);
    (tmp, path, id, shift)
}

/// Asserts that the failing checks all belong to case `id` (and that there are some); returns
/// them.
fn assert_only_case_fails<'a>(results: &'a [CaseResult], id: &str) -> Vec<&'a CaseResult> {
    let bad = failures(results);
    let bad_ids: BTreeSet<&str> = bad.iter().map(|r| r.id.as_str()).collect();
    assert_eq!(
        bad_ids,
        BTreeSet::from([id]),
        "exactly the corrupted case must fail; failing:\n{}",
        describe(&bad)
    );
    bad
}

#[test]
fn corrupted_derivative_fails_exactly_that_case() {
    let (_tmp, path, id, shift) = corrupt_derivative_a();
    let results = validate::check_file(&path, &mut ReferenceBackend::new())
        .expect("the corrupted copy still parses")
        .expect("the corrupted copy still has a case schema");
    let bad = assert_only_case_fails(&results, &id);
    // The failing check is the derivative itself, and its metric is the injected shift up to
    // the f64 error of the implementation (<= the 1e-13 bound it passes uncorrupted).
    let r = bad
        .iter()
        .find(|r| !r.group.starts_with("aux."))
        .expect("the failing check is the derivative");
    assert!(
        (r.metric - shift).abs() <= validate::F64_DERIVATIVE_SCALED,
        "metric {:e} should equal the injected shift {shift:e}",
        r.metric
    );
}

/// Perturbation of a final position component [m] for the trajectory corruption.
pub(crate) const POSITION_KICK: f64 = 1e-2;

#[test]
fn corrupted_trajectory_fails_exactly_that_case_on_cpu() {
    // Pick an RK4 case whose final position block is small enough that a 1e-2 m kick moves the
    // mixed metric (|d| / max(max|pos|, 1)) above twice the largest f32 bound, 5e-4: then the
    // kick fails whatever the case's own f32 error, which passes below its bound.
    let pick = |c: &serde_json::Value| {
        let pmax = (0..3).fold(1.0f64, |m, k| m.max(num(&c["x_final"][k]).abs()));
        c["integrator"] == "rk4" && POSITION_KICK / pmax > 2.0 * F32_TRAJECTORY_MIXED
    };
    let (_tmp, path, id) = corrupted_copy("trajectories_model_a.json", pick, |c| {
        let x = num(&c["x_final"][0]);
        c["x_final"][0] = serde_json::json!(x + POSITION_KICK);
    });
    let results = validate::check_file(&path, &mut CpuBackend::new())
        .expect("the corrupted copy still parses")
        .expect("the corrupted copy still has a case schema");
    assert_only_case_fails(&results, &id);
}

#[test]
fn validate_without_golden_checks_the_repository_copy() {
    let dir = crate::common::golden_dir();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_quadbatch"))
        .args(["validate", "--backend", "cpu"])
        .output()
        .expect("run quadbatch validate");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "validate failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains(&format!("golden: {}", dir.display())),
        "reads tests/data/golden: {stdout}"
    );
    let last = stdout.lines().last().unwrap_or_default();
    assert!(
        last.ends_with("PASS") && !last.starts_with("0 groups"),
        "{last}"
    );
}
