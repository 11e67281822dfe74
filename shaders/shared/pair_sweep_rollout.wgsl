// The per-rollout kernel's sweep (step.wgsl; pair_sweep.wgsl has what both kernels share). One
// invocation holds the whole rollout, so a parallel sort is of no use: the rollout keeps its UAVs
// in sorted order along u between samples, in its scratch after the flags and each UAV's ‖a‖
// (`sorted_uav`: the UAV at place q; `sorted_key`: its coordinate at this sample), and each
// sample repairs the order by insertion. A formation moves little between samples, so a pass
// costs about n compares and few moves; the host sorts each rollout at its start
// (`runner::presort`), so the first sample does not start from an arbitrary order. Any order is
// correct (the scans rest on the order of this sample's keys only); a stale one costs time.

fn order_word(q: u32) -> u32 {
    return flag_slots() + uav_count() + q;
}

fn key_word(q: u32) -> u32 {
    return flag_slots() + 2u * uav_count() + q;
}

fn sorted_uav(r: u32, q: u32) -> u32 {
    return scratch[word(r, order_word(q))];
}

fn sorted_key(r: u32, q: u32) -> f32 {
    return bitcast<f32>(scratch[word(r, key_word(q))]);
}

fn set_sorted(r: u32, q: u32, i: u32, key: f32) {
    scratch[word(r, order_word(q))] = i;
    scratch[word(r, key_word(q))] = bitcast<u32>(key);
}

// Takes this sample's keys in the order of the last, and sorts them again by insertion (by
// `sorts_before`: coordinate, then UAV). Returns the largest ‖p‖₁ of the rollout's UAVs (the
// keys' rounding, `sweep_limit`).
fn resort_uavs(r: u32) -> f32 {
    let n = uav_count();
    let base = r * n;
    var extent = 0.0;
    for (var q = 0u; q < n; q++) {
        let i = sorted_uav(r, q);
        let p = state(base, i).pos;
        set_sorted(r, q, i, sweep_key(p));
        extent = max(extent, l1(p));
    }
    for (var q = 1u; q < n; q++) {
        let i = sorted_uav(r, q);
        let key = sorted_key(r, q);
        var at = q;
        while (at > 0u) {
            let before = sorted_uav(r, at - 1u);
            let before_key = sorted_key(r, at - 1u);
            if (!sorts_before(key, i, before_key, before)) {
                break;
            }
            set_sorted(r, at, before, before_key);
            at--;
        }
        if (at != q) {
            set_sorted(r, at, i, key);
        }
    }
    return extent;
}

// The pairs of the sample of step k, every UAV's, by the sweep: what `observe_pairs(part, r, i,
// i + 1u, true)` folds over all i (the mirror's minima are each UAV's own scan here).
fn observe_pairs_sorted(part: ptr<function, MetricPart>, r: u32, k: u32) {
    let extent = resort_uavs(r);
    for (var q = 0u; q < uav_count(); q++) {
        scan_sorted(part, r, sorted_uav(r, q), sorted_key(r, q), q, extent, k);
    }
}
