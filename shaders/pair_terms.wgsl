// Stage 1, twin of src/model/step/pair_terms.rs: IAPF (9), NSB Jacobian rows (28), consensus (22).

fn unit_from(rel: vec3<f32>, d: f32, i: u32, j: u32) -> vec3<f32> {
    if (d > 0.0) {
        return rel * (1.0 / d);
    } else if (i < j) {
        return vec3<f32>(0.0, 0.0, 1.0);
    }
    return vec3<f32>(0.0, 0.0, -1.0);
}

fn in_active_set(d: f32) -> bool {
    if ((dispatch.switches & SW_SET_ALL) != 0u) {
        return true;
    } else if ((dispatch.switches & SW_SET_DOMAIN) != 0u) {
        return d <= params.r1 || (d > params.r2 && d <= params.d_max);
    }
    return d <= params.r1;
}

// Stage 1 for UAV i of rollout r (first UAV at `base`) in step `step`, on the previous states as
// received (stage 0, `receive`: lost messages drop the edge's terms).
fn pair_terms(base: u32, r: u32, i: u32, key: vec2<u32>, step: u32) -> Terms {
    return pair_terms_from(base, r, i, state(base, i), key, step);
}

// Stage 1 for UAV i whose controller believes its state is `me`; with a world (`SW_WORLD`) the
// messages are the delayed and held ones of world.wgsl.
fn pair_terms_from(base: u32, r: u32, i: u32, me: UavState, key: vec2<u32>, step: u32) -> Terms {
    var vt = vec3<f32>(0.0);
    var p = vec3<f32>(0.0);
    var af = vec3<f32>(0.0);
    let world = has_world();
    for (var e = row_begin(i); e < row_end(i); e++) {
        let j = edge_src(e);
        let ep = edges[e];
        var got: Received;
        if (world) {
            got = world_message(base, r, key, e, j, step);
        } else {
            got = receive(key, e, step, state(base, j));
        }
        if (!got.ok) {
            continue;
        }
        let other = got.s;
        let rel = v3(me.pos) - v3(other.pos);
        let d = length(rel);
        let u = unit_from(rel, d, i, j);
        if ((dispatch.switches & SW_IAPF) != 0u) {
            vt += u * iapf_magnitude(d, ep.k, ep.weight);
        }
        if (in_active_set(d)) {
            p += u * ep.weight;
        }
        let err = (rel - v3(ep.rel_offset)) + (v3(me.vel) - v3(other.vel)) * params.gamma;
        af -= err * ep.weight;
    }
    return Terms(a3(vt), a3(p), a3(af));
}
