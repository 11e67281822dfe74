//! Result records: what a backend hands to the output writer, one per rollout and per UAV,
//! plus sampled traces. The writer cannot tell the backends apart except by `backend`.

use crate::model::Precision;
use crate::model::step::metrics::EventCounts;

/// Which backend ran a rollout: the `backend` column.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The CPU path (rayon).
    Cpu,
    /// The GPU path (wgpu).
    Gpu,
}

impl Backend {
    /// Column value.
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Gpu => "gpu",
        }
    }
}

/// How a rollout ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// Ran the whole horizon.
    Ok,
    /// A state left the finite range (docs/model.md §9); the rollout stopped there, and its
    /// metrics are null in the dataset.
    Nonfinite,
    /// No draw of its start met `randomize.min_initial_*` (never written: the run stops with an
    /// error naming the setting).
    Infeasible,
}

impl Status {
    /// Column value.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Nonfinite => "nonfinite",
            Status::Infeasible => "infeasible",
        }
    }
}

/// One row of `rollouts/`.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutRecord {
    /// Sweep point index.
    pub point: u32,
    /// Rollout index within the point.
    pub rollout: u32,
    /// Run seed.
    pub seed: u64,
    /// The backend that ran it.
    pub backend: Backend,
    /// The precision it ran in.
    pub precision: Precision,
    /// How it ended.
    pub status: Status,
    /// Steps that ran.
    pub steps_completed: u64,
    /// docs/model.md §9, in SI units.
    pub min_separation_m: f64,
    /// Pair events below the collision distance after the start (t > 0).
    pub collisions: u32,
    /// Pair events below d_min after the start.
    pub safety_violations: u32,
    /// Smallest obstacle surface distance; None without obstacles.
    pub min_obstacle_clearance_m: Option<f64>,
    /// Events inside an obstacle after the start.
    pub obstacle_hits: u32,
    /// Events within d_min,o of an obstacle after the start.
    pub obstacle_violations: u32,
    /// The events of the start itself (t = 0, before the controller acts).
    pub at_start: EventCounts,
    /// How often the UAVs' initial jitter was drawn again (`randomize.min_initial_separation_m`).
    pub initial_redraws: u32,
    /// How often the obstacles were drawn again (`randomize.min_initial_obstacle_clearance_m`).
    pub obstacle_redraws: u32,
    /// First time after which every neighbour distance stays above r1; None (null in Parquet)
    /// if no neighbour distance was ever at or below r1, +∞ if one still is at the end.
    pub recovery_time_s: Option<f64>,
    /// Mean formation error over the last 10% of the horizon.
    pub formation_error_final_m: f64,
    /// RMS formation error over the horizon.
    pub formation_error_rms_m: f64,
    /// Max formation error after settle_s.
    pub formation_error_max_m: f64,
    /// Σ over UAVs of ∫‖a‖ dt.
    pub control_effort: f64,
    /// Its place in an estimate (`fmc estimate`, docs/estimate.md); a plain run's rows are
    /// [`Weighting::plain`].
    pub weighting: Weighting,
}

/// What a row weighs in an estimate (docs/estimate.md): P(event) =
/// Σ over counted rows of weight · 1{event} / the point's normalizer in `estimate.json`
/// (a plain run: every row counted with weight 1, the normalizer its rollouts).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Weighting {
    /// The estimator's stage: a Monte Carlo batch, a cross-entropy stage or the final sample
    /// of importance sampling, the splitting iteration that created the rollout (0 in a plain
    /// run).
    pub stage: u32,
    /// The independent unit of the estimate the row belongs to: rows of one replicate are
    /// dependent (a splitting run's particles), rows of different ones independent. A plain
    /// run's row is its own replicate (its rollout index).
    pub replicate: u32,
    /// ln of the row's weight: the likelihood ratio of its start (importance sampling) or the
    /// splitting weight of the level it ended at; 0 in a plain run.
    pub log_weight: f64,
    /// Whether the row enters the estimate (cross-entropy stages only learn the proposal).
    pub counted: bool,
}

impl Weighting {
    /// A plain run's row: counted, weight 1, its own replicate.
    pub fn plain(rollout: u32) -> Self {
        Self {
            stage: 0,
            replicate: rollout,
            log_weight: 0.0,
            counted: true,
        }
    }
}

/// One row of `uavs/`.
#[derive(Clone, Debug, PartialEq)]
pub struct UavRecord {
    /// Sweep point index.
    pub point: u32,
    /// Rollout index.
    pub rollout: u32,
    /// UAV number, from 1 as in the run file.
    pub uav: u32,
    /// Smallest distance to any other UAV, m.
    pub min_separation_m: f64,
    /// ∫‖a‖ dt, m/s.
    pub control_effort: f64,
    /// Largest deviation of its speed from the formation's mean speed, m/s.
    pub max_speed_deviation_mps: f64,
    /// False for a UAV of a rollout that went non-finite (its metrics are then null in the
    /// dataset; not a column).
    pub finite: bool,
}

/// Sampled trajectory rows of `traces/`, column by column.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trace {
    /// Sweep point of every row.
    pub point: Vec<u32>,
    /// Rollout of every row.
    pub rollout: Vec<u32>,
    /// UAV number (from 1).
    pub uav: Vec<u32>,
    /// Time, s.
    pub t: Vec<f64>,
    /// Position, m.
    pub pos: [Vec<f64>; 3],
    /// Velocity, m/s.
    pub vel: [Vec<f64>; 3],
    /// Speed, m/s.
    pub speed: Vec<f64>,
    /// Flight-path angle, degrees.
    pub pitch_deg: Vec<f64>,
    /// Heading, degrees.
    pub heading_deg: Vec<f64>,
    /// Formation error of the rollout at that time, m.
    pub formation_error_m: Vec<f64>,
    /// Distance of this UAV's reference point p_i − off_i from the mean reference point, m.
    pub reference_deviation_m: Vec<f64>,
}

impl Trace {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.t.len()
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
    /// Appends a copy of another trace's rows.
    pub fn extend_from(&mut self, other: &Trace) {
        self.point.extend_from_slice(&other.point);
        self.rollout.extend_from_slice(&other.rollout);
        self.uav.extend_from_slice(&other.uav);
        self.t.extend_from_slice(&other.t);
        for k in 0..3 {
            self.pos[k].extend_from_slice(&other.pos[k]);
            self.vel[k].extend_from_slice(&other.vel[k]);
        }
        self.speed.extend_from_slice(&other.speed);
        self.pitch_deg.extend_from_slice(&other.pitch_deg);
        self.heading_deg.extend_from_slice(&other.heading_deg);
        self.formation_error_m.extend_from_slice(&other.formation_error_m);
        self.reference_deviation_m
            .extend_from_slice(&other.reference_deviation_m);
    }
}

/// Everything one rollout produced.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutResult {
    /// The `rollouts/` row.
    pub rollout: RolloutRecord,
    /// The `uavs/` rows.
    pub uavs: Vec<UavRecord>,
    /// Sampled trace, when this rollout is traced. Boxed: a trace is fifteen vectors, and
    /// a unit's results are moved a few times on their way to the writer.
    pub trace: Option<Box<Trace>>,
}
