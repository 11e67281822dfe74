// Stage 0, twin of src/model/step/link.rs: what UAV i receives from neighbour j over edge e in step k.
// A lost message drops the edge's terms that step; otherwise j's state arrives with Gaussian
// noise. Counter [k, e << 2 | d] under the rollout's link key: d = 0 loss, d = 1..3 noise pairs.

struct Received {
    ok: bool,
    s: UavState,
}

fn receive(key: vec2<u32>, e: u32, step: u32, other: UavState) -> Received {
    if ((dispatch.switches & SW_LINK) == 0u) {
        return Received(true, other);
    }
    if (dispatch.loss_threshold > 0u) {
        let w = threefry2x32_20(vec2<u32>(step, e << 2u), key);
        if ((w.x >> 8u) < dispatch.loss_threshold) {
            return Received(false, other);
        }
    }
    if (params.link_pos_sigma == 0.0 && params.link_vel_sigma == 0.0) {
        return Received(true, other);
    }
    let a = normal_pair(threefry2x32_20(vec2<u32>(step, (e << 2u) | 1u), key));
    let b = normal_pair(threefry2x32_20(vec2<u32>(step, (e << 2u) | 2u), key));
    let c = normal_pair(threefry2x32_20(vec2<u32>(step, (e << 2u) | 3u), key));
    return Received(true, perturbed(other, params.link_pos_sigma, params.link_vel_sigma, a, b, c));
}

// A state with Gaussian errors: position by σ_p (a.x, a.y, b.x), velocity by σ_v (b.y, c.x, c.y).
fn perturbed(s: UavState, sp: f32, sv: f32, a: vec2<f32>, b: vec2<f32>, c: vec2<f32>) -> UavState {
    return UavState(
        a3(v3(s.pos) + sp * vec3<f32>(a.x, a.y, b.x)),
        a3(v3(s.vel) + sv * vec3<f32>(b.y, c.x, c.y)),
    );
}
