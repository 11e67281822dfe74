// Stage 4, twin of src/model/step/integrate.rs: orders (32), autopilot lag and limits, Euler step.

// A v_cmd outside the finite range has no orders: NaN, so the state goes non-finite (the CPU
// twin's rule; is_finite tests the bits, as compilers may assume no NaN in comparisons).
fn orders(vcmd: vec3<f32>) -> vec3<f32> {
    if (!is_finite(vcmd.x) || !is_finite(vcmd.y) || !is_finite(vcmd.z)) {
        return vec3<f32>(bitcast<f32>(0x7fc00000u));
    }
    let speed = clamp(length(vcmd), params.v_min, params.v_max);
    // atan2(0, 0) is undefined in SPIR-V (GLSL.std.450); the CPU twin's is 0.
    let h = sqrt(vcmd.x * vcmd.x + vcmd.y * vcmd.y);
    var psi = 0.0;
    if (h > 0.0) {
        psi = atan2(vcmd.y, vcmd.x);
    }
    var theta = 0.0;
    if (h > 0.0 || vcmd.z != 0.0) {
        theta = clamp(atan2(vcmd.z, h), -params.theta_max, params.theta_max);
    }
    return vec3<f32>(speed * cos(theta) * cos(psi), speed * cos(theta) * sin(psi), speed * sin(theta));
}

fn limited_acceleration(vel: vec3<f32>, order: vec3<f32>) -> vec3<f32> {
    let a = (order - vel) * (1.0 / params.tau);
    let s = length(vel);
    if (s > 0.0) {
        let vh = vel * (1.0 / s);
        let at = dot(a, vh);
        var an = a - vh * at;
        let an_norm = length(an);
        if (an_norm > params.a_n_max) {
            an = an * (params.a_n_max / an_norm);
        }
        return vh * clamp(at, -params.a_t_max, params.a_t_max) + an;
    }
    let n = length(a);
    if (n > params.a_t_max) {
        return a * (params.a_t_max / n);
    }
    return a;
}

// Advances the state by dt; returns ‖a‖.
fn integrate(me: ptr<function, UavState>, vcmd: vec3<f32>) -> f32 {
    let order = orders(vcmd);
    let a = limited_acceleration(v3((*me).vel), order);
    var v = v3((*me).vel) + a * params.dt;
    let s = length(v);
    if (s > params.v_max) {
        v = v * (params.v_max / s);
    } else if (s < params.v_min) {
        if (s > 0.0) {
            v = v * (params.v_min / s);
        } else {
            v = order * (params.v_min / length(order));
        }
    }
    (*me).vel = a3(v);
    (*me).pos = a3(v3((*me).pos) + v * params.dt);
    return length(a);
}
