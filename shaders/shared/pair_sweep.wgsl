// How the per-UAV kernel (step_workgroup.wgsl) finds a sample's all-pairs metrics without
// comparing every pair, above SWEEP_ABOVE_UAVS UAVs (`SW_SWEEP`, src/run/gpu/layout.rs): the
// rollout's UAVs sorted along a direction u (an axis or a diagonal, components 0 or ±1, chosen
// by the host: `dispatch.sweep_dir`), each UAV comparing only those within its reach along it.
// The metrics are those of `observe_pairs` (metrics.wgsl) bit for bit; docs/gpu.md, "All-pairs
// metrics without n²", gives the argument and a test holds it.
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

// The sort: each slot's coordinate along u and its UAV, SWEEP_SLOTS a power of two.
var<workgroup> sweep_keys: array<f32, SWEEP_SLOTS>;
var<workgroup> sweep_ids: array<u32, SWEEP_SLOTS>;
// The largest ‖p‖₁ of the rollout's UAVs at this sample (f32 bits: non-negative floats order as
// their bits), for the keys' rounding; zeroed after each sample (`sweep_done`).
var<workgroup> sweep_extent: atomic<u32>;
// The invocation's own UAVs' keys (its q-th UAV, lid + q · WG_SIZE, at q), as sorted.
var<private> sweep_own_keys: array<f32, UAVS_PER_INVOCATION>;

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

// Sorts the rollout's UAVs along u into sweep_keys and sweep_ids: a bitonic sort of the next
// power of two of n slots (those from n hold padding that sorts last), one barrier a stage.
// Every invocation of the workgroup calls it.
fn sort_uavs(base: u32, lid: u32) {
    let n = uav_count();
    var slots = 1u;
    while (slots < n) {
        slots = slots << 1u;
    }
    var q = 0u;
    for (var t = lid; t < slots; t += WG_SIZE) {
        var key = NO_DISTANCE;
        if (t < n) {
            let p = state(base, t).pos;
            key = sweep_key(p);
            sweep_own_keys[q] = key;
            atomicMax(&sweep_extent, bitcast<u32>(l1(p)));
        }
        sweep_keys[t] = key;
        sweep_ids[t] = t;
        q++;
    }
    workgroupBarrier();
    for (var size = 2u; size <= slots; size = size << 1u) {
        for (var half = size >> 1u; half > 0u; half = half >> 1u) {
            for (var t = lid; t < slots / 2u; t += WG_SIZE) {
                let lo = ((t & ~(half - 1u)) << 1u) | (t & (half - 1u));
                let hi = lo + half;
                let ka = sweep_keys[lo];
                let ia = sweep_ids[lo];
                let kb = sweep_keys[hi];
                let ib = sweep_ids[hi];
                // Ascending where bit `size` of lo is clear, descending where it is set.
                if (sorts_before(kb, ib, ka, ia) == ((lo & size) == 0u)) {
                    sweep_keys[lo] = kb;
                    sweep_ids[lo] = ib;
                    sweep_keys[hi] = ka;
                    sweep_ids[hi] = ia;
                }
            }
            workgroupBarrier();
        }
    }
}

// The slot of UAV i, whose coordinate is `key`, in the sorted order.
fn sorted_slot(key: f32, i: u32) -> u32 {
    var lo = 0u;
    var hi = uav_count();
    while (lo < hi) {
        let mid = (lo + hi) / 2u;
        if (sorts_before(sweep_keys[mid], sweep_ids[mid], key, i)) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    return lo;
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

// UAV i, the invocation's own UAV number `own`, its pairs at the sample of step k, by the sweep
// (after `sort_uavs`): what `observe_pairs(part, r, i, 0u, false)` folds, from the UAVs on each
// side of it in the sorted order whose gap along u is within its reach.
fn observe_pairs_swept(part: ptr<function, MetricPart>, r: u32, i: u32, own: u32, k: u32) {
    let n = uav_count();
    let base = r * n;
    let me = state(base, i);
    let key = sweep_own_keys[own];
    let at = sorted_slot(key, i);
    let m = uav_acc(base, i).min_separation;
    // +∞ (no minimum yet) reaches every UAV.
    let reach = sqrt(max(m * m, max(dispatch.collision_sq, dispatch.d_min_sq)));
    let extent = bitcast<f32>(atomicLoad(&sweep_extent));
    let limit = dispatch.sweep_norm * reach * SWEEP_MARGIN + SWEEP_ROUNDING * (l1(me.pos) + extent);
    var own_sq = NO_DISTANCE;
    var pair_sq = NO_DISTANCE;
    // Down from UAV i's slot, then up, each while the gap (growing) is within reach.
    for (var q = at; q > 0u; q--) {
        if (key - sweep_keys[q - 1u] > limit) {
            break;
        }
        sweep_pair(part, &own_sq, &pair_sq, r, i, sweep_ids[q - 1u], me, k);
    }
    for (var q = at + 1u; q < n; q++) {
        if (sweep_keys[q] - key > limit) {
            break;
        }
        sweep_pair(part, &own_sq, &pair_sq, r, i, sweep_ids[q], me, k);
    }
    fold_minima(part, base, i, own_sq, pair_sq);
}

// After a sample's scans (past the barrier of `reduce_parts`): the extent is taken afresh at the
// next sample's sort.
fn sweep_done(lid: u32) {
    if (lid == 0u) {
        atomicStore(&sweep_extent, 0u);
    }
}
