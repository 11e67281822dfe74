// Stage 0 with memory, twin of src/model/step/world.rs (docs/model.md §11): delayed, held and
// dead-reckoned messages from the rollout's history, and the UAV's own-state estimate. Only
// with a world (`SW_WORLD`); `wparams.flags` (W_*) says which parts. The history keeps the last
// H states of every UAV in `world_mem` (slot q mod H: the states after step q; slot H: the
// start, for q < 0, flown back at its initial velocity).

fn has_world() -> bool {
    if (SPEC_WORLD != SPEC_WORLD_GENERIC) {
        return (SPEC_WORLD & W_ACTIVE) != 0u;
    }
    return (dispatch.switches & SW_WORLD) != 0u;
}

// Copies the world's constants into the private `wparams` once a dispatch, before any read, when
// the kernel flies a world.
fn load_world_params() {
    if (has_world()) {
        wparams = world_params;
    }
}

fn world_on(bit: u32) -> bool {
    if (SPEC_WORLD != SPEC_WORLD_GENERIC) {
        return (SPEC_WORLD & bit) != 0u;
    }
    return (wparams.flags & bit) != 0u;
}

fn mem_f32(r: u32, w: u32) -> f32 {
    return bitcast<f32>(world_mem[world_word(r, w)]);
}

fn set_mem_f32(r: u32, w: u32, x: f32) {
    world_mem[world_word(r, w)] = bitcast<u32>(x);
}

// The state whose six words start at word w of rollout r's memory (written out: no loop, so
// no driver loop budget).
fn mem_state(r: u32, w: u32) -> UavState {
    return UavState(
        array<f32, 3>(mem_f32(r, w), mem_f32(r, w + 1u), mem_f32(r, w + 2u)),
        array<f32, 3>(mem_f32(r, w + 3u), mem_f32(r, w + 4u), mem_f32(r, w + 5u)),
    );
}

fn set_mem_state(r: u32, w: u32, s: UavState) {
    set_mem_f32(r, w, s.pos[0]);
    set_mem_f32(r, w + 1u, s.pos[1]);
    set_mem_f32(r, w + 2u, s.pos[2]);
    set_mem_f32(r, w + 3u, s.vel[0]);
    set_mem_f32(r, w + 4u, s.vel[1]);
    set_mem_f32(r, w + 5u, s.vel[2]);
}

// Records UAV i's state after step k (WorldState::push), when a history is kept.
fn push(r: u32, k: u32, i: u32, s: UavState) {
    if (world_on(W_HISTORY)) {
        set_mem_state(r, ((k % wparams.hist_len) * uav_count() + i) * 6u, s);
    }
}

// 0..span from the top 24 bits of a word: ((w >> 8) · span) >> 24 in 32-bit pieces (exact for
// span < 2^20; world.rs pick does it in 64 bits).
fn pick(word: u32, span: u32) -> u32 {
    let a = word >> 8u;
    return ((a >> 12u) * span + (((a & 0xfffu) * span) >> 12u)) >> 12u;
}

// UAV j's state after step q, seen in a step whose previous state is `now` (the current state
// when q = now; the start flown back when q < 0).
fn sent_state(base: u32, r: u32, q: i32, now: i32, j: u32) -> UavState {
    if (q == now) {
        return state(base, j);
    }
    if (q < 0) {
        let s = mem_state(r, (wparams.hist_len * uav_count() + j) * 6u);
        let back = f32(q) * params.dt;
        return UavState(a3(v3(s.pos) + back * v3(s.vel)), s.vel);
    }
    return mem_state(r, ((u32(q) % wparams.hist_len) * uav_count() + j) * 6u);
}

// What UAV i receives from j over edge e in step `step` (WorldState::message): the state sent
// d steps before the previous one (d the edge's delay, plus jitter), through the link model,
// held and dead-reckoned as the flags say.
fn world_message(base: u32, r: u32, key: vec2<u32>, e: u32, j: u32, step: u32) -> Received {
    let now = i32(step) - 1;
    var d = wparams.delay;
    if (world_on(W_EDGE_DELAYS)) {
        d = env_word(r, WORLD_ENV_HEAD + e);
    }
    if (wparams.jitter > 0u) {
        d += pick(threefry2x32_20(vec2<u32>(step, e), env_key(r, 0u)).x, wparams.jitter + 1u);
    }
    let sent = now - i32(d);
    var got = receive(key, e, step, sent_state(base, r, sent, now, j));
    var used = sent;
    if (world_on(W_HOLD)) {
        // The receiver keeps the newest-stamped message it has had.
        let h = wparams.held_base + e * HELD_WORDS;
        let held = world_mem[world_word(r, h + 7u)] != 0u;
        let held_sent = bitcast<i32>(world_mem[world_word(r, h + 6u)]);
        if (got.ok && (!held || sent >= held_sent)) {
            set_mem_state(r, h, got.s);
            world_mem[world_word(r, h + 6u)] = bitcast<u32>(sent);
            world_mem[world_word(r, h + 7u)] = 1u;
        } else if (held) {
            got = Received(true, mem_state(r, h));
            used = held_sent;
        } else {
            return got;
        }
    } else if (!got.ok) {
        return got;
    }
    var s = got.s;
    if (world_on(W_EXTRAPOLATE)) {
        let age = f32(now - used) * params.dt;
        s.pos = a3(v3(s.pos) + age * v3(s.vel));
    }
    return Received(true, s);
}

// UAV i's own state as its controller believes it in step `step`: the truth plus its navigation
// error (stream Navigation, counter [step, i << 2 | d], three Box-Muller pairs).
fn own_estimate(r: u32, step: u32, i: u32, me: UavState) -> UavState {
    if (!world_on(W_OWN)) {
        return me;
    }
    let key = env_key(r, 1u);
    let a = normal_pair(threefry2x32_20(vec2<u32>(step, i << 2u), key));
    let b = normal_pair(threefry2x32_20(vec2<u32>(step, (i << 2u) | 1u), key));
    let c = normal_pair(threefry2x32_20(vec2<u32>(step, (i << 2u) | 2u), key));
    return perturbed(me, wparams.own_pos_sigma, wparams.own_vel_sigma, a, b, c);
}

// Stage 4 in the world: the vehicle flies the winds UAV i feels before and after the step
// (wind.wgsl `uav_winds`: its gust advanced by step k's noise; zero in still air), bank-to-turn,
// kinematic in wind, or the plain stage 4.
fn integrate_world(r: u32, i: u32, me: ptr<function, UavState>, vcmd: vec3<f32>, winds: Winds) -> f32 {
    if (world_on(W_BANK)) {
        let w = wparams.vehicle_base + i * VEHICLE_WORDS + 5u;
        var bank = mem_f32(r, w);
        let a = integrate_bank(me, &bank, vcmd, winds.before, winds.now);
        set_mem_f32(r, w, bank);
        return a;
    }
    if (world_on(W_WIND)) {
        return integrate_in_wind(me, vcmd, winds.before, winds.now);
    }
    return integrate(me, vcmd);
}
