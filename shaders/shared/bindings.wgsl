// Bindings of the fused step kernel (shaders/step.wgsl); the runner in src/gpu/ creates them
// in this order. Arrays are indexed rollout-major: UAV i of rollout r is [r * n + i].

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<uniform> dispatch: Dispatch;
// Graph in CSR form by receiver: row_start (n + 1 entries) then the sender of every edge.
@group(0) @binding(2) var<storage, read> graph: array<u32>;
@group(0) @binding(3) var<storage, read> edges: array<EdgeParams>;
// Obstacles per rollout: rollout r's m obstacles at [r * m ..] (randomized per rollout).
@group(0) @binding(4) var<storage, read> obstacles: array<Obstacle>;
@group(0) @binding(5) var<storage, read_write> states: array<UavState>;
@group(0) @binding(6) var<storage, read_write> terms: array<Terms>;
@group(0) @binding(7) var<storage, read_write> racc: array<RolloutAcc>;
@group(0) @binding(8) var<storage, read_write> uacc: array<UavAcc>;
// Per rollout: one event-flag word per unordered pair, then one per (UAV, obstacle), then each
// UAV's ‖a‖ of the last step (as f32 bits).
@group(0) @binding(9) var<storage, read_write> scratch: array<u32>;

// A rollout of up to LOCAL_UAVS UAVs keeps its state and terms in invocation-private arrays
// for the whole dispatch (loaded at the start, stored at the end): the stages then read
// registers or the invocation's stack, not the storage buffers. Larger formations read and
// write `states` and `terms` directly. `dispatch.n` is uniform, so the choice never diverges.
const LOCAL_UAVS: u32 = 16u;
var<private> local_states: array<UavState, LOCAL_UAVS>;
var<private> local_terms: array<Terms, LOCAL_UAVS>;

fn uses_local() -> bool {
    return dispatch.n <= LOCAL_UAVS;
}

// UAV i of the invocation's rollout, whose first UAV is states[base].
fn state(base: u32, i: u32) -> UavState {
    if (uses_local()) {
        return local_states[i];
    }
    return states[base + i];
}

fn set_state(base: u32, i: u32, s: UavState) {
    if (uses_local()) {
        local_states[i] = s;
    } else {
        states[base + i] = s;
    }
}

fn term(base: u32, i: u32) -> Terms {
    if (uses_local()) {
        return local_terms[i];
    }
    return terms[base + i];
}

fn set_term(base: u32, i: u32, t: Terms) {
    if (uses_local()) {
        local_terms[i] = t;
    } else {
        terms[base + i] = t;
    }
}

fn row_begin(i: u32) -> u32 {
    return graph[i];
}

fn row_end(i: u32) -> u32 {
    return graph[i + 1u];
}

fn edge_src(e: u32) -> u32 {
    return graph[dispatch.n + 1u + e];
}

fn scratch_stride() -> u32 {
    let n = dispatch.n;
    return n * (n - 1u) / 2u + n * dispatch.m + n;
}

// Trace samples of rollouts 0..dispatch.traced taken during this dispatch: for sample number
// q = step / trace_every, slot q − trace_slot0, rollout r, the words
// [((slot * traced) + r) * (6n + 1) ..]: each UAV's pos and vel, then the formation error.
@group(0) @binding(10) var<storage, read_write> trace: array<f32>;
