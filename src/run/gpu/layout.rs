//! GPU-only `#[repr(C)]` layouts, kept in sync with `shaders/shared/types.wgsl` (a test holds
//! their sizes and offsets, and those of the shared `step` layouts, against naga's).

use bytemuck::{Pod, Zeroable};

use crate::model::config::ActiveSet;
use crate::model::step::Switches;
use crate::model::step::metrics::RolloutAcc as CpuAcc;

/// Invocations per workgroup of the per-rollout kernel (`@workgroup_size` of `shaders/step.wgsl`;
/// 16 and 256 ran no faster on llvmpipe).
pub const ROLLOUT_WG_SIZE: u32 = 64;
/// Formations up to this many UAVs keep their state and terms in the per-rollout kernel's
/// private arrays (`shaders/shared/private_state.wgsl`); larger ones use the storage buffers.
pub const LOCAL_UAVS: u32 = 16;

/// Words of bit-packed event flags (4 bits a pair or (UAV, obstacle), 8 a word) the per-rollout
/// kernel keeps in private memory for a dispatch: 256 slots, a 16-UAV formation with up to 8
/// obstacles (shared/private_state.wgsl `uses_local_flags`); beyond, the flags stay in scratch.
pub const LOCAL_FLAG_WORDS: u32 = 32;
/// Invocations per workgroup of the per-UAV kernel (`shaders/step_workgroup.wgsl`) as the
/// shared constants give it to naga's validation; a run compiles the kernel at the size fitted
/// to its formation ([`wg_size_for`]). Invocation l owns UAVs l, l + WG_SIZE, …
pub const WG_SIZE: u32 = 64;
/// UAVs one invocation of the per-UAV kernel owns at most at [`WG_SIZE`] (its private arrays).
pub const UAVS_PER_INVOCATION: u32 = 16;
/// The workgroup sizes the per-UAV kernel is compiled at.
pub const WG_SIZES: [u32; 4] = [32, 64, 128, 256];

/// The per-UAV kernel's workgroup size for `n` UAVs: the smallest of [`WG_SIZES`] that gives every
/// UAV its own invocation, 256 above (so 20 UAVs leave 12 of 32 invocations idle, not 44 of 64).
pub fn wg_size_for(n: usize) -> u32 {
    WG_SIZES.into_iter().find(|&w| n <= w as usize).unwrap_or(256)
}

/// UAVs an invocation owns at most at workgroup size `wg`: one below 256 (the size is only
/// picked for n ≤ wg); at 256, enough for [`WORKGROUP_MAX_UAVS`]. Each is a private array entry
/// (`next` in step_workgroup.wgsl), so fewer keep a rollout's state in registers.
pub fn uavs_per_invocation(wg: u32) -> u32 {
    if wg < 256 {
        1
    } else {
        (WORKGROUP_MAX_UAVS as u32).div_ceil(wg)
    }
}
/// Formations up to this many UAVs keep their state in the per-UAV kernel's workgroup memory
/// (`shaders/shared/workgroup_state.wgsl`: 256 × 24 bytes, inside WebGPU's 16 KiB).
pub const SHARED_UAVS: u32 = 256;
/// The most UAVs the per-UAV kernel runs.
pub const WORKGROUP_MAX_UAVS: usize = (WG_SIZE * UAVS_PER_INVOCATION) as usize;

/// Formations above this many UAVs find their all-pairs metrics by the sweep, in both kernels
/// (`shaders/shared/pair_sweep.wgsl`: the UAVs in order along one direction each sample, each
/// UAV comparing only the UAVs within its reach along it) rather than by every pair; below, a
/// row of n distances costs less than the per-UAV kernel's sort barriers (docs/gpu.md). The
/// per-rollout kernel's sweep already wins at 33 on lavapipe (1.5×), and that kernel sweeps only
/// above its private arrays' 16 UAVs anyway.
pub const SWEEP_ABOVE_UAVS: usize = 32;
/// Steps below this bound keep the sweep's event flags exact: a pair's scratch word holds the
/// step it was last written at above its 4 flag bits (`pair_events` in pair_sweep.wgsl).
pub const SWEEP_MAX_STEPS: u64 = 1 << 28;

/// The directions the sweep may sort along: the axes, the face and the body diagonals (their
/// components 0 or ±1, so a UAV's coordinate along one is a sum of its own, with two roundings).
/// Along an axis alone, a wedge flying at 45° (an arm along x, one along y) puts a whole arm
/// within reach of each other: the diagonals take such shapes apart.
pub const SWEEP_DIRECTIONS: [[i32; 3]; 13] = [
    [1, 0, 0],
    [0, 1, 0],
    [0, 0, 1],
    [1, 1, 0],
    [1, -1, 0],
    [1, 0, 1],
    [1, 0, -1],
    [0, 1, 1],
    [0, 1, -1],
    [1, 1, 1],
    [1, 1, -1],
    [1, -1, 1],
    [1, -1, -1],
];

/// A sweep direction as `Dispatch::sweep_dir` holds it: 2 bits a component (0: 0, 1: +1, 2: −1).
pub fn sweep_direction_code(d: [i32; 3]) -> u32 {
    d.iter().enumerate().fold(0, |code, (c, &s)| {
        code | (match s.signum() {
            1 => 1,
            -1 => 2,
            _ => 0,
        } << (2 * c))
    })
}

/// Sort slots of the per-UAV kernel at workgroup size `wg`: the power of two at or above the
/// most UAVs that size runs ([`wg_size_for`]).
pub fn sweep_slots(wg: u32) -> u32 {
    if wg < 256 {
        wg
    } else {
        (WORKGROUP_MAX_UAVS as u32).next_power_of_two()
    }
}

/// Workgroup memory of the per-UAV kernel at workgroup size `wg` with `slots` sort slots, bytes:
/// the shared states, the metric parts, the sort's keys and UAV indices, three words.
pub fn workgroup_bytes(wg: u32, slots: u32) -> u64 {
    let state = 24 * u64::from(SHARED_UAVS);
    let parts = 36 * u64::from(wg);
    state + parts + 8 * u64::from(slots) + 12
}

/// Switch bits of `Dispatch::switches`.
pub const SW_IAPF: u32 = 1;
/// Auxiliary obstacle term.
pub const SW_AUX: u32 = 2;
/// NSB projection.
pub const SW_NSB: u32 = 4;
/// Active set `domain`.
pub const SW_SET_DOMAIN: u32 = 8;
/// Active set `all`.
pub const SW_SET_ALL: u32 = 16;
/// Link loss or measurement noise on (stage 0 draws).
pub const SW_LINK: u32 = 32;
/// The run has a world (docs/model.md §11-13): stage 0 reads messages through `world.wgsl`,
/// stage 4 flies the vehicle of `wind.wgsl` / `bank.wgsl`; [`WorldParams::flags`] says which
/// parts.
pub const SW_WORLD: u32 = 64;
/// Past states are kept (a delay): the per-UAV kernel orders their writes with `storageBarrier`.
pub const SW_HISTORY: u32 = 128;
/// The per-UAV kernel finds its all-pairs metrics by the sweep ([`SWEEP_ABOVE_UAVS`]).
pub const SW_SWEEP: u32 = 256;
/// `WorldParams::flags`: dead reckoning of received positions.
pub const W_EXTRAPOLATE: u32 = 1;
/// A lost message is replaced by the last one held.
pub const W_HOLD: u32 = 2;
/// Own-state estimation error.
pub const W_OWN: u32 = 4;
/// Wind (steady, maybe gusts).
pub const W_WIND: u32 = 8;
/// Dryden gusts.
pub const W_GUSTS: u32 = 16;
/// The bank-to-turn vehicle.
pub const W_BANK: u32 = 32;
/// Per-(rollout, edge) fixed delays, read from `world_env`.
pub const W_EDGE_DELAYS: u32 = 64;
/// Gusts have a shared part (ρ > 0).
pub const W_SHARED_GUSTS: u32 = 128;
/// Gusts have a per-UAV part (ρ < 1).
pub const W_OWN_GUSTS: u32 = 256;
/// A history of past states is kept (H > 1).
pub const W_HISTORY: u32 = 512;
/// In the `SPEC_WORLD` override constant: the run has a world (with these `W_*` bits).
pub const W_ACTIVE: u32 = 1 << 30;
/// `SPEC_WORLD` of the generic kernel: read `dispatch.switches` and `wparams.flags`.
pub const SPEC_WORLD_GENERIC: u32 = u32::MAX;
/// Words of a rollout's `world_env` before its edges' delays: the `Delay`, `Navigation` and
/// `Wind` keys, then the steady wind (f32 bits).
pub const WORLD_ENV_HEAD: u32 = 9;
/// Words of one held message in `world_mem`: the state as received, the step it carries
/// (i32 bits), whether one is held.
pub const HELD_WORDS: u32 = 8;
/// Words of one UAV's vehicle state in `world_mem`: its gust (u, v's two, w's two), its bank.
pub const VEHICLE_WORDS: u32 = 6;

/// `last_close_step` when no neighbour was ever within r1.
pub const NO_STEP: u32 = u32::MAX;
/// `status` of a rollout that went non-finite.
pub const STATUS_NONFINITE: u32 = 1;

/// Every constant the WGSL shares with the Rust side, as WGSL `const` lines. This is their one
/// source: [`super::step_source`] puts these lines before the shaders, which use the names and
/// define none of them (a test holds that).
pub fn wgsl_constants() -> String {
    wgsl_constants_for(WG_SIZE, UAVS_PER_INVOCATION, sweep_slots(WG_SIZE))
}

/// [`wgsl_constants`] with the per-UAV kernel's workgroup size `wg`, UAVs per invocation and sort
/// slots (1 where the adapter's workgroup memory cannot hold [`sweep_slots`]: no sweep).
pub fn wgsl_constants_for(wg: u32, per_invocation: u32, slots: u32) -> String {
    use crate::model::step::fuse::NSB_EPS;
    use crate::model::step::metrics::{BELOW_COLLISION, BELOW_SAFETY, INSIDE};
    let words: [(&str, u32); 36] = [
        ("ROLLOUT_WG_SIZE", ROLLOUT_WG_SIZE),
        ("LOCAL_UAVS", LOCAL_UAVS),
        ("LOCAL_FLAG_WORDS", LOCAL_FLAG_WORDS),
        ("WG_SIZE", wg),
        ("UAVS_PER_INVOCATION", per_invocation),
        ("SHARED_UAVS", SHARED_UAVS),
        ("SWEEP_SLOTS", slots),
        ("SW_IAPF", SW_IAPF),
        ("SW_AUX", SW_AUX),
        ("SW_NSB", SW_NSB),
        ("SW_SET_DOMAIN", SW_SET_DOMAIN),
        ("SW_SET_ALL", SW_SET_ALL),
        ("SW_LINK", SW_LINK),
        ("SW_WORLD", SW_WORLD),
        ("SW_HISTORY", SW_HISTORY),
        ("SW_SWEEP", SW_SWEEP),
        ("W_EXTRAPOLATE", W_EXTRAPOLATE),
        ("W_HOLD", W_HOLD),
        ("W_OWN", W_OWN),
        ("W_WIND", W_WIND),
        ("W_GUSTS", W_GUSTS),
        ("W_BANK", W_BANK),
        ("W_EDGE_DELAYS", W_EDGE_DELAYS),
        ("W_SHARED_GUSTS", W_SHARED_GUSTS),
        ("W_OWN_GUSTS", W_OWN_GUSTS),
        ("W_HISTORY", W_HISTORY),
        ("W_ACTIVE", W_ACTIVE),
        ("SPEC_WORLD_GENERIC", SPEC_WORLD_GENERIC),
        ("WORLD_ENV_HEAD", WORLD_ENV_HEAD),
        ("HELD_WORDS", HELD_WORDS),
        ("VEHICLE_WORDS", VEHICLE_WORDS),
        ("NO_STEP", NO_STEP),
        ("STATUS_NONFINITE", STATUS_NONFINITE),
        ("BELOW_COLLISION", u32::from(BELOW_COLLISION)),
        ("BELOW_SAFETY", u32::from(BELOW_SAFETY)),
        ("INSIDE", u32::from(INSIDE)),
    ];
    let floats: [(&str, f32); 1] = [("NSB_EPS", NSB_EPS as f32)];
    let mut s = String::from(
        "// Generated by src/run/gpu/layout.rs (wgsl_constants): the one source of these values.\n",
    );
    for (name, v) in words {
        s.push_str(&format!("const {name}: u32 = {v}u;\n"));
    }
    for (name, v) in floats {
        // `{:?}` prints the shortest text that reads back as the same f32.
        s.push_str(&format!("const {name}: f32 = {v:?};\n"));
    }
    s
}

/// Most graph words (n + 1 row starts and the edges' senders) a kernel takes as constants: a
/// formation of up to [`LOCAL_UAVS`] UAVs, all of them connected, has 17 + 240.
pub const MAX_GRAPH_CONSTANTS: usize = (LOCAL_UAVS * LOCAL_UAVS + 1) as usize;

/// The graph (CSR by receiver, as the `graph` binding holds it) as WGSL constants for a kernel
/// compiled for one formation, or none (`SPEC_GRAPH_WORDS` = 0: the kernel reads the binding).
///
/// A private array with an initializer that nothing writes: a driver may fold a read at a
/// constant index into the value, which after unrolling the loops over UAVs and edges (constant
/// bounds with `SPEC_N`) every read is. A `const` array would not do: naga spills a
/// runtime-indexed constant into a function-local copy at every use.
pub fn graph_constants(graph: Option<&[u32]>) -> String {
    match graph {
        Some(words) if !words.is_empty() => {
            assert!(
                words.len() <= MAX_GRAPH_CONSTANTS,
                "graph of {} words",
                words.len()
            );
            let list: Vec<String> = words.iter().map(|w| format!("{w}u")).collect();
            format!(
                "// Generated by src/run/gpu/layout.rs (graph_constants): this formation's graph.\n\
                 const SPEC_GRAPH_WORDS: u32 = {len}u;\n\
                 var<private> SPEC_GRAPH: array<u32, {len}> = array<u32, {len}>({list});\n",
                len = words.len(),
                list = list.join(", ")
            )
        }
        _ => "// Generated by src/run/gpu/layout.rs (graph_constants): the graph is read from its binding.\n\
              const SPEC_GRAPH_WORDS: u32 = 0u;\n\
              var<private> SPEC_GRAPH: array<u32, 1> = array<u32, 1>(0u);\n"
            .to_string(),
    }
}

/// What one dispatch does.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Dispatch {
    /// UAVs per rollout.
    pub n: u32,
    /// Obstacles.
    pub m: u32,
    /// Rollouts in this batch.
    pub rollouts: u32,
    /// First step taken by this dispatch (≥ 1).
    pub step0: u32,
    /// Steps taken by this dispatch.
    pub steps: u32,
    /// `SW_*` bits.
    pub switches: u32,
    /// Metric window: final formation error from this step.
    pub final_from_step: u32,
    /// Metric window: max formation error from this step.
    pub settle_from_step: u32,
    /// Rollouts 0..traced of the batch record trace samples.
    pub traced: u32,
    /// A sample every this many steps.
    pub trace_every: u32,
    /// Sample number (step / trace_every) stored in slot 0 of the trace buffer this dispatch.
    pub trace_slot0: u32,
    /// Rollout index of the batch's first invocation (for the per-rollout link key).
    pub rollout0: u32,
    /// The point's key of the link stream (`rng::stream_key(seed, point, Link)`).
    pub link_key0: u32,
    /// Second word of that key.
    pub link_key1: u32,
    /// Link-loss threshold on the 24-bit uniform (`step::link::loss_threshold`).
    pub loss_threshold: u32,
    /// The squares the metrics compare squared distances with, exactly as a correctly rounded
    /// √ would decide (`lanes::metrics::sq_below` / `sq_at_most` in f32): d < collision distance.
    pub collision_sq: f32,
    /// d < d_min.
    pub d_min_sq: f32,
    /// d ≤ r1 (recovery).
    pub r1_sq: f32,
    /// The direction the sweep sorts along (`SW_SWEEP`), one of [`SWEEP_DIRECTIONS`] as
    /// [`sweep_direction_code`] packs it: the one with the fewest UAVs within reach of each other
    /// along it in the batch's first rollout at its start (`runner::sweep_direction`). It decides
    /// what the sweep costs, never what it finds.
    pub sweep_dir: u32,
    /// Its length, √(non-zero components).
    pub sweep_norm: f32,
}

/// The world's constants (docs/model.md §11-13) and the layout of its per-rollout memory, the
/// GPU form of [`crate::model::step::world::World`] (a read-only storage binding: `wparams` in
/// shared/bindings.wgsl). All zero without a world.
///
/// A rollout's `world_env` (read-only, [`WorldParams::env_stride`] words): the three keys, the
/// steady wind, then each edge's fixed delay when they are drawn. Its `world_mem` (read-write,
/// [`WorldParams::mem_stride`] words): the history, (H + 1)·n states of 6 words (slot q mod H
/// holds the states after step q, slot H the start; none when H = 1), then one held message per
/// edge ([`HELD_WORDS`], with `hold`), then per UAV its gust and bank ([`VEHICLE_WORDS`], with
/// wind or the bank-to-turn vehicle).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct WorldParams {
    /// `W_*` bits.
    pub flags: u32,
    /// Base delay of every edge, steps.
    pub delay: u32,
    /// Jitter: up to this many further steps.
    pub jitter: u32,
    /// H, the states kept per UAV.
    pub hist_len: u32,
    /// Edges of the graph.
    pub edges: u32,
    /// Words of a rollout's `world_env`.
    pub env_stride: u32,
    /// Words of a rollout's `world_mem`.
    pub mem_stride: u32,
    /// First word of the held messages in `world_mem`.
    pub held_base: u32,
    /// First word of the vehicle states in `world_mem`.
    pub vehicle_base: u32,
    /// σ of the own position estimate, m.
    pub own_pos_sigma: f32,
    /// σ of the own velocity estimate, m/s.
    pub own_vel_sigma: f32,
    /// g, m/s² (bank-to-turn).
    pub g: f32,
    /// φ_max, rad.
    pub bank_max: f32,
    /// p_max, rad/s.
    pub roll_rate_max: f32,
    /// τ_φ, s.
    pub tau_roll: f32,
    /// τ_ψ, s.
    pub tau_heading: f32,
    /// The u gust's φ and σ√(1 − φ²).
    pub gust_u: [f32; 2],
    /// v's then w's Φ, Q_d factor, P factor (row-major) and C: 14 words each.
    pub gust_vw: [f32; 28],
    /// √ρ and √(1 − ρ).
    pub gust_mix: [f32; 2],
    /// The gust axes in the ground frame, row by row.
    pub gust_axes: [f32; 9],
}

impl WorldParams {
    /// The world of `model`, laid out for its graph's UAVs and edges (all zero without one).
    pub fn of(model: &crate::model::plan::Model<f32>) -> Self {
        let Some(w) = model.world.as_ref() else {
            return Self::default();
        };
        let (n, edges) = (model.graph.n as u32, model.graph.src.len() as u32);
        let bit = |on: bool, b: u32| if on { b } else { 0 };
        let mut flags = bit(w.extrapolate, W_EXTRAPOLATE)
            | bit(w.hold, W_HOLD)
            | bit(w.own_pos_sigma > 0.0 || w.own_vel_sigma > 0.0, W_OWN)
            | bit(w.bank.is_some(), W_BANK)
            | bit(w.delay_max > w.delay, W_EDGE_DELAYS)
            | bit(w.history_len() > 1, W_HISTORY);
        let mut p = Self {
            delay: w.delay,
            jitter: w.jitter,
            hist_len: w.history_len() as u32,
            edges,
            own_pos_sigma: w.own_pos_sigma,
            own_vel_sigma: w.own_vel_sigma,
            ..Self::default()
        };
        if let Some(wind) = w.wind.as_ref() {
            flags |= W_WIND
                | bit(wind.gusts, W_GUSTS)
                | bit(wind.mix[0] != 0.0, W_SHARED_GUSTS)
                | bit(!wind.shared_only(), W_OWN_GUSTS);
            p.gust_u = wind.u;
            for c in 0..2 {
                p.gust_vw[14 * c..14 * (c + 1)].copy_from_slice(&wind.vw[c]);
            }
            p.gust_mix = wind.mix;
            for a in 0..3 {
                p.gust_axes[3 * a..3 * (a + 1)].copy_from_slice(&wind.axes[a]);
            }
        }
        if let Some(b) = w.bank.as_ref() {
            (p.g, p.bank_max, p.roll_rate_max, p.tau_roll, p.tau_heading) =
                (b.g, b.bank_max, b.roll_rate_max, b.tau_roll, b.tau_heading);
        }
        p.flags = flags;
        let hist = if p.hist_len > 1 {
            (p.hist_len + 1) * n * 6
        } else {
            0
        };
        p.held_base = hist;
        p.vehicle_base = hist + if w.hold { edges * HELD_WORDS } else { 0 };
        let vehicle = if flags & (W_WIND | W_BANK) != 0 {
            n * VEHICLE_WORDS
        } else {
            0
        };
        p.mem_stride = p.vehicle_base + vehicle;
        p.env_stride = WORLD_ENV_HEAD + if flags & W_EDGE_DELAYS != 0 { edges } else { 0 };
        p
    }

    /// Whether the run has a world at all.
    pub fn active(&self) -> bool {
        self.env_stride > 0
    }

    /// The `SPEC_WORLD` override constant of a kernel compiled for this world: 0 without one,
    /// else [`W_ACTIVE`] and its flags, so that the parts it does not use are not compiled in.
    pub fn spec(&self) -> u32 {
        if self.active() { W_ACTIVE | self.flags } else { 0 }
    }

    /// A rollout's `world_env` and initial `world_mem` (rollout-major words) from its draws
    /// and initial states (the gusts' stationary start drawn as the CPU draws it, in f32).
    pub fn rollout_words(
        &self,
        model: &crate::model::plan::Model<f32>,
        env: &crate::model::step::world::WorldEnv,
        s: &[crate::model::step::UavState<f32>],
    ) -> (Vec<u32>, Vec<u32>) {
        let mut e = Vec::with_capacity(self.env_stride as usize);
        e.extend(env.delay_key.into_iter().chain(env.nav_key).chain(env.wind_key));
        e.extend(env.steady_wind.map(|x| (x as f32).to_bits()));
        if self.flags & W_EDGE_DELAYS != 0 {
            e.extend_from_slice(&env.edge_delay);
        }
        let mut m = vec![0u32; self.mem_stride as usize];
        let put = |m: &mut [u32], at: usize, u: &crate::model::step::UavState<f32>| {
            for c in 0..3 {
                m[at + c] = u.pos[c].to_bits();
                m[at + 3 + c] = u.vel[c].to_bits();
            }
        };
        if self.hist_len > 1 {
            let n = s.len();
            for (i, u) in s.iter().enumerate() {
                put(&mut m, 6 * i, u); // state 0 in slot 0
                put(&mut m, 6 * (self.hist_len as usize * n + i), u); // the start
            }
        }
        if self.flags & W_GUSTS != 0 {
            let wind = model.world.as_ref().and_then(|w| w.wind.as_ref()).expect("gusts");
            let st = crate::model::step::wind::WindState::new(wind, env.steady_wind, env.wind_key, s.len());
            for i in 0..s.len() {
                let at = self.vehicle_base as usize + VEHICLE_WORDS as usize * i;
                for (c, g) in st.gust_state(i).into_iter().enumerate() {
                    m[at + c] = g.to_bits();
                }
            }
        }
        (e, m)
    }
}

/// f32 words per traced rollout and sample: each UAV's position and velocity, then the
/// formation error.
pub fn trace_words(n: usize) -> usize {
    6 * n + 1
}

/// The switches as bits.
pub fn switch_bits(sw: &Switches) -> u32 {
    let mut b = 0;
    if sw.iapf {
        b |= SW_IAPF;
    }
    if sw.aux {
        b |= SW_AUX;
    }
    if sw.nsb {
        b |= SW_NSB;
    }
    match sw.active_set {
        ActiveSet::Repulsive => {}
        ActiveSet::Domain => b |= SW_SET_DOMAIN,
        ActiveSet::All => b |= SW_SET_ALL,
    }
    b
}

/// Per-rollout accumulators, the GPU form of [`crate::model::step::metrics::RolloutAcc`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct RolloutAcc {
    /// See the CPU twin.
    pub min_separation: f32,
    /// See the CPU twin.
    pub min_clearance: f32,
    /// See the CPU twin.
    pub fe_sq_sum: f32,
    /// See the CPU twin.
    pub fe_final_sum: f32,
    /// See the CPU twin.
    pub fe_max: f32,
    /// See the CPU twin.
    pub fe_last: f32,
    /// See the CPU twin.
    pub collisions: u32,
    /// See the CPU twin.
    pub safety_violations: u32,
    /// See the CPU twin.
    pub obstacle_hits: u32,
    /// See the CPU twin.
    pub obstacle_violations: u32,
    /// Step, or `NO_STEP`.
    pub last_close_step: u32,
    /// See the CPU twin.
    pub last_step: u32,
    /// See the CPU twin.
    pub fe_samples: u32,
    /// See the CPU twin.
    pub fe_final_samples: u32,
    /// 0 ok, `STATUS_NONFINITE`.
    pub status: u32,
    /// Steps completed.
    pub completed: u32,
}

impl RolloutAcc {
    /// From the CPU accumulators (after the t = 0 sample, computed on the host in f32).
    pub fn from_cpu(a: &CpuAcc<f32>) -> Self {
        Self {
            min_separation: a.min_separation,
            min_clearance: a.min_clearance,
            fe_sq_sum: a.fe_sq_sum,
            fe_final_sum: a.fe_final_sum,
            fe_max: a.fe_max,
            fe_last: a.fe_last,
            collisions: a.collisions,
            safety_violations: a.safety_violations,
            obstacle_hits: a.obstacle_hits,
            obstacle_violations: a.obstacle_violations,
            last_close_step: a.last_close_step.map_or(NO_STEP, |s| s as u32),
            last_step: a.last_step as u32,
            fe_samples: a.fe_samples as u32,
            fe_final_samples: a.fe_final_samples as u32,
            status: 0,
            completed: 0,
        }
    }

    /// Back into the CPU accumulators (per-UAV parts and flags are filled by the caller).
    pub fn to_cpu(&self, into: &mut CpuAcc<f32>) {
        into.min_separation = self.min_separation;
        into.min_clearance = self.min_clearance;
        into.fe_sq_sum = self.fe_sq_sum;
        into.fe_final_sum = self.fe_final_sum;
        into.fe_max = self.fe_max;
        into.fe_last = self.fe_last;
        into.collisions = self.collisions;
        into.safety_violations = self.safety_violations;
        into.obstacle_hits = self.obstacle_hits;
        into.obstacle_violations = self.obstacle_violations;
        into.last_close_step = (self.last_close_step != NO_STEP).then_some(u64::from(self.last_close_step));
        into.last_step = u64::from(self.last_step);
        into.fe_samples = u64::from(self.fe_samples);
        into.fe_final_samples = u64::from(self.fe_final_samples);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_formation_size_fits_its_workgroup() {
        for n in 1..=WORKGROUP_MAX_UAVS {
            let wg = wg_size_for(n);
            assert!(WG_SIZES.contains(&wg));
            assert!((wg * uavs_per_invocation(wg)) as usize >= n, "n {n}: wg {wg}");
            // The smallest size that gives each UAV an invocation, 256 above.
            if n <= 256 {
                assert!(
                    wg as usize >= n && (wg == 32 || ((wg / 2) as usize) < n),
                    "n {n}: wg {wg}"
                );
            }
        }
        assert_eq!(wg_size_for(20), 32);
        assert_eq!(wg_size_for(70), 128);
        assert_eq!(wg_size_for(1000), 256);
        assert_eq!(uavs_per_invocation(256), 4);
        // The sort holds every UAV a size runs.
        for n in 1..=WORKGROUP_MAX_UAVS {
            assert!(sweep_slots(wg_size_for(n)) as usize >= n, "n {n}");
        }
        // With the sort, the largest size needs more than WebGPU's default 16 KiB (NVIDIA's
        // Vulkan drivers offer 48 KiB): where an adapter has less, that size scans all pairs.
        assert!(workgroup_bytes(128, sweep_slots(128)) <= 16384);
        assert_eq!(workgroup_bytes(256, sweep_slots(256)), 6144 + 9216 + 8192 + 12);
    }
}
