//! Stage 4: the vehicle follows the commanded velocity (docs/model.md §7).
//! Twin of `shaders/integrate.wgsl`.
//!
//! Orders (32) from v_cmd with the speed band and pitch limit, a first-order autopilot
//! a = (v_order − v)/τ split into tangential and normal parts and limited, then
//! semi-implicit Euler with the speed clamped to the band.

use super::{Params, Real, UavState, add, dot, in_range3, norm, scale, sub};

/// `x` limited to [lo, hi].
#[inline(always)]
pub fn clamp<R: Real>(x: R, lo: R, hi: R) -> R {
    x.max(lo).min(hi)
}

/// Orders (32) with the atan2 reading of docs/model.md §1: speed, pitch, heading of v_cmd,
/// clamped to the band and the pitch limit, and the velocity they describe. A v_cmd outside the
/// finite range (a component beyond ±f32::MAX, or NaN) has no orders: they are NaN, so the state
/// goes non-finite and the rollout stops (docs/model.md §9) rather than the limits clamping
/// garbage into a finite state.
#[inline(always)]
pub fn orders<R: Real>(p: &Params<R>, vcmd: [R; 3]) -> [R; 3] {
    if !in_range3(vcmd) {
        return [R::nan(); 3];
    }
    let speed = clamp(norm(vcmd), p.v_min, p.v_max);
    // No horizontal command: heading 0, as the lane kernel and the WGSL twin take it (atan2 at
    // the origin is undefined in SPIR-V, and atan2(0, −0) = π here).
    let h = vcmd[0].hypot(vcmd[1]);
    let psi = if h > R::zero() {
        vcmd[1].atan2(vcmd[0])
    } else {
        R::zero()
    };
    let theta = clamp(vcmd[2].atan2(h), -p.theta_max, p.theta_max);
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = psi.sin_cos();
    [speed * ct * cp, speed * ct * sp, speed * st]
}

/// The autopilot's acceleration towards `order`, split along v and normal to it and limited.
#[inline(always)]
pub fn limited_acceleration<R: Real>(p: &Params<R>, vel: [R; 3], order: [R; 3]) -> [R; 3] {
    let a = scale(sub(order, vel), R::one() / p.tau);
    let s = norm(vel);
    if s > R::zero() {
        let vh = scale(vel, R::one() / s);
        let at = dot(a, vh);
        let an = sub(a, scale(vh, at));
        let an_norm = norm(an);
        let an = if an_norm > p.a_n_max {
            scale(an, p.a_n_max / an_norm)
        } else {
            an
        };
        add(scale(vh, clamp(at, -p.a_t_max, p.a_t_max)), an)
    } else {
        // At rest there is no "along v": limit the whole vector by the tangential limit.
        let n = norm(a);
        if n > p.a_t_max { scale(a, p.a_t_max / n) } else { a }
    }
}

/// Stage 4 for one UAV: advances its state by dt and returns ‖a‖ (for the control effort).
// Always: a hot call of the plain step's loop; once the world step (run/cpu) called it too, the
// inliner left it out of line there, costing the plain step 20-25% (docs/performance.md).
#[inline(always)]
pub fn integrate<R: Real>(p: &Params<R>, me: &mut UavState<R>, vcmd: [R; 3]) -> R {
    let order = orders(p, vcmd);
    let a = limited_acceleration(p, me.vel, order);
    let mut v = add(me.vel, scale(a, p.dt));
    let s = norm(v);
    if s > p.v_max {
        v = scale(v, p.v_max / s);
    } else if s < p.v_min {
        v = if s > R::zero() {
            scale(v, p.v_min / s)
        } else {
            scale(order, p.v_min / norm(order))
        };
    }
    me.vel = v;
    me.pos = add(me.pos, scale(v, p.dt));
    norm(a)
}

/// The paper's vehicle parameters of stage 4 (dt 0.02 s, the rest 0), for the stage-4 tests of
/// this module, `wind` and `bank`.
#[cfg(test)]
pub(crate) fn test_vehicle() -> Params<f64> {
    Params {
        dt: 0.02,
        tau: 0.5,
        v_min: 32.0,
        v_max: 46.0,
        theta_max: 30f64.to_radians(),
        a_t_max: 5.0,
        a_n_max: 10.0,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Params<f64> {
        test_vehicle()
    }

    #[test]
    fn orders_respect_band_and_pitch_limit() {
        let p = params();
        let o = orders(&p, [100.0, 0.0, 0.0]);
        assert!((norm(o) - 46.0).abs() < 1e-12);
        let o = orders(&p, [1.0, 0.0, 0.0]);
        assert!((norm(o) - 32.0).abs() < 1e-12);
        let o = orders(&p, [0.0, 0.0, 40.0]); // straight up: pitch clamped to 30°
        assert!((o[2] / norm(o) - 0.5).abs() < 1e-12);
        // Northbound flight is defined (the paper's arctan(Vy/Vx) is not).
        let o = orders(&p, [0.0, 40.0, 0.0]);
        assert!(o[0].abs() < 1e-12 && (o[1] - 40.0).abs() < 1e-12);
    }

    #[test]
    fn acceleration_limits_split_tangential_and_normal() {
        let p = params();
        let vel = [40.0, 0.0, 0.0];
        let a = limited_acceleration(&p, vel, [46.0, 46.0, 0.0]);
        assert!((a[0] - 5.0).abs() < 1e-12, "tangential clamped to a_t");
        assert!((a[1] - 10.0).abs() < 1e-12, "normal clamped to a_n");
        let a = limited_acceleration(&p, vel, [40.5, 1.0, 0.0]);
        assert!(
            (a[0] - 1.0).abs() < 1e-12 && (a[1] - 2.0).abs() < 1e-12,
            "inside the limits: (order − v)/τ"
        );
    }

    #[test]
    fn speed_stays_in_band_at_the_limits() {
        let p = params();
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [46.0, 0.0, 0.0],
        };
        integrate(&p, &mut s, [200.0, 0.0, 0.0]);
        assert!((norm(s.vel) - 46.0).abs() < 1e-12);
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [32.0, 0.0, 0.0],
        };
        integrate(&p, &mut s, [-200.0, 0.0, 0.0]);
        assert!((norm(s.vel) - 32.0).abs() < 1e-12);
        assert!(
            (s.pos[0] - 32.0 * 0.02).abs() < 1e-12,
            "semi-implicit: p advances with the new v"
        );
    }
}
