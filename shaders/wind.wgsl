// Wind, twin of src/model/step/wind.rs (docs/model.md §12): the rollout's steady wind plus each
// UAV's Dryden gust, advanced exactly per step by the filter constants in `wparams` (u: φ and
// σ√(1 − φ²); v, w: Φ, the factor of Q_d and C, 14 words each), and stage 4 flying in the air
// mass. Draws: stream Wind, counter [k, s << 3 | d], s = 0 the formation's shared noise, s = i + 1
// UAV i's own, d = 0..2 three Box-Muller pairs. The stationary start is drawn on the host
// (WindState::new) and uploaded. With one shared field the kernels step one UAV's gust words a
// step (`formation_winds`) and the other UAVs' stay at the start (the host never reads them
// back).

alias Six = array<f32, 6>;

// The six standard normals of process s in step k.
fn wind_normals(key: vec2<u32>, k: u32, s: u32) -> Six {
    let a = normal_pair(threefry2x32_20(vec2<u32>(k, s << 3u), key));
    let b = normal_pair(threefry2x32_20(vec2<u32>(k, (s << 3u) | 1u), key));
    let c = normal_pair(threefry2x32_20(vec2<u32>(k, (s << 3u) | 2u), key));
    return Six(a.x, a.y, b.x, b.y, c.x, c.y);
}

// The formation's shared noise of step k (none when ρ = 0).
fn wind_shared(r: u32, k: u32) -> Six {
    if (!world_on(W_SHARED_GUSTS)) {
        return Six(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    }
    return wind_normals(env_key(r, 2u), k, 0u);
}

// √ρ z_shared + √(1 − ρ) z_own of process s in step k (a part of weight 0 is not drawn).
fn mixed(formation_noise: Six, r: u32, k: u32, s: u32) -> Six {
    if (!world_on(W_OWN_GUSTS)) {
        return formation_noise;
    }
    let own = wind_normals(env_key(r, 2u), k, s);
    if (!world_on(W_SHARED_GUSTS)) {
        return own;
    }
    let a = wparams.gust_mix[0];
    let b = wparams.gust_mix[1];
    return Six(
        a * formation_noise[0] + b * own[0],
        a * formation_noise[1] + b * own[1],
        a * formation_noise[2] + b * own[2],
        a * formation_noise[3] + b * own[3],
        a * formation_noise[4] + b * own[4],
        a * formation_noise[5] + b * own[5],
    );
}

// First word of UAV i's gust (u, v's two states, w's two) in its rollout's memory.
fn gust_word(i: u32) -> u32 {
    return wparams.vehicle_base + i * VEHICLE_WORDS;
}

// One transverse component's exact step x ← Φx + L_Q z, its two states at word w, its
// constants at gust_vw[t..t + 14].
fn advance_transverse(r: u32, w: u32, t: u32, z0: f32, z1: f32) {
    let x0 = mem_f32(r, w);
    let x1 = mem_f32(r, w + 1u);
    let m = wparams.gust_vw[t] * x0 + wparams.gust_vw[t + 1u] * x1 + wparams.gust_vw[t + 4u] * z0;
    let n = wparams.gust_vw[t + 2u] * x0 + wparams.gust_vw[t + 3u] * x1 + wparams.gust_vw[t + 6u] * z0
        + wparams.gust_vw[t + 7u] * z1;
    set_mem_f32(r, w, m);
    set_mem_f32(r, w + 1u, n);
}

// Advances UAV i's gust by step k's noise (WindState::advance).
fn advance_gust(r: u32, i: u32, k: u32, formation_noise: Six) {
    let z = mixed(formation_noise, r, k, i + 1u);
    let w = gust_word(i);
    set_mem_f32(r, w, wparams.gust_u[0] * mem_f32(r, w) + wparams.gust_u[1] * z[0]);
    advance_transverse(r, w + 1u, 0u, z[1], z[2]);
    advance_transverse(r, w + 3u, 14u, z[3], z[4]);
}

// The rollout's steady wind, ground frame, m/s.
fn rollout_steady_wind(r: u32) -> vec3<f32> {
    return vec3<f32>(
        bitcast<f32>(env_word(r, 6u)),
        bitcast<f32>(env_word(r, 7u)),
        bitcast<f32>(env_word(r, 8u)),
    );
}

fn gust_axis(a: u32) -> vec3<f32> {
    return vec3<f32>(wparams.gust_axes[3u * a], wparams.gust_axes[3u * a + 1u], wparams.gust_axes[3u * a + 2u]);
}

// The wind UAV i feels now: steady + its gust along, across and up.
fn wind_now(r: u32, i: u32) -> vec3<f32> {
    let steady = rollout_steady_wind(r);
    if (!world_on(W_GUSTS)) {
        return steady;
    }
    let w = gust_word(i);
    let u = mem_f32(r, w);
    let v = wparams.gust_vw[12] * mem_f32(r, w + 1u) + wparams.gust_vw[13] * mem_f32(r, w + 2u);
    let up = wparams.gust_vw[26] * mem_f32(r, w + 3u) + wparams.gust_vw[27] * mem_f32(r, w + 4u);
    return steady + u * gust_axis(0u) + v * gust_axis(1u) + up * gust_axis(2u);
}

// The wind a UAV feels before and after a step, ground frame, m/s.
struct Winds {
    before: vec3<f32>,
    now: vec3<f32>,
}

// UAV i's wind before and after step k, its gust advanced by step k's noise.
fn wind_step(r: u32, i: u32, k: u32, formation_noise: Six) -> Winds {
    let before = wind_now(r, i);
    if (!world_on(W_GUSTS)) {
        return Winds(before, before);
    }
    advance_gust(r, i, k, formation_noise);
    return Winds(before, wind_now(r, i));
}

// Whether every UAV feels the same wind: a steady wind, or one shared gust field (no UAV draws
// its own noise, and every UAV's filters start from the same state, WindState::new), so that
// one UAV's gust step is every UAV's (WindState::advance steps the first UAV's and copies it).
fn wind_uniform() -> bool {
    return world_on(W_WIND) && !world_on(W_OWN_GUSTS);
}

// Step k's wind of the formation, stepped once by UAV i's gust words, when it is uniform;
// zero otherwise (and in still air).
fn formation_winds(r: u32, i: u32, k: u32, formation_noise: Six) -> Winds {
    if (!wind_uniform()) {
        return Winds(vec3<f32>(0.0), vec3<f32>(0.0));
    }
    return wind_step(r, i, k, formation_noise);
}

// UAV i's wind in step k: the formation's when it is uniform, else its own gust's step.
fn uav_winds(formation: Winds, r: u32, i: u32, k: u32, formation_noise: Six) -> Winds {
    if (!world_on(W_WIND) || wind_uniform()) {
        return formation;
    }
    return wind_step(r, i, k, formation_noise);
}

// Stage 4 in wind: the limits act on the air velocity v − w_before (the command becomes
// v_cmd − w_before); the ground velocity is the new air velocity plus the wind now. Returns ‖a‖.
fn integrate_in_wind(me: ptr<function, UavState>, vcmd: vec3<f32>, before: vec3<f32>, now: vec3<f32>) -> f32 {
    var air = UavState((*me).pos, a3(v3((*me).vel) - before));
    let a = integrate(&air, vcmd - before);
    let v = v3(air.vel) + now;
    (*me).vel = a3(v);
    (*me).pos = a3(v3((*me).pos) + v * params.dt);
    return a;
}
