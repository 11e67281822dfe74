// Test kernel: Threefry2x32-20 of (ctr, key) quadruples, for the known-answer and stream tests.

@group(0) @binding(0) var<storage, read> inputs: array<vec4<u32>>;
@group(0) @binding(1) var<storage, read_write> outputs: array<vec2<u32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= arrayLength(&inputs)) {
        return;
    }
    let q = inputs[i];
    outputs[i] = threefry2x32_20(q.xy, q.zw);
}
