// Stage 3, twin of src/model/step/fuse.rs: saturation of V^t, NSB projection, commanded velocity.
// NSB_EPS (the empty-Jacobian threshold) comes from the Rust side (src/run/gpu/layout.rs).

fn saturate(v: vec3<f32>, limit: f32) -> vec3<f32> {
    let n = length(v);
    if (n > limit) {
        return v * (limit / n);
    }
    return v;
}

fn null_space_project(p: vec3<f32>, f: vec3<f32>) -> vec3<f32> {
    let pp = dot(p, p);
    if (pp < NSB_EPS) {
        return f;
    }
    return f - p * (dot(p, f) / pp);
}

fn fuse(me: UavState, t: Terms) -> vec3<f32> {
    let vt = saturate(v3(t.vt), params.v_sat);
    var f = v3(t.af) * params.tau;
    if ((dispatch.switches & SW_NSB) != 0u) {
        f = null_space_project(v3(t.p), f);
    }
    return v3(me.vel) + vt + f;
}
