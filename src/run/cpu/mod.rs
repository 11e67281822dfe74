//! The CPU backend: each rollout runs the five stages of [`crate::model::step`] for every step, rollouts
//! in parallel with rayon. A rollout's numbers depend only on (seed, point, rollout), never on
//! the thread that ran it. The step loop allocates nothing.

use rayon::prelude::*;
use std::ops::Range;

pub mod lanes;

use crate::data::records::{RolloutRecord, RolloutResult, Status, Trace, UavRecord};
use crate::model::plan::{Model, Plan, RolloutEnv};
use crate::model::step::Precision;
use crate::model::step::fuse::fuse;
use crate::model::step::integrate::integrate;
use crate::model::step::metrics::{RolloutAcc, observe};
use crate::model::step::obstacle_terms::obstacle_terms;
use crate::model::step::pair_terms::pair_terms;
use crate::model::step::{Real, Terms, UavState, is_finite3, norm};

/// Which CPU step runs the rollouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum CpuKernel {
    /// [`CpuKernel::Lanes`] up to [`lanes::max_uavs`] UAVs (2048),
    /// [`CpuKernel::Plain`] above.
    #[default]
    Auto,
    /// The vectorized step, rollouts in SIMD lanes ([`lanes`]).
    Lanes,
    /// The plain step, one rollout at a time, the WGSL twin ([`cpu::step`]).
    Plain,
}

impl CpuKernel {
    /// The kernel that runs a formation of `n` UAVs at `precision`.
    pub fn resolve(self, n: usize, precision: Precision) -> CpuKernel {
        match self {
            CpuKernel::Auto if n <= lanes::max_uavs(precision) => CpuKernel::Lanes,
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

/// Name in the `backend` column.
pub const BACKEND: &str = "cpu";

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
    match (precision, kernel.resolve(plan.n, precision)) {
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

/// Converts states of any precision to precision R.
pub fn to_precision<R: Real>(s: &[UavState<impl Real>]) -> Vec<UavState<R>> {
    s.iter()
        .map(|u| UavState {
            pos: u.pos.map(|x| R::of(x.f64())),
            vel: u.vel.map(|x| R::of(x.f64())),
        })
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

/// Runs one rollout to the horizon (or until it goes non-finite).
pub fn simulate<R: Real>(plan: &Plan, model: &Model<R>, point: u32, rollout: u32) -> RolloutResult {
    let n = plan.n;
    let dt = plan.config.run.dt_s;
    let mut s = to_precision::<R>(&plan.initial_states(point, rollout));
    let env = plan.rollout_env::<R>(point, rollout);
    let mut terms = vec![Terms::default(); n];
    let mut effort = vec![R::zero(); n];
    let mut acc = RolloutAcc::new(n, env.obstacles.len());
    let out = &plan.config.output;
    let mut trace = (rollout < out.trace_rollouts).then(Trace::default);
    let every = u64::from(out.trace_every_steps);
    let p = &model.params;

    observe(
        &mut acc,
        p,
        &model.graph,
        &env.obstacles,
        &plan.windows,
        0,
        R::zero(),
        &s,
        &effort,
    );
    if let Some(tr) = trace.as_mut() {
        sample(tr, plan, point, rollout, 0.0, &s, acc.fe_last.f64());
    }
    let mut status = Status::Ok;
    let mut completed = 0;
    for k in 1..=plan.steps {
        step(model, &env, k, dt, &mut s, &mut terms, &mut effort);
        if !s.iter().all(|u| is_finite3(u.pos) && is_finite3(u.vel)) {
            status = Status::Nonfinite;
            break;
        }
        completed = k;
        let t = k as f64 * dt;
        observe(
            &mut acc,
            p,
            &model.graph,
            &env.obstacles,
            &plan.windows,
            k,
            R::of(t),
            &s,
            &effort,
        );
        if let Some(tr) = trace.as_mut()
            && k % every == 0
        {
            sample(tr, plan, point, rollout, t, &s, acc.fe_last.f64());
        }
    }
    finish(
        plan,
        point,
        rollout,
        R::NAME,
        BACKEND,
        status,
        completed,
        &acc,
        trace,
    )
}

/// Turns accumulators into records (shared by every backend).
pub fn finish<R: Real>(
    plan: &Plan,
    point: u32,
    rollout: u32,
    precision: &'static str,
    backend: &'static str,
    status: Status,
    completed: u64,
    acc: &RolloutAcc<R>,
    trace: Option<Trace>,
) -> RolloutResult {
    let dt = plan.config.run.dt_s;
    let recovery = match acc.last_close_step {
        None => 0.0,
        Some(s) if s == acc.last_step => f64::INFINITY,
        Some(s) => (s + 1) as f64 * dt,
    };
    let final_fe = if acc.fe_final_samples > 0 {
        acc.fe_final_sum.f64() / acc.fe_final_samples as f64
    } else {
        acc.fe_last.f64()
    };
    let rollout_rec = RolloutRecord {
        point,
        rollout,
        seed: plan.config.run.seed,
        backend,
        precision,
        status,
        steps_completed: completed,
        min_separation_m: acc.min_separation.f64(),
        collisions: acc.collisions,
        safety_violations: acc.safety_violations,
        min_obstacle_clearance_m: (!plan.config.obstacles.is_empty()).then(|| acc.min_clearance.f64()),
        obstacle_hits: acc.obstacle_hits,
        obstacle_violations: acc.obstacle_violations,
        recovery_time_s: recovery,
        formation_error_final_m: final_fe,
        formation_error_rms_m: (acc.fe_sq_sum.f64() / acc.fe_samples.max(1) as f64).sqrt(),
        // NaN when no sample reached t ≥ settle_s (a horizon shorter than settle_s).
        formation_error_max_m: if acc.last_step >= plan.windows.settle_from_step {
            acc.fe_max.f64()
        } else {
            f64::NAN
        },
        control_effort: acc.uav.iter().map(|u| u.effort.f64()).sum(),
    };
    let uavs = acc
        .uav
        .iter()
        .enumerate()
        .map(|(i, u)| UavRecord {
            point,
            rollout,
            uav: i as u32 + 1,
            min_separation_m: u.min_separation.f64(),
            control_effort: u.effort.f64(),
            max_speed_deviation_mps: u.max_speed_deviation.f64(),
        })
        .collect();
    RolloutResult {
        rollout: rollout_rec,
        uavs,
        trace,
    }
}

/// Appends one trace sample (every UAV at time t); shared with the GPU backend.
pub fn sample<R: Real>(
    tr: &mut Trace,
    plan: &Plan,
    point: u32,
    rollout: u32,
    t: f64,
    s: &[UavState<R>],
    fe: f64,
) {
    let n = s.len();
    let refs: Vec<[f64; 3]> = (0..n)
        .map(|i| std::array::from_fn(|k| s[i].pos[k].f64() - plan.offsets[i][k]))
        .collect();
    let mean: [f64; 3] = std::array::from_fn(|k| refs.iter().map(|r| r[k]).sum::<f64>() / n as f64);
    for (i, u) in s.iter().enumerate() {
        let v = u.vel.map(|x| x.f64());
        tr.point.push(point);
        tr.rollout.push(rollout);
        tr.uav.push(i as u32 + 1);
        tr.t.push(t);
        for k in 0..3 {
            tr.pos[k].push(u.pos[k].f64());
            tr.vel[k].push(v[k]);
        }
        tr.speed.push(norm(v));
        tr.pitch_deg.push(v[2].atan2(v[0].hypot(v[1])).to_degrees());
        tr.heading_deg.push(v[1].atan2(v[0]).to_degrees());
        tr.formation_error_m.push(fe);
        tr.reference_deviation_m.push(norm([
            refs[i][0] - mean[0],
            refs[i][1] - mean[1],
            refs[i][2] - mean[2],
        ]));
    }
}
