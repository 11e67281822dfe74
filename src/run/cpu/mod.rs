//! The CPU backend: each rollout runs the five stages of [`crate::model::step`] for every step, rollouts
//! in parallel with rayon. A rollout's numbers depend only on (seed, point, rollout), never on
//! the thread that ran it. The step loop allocates nothing.

use rayon::prelude::*;
use std::ops::Range;

pub mod flight;
pub mod lanes;

pub use flight::Flight;

use crate::data::records::RolloutResult;
use crate::model::plan::{Model, Plan, RolloutEnv};
use crate::model::step::Precision;
use crate::model::step::bank::integrate_bank;
use crate::model::step::fuse::fuse;
use crate::model::step::integrate::integrate;
use crate::model::step::obstacle_terms::obstacle_terms;
use crate::model::step::pair_terms::{pair_terms, pair_terms_from};
use crate::model::step::wind::integrate_in_wind;
use crate::model::step::world::{WorldState, own_estimate};
use crate::model::step::{Real, Terms, UavState};

/// Which CPU step runs the rollouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum CpuKernel {
    /// [`CpuKernel::Lanes`] up to [`lanes::max_uavs`] UAVs (every formation a run file may
    /// have), [`CpuKernel::Plain`] above.
    #[default]
    Auto,
    /// The vectorized step, rollouts in SIMD lanes ([`lanes`]).
    Lanes,
    /// The plain step, one rollout at a time, the WGSL twin ([`cpu::step`]).
    Plain,
}

impl CpuKernel {
    /// The kernel that runs `plan` at `precision`: the lanes up to [`lanes::max_uavs`] UAVs.
    pub fn resolve(self, plan: &Plan, precision: Precision) -> CpuKernel {
        match self {
            CpuKernel::Auto if plan.n <= lanes::max_uavs(precision) => CpuKernel::Lanes,
            CpuKernel::Auto => CpuKernel::Plain,
            k => k,
        }
    }
    /// "auto", "lanes" or "plain".
    pub fn as_str(self) -> &'static str {
        match self {
            CpuKernel::Auto => "auto",
            CpuKernel::Lanes => "lanes",
            CpuKernel::Plain => "plain",
        }
    }
}

/// Runs rollouts `range` of sweep point `point` in parallel on the current rayon pool, with the
/// kernel [`CpuKernel::Auto`] picks.
pub fn run_batch(plan: &Plan, precision: Precision, point: u32, range: Range<u32>) -> Vec<RolloutResult> {
    run_batch_with(plan, precision, CpuKernel::Auto, point, range)
}

/// [`run_batch`] with a chosen kernel. Both kernels give equal results within the tolerance
/// `docs/performance.md` states (not bit for bit: see [`super::lanes`]).
pub fn run_batch_with(
    plan: &Plan,
    precision: Precision,
    kernel: CpuKernel,
    point: u32,
    range: Range<u32>,
) -> Vec<RolloutResult> {
    match (precision, kernel.resolve(plan, precision)) {
        (Precision::F32, CpuKernel::Lanes) => lanes::run_typed::<f32>(plan, point, range),
        (Precision::F64, CpuKernel::Lanes) => lanes::run_typed::<f64>(plan, point, range),
        (Precision::F32, _) => run_typed::<f32>(plan, point, range),
        (Precision::F64, _) => run_typed::<f64>(plan, point, range),
    }
}

fn run_typed<R: Real>(plan: &Plan, point: u32, range: Range<u32>) -> Vec<RolloutResult> {
    let model = plan.model::<R>();
    range
        .into_par_iter()
        .map(|r| simulate(plan, &model, point, r))
        .collect()
}

/// Takes step `k` (state k − 1 → k) of one rollout: every UAV at once (stages 0-4), each
/// UAV's ‖a‖ stored in `effort`.
pub fn step<R: Real>(
    model: &Model<R>,
    env: &RolloutEnv<R>,
    k: u64,
    dt: f64,
    s: &mut [UavState<R>],
    terms: &mut [Terms<R>],
    effort: &mut [R],
) {
    let (p, sw) = (&model.params, &model.switches);
    let t_prev = R::of((k - 1) as f64 * dt);
    for i in 0..s.len() {
        let mut t = pair_terms(p, sw, &model.graph, &env.link, k as u32, s, i);
        obstacle_terms(p, sw, &env.obstacles, t_prev, &s[i], &mut t.vt);
        terms[i] = t;
    }
    // Every term above read the previous state; now each UAV moves on its own terms.
    for i in 0..s.len() {
        let vcmd = fuse(p, sw, &s[i], &terms[i]);
        effort[i] = integrate(p, &mut s[i], vcmd);
    }
}

/// [`step`] with the run's world (docs/model.md §11): neighbours' states as delayed, held and
/// dead-reckoned messages from `ws`, each controller on its own-state estimate; the vehicles
/// fly the truth. `ws` must hold the states up to step k − 1 ([`WorldState::push`]).
pub fn step_world<R: Real>(
    model: &Model<R>,
    env: &RolloutEnv<R>,
    ws: &mut WorldState<R>,
    k: u64,
    dt: f64,
    s: &mut [UavState<R>],
    terms: &mut [Terms<R>],
    effort: &mut [R],
) {
    let (p, sw) = (&model.params, &model.switches);
    let (w, wenv) = (
        model.world.as_ref().expect("a world"),
        env.world.as_ref().expect("a world's draws"),
    );
    let t_prev = R::of((k - 1) as f64 * dt);
    let step = k as u32;
    for i in 0..s.len() {
        let me = own_estimate(w, wenv, step, i, s[i]);
        ws.estimate[i] = me;
        let mut t = pair_terms_from(p, sw, &model.graph, me, i, |e, j| {
            ws.message(w, wenv, &env.link, e, j, step)
        });
        obstacle_terms(p, sw, &env.obstacles, t_prev, &me, &mut t.vt);
        terms[i] = t;
    }
    if let (Some(wind), Some(ww)) = (w.wind.as_ref(), ws.wind.as_mut()) {
        ww.advance(wind, step);
    }
    for i in 0..s.len() {
        // The controller commands from its estimate; the vehicle responds from the truth.
        let vcmd = fuse(p, sw, &ws.estimate[i], &terms[i]);
        let (before, now) = ws
            .wind
            .as_ref()
            .map_or(([R::zero(); 3], [R::zero(); 3]), |ww| (ww.before[i], ww.now[i]));
        effort[i] = match (w.bank.as_ref(), ws.wind.is_some()) {
            (Some(b), _) => integrate_bank(p, b, &mut s[i], &mut ws.bank[i], vcmd, before, now),
            (None, true) => integrate_in_wind(p, &mut s[i], vcmd, before, now),
            (None, false) => integrate(p, &mut s[i], vcmd),
        };
    }
}

/// Runs one rollout to the horizon (or until it goes non-finite).
pub fn simulate<R: Real>(plan: &Plan, model: &Model<R>, point: u32, rollout: u32) -> RolloutResult {
    let mut f = Flight::new(plan, model, point, rollout);
    while f.advance() {}
    f.finish()
}
