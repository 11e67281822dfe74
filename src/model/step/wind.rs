//! Wind (docs/model.md §12): a steady wind, randomized per rollout, plus Dryden turbulence
//! discretized exactly for the step, and the vehicle flying in it. Both CPU steps run it (the
//! lane kernel's `LaneWind` steps every lane's [`WindState`] at once), and both GPU kernels (its
//! twin `shaders/wind.wgsl`).
//!
//! Gusts, per UAV, along the nominal course (u), across it (v) and vertical (w), driven by unit
//! white noise at the nominal airspeed V:
//! - u: first-order Gauss-Markov, u' = −(V/L_u)u + σ_u √(2V/L_u) ξ; its autocorrelation is
//!   σ_u² e^{−Vτ/L_u}. Exact step: u ← φu + σ_u √(1 − φ²) z, φ = e^{−V dt/L_u}.
//! - v, w: the Dryden transverse filter H(s) = σ √(L/V) (1 + √3 (L/V) s)/(1 + (L/V) s)², whose
//!   output has variance σ² and autocorrelation σ² (1 − Vτ/(2L)) e^{−Vτ/L}. In state space
//!   x' = F x + G ξ, y = C x; the exact step x ← Φx + η, Φ = e^{F dt}, η ~ N(0, Q_d),
//!   Q_d = ∫₀^dt e^{Fs} G Gᵀ e^{Fᵀs} ds, both from one matrix exponential (Van Loan 1978).
//!
//! The gusts of different UAVs share a fraction of their driving noise: z_i = √ρ z_shared +
//! √(1 − ρ) z_own,i, so each UAV's gust is a Dryden process and any two have correlation ρ at
//! every lag (ρ = 1 one shared field, ρ = 0 independent). The first state is drawn from the
//! stationary distribution the same way.
//!
//! Draws: stream `Wind`, key of the rollout, counter `[k, s << 3 | d]`: s = 0 the shared
//! noise, s = i + 1 UAV i's own; k = 0: the stationary start (d = 0..2) and, s = 0, d = 7, the
//! per-rollout steady wind; k ≥ 1: the noise of step k (d = 0..2: three Box-Muller pairs,
//! normals 0 → u, 1-2 → v, 3-4 → w, 5 unused).

use nalgebra::{Matrix2, Matrix4};

use super::integrate::integrate;
use super::{Params, Real, UavState, add, sub};
use crate::model::rng::{normal_pair, threefry2x32_20};

/// One Dryden component's exact step and stationary start (f64).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transverse {
    /// Φ = e^{F dt}.
    pub phi: Matrix2<f64>,
    /// Lower Cholesky factor of Q_d.
    pub q: Matrix2<f64>,
    /// Lower Cholesky factor of the stationary covariance P (P = ΦPΦᵀ + Q_d).
    pub p: Matrix2<f64>,
    /// The output row C (y = C x).
    pub c: [f64; 2],
}

impl Transverse {
    /// The transverse filter of σ, L at airspeed V, stepped by dt.
    pub fn new(sigma: f64, length: f64, v: f64, dt: f64) -> Self {
        let a = v / length;
        let k = sigma * (length / v).sqrt();
        // H(s) = K a (a + √3 s)/(s + a)²: controllable canonical form.
        let f = Matrix2::new(0.0, 1.0, -a * a, -2.0 * a);
        let c = [k * a * a, k * 3f64.sqrt() * a];
        // Van Loan: exp([[−F, GGᵀ], [0, Fᵀ]] dt) = [[·, Φ⁻¹Q_d], [0, Φᵀ]].
        let mut m = Matrix4::zeros();
        m.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-f * dt));
        m[(1, 3)] = dt; // G Gᵀ = e₂e₂ᵀ
        m.fixed_view_mut::<2, 2>(2, 2).copy_from(&(f.transpose() * dt));
        let e = m.exp();
        let phi = e.fixed_view::<2, 2>(2, 2).transpose();
        let qd = phi * e.fixed_view::<2, 2>(0, 2);
        let qd = (qd + qd.transpose()) * 0.5;
        let p = stationary(&phi, &qd);
        Self {
            phi,
            q: cholesky2(&qd),
            p: cholesky2(&p),
            c,
        }
    }

    /// Var(y) of the stationary process, C P Cᵀ.
    pub fn variance(&self) -> f64 {
        self.autocovariance(0)
    }

    /// Cov(y_k, y_{k+lag}) of the stationary discrete process, C Φ^lag P Cᵀ.
    pub fn autocovariance(&self, lag: u32) -> f64 {
        let p = self.p * self.p.transpose();
        let c = nalgebra::RowVector2::new(self.c[0], self.c[1]);
        (c * self.phi.pow(lag) * p * c.transpose())[(0, 0)]
    }
}

/// The continuous transverse Dryden autocorrelation σ² (1 − Vτ/(2L)) e^{−Vτ/L}.
pub fn transverse_autocorrelation(sigma: f64, length: f64, v: f64, tau: f64) -> f64 {
    let x = v * tau / length;
    sigma * sigma * (1.0 - 0.5 * x) * (-x).exp()
}

/// P solving P = Φ P Φᵀ + Q (vec form, a 4×4 solve).
fn stationary(phi: &Matrix2<f64>, q: &Matrix2<f64>) -> Matrix2<f64> {
    let kron = phi.kronecker(phi);
    let lhs = Matrix4::identity() - kron;
    // Column-major vec.
    let rhs = nalgebra::Vector4::new(q[(0, 0)], q[(1, 0)], q[(0, 1)], q[(1, 1)]);
    let x = lhs.lu().solve(&rhs).expect("Φ is stable");
    let p = Matrix2::new(x[0], x[2], x[1], x[3]);
    (p + p.transpose()) * 0.5
}

/// Lower Cholesky factor of a 2×2 symmetric positive semi-definite matrix.
fn cholesky2(m: &Matrix2<f64>) -> Matrix2<f64> {
    let l00 = m[(0, 0)].max(0.0).sqrt();
    let l10 = if l00 > 0.0 { m[(1, 0)] / l00 } else { 0.0 };
    let l11 = (m[(1, 1)] - l10 * l10).max(0.0).sqrt();
    Matrix2::new(l00, 0.0, l10, l11)
}

/// The run's wind constants in precision R ([`crate::model::plan::Model::wind`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wind<R> {
    /// Gusts on (otherwise only the steady wind).
    pub gusts: bool,
    /// u's φ and σ√(1 − φ²).
    pub u: [R; 2],
    /// v's and w's Φ (row-major), Q_d's factor (row-major), P's factor, C.
    pub vw: [[R; 14]; 2],
    /// √ρ and √(1 − ρ).
    pub mix: [R; 2],
    /// Unit vectors of the gust axes in the ground frame: along the nominal course, across it
    /// (to its left), up.
    pub axes: [[R; 3]; 3],
}

impl<R: Real> Wind<R> {
    /// One shared gust field: no UAV draws noise of its own (ρ = 1), so every UAV's filters
    /// start from the same draw, take the same noise and stay equal; the steps advance the
    /// first UAV's and give every UAV its wind.
    pub fn shared_only(&self) -> bool {
        self.mix[1] == R::zero()
    }

    /// How many of `uavs` UAVs' gust filters a step advances: the first only with one shared
    /// field ([`Self::shared_only`]; the others take its gust), else every one.
    pub fn stepped_gusts(&self, uavs: usize) -> usize {
        if self.shared_only() { uavs.min(1) } else { uavs }
    }

    /// The wind of a run file, or None in still air.
    pub fn of(c: &crate::model::config::RunConfig) -> Option<Self> {
        let w = &c.wind;
        let gust = w.gust_sigma();
        let steady = w.velocity_mps.iter().any(|x| *x != 0.0) || w.speed_sigma_mps > 0.0;
        if !steady && gust.is_none() {
            return None;
        }
        let v = c.formation.initial_speed_mps;
        let dt = c.run.dt_s;
        let (sigma, length) = (gust.unwrap_or([0.0; 3]), w.gust_length());
        let phi = (-v * dt / length[0]).exp();
        let pack = |t: &Transverse| -> [R; 14] {
            let m = |x: &Matrix2<f64>| [x[(0, 0)], x[(0, 1)], x[(1, 0)], x[(1, 1)]];
            let mut out = [R::zero(); 14];
            for (k, x) in m(&t.phi)
                .into_iter()
                .chain(m(&t.q))
                .chain(m(&t.p))
                .chain(t.c)
                .enumerate()
            {
                out[k] = R::of(x);
            }
            out
        };
        let psi = c.formation.initial_heading_deg.to_radians();
        let (sp, cp) = psi.sin_cos();
        let rho = w.gust_correlation;
        Some(Self {
            gusts: gust.is_some(),
            u: [R::of(phi), R::of(sigma[0] * (1.0 - phi * phi).sqrt())],
            vw: [
                pack(&Transverse::new(sigma[1], length[1], v, dt)),
                pack(&Transverse::new(sigma[2], length[2], v, dt)),
            ],
            mix: [R::of(rho.sqrt()), R::of((1.0 - rho).sqrt())],
            axes: [
                [R::of(cp), R::of(sp), R::zero()],
                [R::of(-sp), R::of(cp), R::zero()],
                [R::zero(), R::zero(), R::one()],
            ],
        })
    }
}

/// A rollout's steady wind: the run file's, with its horizontal speed and direction drawn
/// (counter `[0, 7]` of the rollout's `Wind` key; see the module docs).
pub fn steady_wind(c: &crate::model::config::WindSection, key: [u32; 2]) -> [f64; 3] {
    let w = c.velocity_mps;
    if c.speed_sigma_mps == 0.0 && c.direction_sigma_deg == 0.0 {
        return w;
    }
    let z = normal_pair(threefry2x32_20([0, 7], key));
    let speed = (w[0].hypot(w[1]) + c.speed_sigma_mps * z[0]).abs();
    let dir = w[1].atan2(w[0]) + (c.direction_sigma_deg * z[1]).to_radians();
    let (s, co) = dir.sin_cos();
    [speed * co, speed * s, w[2]]
}

/// The six standard normals of process s (0 shared, i + 1 UAV i) in step k.
fn normals(key: [u32; 2], k: u32, s: u32) -> [f64; 6] {
    let w = |d: u32| normal_pair(threefry2x32_20([k, (s << 3) | d], key));
    let (a, b, c) = (w(0), w(1), w(2));
    [a[0], a[1], b[0], b[1], c[0], c[1]]
}

/// One rollout's wind as it flies: the steady wind and each UAV's gust state.
#[derive(Clone, Debug, PartialEq)]
pub struct WindState<R> {
    /// The rollout's key of stream `Wind`.
    key: [u32; 2],
    /// The steady wind, ground frame, m/s.
    pub steady: [R; 3],
    /// Per UAV: u, then v's and w's two states.
    gust: Vec<[R; 5]>,
    /// Per UAV, the wind it feels now (steady + gust), ground frame, m/s.
    pub now: Vec<[R; 3]>,
    /// The same one step earlier (before the last [`WindState::advance`]).
    pub before: Vec<[R; 3]>,
}

impl<R: Real> WindState<R> {
    /// At t = 0: the gusts drawn from their stationary distribution.
    pub fn new(w: &Wind<R>, steady: [f64; 3], key: [u32; 2], n: usize) -> Self {
        let mut st = Self {
            key,
            steady: steady.map(R::of),
            gust: vec![[R::zero(); 5]; n],
            now: vec![steady.map(R::of); n],
            before: vec![steady.map(R::of); n],
        };
        if w.gusts {
            let shared = if w.mix[0] == R::zero() {
                [0.0; 6]
            } else {
                normals(key, 0, 0)
            };
            for i in 0..n {
                let z = mixed(w, &shared, key, 0, i as u32 + 1);
                let g = &mut st.gust[i];
                g[0] = w.u[1] / (R::one() - w.u[0] * w.u[0]).sqrt() * z[0];
                for (c, t) in w.vw.iter().enumerate() {
                    // x = chol(P) z.
                    g[1 + 2 * c] = t[8] * z[1 + 2 * c];
                    g[2 + 2 * c] = t[10] * z[1 + 2 * c] + t[11] * z[2 + 2 * c];
                }
            }
            st.update_now(w);
            st.before.copy_from_slice(&st.now);
        }
        st
    }

    /// Advances every UAV's gust by step k's noise: `before` is then the wind of state k − 1,
    /// `now` that of state k.
    pub fn advance(&mut self, w: &Wind<R>, k: u32) {
        if !w.gusts {
            return;
        }
        std::mem::swap(&mut self.before, &mut self.now);
        let shared = if w.mix[0] == R::zero() {
            [0.0; 6]
        } else {
            normals(self.key, k, 0)
        };
        // One shared field: the first UAV's step is every UAV's (`Wind::shared_only`).
        let uniform = w.shared_only();
        for i in 0..w.stepped_gusts(self.gust.len()) {
            let z = mixed(w, &shared, self.key, k, i as u32 + 1);
            let g = &mut self.gust[i];
            g[0] = w.u[0] * g[0] + w.u[1] * z[0];
            for (c, t) in w.vw.iter().enumerate() {
                let (x0, x1) = (g[1 + 2 * c], g[2 + 2 * c]);
                let (z0, z1) = (z[1 + 2 * c], z[2 + 2 * c]);
                g[1 + 2 * c] = t[0] * x0 + t[1] * x1 + t[4] * z0;
                g[2 + 2 * c] = t[2] * x0 + t[3] * x1 + t[6] * z0 + t[7] * z1;
            }
        }
        if uniform && let Some((first, rest)) = self.gust.split_first_mut() {
            rest.fill(*first);
        }
        self.update_now(w);
    }

    /// UAV i's gust state: u, then v's and w's two filter states.
    pub fn gust_state(&self, i: usize) -> [R; 5] {
        self.gust[i]
    }

    /// UAV i's gust along, across and up (m/s).
    pub fn gust(&self, w: &Wind<R>, i: usize) -> [R; 3] {
        let g = &self.gust[i];
        let out = |t: &[R; 14], a: R, b: R| t[12] * a + t[13] * b;
        [g[0], out(&w.vw[0], g[1], g[2]), out(&w.vw[1], g[3], g[4])]
    }

    fn update_now(&mut self, w: &Wind<R>) {
        for i in 0..self.gust.len() {
            let [u, v, up] = self.gust(w, i);
            self.now[i] = std::array::from_fn(|c| {
                self.steady[c] + u * w.axes[0][c] + v * w.axes[1][c] + up * w.axes[2][c]
            });
        }
    }
}

/// √ρ z_shared + √(1 − ρ) z_own of process `s` in step k, in R (a part whose weight is 0 is not
/// drawn: with one shared field, ρ = 1, no UAV draws its own noise).
fn mixed<R: Real>(w: &Wind<R>, shared: &[f64; 6], key: [u32; 2], k: u32, s: u32) -> [R; 6] {
    if w.shared_only() {
        return shared.map(R::of);
    }
    let own = normals(key, k, s);
    if w.mix[0] == R::zero() {
        return own.map(R::of);
    }
    std::array::from_fn(|c| w.mix[0] * R::of(shared[c]) + w.mix[1] * R::of(own[c]))
}

/// Stage 4 in wind: the vehicle flies in the air mass. Its air velocity v − w_before is what the
/// speed band, the pitch limit and the acceleration limits act on (the commanded ground
/// velocity becomes the commanded air velocity v_cmd − w_before); afterwards the ground velocity
/// is the new air velocity plus the wind now, and the position moves with it. Returns ‖a‖.
#[inline]
pub fn integrate_in_wind<R: Real>(
    p: &Params<R>,
    me: &mut UavState<R>,
    vcmd: [R; 3],
    before: [R; 3],
    now: [R; 3],
) -> R {
    let mut air = UavState {
        pos: me.pos,
        vel: sub(me.vel, before),
    };
    let a = integrate(p, &mut air, sub(vcmd, before));
    me.vel = add(air.vel, now);
    me.pos = add(me.pos, super::scale(me.vel, p.dt));
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_discrete_transverse_filter_has_the_continuous_models_variance_and_autocorrelation() {
        // Medium-altitude moderate turbulence at the paper's 39 m/s, for two steps.
        for dt in [0.02, 0.5] {
            let (sigma, l, v) = (3.0, 533.0, 39.0);
            let t = Transverse::new(sigma, l, v, dt);
            assert!(
                (t.variance() - sigma * sigma).abs() < 1e-9 * sigma * sigma,
                "{}",
                t.variance()
            );
            for lag in [1u32, 10, 100, 683, 2000] {
                let want = transverse_autocorrelation(sigma, l, v, f64::from(lag) * dt);
                let got = t.autocovariance(lag);
                assert!(
                    (got - want).abs() < 1e-9 * sigma * sigma,
                    "dt {dt} lag {lag}: {got} vs {want}"
                );
            }
        }
    }

    fn wind(rho: f64) -> Wind<f64> {
        let toml = format!(
            "name = \"w\"\n[formation]\npreset = \"paper\"\n[wind]\nturbulence = \"moderate\"\ngust_correlation = {rho}\n"
        );
        Wind::of(&crate::model::config::parse(&toml, "w.toml").unwrap()).unwrap()
    }

    #[test]
    fn simulated_gusts_have_the_stated_variance_autocorrelation_and_cross_correlation() {
        // 2000 rollouts × 2 UAVs from the stationary start, 400 steps of 0.02 s: the sample
        // variance at the end, the correlation over 200 steps (4 s) and between the two UAVs,
        // each against the model within 4 standard errors.
        let rho = 0.6;
        let w = wind(rho);
        let (sigma, l, v, dt) = (3.0f64, 533.0f64, 39.0f64, 0.02f64);
        let reps = 2000;
        let mut at0 = Vec::new();
        let mut at_end = Vec::new();
        for r in 0..reps {
            let key = [r, 77];
            let mut st = WindState::new(&w, [0.0; 3], key, 2);
            let first: Vec<[f64; 3]> = (0..2).map(|i| st.gust(&w, i)).collect();
            for k in 1..=200u32 {
                st.advance(&w, k);
            }
            at0.push(first);
            at_end.push((0..2).map(|i| st.gust(&w, i)).collect::<Vec<_>>());
        }
        let n = f64::from(reps);
        for comp in 0..3 {
            let var = at_end.iter().map(|g| g[0][comp] * g[0][comp]).sum::<f64>() / n;
            let se = sigma * sigma * (2.0 / n).sqrt();
            assert!(
                (var - sigma * sigma).abs() < 4.0 * se,
                "component {comp}: var {var}"
            );
            let lag = 200.0 * dt;
            let want = if comp == 0 {
                sigma * sigma * (-v * lag / l).exp()
            } else {
                transverse_autocorrelation(sigma, l, v, lag)
            };
            let cov = at0
                .iter()
                .zip(&at_end)
                .map(|(a, b)| a[0][comp] * b[0][comp])
                .sum::<f64>()
                / n;
            assert!(
                (cov - want).abs() < 4.0 * se,
                "component {comp}: lag cov {cov} vs {want}"
            );
            let cross = at_end.iter().map(|g| g[0][comp] * g[1][comp]).sum::<f64>() / n;
            assert!(
                (cross - rho * sigma * sigma).abs() < 4.0 * se,
                "component {comp}: cross {cross}"
            );
        }
    }

    #[test]
    fn limits_act_on_the_airspeed_and_the_ground_velocity_carries_the_wind() {
        let p = crate::model::step::integrate::test_vehicle();
        // A 10 m/s tailwind: flying at the top of the band through the air is 56 m/s over the
        // ground, however fast the command.
        let tail = [10.0, 0.0, 0.0];
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [56.0, 0.0, 0.0],
        };
        integrate_in_wind(&p, &mut s, [200.0, 0.0, 0.0], tail, tail);
        assert!((s.vel[0] - 56.0).abs() < 1e-12, "{s:?}");
        assert!((s.pos[0] - 56.0 * 0.02).abs() < 1e-12);
        // A 36 m/s headwind against a UAV at v_min told to slow to 26 m/s through the air: it
        // stays at 32 m/s airspeed, −4 m/s over the ground.
        let head = [-36.0, 0.0, 0.0];
        let mut s = UavState {
            pos: [0.0; 3],
            vel: [-4.0, 0.0, 0.0],
        };
        integrate_in_wind(&p, &mut s, [-10.0, 0.0, 0.0], head, head);
        assert!((s.vel[0] + 4.0).abs() < 1e-12, "{s:?}");
        // Still air: exactly the plain stage 4.
        let mut a = UavState {
            pos: [1.0, 2.0, 3.0],
            vel: [30.0, 20.0, 1.0],
        };
        let mut b = a;
        let ea = integrate_in_wind(&p, &mut a, [35.0, 10.0, 0.0], [0.0; 3], [0.0; 3]);
        let eb = integrate(&p, &mut b, [35.0, 10.0, 0.0]);
        assert_eq!((a, ea), (b, eb));
    }

    #[test]
    fn the_steady_wind_is_drawn_per_rollout_with_the_stated_spread() {
        let mut c = crate::model::config::WindSection {
            velocity_mps: [10.0, 0.0, 1.0],
            ..Default::default()
        };
        assert_eq!(steady_wind(&c, [1, 2]), [10.0, 0.0, 1.0]);
        c.speed_sigma_mps = 2.0;
        c.direction_sigma_deg = 20.0;
        let n = 4000;
        let (mut s, mut s2, mut d2) = (0.0, 0.0, 0.0);
        for r in 0..n {
            let w = steady_wind(&c, [r, 5]);
            assert_eq!(w[2], 1.0);
            let sp = w[0].hypot(w[1]);
            s += sp;
            s2 += (sp - 10.0).powi(2);
            d2 += w[1].atan2(w[0]).to_degrees().powi(2);
        }
        let nf = f64::from(n);
        assert!(
            (s / nf - 10.0).abs() < 4.0 * 2.0 / nf.sqrt(),
            "mean speed {}",
            s / nf
        );
        assert!(((s2 / nf).sqrt() - 2.0).abs() < 0.1, "speed sd");
        assert!(((d2 / nf).sqrt() - 20.0).abs() < 1.0, "direction sd");
    }
}
