// Where the per-UAV kernel (step_workgroup.wgsl) keeps a rollout's state: one workgroup owns one
// rollout, so up to SHARED_UAVS UAVs the state lives in workgroup memory for the whole dispatch
// (loaded at the start, stored at the end), read by every invocation of the workgroup; larger
// formations read and write `states` directly. `uav_count()` is uniform, so the choice never
// diverges. SHARED_UAVS × 24 bytes (6 KiB) plus the kernel's reduction array stay well inside
// the 16 KiB of workgroup memory every WebGPU adapter offers.

// WG_SIZE is the invocations per workgroup (`@workgroup_size` of step_workgroup.wgsl); invocation
// l owns UAVs l, l + WG_SIZE, l + 2·WG_SIZE, …, at most UAVS_PER_INVOCATION of them. These and
// SHARED_UAVS come from src/run/gpu/layout.rs (wgsl_constants).
var<workgroup> shared_states: array<UavState, SHARED_UAVS>;

fn uses_shared() -> bool {
    return uav_count() <= SHARED_UAVS;
}

// Where UAV i of the rollout whose first UAV is at `base` sits in `states` and `uacc`: this
// kernel keeps them rollout-major (its invocations are the rollout's UAVs).
fn slot(base: u32, i: u32) -> u32 {
    return base + i;
}

// Where word w of rollout r's scratch (bindings.wgsl) sits: rollout-major too.
fn word(r: u32, w: u32) -> u32 {
    return r * scratch_stride() + w;
}

// UAV i of the workgroup's rollout, whose first UAV is states[base].
fn state(base: u32, i: u32) -> UavState {
    if (uses_shared()) {
        return shared_states[i];
    }
    return states[base + i];
}

fn set_state(base: u32, i: u32, s: UavState) {
    if (uses_shared()) {
        shared_states[i] = s;
    } else {
        states[base + i] = s;
    }
}

// Event-flag slot s of rollout r (metrics.wgsl `event`): one scratch word a slot.
fn flags(r: u32, s: u32) -> u32 {
    return scratch[word(r, s)];
}

fn set_flags(r: u32, s: u32, v: u32) {
    scratch[word(r, s)] = v;
}

fn uav_acc(base: u32, i: u32) -> UavAcc {
    return uacc[slot(base, i)];
}

fn set_uav_acc(base: u32, i: u32, a: UavAcc) {
    uacc[slot(base, i)] = a;
}

fn rollout_acc(r: u32) -> RolloutAcc {
    return racc[r];
}

fn set_rollout_acc(r: u32, a: RolloutAcc) {
    racc[r] = a;
}

// UAV i's ‖a‖ over the step just taken, after the rollout's event flags in scratch.
fn accel(r: u32, i: u32) -> f32 {
    let n = uav_count();
    return bitcast<f32>(scratch[word(r, n * (n - 1u) / 2u + n * obstacle_count() + i)]);
}

fn set_accel(r: u32, i: u32, a: f32) {
    let n = uav_count();
    scratch[word(r, n * (n - 1u) / 2u + n * obstacle_count() + i)] = bitcast<u32>(a);
}

// Where word w of rollout r's world memory (bindings.wgsl) sits: rollout-major.
fn world_word(r: u32, w: u32) -> u32 {
    return r * wparams.mem_stride + w;
}
