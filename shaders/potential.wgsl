// Twin of src/model/step/potential.rs: the scalar potentials in overflow-free form.

// exp_expm1_nonpos is in shared/fast_math.wgsl (the test kernel numerics_kat.wgsl checks it).

fn g(d: f32, d_min: f32, c: f32) -> f32 {
    // Both exponents are ≤ 0 where g is used (d > d_min ≥ 0, c > 0).
    let m = exp_expm1_nonpos((d_min - d) / c).y;
    return exp_expm1_nonpos(-d / c).x / (m * m);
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
        return exp_expm1_nonpos(-1.0 / v_close).x;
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
