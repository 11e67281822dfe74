//! `fmc stats`: statistics over a dataset folder as one typed result, [`Stats`], and its three
//! renderings (JSON, CSV, an aligned table). `fmc plot` and `fmc report` use the same type.
//!
//! Streams every `rollouts/*.parquet` file batch by batch; per group (default: sweep point) it
//! keeps counts and the values the quantiles need (8 bytes per rollout and metric). Quantiles are
//! type 7 (DuckDB's `quantile_cont`, numpy's default); rates carry 95% Wilson intervals.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use arrow_array::{Array, BooleanArray, Float64Array, StringArray, UInt32Array, UInt64Array};
use arrow_schema::DataType;
use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use crate::data::reader::{DatasetReader, column, f64s, meta, strs, u32s};
use crate::error::{Error, Result};
use crate::statistics::{quantile_sorted, sorted, wilson};

/// Output format of `fmc stats`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// An aligned table for a terminal, within 100 columns where it can: the rates, the
    /// 5% minimum separation and the 95% recovery time.
    Table,
    /// The table with every column.
    Wide,
    /// One CSV row per group.
    Csv,
    /// A JSON document.
    Json,
}

/// Quantile levels reported for each continuous metric.
pub const LEVELS: [(f64, &str); 4] = [(0.01, "p1"), (0.05, "p5"), (0.5, "p50"), (0.95, "p95")];

/// The continuous metrics whose quantiles are reported, by column.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Metric {
    /// `min_separation_m`.
    MinSeparation,
    /// `min_obstacle_clearance_m` (null without obstacles).
    MinObstacleClearance,
    /// `recovery_time_s`.
    RecoveryTime,
    /// `formation_error_final_m`.
    FormationErrorFinal,
}

impl Metric {
    /// Every metric, in column order.
    pub const ALL: [Metric; 4] = [
        Metric::MinSeparation,
        Metric::MinObstacleClearance,
        Metric::RecoveryTime,
        Metric::FormationErrorFinal,
    ];

    /// The column (and JSON key).
    pub fn column(self) -> &'static str {
        match self {
            Metric::MinSeparation => "min_separation_m",
            Metric::MinObstacleClearance => "min_obstacle_clearance_m",
            Metric::RecoveryTime => "recovery_time_s",
            Metric::FormationErrorFinal => "formation_error_final_m",
        }
    }
}

/// A group key value, ordered (numbers numerically).
#[derive(Clone, Debug, PartialEq)]
pub enum Key {
    /// An unsigned integer column (`point`, `rollout`, `seed`).
    Int(u64),
    /// A float column (a swept number).
    Num(f64),
    /// A boolean column (a swept switch).
    Bool(bool),
    /// A string column (`backend`, a swept reading).
    Str(String),
}

impl Eq for Key {}
impl PartialOrd for Key {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Key {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        use Key::*;
        let num = |k: &Key| match k {
            Int(i) => Some(*i as f64),
            Num(x) => Some(*x),
            _ => None,
        };
        if let (Some(a), Some(b)) = (num(self), num(o)) {
            return a.total_cmp(&b);
        }
        match (self, o) {
            (Bool(a), Bool(b)) => a.cmp(b),
            (Str(a), Str(b)) => a.cmp(b),
            (Int(_) | Num(_), _) => std::cmp::Ordering::Less,
            (_, Int(_) | Num(_)) => std::cmp::Ordering::Greater,
            (Bool(_), _) => std::cmp::Ordering::Less,
            (_, Bool(_)) => std::cmp::Ordering::Greater,
        }
    }
}

impl Serialize for Key {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Key::Int(i) => s.serialize_u64(*i),
            Key::Num(x) => s.serialize_f64(*x),
            Key::Bool(b) => s.serialize_bool(*b),
            Key::Str(t) => s.serialize_str(t),
        }
    }
}

impl Key {
    /// The value as a table or CSV cell (strings unquoted).
    pub fn cell(&self) -> String {
        match self {
            Key::Int(i) => i.to_string(),
            Key::Num(x) => serde_json::to_string(x).unwrap_or_else(|_| x.to_string()),
            Key::Bool(b) => b.to_string(),
            Key::Str(s) => s.clone(),
        }
    }

    /// The value as a number, if it is one.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Key::Int(i) => Some(*i as f64),
            Key::Num(x) => Some(*x),
            _ => None,
        }
    }
}

/// A number that JSON carries even when it is not finite (as the string `"inf"`, `"-inf"`,
/// `"NaN"`, which DuckDB, pandas and polars read back as floats).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Num(pub f64);

impl Serialize for Num {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        if self.0.is_finite() {
            s.serialize_f64(self.0)
        } else {
            s.serialize_str(&self.0.to_string())
        }
    }
}

/// The share of rollouts with at least one event, with its 95% Wilson interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Rate {
    /// Rollouts with the event.
    pub count: u64,
    /// count / rollouts (NaN, written as null, for no rollouts).
    pub p: f64,
    /// Lower end of the interval.
    pub lo: f64,
    /// Upper end of the interval.
    pub hi: f64,
}

impl Rate {
    /// One of its numbers for a table: three decimals, rare ones (below 1e-3) in scientific
    /// notation so they keep their digits, `none` for NaN (an interval with no upper end).
    pub fn figure(x: f64, none: &str) -> String {
        if x.is_nan() {
            none.to_string()
        } else if x > 0.0 && x < 1e-3 {
            format!("{x:.2e}")
        } else {
            format!("{x:.3}")
        }
    }

    /// `k` of `n`.
    pub fn of(k: u64, n: u64) -> Self {
        let (lo, hi) = wilson(k, n);
        Self {
            count: k,
            p: if n > 0 { k as f64 / n as f64 } else { f64::NAN },
            lo,
            hi,
        }
    }
}

/// Quantiles p1, p5, p50, p95 of one metric.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Levels {
    /// 1%.
    pub p1: Num,
    /// 5%.
    pub p5: Num,
    /// Median.
    pub p50: Num,
    /// 95%.
    pub p95: Num,
    /// The distribution-free 95% confidence interval of each level (p1, p5, p50, p95), from the
    /// order statistics ([`crate::statistics::quantile_ci`]); NaN where not known (weighted rows).
    /// Charts draw it; the JSON of `fmc stats` keeps its fields as they were.
    #[serde(skip)]
    pub ci: [(f64, f64); 4],
}

impl Levels {
    fn of(values: &[f64]) -> Option<Self> {
        let s = sorted(values);
        if s.is_empty() {
            return None;
        }
        let q = |l: f64| Num(quantile_sorted(&s, l));
        Some(Self {
            p1: q(0.01),
            p5: q(0.05),
            p50: q(0.5),
            p95: q(0.95),
            ci: LEVELS.map(|(l, _)| crate::statistics::quantile_ci(&s, l)),
        })
    }

    /// The 95% confidence interval of the level named `p1`, `p5`, `p50` or `p95`.
    pub fn ci_of(&self, name: &str) -> Option<(f64, f64)> {
        LEVELS.iter().position(|(_, n)| *n == name).map(|k| self.ci[k])
    }

    /// The level named `p1`, `p5`, `p50` or `p95`.
    pub fn get(&self, name: &str) -> Option<f64> {
        Some(match name {
            "p1" => self.p1.0,
            "p5" => self.p5.0,
            "p50" => self.p50.0,
            "p95" => self.p95.0,
            _ => return None,
        })
    }
}

/// The quantiles of every continuous metric (None where a metric has no value, such as the
/// clearance without obstacles).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Quantiles {
    /// Of `min_separation_m`.
    pub min_separation_m: Option<Levels>,
    /// Of `min_obstacle_clearance_m`.
    pub min_obstacle_clearance_m: Option<Levels>,
    /// Of `recovery_time_s`.
    pub recovery_time_s: Option<Levels>,
    /// Of `formation_error_final_m`.
    pub formation_error_final_m: Option<Levels>,
}

impl Quantiles {
    /// The quantiles of `m`.
    pub fn of(&self, m: Metric) -> Option<&Levels> {
        match m {
            Metric::MinSeparation => self.min_separation_m.as_ref(),
            Metric::MinObstacleClearance => self.min_obstacle_clearance_m.as_ref(),
            Metric::RecoveryTime => self.recovery_time_s.as_ref(),
            Metric::FormationErrorFinal => self.formation_error_final_m.as_ref(),
        }
    }
}

/// The group's key: (column, value) in the order of [`Stats::by`], a JSON object.
#[derive(Clone, Debug, PartialEq)]
pub struct Group(pub Vec<(String, Key)>);

impl Serialize for Group {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl Group {
    /// The value of column `name`.
    pub fn get(&self, name: &str) -> Option<&Key> {
        self.0.iter().find(|(k, _)| k == name).map(|(_, v)| v)
    }
}

/// How the rates count rollouts that went non-finite (their metrics are null).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Nonfinite {
    /// As rollouts with every event: the conservative reading (the default).
    #[default]
    Fail,
    /// Left out of the rates' numerators and denominators.
    Exclude,
}

impl Nonfinite {
    /// What the JSON and the table say of it.
    pub fn describe(self) -> &'static str {
        match self {
            Nonfinite::Fail => "counted as rollouts with every event (conservative)",
            Nonfinite::Exclude => "left out of every rate",
        }
    }
}

/// The statistics of one group of rollouts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GroupStats {
    /// Its key.
    pub group: Group,
    /// Rollouts in it.
    pub rollouts: u64,
    /// Rollouts that went non-finite (their metrics are null).
    pub nonfinite: Rate,
    /// Rollouts with at least one collision after the start.
    pub p_collision: Rate,
    /// Rollouts with at least one safety violation after the start.
    pub p_safety_violation: Rate,
    /// Rollouts with at least one obstacle hit after the start, over the rollouts with
    /// obstacles (None without).
    pub p_obstacle_hit: Option<Rate>,
    /// Rollouts that start with a pair below the collision distance (over the finite ones).
    pub p_collision_at_start: Rate,
    /// Rollouts that start with a pair below d_min (over the finite ones).
    pub p_safety_violation_at_start: Rate,
    /// Rollouts that start inside an obstacle (over the finite ones with obstacles).
    pub p_obstacle_hit_at_start: Option<Rate>,
    /// Quantiles of the continuous metrics.
    pub quantiles: Quantiles,
    /// Mean over rollouts of the control effort per UAV (None when the `uavs/` twins are
    /// missing).
    pub control_effort_per_uav_mean: Option<f64>,
    /// Finite rollouts in which no neighbour distance was ever at or below r1: they have no
    /// recovery time (null), and the recovery quantiles leave them out. Rows, unweighted.
    pub recovery_never_within_r1: u64,
    /// Finite rollouts with a neighbour still within r1 at the end (recovery time +∞; the
    /// quantiles count them). Rows, unweighted.
    pub recovery_not_recovered: u64,
}

impl GroupStats {
    /// (value, low, high) of a metric named on the command line: a rate (`p_collision`,
    /// `p_safety_violation`, `p_obstacle_hit`) with its Wilson interval, or a quantile
    /// `<metric>.<p1|p5|p50|p95>` (such as `min_separation_m.p5`) with the 95% confidence
    /// interval of that quantile (order statistics; NaN for weighted rows). None for a name that
    /// is neither.
    pub fn metric(&self, name: &str) -> Option<(f64, f64, f64)> {
        let rate = |r: &Rate| Some((r.p, r.lo, r.hi));
        match name {
            "p_collision" => return rate(&self.p_collision),
            "p_safety_violation" => return rate(&self.p_safety_violation),
            "p_obstacle_hit" => return self.p_obstacle_hit.as_ref().and_then(rate),
            "p_nonfinite" => return rate(&self.nonfinite),
            "p_collision_at_start" => return rate(&self.p_collision_at_start),
            "p_safety_violation_at_start" => return rate(&self.p_safety_violation_at_start),
            "p_obstacle_hit_at_start" => return self.p_obstacle_hit_at_start.as_ref().and_then(rate),
            _ => {}
        }
        let (m, level) = name.split_once('.')?;
        let metric = Metric::ALL.into_iter().find(|x| x.column() == m)?;
        let l = self.quantiles.of(metric)?;
        let (lo, hi) = l.ci_of(level)?;
        Some((l.get(level)?, lo, hi))
    }
}

/// What `fmc stats` computes for a dataset.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Stats {
    /// The folder.
    pub dataset: String,
    /// Its study hash.
    pub config_hash: String,
    /// Part files read.
    pub files: usize,
    /// The grouping columns.
    pub by: Vec<String>,
    /// How quantiles are defined.
    pub quantile_definition: &'static str,
    /// How rates' intervals are defined.
    pub interval: String,
    /// For rows of `fmc estimate` with likelihood-ratio weights: how the rates and quantiles
    /// weigh them (None for a plain run's or a Monte Carlo estimate's rows, all of weight 1).
    pub weighting: Option<String>,
    /// What the rates count: events after the start, and how non-finite rollouts count.
    pub rates_count: String,
    /// One entry per group, in key order.
    pub groups: Vec<GroupStats>,
    /// Grouped by point: each point's swept values (key, value as text), for the table.
    #[serde(skip)]
    pub swept: BTreeMap<u32, Vec<(String, String)>>,
}

/// A group while the files are read.
#[derive(Debug, Default)]
struct Acc {
    n: u64,
    nonfinite: u64,
    collided: u64,
    violated: u64,
    hit: u64,
    /// Finite rollouts with obstacles.
    with_obstacles: u64,
    /// Finite rollouts never within r1, and those still within at the end.
    never_within: u64,
    not_recovered: u64,
    collided_at_start: u64,
    violated_at_start: u64,
    hit_at_start: u64,
    values: [Vec<f64>; 4],
    effort_per_uav_sum: f64,
    effort_rows: u64,
    /// Weighted rows only.
    w: Option<Box<Weighted>>,
}

/// The rates weighted rows estimate, in this order: non-finite, collision, safety violation,
/// obstacle hit, and the three at the start.
const RATES: usize = 7;

/// Σ over replicates of a, a², b, b², ab: a = Σ weight · 1{event}, b = Σ weight · 1{in the
/// rate's denominator} over a replicate's rows.
#[derive(Clone, Copy, Debug, Default)]
struct Moments {
    a: f64,
    aa: f64,
    b: f64,
    bb: f64,
    ab: f64,
}

impl Moments {
    fn add(&mut self, a: f64, b: f64) {
        self.a += a;
        self.aa += a * a;
        self.b += b;
        self.bb += b * b;
        self.ab += a * b;
    }
}

/// A group of weighted rows (docs/estimate.md, "Reading the rows"): per replicate the weighted
/// event and denominator sums, which give each rate and its normal interval over replicates.
#[derive(Debug, Default)]
struct Weighted {
    /// Splitting: replicates hold many rows, summed here by `replicate` until the end.
    by_replicate: Option<std::collections::HashMap<u32, [(f64, f64); RATES]>>,
    /// Every other method: a row is its own replicate.
    moments: [Moments; RATES],
    replicates: u64,
    /// (value, weight) of the finite rows, per metric.
    values: [Vec<(f64, f64)>; 4],
    effort: (f64, f64),
    /// p = Σ weight · 1{event} / normalizer, from estimate.json.
    normalizer: f64,
}

impl Weighted {
    fn row(&mut self, replicate: u32, a: [(f64, f64); RATES]) {
        match self.by_replicate.as_mut() {
            Some(m) => {
                let e = m.entry(replicate).or_insert([(0.0, 0.0); RATES]);
                for (s, x) in e.iter_mut().zip(a) {
                    s.0 += x.0;
                    s.1 += x.1;
                }
            }
            None => {
                self.replicates += 1;
                for (m, (x, y)) in self.moments.iter_mut().zip(a) {
                    m.add(x, y);
                }
            }
        }
    }

    fn finish(&mut self) {
        if let Some(m) = self.by_replicate.take() {
            self.replicates = m.len() as u64;
            for sums in m.values() {
                for (mm, (x, y)) in self.moments.iter_mut().zip(sums) {
                    mm.add(*x, *y);
                }
            }
        }
    }

    /// Rate `i`, `count` rows with the event; `all_rows` when its denominator is every row (p =
    /// Σa / normalizer), else the ratio Σa / Σb with its delta-method variance.
    fn rate(&self, i: usize, count: u64, all_rows: bool) -> Rate {
        let m = self.moments[i];
        let r = self.replicates as f64;
        if r == 0.0 || (!all_rows && m.b <= 0.0) {
            return Rate {
                count,
                p: f64::NAN,
                lo: f64::NAN,
                hi: f64::NAN,
            };
        }
        let (p, sd) = if all_rows {
            // A_r = a_r / G with G = normalizer / R.
            let g = self.normalizer / r;
            let p = m.a / self.normalizer;
            let var = if r > 1.0 {
                ((m.aa / (g * g) - r * p * p) / (r - 1.0)).max(0.0)
            } else {
                f64::INFINITY
            };
            (p, (var / r).sqrt())
        } else {
            let p = m.a / m.b;
            let bbar = m.b / r;
            let var = if r > 1.0 {
                ((m.aa - 2.0 * p * m.ab + p * p * m.bb) / (r - 1.0)).max(0.0)
            } else {
                f64::INFINITY
            };
            (p, (var / r).sqrt() / bbar)
        };
        let half = crate::statistics::Z95 * sd;
        if count == 0 {
            // No event seen: the weights say nothing of its size.
            return Rate {
                count,
                p: 0.0,
                lo: 0.0,
                hi: f64::NAN,
            };
        }
        Rate {
            count,
            p,
            lo: (p - half).max(0.0),
            hi: (p + half).min(1.0),
        }
    }
}

/// Levels of weighted values: the inverse of the weighted empirical distribution function
/// (self-normalized), the smallest value whose cumulative weight reaches q of the total.
fn weighted_levels(values: &mut [(f64, f64)]) -> Option<Levels> {
    values.sort_by(|x, y| x.0.total_cmp(&y.0));
    let total: f64 = values.iter().map(|v| v.1).sum();
    if values.is_empty() || total <= 0.0 {
        return None;
    }
    let q = |l: f64| {
        let mut cum = 0.0;
        for (v, w) in values.iter() {
            cum += w;
            if cum >= l * total {
                return Num(*v);
            }
        }
        Num(values[values.len() - 1].0)
    };
    Some(Levels {
        p1: q(0.01),
        p5: q(0.05),
        p50: q(0.5),
        p95: q(0.95),
        ci: [(f64::NAN, f64::NAN); 4],
    })
}

fn key_at(col: &dyn Array, i: usize, path: &Path, name: &str) -> Result<Key> {
    let any = col.as_any();
    Ok(match col.data_type() {
        DataType::UInt32 => Key::Int(u64::from(
            any.downcast_ref::<UInt32Array>().expect("u32").value(i),
        )),
        DataType::UInt64 => Key::Int(any.downcast_ref::<UInt64Array>().expect("u64").value(i)),
        DataType::Float64 => Key::Num(any.downcast_ref::<Float64Array>().expect("f64").value(i)),
        DataType::Boolean => Key::Bool(any.downcast_ref::<BooleanArray>().expect("bool").value(i)),
        DataType::Utf8 => Key::Str(
            any.downcast_ref::<StringArray>()
                .expect("utf8")
                .value(i)
                .to_string(),
        ),
        t => {
            return Err(Error::Dataset {
                path: path.to_path_buf(),
                message: format!("cannot group by column {name:?} of type {t}"),
            });
        }
    })
}

impl Stats {
    /// The statistics of the dataset in `dir`, grouped by the columns `by` (default `point`),
    /// non-finite rollouts counted as failures.
    pub fn compute(dir: &Path, by: &[String]) -> Result<Stats> {
        Self::of(&DatasetReader::open(dir)?, by, Nonfinite::Fail)
    }

    /// The statistics of an opened dataset.
    pub fn of(reader: &DatasetReader, by: &[String], nonfinite: Nonfinite) -> Result<Stats> {
        let dir = reader.dir.as_path();
        let by: Vec<String> = if by.is_empty() {
            vec!["point".into()]
        } else {
            by.to_vec()
        };
        let files = reader.parts("rollouts")?;
        // Points whose rows carry likelihood-ratio weights: (method, normalizer).
        let estimate = crate::data::estimate::EstimateFile::read(dir)?;
        let weighted: BTreeMap<u32, (String, f64, f64)> = estimate
            .iter()
            .flat_map(|e| e.points.iter())
            .filter(|p| p.method != "mc")
            .map(|p| (p.point, (p.method.clone(), p.normalizer, p.ess)))
            .collect();
        if !weighted.is_empty() && by != ["point"] {
            return Err(Error::Flag {
                flag: "--by",
                message: format!(
                    "{} holds weighted rows of fmc estimate ({}): their rates are estimated per sweep point, so group by point only (the default)",
                    dir.display(),
                    weighted
                        .iter()
                        .map(|(p, (m, _, _))| format!("point {p}: {m}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
        }
        let mut groups: BTreeMap<Vec<Key>, Acc> = BTreeMap::new();
        let mut identity: Option<(String, String, PathBuf)> = None;
        for path in &files {
            // UAVs per rollout of this part file, from its twin in uavs/ (for effort per UAV).
            let uavs = dir.join("uavs").join(path.file_name().expect("a file"));
            let uav_rows = crate::data::parquet::parquet_rows(&uavs);
            let rollout_rows = crate::data::parquet::parquet_rows(path).unwrap_or(0);
            let n_uavs = uav_rows.map(|u| u as f64 / rollout_rows.max(1) as f64);
            let m = reader.read(path, |b| {
                let keys: Vec<&dyn Array> = by
                    .iter()
                    .map(|k| {
                        b.column_by_name(k).map(|c| c.as_ref()).ok_or_else(|| {
                            let names: Vec<String> =
                                b.schema().fields().iter().map(|f| f.name().clone()).collect();
                            Error::Flag {
                                flag: "--by",
                                message: format!(
                                    "no column {k:?} in {}; columns: {}",
                                    path.display(),
                                    names.join(", ")
                                ),
                            }
                        })
                    })
                    .collect::<Result<_>>()?;
                let status = strs(b, "status", path)?;
                let coll = u32s(b, "collisions", path)?;
                let viol = u32s(b, "safety_violations", path)?;
                let hits = u32s(b, "obstacle_hits", path)?;
                let effort = f64s(b, "control_effort", path)?;
                let at_start = |name: &str| {
                    b.column_by_name(name)
                        .and_then(|c| c.as_any().downcast_ref::<UInt32Array>())
                };
                let (coll0, viol0, hits0) = (
                    at_start("collisions_at_start"),
                    at_start("safety_violations_at_start"),
                    at_start("obstacle_hits_at_start"),
                );
                let metrics: Vec<&Float64Array> = Metric::ALL
                    .iter()
                    .map(|m| column::<Float64Array>(b, m.column(), path))
                    .collect::<Result<_>>()?;
                // Rows an estimate did not count (cross-entropy stages, replicates cut short)
                // estimate nothing here either.
                let counted = b
                    .column_by_name("counted")
                    .and_then(|c| c.as_any().downcast_ref::<BooleanArray>());
                let weights = if weighted.is_empty() {
                    None
                } else {
                    Some((
                        u32s(b, "point", path)?,
                        f64s(b, "log_weight", path)?,
                        u32s(b, "replicate", path)?,
                    ))
                };
                for i in 0..b.num_rows() {
                    if counted.is_some_and(|c| !c.value(i)) {
                        continue;
                    }
                    let key: Vec<Key> = keys
                        .iter()
                        .zip(&by)
                        .map(|(c, name)| key_at(*c, i, path, name))
                        .collect::<Result<_>>()?;
                    let g = groups.entry(key).or_default();
                    g.n += 1;
                    if let Some((points, log_w, replicate)) = weights
                        && let Some((method, normalizer, _)) = weighted.get(&points.value(i))
                    {
                        let w = log_w.value(i).exp();
                        let wg = g.w.get_or_insert_with(|| {
                            Box::new(Weighted {
                                by_replicate: (method == "ams").then(Default::default),
                                normalizer: *normalizer,
                                ..Weighted::default()
                            })
                        });
                        let one = |x: bool| if x { w } else { 0.0 };
                        let some =
                            |c: Option<&UInt32Array>| c.is_some_and(|c| c.is_valid(i) && c.value(i) > 0);
                        let fail = nonfinite == Nonfinite::Fail;
                        let row = if status.value(i) == "nonfinite" {
                            let every = (one(fail), one(fail));
                            let none = (0.0, 0.0);
                            [(w, w), every, every, every, none, none, none]
                        } else {
                            let obst = metrics[1].is_valid(i);
                            for (k, m) in metrics.iter().enumerate() {
                                if m.is_valid(i) {
                                    wg.values[k].push((m.value(i), w));
                                }
                            }
                            if let Some(n) = n_uavs
                                && effort.is_valid(i)
                            {
                                wg.effort.0 += w * effort.value(i) / n;
                                wg.effort.1 += w;
                            }
                            [
                                (0.0, w),
                                (one(coll.value(i) > 0), w),
                                (one(viol.value(i) > 0), w),
                                (one(obst && hits.value(i) > 0), one(obst)),
                                (one(some(coll0)), w),
                                (one(some(viol0)), w),
                                (one(obst && some(hits0)), one(obst)),
                            ]
                        };
                        wg.row(replicate.value(i), row);
                    }
                    if status.value(i) == "nonfinite" {
                        // Its metrics are null: the rates count it by the policy, the
                        // quantiles leave it out.
                        g.nonfinite += 1;
                        continue;
                    }
                    let some = |c: Option<&UInt32Array>| c.is_some_and(|c| c.is_valid(i) && c.value(i) > 0);
                    g.collided += u64::from(coll.value(i) > 0);
                    g.violated += u64::from(viol.value(i) > 0);
                    g.collided_at_start += u64::from(some(coll0));
                    g.violated_at_start += u64::from(some(viol0));
                    for (k, m) in metrics.iter().enumerate() {
                        if m.is_valid(i) {
                            g.values[k].push(m.value(i));
                        }
                    }
                    let rec = metrics[2];
                    if !rec.is_valid(i) {
                        g.never_within += 1;
                    } else if rec.value(i).is_infinite() {
                        g.not_recovered += 1;
                    }
                    if metrics[1].is_valid(i) {
                        g.with_obstacles += 1;
                        g.hit += u64::from(hits.value(i) > 0);
                        g.hit_at_start += u64::from(some(hits0));
                    }
                    if let Some(n) = n_uavs
                        && effort.is_valid(i)
                    {
                        g.effort_per_uav_sum += effort.value(i) / n;
                        g.effort_rows += 1;
                    }
                }
                Ok(())
            })?;
            check_identity(dir, path, &m, &mut identity)?;
        }
        let (config_hash, _, _) = identity.expect("at least one file");
        Ok(Stats {
            dataset: dir.display().to_string(),
            config_hash,
            files: files.len(),
            quantile_definition: if weighted.is_empty() {
                "type 7 (linear interpolation; DuckDB quantile_cont, numpy default)"
            } else {
                "type 7 for unweighted rows; weighted rows: the smallest value whose share of the weight reaches the level (inverse of the weighted empirical distribution)"
            },
            interval: if weighted.is_empty() {
                "95% Wilson score".into()
            } else {
                "95% Wilson score for unweighted rows; weighted rows: 95% normal over the estimate's independent replicates \
                 (each row its own replicate for importance sampling, a splitting replicate's rows together), \
                 fixed-sample (estimate.json holds the interval that allows for the estimate's looks); no upper bound without an event"
                    .into()
            },
            weighting: (!weighted.is_empty()).then(|| {
                format!(
                    "rows of fmc estimate weighted by their likelihood ratio (weight = exp(log_weight)); a rate is Σ weight·1{{event}} / normalizer \
                     (estimate.json), or a ratio of such sums where it is over finite rollouts or those with obstacles; rows with counted = false are left out; {}",
                    weighted
                        .iter()
                        .map(|(p, (m, n, ess))| {
                            format!("point {p}: {m}, normalizer {n:.6e}, effective sample size {ess:.0}")
                        })
                        .collect::<Vec<_>>()
                        .join("; ")
                )
            }),
            rates_count: format!(
                "rollouts with at least one event after the start (t > 0); the start's own events apart (*_at_start); non-finite rollouts {}",
                nonfinite.describe()
            ),
            swept: if by == ["point"] {
                reader
                    .manifest()
                    .map(|m| {
                        m.points
                            .iter()
                            .filter(|p| !p.values.is_empty())
                            .map(|p| {
                                let v = p
                                    .values
                                    .iter()
                                    .map(|(k, v)| (k.clone(), crate::model::sweep::show(v)))
                                    .collect();
                                (p.point, v)
                            })
                            .collect()
                    })
                    .unwrap_or_default()
            } else {
                BTreeMap::new()
            },
            groups: groups
                .into_iter()
                .map(|(key, mut g)| {
                    let finite = g.n - g.nonfinite;
                    if let Some(mut w) = g.w.take() {
                        w.finish();
                        let fail = nonfinite == Nonfinite::Fail;
                        let nf = if fail { g.nonfinite } else { 0 };
                        let obstacles = g.with_obstacles > 0 || w.moments[3].b > 0.0;
                        let [mut v0, mut v1, mut v2, mut v3] = std::mem::take(&mut w.values);
                        return GroupStats {
                            group: Group(by.iter().cloned().zip(key).collect()),
                            rollouts: g.n,
                            nonfinite: w.rate(0, g.nonfinite, true),
                            p_collision: w.rate(1, g.collided + nf, fail),
                            p_safety_violation: w.rate(2, g.violated + nf, fail),
                            p_obstacle_hit: obstacles.then(|| w.rate(3, g.hit + nf, false)),
                            p_collision_at_start: w.rate(4, g.collided_at_start, false),
                            p_safety_violation_at_start: w.rate(5, g.violated_at_start, false),
                            p_obstacle_hit_at_start: obstacles.then(|| w.rate(6, g.hit_at_start, false)),
                            quantiles: Quantiles {
                                min_separation_m: weighted_levels(&mut v0),
                                min_obstacle_clearance_m: weighted_levels(&mut v1),
                                recovery_time_s: weighted_levels(&mut v2),
                                formation_error_final_m: weighted_levels(&mut v3),
                            },
                            control_effort_per_uav_mean: (w.effort.1 > 0.0).then(|| w.effort.0 / w.effort.1),
                            recovery_never_within_r1: g.never_within,
                            recovery_not_recovered: g.not_recovered,
                        };
                    }
                    // Fail: a non-finite rollout has every event; Exclude: it is not counted.
                    let rate = |k: u64, of: u64| match nonfinite {
                        Nonfinite::Fail => Rate::of(k + g.nonfinite, of + g.nonfinite),
                        Nonfinite::Exclude => Rate::of(k, of),
                    };
                    GroupStats {
                        group: Group(by.iter().cloned().zip(key).collect()),
                        rollouts: g.n,
                        nonfinite: Rate::of(g.nonfinite, g.n),
                        p_collision: rate(g.collided, finite),
                        p_safety_violation: rate(g.violated, finite),
                        p_obstacle_hit: (g.with_obstacles > 0).then(|| rate(g.hit, g.with_obstacles)),
                        p_collision_at_start: Rate::of(g.collided_at_start, finite),
                        p_safety_violation_at_start: Rate::of(g.violated_at_start, finite),
                        p_obstacle_hit_at_start: (g.with_obstacles > 0)
                            .then(|| Rate::of(g.hit_at_start, g.with_obstacles)),
                        quantiles: Quantiles {
                            min_separation_m: Levels::of(&g.values[0]),
                            min_obstacle_clearance_m: Levels::of(&g.values[1]),
                            recovery_time_s: Levels::of(&g.values[2]),
                            formation_error_final_m: Levels::of(&g.values[3]),
                        },
                        control_effort_per_uav_mean: (g.effort_rows > 0)
                            .then(|| g.effort_per_uav_sum / g.effort_rows as f64),
                        recovery_never_within_r1: g.never_within,
                        recovery_not_recovered: g.not_recovered,
                    }
                })
                .collect(),
            by,
        })
    }

    /// The JSON document.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("serializable") + "\n"
    }

    /// One CSV row per group.
    pub fn to_csv(&self) -> String {
        let mut head: Vec<String> = self.by.clone();
        head.push("rollouts".into());
        for r in ["p_collision", "p_safety_violation", "p_obstacle_hit"] {
            for f in ["p", "lo", "hi"] {
                head.push(format!("{r}_{f}"));
            }
        }
        for m in Metric::ALL {
            for (_, l) in LEVELS {
                head.push(format!("{}_{l}", m.column()));
            }
        }
        head.push("control_effort_per_uav_mean".into());
        head.push("nonfinite_count".into());
        for r in [
            "p_nonfinite",
            "p_collision_at_start",
            "p_safety_violation_at_start",
            "p_obstacle_hit_at_start",
        ] {
            for f in ["p", "lo", "hi"] {
                head.push(format!("{r}_{f}"));
            }
        }
        let quote = |s: String| {
            if s.contains([',', '"', '\n']) {
                format!("\"{}\"", s.replace('"', "\"\""))
            } else {
                s
            }
        };
        let num = |x: f64| {
            if x.is_nan() {
                String::new()
            } else {
                serde_json::to_string(&Num(x))
                    .expect("a number")
                    .trim_matches('"')
                    .to_string()
            }
        };
        let mut o = head.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n";
        for g in &self.groups {
            let mut row: Vec<String> = g.group.0.iter().map(|(_, v)| v.cell()).collect();
            row.push(g.rollouts.to_string());
            for r in [Some(g.p_collision), Some(g.p_safety_violation), g.p_obstacle_hit] {
                match r {
                    Some(r) => row.extend([num(r.p), num(r.lo), num(r.hi)]),
                    None => row.extend([String::new(), String::new(), String::new()]),
                }
            }
            for m in Metric::ALL {
                for (_, l) in LEVELS {
                    row.push(
                        g.quantiles
                            .of(m)
                            .and_then(|q| q.get(l))
                            .map_or(String::new(), num),
                    );
                }
            }
            row.push(g.control_effort_per_uav_mean.map_or(String::new(), num));
            row.push(g.nonfinite.count.to_string());
            for r in [
                Some(g.nonfinite),
                Some(g.p_collision_at_start),
                Some(g.p_safety_violation_at_start),
                g.p_obstacle_hit_at_start,
            ] {
                match r {
                    Some(r) => row.extend([num(r.p), num(r.lo), num(r.hi)]),
                    None => row.extend([String::new(), String::new(), String::new()]),
                }
            }
            o += &(row.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n");
        }
        o
    }

    /// An aligned table for a terminal.
    pub fn to_table(&self, wide: bool) -> String {
        let mut o = String::new();
        let _ = writeln!(
            o,
            "{}: {} files, config {}…",
            self.dataset,
            self.files,
            &self.config_hash[..12.min(self.config_hash.len())]
        );
        let mut notes = vec![
            ("rates", self.rates_count.as_str()),
            ("intervals", self.interval.as_str()),
            ("quantiles", self.quantile_definition),
        ];
        if let Some(w) = &self.weighting {
            notes.push(("weights", w.as_str()));
        }
        for (name, text) in notes {
            o += &wrap(&format!("{name}: {text}"), 100);
        }
        let rate = |r: Option<Rate>| match r {
            None => "-".to_string(),
            Some(r) => format!(
                "{} [{},{}]",
                Rate::figure(r.p, "-"),
                Rate::figure(r.lo, "-"),
                Rate::figure(r.hi, "-")
            ),
        };
        let num = |x: Option<f64>| match x {
            None => "-".to_string(),
            Some(x) if x.is_finite() => format!("{x:.4}"),
            Some(x) => x.to_string(),
        };
        let levels = |q: Option<&Levels>, names: &[&str]| match q {
            None => "-".to_string(),
            Some(q) => names.iter().map(|l| num(q.get(l))).collect::<Vec<_>>().join("/"),
        };
        // Recovery: +∞ reads "never" (still within r1 at the end); no value at all, "not in r1"
        // (no neighbour distance was ever at or below r1).
        let recovery = |g: &GroupStats, names: &[&str]| match g.quantiles.of(Metric::RecoveryTime) {
            None if g.recovery_never_within_r1 > 0 => "not in r1".to_string(),
            None => "-".to_string(),
            Some(q) => names
                .iter()
                .map(|l| match q.get(l) {
                    Some(x) if x == f64::INFINITY => "never".to_string(),
                    x => num(x),
                })
                .collect::<Vec<_>>()
                .join("/"),
        };
        let obstacles = self.groups.iter().any(|g| g.p_obstacle_hit.is_some());
        let keys: Vec<String> = self
            .swept
            .values()
            .next()
            .map_or(Vec::new(), |v| v.iter().map(|(k, _)| k.clone()).collect());
        let mut rows: Vec<Vec<String>> = Vec::new();
        let mut head: Vec<String> = self.by.clone();
        // A swept key by its last dotted part where that is unambiguous (iapf.b → b).
        let short = |k: &String| {
            let last = k.rsplit('.').next().unwrap_or(k);
            let unique = keys.iter().filter(|o| o.rsplit('.').next() == Some(last)).count() == 1;
            if unique && !self.by.iter().any(|b| b == last) {
                last.to_string()
            } else {
                k.clone()
            }
        };
        head.extend(keys.iter().map(short));
        let names: &[&str] = if wide {
            &[
                "rollouts",
                "nonfinite",
                "P(collision)",
                "P(safety viol.)",
                "P(obstacle hit)",
                "at start coll/viol/hit",
                "min sep p1/p5/p50 m",
                "clearance p5/p50 m",
                "recovery p50/p95 s",
                "final e p50/p95 m",
                "effort/UAV",
            ]
        } else if obstacles {
            &[
                "rollouts",
                "nonfinite",
                "P(collision)",
                "P(safety viol.)",
                "P(obstacle hit)",
                "min sep p5 m",
            ]
        } else {
            &[
                "rollouts",
                "nonfinite",
                "P(collision)",
                "P(safety viol.)",
                "min sep p5 m",
                "recovery p95 s",
            ]
        };
        // The narrow table leaves out a non-finite count that is 0 everywhere (a line says so).
        let finite = !wide && self.groups.iter().all(|g| g.nonfinite.count == 0);
        head.extend(
            names
                .iter()
                .filter(|n| !(finite && **n == "nonfinite"))
                .map(|n| n.to_string()),
        );
        rows.push(head);
        for g in &self.groups {
            let q = &g.quantiles;
            let mut row: Vec<String> = g.group.0.iter().map(|(_, v)| v.cell()).collect();
            let point = g.group.get("point").and_then(Key::as_f64).map(|p| p as u32);
            let values = point.and_then(|p| self.swept.get(&p));
            for k in &keys {
                row.push(
                    values
                        .and_then(|v| v.iter().find(|(n, _)| n == k))
                        .map_or("-".into(), |(_, v)| v.clone()),
                );
            }
            row.push(g.rollouts.to_string());
            if !finite {
                row.push(g.nonfinite.count.to_string());
            }
            row.push(rate(Some(g.p_collision)));
            row.push(rate(Some(g.p_safety_violation)));
            if !wide {
                if obstacles {
                    row.push(rate(g.p_obstacle_hit));
                    row.push(levels(q.of(Metric::MinSeparation), &["p5"]));
                } else {
                    row.push(levels(q.of(Metric::MinSeparation), &["p5"]));
                    row.push(recovery(g, &["p95"]));
                }
                rows.push(row);
                continue;
            }
            row.push(rate(g.p_obstacle_hit));
            row.push(format!(
                "{}/{}/{}",
                g.p_collision_at_start.count,
                g.p_safety_violation_at_start.count,
                g.p_obstacle_hit_at_start
                    .map_or("-".into(), |r| r.count.to_string())
            ));
            row.push(levels(q.of(Metric::MinSeparation), &["p1", "p5", "p50"]));
            row.push(levels(q.of(Metric::MinObstacleClearance), &["p5", "p50"]));
            row.push(recovery(g, &["p50", "p95"]));
            row.push(levels(q.of(Metric::FormationErrorFinal), &["p50", "p95"]));
            row.push(num(g.control_effort_per_uav_mean));
            rows.push(row);
        }
        let widths: Vec<usize> = (0..rows[0].len())
            .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
            .collect();
        for r in &rows {
            let cells: Vec<String> = r.iter().zip(&widths).map(|(s, w)| format!("{s:>w$}")).collect();
            let _ = writeln!(o, "{}", cells.join("  "));
        }
        if finite {
            let _ = writeln!(o, "no rollout went non-finite (nonfinite = 0 in every group)");
        }
        let clear: u64 = self.groups.iter().map(|g| g.recovery_never_within_r1).sum();
        if clear > 0 || self.groups.iter().any(|g| g.recovery_not_recovered > 0) {
            o += &wrap(
                &format!(
                    "recovery: over the rollouts that came within r1 ({clear} never did: no recovery time, null in the dataset); \
                     never = still within r1 at the end"
                ),
                100,
            );
        }
        if !wide {
            let _ = writeln!(
                o,
                "(--wide: the start's events, every quantile, the clearance, the formation error and the effort)"
            );
        }
        o
    }

    /// The rendering `format` asks for.
    pub fn render(&self, format: Format) -> String {
        match format {
            Format::Json => self.to_json(),
            Format::Csv => self.to_csv(),
            Format::Table => self.to_table(false),
            Format::Wide => self.to_table(true),
        }
    }
}

/// `text` wrapped at `width` columns (words never split), later lines indented by two.
fn wrap(text: &str, width: usize) -> String {
    let mut out = String::new();
    let mut line = String::new();
    for word in text.split(' ') {
        if !line.is_empty() && line.chars().count() + 1 + word.chars().count() > width {
            out += &line;
            out.push('\n');
            line = "  ".into();
        } else if !line.is_empty() && line != "  " {
            line.push(' ');
        }
        line += word;
    }
    out += &line;
    out.push('\n');
    out
}

/// Every part file of one dataset has the same configuration hash and precision; the first
/// file read sets them.
fn check_identity(
    dir: &Path,
    path: &Path,
    m: &crate::data::reader::Metadata,
    first: &mut Option<(String, String, PathBuf)>,
) -> Result<()> {
    let hash = meta(m, "fmc.config_hash").ok_or_else(|| Error::Dataset {
        path: path.to_path_buf(),
        message: "has no fmc.config_hash metadata: not written by fmc".into(),
    })?;
    let precision = meta(m, "fmc.precision").unwrap_or("unknown");
    match first {
        None => *first = Some((hash.to_string(), precision.to_string(), path.to_path_buf())),
        Some((h, p, fp)) => {
            if h != hash {
                return Err(Error::Dataset {
                    path: dir.to_path_buf(),
                    message: format!(
                        "mixes files of two configurations: {} (config hash {}…) and {} ({}…); fmc stats reads one dataset at a time",
                        fp.display(),
                        &h[..12.min(h.len())],
                        path.display(),
                        &hash[..12.min(hash.len())]
                    ),
                });
            }
            if p != precision {
                return Err(Error::Dataset {
                    path: dir.to_path_buf(),
                    message: format!(
                        "mixes rows of two precisions: {} is {p}, {} is {precision}; a dataset holds one precision (see docs/dataset.md)",
                        fp.display(),
                        path.display()
                    ),
                });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_order_numbers_numerically() {
        let mut k = vec![
            Key::Int(10),
            Key::Num(2.5),
            Key::Str("a".into()),
            Key::Bool(true),
            Key::Int(2),
        ];
        k.sort();
        assert_eq!(
            k,
            vec![
                Key::Int(2),
                Key::Num(2.5),
                Key::Int(10),
                Key::Bool(true),
                Key::Str("a".into())
            ]
        );
    }

    #[test]
    fn non_finite_numbers_survive_json_and_metrics_are_found_by_name() {
        let l = Levels {
            p1: Num(0.5),
            p5: Num(1.0),
            p50: Num(2.0),
            p95: Num(f64::INFINITY),
            ci: [(0.4, 0.6), (0.8, 1.5), (1.5, 3.0), (4.0, f64::INFINITY)],
        };
        let j = serde_json::to_string(&l).unwrap();
        assert_eq!(j, r#"{"p1":0.5,"p5":1.0,"p50":2.0,"p95":"inf"}"#);
        let g = GroupStats {
            group: Group(vec![("point".into(), Key::Int(0))]),
            rollouts: 10,
            nonfinite: Rate::of(0, 10),
            p_collision: Rate::of(1, 10),
            p_safety_violation: Rate::of(0, 10),
            p_obstacle_hit: None,
            p_collision_at_start: Rate::of(0, 10),
            p_safety_violation_at_start: Rate::of(2, 10),
            p_obstacle_hit_at_start: None,
            quantiles: Quantiles {
                min_separation_m: Some(l),
                min_obstacle_clearance_m: None,
                recovery_time_s: None,
                formation_error_final_m: None,
            },
            control_effort_per_uav_mean: None,
            recovery_never_within_r1: 0,
            recovery_not_recovered: 0,
        };
        assert_eq!(g.metric("p_collision").map(|m| m.0), Some(0.1));
        assert_eq!(g.metric("min_separation_m.p50"), Some((2.0, 1.5, 3.0)));
        assert_eq!(g.metric("p_obstacle_hit"), None);
        assert_eq!(g.metric("min_obstacle_clearance_m.p5"), None);
        assert_eq!(g.metric("speed"), None);
        assert_eq!(g.metric("min_separation_m.p7"), None);
        let doc = serde_json::to_value(&g).unwrap();
        assert_eq!(doc["group"]["point"], 0);
        assert_eq!(doc["p_collision"]["count"], 1);
        assert!(doc["p_obstacle_hit"].is_null() && doc["quantiles"]["recovery_time_s"].is_null());
    }
}
