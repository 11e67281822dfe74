//! `estimate.json`: what `fmc estimate` found, beside the weighted rows it ran
//! (docs/estimate.md). `fmc stats`, `plot` and `report` read each point's normalizer from it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The file's name in the dataset folder.
pub const ESTIMATE: &str = "estimate.json";

/// The budgets of an estimate, per sweep point (None: no such budget).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Rollouts (flights, for splitting: every branch counts).
    pub max_rollouts: Option<u64>,
    /// UAV-steps simulated (splitting's replays included).
    pub max_agent_steps: Option<f64>,
    /// Seconds of wall time.
    pub max_seconds: Option<f64>,
}

/// One stage of an estimate: a Monte Carlo look, a cross-entropy stage, a look of the final
/// importance sample, a batch of splitting replicates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// The `stage` column of its rows (splitting: the first replicate of the batch).
    pub stage: u32,
    /// `mc`, `cross-entropy`, `is` or `ams`.
    pub kind: String,
    /// Rollouts it ran.
    pub rollouts: u64,
    /// Cross-entropy: the level reached (the (1 − ρ) quantile of the score, capped at 0).
    pub level: Option<f64>,
    /// Cross-entropy: |μ| of the tilt it sampled from.
    pub tilt_norm: Option<f64>,
    /// Looks: the estimate after it, and its interval at the look's level.
    pub p: Option<f64>,
    /// Lower end.
    pub ci_low: Option<f64>,
    /// Upper end.
    pub ci_high: Option<f64>,
}

/// The estimate at one sweep point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointEstimate {
    /// Sweep point.
    pub point: u32,
    /// Its swept values (dotted path → value).
    pub values: serde_json::Map<String, serde_json::Value>,
    /// `mc`, `is` or `ams`.
    pub method: String,
    /// Why that method (auto) or that it was asked for.
    pub method_reason: String,
    /// The estimate of P(event).
    pub p: f64,
    /// Lower end of the interval.
    pub ci_low: f64,
    /// Upper end; None where the method gives no bound (no event seen under a proposal).
    pub ci_high: Option<f64>,
    /// (ci_high − ci_low) / 2 / p; None for p = 0.
    pub rel_half_width: Option<f64>,
    /// How the interval is made, and what it covers.
    pub interval: String,
    /// Counted rows with the event.
    pub events: u64,
    /// Rollouts run (every stage, every branch).
    pub rollouts: u64,
    /// UAV-steps simulated.
    pub agent_steps: f64,
    /// Wall time, s.
    pub seconds: f64,
    /// The effective number of events: (Σ w·1{event})² / Σ (w·1{event})² over the counted
    /// rows (plain Monte Carlo: the events).
    pub ess: f64,
    /// Why it stopped: `rel-ci`, `max-rollouts`, `max-agent-steps`, `max-seconds`, `extinct`.
    pub stopping: String,
    /// p = Σ over counted rows of weight · 1{event} / normalizer.
    pub normalizer: f64,
    /// The stages, in order.
    pub stages: Vec<Stage>,
    /// The DuckDB query that recomputes `p` from the rows.
    pub sql: String,
    /// What plain Monte Carlo of fixed size needs for the same relative half-width at this p:
    /// z²(1 − p)/(rel_ci² p) rollouts of the whole horizon, in UAV-steps (None for p = 0 or 1).
    pub plain_mc_agent_steps: Option<f64>,
}

/// `estimate.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimateFile {
    /// fmc version that wrote it.
    pub fmc_version: String,
    /// The run file.
    pub source_file: String,
    /// The event, as parsed.
    pub event: String,
    /// The event as a SQL condition on `rollouts/`.
    pub event_sql: String,
    /// What `--method` asked for.
    pub method_asked: String,
    /// The intervals' confidence level.
    pub confidence: f64,
    /// The relative half-width it stops at.
    pub rel_ci: f64,
    /// Budgets per point.
    pub budget: Budget,
    /// The run seed.
    pub seed: u64,
    /// `running` until every point is done, then `complete`.
    pub status: String,
    /// How non-finite rollouts count.
    pub nonfinite: String,
    /// With one point: its estimate (null for a sweep: see `points`).
    pub p: Option<f64>,
    /// With one point: its interval's lower end.
    pub ci_low: Option<f64>,
    /// With one point: its interval's upper end.
    pub ci_high: Option<f64>,
    /// Rollouts run, over every point.
    pub rollouts: u64,
    /// UAV-steps simulated, over every point.
    pub agent_steps: f64,
    /// Every point done so far.
    pub points: Vec<PointEstimate>,
}

impl EstimateFile {
    /// Reads `dir/estimate.json`, None when there is none (a plain run's dataset).
    pub fn read(dir: &Path) -> Result<Option<EstimateFile>> {
        let path = dir.join(ESTIMATE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => {
                return Err(Error::Dataset {
                    path,
                    message: format!("cannot read it: {e}"),
                });
            }
        };
        serde_json::from_str(&text).map(Some).map_err(|e| Error::Dataset {
            path,
            message: format!("is not an estimate.json fmc wrote: {e}"),
        })
    }

    /// The normalizer of `point`, if it was estimated.
    pub fn normalizer(&self, point: u32) -> Option<f64> {
        self.points
            .iter()
            .find(|p| p.point == point)
            .map(|p| p.normalizer)
    }
}
