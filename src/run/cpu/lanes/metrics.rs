//! Stage 5 for a group: [`crate::model::step::metrics::observe`] lane-wise, the same sums in the same
//! order, so that from equal states it gives equal accumulators bit for bit.
//!
//! The all-pairs metrics (separations, collision and safety events) are lane-wise for small
//! formations ([`pair_method`]): n(n − 1)/2 distances per sample, vectorized. Above that they
//! run per lane through the plain path's uniform grid ([`observe_pairs`]), which visits only the
//! pairs that can change an accumulator, so that a sample costs O(n) instead of O(n²); the
//! grid gives the direct method's accumulators bit for bit (tests here and in
//! `crate::model::step::metrics`).

use super::step::{LaneObstacle, LaneState};
use super::wide::{L, Mask, W, dot3, norm3, sub3};
use crate::model::step::metrics::{
    self, EventCounts, PairMethod, RolloutAcc, UavAcc, Windows, observe_pairs,
};
use crate::model::step::{Graph, Params, Real, UavState};

/// f32 formations above this many UAVs take their all-pairs metrics per lane through the grid:
/// the measured crossover of lane-wise and grid (docs/performance.md, "The table": the lane
/// kernel's all-pairs metrics).
pub const GRID_ABOVE_UAVS_F32: usize = 450;
/// The same for f64.
pub const GRID_ABOVE_UAVS_F64: usize = 250;

/// How the lane path finds the all-pairs metrics of n UAVs in precision R.
pub fn pair_method<R: Real>(n: usize) -> PairMethod {
    let above = if std::mem::size_of::<R>() == 4 {
        GRID_ABOVE_UAVS_F32
    } else {
        GRID_ABOVE_UAVS_F64
    };
    if n > above {
        PairMethod::Grid
    } else {
        PairMethod::Direct
    }
}

/// Bits of a flag: the plain metrics' own.
const BELOW_COLLISION: u32 = metrics::BELOW_COLLISION as u32;
const BELOW_SAFETY: u32 = metrics::BELOW_SAFETY as u32;
const INSIDE: u32 = metrics::INSIDE as u32;

/// Squares that decide a comparison of a distance d = √x with a threshold c without taking the
/// root: √x < c ⟺ x < [`sq_below`]`(c)` and √x ≤ c ⟺ x ≤ [`sq_at_most`]`(c)`, exactly, because √
/// is correctly rounded and non-decreasing. (c² rounded is not enough: √(c²) may round past c.)
#[derive(Clone, Copy, Debug)]
struct Squares<R> {
    /// Collision distance, `sq_below`.
    collision: R,
    /// d_min, `sq_below`.
    d_min: R,
    /// r1, `sq_at_most`.
    r1: R,
}

/// The smallest x ≥ 0 with √x ≥ c (0 for c ≤ 0; NaN for NaN c, which nothing is below).
pub fn sq_below<R: Real>(c: R) -> R {
    if c.is_nan() || c <= R::zero() {
        return if c.is_nan() { c } else { R::zero() };
    }
    let mut t = c * c;
    while t > R::zero() && t.next_down().sqrt() >= c {
        t = t.next_down();
    }
    while t.sqrt() < c {
        t = t.next_up();
    }
    t
}

/// The largest x with √x ≤ c (−∞ for c < 0, which no distance is at most; NaN for NaN c).
pub fn sq_at_most<R: Real>(c: R) -> R {
    if c.is_nan() || c < R::zero() {
        return if c.is_nan() { c } else { R::neg_infinity() };
    }
    let mut t = c * c;
    while t < R::infinity() && t.next_up().sqrt() <= c {
        t = t.next_up();
    }
    while t.sqrt() > c {
        t = t.next_down();
    }
    t
}

/// The largest s with s − r ≤ c as floating point computes it (the subtraction rounds, so this is
/// r + c only up to an ulp); NaN for NaN r or c.
pub fn sub_at_most<R: Real>(r: R, c: R) -> R {
    let mut s = c + r;
    if s.is_nan() {
        return s;
    }
    while s < R::infinity() && s.next_up() - r <= c {
        s = s.next_up();
    }
    // Not "≤" on purpose: a NaN difference (s = r = ∞) is not at most c either.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    while s > R::neg_infinity() && !(s - r <= c) {
        s = s.next_down();
    }
    s
}

/// Per-UAV accumulators of a group.
#[derive(Clone, Copy, Debug)]
pub struct LaneUavAcc<R> {
    /// With lane-wise pairs: the smallest squared distance to another UAV (its root is the
    /// plain path's `min_separation`, exactly).
    min_separation_sq: W<R>,
    effort: W<R>,
    max_speed_deviation: W<R>,
}

/// Per-rollout accumulators of a group, one lane each ([`RolloutAcc`] lane-wise).
#[derive(Clone, Debug)]
pub struct LaneAcc<R> {
    /// With lane-wise pairs: the smallest squared all-pairs distance.
    min_separation_sq: W<R>,
    squares: Squares<R>,
    /// Per obstacle and lane: the squared centre distances x with √x − radius ≤ 0 (inside) and
    /// ≤ d_min,o (safety) are those ≤ these.
    obstacle_squares: Vec<(W<R>, W<R>)>,
    collisions: [u32; L],
    safety_violations: [u32; L],
    min_clearance: W<R>,
    obstacle_hits: [u32; L],
    obstacle_violations: [u32; L],
    /// Each lane's event counts at the first sample (the start).
    at_start: [EventCounts; L],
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
    /// Lane-wise pair flags (empty where the pairs go by grid).
    pair_flags: Vec<[u32; L]>,
    obstacle_flags: Vec<[u32; L]>,
    /// With [`PairMethod::Grid`]: one plain accumulator per lane, of which only the
    /// all-pairs fields are used ([`observe_pairs`]); empty otherwise.
    by_grid: Vec<RolloutAcc<R>>,
    /// Scratch of the grid: one lane's states.
    lane_states: Vec<UavState<R>>,
    /// Lanes whose pairs the grid still folds: not a spare lane of a short group, not ended.
    /// (The lane-wise metrics fold every lane; the caller ignores what it no longer needs.)
    pub active: [bool; L],
}

impl<R: Real> LaneAcc<R> {
    /// Fresh accumulators for n UAVs and m obstacles whose all-pairs metrics go by `pairs`.
    pub fn new(n: usize, obstacles: &[LaneObstacle<R>], pairs: PairMethod, p: &Params<R>) -> Self {
        let m = obstacles.len();
        let inf = W::splat(R::infinity());
        let below = |radius: W<R>, c: R| W(radius.0.map(|r| sq_at_most(sub_at_most(r, c))));
        let grid = pairs == PairMethod::Grid;
        let pairs = n * n.saturating_sub(1) / 2;
        Self {
            min_separation_sq: inf,
            squares: Squares {
                collision: sq_below(p.collision_distance),
                d_min: sq_below(p.d_min),
                r1: sq_at_most(p.r1),
            },
            obstacle_squares: obstacles
                .iter()
                .map(|o| (below(o.radius, R::zero()), below(o.radius, p.od_min)))
                .collect(),
            collisions: [0; L],
            safety_violations: [0; L],
            min_clearance: inf,
            obstacle_hits: [0; L],
            obstacle_violations: [0; L],
            at_start: [EventCounts::default(); L],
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
                    min_separation_sq: inf,
                    effort: W::zero(),
                    max_speed_deviation: W::zero(),
                };
                n
            ],
            pair_flags: if grid { Vec::new() } else { vec![[0; L]; pairs] },
            obstacle_flags: vec![[0; L]; n * m],
            by_grid: if grid {
                (0..L)
                    .map(|_| RolloutAcc::with_pairs(n, 0, PairMethod::Grid))
                    .collect()
            } else {
                Vec::new()
            },
            lane_states: if grid {
                vec![UavState::default(); n]
            } else {
                Vec::new()
            },
            active: [true; L],
        }
    }

    /// Lane `l`'s event counts so far.
    fn events(&self, l: usize) -> EventCounts {
        let grid = self.by_grid.get(l);
        EventCounts {
            collisions: grid.map_or(self.collisions[l], |g| g.collisions),
            safety_violations: grid.map_or(self.safety_violations[l], |g| g.safety_violations),
            obstacle_hits: self.obstacle_hits[l],
            obstacle_violations: self.obstacle_violations[l],
        }
    }

    /// The accumulators of lane `l`, as the plain path keeps them.
    pub fn lane(&self, l: usize) -> RolloutAcc<R> {
        let grid = self.by_grid.get(l);
        let events = self.events(l);
        RolloutAcc {
            min_separation: grid.map_or(self.min_separation_sq.0[l].sqrt(), |g| g.min_separation),
            collisions: events.collisions,
            safety_violations: events.safety_violations,
            min_clearance: self.min_clearance.0[l],
            obstacle_hits: events.obstacle_hits,
            obstacle_violations: events.obstacle_violations,
            at_start: self.at_start[l],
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
                .enumerate()
                .map(|(i, u)| UavAcc {
                    min_separation: grid.map_or(u.min_separation_sq.0[l].sqrt(), |g| g.uav[i].min_separation),
                    effort: u.effort.0[l],
                    max_speed_deviation: u.max_speed_deviation.0[l],
                })
                .collect(),
            // The grid's flags stay sparse (a dense copy is 2 MB a rollout at 2048 UAVs).
            pair_flags: match grid {
                Some(_) => Vec::new(),
                None => self.pair_flags.iter().map(|f| f[l] as u8).collect(),
            },
            flagged: grid.map_or_else(Vec::new, |g| g.flagged.clone()),
            obstacle_flags: self.obstacle_flags.iter().map(|f| f[l] as u8).collect(),
            pairs: if grid.is_some() {
                crate::model::step::metrics::PairMethod::Grid
            } else {
                crate::model::step::metrics::PairMethod::Direct
            },
            ..RolloutAcc::new(0, 0)
        }
    }
}

/// The two events of a flag word: sets bit `a.0` where `a.1` (below its threshold) and bit `b.0`
/// where `b.1`, clears them elsewhere (a word holds only these two bits), and counts each bit's
/// not-below → below transitions into `a.2` and `b.2`. One read and one write of the flags
/// for both.
#[inline(always)]
fn events(flags: &mut [u32; L], a: (u32, Mask, &mut [u32; L]), b: (u32, Mask, &mut [u32; L])) {
    for l in 0..L {
        let now = (a.1.0[l] & a.0) | (b.1.0[l] & b.0);
        let up = now & !flags[l];
        a.2[l] += u32::from(up & a.0 != 0);
        b.2[l] += u32::from(up & b.0 != 0);
        flags[l] = now;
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
    let sq = acc.squares;
    if acc.by_grid.is_empty() {
        // Squared distances: min and the event thresholds commute with the root (`Squares`).
        let (coll, dmin) = (W::splat(sq.collision), W::splat(sq.d_min));
        let mut pair = 0;
        for i in 0..n {
            for j in i + 1..n {
                let rel = sub3(s.pos[i], s.pos[j]);
                let x = dot3(rel, rel);
                acc.min_separation_sq = acc.min_separation_sq.min(x);
                acc.uav[i].min_separation_sq = acc.uav[i].min_separation_sq.min(x);
                acc.uav[j].min_separation_sq = acc.uav[j].min_separation_sq.min(x);
                let f = &mut acc.pair_flags[pair];
                events(
                    f,
                    (BELOW_COLLISION, x.lt(coll), &mut acc.collisions),
                    (BELOW_SAFETY, x.lt(dmin), &mut acc.safety_violations),
                );
                pair += 1;
            }
        }
    } else {
        for l in 0..L {
            if !acc.active[l] {
                continue;
            }
            for (i, u) in acc.lane_states.iter_mut().enumerate() {
                u.pos = s.pos[i].map(|w| w.0[l]);
            }
            observe_pairs(&mut acc.by_grid[l], p, &acc.lane_states);
        }
    }
    // Obstacles, squared as the pairs (`obstacle_squares`): fl(√x − r) does not decrease with
    // x, so the smallest clearance to obstacle k is √(min x) − r, one root per obstacle.
    let m = obstacles.len();
    for (k, o) in obstacles.iter().enumerate() {
        let (inside, safety) = acc.obstacle_squares[k];
        let mut nearest = W::splat(R::infinity());
        for i in 0..n {
            // `now`: the centre at this sample's time, set by the caller.
            let rel = sub3(s.pos[i], o.now);
            let x = dot3(rel, rel);
            nearest = nearest.min(x);
            let f = &mut acc.obstacle_flags[i * m + k];
            events(
                f,
                (INSIDE, x.le(inside), &mut acc.obstacle_hits),
                (BELOW_SAFETY, x.le(safety), &mut acc.obstacle_violations),
            );
        }
        acc.min_clearance = acc.min_clearance.min(nearest.sqrt() - o.radius);
    }
    // Some neighbour distance ≤ r1 ⟺ the smallest is (a min, not an or of masks: see
    // `step::active_weight`), compared squared (`Squares`).
    let mut nearest = W::splat(R::infinity());
    let mut sum = W::zero();
    for i in 0..g.n {
        for e in g.row(i) {
            let j = g.src[e] as usize;
            let rel = sub3(s.pos[i], s.pos[j]);
            nearest = nearest.min(dot3(rel, rel));
            let off = g.edge[e].rel_offset.map(W::splat);
            let dev = sub3(rel, off);
            sum += dot3(dev, dev);
        }
    }
    let close = nearest.le(W::splat(sq.r1));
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
    if step == 0 {
        acc.at_start = std::array::from_fn(|l| acc.events(l));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// √x < c ⟺ x < sq_below(c) and √x ≤ c ⟺ x ≤ sq_at_most(c), for x on both sides of the
    /// threshold, one ulp at a time, and for thresholds whose square rounds either way.
    fn holds<R: Real>(c: R) -> usize {
        let (below, at_most) = (sq_below(c), sq_at_most(c));
        let mut checked = 0;
        for t in [below, at_most, c * c] {
            let (mut lo, mut hi) = (t, t);
            for _ in 0..40 {
                lo = lo.next_down();
                hi = hi.next_up();
                for x in [lo, hi, t] {
                    if x >= R::zero() {
                        assert_eq!(x.sqrt() < c, x < below, "c {c}, x {x}");
                        assert_eq!(x.sqrt() <= c, x <= at_most, "c {c}, x {x}");
                        checked += 1;
                    }
                }
            }
        }
        checked
    }

    /// The lane metrics from the states of 16 random walks equal the plain metrics of each walk
    /// bit for bit, at every sample: pairs crossing the collision distance and d_min, UAVs going
    /// in and out of obstacles (radii that differ per lane) and their safety distance, neighbours
    /// within r1, in both precisions and with the pairs lane-wise and by grid.
    fn lane_metrics_equal_plain<R: crate::run::cpu::lanes::wide::Fast>() -> u32 {
        use crate::model::step::metrics::observe as plain_observe;
        use crate::model::step::{EdgeParams, Obstacle};
        use crate::run::cpu::lanes::step::LaneObstacle;
        let n = 7;
        let mut seed = 0x0123_4567_89ab_cdefu64;
        let mut uniform = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            R::of((seed >> 11) as f64 / (1u64 << 53) as f64)
        };
        let p = Params::<R> {
            dt: R::of(0.02),
            d_min: R::of(2.0),
            collision_distance: R::of(1.0),
            od_min: R::of(1.5),
            r1: R::of(3.0),
            ..Default::default()
        };
        // A ring, both ways, with offsets 4 m apart.
        let mut g = Graph::<R> {
            n,
            row_start: vec![0],
            src: vec![],
            edge: vec![],
        };
        for i in 0..n {
            for j in [(i + n - 1) % n, (i + 1) % n] {
                g.src.push(j as u32);
                let off = R::of(4.0 * (i as f64 - j as f64));
                g.edge.push(EdgeParams {
                    weight: R::one(),
                    k: R::zero(),
                    rel_offset: [off, R::zero(), R::zero()],
                });
            }
            g.row_start.push(g.src.len() as u32);
        }
        let w = Windows {
            final_from_step: 50,
            settle_from_step: 20,
        };
        let center = |k: usize| [R::of(6.0 * k as f64), R::of(3.0), R::zero()];
        let radius: Vec<[R; L]> = (0..2)
            .map(|_| std::array::from_fn(|_| R::of(1.0) + uniform() * R::of(2.0)))
            .collect();
        let lane_obstacles: Vec<LaneObstacle<R>> = (0..2)
            .map(|k| LaneObstacle {
                center: center(k).map(W::splat),
                now: center(k).map(W::splat),
                radius: W(radius[k]),
                vel: [W::zero(); 3],
            })
            .collect();
        let mut pos: Vec<[[R; 3]; L]> = (0..n)
            .map(|i| std::array::from_fn(|_| [R::of(2.0 * i as f64), uniform() * R::of(6.0), R::zero()]))
            .collect();
        let mut events = 0;
        for method in [PairMethod::Direct, PairMethod::Grid] {
            let mut lanes = LaneAcc::new(n, &lane_obstacles, method, &p);
            let mut plain: Vec<RolloutAcc<R>> = (0..L)
                .map(|_| RolloutAcc::with_pairs(n, 2, PairMethod::Direct))
                .collect();
            for step in 0..120u64 {
                let states: Vec<Vec<UavState<R>>> = (0..L)
                    .map(|l| {
                        (0..n)
                            .map(|i| UavState {
                                pos: pos[i][l],
                                vel: [R::of(30.0) + uniform(), uniform(), R::zero()],
                            })
                            .collect()
                    })
                    .collect();
                let s = LaneState::pack(&std::array::from_fn(|l| states[l].clone()));
                let effort: Vec<W<R>> = (0..n).map(|_| W(std::array::from_fn(|_| uniform()))).collect();
                observe(&mut lanes, &p, &g, &lane_obstacles, &w, step, &s, &effort);
                for l in 0..L {
                    let obstacles: Vec<Obstacle<R>> = (0..2)
                        .map(|k| Obstacle {
                            center: center(k),
                            radius: radius[k][l],
                            vel: [R::zero(); 3],
                        })
                        .collect();
                    let e: Vec<R> = effort.iter().map(|x| x.0[l]).collect();
                    plain_observe(
                        &mut plain[l],
                        &p,
                        &g,
                        &obstacles,
                        &w,
                        step,
                        R::zero(),
                        &states[l],
                        &e,
                    );
                    // The grid's flags, sparse, expanded to the direct loop's.
                    let mut lane = lanes.lane(l);
                    lane.pair_flags = lane.pair_flags_dense();
                    lane.pairs = PairMethod::Direct;
                    lane.flagged.clear();
                    assert_eq!(lane, plain[l], "{method:?}, step {step}, lane {l}");
                }
                for u in &mut pos {
                    for x in u.iter_mut() {
                        x[0] = x[0] + (uniform() - R::of(0.5)) * R::of(1.5);
                        x[1] = x[1] + (uniform() - R::of(0.5)) * R::of(1.5);
                    }
                }
            }
            events += plain
                .iter()
                .map(|a| a.collisions + a.safety_violations + a.obstacle_hits + a.obstacle_violations)
                .sum::<u32>();
        }
        events
    }

    #[test]
    fn lane_metrics_equal_the_plain_metrics_bit_for_bit() {
        let (a, b) = (
            lane_metrics_equal_plain::<f32>(),
            lane_metrics_equal_plain::<f64>(),
        );
        assert!(a > 100 && b > 100, "too few events to compare: {a}, {b}");
    }

    #[test]
    fn sub_at_most_decides_exactly_what_the_subtraction_would() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut n = 0;
        for _ in 0..3000 {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            let u = (seed >> 11) as f64 / (1u64 << 53) as f64;
            for (r, c) in [(u * 40.0, 0.0), (u * 40.0, 2.0 * u), (3.0 + u, 1e-3)] {
                let (s64, s32) = (sub_at_most(r, c), sub_at_most(r as f32, c as f32));
                let (mut a, mut b) = (s64, s32);
                for _ in 0..30 {
                    for x in [a, a.next_up(), s64] {
                        assert_eq!(x - r <= c, x <= s64, "r {r}, c {c}, x {x}");
                    }
                    for x in [b, b.next_up(), s32] {
                        assert_eq!(x - r as f32 <= c as f32, x <= s32, "r {r}, c {c}, x {x}");
                    }
                    a = a.next_down();
                    b = b.next_down();
                    n += 1;
                }
            }
        }
        assert!(n > 200_000);
    }

    #[test]
    fn squared_thresholds_decide_exactly_what_the_root_would() {
        let mut n = 0;
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..2000 {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            let c = (seed >> 11) as f64 / (1u64 << 53) as f64 * 50.0;
            n += holds(c) + holds(c as f32);
        }
        for c in [0.0, 0.5, 1.0, 2.0, 5.0, 1e-30, 1e30] {
            n += holds(c) + holds(c as f32);
        }
        assert!(n > 100_000, "{n} comparisons");
        assert_eq!(sq_below(0.0f32), 0.0);
        assert_eq!(sq_at_most(-1.0f32), f32::NEG_INFINITY);
        assert_eq!(sq_below(f32::INFINITY), f32::INFINITY);
        // Somewhere c² rounds to a square whose root is not c: the search matters.
        let moved = (1..10_000)
            .map(|k| k as f32 * 0.013)
            .filter(|&c| sq_below(c) != c * c || sq_at_most(c) != c * c)
            .count();
        assert!(moved > 0, "every c² was already the threshold");
    }
}
