// The per-UAV kernel's combination of its invocations' metric parts (step_workgroup.wgsl), on
// any adapter: a tree in workgroup memory, log2 WG_SIZE levels with a barrier each, always in
// the same order. shared/reduce_subgroup.wgsl replaces this file where the adapter has
// subgroup operations (src/run/gpu/mod.rs picks).

// The invocation's place in the workgroup (the kernel's builtins).
struct Lanes {
    @builtin(local_invocation_index) lid: u32,
}

fn reduce_parts(lanes: Lanes, part: MetricPart) -> MetricPart {
    let lid = lanes.lid;
    parts[lid] = part;
    workgroupBarrier();
    for (var w = WG_SIZE / 2u; w > 0u; w = w / 2u) {
        if (lid < w) {
            parts[lid] = combine(parts[lid], parts[lid + w]);
        }
        workgroupBarrier();
    }
    return parts[0];
}
