//! The scalar potential functions of eqs (9)-(15), in the overflow-free form of docs/model.md §2.

use super::{Params, Real};

/// g(d; d_min, c) = e^{d/c} / (e^{d/c} − e^{d_min/c})², for d > d_min, written as
/// e^{−d/c} / expm1((d_min − d)/c)² (the same function divided through by e^{2d/c}) so that it
/// never overflows: the numerator is at most e^{−d_min/c} and the denominator is well conditioned
/// near d_min thanks to `expm1`.
#[inline(always)]
pub fn g<R: Real>(d: R, d_min: R, c: R) -> R {
    let m = ((d_min - d) / c).exp_m1();
    (-d / c).exp() / (m * m)
}

/// The paper's literal form of g, for tests only: overflows for d/c ≳ 709 in f64.
pub fn g_naive(d: f64, d_min: f64, c: f64) -> f64 {
    let e = (d / c).exp();
    let den = e - (d_min / c).exp();
    e / (den * den)
}

/// Signed magnitude of V_ij along u_ij = (p_i − p_j)/d, eq (9), with the domain D, its
/// deadband, and the push at v_sat inside d_min (docs/model.md §2). Positive pushes apart.
#[inline(always)]
pub fn iapf_magnitude<R: Real>(d: R, p: &Params<R>, k: R, weight: R) -> R {
    if d <= p.d_min {
        weight * p.v_sat
    } else if d <= p.r1 || (d > p.r2 && d <= p.d_max) {
        weight * (p.b_over_c * g(d, p.d_min, p.c) - k * d)
    } else {
        R::zero()
    }
}

/// Auxiliary factor k(V_io) of eq (13): e^{−1/V_io} for a closing speed V_io > 0, else 0.
#[inline(always)]
pub fn aux_factor<R: Real>(v_close: R) -> R {
    if v_close > R::zero() {
        (-R::one() / v_close).exp()
    } else {
        R::zero()
    }
}

/// Magnitude of V_io along u_o, eq (15) on the surface distance d_o, with domain E and the
/// push at v_sat inside d_min,o (docs/model.md §3).
#[inline(always)]
pub fn obstacle_magnitude<R: Real>(d_o: R, v_close: R, p: &Params<R>, aux: bool) -> R {
    if d_o <= p.od_min {
        p.v_sat
    } else if d_o <= p.od_max {
        let k = if aux { aux_factor(v_close) } else { R::zero() };
        (R::one() + k) * p.ob_over_c * g(d_o, p.od_min, p.oc)
    } else {
        R::zero()
    }
}

/// k_ij of eq (11): the attractive gain that makes eq (10) vanish at the desired length.
pub fn k_auto(desired: f64, b: f64, c: f64, d_min: f64) -> f64 {
    (b / c) * g(desired, d_min, c) / desired
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Params<f64> {
        Params {
            d_min: 2.0,
            r1: 3.5,
            r2: 4.5,
            d_max: 10.0,
            b_over_c: 1.0,
            c: 1.0,
            od_min: 2.0,
            od_max: 1000.0,
            ob_over_c: 1.0,
            oc: 0.1,
            v_sat: 30.0,
            ..Default::default()
        }
    }

    #[test]
    fn stable_g_equals_naive_g_where_finite() {
        let mut checked = 0;
        for &c in &[0.1, 0.5, 1.0, 3.0, 100.0] {
            for &d_min in &[0.0, 2.0, 10.0] {
                for step in 1..400 {
                    let d = d_min + 0.01 * f64::from(step) * f64::from(step);
                    let naive = g_naive(d, d_min, c);
                    if !naive.is_finite() || naive == 0.0 {
                        continue;
                    }
                    let stable = g(d, d_min, c);
                    // Both are a few roundings of the same expression; the naive one loses
                    // digits to cancellation in e^{d/c} − e^{d_min/c} near d_min.
                    let rel = ((stable - naive) / naive).abs();
                    let cancel = (d_min / c).exp() / ((d / c).exp() - (d_min / c).exp());
                    assert!(
                        rel < 1e-12 * (1.0 + cancel),
                        "c {c} d_min {d_min} d {d}: {stable} vs {naive}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 1000, "only {checked} finite cases");
    }

    #[test]
    fn stable_g_is_finite_where_naive_overflows() {
        assert!(!g_naive(1000.0, 2.0, 0.1).is_finite());
        let v = g(1000.0f64, 2.0, 0.1);
        assert!(v.is_finite() && v >= 0.0);
        let v32 = g(1000.0f32, 2.0, 0.1);
        assert!(v32.is_finite() && v32 >= 0.0);
        assert!(g(2.0f64 + 1e-9, 2.0, 1.0).is_finite());
    }

    #[test]
    fn auto_k_balances_eq_10_at_the_desired_length() {
        for &(desired, b, c) in &[
            (4.0, 1.0, 1.0),
            (5.656854, 1.0, 1.0),
            (8.0, 2.0, 0.5),
            (3.0, 0.3, 2.0),
        ] {
            let k = k_auto(desired, b, c, 2.0);
            let residual = (b / c) * g(desired, 2.0, c) - k * desired;
            assert!(
                residual.abs() < 1e-15 * (b / c) * g(desired, 2.0, c).max(1.0),
                "{residual}"
            );
        }
        // The paper's k = 0.0061 is eq (11) for ‖ρ^d‖ = 4 m with b = c = 1 (docs/model.md §2).
        assert!((k_auto(4.0, 1.0, 1.0, 2.0) - 0.0061).abs() < 5e-5);
    }

    #[test]
    fn iapf_domain_deadband_and_saturation() {
        let p = params();
        let k = 0.0061;
        assert_eq!(
            iapf_magnitude(3.6, &p, k, 1.0),
            0.0,
            "inside the deadband (r1, r2]"
        );
        assert_eq!(
            iapf_magnitude(4.5, &p, k, 1.0),
            0.0,
            "r2 itself is in the deadband"
        );
        assert_eq!(iapf_magnitude(10.01, &p, k, 1.0), 0.0, "beyond d_max");
        assert!(
            iapf_magnitude(10.0, &p, k, 1.0) < 0.0,
            "d_max itself is in D and attractive"
        );
        assert!(
            iapf_magnitude(3.5, &p, k, 1.0) > 0.0,
            "r1 itself is in D and repulsive"
        );
        assert_eq!(
            iapf_magnitude(2.0, &p, k, 1.5),
            1.5 * 30.0,
            "at d_min: saturated push, weighted"
        );
        assert_eq!(iapf_magnitude(0.0, &p, k, 1.0), 30.0);
        // By hand: d = 3, b = c = 1, d_min = 2: g = e^{-3} / (1 − e^{-1})².
        let by_hand = (-3.0f64).exp() / (1.0 - (-1.0f64).exp()).powi(2) - k * 3.0;
        assert!((iapf_magnitude(3.0, &p, k, 1.0) - by_hand).abs() < 1e-15);
    }

    #[test]
    fn aux_factor_by_hand() {
        assert_eq!(aux_factor(0.0), 0.0);
        assert_eq!(aux_factor(-5.0), 0.0);
        assert!((aux_factor(1.0) - (-1.0f64).exp()).abs() < 1e-15);
        assert!((aux_factor(39.0) - (-1.0f64 / 39.0).exp()).abs() < 1e-15);
        assert!(aux_factor(1e-3f32) >= 0.0);
        let p = params();
        let with = obstacle_magnitude(5.0, 1.0, &p, true);
        let without = obstacle_magnitude(5.0, 1.0, &p, false);
        assert!((with / without - (1.0 + (-1.0f64).exp())).abs() < 1e-12);
        assert_eq!(
            obstacle_magnitude(5.0, -1.0, &p, true),
            without,
            "opening: no aux term"
        );
        assert_eq!(obstacle_magnitude(1000.5, 1.0, &p, true), 0.0, "beyond d_max,o");
        assert_eq!(obstacle_magnitude(1.0, 1.0, &p, true), 30.0, "inside d_min,o");
    }
}
