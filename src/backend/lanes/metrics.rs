//! Stage 5 for a group: [`crate::step::metrics::observe`] lane-wise, the same sums in the same
//! order, so that from equal states it gives equal accumulators bit for bit.

use super::step::{LaneObstacle, LaneState};
use super::wide::{L, Mask, W, dot3, norm3, sub3};
use crate::step::metrics::{RolloutAcc, UavAcc, Windows};
use crate::step::{Graph, Params, Real};

/// Bits of a flag, as in the plain metrics.
const BELOW_COLLISION: u32 = 1;
const BELOW_SAFETY: u32 = 2;
const INSIDE: u32 = 4;

/// Per-UAV accumulators of a group.
#[derive(Clone, Copy, Debug)]
pub struct LaneUavAcc<R> {
    min_separation: W<R>,
    effort: W<R>,
    max_speed_deviation: W<R>,
}

/// Per-rollout accumulators of a group, one lane each ([`RolloutAcc`] lane-wise).
#[derive(Clone, Debug)]
pub struct LaneAcc<R> {
    min_separation: W<R>,
    collisions: [u32; L],
    safety_violations: [u32; L],
    min_clearance: W<R>,
    obstacle_hits: [u32; L],
    obstacle_violations: [u32; L],
    /// Last close step + 1 (0: never).
    last_close: [u64; L],
    last_step: u64,
    fe_sq_sum: W<R>,
    fe_samples: u64,
    fe_final_sum: W<R>,
    fe_final_samples: u64,
    fe_max: W<R>,
    /// Formation error of the last sample.
    pub fe_last: W<R>,
    uav: Vec<LaneUavAcc<R>>,
    pair_flags: Vec<[u32; L]>,
    obstacle_flags: Vec<[u32; L]>,
}

impl<R: Real> LaneAcc<R> {
    /// Fresh accumulators for n UAVs and m obstacles.
    pub fn new(n: usize, m: usize) -> Self {
        let inf = W::splat(R::infinity());
        Self {
            min_separation: inf,
            collisions: [0; L],
            safety_violations: [0; L],
            min_clearance: inf,
            obstacle_hits: [0; L],
            obstacle_violations: [0; L],
            last_close: [0; L],
            last_step: 0,
            fe_sq_sum: W::zero(),
            fe_samples: 0,
            fe_final_sum: W::zero(),
            fe_final_samples: 0,
            fe_max: W::zero(),
            fe_last: W::zero(),
            uav: vec![
                LaneUavAcc {
                    min_separation: inf,
                    effort: W::zero(),
                    max_speed_deviation: W::zero(),
                };
                n
            ],
            pair_flags: vec![[0; L]; n * n.saturating_sub(1) / 2],
            obstacle_flags: vec![[0; L]; n * m],
        }
    }

    /// The accumulators of lane `l`, as the plain path keeps them.
    pub fn lane(&self, l: usize) -> RolloutAcc<R> {
        RolloutAcc {
            min_separation: self.min_separation.0[l],
            collisions: self.collisions[l],
            safety_violations: self.safety_violations[l],
            min_clearance: self.min_clearance.0[l],
            obstacle_hits: self.obstacle_hits[l],
            obstacle_violations: self.obstacle_violations[l],
            last_close_step: self.last_close[l].checked_sub(1),
            last_step: self.last_step,
            fe_sq_sum: self.fe_sq_sum.0[l],
            fe_samples: self.fe_samples,
            fe_final_sum: self.fe_final_sum.0[l],
            fe_final_samples: self.fe_final_samples,
            fe_max: self.fe_max.0[l],
            fe_last: self.fe_last.0[l],
            uav: self
                .uav
                .iter()
                .map(|u| UavAcc {
                    min_separation: u.min_separation.0[l],
                    effort: u.effort.0[l],
                    max_speed_deviation: u.max_speed_deviation.0[l],
                })
                .collect(),
            pair_flags: self.pair_flags.iter().map(|f| f[l] as u8).collect(),
            obstacle_flags: self.obstacle_flags.iter().map(|f| f[l] as u8).collect(),
            pairs: crate::step::metrics::PairMethod::Direct,
            flagged: Vec::new(),
            flagged_spare: Vec::new(),
            order: Vec::new(),
            cells: Vec::new(),
        }
    }
}

/// Sets `bit` where `below`, clears it elsewhere; counts not-below → below transitions.
#[inline(always)]
fn events(flags: &mut [u32; L], bit: u32, below: Mask, count: &mut [u32; L]) {
    for l in 0..L {
        let b = below.0[l];
        count[l] += u32::from(b & !flags[l] & bit != 0);
        flags[l] = (flags[l] & !bit) | (b & bit);
    }
}

/// Folds the sample of `step` into the accumulators of every lane (the obstacles' `now` at its
/// time).
#[inline(always)]
pub fn observe<R: Real>(
    acc: &mut LaneAcc<R>,
    p: &Params<R>,
    g: &Graph<R>,
    obstacles: &[LaneObstacle<R>],
    w: &Windows,
    step: u64,
    s: &LaneState<R>,
    effort: &[W<R>],
) {
    let n = s.pos.len();
    let coll = W::splat(p.collision_distance);
    let dmin = W::splat(p.d_min);
    let mut pair = 0;
    for i in 0..n {
        for j in i + 1..n {
            let d = norm3(sub3(s.pos[i], s.pos[j]));
            acc.min_separation = acc.min_separation.min(d);
            acc.uav[i].min_separation = acc.uav[i].min_separation.min(d);
            acc.uav[j].min_separation = acc.uav[j].min_separation.min(d);
            let f = &mut acc.pair_flags[pair];
            events(f, BELOW_COLLISION, d.lt(coll), &mut acc.collisions);
            events(f, BELOW_SAFETY, d.lt(dmin), &mut acc.safety_violations);
            pair += 1;
        }
    }
    let m = obstacles.len();
    for i in 0..n {
        for (k, o) in obstacles.iter().enumerate() {
            // `now`: the centre at this sample's time, set by the caller.
            let d_o = norm3(sub3(s.pos[i], o.now)) - o.radius;
            acc.min_clearance = acc.min_clearance.min(d_o);
            let f = &mut acc.obstacle_flags[i * m + k];
            events(f, INSIDE, d_o.le(W::zero()), &mut acc.obstacle_hits);
            events(
                f,
                BELOW_SAFETY,
                d_o.le(W::splat(p.od_min)),
                &mut acc.obstacle_violations,
            );
        }
    }
    let r1 = W::splat(p.r1);
    let mut close = Mask::splat(false);
    let mut sum = W::zero();
    for i in 0..g.n {
        for e in g.row(i) {
            let j = g.src[e] as usize;
            let rel = sub3(s.pos[i], s.pos[j]);
            close = close.or(norm3(rel).le(r1));
            let off = g.edge[e].rel_offset.map(W::splat);
            let dev = sub3(rel, off);
            sum += dot3(dev, dev);
        }
    }
    for l in 0..L {
        if close.get(l) {
            acc.last_close[l] = step + 1;
        }
    }
    acc.last_step = step;
    let edges = g.src.len();
    let fe = if edges == 0 {
        W::zero()
    } else {
        (sum / R::of(edges as f64)).sqrt()
    };
    acc.fe_last = fe;
    acc.fe_sq_sum += fe * fe;
    acc.fe_samples += 1;
    if step >= w.final_from_step {
        acc.fe_final_sum += fe;
        acc.fe_final_samples += 1;
    }
    if step >= w.settle_from_step {
        acc.fe_max = acc.fe_max.max(fe);
    }
    let mut mean = W::zero();
    for v in &s.vel {
        mean += norm3(*v);
    }
    mean = mean / R::of(n as f64);
    for i in 0..n {
        let u = &mut acc.uav[i];
        u.max_speed_deviation = u.max_speed_deviation.max((norm3(s.vel[i]) - mean).abs());
        u.effort += effort[i] * p.dt;
    }
}
