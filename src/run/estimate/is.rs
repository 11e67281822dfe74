//! Importance sampling of the initial jitter (docs/estimate.md): the standard normals behind
//! each UAV's position, speed and heading jitter are drawn with their mean shifted by μ, and
//! each rollout weighs its likelihood ratio w = exp(−μ·z − |μ|²/2). μ is learnt by the
//! cross-entropy method (Rubinstein & Kroese, *The Cross-Entropy Method*, 2004; for autonomous
//! systems O'Kelly et al., NeurIPS 2018): stages of [`CE_ROLLOUTS`] rollouts, each raising a
//! level to the (1 − ρ) quantile of the event's score and moving μ to the weighted mean of the
//! normals of the rollouts above it, until the level reaches the event (score ≥ 0). Then the
//! final sample runs in looks of doubling size, its interval normal on the weighted mean at
//! α_j = 6α/(π² j²) per look (the union bound of [`super::mc`]).
//!
//! Where `randomize.min_initial_separation_m` redraws starts, the run file's law is the
//! jitter's law conditioned on the separation (A); with the redraws also under the tilt,
//! P(E | A) = E_q[w 1_E | A] · q(A) / p(A), and the ratio q(A)/p(A) is estimated from
//! [`RATIO_DRAWS`] first draws of each law (no flight needed), its error in the interval.
//! Obstacles and per-step draws keep their law (they are not tilted).

use super::{Ctx, Found, Runner, kish};
use crate::data::estimate::Stage;
use crate::error::Result;
use crate::model::plan::JITTER_DIMS;
use crate::model::sweep::Study;
use crate::statistics::normal_quantile;

/// Rollouts of each cross-entropy stage.
pub const CE_ROLLOUTS: u64 = 1000;
/// The share of a stage above its level.
pub const RHO: f64 = 0.1;
/// Cross-entropy stages at most.
pub const MAX_CE_STAGES: u32 = 12;
/// First draws of each law behind the truncation ratio.
pub const RATIO_DRAWS: u32 = 20_000;
/// Events the final sample needs before its normal interval may stop it.
pub const MIN_EVENTS: u64 = 10;
/// Rollouts before the first look of the final sample.
pub const FIRST: u64 = 1024;
/// The rollout indices the ratio's first draws use (far above any rollout that flies).
const RATIO_BASE: u32 = 1 << 31;

/// Estimates P(event) at `ctx.point` by importance sampling; `work` is a copy of the study
/// whose point's tilt this sets.
pub fn estimate(ctx: &Ctx<'_>, runner: &mut Runner<'_, '_>, work: &mut Study) -> Result<Found> {
    let point = ctx.point;
    let base = ctx.plan();
    let on = base.jitter_active();
    let dims = base.n * JITTER_DIMS;
    let mut mu = vec![0.0f64; dims];
    let mut stages = Vec::new();
    let mut stage = 0u32;
    let set_tilt = |work: &mut Study, mu: &[f64]| {
        work.points[point as usize].plan.tilt = Some(mu.to_vec());
    };
    let event = ctx.event;
    for _ in 0..MAX_CE_STAGES {
        if ctx.spent(&runner.spent).is_some() {
            break;
        }
        let count = ctx.fit(&runner.spent, CE_ROLLOUTS);
        if count < 100 {
            break;
        }
        set_tilt(work, &mu);
        let mut rows: Vec<(f64, f64, u32, u32)> = Vec::with_capacity(count as usize);
        runner.run(work, point, count, stage, false, &mut |r, plan| {
            rows.push((
                event.score(r, plan),
                r.weighting.log_weight,
                r.rollout,
                r.initial_redraws,
            ));
        })?;
        let mut scores: Vec<f64> = rows.iter().map(|r| r.0).collect();
        scores.sort_by(f64::total_cmp);
        let at = ((1.0 - RHO) * scores.len() as f64).floor() as usize;
        let level = scores[at.min(scores.len() - 1)].min(0.0);
        let plan = &work.points[point as usize].plan;
        let elite: Vec<&(f64, f64, u32, u32)> = rows.iter().filter(|r| r.0 >= level).collect();
        let top = elite.iter().map(|r| r.1).fold(f64::NEG_INFINITY, f64::max);
        let mut next = vec![0.0f64; dims];
        let mut total = 0.0;
        for r in &elite {
            let w = (r.1 - top).exp();
            let x = plan.start_normals(point, r.2, r.3);
            for (m, xi) in next.iter_mut().zip(&x) {
                *m += w * xi;
            }
            total += w;
        }
        if total > 0.0 && level.is_finite() {
            for (d, m) in next.iter_mut().enumerate() {
                *m = if on[d % JITTER_DIMS] { *m / total } else { 0.0 };
            }
            mu = next;
        }
        let norm = mu.iter().map(|m| m * m).sum::<f64>().sqrt();
        stages.push(Stage {
            stage,
            kind: "cross-entropy".into(),
            rollouts: count,
            level: Some(level),
            tilt_norm: Some(norm),
            p: None,
            ci_low: None,
            ci_high: None,
        });
        ctx.say(&format!(
            "cross-entropy stage {stage}: level {level:.4} (0 is the event), |μ| now {norm:.3}"
        ));
        stage += 1;
        if level >= 0.0 {
            break;
        }
    }
    // The truncation ratio q(A)/p(A).
    set_tilt(work, &mu);
    let tilted = &work.points[point as usize].plan;
    let (ratio, var_log_ratio) = if base.config.min_initial_separation_m() > 0.0 && on[0] {
        let share = |plan: &crate::model::plan::Plan| {
            let ok = (0..RATIO_DRAWS)
                .filter(|&i| plan.first_draw_separated(point, RATIO_BASE + i))
                .count() as f64;
            ok.max(0.5) / f64::from(RATIO_DRAWS)
        };
        let (a_p, a_q) = (share(base), share(tilted));
        let m = f64::from(RATIO_DRAWS);
        (a_q / a_p, (1.0 - a_q) / (m * a_q) + (1.0 - a_p) / (m * a_p))
    } else {
        (1.0, 0.0)
    };
    // The final sample, in looks.
    let (mut n, mut k) = (0u64, 0u64);
    let (mut sy, mut syy) = (0.0f64, 0.0f64);
    let mut est = (0.0, 0.0, None::<f64>);
    let mut half = f64::INFINITY;
    let mut stopping = String::new();
    for j in 1u32.. {
        let count = ctx.fit(&runner.spent, if n == 0 { FIRST } else { n });
        if count == 0 {
            stopping = ctx.spent(&runner.spent).unwrap_or("max-rollouts").into();
            break;
        }
        runner.run(work, point, count, stage, true, &mut |r, _| {
            let w = r.weighting.log_weight.exp();
            let hit = event.holds(r);
            let y = if hit { w } else { 0.0 };
            sy += y;
            syy += y * y;
            k += u64::from(hit);
        })?;
        n += count;
        let nf = n as f64;
        let p_is = sy / nf;
        let var = if n > 1 {
            ((syy / nf - p_is * p_is) * nf / (nf - 1.0)).max(0.0)
        } else {
            0.0
        };
        let p = ratio * p_is;
        let z = normal_quantile(1.0 - ctx.look_alpha(j) / 2.0);
        est = if k > 0 {
            let rel = ((var / nf) / (p_is * p_is) + var_log_ratio).sqrt();
            half = z * p * rel;
            ((p - half).max(0.0), p, Some((p + half).min(1.0)))
        } else {
            (0.0, 0.0, None)
        };
        stages.push(Stage {
            stage,
            kind: "is".into(),
            rollouts: count,
            level: None,
            tilt_norm: Some(mu.iter().map(|m| m * m).sum::<f64>().sqrt()),
            p: Some(p),
            ci_low: Some(est.0),
            ci_high: est.2,
        });
        ctx.say(&format!(
            "look {j}: {k} events in {n} tilted rollouts, p = {p:.3e}, interval [{:.3e}, {}]",
            est.0,
            est.2.map_or("no bound".into(), |h| format!("{h:.3e}"))
        ));
        stage += 1;
        if k >= MIN_EVENTS && half <= ctx.rel_ci * p {
            stopping = "rel-ci".into();
            break;
        }
        if let Some(why) = ctx.spent(&runner.spent) {
            stopping = why.into();
            break;
        }
    }
    work.points[point as usize].plan.tilt = None;
    Ok(Found {
        p: est.1,
        ci_low: est.0,
        ci_high: est.2,
        interval: if k > 0 {
            format!(
                "normal on the weighted mean at α_j = 6α/(π²j²) for look j, with the truncation ratio's error (ratio {ratio:.4}); asymptotic: it needs {MIN_EVENTS} events or more to be trusted (here {k})"
            )
        } else {
            "no event under the proposal: importance sampling gives no bound; use --method mc for one".into()
        },
        events: k,
        ess: kish(sy, syy),
        stopping,
        normalizer: n as f64 / ratio,
        stages,
    })
}
