//! Stage 0: what UAV i receives from neighbour j over edge e in step k. Twin of
//! `shaders/link.wgsl`.
//!
//! With probability p the message is lost and the edge contributes nothing that step (no IAPF,
//! no NSB row, no consensus term): the receiver has no fresh state of j, and we do not invent
//! one. (Holding the last received state instead would need per-edge memory and an age limit;
//! dropping keeps the step stateless, is the packet-drop model of the consensus literature, and
//! errs on the unsafe side for the repulsive term, which is what a safety evaluation should
//! see.) Otherwise j's position and velocity arrive with independent Gaussian noise of σ_p and
//! σ_v per component. Draws: Threefry under the rollout's link key, counter `[k, e << 2 | d]`:
//! d = 0 the loss word, d = 1..3 three Box-Muller pairs (pos x y, pos z vel x, vel y z).

use super::{Real, UavState};
use crate::model::rng::{link_word, normal_pair, threefry2x32_20};

/// One rollout's link model.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Link<R> {
    /// The rollout's key of the link stream ([`crate::model::rng::rollout_key`]).
    pub key: [u32; 2],
    /// A message is lost when the top 24 bits of its loss word are below this (p · 2^24).
    pub loss_threshold: u32,
    /// σ of received positions, m.
    pub pos_sigma: R,
    /// σ of received velocities, m/s.
    pub vel_sigma: R,
    /// Whether any of the above is non-zero (otherwise nothing is drawn).
    pub active: bool,
}

/// p as the integer threshold on the 24-bit uniform: exact, so both backends decide alike.
pub fn loss_threshold(p: f64) -> u32 {
    (p.clamp(0.0, 1.0) * 16_777_216.0).round() as u32
}

/// The state of neighbour `other` as received over edge `e` in step `step`, or None if lost.
#[inline]
pub fn receive<R: Real>(l: &Link<R>, e: u32, step: u32, other: UavState<R>) -> Option<UavState<R>> {
    if !l.active {
        return Some(other);
    }
    let word = |d: u32| threefry2x32_20([step, link_word(e, d)], l.key);
    if l.loss_threshold > 0 && (word(0)[0] >> 8) < l.loss_threshold {
        return None;
    }
    if l.pos_sigma == R::zero() && l.vel_sigma == R::zero() {
        return Some(other);
    }
    let pairs = [word(1), word(2), word(3)].map(normal_pair);
    Some(perturbed(other, l.pos_sigma, l.vel_sigma, pairs))
}

/// `s` with Gaussian errors of σ_p on each position and σ_v on each velocity component, from
/// three Box-Muller pairs in the order (pos x y, pos z + vel x, vel y z). Also the own-state
/// estimate of `step::world`.
#[inline(always)]
pub(crate) fn perturbed<R: Real>(s: UavState<R>, sp: R, sv: R, pairs: [[f64; 2]; 3]) -> UavState<R> {
    let [a, b, c] = pairs;
    let z = |x: f64| R::of(x);
    UavState {
        pos: [
            s.pos[0] + sp * z(a[0]),
            s.pos[1] + sp * z(a[1]),
            s.pos[2] + sp * z(b[0]),
        ],
        vel: [
            s.vel[0] + sv * z(b[1]),
            s.vel[1] + sv * z(c[0]),
            s.vel[2] + sv * z(c[1]),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn link(p: f64, sp: f64, sv: f64) -> Link<f64> {
        Link {
            key: crate::model::rng::rollout_key(5, 0, 3, crate::model::rng::Stream::Link),
            loss_threshold: loss_threshold(p),
            pos_sigma: sp,
            vel_sigma: sv,
            active: p > 0.0 || sp > 0.0 || sv > 0.0,
        }
    }

    const S: UavState<f64> = UavState {
        pos: [100.0, -20.0, 1000.0],
        vel: [27.0, 3.0, -1.0],
    };

    #[test]
    fn loss_happens_at_the_stated_rate_and_never_or_always_at_the_ends() {
        let n = 20_000u32;
        for p in [0.0, 0.1, 0.5, 1.0] {
            let l = link(p, 0.0, 0.0);
            let lost = (0..n)
                .filter(|k| receive(&l, k % 7, k / 7 + 1, S).is_none())
                .count() as f64;
            let sd = (f64::from(n) * p * (1.0 - p)).sqrt();
            assert!(
                (lost - f64::from(n) * p).abs() <= 4.0 * sd + 1e-9,
                "p {p}: {lost} lost of {n}"
            );
        }
        // Without loss and noise the state passes unchanged and nothing is drawn.
        assert_eq!(receive(&link(0.0, 0.0, 0.0), 3, 9, S), Some(S));
    }

    #[test]
    fn noise_has_zero_mean_and_the_stated_spread_per_component() {
        let l = link(0.0, 0.5, 0.2);
        let n = 20_000u32;
        let mut sum = [0.0f64; 6];
        let mut sq = [0.0f64; 6];
        for k in 0..n {
            let r = receive(&l, k % 10, k / 10 + 1, S).expect("no loss");
            for c in 0..3 {
                let (dp, dv) = (r.pos[c] - S.pos[c], r.vel[c] - S.vel[c]);
                sum[c] += dp;
                sq[c] += dp * dp;
                sum[3 + c] += dv;
                sq[3 + c] += dv * dv;
            }
        }
        for c in 0..6 {
            let sigma = if c < 3 { 0.5 } else { 0.2 };
            let mean = sum[c] / f64::from(n);
            let sd = (sq[c] / f64::from(n) - mean * mean).sqrt();
            // Standard errors: σ/√n for the mean, ≈ σ/√(2n) for the sd; allow 4 of them.
            assert!(
                mean.abs() < 4.0 * sigma / f64::from(n).sqrt(),
                "component {c}: mean {mean}"
            );
            assert!(
                (sd - sigma).abs() < 4.0 * sigma / (2.0 * f64::from(n)).sqrt(),
                "component {c}: sd {sd}"
            );
        }
        // Different edges and steps see different noise; the same (edge, step) the same noise.
        assert_ne!(receive(&l, 1, 1, S), receive(&l, 2, 1, S));
        assert_ne!(receive(&l, 1, 1, S), receive(&l, 1, 2, S));
        assert_eq!(receive(&l, 1, 1, S), receive(&l, 1, 1, S));
    }
}
