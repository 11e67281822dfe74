//! Stage 0 with memory: delayed messages, held messages and the UAV's own-state estimate
//! (docs/model.md §11). Both CPU steps run it (`run::cpu::step_world`, and the lane kernel's
//! `LaneHistory`, `LaneHeld` and `LaneOwn`), and both GPU kernels (its twin `shaders/world.wgsl`;
//! docs/gpu.md).
//!
//! A rollout keeps the last H = 1 + (most steps a message is late) states of every UAV. The
//! message UAV i receives over edge e (from j) in step k (state k − 1 → k) is j's state after
//! step q = k − 1 − d, d the edge's delay in steps that step; it then goes through the link
//! model of [`super::link`] (loss, noise) as an instant message does. Before the start (q < 0)
//! the formation is taken to have flown at its initial velocity: j's state 0 moved back by
//! −q·dt. With `delay_compensation = "extrapolate"` the receiver moves the received position
//! forward by its age a = (k − 1) − q steps: p̂ = p + a·dt·v (dead reckoning, with the velocity
//! sent with it); with "none" it uses p as sent. With `lost_message = "hold"` a lost message is
//! replaced by the newest one received earlier over the edge, aged accordingly.
//!
//! Own-state estimate: the controller (stages 1-3) sees its own position and velocity with
//! Gaussian errors of σ_p, σ_v per component, drawn per (step, UAV); the vehicle (stage 4) and
//! the metrics fly the truth, and neighbours receive the truth (their own error is theirs).
//!
//! Draws (Threefry, docs/model.md §10): stream `Delay`, rollout key, counter `[0, e]` for the
//! edge's fixed delay and `[k, e]` for its jitter in step k; stream `Navigation`, rollout key,
//! counter `[k, i << 2 | d]`, d = 0..2 three Box-Muller pairs (pos x y, pos z vel x, vel y z).

use super::bank::BankToTurn;
use super::link::{Link, perturbed, receive};
use super::wind::{Wind, WindState};
use super::{Real, UavState};
use crate::model::config::{DelayCompensation, LostMessage};
use crate::model::rng::{normal_pair, threefry2x32_20};

/// The run's world constants ([`crate::model::plan::Model::world`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct World<R> {
    /// Step, s (the age of a message is a whole number of steps).
    pub dt: R,
    /// Base delay of every edge, steps.
    pub delay: u32,
    /// With per-edge draws, the most steps an edge's fixed delay may be (≥ `delay`).
    pub delay_max: u32,
    /// Jitter: a message is late by 0..=J further steps.
    pub jitter: u32,
    /// Dead reckoning of received positions.
    pub extrapolate: bool,
    /// A lost message is replaced by the last one held.
    pub hold: bool,
    /// σ of the own position estimate, m.
    pub own_pos_sigma: R,
    /// σ of the own velocity estimate, m/s.
    pub own_vel_sigma: R,
    /// Steady wind and gusts (docs/model.md §12), None in still air.
    pub wind: Option<Wind<R>>,
    /// The bank-to-turn vehicle (docs/model.md §13), None for the kinematic one.
    pub bank: Option<BankToTurn<R>>,
}

impl<R: Real> World<R> {
    /// States kept per UAV: the newest and the most steps a message is late.
    pub fn history_len(&self) -> usize {
        1 + self.delay_max.max(self.delay) as usize + self.jitter as usize
    }

    /// The base delay and the per-edge maximum of a run file, steps.
    pub fn delay_steps(c: &crate::model::config::RunConfig) -> (u32, u32) {
        let (l, dt) = (&c.links, c.run.dt_s);
        let delay = (l.delay_s / dt).round() as u32;
        (
            delay,
            l.delay_max_s
                .map_or(delay, |m| (m / dt).round() as u32)
                .max(delay),
        )
    }

    /// The world of a run file, or None when it asks for nothing of this module (the plain
    /// step then runs without it, exactly as before).
    pub fn of(c: &crate::model::config::RunConfig) -> Option<Self> {
        let (l, r) = (&c.links, &c.randomize);
        let (delay, delay_max) = Self::delay_steps(c);
        let w = World {
            dt: R::of(c.run.dt_s),
            delay,
            delay_max,
            jitter: l.delay_jitter_steps,
            extrapolate: l.delay_compensation == DelayCompensation::Extrapolate,
            hold: l.lost_message == LostMessage::Hold,
            own_pos_sigma: R::of(r.own_position_sigma_m),
            own_vel_sigma: R::of(r.own_velocity_sigma_mps),
            wind: Wind::of(c),
            bank: BankToTurn::of(c),
        };
        let needed = w.history_len() > 1
            || w.hold
            || w.own_pos_sigma > R::zero()
            || w.own_vel_sigma > R::zero()
            || w.wind.is_some()
            || w.bank.is_some();
        needed.then_some(w)
    }
}

/// One rollout's world draws: its keys and each edge's fixed delay.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WorldEnv {
    /// The rollout's key of stream `Delay`.
    pub delay_key: [u32; 2],
    /// The rollout's key of stream `Navigation`.
    pub nav_key: [u32; 2],
    /// Each edge's fixed delay, steps.
    pub edge_delay: Vec<u32>,
    /// The rollout's key of stream `Wind`.
    pub wind_key: [u32; 2],
    /// Its steady wind, ground frame, m/s ([`super::wind::steady_wind`]).
    pub steady_wind: [f64; 3],
}

impl WorldEnv {
    /// [`WorldEnv::with_wind`] in still air, with `w`'s delays (for tests).
    #[cfg(test)]
    pub fn new<R: Real>(w: &World<R>, delay_key: [u32; 2], nav_key: [u32; 2], edges: usize) -> Self {
        Self::with_wind(w.delay, w.delay_max, delay_key, nav_key, edges, [0, 0], [0.0; 3])
    }

    /// A rollout's draws: the fixed delays of `edges` edges, `delay` each or uniform over
    /// `delay..=delay_max` (steps, [`World::delay_steps`]) from counter `[0, e]` (the top 24
    /// bits scaled, exact), and its keys and steady wind.
    pub fn with_wind(
        delay: u32,
        delay_max: u32,
        delay_key: [u32; 2],
        nav_key: [u32; 2],
        edges: usize,
        wind_key: [u32; 2],
        steady_wind: [f64; 3],
    ) -> Self {
        let span = u64::from(delay_max - delay) + 1;
        let edge_delay = (0..edges as u32)
            .map(|e| {
                if span == 1 {
                    delay
                } else {
                    delay + pick(threefry2x32_20([0, e], delay_key)[0], span)
                }
            })
            .collect();
        Self {
            delay_key,
            nav_key,
            edge_delay,
            wind_key,
            steady_wind,
        }
    }
}

/// 0..span from the top 24 bits of a word, uniform up to 2^-24 (exact integer arithmetic).
#[inline]
pub fn pick(word: u32, span: u64) -> u32 {
    ((u64::from(word >> 8) * span) >> 24) as u32
}

/// A message held by a receiver: the state as received (noise included) and the step whose
/// state it carries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Held<R> {
    /// The state as received.
    pub s: UavState<R>,
    /// The step q whose state it is.
    pub sent: i64,
}

/// What a rollout remembers: the last H states of every UAV and the held messages.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldState<R> {
    /// UAV j's state after step q at `hist[(q mod H) * n + j]`, for the H newest q ≥ 0.
    hist: Vec<UavState<R>>,
    /// The initial states (for q < 0).
    start: Vec<UavState<R>>,
    h: usize,
    n: usize,
    /// Per edge, the newest message received (with `hold`).
    held: Vec<Option<Held<R>>>,
    /// The wind each UAV feels, when there is wind.
    pub wind: Option<WindState<R>>,
    /// Each UAV's bank angle, rad (the bank-to-turn vehicle; wings level at the start).
    pub bank: Vec<R>,
    /// Each UAV's own state as its controller believes it this step (scratch of the step).
    pub estimate: Vec<UavState<R>>,
}

impl<R: Real> WorldState<R> {
    /// At the start: the initial states `s` are state 0.
    pub fn new(w: &World<R>, env: &WorldEnv, s: &[UavState<R>], edges: usize) -> Self {
        let (h, n) = (w.history_len(), s.len());
        let wind = w
            .wind
            .as_ref()
            .map(|wind| WindState::new(wind, env.steady_wind, env.wind_key, n));
        let mut hist = vec![UavState::default(); h * n];
        hist[..n].copy_from_slice(s);
        Self {
            hist,
            start: s.to_vec(),
            h,
            n,
            held: vec![None; if w.hold { edges } else { 0 }],
            wind,
            bank: vec![R::zero(); if w.bank.is_some() { n } else { 0 }],
            estimate: s.to_vec(),
        }
    }

    /// Records the states after step `k`.
    pub fn push(&mut self, k: u64, s: &[UavState<R>]) {
        let at = (k % self.h as u64) as usize * self.n;
        self.hist[at..at + self.n].copy_from_slice(s);
    }

    /// UAV j's state after step q (≤ the newest pushed, ≥ newest − H + 1); before the start,
    /// state 0 flown back at its velocity.
    pub fn state(&self, w: &World<R>, q: i64, j: usize) -> UavState<R> {
        if q < 0 {
            let s = self.start[j];
            let back = R::of(q as f64) * w.dt;
            return UavState {
                pos: std::array::from_fn(|c| s.pos[c] + back * s.vel[c]),
                vel: s.vel,
            };
        }
        self.hist[(q as u64 % self.h as u64) as usize * self.n + j]
    }

    /// What UAV i receives from j over edge `e` in step `step` (state step − 1 → step), after
    /// delay, link loss and noise, hold and dead reckoning; None when nothing is to be used.
    pub fn message(
        &mut self,
        w: &World<R>,
        env: &WorldEnv,
        link: &Link<R>,
        e: usize,
        j: usize,
        step: u32,
    ) -> Option<UavState<R>> {
        let now = i64::from(step) - 1;
        let mut d = env.edge_delay[e];
        if w.jitter > 0 {
            let word = threefry2x32_20([step, e as u32], env.delay_key)[0];
            d += pick(word, u64::from(w.jitter) + 1);
        }
        let sent = now - i64::from(d);
        let got = receive(link, e as u32, step, self.state(w, sent, j)).map(|s| Held { s, sent });
        let used = if w.hold {
            let slot = &mut self.held[e];
            // The receiver keeps the newest-stamped message it has had.
            if let Some(g) = got
                && slot.is_none_or(|h| g.sent >= h.sent)
            {
                *slot = Some(g);
            }
            *slot
        } else {
            got
        }?;
        let mut s = used.s;
        if w.extrapolate {
            let age = R::of((now - used.sent) as f64) * w.dt;
            for c in 0..3 {
                s.pos[c] = s.pos[c] + age * s.vel[c];
            }
        }
        Some(s)
    }
}

/// UAV i's own state as its controller believes it in step `step`: the truth plus its
/// navigation error (none when both σ are 0).
#[inline]
pub fn own_estimate<R: Real>(
    w: &World<R>,
    env: &WorldEnv,
    step: u32,
    i: usize,
    me: UavState<R>,
) -> UavState<R> {
    if w.own_pos_sigma == R::zero() && w.own_vel_sigma == R::zero() {
        return me;
    }
    let word = |d: u32| threefry2x32_20([step, ((i as u32) << 2) | d], env.nav_key);
    let pairs = [word(0), word(1), word(2)].map(normal_pair);
    perturbed(me, w.own_pos_sigma, w.own_vel_sigma, pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(delay: u32, jitter: u32, extrapolate: bool, hold: bool) -> World<f64> {
        World {
            dt: 0.1,
            delay,
            delay_max: delay,
            jitter,
            extrapolate,
            hold,
            own_pos_sigma: 0.0,
            own_vel_sigma: 0.0,
            wind: None,
            bank: None,
        }
    }

    fn at(x: f64) -> UavState<f64> {
        UavState {
            pos: [x, 0.0, 0.0],
            vel: [10.0, 0.0, 0.0],
        }
    }

    fn no_link() -> Link<f64> {
        Link::default()
    }

    #[test]
    fn a_delayed_message_is_the_state_sent_d_steps_ago_and_dead_reckoning_brings_it_to_now() {
        // UAV 0 flies at 10 m/s: x = 1 m per step of 0.1 s.
        for extrapolate in [false, true] {
            let w = world(3, 0, extrapolate, false);
            let env = WorldEnv::new(&w, [1, 2], [3, 4], 1);
            let mut st = WorldState::new(&w, &env, &[at(0.0)], 1);
            for k in 1..=10u32 {
                // Step k reads the states after step k − 1 (pushed), sent 3 steps earlier.
                let m = st.message(&w, &env, &no_link(), 0, 0, k).unwrap();
                let sent = f64::from(k) - 1.0 - 3.0; // x of the state sent (before 0: flown back)
                let want = if extrapolate { sent + 3.0 } else { sent };
                assert!(
                    (m.pos[0] - want).abs() < 1e-12,
                    "k {k} extrapolate {extrapolate}: {m:?}"
                );
                st.push(u64::from(k), &[at(f64::from(k))]);
            }
        }
    }

    #[test]
    fn jitter_and_per_edge_delays_stay_in_their_ranges_and_cover_them() {
        let mut w = world(2, 3, false, false);
        w.delay_max = 4;
        let env = WorldEnv::new(&w, [7, 8], [0, 0], 400);
        assert!(env.edge_delay.iter().all(|d| (2..=4).contains(d)));
        for d in 2..=4 {
            assert!(env.edge_delay.contains(&d), "delay {d} never drawn");
        }
        let mut st = WorldState::new(&w, &env, &[at(0.0)], 1);
        let mut seen = [0u32; 8];
        for k in 1..=2000u32 {
            let m = st.message(&w, &env, &no_link(), 0, 0, k).unwrap();
            let late = f64::from(k) - 1.0 - m.pos[0];
            seen[late.round() as usize] += 1;
            st.push(u64::from(k), &[at(f64::from(k))]);
        }
        let d0 = env.edge_delay[0] as usize;
        for (late, &count) in seen.iter().enumerate() {
            if (d0..=d0 + 3).contains(&late) {
                // 2000 / 4 = 500 each; 4 standard deviations ≈ 78.
                assert!((count as f64 - 500.0).abs() < 80.0, "late {late}: {count}");
            } else {
                assert_eq!(count, 0, "late {late}");
            }
        }
    }

    #[test]
    fn a_held_message_stands_in_for_a_lost_one_and_ages() {
        let w = world(0, 0, true, true);
        let env = WorldEnv::new(&w, [1, 1], [0, 0], 1);
        let all_lost = Link {
            key: [5, 6],
            loss_threshold: 1 << 24,
            active: true,
            ..Default::default()
        };
        let mut st = WorldState::new(&w, &env, &[at(0.0)], 1);
        // Nothing received yet: dropped.
        assert_eq!(st.message(&w, &env, &all_lost, 0, 0, 1), None);
        assert_eq!(st.message(&w, &env, &no_link(), 0, 0, 1), Some(at(0.0)));
        st.push(1, &[at(1.0)]);
        st.push(2, &[at(2.0)]);
        // In step 3 the message (state 2) is lost: state 0 held, two steps old, extrapolated.
        let m = st.message(&w, &env, &all_lost, 0, 0, 3).unwrap();
        assert!((m.pos[0] - 2.0).abs() < 1e-12, "{m:?}");
        // Without hold the same loss drops the edge.
        let mut drop = WorldState::new(&world(0, 0, true, false), &env, &[at(0.0)], 1);
        assert_eq!(
            drop.message(&world(0, 0, true, false), &env, &all_lost, 0, 0, 1),
            None
        );
    }

    #[test]
    fn the_own_estimate_has_the_stated_spread_and_the_truth_is_unchanged() {
        let mut w = world(0, 0, false, false);
        w.own_pos_sigma = 2.0;
        w.own_vel_sigma = 0.5;
        let env = WorldEnv::new(&w, [0, 0], [9, 9], 0);
        let n = 20_000u32;
        let (mut sp, mut sv) = (0.0, 0.0);
        for k in 1..=n {
            let e = own_estimate(&w, &env, k, 3, at(5.0));
            sp += (e.pos[1]).powi(2);
            sv += (e.vel[2]).powi(2);
        }
        let (sp, sv) = ((sp / f64::from(n)).sqrt(), (sv / f64::from(n)).sqrt());
        let tol = 4.0 / (2.0 * f64::from(n)).sqrt();
        assert!((sp / 2.0 - 1.0).abs() < tol, "σ_p {sp}");
        assert!((sv / 0.5 - 1.0).abs() < tol, "σ_v {sv}");
        // Different UAVs, different errors; σ 0: the truth.
        assert_ne!(
            own_estimate(&w, &env, 1, 0, at(0.0)),
            own_estimate(&w, &env, 1, 1, at(0.0))
        );
        assert_eq!(
            own_estimate(&world(0, 0, false, false), &env, 1, 0, at(0.0)),
            at(0.0)
        );
    }
}
