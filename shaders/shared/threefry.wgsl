// Threefry2x32-20, bit for bit the same as src/rng.rs (32-bit add, rotate, xor only).

fn rotl32(x: u32, r: u32) -> u32 {
    return (x << r) | (x >> (32u - r));
}

fn threefry2x32_20(ctr: vec2<u32>, key: vec2<u32>) -> vec2<u32> {
    let rot = array<u32, 8>(13u, 15u, 26u, 6u, 17u, 29u, 16u, 24u);
    let ks = array<u32, 3>(key.x, key.y, 0x1BD11BDAu ^ key.x ^ key.y);
    var x0 = ctr.x + ks[0];
    var x1 = ctr.y + ks[1];
    for (var r = 0u; r < 20u; r++) {
        x0 = x0 + x1;
        x1 = rotl32(x1, rot[r % 8u]);
        x1 = x1 ^ x0;
        if (r % 4u == 3u) {
            let s = r / 4u + 1u;
            x0 = x0 + ks[s % 3u];
            x1 = x1 + ks[(s + 1u) % 3u] + s;
        }
    }
    return vec2<u32>(x0, x1);
}

// Uniform in [0, 1): f32(x >> 8) * 2^-24, exact.
fn uniform01(x: u32) -> f32 {
    return f32(x >> 8u) * (1.0 / 16777216.0);
}
