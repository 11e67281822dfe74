// Where the per-rollout kernel (step.wgsl) keeps a rollout's state and terms.
//
// A rollout of up to LOCAL_UAVS UAVs keeps its state and terms in invocation-private arrays
// for the whole dispatch (loaded at the start, stored at the end): the stages then read
// registers or the invocation's stack, not the storage buffers. Larger formations read and
// write `states` and `terms` directly. `uav_count()` is uniform, so the choice never diverges.
// LOCAL_UAVS comes from src/run/gpu/layout.rs (wgsl_constants).
var<private> local_states: array<UavState, LOCAL_UAVS>;
var<private> local_terms: array<Terms, LOCAL_UAVS>;

fn uses_local() -> bool {
    return uav_count() <= LOCAL_UAVS;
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
