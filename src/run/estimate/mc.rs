//! Plain Monte Carlo with a stopping rule whose coverage survives the stopping: looks after
//! 1024, 2048, 4096, … rollouts, each with an exact (Clopper-Pearson) interval at level
//! α_j = 6α/(π² j²) so that Σ_j α_j = α and, by the union bound, every interval of the sequence
//! covers p at once with probability ≥ 1 − α — whichever look the rule stops at (a
//! Bonferroni confidence sequence; Darling & Robbins 1967, Howard et al., Ann. Statist. 2021).
//! With no event seen the upper end is the bound.

use super::{Ctx, Found, Runner};
use crate::data::estimate::Stage;
use crate::error::Result;
use crate::statistics::clopper_pearson;

/// Rollouts before the first look.
pub const FIRST: u64 = 1024;

/// Estimates P(event) at `ctx.point` by plain Monte Carlo.
pub fn estimate(ctx: &Ctx<'_>, runner: &mut Runner<'_, '_>) -> Result<Found> {
    let (mut n, mut k) = (0u64, 0u64);
    let mut stages = Vec::new();
    let mut interval = (0.0, 1.0);
    let mut stopping = String::new();
    for j in 1u32.. {
        let wanted = if n == 0 { FIRST } else { n };
        let count = ctx.fit(&runner.spent, wanted);
        if count == 0 {
            stopping = ctx.spent(&runner.spent).unwrap_or("max-rollouts").into();
            break;
        }
        let event = ctx.event;
        runner.run(ctx.study, ctx.point, count, j, true, &mut |r, _| {
            k += u64::from(event.holds(r));
        })?;
        n += count;
        interval = clopper_pearson(k, n, ctx.look_alpha(j));
        let p = k as f64 / n as f64;
        stages.push(Stage {
            stage: j,
            kind: "mc".into(),
            rollouts: count,
            level: None,
            tilt_norm: None,
            p: Some(p),
            ci_low: Some(interval.0),
            ci_high: Some(interval.1),
        });
        ctx.say(&format!(
            "look {j}: {k} of {n} rollouts, p = {p:.3e}, interval [{:.3e}, {:.3e}]",
            interval.0, interval.1
        ));
        if k > 0 && (interval.1 - interval.0) / 2.0 <= ctx.rel_ci * p {
            stopping = "rel-ci".into();
            break;
        }
        if let Some(why) = ctx.spent(&runner.spent) {
            stopping = why.into();
            break;
        }
    }
    let looks = stages.len() as u32;
    Ok(Found {
        p: if n > 0 { k as f64 / n as f64 } else { 0.0 },
        ci_low: interval.0,
        ci_high: Some(interval.1),
        interval: format!(
            "Clopper-Pearson at α_j = 6α/(π²j²) for look j (here j = {looks}): it and every earlier look cover p together with probability ≥ {:.3}",
            1.0 - ctx.alpha
        ),
        events: k,
        ess: k as f64,
        stopping,
        normalizer: n as f64,
        stages,
    })
}
