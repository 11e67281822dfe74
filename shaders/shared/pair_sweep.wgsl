// How both step kernels find a sample's all-pairs metrics without comparing every pair, above
// SWEEP_ABOVE_UAVS UAVs (`SW_SWEEP`, src/run/gpu/layout.rs): the rollout's UAVs sorted along a
// direction u (an axis or a diagonal, components 0 or ±1, chosen by the host:
// `dispatch.sweep_dir`), each UAV comparing only those within its reach along it. This file is
// what the two share: the keys, the reach, the scan and the pair's events. How each keeps the
// order: the per-UAV kernel sorts in workgroup memory every sample (pair_sweep_workgroup.wgsl),
// the per-rollout kernel keeps the order in its scratch and repairs it every sample
// (pair_sweep_rollout.wgsl). The metrics are those of `observe_pairs` (metrics.wgsl) bit for
// bit; docs/gpu.md, "All-pairs metrics without n²", gives the argument and a test holds it.
//
// Why nothing is missed. A pair (i, j) can change an accumulator only when it is closer than
// h_i = max(m_i, the event thresholds), m_i UAV i's running minimum separation: a farther pair
// lowers neither UAV i's minimum nor the rollout's (which is at most m_i) and is below no
// threshold. Along u such a pair is less than |u| h_i apart, so it lies among the UAVs next to i
// in the sorted order. A UAV's coordinate along u is a sum of two or three of its own
// (`sweep_key`), within 2 roundings, 2^-23 of ‖p‖₁, of the exact one; so the scan goes on while
// the computed gap is within |u| h_i · SWEEP_MARGIN + 2^-21 (‖p_i‖₁ + max_j ‖p_j‖₁), four times
// what the roundings of the keys, the gap, the root and the norm could take away.
//
// A pair left out whose event flags were set at the last sample must have them cleared (it is
// at least h_i apart, so below no threshold): each pair's scratch word holds the step it was last
// written at above its 4 flag bits (`pair_events`), and flags written at any other step than the
// last sample's read as clear. The host's t = 0 flags carry step 0 (the plain bits).

// 1 + 2^-10: far above the few ULP (6e-8 each) the roots, norms and squares may lose.
const SWEEP_MARGIN: f32 = 1.0009765625;
// 2^-21 = 8 · 2^-24: four times the relative error bound of a key (two roundings).
const SWEEP_ROUNDING: f32 = 4.76837158203125e-7;

// Whether this dispatch sweeps (uniform: the sort's barriers stay in uniform control flow).
fn sweeps() -> bool {
    return (dispatch.switches & SW_SWEEP) != 0u;
}

// Component c of u: 0, 1 or −1 (2 bits a component of `dispatch.sweep_dir`).
fn sweep_sign(c: u32) -> f32 {
    let code = (dispatch.sweep_dir >> (2u * c)) & 3u;
    return select(select(0.0, 1.0, code == 1u), -1.0, code == 2u);
}

// A position's coordinate along u (the products are exact: ±p or 0).
fn sweep_key(p: array<f32, 3>) -> f32 {
    return p[0] * sweep_sign(0u) + p[1] * sweep_sign(1u) + p[2] * sweep_sign(2u);
}

fn l1(p: array<f32, 3>) -> f32 {
    return abs(p[0]) + abs(p[1]) + abs(p[2]);
}

// (ka, ia) sorts before (kb, ib): by coordinate, then by UAV (a strict total order).
fn sorts_before(ka: f32, ia: u32, kb: f32, ib: u32) -> bool {
    return ka < kb || (ka == kb && ia < ib);
}

// The events of pair word w at squared distance d2, sampled at step k: `event` (metrics.wgsl)
// for both thresholds, on flags stamped with the step they were written at.
fn pair_events(part: ptr<function, MetricPart>, r: u32, w: u32, d2: f32, k: u32) {
    let old = flags(r, w);
    var was = 0u;
    if ((old >> 4u) == k - 1u) {
        was = old & 15u;
    }
    var now = 0u;
    if (d2 < dispatch.collision_sq) {
        now = now | BELOW_COLLISION;
    }
    if (d2 < dispatch.d_min_sq) {
        now = now | BELOW_SAFETY;
    }
    let rising = now & ~was;
    (*part).collisions += u32((rising & BELOW_COLLISION) != 0u);
    (*part).safety_violations += u32((rising & BELOW_SAFETY) != 0u);
    if (now != 0u || was != 0u) {
        set_flags(r, w, (k << 4u) | now);
    }
}

// UAV i's pair (i, j) at the sample of step k: `observe_pairs`' fold.
fn sweep_pair(
    part: ptr<function, MetricPart>,
    own_sq: ptr<function, f32>,
    pair_sq: ptr<function, f32>,
    r: u32,
    i: u32,
    j: u32,
    me: UavState,
    k: u32,
) {
    let rel = v3(me.pos) - v3(state(r * uav_count(), j).pos);
    let d2 = dot(rel, rel);
    *own_sq = min(*own_sq, d2);
    if (j > i) {
        *pair_sq = min(*pair_sq, d2);
        pair_events(part, r, pair_word(i, j), d2, k);
    }
}

// UAV i's reach along u, as the scan compares gaps: |u| h_i with the margin, plus the keys'
// rounding (`extent`: the largest ‖p‖₁ of the rollout's UAVs at this sample).
fn sweep_limit(base: u32, i: u32, me: UavState, extent: f32) -> f32 {
    let m = uav_acc(base, i).min_separation;
    // +∞ (no minimum yet) reaches every UAV.
    let reach = sqrt(max(m * m, max(dispatch.collision_sq, dispatch.d_min_sq)));
    return dispatch.sweep_norm * reach * SWEEP_MARGIN + SWEEP_ROUNDING * (l1(me.pos) + extent);
}

// UAV i, at place `at` of the sorted order with coordinate `key`, its pairs at the sample of step
// k: what `observe_pairs(part, r, i, 0u, false)` folds, from the UAVs on each side of it in the
// order (`sorted_key`, `sorted_uav`: the kernel's own sweep file) whose gap along u is within its
// reach.
fn scan_sorted(part: ptr<function, MetricPart>, r: u32, i: u32, key: f32, at: u32, extent: f32, k: u32) {
    let n = uav_count();
    let base = r * n;
    let me = state(base, i);
    let limit = sweep_limit(base, i, me, extent);
    var own_sq = NO_DISTANCE;
    var pair_sq = NO_DISTANCE;
    // Down from UAV i's place, then up, each while the gap (growing) is within reach.
    for (var q = at; q > 0u; q--) {
        if (key - sorted_key(r, q - 1u) > limit) {
            break;
        }
        sweep_pair(part, &own_sq, &pair_sq, r, i, sorted_uav(r, q - 1u), me, k);
    }
    for (var q = at + 1u; q < n; q++) {
        if (sorted_key(r, q) - key > limit) {
            break;
        }
        sweep_pair(part, &own_sq, &pair_sq, r, i, sorted_uav(r, q), me, k);
    }
    fold_minima(part, base, i, own_sq, pair_sq);
}
