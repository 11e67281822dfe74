// Stage 4 for the bank-to-turn vehicle, twin of src/model/step/bank.rs (docs/model.md §13): the
// coordinated-turn guidance model with first-order airspeed, flight-path and roll loops and roll
// and roll-rate limits, flying in the wind `before` (state k − 1) and `now` (state k). The bank
// angle lives in the rollout's world memory (world.wgsl integrate_world).

// x wrapped into (−π, π] (WGSL's % is x − y·trunc(x/y), as Rust's for these magnitudes).
fn wrap_angle(x: f32) -> f32 {
    let tau = 6.283185307179586;
    var y = x % tau;
    if (y > 3.141592653589793) {
        y -= tau;
    } else if (y <= -3.141592653589793) {
        y += tau;
    }
    return y;
}

// atan2 with the CPU twin's value at the origin (undefined in SPIR-V).
fn atan2_or_zero(y: f32, x: f32) -> f32 {
    if (x != 0.0 || y != 0.0) {
        return atan2(y, x);
    }
    return 0.0;
}

// Advances one bank-to-turn UAV by dt; returns ‖a‖ of the air velocity. A command outside the
// finite range makes the state NaN (the CPU twin's rule).
fn integrate_bank(me: ptr<function, UavState>, bank: ptr<function, f32>, vcmd: vec3<f32>, before: vec3<f32>, now: vec3<f32>) -> f32 {
    let dt = params.dt;
    let air = v3((*me).vel) - before;
    let c = vcmd - before;
    if (!is_finite(c.x) || !is_finite(c.y) || !is_finite(c.z)) {
        let nan = bitcast<f32>(0x7fc00000u);
        (*me).vel = a3(vec3<f32>(nan));
        (*me).pos = a3(vec3<f32>(nan));
        return nan;
    }
    let speed = length(air);
    let h = sqrt(air.x * air.x + air.y * air.y);
    var psi = 0.0;
    if (h > 0.0) {
        psi = atan2(air.y, air.x);
    }
    let gamma0 = atan2_or_zero(air.z, h);
    // 1. Orders.
    let speed_c = clamp(length(c), params.v_min, params.v_max);
    let ch = sqrt(c.x * c.x + c.y * c.y);
    var psi_c = psi;
    if (ch > 0.0) {
        psi_c = atan2(c.y, c.x);
    }
    let gamma_c = clamp(atan2_or_zero(c.z, ch), -params.theta_max, params.theta_max);
    // 2. Airspeed.
    let v = clamp(
        speed + clamp((speed_c - speed) / params.tau, -params.a_t_max, params.a_t_max) * dt,
        params.v_min,
        params.v_max,
    );
    // 3. Flight path, its rate limited by the normal acceleration.
    let gamma_rate = params.a_n_max / max(speed, params.v_min);
    let gamma = clamp(
        gamma0 + clamp((gamma_c - gamma0) / params.tau, -gamma_rate, gamma_rate) * dt,
        -params.theta_max,
        params.theta_max,
    );
    // 4. Roll towards the bank that turns at the rate asked for.
    let rate = wrap_angle(psi_c - psi) / wparams.tau_heading;
    let bank_c = clamp(atan(v * rate / wparams.g), -wparams.bank_max, wparams.bank_max);
    let roll = clamp((bank_c - *bank) / wparams.tau_roll, -wparams.roll_rate_max, wparams.roll_rate_max);
    *bank = clamp(*bank + roll * dt, -wparams.bank_max, wparams.bank_max);
    // 5. Coordinated turn.
    let psi1 = psi + wparams.g / v * tan(*bank) * dt;
    // 6. Air velocity, then over the ground.
    let new_air = vec3<f32>(v * cos(gamma) * cos(psi1), v * cos(gamma) * sin(psi1), v * sin(gamma));
    let a = (new_air - air) * (1.0 / dt);
    let vel = new_air + now;
    (*me).vel = a3(vel);
    (*me).pos = a3(v3((*me).pos) + vel * dt);
    return length(a);
}
