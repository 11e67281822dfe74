// Test kernel: exp_expm1_nonpos (shared/fast_math.wgsl) of f32 inputs and normal_pair
// (shared/threefry.wgsl) of word pairs, for the accuracy tests on an adapter.

@group(0) @binding(0) var<storage, read> xs: array<f32>;
@group(0) @binding(1) var<storage, read> words: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read_write> outputs: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= arrayLength(&xs)) {
        return;
    }
    let e = exp_expm1_nonpos(xs[i]);
    let z = normal_pair(words[i]);
    outputs[i] = vec4<f32>(e.x, e.y, z.x, z.y);
}
