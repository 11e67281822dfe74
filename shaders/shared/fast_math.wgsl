// Elementary functions whose accuracy does not depend on the adapter's builtins.

// (e^x, e^x − 1) for x ≤ 0 by a polynomial, the lane kernel's (src/run/cpu/lanes/wide.rs,
// Fast::exp_expm1_nonpos): it needs neither the adapter's exp (WGSL allows 3 + 2|x| ULP) nor
// its log (Kahan's expm1 = (u − 1)·x / log u needs log accurate near 1, which WGSL does not
// promise: about 2^-22/|x| relative error with NVIDIA's). x = n ln2 + r with |r| ≤ ln2/2 (Cody and
// Waite), Cephes' degree-5 polynomial for e^r − 1 − r, 2^n from the exponent bits; e^x − 1 is
// kept relative-accurate near 0 as r + r²P(r) and scaled without cancellation. Below −103.97 the
// result is 0 and −1 (no subnormal is formed, so a flush to zero changes nothing); NaN stays NaN.
// The lane kernel evaluates the same operations with fused multiply-adds (`mul_add`); here each
// is a·b + c, which an adapter may contract into an FMA or not (WGSL's `fma` promises no more),
// so the GPU test allows half an ULP per rounding either way.
fn exp_expm1_nonpos(x: f32) -> vec2<f32> {
    let xc = clamp(x, -103.97208, 0.0);
    let n = round(xc * 1.442695040888963);
    let ni = i32(n);
    let r = xc - n * 0.693359375 - n * -2.12194440e-4;
    let r2 = r * r;
    let r4 = r2 * r2;
    let p01 = 0.5 + 1.6666665e-1 * r;
    let p23 = 4.1665796e-2 + 8.333452e-3 * r;
    let p45 = 1.3981999e-3 + 1.9875691e-4 * r;
    let poly = (p01 + r2 * p23) + r4 * p45;
    let em1_r = r + r2 * poly;
    let scale = bitcast<f32>(u32(max(ni + 127, 0)) << 23u);
    var out = vec2<f32>((1.0 + em1_r) * scale, scale * em1_r + (scale - 1.0));
    if (x != x) {
        out = vec2<f32>(x, x);
    }
    return out;
}
