// Bindings of the fused step kernel (shaders/step.wgsl); the runner in src/run/gpu/ creates them
// in this order. Arrays are indexed rollout-major, UAV i of rollout r at [r * n + i], except the
// per-rollout kernel's `states`, `terms` and `uacc`, which are UAV-major, and its `scratch`,
// word-major (`slot` and `word` in shared/private_state.wgsl; shared/workgroup_state.wgsl's are
// rollout-major).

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
// UAV's ‖a‖ of the last step (as f32 bits), then the per-rollout kernel's sweep order: n UAVs,
// then their n keys (shared/pair_sweep_rollout.wgsl; the per-UAV kernel leaves them alone).
@group(0) @binding(9) var<storage, read_write> scratch: array<u32>;

// The formation's sizes as pipeline-overridable constants: a run compiles the kernels with its
// point's UAV and obstacle counts, so that loops over UAVs and obstacles have constant bounds (a
// driver may unroll them and keep private arrays in registers). The defaults read `dispatch`:
// the generic kernel, for any size.
override SPEC_N: u32 = 0u;
override SPEC_M: u32 = 0xffffffffu;
// The run's world (docs/model.md §11-13): 0 none, else W_ACTIVE | its W_* flags (layout.rs
// WorldParams::spec); SPEC_WORLD_GENERIC (the generic kernel) reads `dispatch.switches` and
// `wparams.flags`. A kernel compiled for a world has none of the code of the parts it does not
// use (on lavapipe the paper's kernel with the world's branches left in ran at half its speed).
override SPEC_WORLD: u32 = 0xffffffffu;

fn uav_count() -> u32 {
    if (SPEC_N != 0u) {
        return SPEC_N;
    }
    return dispatch.n;
}

fn obstacle_count() -> u32 {
    if (SPEC_M != 0xffffffffu) {
        return SPEC_M;
    }
    return dispatch.m;
}

// Word w of the graph: from `SPEC_GRAPH` when the kernel was compiled for this formation's edge
// list (the per-rollout kernel up to LOCAL_UAVS UAVs: then, with the loops over UAVs and edges
// of constant bounds, every neighbour index is a constant a driver can fold once it unrolls them,
// and the private state stays in registers), else from the `graph` buffer. SPEC_GRAPH_WORDS and
// SPEC_GRAPH come from src/run/gpu/layout.rs (graph_constants); 0 words means the buffer.
fn graph_word(w: u32) -> u32 {
    if (SPEC_GRAPH_WORDS != 0u) {
        return SPEC_GRAPH[w];
    }
    return graph[w];
}

fn row_begin(i: u32) -> u32 {
    return graph_word(i);
}

fn row_end(i: u32) -> u32 {
    return graph_word(i + 1u);
}

fn edge_src(e: u32) -> u32 {
    return graph_word(uav_count() + 1u + e);
}

fn scratch_stride() -> u32 {
    let n = uav_count();
    return n * (n - 1u) / 2u + n * obstacle_count() + 3u * n;
}

// Trace samples of rollouts 0..dispatch.traced taken during this dispatch: for sample number
// q = step / trace_every, slot q − trace_slot0, rollout r, the words
// [((slot * traced) + r) * (6n + 1) ..]: each UAV's pos and vel, then the formation error.
@group(0) @binding(10) var<storage, read_write> trace: array<f32>;

// What the host reads after every dispatch, instead of the accumulators: [0] counts the
// invocations that reached the end of the dispatch (every step taken, or stopped as
// non-finite) with their loops intact, one a rollout in the per-rollout kernel, every one of
// a rollout's workgroup in the per-UAV kernel; [1] is the number of laps of the check below (the
// host writes it: a value no compiler can fold). An adapter that ends an invocation's loops
// early leaves the count short, and the host fails loudly.
@group(0) @binding(11) var<storage, read_write> progress: array<atomic<u32>, 2>;

// llvmpipe ends every loop of an invocation once it has run 65535 iterations in all, silently,
// and the code after the loops still runs: the dispatch "ends" with a sample's pairs half
// compared. So the count is taken only if a loop of progress[1] (2) laps still runs them all:
// past that limit it runs one (docs/gpu.md, "Failure and fallback").
fn finished_dispatch() {
    let want = atomicLoad(&progress[1]);
    var laps = 0u;
    for (var c = 0u; c < want; c++) {
        laps++;
    }
    if (laps == want) {
        atomicAdd(&progress[0], 1u);
    }
}

// First word of rollout r's sample at step k (a multiple of trace_every) in `trace`.
fn trace_base(r: u32, k: u32) -> u32 {
    let slot = k / dispatch.trace_every - dispatch.trace_slot0;
    return (slot * dispatch.traced + r) * (6u * uav_count() + 1u);
}

// UAV i's position and velocity in the sample that starts at trace[w].
fn record_uav(w: u32, i: u32, s: UavState) {
    for (var c = 0u; c < 3u; c++) {
        trace[w + 6u * i + c] = s.pos[c];
        trace[w + 6u * i + 3u + c] = s.vel[c];
    }
}

// The world of docs/model.md §11-13 (all unused without one, `SW_WORLD` off): its constants, each
// rollout's draws (`world_env`, rollout-major: the Delay, Navigation and Wind keys, the steady
// wind, each edge's fixed delay) and its memory (`world_mem`: history, held messages, gusts and
// bank angles; where word w of rollout r sits is `world_word` of the layout). layout.rs
// WorldParams gives the words. The kernels read the constants from `wparams`, a private copy
// taken once a dispatch (world.wgsl `load_world_params`): the steps then read registers, not
// the storage buffer (the compiler cannot hoist those loads past the stores to `world_mem`).
@group(0) @binding(12) var<storage, read> world_params: WorldParams;
var<private> wparams: WorldParams;
@group(0) @binding(13) var<storage, read> world_env: array<u32>;
@group(0) @binding(14) var<storage, read_write> world_mem: array<u32>;

fn env_word(r: u32, w: u32) -> u32 {
    return world_env[r * wparams.env_stride + w];
}

fn env_key(r: u32, which: u32) -> vec2<u32> {
    return vec2<u32>(env_word(r, 2u * which), env_word(r, 2u * which + 1u));
}
