//! What every executor does with a rollout once it has run: its accumulators turned into the
//! records of `data::records`, and its trace samples. The CPU, lane and GPU paths share this, so
//! a record cannot depend on the path that produced it except through its `backend` column.

use crate::data::records::{Backend, RolloutRecord, RolloutResult, Status, Trace, UavRecord, Weighting};
use crate::model::plan::Plan;
use crate::model::step::metrics::RolloutAcc;
use crate::model::step::{Real, UavState, norm};

/// How a rollout ended, besides its accumulators.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    /// How it ended.
    pub status: Status,
    /// Steps that ran.
    pub completed: u64,
    /// How often its UAVs' jitter was drawn again, and its obstacles ([`Plan::start`]).
    pub redraws: (u32, u32),
    /// ln of its start's likelihood ratio ([`crate::model::plan::Start::log_weight`]).
    pub log_weight: f64,
}

impl Outcome {
    /// The outcome of a rollout whose start was `start`: `Infeasible` when the start is,
    /// else `status`.
    pub fn of(start: &crate::model::plan::Start, status: Status, completed: u64) -> Self {
        Self {
            status: if start.feasible {
                status
            } else {
                Status::Infeasible
            },
            completed,
            redraws: (start.initial_redraws, start.obstacle_redraws),
            log_weight: start.log_weight,
        }
    }
}

/// Turns a rollout's accumulators into its records: its event columns count the events after
/// the start, those at t = 0 apart.
pub fn finish<R: Real>(
    plan: &Plan,
    point: u32,
    rollout: u32,
    backend: Backend,
    outcome: Outcome,
    acc: &RolloutAcc<R>,
    trace: Option<Trace>,
) -> RolloutResult {
    let Outcome {
        status,
        completed,
        redraws,
        log_weight,
    } = outcome;
    let after = acc.events().since(acc.at_start);
    let dt = plan.config.run.dt_s;
    let recovery = match acc.last_close_step {
        None => None,
        Some(s) if s == acc.last_step => Some(f64::INFINITY),
        Some(s) => Some((s + 1) as f64 * dt),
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
        precision: R::PRECISION,
        status,
        steps_completed: completed,
        min_separation_m: acc.min_separation.f64(),
        collisions: after.collisions,
        safety_violations: after.safety_violations,
        min_obstacle_clearance_m: (plan.obstacles_per_rollout() > 0).then(|| acc.min_clearance.f64()),
        obstacle_hits: after.obstacle_hits,
        obstacle_violations: after.obstacle_violations,
        at_start: acc.at_start,
        initial_redraws: redraws.0,
        obstacle_redraws: redraws.1,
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
        weighting: Weighting {
            log_weight,
            ..Weighting::plain(rollout)
        },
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
            finite: status == Status::Ok,
        })
        .collect();
    RolloutResult {
        rollout: rollout_rec,
        uavs,
        trace: trace.map(Box::new),
    }
}

/// Appends one trace sample: every UAV of a rollout at time t.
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
