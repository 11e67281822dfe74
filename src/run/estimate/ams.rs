//! Adaptive multilevel splitting on the event's running score (docs/estimate.md): Cérou &
//! Guyader, Stoch. Anal. Appl. 2007; for autonomous systems Norden et al. 2019; with ties, the
//! generalized algorithm of Bréhier, Gazeau, Goudenège, Lelièvre & Rousset (Ann. Appl. Probab.
//! 2016), whose estimator is unbiased.
//!
//! A replicate flies N particles (rollouts) and keeps each one's score, the largest value its
//! running score reached (the running score only grows, so it is the score at the end). Then,
//! while the lowest score z is below 0 (the event), it kills every particle at z (K of them),
//! and replaces each by a branch of a survivor drawn uniformly: the survivor's flight at the
//! first step its running score exceeded z (restored from a mark, a copy of the flight kept
//! when its score set a record, and replayed under the survivor's own keys from there),
//! continued with a fresh per-step stream (link loss and noise). The weight W starts at 1 and becomes W(1 − K/N) at each
//! iteration. The replicate's estimate is W · (its particles with the event) / N; it is 0 when
//! all N tie (extinction). Replicates are independent; the estimate is their mean, its
//! interval normal over replicates at α_j = 6α/(π² j²) per look (the union bound of
//! [`super::mc`]).
//!
//! Every particle is a row: a killed one weighs the W of the iteration that killed it, a final
//! one the last W, so Σ weight · 1{x} / (N · replicates) estimates P(x) for any event x of the
//! rows, the same estimator at every level (the exceedance curve of `fmc plot`). A branch's
//! row holds the metrics of its whole flight, replayed part included; its `stage` is the
//! iteration that made it. The steps a branch computes (replay from its mark and the
//! continuation) are counted in `agent_steps`; the steps it inherits are not computed again.

use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;

use super::event::Event;
use super::{Ctx, Found, Runner, kish, push_rows};
use crate::data::estimate::Stage;
use crate::data::records::{Backend, RolloutResult, Status};
use crate::error::Result;
use crate::model::Precision;
use crate::model::plan::{Model, Plan};
use crate::model::rng::{Stream, stream_key, threefry2x32_20};
use crate::model::step::Real;
use crate::run::cpu::Flight;
use crate::run::executor::{Ran, thread_pool};
use crate::statistics::normal_quantile;

/// Particles per replicate by default.
pub const PARTICLES: u32 = 100;
/// Replicates before the first look.
pub const FIRST_REPLICATES: u32 = 16;

/// A particle's per-step streams: from step `from` on, key `key`.
#[derive(Clone, Debug)]
struct Path {
    /// The rollout whose start it flies.
    start: u32,
    /// (first step, link key), by first step.
    segments: Vec<(u64, [u32; 2])>,
}

impl Path {
    fn key_at(&self, step: u64) -> [u32; 2] {
        self.segments
            .iter()
            .rev()
            .find(|(from, _)| *from <= step)
            .map(|(_, k)| *k)
            .expect("a segment from step 1")
    }
}

/// A flight's state kept at a step where its running score set a record: a branch above level
/// z restarts from the last mark at or below z instead of replaying from t = 0. Marks are
/// shared between a particle and its branches, never changed.
struct Mark<'a, R: Real> {
    score: f64,
    flight: Flight<'a, R>,
}

/// Marks per flight at most: a record is marked only [`Setup::stride`] steps or more after the
/// last mark (the branch replays the parent's steps from the nearest earlier mark, so fewer
/// marks cost steps, never exactness).
const MAX_MARKS: u64 = 64;

struct Particle<'a, R: Real> {
    path: Path,
    score: f64,
    row: RolloutResult,
    steps: f64,
    marks: Vec<Arc<Mark<'a, R>>>,
}

/// One replicate's rows and estimate.
struct Replicate {
    rows: Vec<(RolloutResult, f64)>,
    estimate: f64,
    events: u64,
    sum_w: f64,
    sum_ww: f64,
    flights: u64,
    agent_steps: f64,
    iterations: u32,
    extinct: bool,
    aborted: bool,
}

struct Setup<'a, R: Real> {
    plan: &'a Plan,
    model: &'a Model<R>,
    point: u32,
    event: &'a Event,
    particles: u32,
    deadline: Option<Instant>,
}

impl<'a, R: Real> Setup<'a, R> {
    fn score(&self, f: &Flight<'_, R>) -> f64 {
        self.event
            .running_score(&f.acc, f.status == Status::Ok, self.plan)
    }

    /// Steps computed since step `from` (a flight that went non-finite computed one step more
    /// than it kept).
    fn steps_since(&self, f: &Flight<'_, R>, from: u64) -> f64 {
        let extra = u64::from(f.status == Status::Nonfinite && f.k < self.plan.steps);
        self.plan.n as f64 * (f.k + extra - from) as f64
    }

    /// Steps between marks at least.
    fn stride(&self) -> u64 {
        (self.plan.steps / MAX_MARKS).max(1)
    }

    /// Adds a mark for `f` when its score `score` sets a record far enough from the last mark.
    fn mark(&self, marks: &mut Vec<Arc<Mark<'a, R>>>, f: &Flight<'a, R>, score: f64) {
        if marks
            .last()
            .is_none_or(|m| score > m.score && f.k >= m.flight.k + self.stride())
        {
            marks.push(Arc::new(Mark {
                score,
                flight: f.clone(),
            }));
        }
    }

    /// Flies `f` to its end under its current link key, marking records.
    fn fly_out(
        &self,
        mut f: Flight<'a, R>,
        mut marks: Vec<Arc<Mark<'a, R>>>,
        path: Path,
        from: u64,
    ) -> Particle<'a, R> {
        while f.advance() {
            let s = self.score(&f);
            self.mark(&mut marks, &f, s);
        }
        let (score, steps) = (self.score(&f), self.steps_since(&f, from));
        Particle {
            path,
            score,
            row: f.finish(),
            steps,
            marks,
        }
    }

    /// Flies rollout `start` to its end.
    fn fly(&self, start: u32) -> Particle<'a, R> {
        let f = Flight::new(self.plan, self.model, self.point, start);
        let key = f.env.link.key;
        let mut marks = Vec::new();
        self.mark(&mut marks, &f, self.score(&f));
        let path = Path {
            start,
            segments: vec![(1, key)],
        };
        self.fly_out(f, marks, path, 0)
    }

    /// A branch of `parent` above level `z`: its flight from the first step its running score
    /// exceeds z (restored from the last mark at or below z and replayed from there under the
    /// parent's keys), then continued under `fresh`.
    fn branch(&self, parent: &Particle<'a, R>, z: f64, fresh: [u32; 2]) -> Particle<'a, R> {
        let below = parent.marks.iter().rposition(|m| m.score <= z).unwrap_or(0);
        let mut marks: Vec<Arc<Mark<'a, R>>> = parent.marks[..=below].to_vec();
        let mut f = marks[below].flight.clone();
        let from = f.k;
        let mut s = self.score(&f);
        while s <= z {
            f.env.link.key = parent.path.key_at(f.k + 1);
            if !f.advance() {
                break;
            }
            s = self.score(&f);
        }
        self.mark(&mut marks, &f, s);
        let tau = f.k;
        let mut segments: Vec<(u64, [u32; 2])> = parent
            .path
            .segments
            .iter()
            .copied()
            .filter(|(from, _)| *from <= tau)
            .collect();
        segments.push((tau + 1, fresh));
        f.env.link.key = fresh;
        let path = Path {
            start: parent.path.start,
            segments,
        };
        self.fly_out(f, marks, path, from)
    }

    fn replicate(&self, r: u32) -> Replicate {
        let n = self.particles;
        let nf = f64::from(n);
        let keys = stream_key(self.plan.config.run.seed, self.point, Stream::Splitting);
        let mut out = Replicate {
            rows: Vec::new(),
            estimate: 0.0,
            events: 0,
            sum_w: 0.0,
            sum_ww: 0.0,
            flights: 0,
            agent_steps: 0.0,
            iterations: 0,
            extinct: false,
            aborted: false,
        };
        let mut alive: Vec<(Particle<'a, R>, u32)> = (0..n)
            .map(|i| (self.fly(r.wrapping_mul(n).wrapping_add(i)), 0))
            .collect();
        out.flights += u64::from(n);
        out.agent_steps += alive.iter().map(|(p, _)| p.steps).sum::<f64>();
        let mut log_w = 0.0f64;
        let mut branch = 0u32;
        let keep = |out: &mut Replicate, p: Particle<'a, R>, stage: u32, log_w: f64| {
            let mut row = p.row;
            let w = log_w.exp();
            if self.event.holds(&row.rollout) {
                out.estimate += w / nf;
                out.events += 1;
                out.sum_w += w;
                out.sum_ww += w * w;
            }
            row.rollout.weighting.stage = stage;
            row.rollout.weighting.replicate = r;
            row.rollout.weighting.log_weight = log_w;
            row.rollout.weighting.counted = true;
            out.rows.push((row, p.steps));
        };
        loop {
            let z = alive.iter().map(|(p, _)| p.score).fold(f64::INFINITY, f64::min);
            if z >= 0.0 {
                break;
            }
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                out.aborted = true;
                break;
            }
            let (killed, survivors): (Vec<_>, Vec<_>) = alive.into_iter().partition(|(p, _)| p.score <= z);
            let k = killed.len() as u32;
            for (p, stage) in killed {
                keep(&mut out, p, stage, log_w);
            }
            if survivors.is_empty() {
                out.extinct = true;
                alive = Vec::new();
                break;
            }
            out.iterations += 1;
            let it = out.iterations;
            let mut born = Vec::with_capacity(k as usize);
            for _ in 0..k {
                let pick = threefry2x32_20([r, 2 * branch + 1], keys)[0];
                let fresh = threefry2x32_20([r, 2 * branch], keys);
                branch += 1;
                let j = ((u64::from(pick) * survivors.len() as u64) >> 32) as usize;
                let child = self.branch(&survivors[j].0, z, fresh);
                out.flights += 1;
                out.agent_steps += child.steps;
                born.push((child, it));
            }
            log_w += (1.0 - f64::from(k) / nf).ln();
            alive = survivors;
            alive.extend(born);
        }
        for (p, stage) in alive {
            keep(&mut out, p, stage, log_w);
        }
        if out.aborted {
            for (row, _) in &mut out.rows {
                row.rollout.weighting.counted = false;
            }
        }
        out
    }
}

/// Estimates P(event) at `ctx.point` by splitting on the CPU, in `precision`, with `particles`
/// per replicate.
pub fn estimate(
    ctx: &Ctx<'_>,
    runner: &mut Runner<'_, '_>,
    precision: Precision,
    particles: u32,
    threads: Option<usize>,
) -> Result<Found> {
    let (pool, _) = thread_pool(threads)?;
    let mut plan = ctx.plan().clone();
    plan.config.output.trace_rollouts = 0;
    match precision {
        Precision::F32 => run::<f32>(ctx, runner, &plan, &pool, particles),
        Precision::F64 => run::<f64>(ctx, runner, &plan, &pool, particles),
    }
}

fn run<R: Real>(
    ctx: &Ctx<'_>,
    runner: &mut Runner<'_, '_>,
    plan: &Plan,
    pool: &rayon::ThreadPool,
    particles: u32,
) -> Result<Found> {
    let model = plan.model::<R>();
    let setup = Setup {
        plan,
        model: &model,
        point: ctx.point,
        event: ctx.event,
        particles,
        deadline: ctx
            .budget
            .max_seconds
            .map(|s| ctx.started + std::time::Duration::from_secs_f64(s)),
    };
    let ran = Ran {
        backend: Backend::Cpu,
        precision: R::PRECISION,
        kernel: "plain",
        adapter: None,
    };
    let mut estimates: Vec<f64> = Vec::new();
    let (mut events, mut sw, mut sww) = (0u64, 0.0f64, 0.0f64);
    let mut stages = Vec::new();
    let mut est = (0.0, 0.0, None::<f64>);
    let mut stopping = String::new();
    let mut next = 0u32;
    let (mut extinct, mut aborted) = (0u32, 0u32);
    for j in 1u32.. {
        let wanted = if next == 0 { FIRST_REPLICATES } else { next };
        // Rollouts per replicate so far, to fit the budgets (N at first).
        let per = if next == 0 {
            f64::from(particles)
        } else {
            runner.spent.rollouts as f64 / f64::from(next)
        };
        let fit = ctx.fit(&runner.spent, (f64::from(wanted) * per).ceil() as u64);
        let count = ((fit as f64 / per).floor() as u32)
            .min(wanted)
            .max(u32::from(next == 0));
        if count == 0 {
            stopping = ctx.spent(&runner.spent).unwrap_or("max-rollouts").into();
            break;
        }
        let reps: Vec<Replicate> = pool.install(|| {
            (next..next + count)
                .into_par_iter()
                .map(|r| setup.replicate(r))
                .collect()
        });
        next += count;
        let mut batch_rollouts = 0;
        for rep in reps {
            runner.spent.rollouts += rep.flights;
            runner.spent.agent_steps += rep.agent_steps;
            batch_rollouts += rep.flights;
            if rep.aborted {
                aborted += 1;
            } else {
                estimates.push(rep.estimate);
                events += rep.events;
                sw += rep.sum_w;
                sww += rep.sum_ww;
                extinct += u32::from(rep.extinct);
            }
            push_rows(runner, &ran, rep.rows)?;
        }
        let m = estimates.len() as f64;
        let mean = estimates.iter().sum::<f64>() / m.max(1.0);
        let sd = if m > 1.0 {
            (estimates.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (m - 1.0)).sqrt()
        } else {
            f64::INFINITY
        };
        let z = normal_quantile(1.0 - ctx.look_alpha(j) / 2.0);
        let half = z * sd / m.sqrt();
        est = if mean > 0.0 && half.is_finite() {
            ((mean - half).max(0.0), mean, Some((mean + half).min(1.0)))
        } else {
            (0.0, mean, None)
        };
        stages.push(Stage {
            stage: j,
            kind: "ams".into(),
            rollouts: batch_rollouts,
            level: None,
            tilt_norm: None,
            p: Some(mean),
            ci_low: Some(est.0),
            ci_high: est.2,
        });
        ctx.say(&format!(
            "look {j}: {} replicates of {particles} particles ({extinct} extinct), p = {mean:.3e}, interval [{:.3e}, {}]",
            estimates.len(),
            est.0,
            est.2.map_or("no bound".into(), |h| format!("{h:.3e}"))
        ));
        if estimates.len() as u32 >= FIRST_REPLICATES && mean > 0.0 && half <= ctx.rel_ci * mean {
            stopping = "rel-ci".into();
            break;
        }
        if let Some(why) = ctx.spent(&runner.spent) {
            stopping = why.into();
            break;
        }
    }
    let replicates = estimates.len();
    Ok(Found {
        p: est.1,
        ci_low: est.0,
        ci_high: est.2,
        interval: if est.2.is_some() {
            format!(
                "normal over {replicates} independent replicates at α_j = 6α/(π²j²) for look j{}",
                if aborted > 0 {
                    format!("; {aborted} replicate(s) cut short by --max-seconds are not counted")
                } else {
                    String::new()
                }
            )
        } else {
            "no replicate reached the event: splitting gives no bound; use --method mc for one".into()
        },
        events,
        ess: kish(sw, sww),
        stopping,
        normalizer: f64::from(particles) * replicates as f64,
        stages,
    })
}
