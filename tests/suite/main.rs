//! Integration test suite of the quadbatch core, one binary so that wgpu links once.
//!
//! Golden files are read at run time from the repository's copy in `tests/data/golden`
//! ([`quadbatch::validate::default_golden_dir`]); no number from them is copied here.
//! Every tolerance is a SPEC 7.4 constant from `quadbatch::validate` or is derived in a comment
//! next to the assertion.

mod cli;
mod closed_loop;
mod common;
mod control;
mod cpu_vs_reference;
mod errors;
mod fault_tolerant;
mod geometric;
mod golden;
mod gpu;
mod invariants;
mod layout;
mod model_description;
mod montecarlo;
mod pinned;
mod plot;
mod record;
mod reproduce;
mod scenario;
mod sim;
mod slurm;
mod study_dir;
mod view;
