// Stage 5, twin of src/model/step/metrics.rs: metrics folded in on the fly, sample by sample.
//
// A sample is taken in two passes over the UAVs, so that both kernels share it: `observe_uav`
// folds UAV i's pair, obstacle, edge and speed terms into a `MetricPart` (and its own event
// flags and per-UAV minimum), `finish_uav` adds what needs the mean speed, and
// `finish_rollout` folds the combined part into the rollout's accumulators. The per-rollout
// kernel (step.wgsl, `observe`) runs the passes over all UAVs in order, which sums in the CPU's
// order; the
// per-UAV kernel (step_workgroup.wgsl) runs them over each invocation's UAVs and combines the
// parts in a fixed tree, so its sums differ from the CPU's by rounding only.
//
// The flag bits BELOW_COLLISION, BELOW_SAFETY and INSIDE are the Rust metrics' own
// (src/model/step/metrics.rs), prepended by src/run/gpu/layout.rs (wgsl_constants).

// Identity of `min` in a part (a part without pairs or obstacles is not folded in).
const NO_DISTANCE: f32 = 3.4028235e38;

// What one sample contributes to a rollout's accumulators.
struct MetricPart {
    min_separation: f32,
    min_clearance: f32,
    dev_sq_sum: f32,
    speed_sum: f32,
    collisions: u32,
    safety_violations: u32,
    obstacle_hits: u32,
    obstacle_violations: u32,
    close: u32,
}

fn empty_part() -> MetricPart {
    return MetricPart(NO_DISTANCE, NO_DISTANCE, 0.0, 0.0, 0u, 0u, 0u, 0u, 0u);
}

fn combine(a: MetricPart, b: MetricPart) -> MetricPart {
    return MetricPart(
        min(a.min_separation, b.min_separation),
        min(a.min_clearance, b.min_clearance),
        a.dev_sq_sum + b.dev_sq_sum,
        a.speed_sum + b.speed_sum,
        a.collisions + b.collisions,
        a.safety_violations + b.safety_violations,
        a.obstacle_hits + b.obstacle_hits,
        a.obstacle_violations + b.obstacle_violations,
        a.close | b.close,
    );
}

// Sets or clears `bit` of rollout r's event-flag slot `s` (`flags`, `set_flags` of the layout's
// state file); true on a not-below → below transition.
fn event(r: u32, s: u32, bit: u32, below: bool) -> bool {
    let old = flags(r, s);
    let was = (old & bit) != 0u;
    if (below) {
        set_flags(r, s, old | bit);
    } else {
        set_flags(r, s, old & ~bit);
    }
    return below && !was;
}

// Scratch word of the unordered pair (i, j), i < j: pairs are numbered i-major, as the CPU does.
fn pair_word(i: u32, j: u32) -> u32 {
    let n = uav_count();
    return i * n - i * (i + 1u) / 2u + (j - i - 1u);
}

// UAV i's terms of the sample at time t: its pairs (`observe_pairs`), then the rest
// (`observe_own`).
fn observe_uav(part: ptr<function, MetricPart>, r: u32, i: u32, t: f32, j0: u32, mirror: bool) {
    observe_pairs(part, r, i, j0, mirror);
    observe_own(part, r, i, t);
}

// UAV i's pairs (i, j) with j ≥ j0, j ≠ i (the CPU's `observe_pairs` folds every UAV's at once,
// by every pair or its grid for large n): every one lowers UAV i's minimum; those with j > i
// also count events and lower the rollout's minimum, and with `mirror` lower UAV j's minimum
// too (the per-rollout kernel passes j0 = i + 1 and `mirror`; the per-UAV kernel, where UAV j
// belongs to another invocation, passes j0 = 0; above SWEEP_ABOVE_UAVS both find the pairs that
// matter by the sweep instead, shared/pair_sweep.wgsl).
fn observe_pairs(part: ptr<function, MetricPart>, r: u32, i: u32, j0: u32, mirror: bool) {
    let n = uav_count();
    let base = r * n;
    let me = state(base, i);
    // Squared distances against the exact squares of the thresholds (dispatch.*_sq: what a
    // correctly rounded √ would decide, whatever the adapter's sqrt), one root per minimum.
    var own_sq = NO_DISTANCE;
    var pair_sq = NO_DISTANCE;
    for (var j = j0; j < n; j++) {
        if (j == i) {
            continue;
        }
        let rel = v3(me.pos) - v3(state(base, j).pos);
        let d2 = dot(rel, rel);
        own_sq = min(own_sq, d2);
        if (j > i) {
            pair_sq = min(pair_sq, d2);
            if (mirror) {
                var other = uav_acc(base, j);
                other.min_separation = min(other.min_separation, sqrt(d2));
                set_uav_acc(base, j, other);
            }
            let w = pair_word(i, j);
            (*part).collisions += u32(event(r, w, BELOW_COLLISION, d2 < dispatch.collision_sq));
            (*part).safety_violations += u32(event(r, w, BELOW_SAFETY, d2 < dispatch.d_min_sq));
        }
    }
    fold_minima(part, base, i, own_sq, pair_sq);
}

// UAV i's nearest squared distance (own_sq) and that of its pairs with j > i (pair_sq) into its
// minimum and the part's, one root each (NO_DISTANCE: none).
fn fold_minima(part: ptr<function, MetricPart>, base: u32, i: u32, own_sq: f32, pair_sq: f32) {
    if (own_sq < NO_DISTANCE) {
        var mine = uav_acc(base, i);
        mine.min_separation = min(mine.min_separation, sqrt(own_sq));
        set_uav_acc(base, i, mine);
    }
    if (pair_sq < NO_DISTANCE) {
        (*part).min_separation = min((*part).min_separation, sqrt(pair_sq));
    }
}

// UAV i's obstacle terms, neighbour distances, formation-error terms and speed.
fn observe_own(part: ptr<function, MetricPart>, r: u32, i: u32, t: f32) {
    let n = uav_count();
    let base = r * n;
    let me = state(base, i);
    let obase = n * (n - 1u) / 2u;
    let m = obstacle_count();
    for (var k = 0u; k < m; k++) {
        let o = obstacles[r * m + k];
        let d_o = length(v3(me.pos) - obstacle_center(o, t)) - o.radius;
        (*part).min_clearance = min((*part).min_clearance, d_o);
        let w = obase + i * m + k;
        (*part).obstacle_hits += u32(event(r, w, INSIDE, d_o <= 0.0));
        (*part).obstacle_violations += u32(event(r, w, BELOW_SAFETY, d_o <= params.od_min));
    }
    // Neighbour distances (recovery time) and the formation error's terms.
    for (var e = row_begin(i); e < row_end(i); e++) {
        let rel = v3(me.pos) - v3(state(base, edge_src(e)).pos);
        if (dot(rel, rel) <= dispatch.r1_sq) {
            (*part).close = 1u;
        }
        let dev = rel - v3(edges[e].rel_offset);
        (*part).dev_sq_sum += dot(dev, dev);
    }
    (*part).speed_sum += length(v3(me.vel));
}

// UAV i's terms that need the sample's mean speed; and its effort over the step just taken
// (‖a‖ left by the kernel, `set_accel`).
fn finish_uav(r: u32, i: u32, mean_speed: f32) {
    let n = uav_count();
    let base = r * n;
    let dev = abs(length(v3(state(base, i).vel)) - mean_speed);
    var acc = uav_acc(base, i);
    acc.max_speed_deviation = max(acc.max_speed_deviation, dev);
    acc.effort += accel(r, i) * params.dt;
    set_uav_acc(base, i, acc);
}

// Folds the sample of step `step` (all UAVs' parts combined) into rollout r's accumulators.
fn finish_rollout(r: u32, step: u32, part: MetricPart) {
    var acc = rollout_acc(r);
    if (uav_count() > 1u) {
        acc.min_separation = min(acc.min_separation, part.min_separation);
    }
    if (obstacle_count() > 0u) {
        acc.min_clearance = min(acc.min_clearance, part.min_clearance);
    }
    acc.collisions += part.collisions;
    acc.safety_violations += part.safety_violations;
    acc.obstacle_hits += part.obstacle_hits;
    acc.obstacle_violations += part.obstacle_violations;
    if (part.close != 0u) {
        acc.last_close_step = step;
    }
    acc.completed = step;
    acc.last_step = step;
    // From the binding even where the graph is compiled in: a divisor known at compile time lets
    // a compiler multiply by its rounded reciprocal instead (lavapipe's does), which moves the
    // formation error by an ULP and parts the specialized kernel's bits from the generic one's.
    let edges_total = graph[uav_count()];
    var fe = 0.0;
    if (edges_total > 0u) {
        fe = sqrt(part.dev_sq_sum / f32(edges_total));
    }
    acc.fe_last = fe;
    acc.fe_sq_sum += fe * fe;
    acc.fe_samples += 1u;
    if (step >= dispatch.final_from_step) {
        acc.fe_final_sum += fe;
        acc.fe_final_samples += 1u;
    }
    if (step >= dispatch.settle_from_step) {
        acc.fe_max = max(acc.fe_max, fe);
    }
    set_rollout_acc(r, acc);
}
