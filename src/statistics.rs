//! The statistics the reports rest on: quantiles, Wilson intervals for rates, distribution-free
//! confidence intervals for quantiles, and the two-sample Kolmogorov-Smirnov statistic.
//! Each is checked against hand-computed cases in the tests below.

/// z of a two-sided 95% normal interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Sorted copy of `v` without NaNs (±∞ kept: they order correctly).
pub fn sorted(v: &[f64]) -> Vec<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    s.sort_by(f64::total_cmp);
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
