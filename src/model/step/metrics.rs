//! Stage 5: metrics accumulated on the fly over the samples t = 0, dt, 2dt, … (docs/model.md §9).
//! Twin of `shaders/metrics.wgsl`. Nothing here needs a stored trajectory. The WGSL twin folds
//! the same terms UAV by UAV (`observe_uav`, so that the per-UAV GPU kernel can split a sample
//! between invocations) where this loops quantity by quantity; in the per-rollout kernel the
//! sums run in the same order.
//!
//! An event is a transition from "not below" to "below" a threshold; a pair that starts below
//! counts once, at t = 0.

use super::obstacle_terms::{obstacle_center, obstacle_geometry};
use super::{Graph, Obstacle, Params, Real, UavState, dot, is_finite3, norm, sub};

/// Bit of a pair flag: below the collision distance (the lane kernel and the WGSL use the same
/// bits).
pub const BELOW_COLLISION: u8 = 1;
/// Bit of a pair flag: below d_min (or, for obstacles, d_o ≤ d_min,o).
pub const BELOW_SAFETY: u8 = 2;
/// Bit of an obstacle flag: d_o ≤ 0 (inside the sphere).
pub const INSIDE: u8 = 4;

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

/// The four event counts of a rollout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EventCounts {
    /// Pair events below the collision distance.
    pub collisions: u32,
    /// Pair events below d_min.
    pub safety_violations: u32,
    /// Events d_o ≤ 0.
    pub obstacle_hits: u32,
    /// Events d_o ≤ d_min,o.
    pub obstacle_violations: u32,
}

impl EventCounts {
    /// `self` − `earlier`: the events after those (counts only grow).
    pub fn since(self, earlier: EventCounts) -> EventCounts {
        EventCounts {
            collisions: self.collisions - earlier.collisions,
            safety_violations: self.safety_violations - earlier.safety_violations,
            obstacle_hits: self.obstacle_hits - earlier.obstacle_hits,
            obstacle_violations: self.obstacle_violations - earlier.obstacle_violations,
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
    /// The event counts at the first sample (t = 0, the start, before the controller acts).
    pub at_start: EventCounts,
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
    /// Event flags per unordered pair (i < j), row-major over the upper triangle, with
    /// [`PairMethod::Direct`]; empty with [`PairMethod::Grid`], which keeps only the pairs with
    /// a flag set (`flagged`, and `near_flags` beside its candidates): n(n − 1)/2 bytes would be
    /// 2 MB a rollout at 2048 UAVs. [`RolloutAcc::pair_flags_dense`] gives them for either.
    pub pair_flags: Vec<u8>,
    /// Event flags per (UAV, obstacle).
    pub obstacle_flags: Vec<u8>,
    /// How the all-pairs metrics find their pairs.
    pub pairs: PairMethod,
    /// Pairs (i < j) with a flag set after the last sample, and their flags, sorted by pair
    /// (kept by [`PairMethod::Grid`]).
    pub flagged: Vec<(u32, u32, u8)>,
    /// The other buffer of `flagged` (the grid swaps them each sample, allocating nothing).
    pub flagged_spare: Vec<(u32, u32, u8)>,
    /// Scratch of [`PairMethod::Grid`]: the UAVs sorted into cells.
    pub grid: CellGrid,
    /// [`PairMethod::Grid`]'s candidate pairs (i < j): every pair within h + skin of
    /// each other when the list was built, so every pair within h of each other as long as no
    /// UAV has moved more than skin/2 from where it was then, relative to the formation's mean
    /// displacement (pair distances do not change under a common translation).
    pub near: Vec<(u32, u32)>,
    /// The event flags of each pair of `near` (every flagged pair is in it).
    pub near_flags: Vec<u8>,
    /// Each UAV's position when `near` was built.
    pub near_at: Vec<[f64; 3]>,
    /// The h `near` serves (−∞: no list), m.
    pub near_h: f64,
    /// Its skin, m.
    pub near_skin: f64,
}

/// How [`observe`] finds the pairs of its all-pairs metrics (min separation, collision and
/// safety events). Both give the same accumulators bit for bit; a test holds that.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairMethod {
    /// Every pair, every sample: n(n − 1)/2 distances.
    Direct,
    /// A uniform grid (`docs/performance.md`): only pairs closer than h, where h is the largest
    /// of the event thresholds and every UAV's running min separation, can change an
    /// accumulator, and all of them lie in the same or neighbouring cells of size h. At the
    /// first sample, where the running minima are still +∞, h is the largest nearest-neighbour
    /// distance ([`nearest_bound`]).
    Grid,
}

/// Formations above this many UAVs use [`PairMethod::Grid`].
pub const GRID_ABOVE_UAVS: usize = 32;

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
            at_start: EventCounts::default(),
            last_close_step: None,
            last_step: 0,
            fe_sq_sum: R::zero(),
            fe_samples: 0,
            fe_final_sum: R::zero(),
            fe_final_samples: 0,
            fe_max: R::zero(),
            fe_last: R::zero(),
            uav: vec![UavAcc::default(); n],
            pair_flags: if n > GRID_ABOVE_UAVS {
                Vec::new()
            } else {
                vec![0; n * n.saturating_sub(1) / 2]
            },
            obstacle_flags: vec![0; n * m],
            pairs: if n > GRID_ABOVE_UAVS {
                PairMethod::Grid
            } else {
                PairMethod::Direct
            },
            flagged: Vec::new(),
            flagged_spare: Vec::new(),
            grid: CellGrid::default(),
            near: Vec::new(),
            near_flags: Vec::new(),
            near_at: Vec::new(),
            near_h: f64::NEG_INFINITY,
            near_skin: 0.0,
        }
    }

    /// The event counts so far.
    pub fn events(&self) -> EventCounts {
        EventCounts {
            collisions: self.collisions,
            safety_violations: self.safety_violations,
            obstacle_hits: self.obstacle_hits,
            obstacle_violations: self.obstacle_violations,
        }
    }

    /// Fresh accumulators that find pairs with `method`.
    pub fn with_pairs(n: usize, m: usize, method: PairMethod) -> Self {
        let mut acc = Self::new(n, m);
        acc.pairs = method;
        acc.pair_flags = match method {
            PairMethod::Direct => vec![0; n * n.saturating_sub(1) / 2],
            PairMethod::Grid => Vec::new(),
        };
        acc
    }

    /// The event flags of every unordered pair (i < j), row-major over the upper triangle, as
    /// [`PairMethod::Direct`] keeps them.
    pub fn pair_flags_dense(&self) -> Vec<u8> {
        match self.pairs {
            PairMethod::Direct => self.pair_flags.clone(),
            PairMethod::Grid => {
                let n = self.uav.len();
                let mut dense = vec![0; n * n.saturating_sub(1) / 2];
                for &(i, j, f) in &self.flagged {
                    dense[pair_index(n, i as usize, j as usize)] = f;
                }
                dense
            }
        }
    }
}

/// Index of pair (i, j), i < j, in the row-major upper triangle of n UAVs.
#[inline(always)]
fn pair_index(n: usize, i: usize, j: usize) -> usize {
    i * (2 * n - i - 1) / 2 + (j - i - 1)
}

/// Folds pair (i, j), i < j, at distance d with event flags `flags` into the accumulators;
/// returns its new flags.
#[inline(always)]
fn fold_pair<R: Real>(acc: &mut RolloutAcc<R>, p: &Params<R>, flags: u8, i: usize, j: usize, d: R) -> u8 {
    acc.min_separation = acc.min_separation.min(d);
    acc.uav[i].min_separation = acc.uav[i].min_separation.min(d);
    acc.uav[j].min_separation = acc.uav[j].min_separation.min(d);
    let mut f = flags;
    acc.collisions += u32::from(event(&mut f, BELOW_COLLISION, d < p.collision_distance));
    acc.safety_violations += u32::from(event(&mut f, BELOW_SAFETY, d < p.d_min));
    f
}

/// The all-pairs metrics through a uniform grid of cell size h (see [`PairMethod::Grid`]).
/// Returns false, doing nothing, when a position is not finite or the grid would not fit in
/// 32-bit cell coordinates (the direct method then decides).
fn pairs_by_grid<R: Real>(acc: &mut RolloutAcc<R>, p: &Params<R>, s: &[UavState<R>]) -> bool {
    let n = s.len();
    if n < 2 || !s.iter().all(|u| is_finite3(u.pos)) {
        return false;
    }
    let thresholds = p.collision_distance.f64().max(p.d_min.f64());
    let running = acc.uav.iter().map(|u| u.min_separation.f64()).fold(0.0, f64::max);
    let h = if running.is_finite() {
        thresholds.max(running)
    } else {
        thresholds.max(nearest_bound(s, thresholds, &mut acc.grid))
    };
    // The margin covers the rounding of a computed distance just under h.
    let h = h * (1.0 + 1e-6) + 1e-9;
    // The candidate pairs of an earlier sample still hold every pair within h: fold them alone.
    // (h never grows; once it has shrunk well below the list's, a new list is shorter: the first
    // sample's h, bounded by any neighbour's distance, can be far larger than any later one.)
    if h <= acc.near_h && h >= 0.7 * acc.near_h && within_skin(acc, s) {
        let previously = std::mem::take(&mut acc.flagged);
        let mut flagged = std::mem::take(&mut acc.flagged_spare);
        flagged.clear();
        let near = std::mem::take(&mut acc.near);
        let mut near_flags = std::mem::take(&mut acc.near_flags);
        for (&(i, j), f) in near.iter().zip(near_flags.iter_mut()) {
            let (i, j) = (i as usize, j as usize);
            let d = norm(sub(s[i].pos, s[j].pos));
            *f = fold_pair(acc, p, *f, i, j, d);
            if *f != 0 {
                flagged.push((i as u32, j as u32, *f));
            }
        }
        flagged.sort_unstable();
        acc.near_flags = near_flags;
        // Every pair flagged at the last sample was within the thresholds ≤ h of each other
        // then, so it is in `near` and has just been folded.
        acc.near = near;
        acc.flagged = flagged;
        acc.flagged_spare = previously;
        return true;
    }
    // Otherwise a new list: the grid with cells of h + skin, every pair it meets within that
    // distance kept.
    let skin = 0.5 * h;
    let reach = h + skin;
    let mut near = std::mem::take(&mut acc.near);
    near.clear();
    let mut near_flags = std::mem::take(&mut acc.near_flags);
    near_flags.clear();
    let mut grid = std::mem::take(&mut acc.grid);
    if !grid.build(s, reach) {
        acc.grid = grid;
        return false;
    }
    let previously = std::mem::take(&mut acc.flagged);
    let mut flagged = std::mem::take(&mut acc.flagged_spare);
    flagged.clear();
    grid.each_near_pair(|i, j| {
        let d = norm(sub(s[i].pos, s[j].pos));
        let key = (i as u32, j as u32);
        let before = previously
            .binary_search_by_key(&key, |&(a, b, _)| (a, b))
            .map_or(0, |k| previously[k].2);
        let f = fold_pair(acc, p, before, i, j, d);
        if f != 0 {
            flagged.push((key.0, key.1, f));
        }
        // A flagged pair is below a threshold ≤ h < reach: in the list.
        if d.f64() <= reach {
            near.push(key);
            near_flags.push(f);
        }
    });
    // A pair flagged before and not met now is at d ≥ reach > h: below no threshold, so its
    // flags are clear (it is left out) and folding it would change no minimum (h is at least
    // every running minimum).
    flagged.sort_unstable();
    acc.flagged = flagged;
    acc.flagged_spare = previously;
    acc.grid = grid;
    // In the grid's cell order: pairs of one neighbourhood together (sorting them by index cost
    // more than it saved).
    // A list far shorter than an earlier one gives the memory back.
    if near.capacity() > 4 * near.len() + 1024 {
        near.shrink_to(2 * near.len());
        near_flags.shrink_to(2 * near.len());
    }
    acc.near = near;
    acc.near_flags = near_flags;
    acc.near_at.clear();
    acc.near_at.extend(s.iter().map(|u| u.pos.map(|x| x.f64())));
    acc.near_h = reach - skin;
    acc.near_skin = skin;
    true
}

/// The first sample's bound on every UAV's nearest-neighbour distance (no running minimum
/// yet), m: the largest nearest-neighbour distance itself, found by a [`CellGrid`] with cells
/// of `start`, doubled until every UAV has a neighbour within one cell size (then its nearest is
/// among the pairs [`CellGrid::each_near_pair`] visits). Positions that are not finite, or
/// too far apart for 32-bit cells, take [`axis_bound`] instead. The lane kernel's candidate list
/// (`run::cpu::lanes::metrics`) takes it per lane.
pub(crate) fn nearest_bound<R: Real>(s: &[UavState<R>], start: f64, grid: &mut CellGrid) -> f64 {
    let n = s.len();
    if n < 2 || !s.iter().all(|u| is_finite3(u.pos)) {
        return axis_bound(s);
    }
    let mut nearest = vec![f64::INFINITY; n];
    let mut h = start.max(1e-3);
    for _ in 0..64 {
        if !grid.build(s, h) {
            break;
        }
        nearest.fill(f64::INFINITY);
        grid.each_near_pair(|i, j| {
            let d = dist2(s, i, j);
            if d <= h * h {
                nearest[i] = nearest[i].min(d);
                nearest[j] = nearest[j].min(d);
            }
        });
        if nearest.iter().all(|x| x.is_finite()) {
            return nearest.into_iter().fold(0.0, f64::max).sqrt();
        }
        h *= 2.0;
    }
    axis_bound(s)
}

/// A looser bound of [`nearest_bound`]'s, for any positions: any other UAV bounds a UAV's
/// nearest-neighbour distance, and the nearest of its neighbours in the orders along x, y and z
/// does it (on a wedge of 1000 UAVs, though, it is the formation's width: an arm's neighbour in
/// one order is often on the other arm). NaN distances are left out.
fn axis_bound<R: Real>(s: &[UavState<R>]) -> f64 {
    let n = s.len();
    let mut nearest = vec![f64::INFINITY; n];
    let mut by_axis: Vec<usize> = (0..n).collect();
    for c in 0..3 {
        by_axis.sort_by(|&a, &b| s[a].pos[c].f64().total_cmp(&s[b].pos[c].f64()));
        for w in by_axis.windows(2) {
            let dd = dist2(s, w[0], w[1]);
            nearest[w[0]] = nearest[w[0]].min(dd);
            nearest[w[1]] = nearest[w[1]].min(dd);
        }
    }
    nearest.into_iter().fold(0.0, f64::max).sqrt()
}

/// ‖p_i − p_j‖² of UAVs i and j of `s`, in f64.
#[inline(always)]
pub(crate) fn dist2<R: Real>(s: &[UavState<R>], i: usize, j: usize) -> f64 {
    (0..3)
        .map(|c| (s[i].pos[c].f64() - s[j].pos[c].f64()).powi(2))
        .sum()
}

/// UAVs sorted into the cells of a uniform grid: only the pairs of the same or neighbouring cells
/// can be closer than a cell's size. The plain grid ([`PairMethod::Grid`]), [`nearest_bound`]
/// and the lane kernel's candidate list (`run::cpu::lanes::metrics`) use it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CellGrid {
    /// (cell, UAV), sorted by cell x, y, z: a column (x, y) is a run, its cells consecutive in z.
    order: Vec<([i32; 3], u32)>,
    /// (cell, first, end) runs of `order`.
    cells: Vec<([i32; 3], u32, u32)>,
}

impl CellGrid {
    /// Sorts the UAVs of `s` into cells of size `h`. False, with nothing decided, when a cell
    /// coordinate would pass ±1e9 (32-bit cells).
    pub(crate) fn build<R: Real>(&mut self, s: &[UavState<R>], h: f64) -> bool {
        let cell_of = |u: &UavState<R>| u.pos.map(|x| (x.f64() / h).floor());
        if s.iter().any(|u| cell_of(u).iter().any(|c| c.abs() > 1e9)) {
            return false;
        }
        let (order, cells) = (&mut self.order, &mut self.cells);
        order.clear();
        order.extend(s.iter().enumerate().map(|(i, u)| {
            let c = cell_of(u);
            ([c[0] as i32, c[1] as i32, c[2] as i32], i as u32)
        }));
        order.sort_by_key(|a| a.0);
        cells.clear();
        for (k, (c, _)) in order.iter().enumerate() {
            match cells.last_mut() {
                Some(last) if last.0 == *c => last.2 = k as u32 + 1,
                _ => cells.push((*c, k as u32, k as u32 + 1)),
            }
        }
        true
    }

    /// Forgets the last build (keeping the memory).
    pub fn clear(&mut self) {
        self.order.clear();
        self.cells.clear();
    }

    /// Calls `visit(i, j)`, i < j, once for every pair of UAVs in the same or neighbouring cells
    /// of the last [`CellGrid::build`]: each unordered pair of cells once, a cell with itself and
    /// with its 13 neighbours that come after it in (x, y, z) order, found as runs of the columns
    /// (x, y + 1), (x + 1, y − 1), (x + 1, y), (x + 1, y + 1) and the cell (x, y, z + 1).
    pub(crate) fn each_near_pair(&self, mut visit: impl FnMut(usize, usize)) {
        let (order, cells) = (&self.order, &self.cells);
        let mut pair = |a: u32, b: u32| {
            let (ia, ib) = (order[a as usize].1 as usize, order[b as usize].1 as usize);
            if ia < ib { visit(ia, ib) } else { visit(ib, ia) }
        };
        for &(c, start, end) in cells {
            for a in start..end {
                for b in a + 1..end {
                    pair(a, b);
                }
            }
            let forward: [([i32; 3], i32); 5] = [
                ([c[0], c[1], c[2] + 1], 1),
                ([c[0], c[1] + 1, c[2] - 1], 3),
                ([c[0] + 1, c[1] - 1, c[2] - 1], 3),
                ([c[0] + 1, c[1], c[2] - 1], 3),
                ([c[0] + 1, c[1] + 1, c[2] - 1], 3),
            ];
            for (first, span) in forward {
                let mut k = cells.partition_point(|x| x.0 < first);
                let last = [first[0], first[1], first[2] + span - 1];
                while k < cells.len() && cells[k].0 <= last {
                    let (_, ns, ne) = cells[k];
                    for a in start..end {
                        for b in ns..ne {
                            pair(a, b);
                        }
                    }
                    k += 1;
                }
            }
        }
    }
}

/// Whether no UAV has moved more than (a little less than) half the skin of `acc.near` since it
/// was built, relative to the formation's mean displacement.
fn within_skin<R: Real>(acc: &RolloutAcc<R>, s: &[UavState<R>]) -> bool {
    let n = s.len();
    if acc.near_at.len() != n {
        return false;
    }
    let mut mean = [0.0f64; 3];
    for (u, at) in s.iter().zip(&acc.near_at) {
        for c in 0..3 {
            mean[c] += u.pos[c].f64() - at[c];
        }
    }
    let mean = mean.map(|x| x / n as f64);
    // 0.45 rather than 0.5: the f64 arithmetic here and the distances' rounding stay far inside.
    let limit = (0.45 * acc.near_skin).powi(2);
    s.iter().zip(&acc.near_at).all(|(u, at)| {
        (0..3)
            .map(|c| (u.pos[c].f64() - at[c] - mean[c]).powi(2))
            .sum::<f64>()
            <= limit
    })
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

/// The all-pairs part of [`observe`] (not only neighbours): separations and pair events, by
/// `acc.pairs`. It reads only positions and writes only `min_separation`, `collisions`,
/// `safety_violations`, each UAV's `min_separation`, `pair_flags` and the grid's scratch; the
/// lane path calls it per lane for large formations.
pub fn observe_pairs<R: Real>(acc: &mut RolloutAcc<R>, p: &Params<R>, s: &[UavState<R>]) {
    let n = s.len();
    if acc.pairs == PairMethod::Grid && pairs_by_grid(acc, p, s) {
        return;
    }
    // Every pair (the grid's fallback too: a position not finite, or beyond its coordinates),
    // on dense flags; the grid's are expanded for it and its candidate list dropped.
    let grid = acc.pairs == PairMethod::Grid;
    let mut flags = if grid {
        acc.pair_flags_dense()
    } else {
        std::mem::take(&mut acc.pair_flags)
    };
    let mut flagged = std::mem::take(&mut acc.flagged);
    flagged.clear();
    let mut pair = 0;
    for i in 0..n {
        for j in i + 1..n {
            let d = norm(sub(s[i].pos, s[j].pos));
            flags[pair] = fold_pair(acc, p, flags[pair], i, j, d);
            if grid && flags[pair] != 0 {
                flagged.push((i as u32, j as u32, flags[pair]));
            }
            pair += 1;
        }
    }
    acc.flagged = flagged;
    if grid {
        acc.near.clear();
        acc.near_flags.clear();
        acc.near_h = f64::NEG_INFINITY;
    } else {
        acc.pair_flags = flags;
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
    observe_pairs(acc, p, s);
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
    if step == 0 {
        acc.at_start = acc.events();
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

    /// Random formations (UAVs scattered in a box, a few metres apart) moving by a random walk
    /// large enough that pairs cross the collision and safety distances both ways, and a
    /// wedge of 1000: the grid and the direct method give the same accumulators at every
    /// sample.
    #[test]
    fn grid_pairs_equal_direct_pairs_on_random_moving_formations() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let p = Params::<f64> {
            d_min: 2.0,
            collision_distance: 1.0,
            ..Default::default()
        };
        let w = Windows {
            final_from_step: 0,
            settle_from_step: 0,
        };
        let mut events = 0;
        for (n, side, jump) in [
            (40usize, 15.0, 0.8),
            (150, 30.0, 0.6),
            (400, 40.0, 0.4),
            (600, 2000.0, 1.5),
            // Small moves: the candidate list of one sample serves the next ones.
            (150, 30.0, 0.03),
            (600, 2000.0, 0.1),
        ] {
            let g = Graph::<f64> {
                n,
                row_start: vec![0; n + 1],
                src: vec![],
                edge: vec![],
            };
            let mut s: Vec<UavState<f64>> = (0..n)
                .map(|k| UavState {
                    pos: if side > 1000.0 {
                        // Two arms along −x and −y, 8 m apart along each: a wedge's layout.
                        let along = -8.0 * (k / 2) as f64;
                        let jitter = 0.5 * (uniform() - 0.5);
                        if k % 2 == 0 {
                            [along, jitter, 1000.0]
                        } else {
                            [jitter, along, 1000.0]
                        }
                    } else {
                        [
                            side * uniform(),
                            side * uniform(),
                            1000.0 + side * uniform() * 0.3,
                        ]
                    },
                    vel: [35.0, 0.0, 0.0],
                })
                .collect();
            let mut direct = RolloutAcc::with_pairs(n, 0, PairMethod::Direct);
            let mut grid = RolloutAcc::with_pairs(n, 0, PairMethod::Grid);
            let effort = vec![0.0; n];
            let mut reused = 0;
            for step in 0..60u64 {
                let built_at = grid.near_at.clone();
                observe(&mut direct, &p, &g, &[], &w, step, 0.0, &s, &effort);
                observe(&mut grid, &p, &g, &[], &w, step, 0.0, &s, &effort);
                reused += usize::from(step > 0 && grid.near_at == built_at);
                let mut a = grid.clone();
                a.pairs = PairMethod::Direct;
                a.flagged.clear();
                a.flagged_spare.clear();
                a.grid.clear();
                a.pair_flags = grid.pair_flags_dense();
                a.near.clear();
                a.near_flags.clear();
                a.near_at.clear();
                (a.near_h, a.near_skin) = (f64::NEG_INFINITY, 0.0);
                assert_eq!(a, direct, "n {n}, step {step}");
                for u in &mut s {
                    for c in 0..3 {
                        u.pos[c] += jump * (2.0 * uniform() - 1.0);
                    }
                }
            }
            println!("n {n}, moves ±{jump} m: the candidate list reused in {reused} of 59 samples");
            if jump < 0.2 {
                assert!(reused > 30, "n {n}: the list was reused only {reused} times");
            }
            events += direct.collisions + direct.safety_violations;
            assert!(
                direct.collisions > 0 || n == 600,
                "n {n}: no collision events to compare"
            );
        }
        assert!(events > 100, "only {events} events");
    }
}
