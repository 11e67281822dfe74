//! The GPU backend: WGSL twins of the `step` stages (in `shaders/`), one fused kernel that
//! advances many rollouts by many steps per dispatch, and a wgpu runner.

pub mod layout;
pub mod ops;
pub mod runner;

/// Shared WGSL, in the order it is included.
const SHARED: [(&str, &str); 4] = [
    (
        "shared/types.wgsl",
        include_str!("../../../shaders/shared/types.wgsl"),
    ),
    (
        "shared/threefry.wgsl",
        include_str!("../../../shaders/shared/threefry.wgsl"),
    ),
    (
        "shared/fast_math.wgsl",
        include_str!("../../../shaders/shared/fast_math.wgsl"),
    ),
    (
        "shared/bindings.wgsl",
        include_str!("../../../shaders/shared/bindings.wgsl"),
    ),
];

/// Stage files, each the twin of `src/model/step/<name>.rs`.
const STAGES: [(&str, &str); 10] = [
    ("potential.wgsl", include_str!("../../../shaders/potential.wgsl")),
    ("link.wgsl", include_str!("../../../shaders/link.wgsl")),
    ("world.wgsl", include_str!("../../../shaders/world.wgsl")),
    (
        "pair_terms.wgsl",
        include_str!("../../../shaders/pair_terms.wgsl"),
    ),
    (
        "obstacle_terms.wgsl",
        include_str!("../../../shaders/obstacle_terms.wgsl"),
    ),
    ("fuse.wgsl", include_str!("../../../shaders/fuse.wgsl")),
    ("integrate.wgsl", include_str!("../../../shaders/integrate.wgsl")),
    ("wind.wgsl", include_str!("../../../shaders/wind.wgsl")),
    ("bank.wgsl", include_str!("../../../shaders/bank.wgsl")),
    ("metrics.wgsl", include_str!("../../../shaders/metrics.wgsl")),
];

/// The two layouts of the fused step kernel (docs/gpu.md): where a rollout's state lives, and
/// the kernel that advances it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelLayout {
    /// One invocation per rollout (`step.wgsl`; state in private arrays up to 16 UAVs).
    Rollout,
    /// One workgroup per rollout, one invocation per UAV (`step_workgroup.wgsl`; state in
    /// workgroup memory up to 256 UAVs).
    Workgroup,
}

impl KernelLayout {
    /// Both layouts.
    pub const ALL: [KernelLayout; 2] = [KernelLayout::Rollout, KernelLayout::Workgroup];

    /// The state accessors and the kernel file of this layout.
    fn files(self) -> [(&'static str, &'static str); 2] {
        match self {
            KernelLayout::Rollout => [
                (
                    "shared/private_state.wgsl",
                    include_str!("../../../shaders/shared/private_state.wgsl"),
                ),
                ("step.wgsl", include_str!("../../../shaders/step.wgsl")),
            ],
            KernelLayout::Workgroup => [
                (
                    "shared/workgroup_state.wgsl",
                    include_str!("../../../shaders/shared/workgroup_state.wgsl"),
                ),
                (
                    "step_workgroup.wgsl",
                    include_str!("../../../shaders/step_workgroup.wgsl"),
                ),
            ],
        }
    }

    /// Name used in output and by `--gpu-kernel`.
    pub fn name(self) -> &'static str {
        match self {
            KernelLayout::Rollout => "rollout",
            KernelLayout::Workgroup => "workgroup",
        }
    }
}

/// The per-UAV kernel's reductions of its metric parts: any adapter, and with subgroups.
const REDUCE_TREE: (&str, &str) = (
    "shared/reduce_tree.wgsl",
    include_str!("../../../shaders/shared/reduce_tree.wgsl"),
);
const REDUCE_SUBGROUP: (&str, &str) = (
    "shared/reduce_subgroup.wgsl",
    include_str!("../../../shaders/shared/reduce_subgroup.wgsl"),
);
/// The sort-and-sweep for the all-pairs metrics of large formations: what both kernels share,
/// then how each keeps its order (a sort in workgroup memory, an order kept in scratch).
const PAIR_SWEEP: (&str, &str) = (
    "shared/pair_sweep.wgsl",
    include_str!("../../../shaders/shared/pair_sweep.wgsl"),
);
const PAIR_SWEEP_WORKGROUP: (&str, &str) = (
    "shared/pair_sweep_workgroup.wgsl",
    include_str!("../../../shaders/shared/pair_sweep_workgroup.wgsl"),
);
const PAIR_SWEEP_ROLLOUT: (&str, &str) = (
    "shared/pair_sweep_rollout.wgsl",
    include_str!("../../../shaders/shared/pair_sweep_rollout.wgsl"),
);

const THREEFRY_KAT: &str = include_str!("../../../shaders/threefry_kat.wgsl");
const NUMERICS_KAT: &str = include_str!("../../../shaders/numerics_kat.wgsl");

fn concat(parts: &[(&str, &str)]) -> String {
    let mut s = String::new();
    for (name, text) in parts {
        s.push_str(&format!("// ---- shaders/{name}\n"));
        s.push_str(text);
        s.push('\n');
    }
    s
}

/// The one place includes are resolved: the complete source of a fused step kernel (the
/// constants shared with Rust, [`layout::wgsl_constants`], then the shared files, the layout's
/// state accessors, the stages, the kernel).
pub fn step_source(layout: KernelLayout) -> String {
    step_source_at(layout, layout::WG_SIZE)
}

/// [`step_source`] with the per-UAV kernel at workgroup size `wg` (one of
/// [`layout::WG_SIZES`]; the per-rollout kernel ignores it).
pub fn step_source_at(layout: KernelLayout, wg: u32) -> String {
    step_source_for(layout, wg, None)
}

/// [`step_source_at`] with the formation's graph compiled in as constants
/// ([`layout::graph_constants`]; `None` reads it from its binding).
pub fn step_source_for(layout: KernelLayout, wg: u32, graph: Option<&[u32]>) -> String {
    step_source_with(layout, wg, graph, false, layout::sweep_slots(wg))
}

/// [`step_source_for`], the per-UAV kernel's metric parts combined with subgroup operations
/// (`subgroups`: for a device with `Features::SUBGROUP`; naga 30 takes the subgroup built-ins
/// without WGSL's `enable subgroups;`, which it does not parse yet) or by a tree in workgroup
/// memory; the per-UAV kernel's sweep with `sweep_slots` sort slots ([`layout::sweep_slots`], or
/// 1 where the adapter's workgroup memory is too small for them: no sweep).
pub fn step_source_with(
    layout: KernelLayout,
    wg: u32,
    graph: Option<&[u32]>,
    subgroups: bool,
    sweep_slots: u32,
) -> String {
    let [state, kernel] = layout.files();
    let mut parts: Vec<(&str, &str)> = SHARED.to_vec();
    parts.push(state);
    parts.extend_from_slice(&STAGES);
    let subgroups = subgroups && layout == KernelLayout::Workgroup;
    parts.push(PAIR_SWEEP);
    if layout == KernelLayout::Workgroup {
        parts.push(PAIR_SWEEP_WORKGROUP);
        parts.push(if subgroups { REDUCE_SUBGROUP } else { REDUCE_TREE });
    } else {
        parts.push(PAIR_SWEEP_ROLLOUT);
    }
    parts.push(kernel);
    let constants = match layout {
        KernelLayout::Rollout => layout::wgsl_constants(),
        KernelLayout::Workgroup => {
            layout::wgsl_constants_for(wg, layout::uavs_per_invocation(wg), sweep_slots)
        }
    };
    constants + &layout::graph_constants(graph) + &concat(&parts)
}

/// Source of the Threefry test kernel.
pub fn threefry_source() -> String {
    concat(&[SHARED[0], SHARED[1], ("threefry_kat.wgsl", THREEFRY_KAT)])
}

/// Source of the numerics test kernel (the polynomial exponential, the normals).
pub fn numerics_source() -> String {
    concat(&[
        SHARED[0],
        SHARED[1],
        SHARED[2],
        ("numerics_kat.wgsl", NUMERICS_KAT),
    ])
}
