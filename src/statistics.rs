//! The statistics the reports rest on: quantiles, Wilson intervals for rates, distribution-free
//! confidence intervals for quantiles, and the two-sample Kolmogorov-Smirnov statistic.
//! Each is checked against hand-computed cases in the tests below.

/// z of a two-sided 95% normal interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Sorted copy of `v` without NaNs (±∞ kept: they order correctly).
pub fn sorted(v: &[f64]) -> Vec<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    // Values equal in the total order are the same bits, so an unstable sort gives the same.
    s.sort_unstable_by(f64::total_cmp);
    s
}

/// Quantile q in [0, 1] of sorted `s` by linear interpolation between order statistics
/// (Hyndman & Fan type 7, the default of numpy, DuckDB's `quantile_cont` and R). NaN if empty.
pub fn quantile_sorted(s: &[f64], q: f64) -> f64 {
    if s.is_empty() {
        return f64::NAN;
    }
    let h = (s.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = h.ceil() as usize;
    if lo == hi || s[lo] == s[hi] {
        s[lo]
    } else {
        s[lo] + (h - lo as f64) * (s[hi] - s[lo])
    }
}

/// Quantile q of `v` (NaNs ignored), type 7.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    quantile_sorted(&sorted(v), q)
}

/// Wilson score interval (95%) of a proportion with `k` successes in `n` trials; (0, 1) for n = 0.
pub fn wilson(k: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let z2 = Z95 * Z95;
    let p = k / n;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    // At k = 0 (k = n) the lower (upper) end is exactly 0 (1); rounding must not move it.
    let lo = if k == 0.0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if k == n { 1.0 } else { (centre + half).min(1.0) };
    (lo, hi)
}

/// Distribution-free 95% confidence interval of the q-quantile from sorted `s`: the order
/// statistics at ranks n·q ∓ z·√(n·q·(1 − q)) (normal approximation to the binomial count of
/// samples below the quantile), clamped to the sample. (NaN, NaN) if empty.
pub fn quantile_ci(s: &[f64], q: f64) -> (f64, f64) {
    let n = s.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let nf = n as f64;
    let half = Z95 * (nf * q * (1.0 - q)).sqrt();
    let lo = ((nf * q - half).floor().max(1.0) as usize).min(n) - 1;
    let hi = ((nf * q + half).ceil().max(1.0) as usize).min(n) - 1;
    (s[lo], s[hi])
}

/// Two-sample Kolmogorov-Smirnov statistic D = sup |F_a − F_b| of sorted samples.
pub fn ks_statistic(a: &[f64], b: &[f64]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return 0.0;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (mut i, mut j, mut d) = (0usize, 0usize, 0.0f64);
    while i < a.len() && j < b.len() {
        let x = if a[i] <= b[j] { a[i] } else { b[j] };
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / na - j as f64 / nb).abs());
    }
    d
}

/// Critical value of D at level α = 0.001 for samples of sizes n and m (asymptotic,
/// c(α) = √(−ln(α/2)/2) = 1.949).
pub fn ks_critical_001(n: usize, m: usize) -> f64 {
    let c = (-(0.001f64 / 2.0).ln() / 2.0).sqrt();
    let (n, m) = (n as f64, m as f64);
    c * ((n + m) / (n * m)).sqrt()
}

/// The standard normal quantile Φ⁻¹(p), 0 < p < 1 (Acklam's rational approximation, then one
/// Halley step on an accurate erfc: about 1e-13 relative or better).
pub fn normal_quantile(p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "a probability strictly between 0 and 1");
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let tail = |q: f64| {
        let q = (-2.0 * q.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    let x = if p < 0.02425 {
        tail(p)
    } else if p > 1.0 - 0.02425 {
        -tail(1.0 - p)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    };
    // One Halley step on Φ(x) − p.
    let e = 0.5 * erfc(-x / std::f64::consts::SQRT_2) - p;
    let u = e * (2.0 * std::f64::consts::PI).sqrt() * (x * x / 2.0).exp();
    x - u / (1.0 + x * u / 2.0)
}

/// The complementary error function, erfc(x) = Q(1/2, x²) for x ≥ 0 (the regularized upper
/// incomplete gamma function: its series below x² < 1.5, Lentz's continued fraction above;
/// about 1e-15 relative).
pub fn erfc(x: f64) -> f64 {
    let q = gamma_q_half(x * x);
    if x >= 0.0 { q } else { 2.0 - q }
}

/// Q(1/2, y), y ≥ 0.
fn gamma_q_half(y: f64) -> f64 {
    let a = 0.5;
    if y == 0.0 {
        return 1.0;
    }
    let front = (-y + a * y.ln() - ln_gamma(a)).exp();
    if y < a + 1.0 {
        // P(a, y) by its series.
        let (mut term, mut sum, mut n) = (1.0 / a, 1.0 / a, a);
        for _ in 0..500 {
            n += 1.0;
            term *= y / n;
            sum += term;
            if term.abs() < sum.abs() * 1e-17 {
                break;
            }
        }
        1.0 - sum * front
    } else {
        let tiny = 1e-300;
        let mut b = y + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..500 {
            let i = f64::from(i);
            let an = -i * (i - a);
            b += 2.0;
            d = an * d + b;
            d = if d.abs() < tiny { tiny } else { d };
            c = b + an / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        front * h
    }
}

/// ln Γ(x), x > 0 (Lanczos, g = 7, 9 terms: about 1e-15).
pub fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularized incomplete beta function I_x(a, b) (continued fraction, Lentz's method).
pub fn incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    let cf = |x: f64, a: f64, b: f64| {
        let tiny = 1e-300;
        let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
        if d.abs() < tiny {
            d = tiny;
        }
        d = 1.0 / d;
        let mut h = d;
        for m in 1..400 {
            let m = f64::from(m);
            let aa = m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m));
            d = 1.0 + aa * d;
            d = if d.abs() < tiny { tiny } else { d };
            c = 1.0 + aa / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            h *= d * c;
            let aa = -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0));
            d = 1.0 + aa * d;
            d = if d.abs() < tiny { tiny } else { d };
            c = 1.0 + aa / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-15 {
                break;
            }
        }
        h
    };
    if x < (a + 1.0) / (a + b + 2.0) {
        front * cf(x, a, b) / a
    } else {
        1.0 - front * cf(1.0 - x, b, a) / b
    }
}

/// The x with I_x(a, b) = q (bisection to 1e-14).
fn beta_quantile(q: f64, a: f64, b: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if incomplete_beta(mid, a, b) < q {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-15 * hi.max(1e-300) {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// The exact (Clopper-Pearson) two-sided interval of a proportion at level 1 − `alpha`, `k` of
/// `n`: never narrower than the binomial allows, and with k = 0 the one-sided upper bound
/// 1 − (α/2)^(1/n). (0, 1) for n = 0.
pub fn clopper_pearson(k: u64, n: u64, alpha: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let lo = if k == 0.0 {
        0.0
    } else {
        beta_quantile(alpha / 2.0, k, n - k + 1.0)
    };
    let hi = if k == n {
        1.0
    } else {
        beta_quantile(1.0 - alpha / 2.0, k + 1.0, n - k)
    };
    (lo, hi)
}

/// Whether two closed intervals overlap.
pub fn overlap(a: (f64, f64), b: (f64, f64)) -> bool {
    a.0 <= b.1 && b.0 <= a.1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_by_hand() {
        let v = [3.0, 1.0, 2.0, 4.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 4.0);
        assert_eq!(quantile(&v, 0.5), 2.5);
        assert!((quantile(&v, 0.05) - 1.15).abs() < 1e-12);
        assert!(quantile(&[], 0.5).is_nan());
        assert!(quantile(&[f64::NAN], 0.5).is_nan());
        assert_eq!(quantile(&[f64::INFINITY, 1.0], 1.0), f64::INFINITY);
    }

    #[test]
    fn wilson_by_hand() {
        // 0 of 10: upper end z²/(n + z²) = 3.8415/13.8415 = 0.277533.
        let (lo, hi) = wilson(0, 10);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.277_533).abs() < 1e-5, "{hi}");
        // 10 of 10: the mirror image.
        let (lo, hi) = wilson(10, 10);
        assert!((lo - 0.722_467).abs() < 1e-5, "{lo}");
        assert_eq!(hi, 1.0);
        // 5 of 10: centre 0.5, half-width 1.96·√(0.025 + 0.0096)/1.384 = 0.2366 → (0.2366, 0.7634).
        let (lo, hi) = wilson(5, 10);
        assert!(
            (lo - 0.236_59).abs() < 1e-4 && (hi - 0.763_41).abs() < 1e-4,
            "{lo} {hi}"
        );
        // 1 of 100 (the textbook case): (0.001767, 0.054486).
        let (lo, hi) = wilson(1, 100);
        assert!(
            (lo - 0.001_767).abs() < 1e-5 && (hi - 0.054_486).abs() < 1e-5,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    #[test]
    fn normal_quantiles_and_exact_binomial_intervals_by_hand() {
        for (p, z) in [
            (0.975, 1.959_963_984_540_054),
            (0.5, 0.0),
            (0.001, -3.090_232_306_167_813),
            (1e-10, -6.361_340_902_404_056),
        ] {
            assert!(
                (normal_quantile(p) - z).abs() < 1e-9 * z.abs().max(1.0),
                "{p}: {}",
                normal_quantile(p)
            );
        }
        // 0 of 100 at 95%: upper end 1 − 0.025^(1/100) = 0.036217.
        let (lo, hi) = clopper_pearson(0, 100, 0.05);
        assert_eq!(lo, 0.0);
        assert!((hi - (1.0 - 0.025f64.powf(0.01))).abs() < 1e-9, "{hi}");
        // 1 of 10 at 95% (a textbook case): (0.002529, 0.445016).
        let (lo, hi) = clopper_pearson(1, 10, 0.05);
        assert!(
            (lo - 0.002_529).abs() < 1e-5 && (hi - 0.445_016).abs() < 1e-5,
            "{lo} {hi}"
        );
        // 50 of 100: (0.398321, 0.601679).
        let (lo, hi) = clopper_pearson(50, 100, 0.05);
        assert!(
            (lo - 0.398_321).abs() < 1e-5 && (hi - 0.601_679).abs() < 1e-5,
            "{lo} {hi}"
        );
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn quantile_ci_and_ks_by_hand() {
        let s: Vec<f64> = (1..=100).map(f64::from).collect();
        // Median of 100: ranks 50 ∓ 1.96·5 = 40.2 .. 59.8 → order statistics 40 and 60.
        assert_eq!(quantile_ci(&s, 0.5), (40.0, 60.0));
        // p5: ranks 5 ∓ 4.27 → 1 .. 10.
        assert_eq!(quantile_ci(&s, 0.05), (1.0, 10.0));
        assert_eq!(ks_statistic(&s, &s), 0.0);
        let shifted: Vec<f64> = s.iter().map(|x| x + 10.0).collect();
        assert!((ks_statistic(&s, &shifted) - 0.10).abs() < 1e-12);
        let (a, b) = ([1.0, 2.0, 3.0], [4.0, 5.0]);
        assert_eq!(ks_statistic(&a, &b), 1.0);
        assert!((ks_critical_001(1000, 1000) - 1.949 * (2.0f64 / 1000.0).sqrt()).abs() < 1e-3);
        assert!(overlap((0.0, 1.0), (1.0, 2.0)) && !overlap((0.0, 1.0), (1.1, 2.0)));
    }
}
