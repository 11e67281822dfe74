//! formation-mc: Monte Carlo evaluation of multi-UAV formation collision-avoidance strategies.
//!
//! The folders follow the data flow, and each imports only the ones before it:
//! [`model`] (run files, sweeps, plans, the step) → [`data`] (records, Parquet, the dataset
//! folder) → [`run`] (run plans, executors on the CPU and the GPU, the chunk writer, progress,
//! the run summary) → [`analysis`] (statistics, plots, the report, `check`, `claims`, `verify`,
//! `bench`). [`error`] and [`statistics`] stand beside them and import nothing of the crate.

pub mod analysis;
pub mod data;
pub mod error;
pub mod model;
pub mod run;
pub mod statistics;

pub use error::{Error, Result};

/// Says loudly that a test (or part of one) did not run and why: written to the process's
/// stderr directly, which the test harness does not capture (`println!` in a passing test is
/// shown only with `--nocapture`), so the line stands in every `cargo test` log.
#[doc(hidden)]
pub fn skipped(what: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED {what}");
}
