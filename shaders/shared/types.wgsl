// Layouts shared with Rust. Kept in sync with src/model/step/mod.rs and src/run/gpu/layout.rs; a test
// compares every struct's size and field offsets with naga's layout of these declarations.

struct UavState {
    pos: array<f32, 3>,
    vel: array<f32, 3>,
}

struct EdgeParams {
    weight: f32,
    k: f32,
    rel_offset: array<f32, 3>,
}

struct Obstacle {
    center: array<f32, 3>,
    radius: f32,
    vel: array<f32, 3>,
}

struct Terms {
    vt: array<f32, 3>,
    p: array<f32, 3>,
    af: array<f32, 3>,
}

struct Params {
    dt: f32,
    d_min: f32,
    r1: f32,
    r2: f32,
    d_max: f32,
    b_over_c: f32,
    c: f32,
    od_min: f32,
    od_max: f32,
    ob_over_c: f32,
    oc: f32,
    gamma: f32,
    tau: f32,
    v_sat: f32,
    v_min: f32,
    v_max: f32,
    theta_max: f32,
    a_t_max: f32,
    a_n_max: f32,
    collision_distance: f32,
    link_pos_sigma: f32,
    link_vel_sigma: f32,
}

// What one dispatch does (GPU only): which rollouts, which steps, which switches.
struct Dispatch {
    n: u32,
    m: u32,
    rollouts: u32,
    step0: u32,
    steps: u32,
    switches: u32,
    final_from_step: u32,
    settle_from_step: u32,
    traced: u32,
    trace_every: u32,
    trace_slot0: u32,
    rollout0: u32,
    link_key0: u32,
    link_key1: u32,
    loss_threshold: u32,
    collision_sq: f32,
    d_min_sq: f32,
    r1_sq: f32,
    sweep_dir: u32,
    sweep_norm: f32,
}

// The world's constants and memory layout (GPU only; src/run/gpu/layout.rs WorldParams).
struct WorldParams {
    flags: u32,
    delay: u32,
    jitter: u32,
    hist_len: u32,
    edges: u32,
    env_stride: u32,
    mem_stride: u32,
    held_base: u32,
    vehicle_base: u32,
    own_pos_sigma: f32,
    own_vel_sigma: f32,
    g: f32,
    bank_max: f32,
    roll_rate_max: f32,
    tau_roll: f32,
    tau_heading: f32,
    gust_u: array<f32, 2>,
    gust_vw: array<f32, 28>,
    gust_mix: array<f32, 2>,
    gust_axes: array<f32, 9>,
}

// Per-rollout accumulators (the GPU form of step::metrics::RolloutAcc).
struct RolloutAcc {
    min_separation: f32,
    min_clearance: f32,
    fe_sq_sum: f32,
    fe_final_sum: f32,
    fe_max: f32,
    fe_last: f32,
    collisions: u32,
    safety_violations: u32,
    obstacle_hits: u32,
    obstacle_violations: u32,
    last_close_step: u32,
    last_step: u32,
    fe_samples: u32,
    fe_final_samples: u32,
    status: u32,
    completed: u32,
}

struct UavAcc {
    min_separation: f32,
    effort: f32,
    max_speed_deviation: f32,
}

// The switch bits (SW_*), NO_STEP and STATUS_NONFINITE come from src/run/gpu/layout.rs, which
// prepends them to every kernel (wgsl_constants).

fn v3(a: array<f32, 3>) -> vec3<f32> {
    return vec3<f32>(a[0], a[1], a[2]);
}

fn a3(v: vec3<f32>) -> array<f32, 3> {
    return array<f32, 3>(v.x, v.y, v.z);
}

// Finite test on the bits: compilers may assume no NaN/Inf in float comparisons.
fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}
