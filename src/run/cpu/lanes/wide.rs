//! `W<R>`: one value per lane (rollout), `L` lanes, with element-wise operators written as plain
//! loops over a fixed-size array. After inlining, LLVM turns each loop into one vector
//! instruction (8 × f32 in an AVX2 register, 8 × f64 in two). There are no branches: a
//! conditional is both sides computed and a [`select`] on a [`Mask`].
//!
//! The step's exponential is here too, as a branch-free polynomial ([`Fast::exp_expm1_nonpos`]);
//! libm's is a call, which blocks vectorization and took 30% of the plain CPU step's time. Its
//! accuracy is stated and tested below.

use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub, SubAssign};

use crate::model::step::Real;

/// Lanes per group: rollouts stepped together.
pub const L: usize = 16;

/// One value per lane.
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(transparent)]
pub struct W<R>(pub [R; L]);

/// One boolean per lane, as a 32-bit word of all ones or all zeros (what a vector compare
/// yields, so that a select needs no conversion).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(transparent)]
pub struct Mask(pub [u32; L]);

impl<R: Real> Default for W<R> {
    fn default() -> Self {
        Self([R::zero(); L])
    }
}

impl<R: Real> W<R> {
    /// The same value in every lane.
    #[inline(always)]
    pub fn splat(x: R) -> Self {
        Self([x; L])
    }
    /// Zero in every lane.
    #[inline(always)]
    pub fn zero() -> Self {
        Self([R::zero(); L])
    }
    /// Element-wise map.
    #[inline(always)]
    pub fn map(self, f: impl Fn(R) -> R) -> Self {
        let mut o = self.0;
        for x in &mut o {
            *x = f(*x);
        }
        Self(o)
    }
    /// Element-wise combination.
    #[inline(always)]
    pub fn zip(self, b: Self, f: impl Fn(R, R) -> R) -> Self {
        let mut o = self.0;
        for l in 0..L {
            o[l] = f(o[l], b.0[l]);
        }
        Self(o)
    }
    /// Element-wise comparison.
    #[inline(always)]
    pub fn cmp(self, b: Self, f: impl Fn(R, R) -> bool) -> Mask {
        let mut m = [0; L];
        for l in 0..L {
            m[l] = u32::from(f(self.0[l], b.0[l])).wrapping_neg();
        }
        Mask(m)
    }
    /// √x.
    #[inline(always)]
    pub fn sqrt(self) -> Self {
        self.map(R::sqrt)
    }
    /// min(a, b) per lane (as `Float::min`: a NaN loses).
    #[inline(always)]
    pub fn min(self, b: Self) -> Self {
        self.zip(b, R::min)
    }
    /// max(a, b) per lane.
    #[inline(always)]
    pub fn max(self, b: Self) -> Self {
        self.zip(b, R::max)
    }
    /// max(self, b) per lane for a b that is never NaN: `self > b ? self : b`, one `maxps`
    /// (`max` adds a NaN test and a blend, since either side may be NaN there). A NaN in self
    /// gives b, as `max` does; of two equal values, b. For values in registers: an accumulator
    /// in memory updated by it becomes a masked store (`vmaskmovps`), slower than `max`.
    #[inline(always)]
    pub fn at_least(self, b: Self) -> Self {
        self.zip(b, |x, y| if x > y { x } else { y })
    }
    /// min(self, b) per lane for a b that is never NaN: `self < b ? self : b`, one `minps`, as
    /// [`W::at_least`].
    #[inline(always)]
    pub fn at_most(self, b: Self) -> Self {
        self.zip(b, |x, y| if x < y { x } else { y })
    }
    /// |x|.
    #[inline(always)]
    pub fn abs(self) -> Self {
        self.map(R::abs)
    }
    /// a < b.
    #[inline(always)]
    pub fn lt(self, b: Self) -> Mask {
        self.cmp(b, |x, y| x < y)
    }
    /// a ≤ b.
    #[inline(always)]
    pub fn le(self, b: Self) -> Mask {
        self.cmp(b, |x, y| x <= y)
    }
    /// a > b.
    #[inline(always)]
    pub fn gt(self, b: Self) -> Mask {
        self.cmp(b, |x, y| x > y)
    }
    /// Finite in every component (x − x is 0 only for finite x).
    #[inline(always)]
    pub fn finite(self) -> Mask {
        self.cmp(self, |x, y| x - y == R::zero())
    }
}

impl Mask {
    /// Lane-wise and.
    #[inline(always)]
    pub fn and(self, b: Mask) -> Mask {
        let mut m = self.0;
        for l in 0..L {
            m[l] &= b.0[l];
        }
        Mask(m)
    }
    /// Lane-wise or.
    #[inline(always)]
    pub fn or(self, b: Mask) -> Mask {
        let mut m = self.0;
        for l in 0..L {
            m[l] |= b.0[l];
        }
        Mask(m)
    }
    /// Lane-wise not.
    #[inline(always)]
    pub fn flip(self) -> Mask {
        Mask(self.0.map(|b| !b))
    }
    /// The same in every lane.
    #[inline(always)]
    pub fn splat(b: bool) -> Mask {
        Mask([u32::from(b).wrapping_neg(); L])
    }
    /// Whether every lane is set.
    #[inline(always)]
    pub fn all(self) -> bool {
        let mut all = u32::MAX;
        for l in 0..L {
            all &= self.0[l];
        }
        all != 0
    }
    /// Lane l.
    #[inline(always)]
    pub fn get(self, l: usize) -> bool {
        self.0[l] != 0
    }
    /// Sets lane l.
    #[inline(always)]
    pub fn set(&mut self, l: usize, b: bool) {
        self.0[l] = u32::from(b).wrapping_neg();
    }
}

/// `if c { a } else { b }` per lane, as a bit blend ([`Fast::blend`]).
#[inline(always)]
pub fn select<R: Fast>(c: Mask, a: W<R>, b: W<R>) -> W<R> {
    let mut o = b.0;
    for l in 0..L {
        o[l] = R::blend(c.0[l], a.0[l], b.0[l]);
    }
    W(o)
}

macro_rules! binop {
    ($tr:ident, $f:ident, $op:tt, $atr:ident, $af:ident) => {
        impl<R: Real> $tr for W<R> {
            type Output = W<R>;
            #[inline(always)]
            fn $f(self, b: W<R>) -> W<R> {
                let mut o = self.0;
                for l in 0..L {
                    o[l] = o[l] $op b.0[l];
                }
                W(o)
            }
        }
        impl<R: Real> $tr<R> for W<R> {
            type Output = W<R>;
            #[inline(always)]
            fn $f(self, b: R) -> W<R> {
                let mut o = self.0;
                for l in 0..L {
                    o[l] = o[l] $op b;
                }
                W(o)
            }
        }
        impl<R: Real> $atr for W<R> {
            #[inline(always)]
            fn $af(&mut self, b: W<R>) {
                *self = *self $op b;
            }
        }
    };
}
binop!(Add, add, +, AddAssign, add_assign);
binop!(Sub, sub, -, SubAssign, sub_assign);
binop!(Mul, mul, *, MulAssign, mul_assign);
binop!(Div, div, /, DivAssign, div_assign);

impl<R: Real> Neg for W<R> {
    type Output = W<R>;
    #[inline(always)]
    fn neg(self) -> W<R> {
        self.map(|x| -x)
    }
}

/// A 3-vector of lanes.
pub type V3<R> = [W<R>; 3];

// The kernel maps and builds its small arrays with the helpers below, not with `[T; N]::map`
// or `std::array::from_fn`: those reach the closure through several generic layers, and
// whether LLVM inlines them all changes with how the crate happens to fall into codegen
// units. Once, a change elsewhere in the crate left `map` out of line in the per-edge loop,
// a call for each edge and step, and the paper step ran 17% slower.

/// `a.map(f)`, always inlined.
#[inline(always)]
pub fn each<T: Copy, U: Copy + Default, const N: usize>(a: [T; N], f: impl Fn(T) -> U) -> [U; N] {
    let mut o = [U::default(); N];
    for i in 0..N {
        o[i] = f(a[i]);
    }
    o
}
/// `std::array::from_fn(f)`, always inlined.
#[inline(always)]
pub fn build<U: Copy + Default, const N: usize>(f: impl Fn(usize) -> U) -> [U; N] {
    let mut o = [U::default(); N];
    for (i, x) in o.iter_mut().enumerate() {
        *x = f(i);
    }
    o
}
/// e^x per lane of each of N values for x ≤ 0 ([`Fast::fast_exp_nonpos`]) in one loop over
/// the lanes, so that the N polynomials' chains interleave: the same bits as N calls. Its own
/// loop, not `exp_expm1_nonpos_each(x).0`: that form gave the f32 group loop 46 more
/// instructions and measured 2-4% slower (the same bits).
#[inline(always)]
pub fn exp_nonpos_each<R: Fast, const N: usize>(x: [W<R>; N]) -> [W<R>; N] {
    let mut o = x;
    for l in 0..L {
        for j in 0..N {
            o[j].0[l] = R::fast_exp_nonpos(x[j].0[l]);
        }
    }
    o
}
/// (e^x, e^x − 1) per lane of each of N values ([`Fast::exp_expm1_nonpos`]), in one loop as
/// [`exp_nonpos_each`].
#[inline(always)]
pub fn exp_expm1_nonpos_each<R: Fast, const N: usize>(x: [W<R>; N]) -> ([W<R>; N], [W<R>; N]) {
    let (mut e, mut m) = (x, x);
    for l in 0..L {
        for j in 0..N {
            (e[j].0[l], m[j].0[l]) = R::exp_expm1_nonpos(x[j].0[l]);
        }
    }
    (e, m)
}
/// Every lane of an f64 value in precision R.
#[inline(always)]
pub fn of_f64<R: Real>(x: W<f64>) -> W<R> {
    let mut o = W::zero();
    for l in 0..L {
        o.0[l] = R::of(x.0[l]);
    }
    o
}
/// A constant 3-vector in every lane.
#[inline(always)]
pub fn splat3<R: Real>(a: [R; 3]) -> V3<R> {
    [W::splat(a[0]), W::splat(a[1]), W::splat(a[2])]
}
/// −a.
#[inline(always)]
pub fn neg3<R: Real>(a: V3<R>) -> V3<R> {
    [-a[0], -a[1], -a[2]]
}

/// a + b.
#[inline(always)]
pub fn add3<R: Real>(a: V3<R>, b: V3<R>) -> V3<R> {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// a − b.
#[inline(always)]
pub fn sub3<R: Real>(a: V3<R>, b: V3<R>) -> V3<R> {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// s · a.
#[inline(always)]
pub fn scale3<R: Real>(a: V3<R>, s: W<R>) -> V3<R> {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// a · b.
#[inline(always)]
pub fn dot3<R: Real>(a: V3<R>, b: V3<R>) -> W<R> {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// ‖a‖.
#[inline(always)]
pub fn norm3<R: Real>(a: V3<R>) -> W<R> {
    dot3(a, a).sqrt()
}
/// `if c { a } else { b }` per lane, per component.
#[inline(always)]
pub fn select3<R: Fast>(c: Mask, a: V3<R>, b: V3<R>) -> V3<R> {
    [
        select(c, a[0], b[0]),
        select(c, a[1], b[1]),
        select(c, a[2], b[2]),
    ]
}

/// Branch-free selection and the exponential, per precision.
///
/// Every polynomial here (the exponential, the atan and sin/cos kernels, the logarithms) and
/// the sin/cos reduction are evaluated with `mul_add`, one rounding per multiply and add: the
/// FMA instruction in the AVX2 and AVX-512 builds and on aarch64, libm's correctly rounded
/// `fma` in the x86-64 baseline build (slower there, but the same bits; docs/performance.md,
/// "Fused multiply-adds in the polynomials").
pub trait Fast: Real {
    /// Whether the step computes two obstacles side by side (`step::obstacle_pushes`). A 16-lane
    /// f32 value is two AVX2 registers, so one obstacle's chain of latency (a root, two
    /// divisions, two exponentials) leaves the pipes idle and a second one fills them; an f64
    /// value is four, already enough side by side, and a second obstacle only adds spills
    /// (docs/performance.md, "Two obstacles side by side").
    const SIDE_BY_SIDE: bool;
    /// `if m { a } else { b }` for a mask word m (all ones or all zeros), written as
    /// `(a & m) | (b & !m)` on the bits. An `if` would let LLVM sink the computation of one side
    /// into a branch, which keeps the whole chain scalar; a blend stays a `select` and vectorizes.
    fn blend(m: u32, a: Self, b: Self) -> Self;
    /// (e^x, e^x − 1) for x ≤ 0 (x > 0 is taken as 0, giving (1, 0)), from one range reduction
    /// x = n ln2 + r: e^x = 2^n e^r with e^r a polynomial, and e^x − 1 = 2^n (e^r − 1) + (2^n − 1)
    /// with e^r − 1 the same polynomial before its leading 1, so accurate near 0 without a
    /// series of its own. Within 2 ulp (f32; 4 for f64) of the correctly rounded values where
    /// e^x is a normal number; below that e^x is rounded from 2^−126 (2^−1022) · e^r or 0 (flush
    /// to zero) instead of an accurate subnormal, and e^x − 1 is −1. NaN stays NaN.
    ///
    /// What g and the aux factor need: their arguments are ≤ 0 wherever the result is used (the
    /// step selects v_sat where d ≤ d_min), which spares the general exponential's overflow and
    /// subnormal handling (one scale factor instead of two, no final selects).
    fn exp_expm1_nonpos(x: Self) -> (Self, Self);
    /// A bound at and below which [`Fast::exp_expm1_nonpos`] gives exactly (+0, −1): its 2^n is
    /// 0 there (a test holds it from the bound down to −∞).
    const EXP_IS_ZERO_AT_MOST: Self;
    /// e^x for x ≤ 0: the first of [`Fast::exp_expm1_nonpos`].
    #[inline(always)]
    fn fast_exp_nonpos(x: Self) -> Self {
        Self::exp_expm1_nonpos(x).0
    }
    /// atan(x) for |x| ≤ tan(π/8), a polynomial (Cephes).
    fn atan_kernel(x: Self) -> Self;
    /// (sin r, cos r) for |r| ≤ π/4, Taylor polynomials (remainder below the precision).
    fn sin_cos_kernel(r: Self) -> (Self, Self);
    /// x rounded to the nearest integer (|x| < 2^22 in f32, 2^51 in f64), as a float and as the
    /// integer's low bits, from the bits of x + 1.5·2^p (no libm call).
    fn round_split(x: Self) -> (Self, u32);
    /// π/2 in three parts (Cody–Waite: q·P1 exact for the q [`Fast::fast_sin_cos`] meets).
    const PIO2: [Self; 3];
    /// [`crate::model::rng::normal_pair`] of two Threefry words in this precision: Box–Muller,
    /// (r cos θ, r sin θ) with r = √(−2 ln u1), θ = 2π u2, the uniforms of the words' top 24
    /// bits. In f64 with [`fast_ln64`] and [`Fast::fast_sin_cos`]; in f32 with an f32 logarithm
    /// and θ reduced to its quarter turn in integers (exact), so the f32 lanes draw at the f32
    /// width. Both within a few ulp of the scalar normals (a test).
    fn normal_pair_words(w0: u32, w1: u32) -> (Self, Self);
    /// atan(y/x) over (−π, π] with the quadrant of (x, y), as `f64::atan2` (0 at the origin):
    /// branch-free, within a few ulp (tests below).
    #[inline(always)]
    fn fast_atan2(y: Self, x: Self) -> Self {
        let (ax, ay) = (x.abs(), y.abs());
        let (hi, lo) = (ax.max(ay), ax.min(ay));
        let zero = Self::zero();
        // t = lo/hi ∈ [0, 1]; above tan(π/8) reduced by atan t = π/4 + atan((t − 1)/(t + 1)),
        // that is (lo − hi)/(lo + hi): one division either way.
        let big = lo > Self::of(TAN_PI_8) * hi;
        let (num, den) = (
            Self::blend(mask(big), lo - hi, lo),
            Self::blend(mask(big), lo + hi, hi),
        );
        let r = Self::blend(mask(hi > zero), num / den, zero);
        let a = Self::atan_kernel(r);
        let a = Self::blend(mask(big), Self::of(std::f64::consts::FRAC_PI_4) + a, a);
        // The octant, then the quadrant, then the sign of y (atan2(±0, x < 0) = ±π).
        let a = Self::blend(mask(ay > ax), Self::of(std::f64::consts::FRAC_PI_2) - a, a);
        // Bitwise, not short-circuit: a branch per lane keeps LLVM from vectorizing the lanes.
        let left = (x < zero) | ((x == zero) & x.is_sign_negative());
        let a = Self::blend(mask(left), Self::of(std::f64::consts::PI) - a, a);
        Self::blend(mask(y.is_sign_negative()), -a, a)
    }
    /// (sin x, cos x): x = q·π/2 + r, |r| ≤ π/4, the kernel on r and the quadrant q mod 4.
    /// Within a few ulp for |x| up to about 1e5 (the steps need |x| ≤ π and small angles).
    #[inline(always)]
    fn fast_sin_cos(x: Self) -> (Self, Self) {
        let (q, qi) = Self::round_split(x * Self::of(std::f64::consts::FRAC_2_PI));
        let r = (-q).mul_add(
            Self::PIO2[2],
            (-q).mul_add(Self::PIO2[1], (-q).mul_add(Self::PIO2[0], x)),
        );
        let (s, c) = Self::sin_cos_kernel(r);
        let swap = qi & 1 != 0;
        let (s1, c1) = (Self::blend(mask(swap), c, s), Self::blend(mask(swap), s, c));
        // q mod 4: 0 (s, c), 1 (c, −s), 2 (−s, −c), 3 (−c, s).
        let neg_s = qi & 2 != 0;
        let neg_c = (qi.wrapping_add(1)) & 2 != 0;
        (
            Self::blend(mask(neg_s), -s1, s1),
            Self::blend(mask(neg_c), -c1, c1),
        )
    }
}

/// tan(π/8): where [`Fast::fast_atan2`] switches to atan t = π/4 + atan((t − 1)/(t + 1)).
const TAN_PI_8: f64 = 0.414_213_562_373_095_05;

/// A mask word (all ones or all zeros) of a condition.
#[inline(always)]
fn mask(b: bool) -> u32 {
    u32::from(b).wrapping_neg()
}

// The polynomial coefficients keep their published digits.
#[allow(clippy::excessive_precision)]
impl Fast for f32 {
    const SIDE_BY_SIDE: bool = true;
    const PIO2: [f32; 3] = [1.570_312_5, 4.837_513e-4, 7.549_79e-8];

    #[inline(always)]
    fn atan_kernel(x: f32) -> f32 {
        // Cephes atanf, |x| ≤ tan(π/8).
        let z = x * x;
        let p = 8.053_744_5e-2f32
            .mul_add(z, -1.387_768_6e-1)
            .mul_add(z, 1.997_771_1e-1)
            .mul_add(z, -3.333_295e-1);
        (p * z).mul_add(x, x)
    }

    #[inline(always)]
    fn sin_cos_kernel(r: f32) -> (f32, f32) {
        // Cephes sinf and cosf on |r| ≤ π/4: r + r³ S(r²) and 1 − r²/2 + r⁴ C(r²), each of
        // degree 2 (a Taylor series needs degree 5 and 6 for the same error).
        let z = r * r;
        let ps = (-1.951_529_589_1e-4f32)
            .mul_add(z, 8.332_160_873_6e-3)
            .mul_add(z, -1.666_665_461_1e-1);
        let pc = 2.443_315_711_809_948e-5f32
            .mul_add(z, -1.388_731_625_493_765e-3)
            .mul_add(z, 4.166_664_568_298_827e-2);
        ((ps * z).mul_add(r, r), (pc * z).mul_add(z, -0.5 * z) + 1.0)
    }

    #[inline(always)]
    fn normal_pair_words(w0: u32, w1: u32) -> (f32, f32) {
        // u1 ∈ [2^−24, 1], exact.
        let u1 = 1.0 - (w0 >> 8) as f32 * (1.0 / 16_777_216.0);
        let r = (-2.0 * ln32(u1)).sqrt();
        // θ = 2π u2 = (k + f)·π/2: t = (w1 >> 8)·2^−22 quarter turns, k = t rounded (half up),
        // f = t − k ∈ [−1/2, 1/2) in integers, so φ = f·π/2 ∈ [−π/4, π/4) is rounded once.
        let m = w1 >> 8;
        let k = (m + (1 << 21)) >> 22;
        let f = (m as i32 - (k << 22) as i32) as f32 * (1.0 / 4_194_304.0);
        let (s, c) = f32::sin_cos_kernel(f * std::f32::consts::FRAC_PI_2);
        // k mod 4: (cos θ, sin θ) = 0 (c, s), 1 (−s, c), 2 (−c, −s), 3 (s, −c).
        let swap = k & 1 != 0;
        let (cq, sq) = (Self::blend(mask(swap), s, c), Self::blend(mask(swap), c, s));
        let neg_c = (k.wrapping_add(1)) & 2 != 0;
        let neg_s = k & 2 != 0;
        (
            r * Self::blend(mask(neg_c), -cq, cq),
            r * Self::blend(mask(neg_s), -sq, sq),
        )
    }

    #[inline(always)]
    fn round_split(x: f32) -> (f32, u32) {
        const MAGIC: f32 = 12_582_912.0;
        let t = x + MAGIC;
        (t - MAGIC, t.to_bits().wrapping_sub(MAGIC.to_bits()))
    }

    #[inline(always)]
    fn blend(m: u32, a: f32, b: f32) -> f32 {
        f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
    }

    // x ≤ −89 clamps to [−103.97, −89], n ≤ −128 and a biased exponent n + 127 < 0.
    const EXP_IS_ZERO_AT_MOST: f32 = -89.0;
    #[inline(always)]
    fn exp_expm1_nonpos(x: f32) -> (f32, f32) {
        // x = n ln2 + r, |r| ≤ ln2/2; n read from the bits of x·log2e + 1.5·2^23 (round to nearest).
        const MAGIC: f32 = 12_582_912.0;
        // NaN stays NaN through clamp; below −103.97 the biased exponent is ≤ 0 anyway.
        let xc = x.clamp(-103.972_08, 0.0);
        let t = xc.mul_add(std::f32::consts::LOG2_E, MAGIC);
        let n = t - MAGIC;
        let ni = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
        let r = (-n).mul_add(-2.121_944_4e-4, (-n).mul_add(0.693_359_4, xc));
        // Cephes expf polynomial 1 + r + r² P(r), P of degree 5 evaluated by Estrin's scheme
        // (three independent pairs, then two levels) rather than Horner's: the step is bound by
        // the latency of such chains, not by the number of operations.
        let r2 = r * r;
        let r4 = r2 * r2;
        let p01 = 1.666_666_5e-1f32.mul_add(r, 0.5);
        let p23 = 8.333_452e-3f32.mul_add(r, 4.166_579_6e-2);
        let p45 = 1.987_569_1e-4f32.mul_add(r, 1.398_199_9e-3);
        let poly = r4.mul_add(p45, r2.mul_add(p23, p01));
        let p = r2.mul_add(poly, 1.0 + r);
        // 2^n for n ≥ −126; a biased exponent ≤ 0 (n < −126, a subnormal result) gives 0.
        let scale = f32::from_bits(((ni + 127).max(0) as u32) << 23);
        let em1_r = r2.mul_add(poly, r);
        (p * scale, scale.mul_add(em1_r, scale - 1.0))
    }
}

// The polynomial coefficients keep their published digits.
#[allow(clippy::excessive_precision)]
impl Fast for f64 {
    const SIDE_BY_SIDE: bool = false;
    #[inline(always)]
    fn normal_pair_words(w0: u32, w1: u32) -> (f64, f64) {
        let u1 = 1.0 - f64::from(w0 >> 8) * (1.0 / 16_777_216.0);
        let u2 = f64::from(w1 >> 8) * (1.0 / 16_777_216.0);
        let r = (-2.0 * fast_ln64(u1)).sqrt();
        let (s, c) = f64::fast_sin_cos(std::f64::consts::TAU * u2);
        (r * c, r * s)
    }

    const PIO2: [f64; 3] = [
        1.570_796_251_296_997_070_31,
        7.549_789_415_861_596_353_36e-8,
        5.390_302_858_158_119_052_90e-15,
    ];

    #[inline(always)]
    fn atan_kernel(x: f64) -> f64 {
        // Hart & Cheney, Computer Approximations (1968), ATAN 5077 (19.56 digits on
        // |x| ≤ tan(π/8)): x · P(x²)/Q(x²).
        const P: [f64; 5] = [
            16.153_641_298_223_022_826_2,
            268.425_481_955_039_737_941_41,
            1_153.029_351_540_485_011_542_813_6,
            1_780.406_316_433_196_971_054_645_87,
            896.785_974_036_638_619_599_874_88,
        ];
        const Q: [f64; 5] = [
            58.956_970_508_444_622_227_91,
            536.265_374_031_215_315_104_235,
            1_666.783_814_881_633_718_452_179_8,
            2_079.334_974_445_409_812_872_759_26,
            896.785_974_036_638_619_624_811_62,
        ];
        let z = x * x;
        let p = P[0]
            .mul_add(z, P[1])
            .mul_add(z, P[2])
            .mul_add(z, P[3])
            .mul_add(z, P[4]);
        let q = (z + Q[0])
            .mul_add(z, Q[1])
            .mul_add(z, Q[2])
            .mul_add(z, Q[3])
            .mul_add(z, Q[4]);
        x * (p / q)
    }

    #[inline(always)]
    fn sin_cos_kernel(r: f64) -> (f64, f64) {
        // fdlibm's __kernel_sin and __kernel_cos (minimax on |r| ≤ π/4, errors below 2^−58):
        // r + r³ S(r²) and 1 − r²/2 + r⁴ C(r²), each of degree 5 (a Taylor series needed 10).
        const S: [f64; 6] = [
            -1.666_666_666_666_663_243_48e-1,
            8.333_333_333_322_489_461_24e-3,
            -1.984_126_982_985_794_931_34e-4,
            2.755_731_370_707_006_767_89e-6,
            -2.505_076_025_340_686_341_95e-8,
            1.589_690_995_211_550_102_21e-10,
        ];
        const C: [f64; 6] = [
            4.166_666_666_666_660_190_37e-2,
            -1.388_888_888_887_410_957_49e-3,
            2.480_158_728_947_672_941_78e-5,
            -2.755_731_435_139_066_330_35e-7,
            2.087_572_321_298_174_827_90e-9,
            -1.135_964_755_778_819_482_65e-11,
        ];
        let z = r * r;
        let ps = S[5]
            .mul_add(z, S[4])
            .mul_add(z, S[3])
            .mul_add(z, S[2])
            .mul_add(z, S[1])
            .mul_add(z, S[0]);
        let pc = C[5]
            .mul_add(z, C[4])
            .mul_add(z, C[3])
            .mul_add(z, C[2])
            .mul_add(z, C[1])
            .mul_add(z, C[0]);
        ((r * z).mul_add(ps, r), (z * z).mul_add(pc, 1.0 - 0.5 * z))
    }

    #[inline(always)]
    fn round_split(x: f64) -> (f64, u32) {
        const MAGIC: f64 = 6_755_399_441_055_744.0;
        let t = x + MAGIC;
        (
            t - MAGIC,
            (t.to_bits() as u32).wrapping_sub(MAGIC.to_bits() as u32),
        )
    }

    #[inline(always)]
    fn blend(m: u32, a: f64, b: f64) -> f64 {
        let m = i64::from(m as i32) as u64;
        f64::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
    }

    // x ≤ −710 clamps to [−745.2, −710], n ≤ −1024 and a biased exponent n + 1023 < 0.
    const EXP_IS_ZERO_AT_MOST: f64 = -710.0;
    #[inline(always)]
    fn exp_expm1_nonpos(x: f64) -> (f64, f64) {
        const MAGIC: f64 = 6_755_399_441_055_744.0;
        const LN2_HI: f64 = 6.931_471_803_691_238e-1;
        const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
        let xc = x.clamp(-745.2, 0.0);
        let t = xc.mul_add(std::f64::consts::LOG2_E, MAGIC);
        let n = t - MAGIC;
        let ni = (t.to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64);
        let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, xc));
        // e^r − 1 = r · P(r), P of degree 10 near-minimax for (e^r − 1)/r on |r| ≤ ln2/2
        // (Chebyshev fit, relative error 2.4e-17 with the coefficients rounded to f64; the
        // Taylor series needed degree 12 for the same).
        const P: [f64; 10] = [
            0.500_000_000_000_000_6,
            0.166_666_666_666_666_7,
            0.041_666_666_666_573_066,
            0.008_333_333_333_326_136,
            0.001_388_888_893_251_478,
            0.000_198_412_698_748_206_27,
            2.480_150_431_378_554e-5,
            2.755_725_540_020_642_2e-6,
            2.762_637_106_569_635_4e-7,
            2.510_521_700_472_074_5e-8,
        ];
        // Estrin's scheme (pairs, then r², r⁴, r⁸ levels): the chain is 5 deep, not 11.
        let (r2, r4) = (r * r, r * r * (r * r));
        let r8 = r4 * r4;
        let q0 = P[0].mul_add(r, 1.0);
        let q1 = P[2].mul_add(r, P[1]);
        let q2 = P[4].mul_add(r, P[3]);
        let q3 = P[6].mul_add(r, P[5]);
        let q4 = P[8].mul_add(r, P[7]);
        let s0 = q1.mul_add(r2, q0);
        let s1 = q3.mul_add(r2, q2);
        let s2 = P[9].mul_add(r2, q4);
        let em1_r = r * s2.mul_add(r8, s1.mul_add(r4, s0));
        let scale = f64::from_bits(((ni + 1023).max(0) as u64) << 52);
        ((1.0 + em1_r) * scale, scale.mul_add(em1_r, scale - 1.0))
    }
}

/// ln x for a normal positive f64, branch-free: x = m·2^e with m ∈ [√½, √2), ln m = 2 atanh s,
/// s = (m − 1)/(m + 1) (|s| ≤ 0.172), by fdlibm's minimax polynomial (below).
#[allow(clippy::excessive_precision)]
#[inline(always)]
pub fn fast_ln64(x: f64) -> f64 {
    let bits = x.to_bits();
    let e = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let big = m > std::f64::consts::SQRT_2;
    let m = f64::blend(mask(big), m * 0.5, m);
    let e = (e + i64::from(big)) as f64;
    // ln m = 2 atanh s = 2s + s R(s²), s = (m − 1)/(m + 1) ∈ [−0.172, 0.172]; R is fdlibm's
    // minimax polynomial of degree 7 (error below 2^−58; the atanh series needed 11 terms).
    const LG: [f64; 7] = [
        6.666_666_666_666_735_130e-1,
        3.999_999_999_940_941_908e-1,
        2.857_142_874_366_239_149e-1,
        2.222_219_843_214_978_396e-1,
        1.818_357_216_161_805_012e-1,
        1.531_383_769_920_937_332e-1,
        1.479_819_860_511_658_591e-1,
    ];
    let s = (m - 1.0) / (m + 1.0);
    let z = s * s;
    let r = z * LG[6]
        .mul_add(z, LG[5])
        .mul_add(z, LG[4])
        .mul_add(z, LG[3])
        .mul_add(z, LG[2])
        .mul_add(z, LG[1])
        .mul_add(z, LG[0]);
    e.mul_add(std::f64::consts::LN_2, s.mul_add(r, 2.0 * s))
}

/// ln x for a normal positive f32 x ([`fast_ln64`]'s form: x = 2^e m, m ∈ [√½, √2), ln m =
/// 2s + s R(s²) with s = (m − 1)/(m + 1) and R of degree 4, FreeBSD's `e_logf.c` minimax
/// coefficients, error below 2^−34).
#[inline(always)]
pub fn ln32(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m > std::f32::consts::SQRT_2;
    let m = f32::blend(mask(big), m * 0.5, m);
    let e = (e + i32::from(big)) as f32;
    // The published digits of e_logf.c's hex constants (each exactly an f32).
    #[allow(clippy::excessive_precision)]
    const LG: [f32; 4] = [0.666_666_627, 0.400_009_722, 0.284_987_867, 0.242_790_788];
    let s = (m - 1.0) / (m + 1.0);
    let z = s * s;
    let r = z * LG[3].mul_add(z, LG[2]).mul_add(z, LG[1]).mul_add(z, LG[0]);
    e.mul_add(std::f32::consts::LN_2, s.mul_add(r, 2.0 * s))
}

/// [`crate::model::rng::normal_pair`] of every lane's two words in the lanes' precision
/// ([`Fast::normal_pair_words`]: the scalar normals to a few ulp of f64, or of f32).
#[inline(always)]
pub fn normal_pairs<R: Fast>(w0: &[u32; L], w1: &[u32; L]) -> (W<R>, W<R>) {
    let (mut a, mut b) = ([R::zero(); L], [R::zero(); L]);
    for l in 0..L {
        (a[l], b[l]) = R::normal_pair_words(w0[l], w1[l]);
    }
    (W(a), W(b))
}

impl<R: Fast> W<R> {
    /// atan2(self, x) per lane ([`Fast::fast_atan2`]). Where every lane's (x, y) lies within
    /// π/8 of the positive x axis (x > 0, |y| ≤ tan(π/8)·x, as `fast_atan2` decides it), the
    /// octant and quadrant fix-ups all pass their input through, so only the kernel on |y|/x and
    /// the sign of y are computed: the same operations on the same values, the same bits (a
    /// test holds both paths to each other). A bank-to-turn step's flight path and heading error
    /// are there most of the time.
    #[inline(always)]
    pub fn atan2(self, x: Self) -> Self {
        let ay = self.abs();
        let near = x.gt(Self::zero()).and(ay.le(x * Self::splat(R::of(TAN_PI_8))));
        if near.all() {
            self.zip(ay / x, |y, r| {
                let a = R::atan_kernel(r);
                R::blend(mask(y.is_sign_negative()), -a, a)
            })
        } else {
            self.zip(x, R::fast_atan2)
        }
    }
    /// (sin x, cos x) per lane ([`Fast::fast_sin_cos`]). Where every lane's quadrant is 0
    /// (|x·2/π| ≤ 0.5, which the reduction's round-to-nearest-even maps to q = 0), the reduction
    /// is x itself and the quadrant's swaps and signs pass the kernel's values through, so the
    /// kernel alone gives the same bits (a test holds both paths to each other). A bank-to-turn
    /// step's bank and its turns of flight path and heading are there whenever the limits are
    /// below 45°.
    #[inline(always)]
    pub fn sin_cos(self) -> (Self, Self) {
        let v = self * Self::splat(R::of(std::f64::consts::FRAC_2_PI));
        if v.abs().le(Self::splat(R::of(0.5))).all() {
            self.map2(R::sin_cos_kernel)
        } else {
            self.map2(R::fast_sin_cos)
        }
    }
    /// Element-wise map to two results.
    #[inline(always)]
    fn map2(self, f: impl Fn(R) -> (R, R)) -> (Self, Self) {
        let (mut a, mut b) = (self.0, self.0);
        for l in 0..L {
            (a[l], b[l]) = f(self.0[l]);
        }
        (W(a), W(b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps32(a: f32, b: f32) -> f64 {
        if a == b {
            return 0.0;
        }
        f64::from((a - b).abs()) / f64::from(f32::EPSILON * b.abs().max(f32::MIN_POSITIVE))
    }

    #[test]
    fn exp_nonpos_within_2_ulp_of_libm_for_normal_results_and_flushes_the_rest() {
        let mut worst = 0.0f64;
        for k in -87_300..=0 {
            let x = k as f32 * 1e-3 - 0.000_37;
            let exact = f64::from(x).exp() as f32;
            let got = <f32 as Fast>::fast_exp_nonpos(x);
            assert!(ulps32(got, exact) <= 2.0, "x {x}: {got} vs {exact}");
            worst = worst.max(ulps32(got, exact));
        }
        println!("exp_nonpos f32: worst {worst} ulp");
        // Subnormal results: p · 2^−126 where n = −126 rounds them, 0 below.
        let edge = <f32 as Fast>::fast_exp_nonpos(-87.5);
        assert!(edge > 0.0 && edge < f32::MIN_POSITIVE, "{edge}");
        for x in [-88.8f32, -95.0, -103.0, -200.0, f32::NEG_INFINITY] {
            assert_eq!(<f32 as Fast>::fast_exp_nonpos(x), 0.0, "x {x}: flushes to 0");
        }
        assert_eq!(<f32 as Fast>::fast_exp_nonpos(0.0), 1.0);
        assert_eq!(<f32 as Fast>::fast_exp_nonpos(5.0), 1.0, "x > 0 is taken as 0");
        assert!(<f32 as Fast>::fast_exp_nonpos(f32::NAN).is_nan());
        for k in -708_000..=0 {
            let x = k as f64 * 1e-3 - 3.7e-7;
            let (got, want) = (<f64 as Fast>::fast_exp_nonpos(x), x.exp());
            let u = (got - want).abs() / (f64::EPSILON * want.abs());
            assert!(u <= 4.0, "x {x}: {got} vs {want}: {u} ulp");
        }
        for x in [-709.0f64, -745.0, -800.0, f64::NEG_INFINITY] {
            assert_eq!(<f64 as Fast>::fast_exp_nonpos(x), 0.0, "x {x}");
        }
        assert_eq!(<f64 as Fast>::fast_exp_nonpos(3.0), 1.0);
        assert!(<f64 as Fast>::fast_exp_nonpos(f64::NAN).is_nan());
    }

    /// The polynomials' `mul_add` rounds once, in this (baseline) build as in the AVX2 and
    /// AVX-512 ones: (1 + 2^−k)² − (1 + 2^−(k−1)) is exactly 2^−2k fused and 0 as a product
    /// rounded before the add. Unfused anywhere, the builds' bits would part (the ISA test in
    /// `lanes` compares them where the CPU has them).
    #[test]
    fn mul_add_rounds_once() {
        let a32 = 1.0 + 2f32.powi(-12);
        let (a32, c32) = (std::hint::black_box(a32), -(1.0 + 2f32.powi(-11)));
        assert_eq!(a32 * a32 + c32, 0.0, "f32 product rounded first");
        assert_eq!(a32.mul_add(a32, c32), 2f32.powi(-24), "f32 mul_add fused");
        let a64 = std::hint::black_box(1.0 + 2f64.powi(-27));
        let c64 = -(1.0 + 2f64.powi(-26));
        assert_eq!(a64 * a64 + c64, 0.0, "f64 product rounded first");
        assert_eq!(a64.mul_add(a64, c64), 2f64.powi(-54), "f64 mul_add fused");
    }

    /// Every x ≤ EXP_IS_ZERO_AT_MOST gives exactly (+0, −1), and the bound is not far below
    /// where that starts (so the far obstacle's shortcut is taken where it can be).
    fn exp_is_zero_at_most<R: Fast>(start_of_zero: f64) {
        let bound = R::EXP_IS_ZERO_AT_MOST;
        let mut x = bound;
        let mut xs = vec![bound, bound.next_down(), R::neg_infinity(), R::min_value()];
        for _ in 0..200_000 {
            xs.push(x);
            x = x - R::of(0.003) + x * R::of(1e-7);
        }
        for x in xs {
            let (e, m) = R::exp_expm1_nonpos(x);
            assert!(
                e == R::zero() && e.is_sign_positive() && m == -R::one(),
                "{} x {x}: ({e}, {m})",
                R::NAME
            );
        }
        // The bound is at or below where 0 starts, and within 2 of it; 1 above that start the
        // result is not 0.
        assert!(
            bound.f64() <= start_of_zero,
            "{}: the bound is above where 0 starts",
            R::NAME
        );
        assert!(
            start_of_zero - bound.f64() < 2.0,
            "{}: the bound is far below 0's start",
            R::NAME
        );
        assert!(R::exp_expm1_nonpos(R::of(start_of_zero + 1.0)).0 > R::zero());
    }

    #[test]
    fn exp_expm1_nonpos_is_exactly_plus_zero_and_minus_one_at_and_below_its_bound() {
        // 2^n is 0 from n = −127 (f32) and n = −1023 (f64): x·log2 e below −126.5 and −1022.5.
        exp_is_zero_at_most::<f32>(-126.5 * std::f64::consts::LN_2);
        exp_is_zero_at_most::<f64>(-1022.5 * std::f64::consts::LN_2);
    }

    #[test]
    fn expm1_nonpos_is_relative_accurate_near_zero_and_far() {
        let mut worst = 0.0f64;
        for k in -120_000..=0 {
            let x = k as f32 * 1e-4 - 1e-7;
            let (e, m) = <f32 as Fast>::exp_expm1_nonpos(x);
            assert_eq!(e, <f32 as Fast>::fast_exp_nonpos(x));
            let exact = f64::from(x).exp_m1() as f32;
            assert!(ulps32(m, exact) <= 3.0, "x {x}: {m} vs {exact}");
            worst = worst.max(ulps32(m, exact));
        }
        println!("expm1 f32 on [-12, 0]: worst {worst} ulp");
        for x in [-1e-30f32, -1e-10, -3e-4] {
            let m = <f32 as Fast>::exp_expm1_nonpos(x).1;
            assert!(ulps32(m, f64::from(x).exp_m1() as f32) <= 1.0, "x {x}: {m}");
        }
        assert_eq!(<f32 as Fast>::exp_expm1_nonpos(-50.0).1, -1.0);
        assert_eq!(<f32 as Fast>::exp_expm1_nonpos(-200.0).1, -1.0);
        assert_eq!(
            <f32 as Fast>::exp_expm1_nonpos(2.0),
            (1.0, 0.0),
            "x > 0 is taken as 0"
        );
        let mut worst = 0.0f64;
        for k in -400_000..=0 {
            let x = k as f64 * 1e-4 - 3.7e-9;
            let (e, m) = <f64 as Fast>::exp_expm1_nonpos(x);
            assert_eq!(e, <f64 as Fast>::fast_exp_nonpos(x));
            let want = x.exp_m1();
            let u = (m - want).abs() / (f64::EPSILON * want.abs());
            assert!(u <= 4.0, "x {x}: {m} vs {want}: {u} ulp");
            worst = worst.max(u);
        }
        println!("expm1 f64 on [-40, 0]: worst {worst} ulp");
        assert_eq!(<f64 as Fast>::exp_expm1_nonpos(-800.0).1, -1.0);
    }

    #[test]
    fn atan2_and_sin_cos_are_within_a_few_ulp_of_libm() {
        // atan2 over every direction and scale, the axes and the origin; sin and cos over
        // [−8π, 8π] (the steps need |x| ≤ π and small angles) and at multiples of π/2. Errors in
        // ulp of the result (of 1 for sin and cos, whose values cross zero).
        let (mut w32, mut w64, mut s32, mut s64) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let ulp64 = |a: f64, b: f64| (a - b).abs() / (f64::EPSILON * b.abs().max(f64::MIN_POSITIVE));
        for k in 0..20_000 {
            let ang = -std::f64::consts::PI + k as f64 * std::f64::consts::TAU / 20_000.0;
            for r in [1e-3, 0.7, 39.0, 1e6] {
                let (x, y) = (r * ang.cos(), r * ang.sin());
                w64 = w64.max(ulp64(<f64 as Fast>::fast_atan2(y, x), y.atan2(x)));
                let (x, y) = (x as f32, y as f32);
                let want = f64::from(y).atan2(f64::from(x)) as f32;
                w32 = w32.max(ulps32(<f32 as Fast>::fast_atan2(y, x), want));
            }
            let x = ang * 8.0 + 1e-4;
            let (s, c) = <f64 as Fast>::fast_sin_cos(x);
            s64 = s64.max((s - x.sin()).abs().max((c - x.cos()).abs()) / f64::EPSILON);
            let xf = x as f32;
            let (s, c) = <f32 as Fast>::fast_sin_cos(xf);
            let (ws, wc) = (f64::from(xf).sin(), f64::from(xf).cos());
            s32 = s32.max((f64::from(s) - ws).abs().max((f64::from(c) - wc).abs()) / f64::from(f32::EPSILON));
        }
        println!("atan2 f32 {w32} ulp, f64 {w64} ulp; sin/cos f32 {s32} ulp, f64 {s64} ulp");
        assert!(w32 <= 3.0 && w64 <= 4.0, "atan2: f32 {w32}, f64 {w64} ulp");
        assert!(s32 <= 2.0 && s64 <= 2.0, "sin/cos: f32 {s32}, f64 {s64} ulp of 1");
        // The axes, the origin and the signs of zero, as f64::atan2 takes them.
        for (y, x) in [
            (0.0, 0.0),
            (-0.0, 0.0),
            (0.0, -0.0),
            (-0.0, -0.0),
            (1.0, 0.0),
            (-1.0, 0.0),
            (0.0, -1.0),
            (-0.0, -1.0),
            (0.0, 1.0),
            (3.0, 3.0),
        ] {
            let (g, w) = (<f64 as Fast>::fast_atan2(y, x), f64::atan2(y, x));
            assert!(
                ulp64(g, w) <= 1.0 && g.is_sign_negative() == w.is_sign_negative(),
                "atan2({y}, {x}): {g} vs {w}"
            );
        }
        for q in -8..=8 {
            let x = f64::from(q) * std::f64::consts::FRAC_PI_2;
            let (s, c) = <f64 as Fast>::fast_sin_cos(x);
            assert!(
                (s - x.sin()).abs() < 4.0 * f64::EPSILON && (c - x.cos()).abs() < 4.0 * f64::EPSILON,
                "{q}·π/2"
            );
        }
    }

    /// `W::atan2` and `W::sin_cos` take their short paths when every lane allows it; those must
    /// give the general paths' bits. Each value is put in every lane (the short path where it
    /// qualifies) and compared with the per-lane function, at and around the boundaries.
    fn short_paths_give_the_general_bits<R: Fast>(bits: fn(R) -> u64) {
        let of = R::of;
        let mut xs = vec![
            of(0.0),
            of(-0.0),
            of(1e-30),
            of(-0.3),
            of(0.7),
            R::nan(),
            R::infinity(),
            -R::infinity(),
        ];
        for b in [std::f64::consts::FRAC_PI_4, -std::f64::consts::FRAC_PI_4] {
            let (mut lo, mut hi) = (of(b), of(b));
            for _ in 0..6 {
                xs.extend([lo, hi]);
                (lo, hi) = (lo.next_down(), hi.next_up());
            }
        }
        let mut short = 0;
        for &x in &xs {
            let (s, c) = W::splat(x).sin_cos();
            let (ws, wc) = R::fast_sin_cos(x);
            assert_eq!(
                (bits(s.0[3]), bits(c.0[3])),
                (bits(ws), bits(wc)),
                "sin_cos({x:?})"
            );
            short += usize::from((x * of(std::f64::consts::FRAC_2_PI)).abs() <= of(0.5));
        }
        assert!(short >= 12, "the short sin_cos path ran for {short} values");
        let t = of(TAN_PI_8);
        let mut pairs = vec![];
        for x in [
            of(1.0),
            of(39.0),
            of(1e-30),
            R::infinity(),
            of(0.0),
            of(-0.0),
            of(-1.0),
            R::nan(),
        ] {
            let (mut lo, mut hi) = (t, t);
            for _ in 0..6 {
                for y in [lo * x, hi * x, -(lo * x), -(hi * x)] {
                    pairs.push((y, x));
                }
                (lo, hi) = (lo.next_down(), hi.next_up());
            }
            pairs.extend([
                (of(0.0), x),
                (of(-0.0), x),
                (R::nan(), x),
                (R::infinity(), x),
                (x, x),
            ]);
        }
        let mut short = 0;
        for &(y, x) in &pairs {
            let a = W::splat(y).atan2(W::splat(x));
            let w = R::fast_atan2(y, x);
            assert_eq!(bits(a.0[5]), bits(w), "atan2({y:?}, {x:?})");
            short += usize::from(x > R::zero() && y.abs() <= x * t);
        }
        assert!(short >= 40, "the short atan2 path ran for {short} pairs");
        // Lanes that differ: one lane off the short path sends all of them the general way.
        let mut ys = W::splat(of(0.1));
        ys.0[7] = of(2.0);
        let a = ys.atan2(W::splat(of(1.0)));
        let (s, _) = (ys * W::splat(of(4.0))).sin_cos();
        for l in 0..L {
            assert_eq!(bits(a.0[l]), bits(R::fast_atan2(ys.0[l], of(1.0))));
            assert_eq!(bits(s.0[l]), bits(R::fast_sin_cos(ys.0[l] * of(4.0)).0));
        }
    }

    #[test]
    fn atan2_and_sin_cos_short_paths_give_the_general_paths_bits() {
        short_paths_give_the_general_bits::<f32>(|x| u64::from(x.to_bits()));
        short_paths_give_the_general_bits::<f64>(f64::to_bits);
    }

    #[test]
    fn lane_normals_are_the_scalar_normals_to_a_few_ulp() {
        use crate::model::rng::{normal_pair, threefry2x32_20};
        let (mut worst, mut worst32) = (0.0f64, 0.0f64);
        for c in 0..4000u32 {
            let w0: [u32; L] = std::array::from_fn(|l| threefry2x32_20([c, l as u32], [9, 9])[0]);
            let w1: [u32; L] = std::array::from_fn(|l| threefry2x32_20([c, l as u32], [9, 9])[1]);
            let (a, b) = normal_pairs::<f64>(&w0, &w1);
            let (a32, b32) = normal_pairs::<f32>(&w0, &w1);
            for l in 0..L {
                let want = normal_pair([w0[l], w1[l]]);
                for (g, w) in [(a.0[l], want[0]), (b.0[l], want[1])] {
                    worst = worst.max((g - w).abs() / (f64::EPSILON * w.abs().max(1.0)));
                }
                for (g, w) in [(a32.0[l], want[0]), (b32.0[l], want[1])] {
                    let e = (f64::from(g) - w).abs() / (f64::from(f32::EPSILON) * w.abs().max(1.0));
                    worst32 = worst32.max(e);
                }
            }
        }
        // Every quarter turn's ends and middle (the f32 reduction's k and f), and u1 = 1.
        for m in [
            0u32,
            1,
            (1 << 21) - 1,
            1 << 21,
            1 << 22,
            3 << 21,
            (1 << 23) + 5,
            (1 << 24) - 1,
        ] {
            let w1 = [m << 8; L];
            let w0 = [0x1234_5600; L];
            let (a32, b32) = normal_pairs::<f32>(&w0, &w1);
            let want = normal_pair([w0[0], w1[0]]);
            for (g, w) in [(a32.0[0], want[0]), (b32.0[0], want[1])] {
                let e = (f64::from(g) - w).abs() / (f64::from(f32::EPSILON) * w.abs().max(1.0));
                assert!(e <= 4.0, "f32 normal at m = {m}: {g} vs {w} ({e} ulp)");
            }
        }
        // The extremes: u1 = 1 (r = 0) and the smallest u1 (r ≈ 5.77).
        let (a, _) = normal_pairs::<f64>(&[0; L], &[0; L]);
        assert_eq!(a.0[0], 0.0);
        let (a32, _) = normal_pairs::<f32>(&[0; L], &[0; L]);
        assert_eq!(a32.0[0], 0.0);
        let (a32, _) = normal_pairs::<f32>(&[u32::MAX; L], &[0; L]);
        let want = normal_pair([u32::MAX, 0])[0];
        assert!(
            (f64::from(a32.0[0]) - want).abs() < 4.0 * f64::from(f32::EPSILON) * want.abs(),
            "{} vs {want}",
            a32.0[0]
        );
        let (a, _) = normal_pairs::<f64>(&[u32::MAX; L], &[0; L]);
        let want = normal_pair([u32::MAX, 0])[0];
        assert!(
            (a.0[0] - want).abs() < 8.0 * f64::EPSILON * want.abs(),
            "{} vs {want}",
            a.0[0]
        );
        println!("lane normals: worst {worst} ulp of max(|z|, 1) in f64, {worst32} in f32");
        assert!(worst <= 8.0, "{worst}");
        assert!(worst32 <= 4.0, "{worst32}");
        for x in [5.960_464_5e-8f32, 1e-6, 0.3, 0.707, 0.708, 0.999_999_94, 1.0] {
            let (g, w) = (f64::from(ln32(x)), f64::from(x).ln());
            assert!(
                (g - w).abs() <= 2.0 * f64::from(f32::EPSILON) * w.abs().max(1.0),
                "ln32 {x}: {g} vs {w}"
            );
        }
        for x in [1e-300, 1e-8, 0.3, 0.999_999, 1.0, 1.5, 7.0, 1e12] {
            let (g, w) = (fast_ln64(x), x.ln());
            assert!(
                (g - w).abs() <= 2.0 * f64::EPSILON * w.abs().max(1.0),
                "ln {x}: {g} vs {w}"
            );
        }
    }

    #[test]
    fn select_and_masks_are_lane_wise() {
        let a = W::<f32>(std::array::from_fn(|l| l as f32));
        let b = W::splat(3.5f32);
        let m = a.lt(b);
        assert_eq!(
            (0..L).map(|l| m.get(l)).collect::<Vec<_>>(),
            (0..L).map(|l| l < 4).collect::<Vec<_>>()
        );
        let s = select(m, a, b);
        assert_eq!(s.0[..6], [0.0, 1.0, 2.0, 3.0, 3.5, 3.5]);
        assert_eq!(m.flip().and(m), Mask::splat(false));
        assert_eq!(m.flip().or(m), Mask::splat(true));
        let mut inf = W::splat(1.0f32);
        inf.0[2] = f32::INFINITY;
        inf.0[5] = f32::NAN;
        let f = inf.finite();
        assert!(f.get(0) && f.get(1) && !f.get(2) && f.get(3) && !f.get(5) && f.get(6));
    }

    #[test]
    fn at_least_and_at_most_are_max_and_min_for_a_bound_that_is_never_nan() {
        // self: values below, at and above the bounds, ±∞ and NaN; bounds: finite and ±∞.
        let xs = [
            -7.5f64,
            -1.0,
            -0.0,
            0.0,
            0.25,
            1.0,
            3.0,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            -f64::NAN,
            2.0,
            -2.0,
            5e-324,
            -1e-310,
        ];
        let x = W::<f64>(xs);
        let mut checked = 0;
        for b in [-2.0f64, -1.0, 0.25, 1.0, 3.0, f64::INFINITY, f64::NEG_INFINITY] {
            let (lo, hi) = (x.at_least(W::splat(b)), x.at_most(W::splat(b)));
            for l in 0..L {
                // No bound is ±0: of two zeros of opposite signs max and min may give either,
                // at_least and at_most give the bound.
                assert_eq!(lo.0[l].to_bits(), xs[l].max(b).to_bits(), "max({}, {b})", xs[l]);
                assert_eq!(hi.0[l].to_bits(), xs[l].min(b).to_bits(), "min({}, {b})", xs[l]);
                checked += 2;
            }
        }
        assert_eq!(checked, 2 * 7 * L);
        // In f32 too, the bound as the step uses it (a speed band).
        let y = W::<f32>(std::array::from_fn(|l| {
            if l == 3 { f32::NAN } else { l as f32 * 4.0 }
        }));
        let band = y.at_least(W::splat(10.0)).at_most(W::splat(50.0));
        for l in 0..L {
            // max then min, not clamp: clamp passes a NaN through, max gives the bound.
            #[allow(clippy::manual_clamp)]
            let want = y.0[l].max(10.0).min(50.0);
            assert_eq!(band.0[l], want, "lane {l}");
        }
        assert_eq!(
            band.0[3], 10.0,
            "a NaN speed is held at the band's floor, as before"
        );
    }
}
