// Threefry2x32-20, bit for bit the same as src/model/rng.rs (32-bit add, rotate, xor only).

fn rotl32(x: u32, r: u32) -> u32 {
    return (x << r) | (x >> (32u - r));
}

// The 20 rounds written out (the Rust twin loops over them): no loop, so no driver loop limit
// (llvmpipe caps the loop iterations of an invocation) and no loop overhead.
fn threefry2x32_20(ctr: vec2<u32>, key: vec2<u32>) -> vec2<u32> {
    let ks0 = key.x;
    let ks1 = key.y;
    let ks2 = 0x1BD11BDAu ^ key.x ^ key.y;
    var x0 = ctr.x + ks0;
    var x1 = ctr.y + ks1;
    x0 = x0 + x1; x1 = rotl32(x1, 13u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 15u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 26u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 6u) ^ x0;
    x0 = x0 + ks1; x1 = x1 + ks2 + 1u;
    x0 = x0 + x1; x1 = rotl32(x1, 17u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 29u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 16u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 24u) ^ x0;
    x0 = x0 + ks2; x1 = x1 + ks0 + 2u;
    x0 = x0 + x1; x1 = rotl32(x1, 13u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 15u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 26u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 6u) ^ x0;
    x0 = x0 + ks0; x1 = x1 + ks1 + 3u;
    x0 = x0 + x1; x1 = rotl32(x1, 17u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 29u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 16u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 24u) ^ x0;
    x0 = x0 + ks1; x1 = x1 + ks2 + 4u;
    x0 = x0 + x1; x1 = rotl32(x1, 13u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 15u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 26u) ^ x0;
    x0 = x0 + x1; x1 = rotl32(x1, 6u) ^ x0;
    x0 = x0 + ks2; x1 = x1 + ks0 + 5u;
    return vec2<u32>(x0, x1);
}

// Uniform in [0, 1): f32(x >> 8) * 2^-24, exact.
fn uniform01(x: u32) -> f32 {
    return f32(x >> 8u) * (1.0 / 16777216.0);
}

// Two standard normals from two words: Box-Muller on (0, 1] × [0, 1), as rng::normal_pair
// (which runs in f64; here f32, so the normals agree to a few ULP, the words bit for bit).
fn normal_pair(w: vec2<u32>) -> vec2<f32> {
    let u1 = 1.0 - uniform01(w.x);
    let u2 = uniform01(w.y);
    // GPU log is approximate: for u1 just below 1 it may return a tiny positive number, whose
    // −2·log would be negative and its sqrt NaN. The exact value there is ≥ 0.
    let r = sqrt(max(-2.0 * log(u1), 0.0));
    // WGSL bounds the error of sin and cos only on [−π, π]: the angle 2π·u2 is taken there as
    // 2π·u2 − π, and cos(a + π) = −cos a, sin(a + π) = −sin a give the same normals.
    let a = 6.283185307179586 * u2 - 3.141592653589793;
    return vec2<f32>(-r * cos(a), -r * sin(a));
}
