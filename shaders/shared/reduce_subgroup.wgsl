// The per-UAV kernel's combination of its invocations' metric parts (step_workgroup.wgsl) with
// subgroup operations, where the device has them (naga takes them without `enable subgroups;`): each
// subgroup reduces its parts in registers, its first invocation writes the result, one barrier,
// and every invocation combines the subgroups' results in subgroup order (2 on a 64-invocation
// workgroup of 32-wide warps). One barrier a sample instead of log2 WG_SIZE + 1. The order of a
// subgroup's sums is the adapter's, so the formation error and mean speed differ from the
// tree's (shared/reduce_tree.wgsl) by rounding; minima, counts and flags are exact.

// The invocation's place in the workgroup and its subgroup (the kernel's builtins).
struct Lanes {
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_id) sg: u32,
    @builtin(num_subgroups) sgs: u32,
    @builtin(subgroup_invocation_id) lane: u32,
}

fn reduce_parts(lanes: Lanes, part: MetricPart) -> MetricPart {
    let mine = MetricPart(
        subgroupMin(part.min_separation),
        subgroupMin(part.min_clearance),
        subgroupAdd(part.dev_sq_sum),
        subgroupAdd(part.speed_sum),
        subgroupAdd(part.collisions),
        subgroupAdd(part.safety_violations),
        subgroupAdd(part.obstacle_hits),
        subgroupAdd(part.obstacle_violations),
        subgroupOr(part.close),
    );
    if (lanes.lane == 0u) {
        parts[lanes.sg] = mine;
    }
    workgroupBarrier();
    // `parts` is written again at the next sample, after the next step's barriers.
    var total = parts[0];
    for (var k = 1u; k < lanes.sgs; k++) {
        total = combine(total, parts[k]);
    }
    return total;
}
