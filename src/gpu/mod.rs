//! The GPU backend: WGSL twins of the `step` stages (in `shaders/`), one fused kernel that
//! advances many rollouts by many steps per dispatch, and a wgpu runner.

pub mod layout;
pub mod runner;

/// Shared WGSL, in the order it is included.
const SHARED: [(&str, &str); 3] = [
    (
        "shared/types.wgsl",
        include_str!("../../shaders/shared/types.wgsl"),
    ),
    (
        "shared/threefry.wgsl",
        include_str!("../../shaders/shared/threefry.wgsl"),
    ),
    (
        "shared/bindings.wgsl",
        include_str!("../../shaders/shared/bindings.wgsl"),
    ),
];

/// Stage files, each the twin of `src/step/<name>.rs`, then the kernel.
const STAGES: [(&str, &str); 8] = [
    ("potential.wgsl", include_str!("../../shaders/potential.wgsl")),
    ("link.wgsl", include_str!("../../shaders/link.wgsl")),
    ("pair_terms.wgsl", include_str!("../../shaders/pair_terms.wgsl")),
    (
        "obstacle_terms.wgsl",
        include_str!("../../shaders/obstacle_terms.wgsl"),
    ),
    ("fuse.wgsl", include_str!("../../shaders/fuse.wgsl")),
    ("integrate.wgsl", include_str!("../../shaders/integrate.wgsl")),
    ("metrics.wgsl", include_str!("../../shaders/metrics.wgsl")),
    ("step.wgsl", include_str!("../../shaders/step.wgsl")),
];

const THREEFRY_KAT: &str = include_str!("../../shaders/threefry_kat.wgsl");

fn concat(parts: &[(&str, &str)]) -> String {
    let mut s = String::new();
    for (name, text) in parts {
        s.push_str(&format!("// ---- shaders/{name}\n"));
        s.push_str(text);
        s.push('\n');
    }
    s
}

/// The one place includes are resolved: the complete source of the fused step kernel.
pub fn step_source() -> String {
    let mut parts: Vec<(&str, &str)> = SHARED.to_vec();
    parts.extend_from_slice(&STAGES);
    concat(&parts)
}

/// Source of the Threefry test kernel.
pub fn threefry_source() -> String {
    concat(&[SHARED[0], SHARED[1], ("threefry_kat.wgsl", THREEFRY_KAT)])
}
