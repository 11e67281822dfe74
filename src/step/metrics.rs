//! Stage 5: metrics accumulated on the fly over the samples t = 0, dt, 2dt, … (MODEL.md section 9).
//! Twin of `shaders/metrics.wgsl`. Nothing here needs a stored trajectory.
//!
//! An event is a transition from "not below" to "below" a threshold; a pair that starts below
//! counts once, at t = 0.

use super::obstacle_terms::{obstacle_center, obstacle_geometry};
use super::{Graph, Obstacle, Params, Real, UavState, dot, norm, sub};

/// Bit of a pair flag: below the collision distance.
const BELOW_COLLISION: u8 = 1;
/// Bit of a pair flag: below d_min (or, for obstacles, d_o ≤ d_min,o).
const BELOW_SAFETY: u8 = 2;
/// Bit of an obstacle flag: d_o ≤ 0 (inside the sphere).
const INSIDE: u8 = 4;

/// Step indices that bound the metric windows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Windows {
    /// Samples with step ≥ this count towards the final formation error (last 10%).
    pub final_from_step: u64,
    /// Samples with step ≥ this count towards the max formation error (t ≥ settle_s).
    pub settle_from_step: u64,
}

/// Per-UAV accumulators.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UavAcc<R> {
    /// Smallest distance to any other UAV, m.
    pub min_separation: R,
    /// ∫‖a‖ dt, m/s.
    pub effort: R,
    /// Largest |‖v_i‖ − mean_k ‖v_k‖|, m/s.
    pub max_speed_deviation: R,
}

impl<R: Real> Default for UavAcc<R> {
    fn default() -> Self {
        Self {
            min_separation: R::infinity(),
            effort: R::zero(),
            max_speed_deviation: R::zero(),
        }
    }
}

/// Per-rollout accumulators.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutAcc<R> {
    /// Smallest all-pairs distance, m.
    pub min_separation: R,
    /// Pair events below the collision distance.
    pub collisions: u32,
    /// Pair events below d_min.
    pub safety_violations: u32,
    /// Smallest surface distance to any obstacle, m.
    pub min_clearance: R,
    /// Events d_o ≤ 0.
    pub obstacle_hits: u32,
    /// Events d_o ≤ d_min,o.
    pub obstacle_violations: u32,
    /// Last sampled step with a neighbour distance ≤ r1 (None: never).
    pub last_close_step: Option<u64>,
    /// Last sampled step.
    pub last_step: u64,
    /// Σ e(t)² over samples, and their count.
    pub fe_sq_sum: R,
    /// Samples in `fe_sq_sum`.
    pub fe_samples: u64,
    /// Σ e(t) over the final window, and its count.
    pub fe_final_sum: R,
    /// Samples in `fe_final_sum`.
    pub fe_final_samples: u64,
    /// max e(t) over t ≥ settle_s.
    pub fe_max: R,
    /// Formation error of the last sample, m.
    pub fe_last: R,
    /// Per-UAV accumulators.
    pub uav: Vec<UavAcc<R>>,
    /// Event flags per unordered pair (i < j), row-major over the upper triangle.
    pub pair_flags: Vec<u8>,
    /// Event flags per (UAV, obstacle).
    pub obstacle_flags: Vec<u8>,
}

impl<R: Real> RolloutAcc<R> {
    /// Fresh accumulators for n UAVs and m obstacles.
    pub fn new(n: usize, m: usize) -> Self {
        Self {
            min_separation: R::infinity(),
            collisions: 0,
            safety_violations: 0,
            min_clearance: R::infinity(),
            obstacle_hits: 0,
            obstacle_violations: 0,
            last_close_step: None,
            last_step: 0,
            fe_sq_sum: R::zero(),
            fe_samples: 0,
            fe_final_sum: R::zero(),
            fe_final_samples: 0,
            fe_max: R::zero(),
            fe_last: R::zero(),
            uav: vec![UavAcc::default(); n],
            pair_flags: vec![0; n * n.saturating_sub(1) / 2],
            obstacle_flags: vec![0; n * m],
        }
    }
}

/// Sets `bit` in `flags` when `below`; returns true on a not-below → below transition.
#[inline(always)]
fn event(flags: &mut u8, bit: u8, below: bool) -> bool {
    let was = *flags & bit != 0;
    if below {
        *flags |= bit;
    } else {
        *flags &= !bit;
    }
    below && !was
}

/// Formation error e(t) = sqrt(mean over edges ‖(p_i − p_j) − (off_i − off_j)‖²), m.
pub fn formation_error<R: Real>(g: &Graph<R>, s: &[UavState<R>]) -> R {
    let mut sum = R::zero();
    for i in 0..g.n {
        for e in g.row(i) {
            let j = g.src[e] as usize;
            let dev = sub(sub(s[i].pos, s[j].pos), g.edge[e].rel_offset);
            sum = sum + dot(dev, dev);
        }
    }
    let m = g.src.len();
    if m == 0 {
        R::zero()
    } else {
        (sum / R::of(m as f64)).sqrt()
    }
}

/// Stage 5: folds the sample of `step` (time t) into the accumulators.
/// `effort` holds each UAV's ‖a‖ of the step that led here (zero for step 0).
pub fn observe<R: Real>(
    acc: &mut RolloutAcc<R>,
    p: &Params<R>,
    g: &Graph<R>,
    obstacles: &[Obstacle<R>],
    w: &Windows,
    step: u64,
    t: R,
    s: &[UavState<R>],
    effort: &[R],
) {
    let n = s.len();
    // All pairs (not only neighbours): separations and pair events.
    let mut pair = 0;
    for i in 0..n {
        for j in i + 1..n {
            let d = norm(sub(s[i].pos, s[j].pos));
            acc.min_separation = acc.min_separation.min(d);
            acc.uav[i].min_separation = acc.uav[i].min_separation.min(d);
            acc.uav[j].min_separation = acc.uav[j].min_separation.min(d);
            let f = &mut acc.pair_flags[pair];
            acc.collisions += u32::from(event(f, BELOW_COLLISION, d < p.collision_distance));
            acc.safety_violations += u32::from(event(f, BELOW_SAFETY, d < p.d_min));
            pair += 1;
        }
    }
    // Obstacles: surface clearance and events.
    let m = obstacles.len();
    for i in 0..n {
        for (k, o) in obstacles.iter().enumerate() {
            let (_, r) = obstacle_geometry(&s[i], obstacle_center(o, t));
            let d_o = r - o.radius;
            acc.min_clearance = acc.min_clearance.min(d_o);
            let f = &mut acc.obstacle_flags[i * m + k];
            acc.obstacle_hits += u32::from(event(f, INSIDE, d_o <= R::zero()));
            acc.obstacle_violations += u32::from(event(f, BELOW_SAFETY, d_o <= p.od_min));
        }
    }
    // Neighbour distances for the recovery time.
    let mut close = false;
    for i in 0..n {
        for e in g.row(i) {
            let j = g.src[e] as usize;
            close |= norm(sub(s[i].pos, s[j].pos)) <= p.r1;
        }
    }
    if close {
        acc.last_close_step = Some(step);
    }
    acc.last_step = step;
    // Formation error windows.
    let fe = formation_error(g, s);
    acc.fe_last = fe;
    acc.fe_sq_sum = acc.fe_sq_sum + fe * fe;
    acc.fe_samples += 1;
    if step >= w.final_from_step {
        acc.fe_final_sum = acc.fe_final_sum + fe;
        acc.fe_final_samples += 1;
    }
    if step >= w.settle_from_step {
        acc.fe_max = acc.fe_max.max(fe);
    }
    // Speeds and effort.
    let mut mean = R::zero();
    for st in s {
        mean = mean + norm(st.vel);
    }
    mean = mean / R::of(n as f64);
    for i in 0..n {
        let u = &mut acc.uav[i];
        u.max_speed_deviation = u.max_speed_deviation.max((norm(s[i].vel) - mean).abs());
        u.effort = u.effort + effort[i] * p.dt;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_count_transitions_only() {
        let mut f = 0u8;
        let seq = [true, true, false, true, false, false, true];
        let n: u32 = seq
            .iter()
            .map(|&b| u32::from(event(&mut f, BELOW_COLLISION, b)))
            .sum();
        assert_eq!(n, 3, "starting below counts once, then each re-entry");
    }
}
