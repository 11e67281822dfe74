//! The one-screen summary printed after a run: what ran, how fast, and per point the rates and
//! spreads of its rollouts ([`Tally`] keeps what it needs while the run goes on; [`RunSummary`]
//! renders it).

use std::fmt::Write;
use std::path::PathBuf;

use crate::data::manifest::{Execution, Shard};
use crate::data::records::{RolloutRecord, Status};
use crate::model::sweep::Study;
use crate::run::executor::UnitOutput;
use crate::statistics::{quantile, quantile_sorted, sorted, wilson};

/// Rollouts of a study kept for the summary's quantiles (split over its points).
const KEEP_ROWS: usize = 200_000;

/// Per point: the rollouts this invocation ran (the first of them kept for quantiles) and the
/// sum of each UAV's control effort.
#[derive(Debug, Default)]
pub struct PointTally {
    /// The kept rows.
    pub rows: Vec<RolloutRecord>,
    /// Rollouts run.
    pub ran: u64,
    /// Of them, finite (the effort sums cover these).
    pub finite: u64,
    /// Σ over rollouts of each UAV's control effort.
    pub effort_sum: Vec<f64>,
}

/// What the summary needs of the units a run finished.
#[derive(Debug)]
pub struct Tally {
    /// One per sweep point.
    pub points: Vec<PointTally>,
    cap: usize,
    /// Agent-steps run.
    pub agent_steps: f64,
}

impl Tally {
    /// An empty tally for `study`.
    pub fn new(study: &Study) -> Self {
        Self {
            points: (0..study.points.len()).map(|_| PointTally::default()).collect(),
            cap: (KEEP_ROWS / study.points.len()).max(200),
            agent_steps: 0.0,
        }
    }

    /// Counts one finished unit.
    pub fn add(&mut self, study: &Study, out: &UnitOutput) {
        let plan = &study.points[out.unit.point as usize].plan;
        let t = &mut self.points[out.unit.point as usize];
        t.effort_sum.resize(plan.n, 0.0);
        for r in out.results.iter().filter(|r| r.rollout.status == Status::Ok) {
            t.finite += 1;
            for x in &r.uavs {
                t.effort_sum[x.uav as usize - 1] += x.control_effort;
            }
        }
        t.ran += out.results.len() as u64;
        let room = self.cap.saturating_sub(t.rows.len());
        t.rows
            .extend(out.results.iter().take(room).map(|r| r.rollout.clone()));
        self.agent_steps += plan.n as f64 * plan.steps as f64 * out.results.len() as f64;
    }
}

/// What `fmc run` did, for the user.
#[derive(Debug)]
pub struct RunSummary {
    /// The backend line printed at the start; empty when the terminal already shows it.
    pub backend_line: String,
    /// The study.
    pub study: Study,
    /// The shard run, if any.
    pub shard: Option<Shard>,
    /// Rollouts this invocation ran.
    pub ran: u64,
    /// Rollouts it found finished.
    pub skipped: u64,
    /// Seconds it took.
    pub elapsed_s: f64,
    /// What ran, per backend (more than one after a GPU failure).
    pub executions: Vec<Execution>,
    /// The per-point tallies.
    pub tally: Tally,
    /// The dataset folder.
    pub dir: PathBuf,
    /// The manifest written.
    pub manifest_name: String,
}

impl RunSummary {
    /// The text printed after the run.
    pub fn render(&self) -> String {
        let mut text = String::new();
        let first = &self.study.points[0].plan;
        if !self.backend_line.is_empty() {
            let _ = writeln!(text, "{}", self.backend_line);
        }
        if self.executions.len() > 1 {
            let each: Vec<String> = self
                .executions
                .iter()
                .map(|e| {
                    format!(
                        "{} {} {} kernel: {} units, {} rollouts",
                        e.backend.as_str(),
                        e.precision,
                        e.kernel,
                        e.units,
                        e.rollouts
                    )
                })
                .collect();
            let _ = writeln!(text, "ran on: {}", each.join("; "));
        }
        let _ = writeln!(
            text,
            "run {}: {} point{} × {} UAVs{}: {} rollouts run, {} already finished; {:.3e} agent-steps in {:.2} s ({:.3e} agent-steps/s)",
            first.config.name,
            self.study.points.len(),
            if self.study.points.len() == 1 { "" } else { "s" },
            first.n,
            self.shard
                .map(|s| format!(", shard {}/{}", s.index, s.count))
                .unwrap_or_default(),
            self.ran,
            self.skipped,
            self.tally.agent_steps,
            self.elapsed_s,
            self.tally.agent_steps / self.elapsed_s.max(1e-9)
        );
        if self.skipped > 0 && self.ran > 0 {
            let _ = writeln!(
                text,
                "(the figures below are of the {} rollouts this invocation ran; `fmc stats {}` covers all {} in the dataset)",
                self.ran,
                self.dir.display(),
                self.ran + self.skipped
            );
        }
        text.push_str(&point_summaries(&self.study, &self.tally.points));
        let _ = writeln!(
            text,
            "\n{:<22}{}/ (rollouts/, uavs/, traces/, {})",
            "dataset",
            self.dir.display(),
            self.manifest_name
        );
        text
    }
}

/// The end-of-run summary: the full summary of each point for a few points, one line each for many.
fn point_summaries(study: &Study, tallies: &[PointTally]) -> String {
    let mut o = String::new();
    let ran: Vec<usize> = (0..tallies.len()).filter(|&i| tallies[i].ran > 0).collect();
    let label = |i: usize| {
        let v: Vec<String> = study.points[i]
            .values
            .iter()
            .map(|(k, v)| format!("{k} = {}", crate::model::sweep::show(v)))
            .collect();
        v.join(", ")
    };
    if ran.len() <= 4 {
        for &i in &ran {
            let t = &tallies[i];
            let plan = &study.points[i].plan;
            if study.points.len() > 1 {
                let _ = writeln!(o, "\npoint {i}: {}", label(i));
            } else {
                o.push('\n');
            }
            if (t.rows.len() as u64) < t.ran {
                let _ = writeln!(o, "(summary of the first {} of {} rollouts)", t.rows.len(), t.ran);
            }
            let effort: Vec<f64> = t.effort_sum.iter().map(|e| e / t.finite.max(1) as f64).collect();
            o.push_str(&summarize(&t.rows, &effort, !plan.config.obstacles.is_empty()));
        }
    } else {
        let _ = writeln!(
            o,
            "\nP(collision): rollouts with a collision after the start, non-finite ones counted in,\n\
             [95% Wilson interval]; min sep and final e: medians of the finite rollouts"
        );
        if ran
            .iter()
            .any(|&i| (tallies[i].rows.len() as u64) < tallies[i].ran)
        {
            // Every point keeps the same number of rows at most (`Tally`'s cap).
            let kept = ran.iter().map(|&i| tallies[i].rows.len()).max().unwrap_or(0);
            let _ = writeln!(
                o,
                "(the figures of a point that ran more than {kept} rollouts are of its first {kept})"
            );
        }
        let _ = writeln!(
            o,
            "{:>6} {:>9} {:>21} {:>14} {:>12}  values",
            "point", "rollouts", "P(collision)", "min sep p50 m", "final e p50"
        );
        for &i in ran.iter().take(60) {
            let t = &tallies[i];
            let coll = t
                .rows
                .iter()
                .filter(|r| r.status != Status::Ok || r.collisions > 0)
                .count() as u64;
            let n = t.rows.len() as u64;
            let (lo, hi) = wilson(coll, n);
            let ok = t.rows.iter().filter(|r| r.status == Status::Ok);
            let ms: Vec<f64> = ok.clone().map(|r| r.min_separation_m).collect();
            let fe: Vec<f64> = ok.map(|r| r.formation_error_final_m).collect();
            let _ = writeln!(
                o,
                "{:>6} {:>9} {:>21} {:>14} {:>12}  {}",
                i,
                t.ran,
                format!("{:.3} [{lo:.3},{hi:.3}]", coll as f64 / n.max(1) as f64),
                num(quantile(&ms, 0.5), 3),
                num(quantile(&fe, 0.5), 3),
                label(i)
            );
        }
        if ran.len() > 60 {
            let _ = writeln!(
                o,
                "… {} more points (fmc stats DIR --by point for all)",
                ran.len() - 60
            );
        }
    }
    o
}

/// A number for the summary: fixed decimals, "inf" for infinity, "-" for NaN.
pub fn num(x: f64, decimals: usize) -> String {
    if x.is_nan() {
        "-".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf".into() } else { "-inf".into() }
    } else {
        format!("{x:.decimals$}")
    }
}

fn spread(label: &str, unit: &str, v: &[f64], d: usize) -> String {
    let s = sorted(v);
    let q = |q: f64| num(quantile_sorted(&s, q), d);
    format!(
        "{label:<22}min {} · p5 {} · p50 {} · p95 {} · max {} {unit}\n",
        q(0.0),
        q(0.05),
        q(0.5),
        q(0.95),
        q(1.0)
    )
}

/// The summary of one point's rollouts; `uav_effort` is each UAV's mean control effort over its
/// finite rollouts. Rates count rollouts with an event after the start (the start's own events
/// beside them), non-finite rollouts as rollouts with every event, with 95% Wilson intervals;
/// spreads are over the finite rollouts.
pub fn summarize(rows: &[RolloutRecord], uav_effort: &[f64], has_obstacles: bool) -> String {
    let n_uavs = uav_effort.len().max(1);
    let mut out = String::new();
    let n = rows.len();
    let finite: Vec<&RolloutRecord> = rows.iter().filter(|r| r.status == Status::Ok).collect();
    let bad = n - finite.len();
    let _ = writeln!(
        out,
        "{:<22}{n} ({} ok, {bad} nonfinite)",
        "rollouts",
        finite.len()
    );
    let rate = |k: usize| {
        let (lo, hi) = wilson((k + bad) as u64, n as u64);
        format!("{} of {n} [{lo:.3}, {hi:.3}]", k + bad)
    };
    let count = |f: &dyn Fn(&RolloutRecord) -> u32| {
        (
            finite.iter().filter(|r| f(r) > 0).count(),
            finite.iter().map(|r| u64::from(f(r))).sum::<u64>(),
        )
    };
    let with_bad = if bad > 0 {
        format!(", the {bad} nonfinite counted in")
    } else {
        String::new()
    };
    let (c_roll, c_ev) = count(&|r| r.collisions);
    let (c0, _) = count(&|r| r.at_start.collisions);
    let _ = writeln!(
        out,
        "{:<22}{} rollouts after the start{with_bad} ({c_ev} events below the collision distance); {c0} start in one",
        "collisions",
        rate(c_roll)
    );
    let (s_roll, s_ev) = count(&|r| r.safety_violations);
    let (s0, _) = count(&|r| r.at_start.safety_violations);
    let _ = writeln!(
        out,
        "{:<22}{} rollouts after the start{with_bad} ({s_ev} events below d_min); {s0} start in one",
        "safety violations",
        rate(s_roll)
    );
    let col = |f: &dyn Fn(&RolloutRecord) -> f64| finite.iter().map(|r| f(r)).collect::<Vec<f64>>();
    out.push_str(&spread("min separation", "m", &col(&|r| r.min_separation_m), 3));
    if has_obstacles {
        let (h_roll, h_ev) = count(&|r| r.obstacle_hits);
        let (h0, _) = count(&|r| r.at_start.obstacle_hits);
        let _ = writeln!(
            out,
            "{:<22}{} rollouts after the start{with_bad} ({h_ev} events); {h0} start inside one",
            "obstacle hits",
            rate(h_roll)
        );
        out.push_str(&spread(
            "obstacle clearance",
            "m",
            &col(&|r| r.min_obstacle_clearance_m.unwrap_or(f64::NAN)),
            2,
        ));
    }
    let rec = col(&|r| r.recovery_time_s.unwrap_or(f64::NAN));
    let never = rec.iter().filter(|x| x.is_infinite()).count();
    let clear = finite.iter().filter(|r| r.recovery_time_s.is_none()).count();
    out.push_str(&spread("recovery time", "s", &rec, 2));
    if clear > 0 {
        let _ = writeln!(
            out,
            "{:<22}{clear} rollouts never came within r1: no recovery time (null in the dataset)",
            ""
        );
    }
    if never > 0 {
        let _ = writeln!(
            out,
            "{:<22}{never} rollouts end with a neighbour still within r1",
            ""
        );
    }
    out.push_str(&spread(
        "formation error final",
        "m",
        &col(&|r| r.formation_error_final_m),
        3,
    ));
    let fe_max = col(&|r| r.formation_error_max_m);
    if !fe_max.is_empty() && fe_max.iter().all(|x| x.is_nan()) {
        // Taken over t ≥ metrics.settle_s: a shorter flight has none (NaN in the dataset).
        let _ = writeln!(
            out,
            "{:<22}none: the flights end before metrics.settle_s (NaN in the dataset)",
            "formation error max"
        );
    } else {
        out.push_str(&spread("formation error max", "m", &fe_max, 3));
    }
    let effort: Vec<f64> = col(&|r| r.control_effort / n_uavs as f64);
    let mean = effort.iter().sum::<f64>() / effort.len().max(1) as f64;
    let _ = writeln!(out, "{:<22}{} m/s per UAV (mean)", "control effort", num(mean, 1));
    if uav_effort.len() <= 12 {
        let each: Vec<String> = uav_effort
            .iter()
            .enumerate()
            .map(|(i, e)| format!("U{} {}", i + 1, num(*e, 1)))
            .collect();
        let _ = writeln!(out, "{:<22}{}", "  by UAV (mean)", each.join(" · "));
    }
    if bad > 0 {
        let _ = writeln!(
            out,
            "{:<22}the spreads above are over the {} finite rollouts; the nonfinite ones' metrics are null in the dataset",
            "",
            finite.len()
        );
    }
    out
}
