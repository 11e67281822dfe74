// Stage 5, twin of src/step/metrics.rs: metrics folded in on the fly, sample by sample.

const BELOW_COLLISION: u32 = 1u;
const BELOW_SAFETY: u32 = 2u;
const INSIDE: u32 = 4u;

// Sets or clears `bit` of scratch word `w`; true on a not-below → below transition.
fn event(w: u32, bit: u32, below: bool) -> bool {
    let was = (scratch[w] & bit) != 0u;
    if (below) {
        scratch[w] = scratch[w] | bit;
    } else {
        scratch[w] = scratch[w] & ~bit;
    }
    return below && !was;
}

fn formation_error(base: u32) -> f32 {
    var sum = 0.0;
    let n = dispatch.n;
    for (var i = 0u; i < n; i++) {
        for (var e = row_begin(i); e < row_end(i); e++) {
            let j = edge_src(e);
            let dev = (v3(state(base, i).pos) - v3(state(base, j).pos)) - v3(edges[e].rel_offset);
            sum += dot(dev, dev);
        }
    }
    let m = graph[n];
    if (m == 0u) {
        return 0.0;
    }
    return sqrt(sum / f32(m));
}

fn observe(r: u32, step: u32, t: f32) {
    let n = dispatch.n;
    let base = r * n;
    let sbase = r * scratch_stride();
    var acc = racc[r];
    var pair = 0u;
    for (var i = 0u; i < n; i++) {
        for (var j = i + 1u; j < n; j++) {
            let d = length(v3(state(base, i).pos) - v3(state(base, j).pos));
            acc.min_separation = min(acc.min_separation, d);
            uacc[base + i].min_separation = min(uacc[base + i].min_separation, d);
            uacc[base + j].min_separation = min(uacc[base + j].min_separation, d);
            acc.collisions += u32(event(sbase + pair, BELOW_COLLISION, d < params.collision_distance));
            acc.safety_violations += u32(event(sbase + pair, BELOW_SAFETY, d < params.d_min));
            pair++;
        }
    }
    let obase = sbase + n * (n - 1u) / 2u;
    let m = dispatch.m;
    for (var i = 0u; i < n; i++) {
        for (var k = 0u; k < m; k++) {
            let o = obstacles[r * m + k];
            let d_o = length(v3(state(base, i).pos) - obstacle_center(o, t)) - o.radius;
            acc.min_clearance = min(acc.min_clearance, d_o);
            let w = obase + i * m + k;
            acc.obstacle_hits += u32(event(w, INSIDE, d_o <= 0.0));
            acc.obstacle_violations += u32(event(w, BELOW_SAFETY, d_o <= params.od_min));
        }
    }
    var close = false;
    for (var i = 0u; i < n; i++) {
        for (var e = row_begin(i); e < row_end(i); e++) {
            let j = edge_src(e);
            close = close || length(v3(state(base, i).pos) - v3(state(base, j).pos)) <= params.r1;
        }
    }
    if (close) {
        acc.last_close_step = step;
    }
    acc.last_step = step;
    let fe = formation_error(base);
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
    var mean = 0.0;
    for (var i = 0u; i < n; i++) {
        mean += length(v3(state(base, i).vel));
    }
    mean = mean / f32(n);
    let ebase = obase + n * m;
    for (var i = 0u; i < n; i++) {
        let dev = abs(length(v3(state(base, i).vel)) - mean);
        uacc[base + i].max_speed_deviation = max(uacc[base + i].max_speed_deviation, dev);
        uacc[base + i].effort += bitcast<f32>(scratch[ebase + i]) * params.dt;
    }
    racc[r] = acc;
}
