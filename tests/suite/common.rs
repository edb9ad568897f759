//! Helpers shared by the test modules: golden-file location, temporary folders, a tiny
//! deterministic random generator and NaN-safe comparisons.

use quadbatch::Batch;
use quadbatch::backend::gpu::GpuContext;
use quadbatch::batch::Scalar;
use quadbatch::engine::Engine;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

/// The repository's copy of the oracle's golden files (`tests/data/golden`); panics with the
/// path when it is missing.
pub(crate) fn golden_dir() -> PathBuf {
    let dir = quadbatch::validate::default_golden_dir();
    assert_eq!(
        dir,
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden"),
        "the tests read the golden files of this checkout"
    );
    assert!(
        dir.is_dir(),
        "golden folder {} is missing: the oracle's files are part of the repository",
        dir.display()
    );
    dir
}

/// One golden file by name; panics with the path when it is missing.
pub(crate) fn golden_file(name: &str) -> PathBuf {
    let p = golden_dir().join(name);
    assert!(p.is_file(), "golden file {} is missing", p.display());
    p
}

/// A fresh folder under the system temp dir, removed on drop.
pub(crate) struct TempDir(PathBuf);

impl TempDir {
    pub(crate) fn new(label: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let p = std::env::temp_dir().join(format!(
            "quadbatch-suite-{label}-{}-{n}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&p)
            .unwrap_or_else(|e| panic!("cannot create temp dir {}: {e}", p.display()));
        TempDir(p)
    }

    pub(crate) fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Reads a JSON file into a `serde_json::Value`.
/// `scenarios/robustness_f450.toml` with random impulses at `rate` [1/s] lasting `duration` [s]
/// (force 0.5 - 4 N, torque 0.005 - 0.05 N m) and the `[faults]` table `faults` (TOML
/// lines), parsed as scenario `origin`; model, duration and recording are the caller's.
pub(crate) fn robustness_with(
    rate: f64,
    duration: f64,
    faults: &str,
    origin: &str,
) -> quadbatch::scenario::Scenario {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/robustness_f450.toml");
    let base = std::fs::read_to_string(&path).expect("read robustness_f450.toml");
    let impulses = format!(
        "impulses = {{ rate = {rate:?}, force = {{ dist = \"uniform\", min = 0.5, max = 4.0 }}, \
         torque = {{ dist = \"uniform\", min = 0.005, max = 0.05 }}, duration = {duration:?} }}\ngusts = {{"
    );
    let base = base.replacen("gusts = {", &impulses, 1);
    quadbatch::scenario::Scenario::from_toml(&format!("{base}\n[faults]\n{faults}\n"), origin)
        .expect("valid")
}

pub(crate) fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("cannot parse {}: {e}", path.display()))
}

/// Writes a `serde_json::Value` (float_roundtrip keeps every f64 exact).
pub(crate) fn write_json(path: &Path, v: &serde_json::Value) {
    let text = serde_json::to_string(v).expect("serialising a parsed JSON value cannot fail");
    std::fs::write(path, text).unwrap_or_else(|e| panic!("cannot write {}: {e}", path.display()));
}

/// Knuth's MMIX linear congruential generator: deterministic and dependency free.
pub(crate) struct Lcg(u64);

impl Lcg {
    pub(crate) fn new(seed: u64) -> Self {
        Lcg(seed ^ 0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [0, 1), from the 53 high bits.
    pub(crate) fn unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in [-a, a).
    pub(crate) fn sym(&mut self, a: f64) -> f64 {
        self.range(-a, a)
    }
}

/// `|a - b|`, infinite when either is NaN (so that a NaN never passes a `<=` bound).
pub(crate) fn diff(a: f64, b: f64) -> f64 {
    quadbatch::validate::abs_diff(a, b)
}

/// Max of `|a_i - b_i|`, NaN-safe.
pub(crate) fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "compared vectors differ in length");
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max(diff(*x, *y)))
}

/// Bitwise equality of two state vectors (f32 values widened to f64 are exact).
pub(crate) fn bits_equal(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The drones `idx` of `batch` as a batch of their own.
pub(crate) fn subset<T: Scalar>(batch: &Batch<T>, idx: &[usize]) -> Batch<T> {
    let m = batch.model();
    let mut out = Batch::<T>::uniform(
        m,
        idx.len(),
        &batch.params(idx[0]),
        &batch.state(idx[0]),
        &batch.input(idx[0]),
    )
    .expect("valid");
    for (j, &i) in idx.iter().enumerate() {
        out.set_params(j, &batch.params(i)).expect("valid");
        out.set_state(j, &batch.state(i)).expect("finite");
        out.set_input(j, &batch.input(i)).expect("finite");
    }
    out
}

/// One device for the whole test binary; lavapipe on 2 cores gains nothing from several.
pub(crate) fn context() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Option<Arc<GpuContext>>> = OnceLock::new();
    CTX.get_or_init(
        || match GpuContext::new(std::env::var("QUADBATCH_ADAPTER").ok().as_deref()) {
            Ok(c) => Some(Arc::new(c)),
            Err(e) => {
                if std::env::var("QUADBATCH_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("QUADBATCH_REQUIRE_GPU=1 but no GPU adapter: {e}");
                }
                None
            }
        },
    )
    .clone()
}

/// Serialises GPU tests: they share one device and one queue.
pub(crate) fn lock() -> std::sync::MutexGuard<'static, ()> {
    static L: Mutex<()> = Mutex::new(());
    L.lock().unwrap_or_else(|e| e.into_inner())
}

/// Reports a skipped test (or part of one) on one line of stderr, `skipped <test>: why`.
/// Written to the stderr handle itself, not with `println!`/`eprintln!`, which the test
/// harness captures and drops for a passing test: a skip must show in `cargo test` output.
pub(crate) fn skip(why: &str) {
    use std::io::Write;
    let thread = std::thread::current();
    let test = thread.name().unwrap_or("test");
    // Nothing to do if stderr is gone; the test itself has passed.
    let _ = writeln!(std::io::stderr(), "skipped {test}: {why}");
}

/// The one-line reason of every GPU test skipped without an adapter.
pub(crate) const NO_ADAPTER: &str = "no wgpu adapter (set QUADBATCH_REQUIRE_GPU=1 to fail instead)";

/// A shipped scenario of `scenarios/` by file name.
pub(crate) fn scenario(name: &str) -> quadbatch::scenario::Scenario {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name);
    quadbatch::scenario::Scenario::load(&p).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// `s` compiled for `drones` drones.
pub(crate) fn plan(s: &quadbatch::scenario::Scenario, drones: u64) -> quadbatch::mc::Plan {
    quadbatch::mc::Plan::new(s, Some(drones), None).unwrap_or_else(|e| panic!("plan: {e}"))
}

/// Reference, CPU, and the GPU when an adapter exists.
pub(crate) fn engines() -> Vec<Engine> {
    let mut v = vec![Engine::Reference, Engine::Cpu];
    match context() {
        Some(c) => v.push(Engine::Gpu(c)),
        None => skip("gpu engine left out: no wgpu adapter"),
    }
    v
}

/// The study of plan `p` on `engine` (the GPU under the suite's adapter lock).
pub(crate) fn sim(p: &quadbatch::mc::Plan, engine: &Engine) -> Vec<quadbatch::mc::DroneOutcome> {
    let _guard = engine.is_gpu().then(lock);
    engine
        .run(p, 0..p.drones, &|_| {}, None)
        .unwrap_or_else(|e| panic!("{}: {e}", engine.name()))
}

/// The stepping API on `engine` with `opts`, the scenario `s` (panics naming the engine).
pub(crate) fn stepper(
    s: &quadbatch::scenario::Scenario,
    opts: &quadbatch::sim::SimOptions,
    engine: &Engine,
) -> quadbatch::sim::Sim {
    quadbatch::sim::Sim::with_engine(s, opts, engine.clone())
        .unwrap_or_else(|e| panic!("{}: {e}", engine.name()))
}
