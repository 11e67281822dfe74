//! Stage 1: what UAV i's neighbours contribute. Twin of `shaders/pair_terms.wgsl`.
//!
//! For each edge j → i: the IAPF virtual velocity (9), the row a_ij·u_ij of the NSB Jacobian
//! (28) when j is in the active set, and the consensus term of (22) on reference points
//! ρ_iF = p_i − off_i.

use super::link::{Link, receive};
use super::potential::iapf_magnitude;
use super::{Graph, Params, Real, Switches, Terms, UavState, add, norm, scale, sub};
use crate::model::config::ActiveSet;

/// Unit vector from j to i; a fixed ±z when the two coincide, opposite for i and j so that
/// the saturated push still separates them.
#[inline(always)]
pub fn unit_from<R: Real>(rel: [R; 3], d: R, i: usize, j: usize) -> [R; 3] {
    if d > R::zero() {
        scale(rel, R::one() / d)
    } else if i < j {
        [R::zero(), R::zero(), R::one()]
    } else {
        [R::zero(), R::zero(), -R::one()]
    }
}

/// Whether neighbour j at distance d belongs to the NSB active set A_i (docs/model.md §6).
#[inline(always)]
pub fn in_active_set<R: Real>(d: R, p: &Params<R>, set: ActiveSet) -> bool {
    match set {
        ActiveSet::Repulsive => d <= p.r1,
        ActiveSet::Domain => d <= p.r1 || (d > p.r2 && d <= p.d_max),
        ActiveSet::All => true,
    }
}

/// Stage 1 for UAV i in step `step`, reading the previous step's states `s` as received over
/// each edge (stage 0, [`receive`]: lost messages drop the edge's terms).
#[inline]
pub fn pair_terms<R: Real>(
    p: &Params<R>,
    sw: &Switches,
    g: &Graph<R>,
    link: &Link<R>,
    step: u32,
    s: &[UavState<R>],
    i: usize,
) -> Terms<R> {
    pair_terms_from(p, sw, g, s[i], i, |e, j| receive(link, e as u32, step, s[j]))
}

/// Stage 1 for UAV i whose controller believes its state is `me`, with what it received over
/// edge e from j given by `received(e, j)` (None: nothing, the edge's terms dropped). The plain
/// step passes [`receive`] of the previous states; `step::world` delayed and held messages.
#[inline(always)]
pub fn pair_terms_from<R: Real>(
    p: &Params<R>,
    sw: &Switches,
    g: &Graph<R>,
    me: UavState<R>,
    i: usize,
    mut received: impl FnMut(usize, usize) -> Option<UavState<R>>,
) -> Terms<R> {
    let mut t = Terms::default();
    for e in g.row(i) {
        let j = g.src[e] as usize;
        let ep = g.edge[e];
        let Some(other) = received(e, j) else {
            continue;
        };
        let rel = sub(me.pos, other.pos);
        let d = norm(rel);
        let u = unit_from(rel, d, i, j);
        // (9): a_ij [ (b/c) g − k_ij d ] u_ij on D, saturated inside d_min.
        if sw.iapf {
            t.vt = add(t.vt, scale(u, iapf_magnitude(d, p, ep.k, ep.weight)));
        }
        // (28): P_i = Σ_{j∈A_i} a_ij u_ij.
        if in_active_set(d, p, sw.active_set) {
            t.p = add(t.p, scale(u, ep.weight));
        }
        // (22): −a_ij [ (ρ_iF − ρ_jF) + γ (v_i − v_j) ], with ρ_iF − ρ_jF = p_i − p_j − (off_i − off_j).
        let err = add(sub(rel, ep.rel_offset), scale(sub(me.vel, other.vel), p.gamma));
        t.af = sub(t.af, scale(err, ep.weight));
    }
    t
}
