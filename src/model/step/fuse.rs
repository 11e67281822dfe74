//! Stage 3: collision task and formation task fused into a commanded velocity.
//! Twin of `shaders/fuse.wgsl`.
//!
//! v_cmd = v_i + sat(V^t_i) + N_i (τ a^f_i), with N_i = I − P_iᵀP_i/‖P_i‖² (24)-(31);
//! with NSB off, v_cmd = v_i + sat(V^t_i) + τ a^f_i.

use super::{Params, Real, Switches, Terms, UavState, add, dot, norm, scale, sub};

/// ‖P‖² below which the projector is the identity (no active collision task).
pub const NSB_EPS: f64 = 1e-12;

/// Scales `v` down to length `limit` if it is longer (the saturation of V^t, docs/model.md §4).
#[inline(always)]
pub fn saturate<R: Real>(v: [R; 3], limit: R) -> [R; 3] {
    let n = norm(v);
    if n > limit { scale(v, limit / n) } else { v }
}

/// N f = f − P (P·f)/‖P‖², the projection of f onto the null space of the 1×3 Jacobian P.
#[inline(always)]
pub fn null_space_project<R: Real>(p: [R; 3], f: [R; 3]) -> [R; 3] {
    let pp = dot(p, p);
    if pp < R::of(NSB_EPS) {
        f
    } else {
        sub(f, scale(p, dot(p, f) / pp))
    }
}

/// The projector N = I − PᵀP/‖P‖² as a matrix (for tests and `docs`).
pub fn null_space_matrix<R: Real>(p: [R; 3]) -> [[R; 3]; 3] {
    let pp = dot(p, p);
    let mut n = [[R::zero(); 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            let id = if r == c { R::one() } else { R::zero() };
            n[r][c] = if pp < R::of(NSB_EPS) {
                id
            } else {
                id - p[r] * p[c] / pp
            };
        }
    }
    n
}

/// Stage 3 for one UAV: the commanded velocity.
// Always: a hot call of the plain step's loop; once the world step (run/cpu) called it too, the
// inliner left it out of line there, costing the plain step 20-25% (docs/performance.md).
#[inline(always)]
pub fn fuse<R: Real>(p: &Params<R>, sw: &Switches, me: &UavState<R>, t: &Terms<R>) -> [R; 3] {
    let vt = saturate(t.vt, p.v_sat);
    let f = scale(t.af, p.tau);
    let f = if sw.nsb { null_space_project(t.p, f) } else { f };
    add(add(me.vel, vt), f)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matmul(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
        let mut m = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                m[r][c] = (0..3).map(|k| a[r][k] * b[k][c]).sum();
            }
        }
        m
    }

    #[test]
    fn projector_annihilates_p_and_is_idempotent() {
        for p in [
            [1.0, 0.0, 0.0],
            [0.3, -1.2, 2.5],
            [1e-3, 2e-3, -5e-4],
            [3.0, 3.0, 3.0],
        ] {
            let n = null_space_matrix(p);
            // P·N = 0 (row vector P times N).
            for c in 0..3 {
                let pn: f64 = (0..3).map(|k| p[k] * n[k][c]).sum();
                assert!(pn.abs() < 1e-12, "P·N[{c}] = {pn} for P = {p:?}");
            }
            let n2 = matmul(n, n);
            for r in 0..3 {
                for c in 0..3 {
                    assert!(
                        (n2[r][c] - n[r][c]).abs() < 1e-12,
                        "N² ≠ N at ({r},{c}) for P = {p:?}"
                    );
                }
            }
            // The vector form used in the step equals the matrix.
            let f = [0.7, -0.2, 1.9];
            let pf = null_space_project(p, f);
            for r in 0..3 {
                let m: f64 = (0..3).map(|k| n[r][k] * f[k]).sum();
                assert!((m - pf[r]).abs() < 1e-12);
            }
        }
        assert_eq!(
            null_space_matrix([0.0; 3]),
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        );
    }

    #[test]
    fn saturation_keeps_direction() {
        assert_eq!(saturate([30.0, 40.0, 0.0], 10.0), [6.0, 8.0, 0.0]);
        assert_eq!(saturate([3.0, 4.0, 0.0], 10.0), [3.0, 4.0, 0.0]);
    }
}
