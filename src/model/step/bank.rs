//! Stage 4 for a bank-to-turn vehicle (docs/model.md §13): the coordinated-turn guidance model
//! of Beard & McLain (*Small Unmanned Aircraft*, 2012, chapter 9) with first-order airspeed,
//! flight-path and roll loops and roll-angle and roll-rate limits. Both CPU steps run it (the
//! lane kernel's `integrate_bank_lanes`, the same step lane-wise), and both GPU kernels
//! (`shaders/bank.wgsl`).
//!
//! The vehicle's state is its air velocity (airspeed V, heading ψ, flight-path angle γ, all
//! relative to the air mass) and its bank angle φ. In a coordinated turn ψ̇ = (g/V) tan φ, which
//! in wind is B&M's χ̇ = (g/V_g) tan φ cos(χ − ψ) for the course χ of the ground velocity
//! v_air + w. Per step, from the commanded ground velocity v_cmd of (32):
//! 1. commanded air velocity c = v_cmd − w⁻ → V_c = ‖c‖ in the speed band, γ_c = atan2(c_z, c_h)
//!    within the pitch limit, ψ_c = atan2(c_y, c_x) (ψ where c has no horizontal part);
//! 2. V ← V + clamp((V_c − V)/τ, ±a_t)·dt, kept in the band;
//! 3. γ ← γ + clamp((γ_c − γ)/τ, ±a_n/V)·dt, kept within ±θ_max;
//! 4. the turn rate asked for r = wrap(ψ_c − ψ)/τ_ψ, bank command φ_c = atan(V r / g) within
//!    ±φ_max; φ ← φ + clamp((φ_c − φ)/τ_φ, ±p_max)·dt, within ±φ_max;
//! 5. ψ ← ψ + (g/V) tan φ · dt;
//! 6. v_air from (V, ψ, γ); v ← v_air + w⁺; p ← p + v·dt. The effort is ‖Δv_air‖/dt.

use super::integrate::clamp;
use super::{Params, Real, UavState, add, norm, scale, sub};

/// The bank-to-turn constants in precision R.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BankToTurn<R> {
    /// g, m/s².
    pub g: R,
    /// φ_max, rad.
    pub bank_max: R,
    /// p_max, rad/s.
    pub roll_rate_max: R,
    /// τ_φ, s.
    pub tau_roll: R,
    /// τ_ψ, s.
    pub tau_heading: R,
}

impl<R: Real> BankToTurn<R> {
    /// The run file's, when `uav.model = "bank-to-turn"`.
    pub fn of(c: &crate::model::config::RunConfig) -> Option<Self> {
        if c.uav.model != crate::model::config::VehicleModel::BankToTurn {
            return None;
        }
        let b = &c.uav.bank_to_turn;
        Some(Self {
            g: R::of(crate::model::config::G),
            bank_max: R::of(c.bank_max_deg().to_radians()),
            roll_rate_max: R::of(b.roll_rate_max_dps.to_radians()),
            tau_roll: R::of(b.roll_time_constant_s),
            tau_heading: R::of(b.heading_time_constant_s),
        })
    }
}

/// `x` wrapped into (−π, π].
#[inline(always)]
fn wrap<R: Real>(x: R) -> R {
    let tau = R::TAU();
    let mut y = x % tau;
    if y > R::PI() {
        y = y - tau;
    } else if y <= -R::PI() {
        y = y + tau;
    }
    y
}

/// Advances one bank-to-turn UAV by dt (its bank angle in `bank`), flying in the wind `before`
/// (state k − 1) and `now` (state k); returns ‖a‖ of the air velocity. A v_cmd outside the
/// finite range makes the state NaN, as in §7.
#[inline]
pub fn integrate_bank<R: Real>(
    p: &Params<R>,
    b: &BankToTurn<R>,
    me: &mut UavState<R>,
    bank: &mut R,
    vcmd: [R; 3],
    before: [R; 3],
    now: [R; 3],
) -> R {
    let zero = R::zero();
    let dt = p.dt;
    let air = sub(me.vel, before);
    let c = sub(vcmd, before);
    if !super::in_range3(c) {
        me.vel = [R::nan(); 3];
        me.pos = [R::nan(); 3];
        return R::nan();
    }
    let speed = norm(air);
    let h = air[0].hypot(air[1]);
    let psi = if h > zero { air[1].atan2(air[0]) } else { zero };
    let gamma = air[2].atan2(h);
    // 1. Orders.
    let speed_c = clamp(norm(c), p.v_min, p.v_max);
    let ch = c[0].hypot(c[1]);
    let psi_c = if ch > zero { c[1].atan2(c[0]) } else { psi };
    let gamma_c = clamp(c[2].atan2(ch), -p.theta_max, p.theta_max);
    // 2. Airspeed.
    let v = clamp(
        speed + clamp((speed_c - speed) / p.tau, -p.a_t_max, p.a_t_max) * dt,
        p.v_min,
        p.v_max,
    );
    // 3. Flight path, its rate limited by the normal acceleration V γ̇ ≤ a_n.
    let gamma_rate = p.a_n_max / speed.max(p.v_min);
    let gamma = clamp(
        gamma + clamp((gamma_c - gamma) / p.tau, -gamma_rate, gamma_rate) * dt,
        -p.theta_max,
        p.theta_max,
    );
    // 4. Roll towards the bank that turns at the rate asked for.
    let rate = wrap(psi_c - psi) / b.tau_heading;
    let bank_c = clamp((v * rate / b.g).atan(), -b.bank_max, b.bank_max);
    let roll = clamp((bank_c - *bank) / b.tau_roll, -b.roll_rate_max, b.roll_rate_max);
    *bank = clamp(*bank + roll * dt, -b.bank_max, b.bank_max);
    // 5. Coordinated turn.
    let psi = psi + b.g / v * bank.tan() * dt;
    // 6. Air velocity, then over the ground.
    let (sg, cg) = gamma.sin_cos();
    let (sp, cp) = psi.sin_cos();
    let new_air = [v * cg * cp, v * cg * sp, v * sg];
    let a = scale(sub(new_air, air), R::one() / dt);
    me.vel = add(new_air, now);
    me.pos = add(me.pos, scale(me.vel, dt));
    norm(a)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Params<f64> {
        crate::model::step::integrate::test_vehicle()
    }

    fn vehicle() -> BankToTurn<f64> {
        BankToTurn {
            g: 9.80665,
            bank_max: (10.0f64 / 9.80665).atan(),
            roll_rate_max: 60f64.to_radians(),
            tau_roll: 0.25,
            tau_heading: 1.0,
        }
    }

    #[test]
    fn a_turn_rolls_at_the_rate_limit_then_turns_at_the_bank_limit() {
        let (p, b) = (params(), vehicle());
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [40.0, 0.0, 0.0],
        };
        let mut bank = 0.0;
        // Ordered to fly north (90° left): the bank grows at most 60°/s.
        let mut prev = 0.0;
        for k in 0..200 {
            integrate_bank(&p, &b, &mut s, &mut bank, [0.0, 40.0, 0.0], [0.0; 3], [0.0; 3]);
            assert!(bank - prev <= 60f64.to_radians() * 0.02 + 1e-12, "step {k}");
            assert!(bank <= b.bank_max + 1e-12);
            prev = bank;
            if k == 5 {
                assert!(
                    (bank - 6.0 * 60f64.to_radians() * 0.02).abs() < 1e-9,
                    "rate-limited roll-in"
                );
            }
        }
        // After 4 s at the bank limit the heading has turned at (g/V) tan φ_max = 0.25 rad/s.
        let heading = s.vel[1].atan2(s.vel[0]);
        assert!(heading > 0.6 && heading < 1.2, "heading {heading}");
        assert!((norm(s.vel) - 40.0).abs() < 1e-9, "speed held");
        // Straight and level flight stays so, wings level.
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [40.0, 0.0, 0.0],
        };
        let mut bank = 0.0;
        integrate_bank(&p, &b, &mut s, &mut bank, [40.0, 0.0, 0.0], [0.0; 3], [0.0; 3]);
        assert_eq!((s.vel, bank), ([40.0, 0.0, 0.0], 0.0));
        assert!((s.pos[0] - 0.8).abs() < 1e-12);
    }

    #[test]
    fn the_band_and_the_pitch_limit_act_on_the_air_velocity() {
        let (p, b) = (params(), vehicle());
        // 10 m/s tailwind, 56 m/s ground speed = 46 m/s airspeed: asking for more keeps it.
        let tail = [10.0, 0.0, 0.0];
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [56.0, 0.0, 0.0],
        };
        let mut bank = 0.0;
        integrate_bank(&p, &b, &mut s, &mut bank, [200.0, 0.0, 0.0], tail, tail);
        assert!((s.vel[0] - 56.0).abs() < 1e-9, "{s:?}");
        // A climb order steeper than θ_max ends at θ_max (approached with τ = 0.5 s: after
        // 10 s within 0.5·e^-20 ≈ 1e-9 rad, never beyond).
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [40.0, 0.0, 0.0],
        };
        for _ in 0..500 {
            integrate_bank(&p, &b, &mut s, &mut bank, [10.0, 0.0, 40.0], [0.0; 3], [0.0; 3]);
        }
        let gamma = s.vel[2].atan2(s.vel[0].hypot(s.vel[1]));
        assert!(
            gamma <= p.theta_max + 1e-12 && p.theta_max - gamma < 1e-8,
            "γ {gamma}"
        );
    }
}
