//! Stage 5 for a group: [`crate::model::step::metrics::observe`] lane-wise, the same sums in the same
//! order, so that from equal states it gives equal accumulators bit for bit.
//!
//! The all-pairs metrics (separations, collision and safety events) are lane-wise for small
//! formations ([`pair_method`]): n(n − 1)/2 distances per sample, vectorized. Above that they
//! fold, still lane-wise, only the pairs of a candidate list ([`LaneNear`]): the union over the
//! group's lanes of the pairs the plain path's uniform grid finds within reach, rebuilt when a
//! lane has moved too far or its bound shrunk, so that a sample costs O(n) instead of O(n²); it
//! gives the direct method's accumulators bit for bit (tests here and in
//! `crate::model::step::metrics`).

use super::step::{LaneObstacle, LaneState};
use super::wide::{L, Mask, W, dot3, norm3, splat3, sub3};
use crate::model::step::metrics::{
    self, CellGrid, EventCounts, PairMethod, RolloutAcc, UavAcc, Windows, dist2, nearest_bound,
};
use crate::model::step::{Graph, Params, Real, UavState};

/// f32 formations above this many UAVs take their all-pairs metrics from a candidate list:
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
    /// This sample's speed ‖v‖, taken once for the mean and the deviation.
    speed: W<R>,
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
    /// With [`PairMethod::Grid`]: the candidate pairs; None otherwise.
    near: Option<LaneNear<R>>,
    /// Lanes whose positions decide the candidate list: not a spare lane of a short group, not
    /// ended. (The metrics fold every lane; the caller ignores what it no longer needs.)
    pub active: [bool; L],
}

/// The candidate pairs of a large formation's all-pairs metrics, for every lane of a group at
/// once. With h at least the event thresholds and every lane's every running minimum separation
/// (or, at the first sample, [`nearest_bound`]), only pairs within h can change an accumulator.
/// The list holds, sorted, every pair within h + skin (skin = [`SKIN`] h) in *some* active lane when it
/// was built (the plain path's grid, lane by lane, united), so it still holds every pair within h
/// in each lane while no UAV of any active lane is more than 0.45 skin from where a rigid motion
/// of its lane's build positions puts it ([`LaneNear::within_skin`]), and h has not grown (it
/// cannot) nor shrunk below 0.7 of the list's (then a new list is shorter). A pair left out is beyond every
/// threshold: its flags are clear, and folding it would change no minimum. The folds are those of
/// the lane-wise direct loop, on fewer pairs, so the accumulators are the direct method's bit
/// for bit.
#[derive(Clone, Debug)]
struct LaneNear<R> {
    /// The candidate pairs (i < j), sorted.
    pairs: Vec<(u32, u32)>,
    /// Their flags, lane-wise.
    flags: Vec<[u32; L]>,
    /// Positions when the list was built: per UAV, x, y, z lane-wise, in f64.
    at: Vec<[[f64; L]; 3]>,
    /// Their centroid, lane-wise.
    at_mean: [[f64; L]; 3],
    /// The h the list was built for (−∞: none yet), m.
    h: f64,
    /// Its skin, m.
    skin: f64,
    /// Lists built so far.
    builds: u64,
    /// Scratch of a rebuild: one lane's states, the grid, the united pairs, their flags.
    states: Vec<UavState<R>>,
    grid: CellGrid,
    union: Vec<(u32, u32)>,
    union_flags: Vec<[u32; L]>,
}

/// Each lane's centroid of the positions of `s`, in f64.
fn centroid<R: Real>(s: &LaneState<R>) -> [[f64; L]; 3] {
    let mut m = [[0.0f64; L]; 3];
    for p in &s.pos {
        for c in 0..3 {
            for l in 0..L {
                m[c][l] += p[c].0[l].f64();
            }
        }
    }
    let inv = 1.0 / s.pos.len().max(1) as f64;
    m.map(|c| c.map(|x| x * inv))
}

/// The skin of [`LaneNear`] as a multiple of h. Any of the group's lanes failing the skin test
/// rebuilds the list, so it is wider than the plain path's (h/2): at 1000 UAVs (k-nearest wedge,
/// instructions an agent-step by callgrind over steps 100-200) 0.5 h: 751, h: 523, 2 h: 435,
/// 3 h: 418, 5 h: 381; the list's length grows with the reach, by its cube in a dense cluster.
const SKIN: f64 = 2.0;

impl<R: Real> LaneNear<R> {
    fn new(n: usize) -> Self {
        Self {
            pairs: Vec::new(),
            flags: Vec::new(),
            at: Vec::new(),
            at_mean: [[0.0; L]; 3],
            h: f64::NEG_INFINITY,
            skin: 0.0,
            builds: 0,
            states: vec![UavState::default(); n],
            grid: CellGrid::default(),
            union: Vec::new(),
            union_flags: Vec::new(),
        }
    }

    /// Lane l's positions into `states`.
    fn take_lane(&mut self, s: &LaneState<R>, l: usize) {
        for (u, p) in self.states.iter_mut().zip(&s.pos) {
            u.pos = p.map(|w| w.0[l]);
        }
    }

    /// Whether every UAV of every active lane is within 0.45 skin of where a rigid motion of its
    /// lane's positions at the build puts it: the translation of the centroid and the turn about
    /// the vertical through it that fits best (2-D Procrustes, in closed form). Distances do not
    /// change under a rigid motion, so a pair then is at most 0.9 skin closer than at the build,
    /// and a formation that turns as a whole (3 km wide at 1000 UAVs: a turn of 0.1° moves its
    /// ends by 2.6 m) keeps its list.
    fn within_skin(&self, s: &LaneState<R>, active: &[bool; L]) -> bool {
        let n = s.pos.len();
        if self.at.len() != n {
            return false;
        }
        let now = centroid(s);
        let was = &self.at_mean;
        // The turn: cos and sin of the angle that best maps the build's centred xy onto now's.
        let (mut dot, mut cross) = ([0.0f64; L], [0.0f64; L]);
        for (p, at) in s.pos.iter().zip(&self.at) {
            for l in 0..L {
                let (ax, ay) = (at[0][l] - was[0][l], at[1][l] - was[1][l]);
                let (bx, by) = (p[0].0[l].f64() - now[0][l], p[1].0[l].f64() - now[1][l]);
                dot[l] += ax * bx + ay * by;
                cross[l] += ax * by - ay * bx;
            }
        }
        let mut cos = [1.0f64; L];
        let mut sin = [0.0f64; L];
        for l in 0..L {
            let r = dot[l].hypot(cross[l]);
            if r > 0.0 && r.is_finite() {
                cos[l] = dot[l] / r;
                sin[l] = cross[l] / r;
            }
        }
        let mut worst = [0.0f64; L];
        for (p, at) in s.pos.iter().zip(&self.at) {
            for l in 0..L {
                let (ax, ay, az) = (at[0][l] - was[0][l], at[1][l] - was[1][l], at[2][l] - was[2][l]);
                let ex = p[0].0[l].f64() - now[0][l] - (cos[l] * ax - sin[l] * ay);
                let ey = p[1].0[l].f64() - now[1][l] - (sin[l] * ax + cos[l] * ay);
                let ez = p[2].0[l].f64() - now[2][l] - az;
                let d2 = ex * ex + ey * ey + ez * ez;
                // A NaN (an ended lane's) makes its lane's worst NaN.
                worst[l] = if d2 > worst[l] || d2.is_nan() {
                    d2
                } else {
                    worst[l]
                };
            }
        }
        let limit = (0.45 * self.skin).powi(2);
        (0..L).all(|l| !active[l] || worst[l] <= limit)
    }

    /// A new list for `h`: each active lane's pairs within h + skin, united and sorted, with the
    /// flags of the pairs that were in the old list (the others' are clear: they were beyond every
    /// threshold in every lane).
    fn rebuild(&mut self, s: &LaneState<R>, active: &[bool; L], h: f64) {
        let skin = SKIN * h;
        let reach = h + skin;
        self.union.clear();
        for l in 0..L {
            if !active[l] {
                continue;
            }
            self.take_lane(s, l);
            // Cells of at least `reach`, large enough that every cell coordinate fits.
            let far = self
                .states
                .iter()
                .flat_map(|u| u.pos.map(|x| x.f64().abs()))
                .fold(0.0, f64::max);
            let cell = reach.max(far / 1e8);
            let fits = self.grid.build(&self.states, cell);
            debug_assert!(fits, "cells of {cell} m for coordinates up to {far} m");
            let (states, union) = (&self.states, &mut self.union);
            self.grid.each_near_pair(|i, j| {
                if dist2(states, i, j) <= reach * reach {
                    union.push((i as u32, j as u32));
                }
            });
        }
        self.union.sort_unstable();
        self.union.dedup();
        // The old flags of the pairs kept, by a merge of the two sorted lists.
        self.union_flags.clear();
        let mut k = 0;
        for &pair in &self.union {
            while k < self.pairs.len() && self.pairs[k] < pair {
                k += 1;
            }
            let kept = k < self.pairs.len() && self.pairs[k] == pair;
            self.union_flags.push(if kept { self.flags[k] } else { [0; L] });
        }
        std::mem::swap(&mut self.pairs, &mut self.union);
        std::mem::swap(&mut self.flags, &mut self.union_flags);
        // A list far shorter than an earlier one gives the memory back.
        for v in [&mut self.union, &mut self.pairs] {
            if v.capacity() > 4 * v.len() + 1024 {
                v.shrink_to(2 * v.len());
            }
        }
        for v in [&mut self.union_flags, &mut self.flags] {
            if v.capacity() > 4 * v.len() + 1024 {
                v.shrink_to(2 * v.len());
            }
        }
        self.at.clear();
        self.at
            .extend(s.pos.iter().map(|p| p.map(|w| w.0.map(|x| x.f64()))));
        self.at_mean = centroid(s);
        self.h = h;
        self.skin = skin;
        self.builds += 1;
    }
}

impl<R: Real> LaneAcc<R> {
    /// Fresh accumulators for n UAVs and m obstacles whose all-pairs metrics go by `pairs`.
    pub fn new(n: usize, obstacles: &[LaneObstacle<R>], pairs: PairMethod, p: &Params<R>) -> Self {
        let m = obstacles.len();
        let inf = W::splat(R::infinity());
        let below = |radius: W<R>, c: R| radius.map(|r| sq_at_most(sub_at_most(r, c)));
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
                    speed: W::zero(),
                };
                n
            ],
            pair_flags: if grid { Vec::new() } else { vec![[0; L]; pairs] },
            obstacle_flags: vec![[0; L]; n * m],
            near: grid.then(|| LaneNear::new(n)),
            active: [true; L],
        }
    }

    /// Lane `l`'s event counts so far.
    fn events(&self, l: usize) -> EventCounts {
        EventCounts {
            collisions: self.collisions[l],
            safety_violations: self.safety_violations[l],
            obstacle_hits: self.obstacle_hits[l],
            obstacle_violations: self.obstacle_violations[l],
        }
    }

    /// The accumulators of lane `l`, as the plain path keeps them.
    pub fn lane(&self, l: usize) -> RolloutAcc<R> {
        let grid = self.near.as_ref();
        let events = self.events(l);
        RolloutAcc {
            min_separation: self.min_separation_sq.0[l].sqrt(),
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
                .map(|u| UavAcc {
                    min_separation: u.min_separation_sq.0[l].sqrt(),
                    effort: u.effort.0[l],
                    max_speed_deviation: u.max_speed_deviation.0[l],
                })
                .collect(),
            // The grid's flags stay sparse (a dense copy is 2 MB a rollout at 2048 UAVs).
            pair_flags: match grid {
                Some(_) => Vec::new(),
                None => self.pair_flags.iter().map(|f| f[l] as u8).collect(),
            },
            flagged: grid.map_or_else(Vec::new, |g| {
                g.pairs
                    .iter()
                    .zip(&g.flags)
                    .filter(|(_, f)| f[l] != 0)
                    .map(|(&(i, j), f)| (i, j, f[l] as u8))
                    .collect()
            }),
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

/// Folds pair (i, j), i < j, with flags `f` into every lane's all-pairs accumulators. Squared
/// distances: min and the event thresholds commute with the root (`Squares`).
#[inline(always)]
fn fold_pair<R: Real>(acc: &mut LaneAcc<R>, s: &LaneState<R>, i: usize, j: usize, f: &mut [u32; L]) {
    let sq = acc.squares;
    let rel = sub3(s.pos[i], s.pos[j]);
    let x = dot3(rel, rel);
    // `min`, not `W::at_most`: of a running minimum kept in memory LLVM makes a masked store,
    // slow here (docs/performance.md, "Bounds as one max or min"); the locals below take it.
    acc.min_separation_sq = acc.min_separation_sq.min(x);
    acc.uav[i].min_separation_sq = acc.uav[i].min_separation_sq.min(x);
    acc.uav[j].min_separation_sq = acc.uav[j].min_separation_sq.min(x);
    events(
        f,
        (BELOW_COLLISION, x.lt(W::splat(sq.collision)), &mut acc.collisions),
        (BELOW_SAFETY, x.lt(W::splat(sq.d_min)), &mut acc.safety_violations),
    );
}

/// The h of [`LaneNear`] for this sample, m: the largest of the event thresholds and, over the
/// active lanes, every running minimum separation (at a lane's first sample, where one is
/// still +∞, [`nearest_bound`] of its positions), with a margin for the rounding of a distance
/// just under it.
fn near_bound<R: Real>(acc: &LaneAcc<R>, p: &Params<R>, s: &LaneState<R>, near: &mut LaneNear<R>) -> f64 {
    let mut running = W::splat(R::zero());
    for u in &acc.uav {
        running = running.max(u.min_separation_sq);
    }
    let mut h = p.collision_distance.f64().max(p.d_min.f64());
    for l in 0..L {
        if !acc.active[l] {
            continue;
        }
        let x = running.0[l].f64();
        h = h.max(if x.is_finite() {
            x.sqrt()
        } else {
            near.take_lane(s, l);
            let t = p.collision_distance.f64().max(p.d_min.f64());
            nearest_bound(&near.states, t, &mut near.grid)
        });
    }
    h * (1.0 + 1e-6) + 1e-9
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
    match acc.near.take() {
        None => {
            let mut flags = std::mem::take(&mut acc.pair_flags);
            let mut k = 0;
            for i in 0..n {
                for j in i + 1..n {
                    fold_pair(acc, s, i, j, &mut flags[k]);
                    k += 1;
                }
            }
            acc.pair_flags = flags;
        }
        Some(mut near) => {
            let h = near_bound(acc, p, s, &mut near);
            if !(h <= near.h && h >= 0.7 * near.h && near.within_skin(s, &acc.active)) {
                near.rebuild(s, &acc.active, h);
            }
            for (&(i, j), f) in near.pairs.iter().zip(near.flags.iter_mut()) {
                fold_pair(acc, s, i as usize, j as usize, f);
            }
            acc.near = Some(near);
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
            nearest = x.at_most(nearest);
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
            nearest = dot3(rel, rel).at_most(nearest);
            let off = splat3(g.edge[e].rel_offset);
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
    for (u, v) in acc.uav.iter_mut().zip(&s.vel) {
        u.speed = norm3(*v);
        mean += u.speed;
    }
    mean = mean / R::of(n as f64);
    for i in 0..n {
        let u = &mut acc.uav[i];
        u.max_speed_deviation = u.max_speed_deviation.max((u.speed - mean).abs());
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
        // The candidate list three times: with large moves, and twice with small ones, a common
        // drift, one UAV flying past the others 0.2-0.8 m to the side (so pairs left out of a list
        // come within reach, crossing the collision distance and d_min), from the same start in
        // every lane or from one that differs by lane, and three ended lanes whose positions are
        // NaN (the list decided by the active lanes alone).
        for (method, stride, ended, stagger) in [
            (PairMethod::Direct, 1.5, 0, 0.0),
            (PairMethod::Grid, 1.5, 0, 0.0),
            (PairMethod::Grid, 0.05, 3, 0.0),
            (PairMethod::Grid, 0.05, 3, 1.5),
        ] {
            let mut lanes = LaneAcc::new(n, &lane_obstacles, method, &p);
            for l in L - ended..L {
                lanes.active[l] = false;
            }
            let mut plain: Vec<RolloutAcc<R>> = (0..L)
                .map(|_| RolloutAcc::with_pairs(n, 2, PairMethod::Direct))
                .collect();
            let (mut reused, mut built) = (0, 0);
            if stride < 1.0 {
                for (i, u) in pos.iter_mut().enumerate() {
                    for (l, x) in u.iter_mut().enumerate() {
                        // Staggered, the passer starts further back in each lane, so that the
                        // lanes' lists differ (the list must be their union); in step, a stale
                        // list misses its pairs in every lane (the skin test must catch it).
                        *x = if i + 1 < n {
                            [R::of(3.0 * i as f64), uniform() * R::of(0.2), R::zero()]
                        } else {
                            [
                                R::of(3.0 * n as f64 + stagger * l as f64),
                                R::of(0.2) + uniform() * R::of(0.6),
                                R::zero(),
                            ]
                        };
                    }
                }
            }
            for step in 0..120u64 {
                let states: Vec<Vec<UavState<R>>> = (0..L)
                    .map(|l| {
                        (0..n)
                            .map(|i| UavState {
                                pos: if l >= L - ended { [R::nan(); 3] } else { pos[i][l] },
                                vel: [R::of(30.0) + uniform(), uniform(), R::zero()],
                            })
                            .collect()
                    })
                    .collect();
                let s = LaneState::pack(&std::array::from_fn(|l| states[l].clone()));
                let effort: Vec<W<R>> = (0..n).map(|_| W(std::array::from_fn(|_| uniform()))).collect();
                let before = lanes.near.as_ref().map(|g| g.builds);
                observe(&mut lanes, &p, &g, &lane_obstacles, &w, step, &s, &effort);
                if let (Some(b), Some(g)) = (before, lanes.near.as_ref()) {
                    if b == g.builds {
                        reused += 1;
                    } else {
                        built += 1;
                    }
                }
                for l in 0..L - ended {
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
                let drift = R::of(if stride < 1.0 { 0.7 } else { 0.0 });
                for (i, u) in pos.iter_mut().enumerate() {
                    let pass = R::of(if stride < 1.0 && i + 1 == n { -0.25 } else { 0.0 });
                    for x in u.iter_mut() {
                        x[0] = x[0] + (uniform() - R::of(0.5)) * R::of(stride) + drift + pass;
                        x[1] = x[1] + (uniform() - R::of(0.5)) * R::of(stride);
                    }
                }
            }
            if method == PairMethod::Grid {
                eprintln!(
                    "candidate list, moves of {stride} m, stagger {stagger} m: {built} built, {reused} reused"
                );
                assert!(built >= 1, "never built");
                if stride < 1.0 {
                    assert!(reused > 60, "reused only {reused} times of 119");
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
