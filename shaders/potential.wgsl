// Twin of src/model/step/potential.rs: the scalar potentials in overflow-free form.

// expm1 without a builtin (Kahan): exact where exp(x) rounds to 1, accurate elsewhere.
fn expm1_f32(x: f32) -> f32 {
    let u = exp(x);
    if (u == 1.0) {
        return x;
    }
    let um1 = u - 1.0;
    if (um1 == -1.0) {
        return -1.0;
    }
    return um1 * x / log(u);
}

fn g(d: f32, d_min: f32, c: f32) -> f32 {
    let m = expm1_f32((d_min - d) / c);
    return exp(-d / c) / (m * m);
}

fn iapf_magnitude(d: f32, k: f32, weight: f32) -> f32 {
    if (d <= params.d_min) {
        return weight * params.v_sat;
    } else if (d <= params.r1 || (d > params.r2 && d <= params.d_max)) {
        return weight * (params.b_over_c * g(d, params.d_min, params.c) - k * d);
    }
    return 0.0;
}

fn aux_factor(v_close: f32) -> f32 {
    if (v_close > 0.0) {
        return exp(-1.0 / v_close);
    }
    return 0.0;
}

fn obstacle_magnitude(d_o: f32, v_close: f32, aux: bool) -> f32 {
    if (d_o <= params.od_min) {
        return params.v_sat;
    } else if (d_o <= params.od_max) {
        var k = 0.0;
        if (aux) {
            k = aux_factor(v_close);
        }
        return (1.0 + k) * params.ob_over_c * g(d_o, params.od_min, params.oc);
    }
    return 0.0;
}
