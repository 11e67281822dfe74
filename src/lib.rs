//! formation-mc: Monte Carlo evaluation of multi-UAV formation collision-avoidance strategies.
//!
//! The modules follow the data flow: [`config`] (run files) → [`plan`] (what to run) →
//! [`backend`] (stepping the [`step`] stages) → [`metrics`] (records) → [`output`] (Parquet),
//! with [`topology`] and [`rng`] beside them and [`app`] tying them into the `fmc` commands.

pub mod analytics;
pub mod app;
pub mod backend;
pub mod bench;
pub mod claims;
pub mod config;
pub mod error;
pub mod formation;
pub mod gpu;
pub mod metrics;
pub mod output;
pub mod plan;
pub mod plot;
pub mod progress;
pub mod report;
pub mod rng;
pub mod stats;
pub mod step;
pub mod summary;
pub mod sweep;
pub mod topology;
pub mod verify;

pub use error::{Error, Result};
