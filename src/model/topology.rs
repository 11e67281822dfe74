//! Communication-graph analysis for `fmc check` (docs/model.md §1 and §5).
//!
//! Edges are (from, to) with from = j, to = i: U_i receives U_j's state with weight a_ij.
//! The in-degree Laplacian is L = D − A with D_ii = Σ_j a_ij.

use nalgebra::{Complex, DMatrix};

/// True when some UAV reaches every other along the information flow (a directed spanning tree).
pub fn has_spanning_tree(n: usize, edges: &[(usize, usize)]) -> bool {
    spanning_tree_roots(n, edges).next().is_some()
}

/// The UAVs (0-based) from which information reaches every other UAV.
pub fn spanning_tree_roots(n: usize, edges: &[(usize, usize)]) -> impl Iterator<Item = usize> + '_ {
    let mut out: Vec<Vec<usize>> = vec![Vec::new(); n];
    for &(from, to) in edges {
        out[from].push(to);
    }
    (0..n).filter(move |&root| {
        let mut seen = vec![false; n];
        let mut stack = vec![root];
        seen[root] = true;
        let mut count = 1;
        while let Some(u) = stack.pop() {
            for &v in &out[u] {
                if !seen[v] {
                    seen[v] = true;
                    count += 1;
                    stack.push(v);
                }
            }
        }
        count == n
    })
}

/// Where there is no spanning tree: the UAV (0-based) whose information reaches the most
/// others, and the UAVs it does not reach (first root by number on a tie). None with a tree.
pub fn least_reached(n: usize, edges: &[(usize, usize)]) -> Option<(usize, Vec<usize>)> {
    let mut out: Vec<Vec<usize>> = vec![Vec::new(); n];
    for &(from, to) in edges {
        out[from].push(to);
    }
    let reach = |root: usize| {
        let mut seen = vec![false; n];
        let mut stack = vec![root];
        seen[root] = true;
        while let Some(u) = stack.pop() {
            for &v in &out[u] {
                if !seen[v] {
                    seen[v] = true;
                    stack.push(v);
                }
            }
        }
        seen
    };
    let (root, seen) = (0..n)
        .map(|r| (r, reach(r)))
        .max_by_key(|(r, seen)| (seen.iter().filter(|s| **s).count(), std::cmp::Reverse(*r)))?;
    let missed: Vec<usize> = (0..n).filter(|&v| !seen[v]).collect();
    (!missed.is_empty()).then_some((root, missed))
}

/// L = D − A for weighted edges (from, to, a_to,from).
pub fn laplacian(n: usize, edges: &[(usize, usize, f64)]) -> DMatrix<f64> {
    let mut l = DMatrix::zeros(n, n);
    for &(from, to, w) in edges {
        l[(to, to)] += w;
        l[(to, from)] -= w;
    }
    l
}

/// Eigenvalues of L, sorted by real part then imaginary part.
pub fn laplacian_eigenvalues(n: usize, edges: &[(usize, usize, f64)]) -> Vec<Complex<f64>> {
    if n == 0 {
        return Vec::new();
    }
    let mut ev: Vec<Complex<f64>> = laplacian(n, edges)
        .complex_eigenvalues()
        .iter()
        .copied()
        .collect();
    ev.sort_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)));
    ev
}

/// Whether an eigenvalue counts as the zero eigenvalue of the Laplacian.
fn is_zero(mu: Complex<f64>, scale: f64) -> bool {
    mu.norm() <= 1e-9 * scale.max(1.0)
}

/// γ_c = sqrt(max over nonzero μ of Im(μ)² / (Re(μ)·|μ|²)) (Yu, Chen & Cao 2010).
/// Returns +∞ when a nonzero eigenvalue has Re(μ) ≤ 0 (no γ gives consensus).
pub fn gamma_critical(eigenvalues: &[Complex<f64>]) -> f64 {
    let scale = eigenvalues.iter().map(|m| m.norm()).fold(0.0, f64::max);
    let mut worst: f64 = 0.0;
    for &mu in eigenvalues {
        if is_zero(mu, scale) {
            continue;
        }
        if mu.re <= 0.0 {
            return f64::INFINITY;
        }
        worst = worst.max(mu.im * mu.im / (mu.re * mu.norm_sqr()));
    }
    worst.sqrt()
}

/// Largest real part of the roots of s² + γμs + μ over the nonzero eigenvalues μ: the
/// double-integrator consensus ẍ = −Lx − γLẋ converges iff this is negative.
pub fn consensus_decay_rate(eigenvalues: &[Complex<f64>], gamma: f64) -> f64 {
    let scale = eigenvalues.iter().map(|m| m.norm()).fold(0.0, f64::max);
    let mut worst = f64::NEG_INFINITY;
    for &mu in eigenvalues {
        if is_zero(mu, scale) {
            continue;
        }
        let b = mu * gamma;
        let disc = (b * b - mu * 4.0).sqrt();
        for s in [(-b + disc) * 0.5, (-b - disc) * 0.5] {
            worst = worst.max(s.re);
        }
    }
    worst
}

/// Everything `fmc check` says about a graph.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// UAVs (1-based) that can be the root of a directed spanning tree.
    pub roots: Vec<usize>,
    /// Laplacian eigenvalues.
    pub eigenvalues: Vec<Complex<f64>>,
    /// Critical velocity gain γ_c.
    pub gamma_critical: f64,
    /// Largest real part of the closed-loop roots for the chosen γ (negative = converges).
    pub decay_rate: f64,
}

/// Analyses a weighted graph for consensus gain `gamma`.
pub fn analyse(n: usize, edges: &[(usize, usize, f64)], gamma: f64) -> Analysis {
    let pairs: Vec<(usize, usize)> = edges.iter().filter(|e| e.2 > 0.0).map(|e| (e.0, e.1)).collect();
    let roots = spanning_tree_roots(n, &pairs).map(|r| r + 1).collect();
    let eigenvalues = laplacian_eigenvalues(n, edges);
    Analysis {
        roots,
        gamma_critical: gamma_critical(&eigenvalues),
        decay_rate: consensus_decay_rate(&eigenvalues, gamma),
        eigenvalues,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Vec<(usize, usize, f64)> {
        crate::model::config::paper_edges()
            .iter()
            .map(|e| (e.from - 1, e.to - 1, e.weight))
            .collect()
    }

    #[test]
    fn spanning_tree_detection() {
        assert!(has_spanning_tree(3, &[(0, 1), (1, 2)]));
        assert!(!has_spanning_tree(3, &[(0, 1), (2, 1)]));
        assert_eq!(least_reached(3, &[(0, 1), (1, 2)]), None);
        // 0 → 1 and 2 → 1: from 0 (the first that reaches two), 2 is not reached.
        assert_eq!(least_reached(3, &[(0, 1), (2, 1)]), Some((0, vec![2])));
        // Two pairs apart: from 0, neither 2 nor 3.
        assert_eq!(
            least_reached(4, &[(0, 1), (1, 0), (2, 3), (3, 2)]),
            Some((0, vec![2, 3]))
        );
        assert!(has_spanning_tree(1, &[]));
        let p: Vec<_> = paper().iter().map(|e| (e.0, e.1)).collect();
        assert_eq!(
            spanning_tree_roots(5, &p).count(),
            5,
            "the paper graph is strongly connected"
        );
    }

    #[test]
    fn laplacian_rows_sum_to_zero_and_has_zero_eigenvalue() {
        let l = laplacian(5, &paper());
        for i in 0..5 {
            assert!(l.row(i).sum().abs() < 1e-12);
        }
        let ev = laplacian_eigenvalues(5, &paper());
        assert!(ev[0].norm() < 1e-9, "{ev:?}");
        assert!(ev[1..].iter().all(|m| m.re > 0.0));
    }

    #[test]
    fn gamma_critical_matches_the_characteristic_roots() {
        // A directed 3-cycle has complex eigenvalues, so γ_c > 0.
        let cycle = [(0, 1, 1.0), (1, 2, 1.0), (2, 0, 1.0)];
        for edges in [&cycle[..], &paper()[..]] {
            let ev = laplacian_eigenvalues(3.max(edges.iter().map(|e| e.1 + 1).max().unwrap()), edges);
            let gc = gamma_critical(&ev);
            if gc > 0.0 {
                assert!(consensus_decay_rate(&ev, gc * 1.01) < 0.0);
                assert!(consensus_decay_rate(&ev, gc * 0.99) > 0.0);
            } else {
                assert!(consensus_decay_rate(&ev, 1e-3) < 0.0);
            }
        }
        // 3-cycle: μ = 3/2 ± i√3/2, so γ_c² = (3/4) / ((3/2)·3) = 1/6.
        let ev = laplacian_eigenvalues(3, &cycle);
        assert!((gamma_critical(&ev) - (1.0f64 / 6.0).sqrt()).abs() < 1e-9);
    }
}
