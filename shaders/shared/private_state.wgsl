// Where the per-rollout kernel (step.wgsl) keeps a rollout's state and terms.
//
// A rollout of up to LOCAL_UAVS UAVs keeps its state and terms in invocation-private arrays
// for the whole dispatch (loaded at the start, stored at the end): the stages then read
// registers or the invocation's stack, not the storage buffers. Larger formations read and
// write `states` and `terms` directly. `uav_count()` is uniform, so the choice never diverges.
// LOCAL_UAVS comes from src/run/gpu/layout.rs (wgsl_constants).
var<private> local_states: array<UavState, LOCAL_UAVS>;
var<private> local_terms: array<Terms, LOCAL_UAVS>;
// The metric accumulators too, and each UAV's ‖a‖ of the step (read by the same step's sample).
var<private> local_uacc: array<UavAcc, LOCAL_UAVS>;
var<private> local_racc: RolloutAcc;
var<private> local_accel: array<f32, LOCAL_UAVS>;
// The event flags, FLAG_BITS bits a slot (pairs, then (UAV, obstacle)), packed 32 / FLAG_BITS
// slots a word, while the slots fit (`uses_local_flags`); the scratch buffer keeps one word a
// slot between dispatches. LOCAL_FLAG_WORDS comes from src/run/gpu/layout.rs.
const FLAG_BITS: u32 = 4u;
var<private> local_flags: array<u32, LOCAL_FLAG_WORDS>;

fn uses_local() -> bool {
    return uav_count() <= LOCAL_UAVS;
}

fn flag_slots() -> u32 {
    let n = uav_count();
    return n * (n - 1u) / 2u + n * obstacle_count();
}

fn uses_local_flags() -> bool {
    return uses_local() && flag_slots() <= LOCAL_FLAG_WORDS * (32u / FLAG_BITS);
}

// Loads the rollout's state, accumulators and flags into the private arrays, once a dispatch.
fn load_local(r: u32) {
    if (!uses_local()) {
        return;
    }
    let base = r * uav_count();
    for (var i = 0u; i < uav_count(); i++) {
        local_states[i] = states[slot(base, i)];
        local_uacc[i] = uacc[slot(base, i)];
    }
    local_racc = racc[r];
    if (uses_local_flags()) {
        for (var w = 0u; w < LOCAL_FLAG_WORDS; w++) {
            local_flags[w] = 0u;
        }
        for (var s = 0u; s < flag_slots(); s++) {
            let per = 32u / FLAG_BITS;
            local_flags[s / per] |= scratch[word(r, s)] << (FLAG_BITS * (s % per));
        }
    }
}

// Writes them back, once a dispatch (and when the rollout stops as non-finite).
fn store_local(r: u32) {
    if (!uses_local()) {
        return;
    }
    let base = r * uav_count();
    for (var i = 0u; i < uav_count(); i++) {
        states[slot(base, i)] = local_states[i];
        uacc[slot(base, i)] = local_uacc[i];
    }
    racc[r] = local_racc;
    if (uses_local_flags()) {
        for (var s = 0u; s < flag_slots(); s++) {
            let per = 32u / FLAG_BITS;
            scratch[word(r, s)] = (local_flags[s / per] >> (FLAG_BITS * (s % per))) & ((1u << FLAG_BITS) - 1u);
        }
    }
}

// Event-flag slot s of rollout r (metrics.wgsl `event`).
fn flags(r: u32, s: u32) -> u32 {
    if (uses_local_flags()) {
        let per = 32u / FLAG_BITS;
        return (local_flags[s / per] >> (FLAG_BITS * (s % per))) & ((1u << FLAG_BITS) - 1u);
    }
    return scratch[word(r, s)];
}

fn set_flags(r: u32, s: u32, v: u32) {
    if (uses_local_flags()) {
        let per = 32u / FLAG_BITS;
        let shift = FLAG_BITS * (s % per);
        let mask = ((1u << FLAG_BITS) - 1u) << shift;
        local_flags[s / per] = (local_flags[s / per] & ~mask) | (v << shift);
    } else {
        scratch[word(r, s)] = v;
    }
}

fn uav_acc(base: u32, i: u32) -> UavAcc {
    if (uses_local()) {
        return local_uacc[i];
    }
    return uacc[slot(base, i)];
}

fn set_uav_acc(base: u32, i: u32, a: UavAcc) {
    if (uses_local()) {
        local_uacc[i] = a;
    } else {
        uacc[slot(base, i)] = a;
    }
}

fn rollout_acc(r: u32) -> RolloutAcc {
    if (uses_local()) {
        return local_racc;
    }
    return racc[r];
}

fn set_rollout_acc(r: u32, a: RolloutAcc) {
    if (uses_local()) {
        local_racc = a;
    } else {
        racc[r] = a;
    }
}

// UAV i's ‖a‖ over the step just taken (the sample's effort term).
fn accel(r: u32, i: u32) -> f32 {
    if (uses_local()) {
        return local_accel[i];
    }
    return bitcast<f32>(scratch[word(r, flag_slots() + i)]);
}

fn set_accel(r: u32, i: u32, a: f32) {
    if (uses_local()) {
        local_accel[i] = a;
    } else {
        scratch[word(r, flag_slots() + i)] = bitcast<u32>(a);
    }
}

// `states`, `terms` and `uacc` of this kernel are UAV-major: UAV i of rollout r at [i * rollouts + r], so
// neighbouring invocations (rollouts) touch neighbouring elements (the host transposes the
// states it uploads and reads back). `base` is the rollout's r * n, as the shared stages pass it.
fn slot(base: u32, i: u32) -> u32 {
    return i * dispatch.rollouts + base / uav_count();
}

// Where word w of rollout r's scratch (bindings.wgsl) sits: word-major, [w * rollouts + r].
fn word(r: u32, w: u32) -> u32 {
    return w * dispatch.rollouts + r;
}

// UAV i of the invocation's rollout, whose UAVs are states[slot(base, ·)].
fn state(base: u32, i: u32) -> UavState {
    if (uses_local()) {
        return local_states[i];
    }
    return states[slot(base, i)];
}

fn set_state(base: u32, i: u32, s: UavState) {
    if (uses_local()) {
        local_states[i] = s;
    } else {
        states[slot(base, i)] = s;
    }
}

fn term(base: u32, i: u32) -> Terms {
    if (uses_local()) {
        return local_terms[i];
    }
    return terms[slot(base, i)];
}

fn set_term(base: u32, i: u32, t: Terms) {
    if (uses_local()) {
        local_terms[i] = t;
    } else {
        terms[slot(base, i)] = t;
    }
}

// Where word w of rollout r's world memory (bindings.wgsl) sits: word-major, [w * rollouts + r].
fn world_word(r: u32, w: u32) -> u32 {
    return w * dispatch.rollouts + r;
}
