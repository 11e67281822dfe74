// The per-UAV kernel's sweep (step_workgroup.wgsl; pair_sweep.wgsl has what both kernels
// share): every invocation sorts the rollout's UAVs along u in workgroup memory each sample, a
// bitonic sort with one barrier a stage, then scans from each of its own UAVs.

// The sort: each slot's coordinate along u and its UAV, SWEEP_SLOTS a power of two.
var<workgroup> sweep_keys: array<f32, SWEEP_SLOTS>;
var<workgroup> sweep_ids: array<u32, SWEEP_SLOTS>;
// The largest ‖p‖₁ of the rollout's UAVs at this sample (f32 bits: non-negative floats order as
// their bits), for the keys' rounding; zeroed after each sample (`sweep_done`).
var<workgroup> sweep_extent: atomic<u32>;
// The invocation's own UAVs' keys (its q-th UAV, lid + q · WG_SIZE, at q), as sorted.
var<private> sweep_own_keys: array<f32, UAVS_PER_INVOCATION>;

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

// The UAV at place q of the sorted order, and its coordinate along u (after `sort_uavs`).
fn sorted_uav(r: u32, q: u32) -> u32 {
    return sweep_ids[q];
}

fn sorted_key(r: u32, q: u32) -> f32 {
    return sweep_keys[q];
}

// UAV i, the invocation's own UAV number `own`, its pairs at the sample of step k, by the sweep
// (after `sort_uavs`).
fn observe_pairs_swept(part: ptr<function, MetricPart>, r: u32, i: u32, own: u32, k: u32) {
    let key = sweep_own_keys[own];
    let extent = bitcast<f32>(atomicLoad(&sweep_extent));
    scan_sorted(part, r, i, key, sorted_slot(key, i), extent, k);
}

// After a sample's scans (past the barrier of `reduce_parts`): the extent is taken afresh at the
// next sample's sort.
fn sweep_done(lid: u32) {
    if (lid == 0u) {
        atomicStore(&sweep_extent, 0u);
    }
}
