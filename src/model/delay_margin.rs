//! The delay margin of the second-order consensus (docs/model.md §11, "Delay margin"): the
//! smallest uniform delay τ of the received states at which the linearized consensus (22)
//! stops converging, for the run file's graph, weights and γ and the delay model as the step
//! implements it (own state undelayed, neighbours' delayed; raw or dead-reckoned).
//!
//! Per axis, with D the in-degrees and A the weights, the characteristic matrix is
//! M(s) = s²I + (1 + γs)D − (1 + cs)A·e^{−sτ}, c = γ raw and c = γ + τ dead-reckoned. Its
//! roots are those of the delay system X' = A0·X(t) + A1·X(t − τ), X = (p, v). For one τ the
//! rightmost roots come from a Chebyshev collocation of that system's generator (Breda, Maset
//! & Vermiglio, SIAM J. Sci. Comput. 27, 2005), each refined by Newton's method on det M(s)
//! itself; the root(s) at s = 0 (the formation translating: one raw, two dead-reckoned) are
//! left out. The margin is the first τ at which the rightmost other root reaches Re s = 0: a
//! geometric scan of τ, then bisection. A delay system may regain stability at a larger delay;
//! the first crossing is the margin.

use nalgebra::{Complex, DMatrix};

/// Collocation points of the generator's discretization (its order).
const CHEBYSHEV_N: usize = 24;
/// Largest formation the margin is computed for (the collocation matrix has 2n(N + 1) rows).
pub const MAX_UAVS: usize = 40;
/// Delays scanned: from `SCAN_FROM` s by factors of `SCAN_RATIO` up to `SCAN_TO` s.
const SCAN_FROM: f64 = 1e-3;
const SCAN_RATIO: f64 = 1.12;
const SCAN_TO: f64 = 30.0;

/// The consensus loop of one run file.
#[derive(Clone, Debug)]
pub struct Loop {
    /// In-degrees D (diagonal), n × n.
    pub d: DMatrix<f64>,
    /// Weights a_ij (row i receives from column j).
    pub a: DMatrix<f64>,
    /// γ of (22).
    pub gamma: f64,
    /// Received positions dead-reckoned over the delay (`delay_compensation = "extrapolate"`).
    pub extrapolate: bool,
}

/// What [`Loop::margin`] found.
#[derive(Clone, Debug, PartialEq)]
pub enum Margin {
    /// The first delay at which a root reaches the imaginary axis, s, and its frequency ω,
    /// rad/s.
    At {
        /// The margin τ*, s.
        tau: f64,
        /// ω of the root on the axis at τ*.
        omega: f64,
    },
    /// Unstable already without delay (γ ≤ γ_c, or no spanning tree).
    UnstableAtZero,
    /// Stable over every delay scanned (up to the given s).
    Beyond(f64),
}

impl Loop {
    /// The loop of edges (from j, to i, a_ij) among n UAVs.
    pub fn new(n: usize, edges: &[(usize, usize, f64)], gamma: f64, extrapolate: bool) -> Self {
        let mut d = DMatrix::zeros(n, n);
        let mut a = DMatrix::zeros(n, n);
        for &(from, to, w) in edges {
            a[(to, from)] += w;
            d[(to, to)] += w;
        }
        Self {
            d,
            a,
            gamma,
            extrapolate,
        }
    }

    fn n(&self) -> usize {
        self.d.nrows()
    }

    /// c of the delayed term: γ raw, γ + τ dead-reckoned.
    fn c(&self, tau: f64) -> f64 {
        if self.extrapolate {
            self.gamma + tau
        } else {
            self.gamma
        }
    }

    /// M(s) at delay τ.
    pub fn matrix(&self, s: Complex<f64>, tau: f64) -> DMatrix<Complex<f64>> {
        let n = self.n();
        let e = (-s * tau).exp();
        let (one, c) = (Complex::new(1.0, 0.0), self.c(tau));
        DMatrix::from_fn(n, n, |i, j| {
            let id = if i == j { s * s } else { Complex::new(0.0, 0.0) };
            id + (one + s * self.gamma) * self.d[(i, j)] - (one + s * c) * e * self.a[(i, j)]
        })
    }

    /// dM/ds at delay τ.
    fn derivative(&self, s: Complex<f64>, tau: f64) -> DMatrix<Complex<f64>> {
        let n = self.n();
        let e = (-s * tau).exp();
        let (one, c) = (Complex::new(1.0, 0.0), self.c(tau));
        DMatrix::from_fn(n, n, |i, j| {
            let id = if i == j { s * 2.0 } else { Complex::new(0.0, 0.0) };
            id + self.d[(i, j)] * self.gamma - (c - (one + s * c) * tau) * e * self.a[(i, j)]
        })
    }

    /// det M(s) at delay τ.
    pub fn characteristic(&self, s: Complex<f64>, tau: f64) -> Complex<f64> {
        self.matrix(s, tau).determinant()
    }

    /// Newton's method on det M: s ← s − 1/tr(M⁻¹M'). None if it does not settle.
    pub fn refine(&self, mut s: Complex<f64>, tau: f64) -> Option<Complex<f64>> {
        for _ in 0..50 {
            let lu = self.matrix(s, tau).lu();
            let x = lu.solve(&self.derivative(s, tau))?;
            let tr = x.trace();
            if tr.norm() == 0.0 || !tr.re.is_finite() {
                return None;
            }
            let step = Complex::new(1.0, 0.0) / tr;
            s -= step;
            if step.norm() <= 1e-13 * s.norm().max(1.0) {
                return Some(s);
            }
        }
        None
    }

    /// The delay system's generator discretized at Chebyshev points of [−τ, 0]: its eigenvalues
    /// approximate the characteristic roots (the rightmost ones best). τ = 0: the plain system.
    fn generator(&self, tau: f64) -> DMatrix<f64> {
        let n = self.n();
        let m = 2 * n;
        let c = self.c(tau);
        // A0 = [[0, I], [−D, −γD]], A1 = [[0, 0], [A, cA]].
        let mut a0 = DMatrix::zeros(m, m);
        let mut a1 = DMatrix::zeros(m, m);
        for i in 0..n {
            a0[(i, n + i)] = 1.0;
            for j in 0..n {
                a0[(n + i, j)] = -self.d[(i, j)];
                a0[(n + i, n + j)] = -self.gamma * self.d[(i, j)];
                a1[(n + i, j)] = self.a[(i, j)];
                a1[(n + i, n + j)] = c * self.a[(i, j)];
            }
        }
        if tau == 0.0 {
            return a0 + a1;
        }
        let big_n = CHEBYSHEV_N;
        let dm = cheb(big_n).map(|x| x * (2.0 / tau));
        let size = m * (big_n + 1);
        let mut g = DMatrix::zeros(size, size);
        // Node 0 is θ = 0: the system itself, X' = A0 X(0) + A1 X(−τ) (node N).
        g.view_mut((0, 0), (m, m)).copy_from(&a0);
        g.view_mut((0, m * big_n), (m, m)).copy_from(&a1);
        // Nodes 1..N: the derivative of the collocation polynomial.
        for i in 1..=big_n {
            for k in 0..=big_n {
                let w = dm[(i, k)];
                for r in 0..m {
                    g[(i * m + r, k * m + r)] = w;
                }
            }
        }
        g
    }

    /// The rightmost characteristic root at delay τ, the zero root(s) left out, refined on
    /// det M (None: no other root found).
    pub fn rightmost(&self, tau: f64) -> Option<Complex<f64>> {
        let ev = self.generator(tau).complex_eigenvalues();
        let scale = self.d.diagonal().amax().max(1.0);
        let mut cands: Vec<Complex<f64>> = ev.iter().copied().filter(|l| l.norm() > 1e-5 * scale).collect();
        cands.sort_by(|a, b| b.re.total_cmp(&a.re));
        let mut best: Option<Complex<f64>> = None;
        for &c in cands.iter().take(6) {
            let r = if tau == 0.0 { Some(c) } else { self.refine(c, tau) };
            // A refinement that lands on the zero root, or nowhere, keeps the collocation's value.
            let r = r.filter(|r| r.norm() > 1e-6 * scale).unwrap_or(c);
            if best.is_none_or(|b| r.re > b.re) {
                best = Some(r);
            }
        }
        best
    }

    /// Re of [`Loop::rightmost`] (−∞ if none).
    fn abscissa(&self, tau: f64) -> f64 {
        self.rightmost(tau).map_or(f64::NEG_INFINITY, |r| r.re)
    }

    /// The delay margin: the first τ > 0 at which the rightmost root other than 0 reaches the
    /// imaginary axis.
    pub fn margin(&self) -> Margin {
        if self.abscissa(0.0) >= 0.0 {
            return Margin::UnstableAtZero;
        }
        let mut lo = 0.0;
        let mut tau = SCAN_FROM;
        while tau <= SCAN_TO {
            if self.abscissa(tau) >= 0.0 {
                let mut hi = tau;
                for _ in 0..40 {
                    let mid = 0.5 * (lo + hi);
                    if self.abscissa(mid) >= 0.0 {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                    if hi - lo <= 1e-6 * hi {
                        break;
                    }
                }
                let omega = self.rightmost(hi).map_or(0.0, |r| r.im.abs());
                return Margin::At { tau: hi, omega };
            }
            lo = tau;
            tau *= SCAN_RATIO;
        }
        Margin::Beyond(lo)
    }
}

/// Trefethen's Chebyshev differentiation matrix on x_i = cos(iπ/N), i = 0..N.
fn cheb(n: usize) -> DMatrix<f64> {
    let x: Vec<f64> = (0..=n)
        .map(|i| (std::f64::consts::PI * i as f64 / n as f64).cos())
        .collect();
    let c =
        |i: usize| (if i == 0 || i == n { 2.0 } else { 1.0 }) * if i.is_multiple_of(2) { 1.0 } else { -1.0 };
    let mut d = DMatrix::zeros(n + 1, n + 1);
    for i in 0..=n {
        for j in 0..=n {
            if i != j {
                d[(i, j)] = c(i) / c(j) / (x[i] - x[j]);
            }
        }
    }
    for i in 0..=n {
        let s: f64 = (0..=n).filter(|&j| j != i).map(|j| d[(i, j)]).sum();
        d[(i, i)] = -s;
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper(extrapolate: bool, gamma: f64) -> Loop {
        let edges: Vec<_> = crate::model::config::paper_edges()
            .iter()
            .map(|e| (e.from - 1, e.to - 1, e.weight))
            .collect();
        Loop::new(5, &edges, gamma, extrapolate)
    }

    #[test]
    fn two_uavs_following_each_other_cross_where_one_mode_equation_vanishes() {
        // D = I, A = [[0, 1], [1, 0]]: det M = m₊·m₋ with the modes
        // m± = s² + (1 + γs)(1 ∓ e^{−sτ}) (m₊ holds the zero root). At the margin one of them
        // vanishes on the imaginary axis.
        let l = Loop::new(2, &[(0, 1, 1.0), (1, 0, 1.0)], 1.5, false);
        let Margin::At { tau, omega } = l.margin() else {
            panic!("{:?}", l.margin())
        };
        let s = Complex::new(0.0, omega);
        let one = Complex::new(1.0, 0.0);
        let e = (-s * tau).exp();
        let m_plus = s * s + (one + s * 1.5) * (one - e);
        let m_minus = s * s + (one + s * 1.5) * (one + e);
        assert!(
            m_plus.norm().min(m_minus.norm()) < 1e-6,
            "τ {tau} ω {omega}: {m_plus} {m_minus}"
        );
        assert!((l.characteristic(s, tau) - m_plus * m_minus).norm() < 1e-9);
    }

    #[test]
    fn roots_found_are_roots_and_the_margin_separates_stable_from_unstable() {
        for extrapolate in [false, true] {
            let l = paper(extrapolate, 2.0);
            let Margin::At { tau, omega } = l.margin() else {
                panic!("{:?}", l.margin())
            };
            assert!(omega > 0.0 && tau > 0.0);
            // The crossing root is a root of det M on the axis.
            let det_scale = l.characteristic(Complex::new(0.0, omega), 0.0).norm().max(1.0);
            let f = l.characteristic(Complex::new(0.0, omega), tau);
            assert!(
                f.norm() < 1e-6 * det_scale,
                "extrapolate {extrapolate}: det {f} at τ {tau}, ω {omega}"
            );
            // Just below: every other root in the left half-plane; just above: one to the right.
            let below = l.rightmost(0.98 * tau).unwrap();
            let above = l.rightmost(1.02 * tau).unwrap();
            assert!(below.re < 0.0 && above.re > 0.0, "{below} {above}");
            for r in [below, above] {
                let scale = l.characteristic(r, 0.0).norm().max(1.0);
                assert!(
                    l.characteristic(r, tau * if r == below { 0.98 } else { 1.02 })
                        .norm()
                        < 1e-6 * scale
                );
            }
        }
    }

    #[test]
    fn below_the_critical_gain_there_is_no_margin() {
        // A directed 3-cycle with γ below γ_c = 1/√6 does not converge even without delay.
        let l = Loop::new(3, &[(0, 1, 1.0), (1, 2, 1.0), (2, 0, 1.0)], 0.2, true);
        assert_eq!(l.margin(), Margin::UnstableAtZero);
    }
}
