//! Stage 2: what the obstacles contribute to UAV i. Twin of `shaders/obstacle_terms.wgsl`.

use super::potential::obstacle_magnitude;
use super::{Obstacle, Params, Real, Switches, UavState, add, dot, norm, scale, sub};

/// Centre of obstacle `o` at time `t`.
#[inline(always)]
pub fn obstacle_center<R: Real>(o: &Obstacle<R>, t: R) -> [R; 3] {
    add(o.center, scale(o.vel, t))
}

/// Unit vector from the obstacle centre to the UAV (+z if they coincide) and its length.
#[inline(always)]
pub fn obstacle_geometry<R: Real>(me: &UavState<R>, center: [R; 3]) -> ([R; 3], R) {
    let rel = sub(me.pos, center);
    let r = norm(rel);
    let u = if r > R::zero() {
        scale(rel, R::one() / r)
    } else {
        [R::zero(), R::zero(), R::one()]
    };
    (u, r)
}

/// Closing speed V_io = −(v_i − w_o)·u_o (positive when the gap shrinks), docs/model.md §3.
#[inline(always)]
pub fn closing_speed<R: Real>(me: &UavState<R>, o: &Obstacle<R>, u: [R; 3]) -> R {
    -dot(sub(me.vel, o.vel), u)
}

/// Stage 2 for one UAV at time `t` (of the previous step): adds Σ_o V_io to `vt`.
// Always: a hot call of the plain step's loop; once the world step (run/cpu) called it too, the
// inliner left it out of line there, costing the plain step 20-25% (docs/performance.md).
#[inline(always)]
pub fn obstacle_terms<R: Real>(
    p: &Params<R>,
    sw: &Switches,
    obstacles: &[Obstacle<R>],
    t: R,
    me: &UavState<R>,
    vt: &mut [R; 3],
) {
    for o in obstacles {
        let (u, r) = obstacle_geometry(me, obstacle_center(o, t));
        let d_o = r - o.radius;
        let mag = obstacle_magnitude(d_o, closing_speed(me, o, u), p, sw.aux);
        *vt = add(*vt, scale(u, mag));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closing_speed_by_hand() {
        let o = Obstacle {
            center: [10.0, 0.0, 0.0],
            radius: 1.0,
            vel: [-2.0, 0.0, 0.0],
        };
        let me = UavState {
            pos: [0.0, 0.0, 0.0],
            vel: [3.0, 4.0, 0.0],
        };
        let (u, r) = obstacle_geometry(&me, obstacle_center(&o, 0.0));
        assert_eq!(u, [-1.0, 0.0, 0.0]);
        assert_eq!(r, 10.0);
        // Relative velocity (5, 4, 0) towards the obstacle along +x: closing at 5 m/s.
        assert_eq!(closing_speed(&me, &o, u), 5.0);
        let away = UavState {
            pos: [0.0, 0.0, 0.0],
            vel: [-3.0, 0.0, 0.0],
        };
        assert_eq!(closing_speed(&away, &o, u), -1.0, "opening at 1 m/s");
        assert_eq!(obstacle_center(&o, 2.0), [6.0, 0.0, 0.0]);
    }
}
