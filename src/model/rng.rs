//! Threefry2x32-20 (Salmon et al., SC'11), the counter-based generator shared with WGSL.
//!
//! Only 32-bit add, rotate and xor are used, so `shaders/shared/threefry.wgsl` computes the same
//! words bit for bit. How keys and counters are laid out (docs/model.md §10) is written down in
//! `docs/model.md`, "Random numbers"; the constants below are that layout.

/// Key-schedule parity constant (Threefish `C240`, 32-bit).
const PARITY: u32 = 0x1BD1_1BDA;

/// Threefry2x32 with 20 rounds: a keyed bijection of the 64-bit counter `ctr`.
#[inline]
pub fn threefry2x32_20(ctr: [u32; 2], key: [u32; 2]) -> [u32; 2] {
    let (x0, x1) = threefry2x32_20_lanes(ctr, &[key[0]], &[key[1]]);
    [x0[0], x1[0]]
}

/// One Threefry round on every lane: x0 += x1, x1 = (x1 <<< ROT) ^ x0. The rotation is a
/// constant so that the lanes' rotates compile to immediate vector shifts (a rotation read from
/// a table in a rolled loop compiled to a scalar `rol` per lane).
#[inline(always)]
fn round<const ROT: u32, const N: usize>(x0: &mut [u32; N], x1: &mut [u32; N]) {
    for l in 0..N {
        x0[l] = x0[l].wrapping_add(x1[l]);
        x1[l] = x1[l].rotate_left(ROT) ^ x0[l];
    }
}

/// Four rounds with rotations A, B, C, D: 13, 15, 26, 6 for rounds 8j + 0..4 and 17, 29, 16,
/// 24 for rounds 8j + 4..8 (Random123 `R_32x2_0..7`).
#[inline(always)]
fn four_rounds<const A: u32, const B: u32, const C: u32, const D: u32, const N: usize>(
    x0: &mut [u32; N],
    x1: &mut [u32; N],
) {
    round::<A, N>(x0, x1);
    round::<B, N>(x0, x1);
    round::<C, N>(x0, x1);
    round::<D, N>(x0, x1);
}

/// The key injection after every fourth round: schedule words `a`, `b` and the injection count.
#[inline(always)]
fn inject<const N: usize>(x0: &mut [u32; N], x1: &mut [u32; N], a: &[u32; N], b: &[u32; N], s: u32) {
    for l in 0..N {
        x0[l] = x0[l].wrapping_add(a[l]);
        x1[l] = x1[l].wrapping_add(b[l]).wrapping_add(s);
    }
}

/// [`threefry2x32_20`] of one counter under N keys at once, the words of each as arrays (the
/// lane kernel's form: loops over the keys LLVM turns into vector instructions, in blocks of
/// `CHUNK` lanes when N is a larger multiple of it). The same bits. The 20 rounds are written
/// out (`threefry_block`): the eight rotations in turn, and after rounds 4s − 1 (s =
/// 1..=5) the key-schedule words s mod 3 and (s + 1) mod 3 with s added to x1.
#[inline(always)]
pub fn threefry2x32_20_lanes<const N: usize>(
    ctr: [u32; 2],
    key0: &[u32; N],
    key1: &[u32; N],
) -> ([u32; N], [u32; N]) {
    if N <= CHUNK || !N.is_multiple_of(CHUNK) {
        return threefry_block(ctr, key0, key1);
    }
    let (mut x0, mut x1) = ([0u32; N], [0u32; N]);
    for c in (0..N).step_by(CHUNK) {
        let (mut k0, mut k1) = ([0u32; CHUNK], [0u32; CHUNK]);
        for l in 0..CHUNK {
            (k0[l], k1[l]) = (key0[c + l], key1[c + l]);
        }
        let (a, b) = threefry_block(ctr, &k0, &k1);
        for l in 0..CHUNK {
            (x0[c + l], x1[c + l]) = (a[l], b[l]);
        }
    }
    (x0, x1)
}

/// Lanes per block of [`threefry2x32_20_lanes`]: eight 32-bit words, one 256-bit register.
/// Sixteen lanes at once left LLVM's vectorizer splitting the rounds into vector and scalar
/// parts (three or four lanes in general registers, their keys spilled); blocks of eight compile
/// to vector code throughout (docs/performance.md).
const CHUNK: usize = 8;

/// [`threefry2x32_20_lanes`] of one block of lanes.
#[inline(always)]
fn threefry_block<const N: usize>(ctr: [u32; 2], key0: &[u32; N], key1: &[u32; N]) -> ([u32; N], [u32; N]) {
    let mut ks2 = [0u32; N];
    let (mut x0, mut x1) = ([0u32; N], [0u32; N]);
    for l in 0..N {
        ks2[l] = PARITY ^ key0[l] ^ key1[l];
        x0[l] = ctr[0].wrapping_add(key0[l]);
        x1[l] = ctr[1].wrapping_add(key1[l]);
    }
    let (x, y) = (&mut x0, &mut x1);
    four_rounds::<13, 15, 26, 6, N>(x, y);
    inject(x, y, key1, &ks2, 1);
    four_rounds::<17, 29, 16, 24, N>(x, y);
    inject(x, y, &ks2, key0, 2);
    four_rounds::<13, 15, 26, 6, N>(x, y);
    inject(x, y, key0, key1, 3);
    four_rounds::<17, 29, 16, 24, N>(x, y);
    inject(x, y, key1, &ks2, 4);
    four_rounds::<13, 15, 26, 6, N>(x, y);
    inject(x, y, &ks2, key0, 5);
    (x0, x1)
}

/// Random stream identifiers: each purpose draws from its own key, so adding a new kind of
/// randomness never shifts the numbers an existing one sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Stream {
    /// Initial conditions (position, speed and heading jitter); counter word = `uav << 4 | draw`.
    Initial = 0,
    /// Sampling of sweep ranges (`sample = "random" | "lhs"`); counter `[sample, sweep_word]`.
    Sweep = 1,
    /// Link loss and measurement noise, drawn every step: key [`rollout_key`], counter
    /// `[step, link_word(edge, draw)]`.
    Link = 2,
    /// Randomized obstacles (jitter, random spheres, velocities), per rollout: counter
    /// `[rollout, obstacle << 4 | draw]`.
    Obstacles = 3,
    /// Random topologies (`random-spanning`): key of point 0 under the topology's own seed,
    /// counter `[uav, 0]`.
    Topology = 4,
    /// Draws of a rollout's start after the first ([`redraw_key`]).
    Redraw = 5,
    /// Splitting (`fmc estimate --method ams`): branch b of replicate r draws the survivor it
    /// branches from with counter `[r, 2b + 1]` and the key of its fresh link stream with
    /// counter `[r, 2b]`.
    Splitting = 6,
    /// Communication delay (docs/model.md §11): key [`rollout_key`], counter `[0, edge]` for an
    /// edge's fixed delay, `[step, edge]` for its jitter in that step.
    Delay = 7,
    /// Own-state estimation error: key [`rollout_key`], counter `[step, uav << 2 | draw]`.
    Navigation = 8,
    /// Wind (docs/model.md §12): key [`rollout_key`], counter `[step, s << 3 | draw]`.
    Wind = 9,
}

/// What a redraw draws again.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum RedrawOf {
    /// The UAVs' initial jitter (stands in for the key of stream `Initial`).
    Initial = 0,
    /// The rollout's obstacles (stands in for the key of stream `Obstacles`).
    Obstacles = 1,
}

/// The key of redraw `k` ≥ 1 of what `of` names: Threefry of `[k, of]` under the point's key
/// of stream `Redraw`. It replaces that stream's key and keeps its counter layout, so a redraw
/// draws the same quantities, independently.
pub fn redraw_key(seed: u64, point: u32, of: RedrawOf, k: u32) -> [u32; 2] {
    threefry2x32_20([k, of as u32], stream_key(seed, point, Stream::Redraw))
}

/// Counter word 1 marker used only to derive keys, never as a drawing counter of a stream.
const KEY_DERIVATION_TAG: u32 = 0xFFFF_FFFF;

/// The key of one (seed, sweep point, stream): Threefry of (point, stream ^ tag) under the seed.
/// A bijection in `point` for fixed seed and stream, so distinct points never share a key.
pub fn stream_key(seed: u64, point: u32, stream: Stream) -> [u32; 2] {
    let seed_key = [seed as u32, (seed >> 32) as u32];
    threefry2x32_20([point, KEY_DERIVATION_TAG ^ stream as u32], seed_key)
}

/// Uniform in [0, 1) from the top 24 bits: `f32(x >> 8) * 2^-24` (exact in f32 and f64).
#[inline]
pub fn uniform(x: u32) -> f64 {
    f64::from(x >> 8) * (1.0 / 16_777_216.0)
}

/// Two independent standard normals from two words (Box-Muller on (0, 1] × [0, 1)).
#[inline]
pub fn normal_pair(w: [u32; 2]) -> [f64; 2] {
    let u1 = 1.0 - uniform(w[0]); // (0, 1]: the log is finite
    let u2 = uniform(w[1]);
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    [r * c, r * s]
}

/// Counter word for the initial-conditions stream: draw `draw` (0..16) of UAV `uav`.
#[inline]
pub fn initial_word(uav: u32, draw: u32) -> u32 {
    debug_assert!(draw < 16 && uav < (1 << 28));
    (uav << 4) | draw
}

/// Three standard normals for UAV `uav` of rollout `rollout` (initial position jitter).
pub fn initial_position_normals(key: [u32; 2], rollout: u32, uav: u32) -> [f64; 3] {
    let a = normal_pair(threefry2x32_20([rollout, initial_word(uav, 0)], key));
    let b = normal_pair(threefry2x32_20([rollout, initial_word(uav, 1)], key));
    [a[0], a[1], b[0]]
}

/// Two standard normals for UAV `uav` of rollout `rollout`: speed and heading jitter (draw 2).
pub fn initial_speed_heading_normals(key: [u32; 2], rollout: u32, uav: u32) -> [f64; 2] {
    normal_pair(threefry2x32_20([rollout, initial_word(uav, 2)], key))
}

/// The key of one rollout's per-step stream: Threefry of `[rollout, 0]` under the point's
/// stream key, so the counter is free for (step, edge, draw). Computed once per rollout.
pub fn rollout_key(seed: u64, point: u32, rollout: u32, stream: Stream) -> [u32; 2] {
    threefry2x32_20([rollout, 0], stream_key(seed, point, stream))
}

/// Counter word 1 of the link stream: draw `draw` (0: loss, 1-3: noise pairs) of edge `edge`.
#[inline]
pub fn link_word(edge: u32, draw: u32) -> u32 {
    debug_assert!(draw < 4 && edge < (1 << 30));
    (edge << 2) | draw
}

/// Counter word 0 of the sweep-sampling stream is the sample, word 1 this: dimension `dim`,
/// with `perm` set for the Latin-hypercube permutation keys.
#[inline]
pub fn sweep_word(dim: u32, perm: bool) -> u32 {
    (dim << 1) | u32::from(perm)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kat() -> Vec<([u32; 2], [u32; 2], [u32; 2])> {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/threefry2x32_20.kat");
        let text = std::fs::read_to_string(path)
            .or_else(|_| std::fs::read_to_string("tests/data/threefry2x32_20.kat"))
            .expect("known-answer vectors: ../shared/data or tests/data");
        text.lines()
            .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
            .map(|l| {
                let w: Vec<u32> = l
                    .split_whitespace()
                    .filter(|t| *t != "->")
                    .map(|t| u32::from_str_radix(t, 16).unwrap())
                    .collect();
                assert_eq!(w.len(), 6, "bad KAT line {l}");
                ([w[0], w[1]], [w[2], w[3]], [w[4], w[5]])
            })
            .collect()
    }

    #[test]
    fn the_lane_form_gives_the_scalar_words_for_every_key() {
        // Known answers under several keys at once, and random counters and keys.
        let v = kat();
        for (ctr, _, _) in &v {
            let k0: [u32; 4] = std::array::from_fn(|l| v[l % v.len()].1[0]);
            let k1: [u32; 4] = std::array::from_fn(|l| v[l % v.len()].1[1]);
            let (a, b) = threefry2x32_20_lanes(*ctr, &k0, &k1);
            for l in 0..4 {
                assert_eq!([a[l], b[l]], threefry2x32_20(*ctr, [k0[l], k1[l]]));
            }
        }
        for c in 0..200u32 {
            let k0: [u32; 16] = std::array::from_fn(|l| threefry2x32_20([c, l as u32], [1, 2])[0]);
            let k1: [u32; 16] = std::array::from_fn(|l| threefry2x32_20([c, l as u32], [3, 4])[1]);
            let ctr = [c.wrapping_mul(2_654_435_761), c];
            let (a, b) = threefry2x32_20_lanes(ctr, &k0, &k1);
            for l in 0..16 {
                assert_eq!([a[l], b[l]], threefry2x32_20(ctr, [k0[l], k1[l]]));
            }
        }
    }

    #[test]
    fn known_answer_vectors() {
        let v = kat();
        assert!(v.len() >= 3, "expected at least 3 known-answer vectors");
        for (ctr, key, out) in v {
            assert_eq!(threefry2x32_20(ctr, key), out, "ctr {ctr:08x?} key {key:08x?}");
        }
    }

    #[test]
    fn uniform_range_and_resolution() {
        assert_eq!(uniform(0), 0.0);
        assert!(uniform(u32::MAX) < 1.0);
        assert_eq!(uniform(u32::MAX), 1.0 - 2f64.powi(-24));
        assert_eq!(uniform(1 << 8), 2f64.powi(-24));
    }

    #[test]
    fn normals_have_unit_moments() {
        let key = stream_key(7, 0, Stream::Initial);
        let n = 200_000u32;
        let (mut s1, mut s2) = (0.0, 0.0);
        for r in 0..n / 2 {
            for z in normal_pair(threefry2x32_20([r, 0], key)) {
                s1 += z;
                s2 += z * z;
            }
        }
        let mean = s1 / f64::from(n);
        let var = s2 / f64::from(n) - mean * mean;
        // Standard errors: mean 1/sqrt(n) ≈ 0.0022, variance sqrt(2/n) ≈ 0.0032; 5 sigma bounds.
        assert!(mean.abs() < 0.011, "mean {mean}");
        assert!((var - 1.0).abs() < 0.016, "variance {var}");
    }

    #[test]
    fn keys_differ_by_point_seed_and_stream() {
        let a = stream_key(1, 0, Stream::Initial);
        assert_ne!(a, stream_key(1, 1, Stream::Initial));
        assert_ne!(a, stream_key(2, 0, Stream::Initial));
        assert_eq!(a, stream_key(1, 0, Stream::Initial));
    }
}
