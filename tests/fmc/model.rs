//! Behaviour of the model on the paper scenario (docs/model.md §5, §6 and §8).
//!
//! Horizons and bounds, and why:
//! - Consensus alone: the slowest closed-loop root of (22) on the paper graph with γ = 2 has
//!   Re ≈ −0.52 1/s (`fmc check`), a time constant under 2 s, and the autopilot lag τ = 0.5 s adds
//!   little. After 60 s (> 30 time constants) the formation error must be below 1 mm, from about
//!   4 m at t = 0 (the paper starts the UAVs compressed to about half the desired offsets).
//! - Default reading: "within a few seconds" is read as 5 s for every neighbour distance to be
//!   back above r1 for good; "settles" as a formation error below 0.25 m for all of t ≥ 20 s (a
//!   few per cent of the 8 m side). The error cannot reach 0 under k = 0.0061, whose IAPF balance
//!   (4 m) differs from the desired 5.66 m edges (`fmc check` lists that).
//! - `all`: the literal (27) removes every neighbour direction from the consensus term, so the
//!   formation error must grow: above its value at t = 0 and ten times the default reading's.

use fmc::data::records::{RolloutRecord, Status};
use fmc::model::step::Precision;
use fmc::model::step::metrics::formation_error;
use fmc::model::step::to_precision;
use fmc::model::step::{Terms, UavState};
use fmc::run::cpu::{self, run_batch, simulate};

use crate::plan;

fn paper(duration: f64, extra: &str) -> String {
    paper_n(duration, 1, extra)
}

fn paper_n(duration: f64, rollouts: u32, extra: &str) -> String {
    format!(
        "name = \"t\"\n[run]\nduration_s = {duration}\nrollouts = {rollouts}\n[formation]\npreset = \"paper\"\n{extra}"
    )
}

fn one(toml: &str) -> RolloutRecord {
    let p = plan(toml);
    let m = p.model::<f64>();
    let r = simulate(&p, &m, 0, 0).rollout;
    assert_eq!(r.status, Status::Ok);
    r
}

fn initial_formation_error() -> f64 {
    let p = plan(&paper(60.0, ""));
    formation_error(&p.model::<f64>().graph, &p.initial_states(0, 0))
}

#[test]
fn consensus_alone_converges_on_the_paper_topology() {
    let e0 = initial_formation_error();
    let r = one(&paper(60.0, "[iapf]\nenabled = false\n[nsb]\nenabled = false\n"));
    println!(
        "formation error: t=0 {e0:.4} m, final {:.3e} m, max after 20 s {:.3e} m",
        r.formation_error_final_m, r.formation_error_max_m
    );
    assert!(e0 > 1.0, "the paper starts compressed: e(0) = {e0}");
    assert!(
        r.formation_error_final_m < 1e-3,
        "final formation error {}",
        r.formation_error_final_m
    );
    assert!(
        r.formation_error_max_m < 0.05,
        "max after 20 s {}",
        r.formation_error_max_m
    );
    assert_eq!(r.collisions, 0);
}

#[test]
fn literal_active_set_all_lets_the_formation_drift() {
    let e0 = initial_formation_error();
    let all = one(&paper(60.0, "[nsb]\nactive_set = \"all\"\n"));
    let def = one(&paper(60.0, ""));
    println!(
        "final formation error: all {:.3} m, repulsive {:.3} m, e(0) {e0:.3} m",
        all.formation_error_final_m, def.formation_error_final_m
    );
    assert!(
        all.formation_error_final_m > e0,
        "all: {} vs e(0) {e0}",
        all.formation_error_final_m
    );
    assert!(all.formation_error_final_m > 10.0 * def.formation_error_final_m);
}

#[test]
fn default_reading_recovers_within_seconds_and_settles() {
    let r = one(&paper(60.0, ""));
    println!(
        "recovery {:.2} s, min separation {:.3} m, formation error max after 20 s {:.4} m, final {:.4} m",
        r.recovery_time_s.unwrap_or(f64::NAN),
        r.min_separation_m,
        r.formation_error_max_m,
        r.formation_error_final_m
    );
    // The paper's start has neighbours within r1: a recovery time exists.
    let rec = r.recovery_time_s.expect("the paper's start is within r1");
    assert!(rec > 0.0 && rec < 5.0, "recovery {rec}");
    assert!(
        r.formation_error_max_m < 0.25,
        "max after settle {}",
        r.formation_error_max_m
    );
    assert_eq!(r.collisions, 0, "no pair comes within 1 m");
}

#[test]
fn f32_and_f64_agree_over_a_short_horizon() {
    // Tolerance: positions are ~1e3 m, where one f32 rounding is up to 6.1e-5 m; the step adds
    // v·dt every step, so 250 steps (5 s) accumulate at most ~250 roundings ≈ 0.015 m, plus the
    // state-dependent terms amplified by the stiff repulsion near d_min in the first second.
    // We allow 0.03 m in position and 0.05 m/s in velocity, and check every step.
    let p = plan(&paper(5.0, "[randomize]\ninitial_position_sigma_m = 0.1\n"));
    let (m64, m32) = (p.model::<f64>(), p.model::<f32>());
    for rollout in 0..4 {
        let init = p.initial_states(0, rollout);
        let mut a: Vec<UavState<f64>> = init.clone();
        let mut b: Vec<UavState<f32>> = to_precision(&init);
        let (mut ta, mut tb) = (vec![Terms::default(); p.n], vec![Terms::default(); p.n]);
        let (mut ea, mut eb) = (vec![0.0; p.n], vec![0.0f32; p.n]);
        let (mut worst_p, mut worst_v) = (0.0f64, 0.0f64);
        let (env64, env32) = (p.rollout_env::<f64>(0, rollout), p.rollout_env::<f32>(0, rollout));
        let dt = p.config.run.dt_s;
        for k in 0..p.steps {
            cpu::step(&m64, &env64, k + 1, dt, &mut a, &mut ta, &mut ea);
            cpu::step(&m32, &env32, k + 1, dt, &mut b, &mut tb, &mut eb);
            for i in 0..p.n {
                for c in 0..3 {
                    let dp = (a[i].pos[c] - f64::from(b[i].pos[c])).abs();
                    let dv = (a[i].vel[c] - f64::from(b[i].vel[c])).abs();
                    assert!(
                        dp <= 0.03,
                        "rollout {rollout} step {k} uav {i} pos[{c}]: f64 {} f32 {} |Δ| {dp} > 0.03",
                        a[i].pos[c],
                        b[i].pos[c]
                    );
                    assert!(
                        dv <= 0.05,
                        "rollout {rollout} step {k} uav {i} vel[{c}]: f64 {} f32 {} |Δ| {dv} > 0.05",
                        a[i].vel[c],
                        b[i].vel[c]
                    );
                    worst_p = worst_p.max(dp);
                    worst_v = worst_v.max(dv);
                }
            }
        }
        println!("rollout {rollout}: largest |Δpos| {worst_p:.2e} m, |Δvel| {worst_v:.2e} m/s");
    }
}

#[test]
fn same_rollouts_whatever_the_thread_count() {
    let p = plan(&paper_n(
        30.0,
        24,
        "[randomize]\ninitial_position_sigma_m = 0.3\n",
    ));
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run_batch(&p, Precision::F64, 0, 0..p.rollouts()))
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(one.len(), 24);
    assert_eq!(one, two);
    // And the jitter really varies between rollouts.
    assert_ne!(one[0].rollout.min_separation_m, one[1].rollout.min_separation_m);
}

#[test]
fn losing_every_message_is_flying_with_no_neighbours_and_noise_makes_a_difference() {
    // p = 1: every edge's terms drop every step, which is the same flight as a graph whose
    // weights are all zero (every term of (9), (22), (28) scales with a_ij); bit for bit in f64.
    let lost = one(&paper(20.0, "[randomize]\nlink_loss_probability = 1.0\n"));
    let s3 = 3f64.sqrt();
    let edges: Vec<String> = [
        (1, 2),
        (1, 3),
        (2, 1),
        (3, 1),
        (2, 4),
        (3, 5),
        (4, 2),
        (5, 3),
        (4, 5),
        (5, 4),
    ]
    .iter()
    .map(|(to, from)| format!("{{ from = {from}, to = {to}, weight = 0.0 }}"))
    .collect();
    let silent = one(&format!(
        "name = \"t\"\n[run]\nduration_s = 20.0\nrollouts = 1\n[formation]\nallow_disconnected = true\noffsets_m = [[0.0, 0.0, 0.0], [{a}, 2.0, -4.0], [{a}, -2.0, -4.0], [{b}, 4.0, -8.0], [{b}, -4.0, -8.0]]\npositions_m = [[1037.5, 1033.4, 999.0], [1035.6, 1032.9, 997.0], [1037.0, 1031.5, 997.0], [1034.9, 1032.2, 995.0], [1036.3, 1030.8, 995.0]]\nedges = [{}]\n",
        edges.join(", "),
        a = -2.0 * s3,
        b = -4.0 * s3
    ));
    assert_eq!(lost.min_separation_m, silent.min_separation_m);
    assert_eq!(lost.formation_error_final_m, silent.formation_error_final_m);
    assert_eq!(lost.control_effort, silent.control_effort);
    // p = 0 and σ = 0 draw nothing: the default flight exactly.
    let base = one(&paper(20.0, ""));
    let zero = one(&paper(
        20.0,
        "[randomize]\nlink_loss_probability = 0.0\nneighbour_position_sigma_m = 0.0\n",
    ));
    assert_eq!(base, zero);
    // Noise on what neighbours receive keeps the formation from settling as tightly.
    let noisy = one(&paper(20.0, "[randomize]\nneighbour_position_sigma_m = 0.5\n"));
    assert!(
        noisy.formation_error_final_m > base.formation_error_final_m + 0.01,
        "noise σ 0.5 m: final error {} vs {} without",
        noisy.formation_error_final_m,
        base.formation_error_final_m
    );
}

/// Lane step vs plain step from the same states (`fmc::run::cpu::lanes`): every position,
/// velocity and ‖a‖ within the stated tolerance, in f32 and f64.
fn lanes_match_plain<R: fmc::run::cpu::lanes::wide::Fast>(
    p: &fmc::model::plan::Plan,
    states: &[Vec<UavState<f32>>],
) -> f64 {
    use fmc::run::cpu::lanes::{step_states, wide::L};
    // Tolerance, derived before measuring: both steps compute every distance, direction and
    // branch condition with the same operations, so they take the same branches; they differ in
    // exp/expm1 (polynomials within 2-3 ulp of libm, so g within ~8 ulp relative) and in the
    // orders (32) (ratios instead of atan2/sin/cos: a few ulp of the speed, ≤ 46 m/s). The
    // autopilot passes Δorder into v scaled by dt/τ = 0.04, so |Δv| stays at a few ulp of v_max.
    // We allow 8 ε v_max for velocities (f32: 4.4e-5 m/s), that times dt plus 2 ulp for
    // positions, and 2·8 ε v_max / τ for ‖a‖.
    let m = p.model::<R>();
    let dt = p.config.run.dt_s;
    let eps = R::epsilon().f64();
    let v_max = p.config.uav.v_max_mps;
    let tol_v = 8.0 * eps * v_max;
    let tol_a = 2.0 * tol_v / p.config.uav.tau_s;
    let ulp = |x: f64| 2.0 * eps * x.abs();
    let mut worst: f64 = 0.0;
    for (g, group) in states.chunks(L).enumerate() {
        let lanes: Vec<Vec<UavState<R>>> = group.iter().map(|s| to_precision(s)).collect();
        let envs: Vec<_> = (0..group.len())
            .map(|l| p.rollout_env::<R>(0, (g * L + l) as u32))
            .collect();
        let got = step_states(&m, &envs, 1, dt, &lanes);
        for (l, (s_lane, e_lane)) in got.iter().enumerate() {
            let mut s = lanes[l].clone();
            let mut e = vec![R::zero(); p.n];
            cpu::step(
                &m,
                &envs[l],
                1,
                dt,
                &mut s,
                &mut vec![Terms::default(); p.n],
                &mut e,
            );
            for i in 0..p.n {
                for c in 0..3 {
                    for (what, a, b, tol) in [
                        ("pos", s_lane[i].pos[c], s[i].pos[c], tol_v * dt),
                        ("vel", s_lane[i].vel[c], s[i].vel[c], tol_v),
                    ] {
                        let (a, b) = (a.f64(), b.f64());
                        let d = (a - b).abs();
                        assert!(
                            d <= tol + ulp(b),
                            "{} state {} UAV {i} {what}[{c}]: lanes {a} plain {b} |Δ| {d:.2e} > {:.2e}",
                            R::NAME,
                            g * L + l,
                            tol + ulp(b)
                        );
                        worst = worst.max(d / (tol + ulp(b)));
                    }
                }
                let (a, b) = (e_lane[i].f64(), e[i].f64());
                assert!(
                    (a - b).abs() <= tol_a + ulp(b),
                    "{} state {} UAV {i} ‖a‖: lanes {a} plain {b}",
                    R::NAME,
                    g * L + l
                );
            }
        }
    }
    worst
}

#[test]
fn lane_step_equals_plain_step_on_random_and_edge_states() {
    use fmc::analysis::verify::probe_states;
    let base = "name = \"t\"\n[run]\nduration_s = 0.02\n[formation]\npreset = \"paper-obstacles\"\n";
    let moving = "[randomize]\nobstacle_velocity_sigma_mps = 5.0\n[randomize.random_obstacles]\ncount = 3\nradius_min_m = 3.0\nradius_max_m = 6.0\nalong_min_m = 5.0\nalong_max_m = 40.0\ncorridor_radius_m = 8.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n";
    let link = "[randomize]\nlink_loss_probability = 0.3\nneighbour_position_sigma_m = 0.5\nneighbour_velocity_sigma_mps = 0.3\n";
    for (name, extra) in [
        ("paper-obstacles", ""),
        ("moving and random obstacles", moving),
        ("link loss and noise", link),
        ("NSB over the domain", "[nsb]\nactive_set = \"domain\"\n"),
        ("NSB over all neighbours", "[nsb]\nactive_set = \"all\"\n"),
        (
            "no NSB, no aux term",
            "[nsb]\nenabled = false\n[obstacle_field]\naux = false\n",
        ),
        ("no inter-UAV IAPF", "[iapf]\nenabled = false\n"),
    ] {
        let p = plan(&format!("{base}{extra}"));
        let n = p.n;
        let mut states: Vec<Vec<UavState<f32>>> = probe_states(&p, 96).chunks(n).map(<[_]>::to_vec).collect();
        // Hand-made: coincident UAVs, speeds at and beyond the band, pitched past the limit,
        // at rest, and straight up.
        let base_state = states[0].clone();
        let u = &p.config.uav;
        let mut coincident = base_state.clone();
        coincident[1].pos = coincident[0].pos;
        states.push(coincident);
        for v in [
            0.0,
            u.v_min_mps - 0.5,
            u.v_min_mps,
            u.v_max_mps,
            u.v_max_mps + 0.5,
        ] {
            for pitch in [0.0, u.theta_max_deg, u.theta_max_deg + 5.0, 90.0] {
                let th = (pitch as f32).to_radians();
                let mut s = base_state.clone();
                for x in &mut s {
                    x.vel = [v as f32 * th.cos(), 0.0, v as f32 * th.sin()];
                }
                states.push(s);
            }
        }
        let w32 = lanes_match_plain::<f32>(&p, &states);
        let w64 = lanes_match_plain::<f64>(&p, &states);
        println!(
            "{name}: {} states, largest |Δ| / tolerance: f32 {w32:.3}, f64 {w64:.3}",
            states.len()
        );
        assert!(
            w32 > 0.0,
            "the f32 comparison saw no difference at all: is it comparing anything?"
        );
    }
}

#[test]
fn lane_and_plain_kernels_give_indistinguishable_statistics_over_a_long_horizon() {
    use fmc::run::cpu::CpuKernel;
    // 400 randomized rollouts × 30 s with obstacles, link loss and noise, f32: over a long
    // horizon trajectories diverge in detail (as f32 and f64 do), so the kernels are compared
    // the way `fmc verify` compares the backends: Wilson intervals and KS/quantile tests.
    let toml = "name = \"t\"\n[run]\nduration_s = 30.0\nrollouts = 400\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = 0.5\nlink_loss_probability = 0.1\nneighbour_position_sigma_m = 0.1\n[randomize.random_obstacles]\ncount = 2\nradius_min_m = 5.0\nradius_max_m = 15.0\nalong_min_m = 200.0\nalong_max_m = 800.0\ncorridor_radius_m = 20.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n";
    let p = plan(toml);
    let run = |k| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
            .install(|| cpu::run_batch_with(&p, Precision::F32, k, 0, 0..p.rollouts()))
    };
    let a: Vec<_> = run(CpuKernel::Lanes).into_iter().map(|r| r.rollout).collect();
    let b: Vec<_> = run(CpuKernel::Plain).into_iter().map(|r| r.rollout).collect();
    let (text, agree) = fmc::analysis::verify::compare_statistics(&a, &b, true);
    println!("lanes (left) vs plain (right):\n{text}");
    assert!(agree, "the kernels disagree:\n{text}");
    // Paired rollouts: most collision verdicts are the same rollout for rollout.
    let same = a
        .iter()
        .zip(&b)
        .filter(|(x, y)| (x.collisions > 0) == (y.collisions > 0))
        .count();
    assert!(same >= 360, "only {same} of 400 paired collision verdicts agree");
}

#[test]
fn lane_and_plain_kernels_agree_on_a_large_formation() {
    use fmc::analysis::verify::probe_states;
    use fmc::run::cpu::CpuKernel;
    // `auto` runs the lane kernel at every formation size in f32 and f64 (its all-pairs metrics
    // lane-wise up to 450 UAVs in f32 and 250 in f64, then over the group's candidate list;
    // the plain kernel's are a grid above 32): a 260-UAV wedge with an obstacle ahead (lane-wise
    // pairs in f32, the grid in f64), one step from probe states within the derived tolerance,
    // and 1 s of 16 jittered rollouts with the same separations and formation errors (to 5 mm)
    // and events.
    let toml = "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 16\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\ninitial_speed_mps = 35.0\nshape = { kind = \"wedge\", count = 260 }\ntopology = { kind = \"k-nearest\", k = 3 }\n[iapf]\nk = \"auto\"\n[randomize]\ninitial_position_sigma_m = 0.3\n[[obstacles]]\ncenter_m = [60.0, 5.0, 1000.0]\nradius_m = 10.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n";
    let p = plan(toml);
    assert_eq!(CpuKernel::Auto.resolve(&p, Precision::F32), CpuKernel::Lanes);
    assert_eq!(CpuKernel::Auto.resolve(&p, Precision::F64), CpuKernel::Lanes);
    let mut big = p.clone();
    big.n = fmc::model::config::MAX_UAVS; // only the size decides here: the largest formation
    assert_eq!(CpuKernel::Auto.resolve(&big, Precision::F64), CpuKernel::Lanes);
    assert_eq!(CpuKernel::Auto.resolve(&big, Precision::F32), CpuKernel::Lanes);
    let one = fmc::analysis::verify::with_steps(&p, 1);
    let states: Vec<Vec<UavState<f32>>> = probe_states(&one, 16).chunks(p.n).map(<[_]>::to_vec).collect();
    let w32 = lanes_match_plain::<f32>(&one, &states);
    let w64 = lanes_match_plain::<f64>(&one, &states);
    assert!(w32 > 0.0, "the f32 comparison saw no difference at all");
    println!("260 UAVs, one step: largest |Δ| / tolerance f32 {w32:.3}, f64 {w64:.3}");
    for precision in [Precision::F32, Precision::F64] {
        let a = cpu::run_batch_with(&p, precision, CpuKernel::Lanes, 0, 0..16);
        let b = cpu::run_batch_with(&p, precision, CpuKernel::Plain, 0, 0..16);
        let mut events = 0;
        for (a, b) in a.iter().zip(&b) {
            let (x, y) = (&a.rollout, &b.rollout);
            assert!(
                (x.min_separation_m - y.min_separation_m).abs() < 5e-3,
                "{x:?}\n{y:?}"
            );
            assert!(
                (x.formation_error_rms_m - y.formation_error_rms_m).abs() < 5e-3,
                "{x:?}\n{y:?}"
            );
            let (cx, cy) = (
                x.min_obstacle_clearance_m.unwrap(),
                y.min_obstacle_clearance_m.unwrap(),
            );
            assert!((cx - cy).abs() < 5e-3, "{x:?}\n{y:?}");
            if (x.collisions, x.safety_violations, x.obstacle_violations)
                != (y.collisions, y.safety_violations, y.obstacle_violations)
            {
                events += 1;
            }
            for (u, v) in a.uavs.iter().zip(&b.uavs) {
                assert!(
                    (u.min_separation_m - v.min_separation_m).abs() < 5e-3,
                    "{u:?}\n{v:?}"
                );
            }
        }
        assert!(
            events <= 1,
            "{precision}: {events} of 16 rollouts differ in events"
        );
    }
}

#[test]
fn the_monte_carlo_agrees_with_the_delay_margin_of_fmc_check() {
    use fmc::model::delay_margin::{Loop, Margin};
    // The paper topology with the IAPF, the NSB projection and the vehicle's limits off, so
    // that the step is the linear consensus (22) the margin is computed for (with the
    // autopilot's v_cmd = v + τ·a^f, a = (v_cmd − v)/τ = a^f), flown with every received state
    // delayed and dead-reckoned (the default). From the paper's compressed start, the formation
    // error converges just below the margin and grows just above it.
    let linear = "[iapf]\nenabled = false\n[nsb]\nenabled = false\n[uav]\nv_min_mps = 0.5\nv_max_mps = 1000.0\na_t_max_mps2 = 1e6\na_n_max_mps2 = 1e6\ntheta_max_deg = 89.0\n";
    let p = plan(&paper(1.0, linear));
    let edges: Vec<_> = p.edges.iter().map(|e| (e.from, e.to, e.weight)).collect();
    let lp = Loop::new(p.n, &edges, p.config.consensus.gamma, true);
    let Margin::At { tau, .. } = lp.margin() else {
        panic!("{:?}", lp.margin())
    };
    let dt = p.config.run.dt_s;
    let below = ((0.92 * tau) / dt).floor() * dt;
    let above = ((1.08 * tau) / dt).ceil() * dt;
    let (rb, ra) = (lp.rightmost(below).unwrap().re, lp.rightmost(above).unwrap().re);
    // Long enough for the slower of the two to change e(t) by e^6.
    let horizon = (6.0 / rb.abs().min(ra)).ceil().max(60.0);
    let e0 = initial_formation_error();
    let fly = |delay: f64| {
        let toml = paper(horizon, &format!("{linear}[links]\ndelay_s = {delay}\n"));
        let p = plan(&toml);
        let m = p.model::<f64>();
        simulate(&p, &m, 0, 0).rollout
    };
    let (b, a) = (fly(below), fly(above));
    println!(
        "margin {tau:.4} s; {horizon} s flown; e(0) {e0:.3} m; delay {below:.2} s (root Re {rb:.4}): final e {:.3e} m; \
         delay {above:.2} s (root Re {ra:.4}): final e {:.3e} m, status {:?}",
        b.formation_error_final_m, a.formation_error_final_m, a.status
    );
    assert!(rb < 0.0 && ra > 0.0, "the roots bracket the margin");
    assert_eq!(b.status, Status::Ok);
    assert!(
        b.formation_error_final_m < 0.05 * e0,
        "below the margin the error converges"
    );
    assert!(
        a.status == Status::Nonfinite || a.formation_error_final_m > 20.0 * e0,
        "above the margin the error grows"
    );
}

#[test]
fn the_world_step_with_nothing_to_do_gives_the_plain_steps_bits_and_a_delay_changes_the_flight() {
    // `lost_message = "hold"` without loss takes the world step (history, messages, own
    // estimate) and must give exactly the plain step's rollouts; a delay or own-state error
    // must not.
    let base = "[randomize]\ninitial_position_sigma_m = 0.5\nneighbour_position_sigma_m = 0.1\n";
    let rows = |extra: &str| {
        let p = plan(&paper_n(20.0, 3, &format!("{base}{extra}")));
        assert_eq!(cpu::CpuKernel::Auto.resolve(&p, Precision::F64).as_str(), "lanes");
        cpu::run_batch_with(&p, Precision::F64, cpu::CpuKernel::Plain, 0, 0..3)
            .into_iter()
            .map(|r| r.rollout)
            .collect::<Vec<_>>()
    };
    let plain = rows("");
    let held = rows("[links]\nlost_message = \"hold\"\n");
    assert_eq!(plain, held);
    let delayed = rows("[links]\nlost_message = \"hold\"\ndelay_s = 0.1\n");
    let noisy = rows("[links]\nlost_message = \"hold\"\n").len();
    let noisy = {
        let p = plan(&paper_n(
            20.0,
            3,
            "[randomize]\ninitial_position_sigma_m = 0.5\nneighbour_position_sigma_m = 0.1\nown_position_sigma_m = 0.2\n",
        ));
        assert_eq!(noisy, 3);
        cpu::run_batch(&p, Precision::F64, 0, 0..3)
            .into_iter()
            .map(|r| r.rollout)
            .collect::<Vec<_>>()
    };
    for (name, other) in [("delay", &delayed), ("own-state error", &noisy)] {
        assert!(
            plain
                .iter()
                .zip(other.iter())
                .all(|(a, b)| a.formation_error_rms_m != b.formation_error_rms_m
                    && a.control_effort != b.control_effort),
            "{name} changed nothing"
        );
    }
}

#[test]
fn in_wind_the_speed_band_holds_the_airspeed_and_turbulence_spreads_the_formation_unless_shared() {
    // A 10 m/s headwind against the paper formation (ground speed 39 m/s on heading 45°): the
    // airspeed would be 49 m/s, above the 46 m/s band, so the UAVs slow to at most 46 m/s
    // through the air, at most 36 m/s over the ground (the consensus has no speed reference, so
    // they settle where the transient leaves them); every sample's airspeed is in the band, and
    // the formation holds.
    let h = std::f64::consts::FRAC_1_SQRT_2 * 10.0;
    let toml = paper(
        30.0,
        &format!(
            "[output]\ntrace_rollouts = 1\n[wind]\nvelocity_mps = [{}, {}, 0.0]\n",
            -h, -h
        ),
    );
    let p = plan(&toml);
    let r = simulate(&p, &p.model::<f64>(), 0, 0);
    let tr = r.trace.expect("traced");
    let last = tr.t.iter().copied().fold(0.0, f64::max);
    let speeds: Vec<f64> = (0..tr.t.len())
        .filter(|&k| tr.t[k] == last)
        .map(|k| tr.speed[k])
        .collect();
    assert_eq!(speeds.len(), 5);
    for s in &speeds {
        assert!(*s <= 36.0 + 1e-9 && *s > 32.0 - 10.0, "ground speeds {speeds:?}");
    }
    for k in (0..tr.t.len()).filter(|&k| tr.t[k] > 0.0) {
        let air = ((tr.vel[0][k] + h).powi(2) + (tr.vel[1][k] + h).powi(2) + tr.vel[2][k].powi(2)).sqrt();
        assert!(
            (32.0 - 1e-9..=46.0 + 1e-9).contains(&air),
            "t {} airspeed {air}",
            tr.t[k]
        );
    }
    assert!(
        r.rollout.formation_error_final_m < 0.1,
        "{}",
        r.rollout.formation_error_final_m
    );

    // Moderate turbulence: one shared gust field moves the formation as a whole; independent
    // gusts per UAV spread it.
    let fe = |rho: f64| {
        let toml = paper_n(
            60.0,
            8,
            &format!("[wind]\nturbulence = \"moderate\"\ngust_correlation = {rho}\n"),
        );
        let p = plan(&toml);
        let rows = run_batch(&p, Precision::F64, 0, 0..8);
        let mut v: Vec<f64> = rows.iter().map(|r| r.rollout.formation_error_final_m).collect();
        v.sort_by(f64::total_cmp);
        v[4]
    };
    let (shared, independent) = (fe(1.0), fe(0.0));
    let still = one(&paper(60.0, "")).formation_error_final_m;
    println!(
        "median final formation error: still air {still:.3} m, shared gusts {shared:.3} m, independent {independent:.3} m"
    );
    assert!(
        (shared - still).abs() < 0.05,
        "a shared field barely moves the formation's shape"
    );
    assert!(independent > still + 0.2, "independent gusts spread it");
}

#[test]
fn the_bank_to_turn_vehicle_flies_the_paper_formation_and_recovers_more_slowly() {
    // The same rollouts under both vehicles: the formation converges under each, the bank-to-
    // turn vehicle (which must roll before it turns) recovers its separations no faster.
    let rec = |model: &str| {
        let p = plan(&paper_n(
            30.0,
            16,
            &format!("[randomize]\ninitial_position_sigma_m = 0.5\n[uav]\nmodel = \"{model}\"\n"),
        ));
        let rows = run_batch(&p, Precision::F64, 0, 0..16);
        assert!(rows.iter().all(|r| r.rollout.status == Status::Ok));
        assert!(rows.iter().all(|r| r.rollout.formation_error_final_m < 0.1));
        let mut v: Vec<f64> = rows.iter().map(|r| r.rollout.recovery_time_s.unwrap()).collect();
        v.sort_by(f64::total_cmp);
        v[8]
    };
    let (kin, bank) = (rec("kinematic"), rec("bank-to-turn"));
    println!("median recovery: kinematic {kin:.2} s, bank-to-turn {bank:.2} s");
    assert!(bank.is_finite() && bank >= kin, "{kin} {bank}");
}

#[test]
fn every_world_switch_is_named_so_no_kernel_runs_without_it() {
    // The rollout's world draws (`RolloutEnv::world`, which the GPU uploads) exist exactly when
    // the model has a world (which the CPU steps and the GPU's `WorldParams` follow). They must
    // agree for every switch, and `auto` runs each on the lanes.
    for extra in [
        "",
        "[links]\ndelay_s = 0.1\n",
        "[links]\ndelay_s = 0.0\ndelay_max_s = 0.04\n",
        "[links]\ndelay_jitter_steps = 2\n",
        "[links]\nlost_message = \"hold\"\n",
        "[links]\ndelay_compensation = \"none\"\n",
        "[randomize]\nown_position_sigma_m = 0.1\n",
        "[randomize]\nown_velocity_sigma_mps = 0.1\n",
        "[wind]\nvelocity_mps = [1.0, 0.0, 0.0]\n",
        "[wind]\nspeed_sigma_mps = 1.0\n",
        "[wind]\nturbulence = \"light\"\n",
        "[wind]\nsigma_mps = 0.5\n",
        "[wind]\ngust_correlation = 0.3\n",
        "[uav]\nmodel = \"bank-to-turn\"\n",
    ] {
        let p = plan(&paper(1.0, extra));
        let keys = p.world_keys();
        assert_eq!(
            !keys.is_empty(),
            p.model::<f64>().world.is_some(),
            "{extra:?}: keys {keys:?}"
        );
        assert_eq!(
            p.rollout_env::<f32>(0, 0).world.is_some(),
            !keys.is_empty(),
            "{extra:?}"
        );
        assert_eq!(
            cpu::CpuKernel::Auto.resolve(&p, Precision::F32),
            cpu::CpuKernel::Lanes,
            "{extra:?}"
        );
    }
}

#[test]
fn wind_the_bank_to_turn_vehicle_and_own_state_error_run_on_the_lane_kernel_as_on_the_plain_step() {
    // Each lane flies the plain step's own gusts (the same draws, to the bit); the kinematic
    // vehicle in wind steps lane-wise, the bank-to-turn one lane by lane. The rollouts equal the
    // plain step's to the lane tolerance (5 mm), with and without a delay.
    use fmc::run::cpu::CpuKernel;
    for extra in [
        "[wind]\nvelocity_mps = [-5.0, 5.0, 0.0]\nturbulence = \"moderate\"\ngust_correlation = 0.5\n",
        "[uav]\nmodel = \"bank-to-turn\"\n",
        "[uav]\nmodel = \"bank-to-turn\"\n[links]\ndelay_s = 0.1\n[wind]\nturbulence = \"moderate\"\n",
        // (under the [randomize] the test writes first)
        "own_position_sigma_m = 0.3\nown_velocity_sigma_mps = 0.1\n",
        "own_position_sigma_m = 0.3\n[links]\ndelay_s = 0.1\n[wind]\nturbulence = \"light\"\n",
    ] {
        let p = plan(&paper_n(
            20.0,
            16,
            &format!("[randomize]\ninitial_position_sigma_m = 0.5\n{extra}"),
        ));
        assert_eq!(
            CpuKernel::Auto.resolve(&p, Precision::F32),
            CpuKernel::Lanes,
            "{extra}"
        );
        for precision in [Precision::F32, Precision::F64] {
            let a = cpu::run_batch_with(&p, precision, CpuKernel::Lanes, 0, 0..16);
            let b = cpu::run_batch_with(&p, precision, CpuKernel::Plain, 0, 0..16);
            for (a, b) in a.iter().zip(&b) {
                let (x, y) = (&a.rollout, &b.rollout);
                assert_eq!(x.status, y.status);
                for (u, v, what) in [
                    (x.min_separation_m, y.min_separation_m, "min separation"),
                    (
                        x.formation_error_rms_m,
                        y.formation_error_rms_m,
                        "formation error rms",
                    ),
                    (x.control_effort, y.control_effort, "control effort"),
                ] {
                    assert!(
                        (u - v).abs() < 5e-3 * v.abs().max(1.0),
                        "{extra} {precision} {what}: lanes {u} plain {v}"
                    );
                }
            }
        }
    }
}

#[test]
fn delays_run_on_the_lane_kernel_as_on_the_plain_step() {
    // 0.1 s (5 steps) of delay, raw and dead-reckoned, with and without link noise (which takes
    // the per-edge path through `received`), uniform, per (rollout, edge) and jittered per step:
    // the lane kernel's rollouts equal the plain step's to the lane tolerance of the test above
    // (5 mm), and the delay changes them.
    use fmc::run::cpu::CpuKernel;
    for (comp, noise, loss, more) in [
        ("extrapolate", 0.0, 0.0, ""),
        ("none", 0.0, 0.0, ""),
        ("extrapolate", 0.2, 0.0, ""),
        ("extrapolate", 0.0, 0.0, "delay_max_s = 0.3\n"),
        ("none", 0.1, 0.0, "delay_jitter_steps = 3\n"),
        (
            "extrapolate",
            0.0,
            0.0,
            "delay_max_s = 0.2\ndelay_jitter_steps = 2\n",
        ),
        // Held messages over lossy links, with and without jitter.
        ("extrapolate", 0.1, 0.4, "lost_message = \"hold\"\n"),
        (
            "none",
            0.0,
            0.4,
            "lost_message = \"hold\"\ndelay_jitter_steps = 2\n",
        ),
    ] {
        let toml = paper_n(
            20.0,
            16,
            &format!(
                "[randomize]\ninitial_position_sigma_m = 0.5\nneighbour_position_sigma_m = {noise}\nlink_loss_probability = {loss}\n[links]\ndelay_s = 0.1\ndelay_compensation = \"{comp}\"\n{more}"
            ),
        );
        let p = plan(&toml);
        assert_eq!(CpuKernel::Auto.resolve(&p, Precision::F32), CpuKernel::Lanes);
        for precision in [Precision::F32, Precision::F64] {
            let a = cpu::run_batch_with(&p, precision, CpuKernel::Lanes, 0, 0..16);
            let b = cpu::run_batch_with(&p, precision, CpuKernel::Plain, 0, 0..16);
            for (a, b) in a.iter().zip(&b) {
                let (x, y) = (&a.rollout, &b.rollout);
                assert_eq!(x.status, y.status);
                for (u, v, what) in [
                    (x.min_separation_m, y.min_separation_m, "min separation"),
                    (
                        x.formation_error_rms_m,
                        y.formation_error_rms_m,
                        "formation error rms",
                    ),
                    (
                        x.formation_error_final_m,
                        y.formation_error_final_m,
                        "final formation error",
                    ),
                ] {
                    assert!(
                        (u - v).abs() < 5e-3,
                        "{comp} σ {noise} {more:?} {precision} {what}: lanes {u} plain {v}"
                    );
                }
            }
        }
        let undelayed = plan(&toml.replace("delay_s = 0.1", "delay_s = 0.0"));
        let c = cpu::run_batch_with(&undelayed, Precision::F64, CpuKernel::Lanes, 0, 0..16);
        let d = cpu::run_batch_with(&p, Precision::F64, CpuKernel::Lanes, 0, 0..16);
        assert!(
            c.iter()
                .zip(&d)
                .all(|(c, d)| c.rollout.formation_error_rms_m != d.rollout.formation_error_rms_m)
        );
    }
}

/// A bank-to-turn case: state, bank angle, command, wind before and after.
type BankCase<R> = (UavState<R>, R, [R; 3], [R; 3], [R; 3]);

/// One lane-wise bank-to-turn step against the plain step's `integrate_bank` from random
/// states, winds, banks and commands; the largest |Δ| / tolerance.
fn bank_lanes_match_plain<R: fmc::run::cpu::lanes::wide::Fast>(p: &fmc::model::plan::Plan) -> f64 {
    use fmc::model::rng::{normal_pair, threefry2x32_20, uniform};
    use fmc::model::step::bank::{BankToTurn, integrate_bank};
    use fmc::run::cpu::lanes::step::{Derived, LaneBank, integrate_bank_lanes};
    use fmc::run::cpu::lanes::wide::{L, W};
    // Tolerance, derived before measuring: the two compute the airspeed with the same
    // operations; the angles differ by the lane kernel's atan2 and sin/cos (within 2 ulp of
    // libm, against libm's 1) and by the heading and flight path kept as unit vectors rather
    // than angles (a few ulp), so the new air velocity by a few ulp of V ≤ v_max: we allow 8 ε v_max, as for
    // the kinematic orders; positions that times dt plus 2 ulp; ‖a‖ = ‖Δv_air‖/dt that over dt.
    let m = p.model::<R>();
    let b = BankToTurn::<R>::of(&p.config).expect("bank-to-turn");
    let (dv, lane_b) = (Derived::new(&m.params), LaneBank::new(&b, &m.params));
    let eps = R::epsilon().f64();
    let (dt, v_max) = (p.config.run.dt_s, p.config.uav.v_max_mps);
    let tol_v = 8.0 * eps * v_max;
    let ulp = |x: f64| 2.0 * eps * x.abs();
    let mut worst: f64 = 0.0;
    let key = [0x5eed, 0xba11];
    for g in 0..400u32 {
        let mut lanes: Vec<BankCase<R>> = Vec::new();
        for l in 0..L as u32 {
            let z = |d: u32| normal_pair(threefry2x32_20([g * L as u32 + l, d], key));
            let u = |d: u32| uniform(threefry2x32_20([g * L as u32 + l, 100 + d], key)[0]);
            let (a, bb, c, d, e) = (z(0), z(1), z(2), z(3), z(4));
            // Every other group climbs and dives beyond θ_max = 30° (flight paths to ±80°,
            // commands to about ±60°), so that the pitch limit binds on both the order and the
            // state.
            let steep = g % 2 == 1;
            let speed = 32.0 + 24.0 * u(0);
            let gam = if steep { 2.8 } else { 0.3 } * (u(2) - 0.5);
            let psi = std::f64::consts::TAU * u(1);
            let mut air = [
                speed * gam.cos() * psi.cos(),
                speed * gam.cos() * psi.sin(),
                speed * gam.sin(),
            ];
            let wind = [5.0 * a[0], 5.0 * a[1], 0.5 * bb[0]];
            let now = [wind[0] + 0.3 * bb[1], wind[1] + 0.3 * c[0], wind[2] + 0.3 * c[1]];
            let climb = if steep { 30.0 } else { 3.0 };
            // The first group's first lanes: at rest in the air, flying straight up, ordered
            // to hold the wind (no commanded air velocity), ordered straight down.
            match (g, l) {
                (0, 0) => air = [0.0; 3],
                (0, 1) => air = [0.0, 0.0, 35.0],
                _ => {}
            }
            let vel: [f64; 3] = std::array::from_fn(|k| air[k] + wind[k]);
            let mut vcmd = [vel[0] + 15.0 * d[0], vel[1] + 15.0 * d[1], vel[2] + climb * e[0]];
            match (g, l) {
                (0, 2) => vcmd = wind,
                (0, 3) => vcmd = [wind[0], wind[1], wind[2] - 40.0],
                _ => {}
            }
            let bank = (u(3) - 0.5) * 1.5;
            let s = UavState {
                pos: [1000.0 * e[1], 500.0, 1000.0].map(R::of),
                vel: vel.map(R::of),
            };
            lanes.push((s, R::of(bank), vcmd.map(R::of), wind.map(R::of), now.map(R::of)));
        }
        let pack = |f: &dyn Fn(&BankCase<R>) -> [R; 3]| -> [W<R>; 3] {
            std::array::from_fn(|k| W(std::array::from_fn(|l| f(&lanes[l])[k])))
        };
        let (mut pos, mut vel) = (pack(&|x| x.0.pos), pack(&|x| x.0.vel));
        let mut bank = W(std::array::from_fn(|l| lanes[l].1));
        let effort = integrate_bank_lanes(
            &m.params,
            &dv,
            &lane_b,
            &mut pos,
            &mut vel,
            &mut bank,
            pack(&|x| x.2),
            pack(&|x| x.3),
            pack(&|x| x.4),
        );
        for (l, (s0, bank0, vcmd, before, now)) in lanes.iter().enumerate() {
            let (mut s, mut bk) = (*s0, *bank0);
            let a = integrate_bank(&m.params, &b, &mut s, &mut bk, *vcmd, *before, *now);
            for c in 0..3 {
                for (what, x, y, tol) in [
                    ("pos", pos[c].0[l], s.pos[c], tol_v * dt),
                    ("vel", vel[c].0[l], s.vel[c], tol_v),
                ] {
                    let (x, y) = (x.f64(), y.f64());
                    let d = (x - y).abs();
                    assert!(d <= tol + ulp(y), "{} {what}[{c}]: lanes {x} plain {y}", R::NAME);
                    worst = worst.max(d / (tol + ulp(y)));
                }
            }
            let (x, y) = (bank.0[l].f64(), bk.f64());
            assert!(
                (x - y).abs() <= 8.0 * eps,
                "{} bank: lanes {x} plain {y}",
                R::NAME
            );
            let (x, y) = (effort.0[l].f64(), a.f64());
            let tol = tol_v / dt + ulp(y);
            assert!((x - y).abs() <= tol, "{} ‖a‖: lanes {x} plain {y}", R::NAME);
        }
    }
    worst
}

#[test]
fn the_lane_wise_bank_to_turn_step_equals_the_plain_one_within_the_lane_tolerance() {
    let p = plan(&paper(1.0, "[uav]\nmodel = \"bank-to-turn\"\n"));
    let (w32, w64) = (
        bank_lanes_match_plain::<f32>(&p),
        bank_lanes_match_plain::<f64>(&p),
    );
    println!("bank-to-turn, 6400 random steps: largest |Δ| / tolerance f32 {w32:.3}, f64 {w64:.3}");
    assert!(w32 > 0.0, "the f32 comparison saw no difference at all");
}

#[test]
fn lane_wise_gusts_are_each_lanes_plain_gusts_to_rounding() {
    // 16 lanes' winds over 500 steps of moderate turbulence with one shared field, a partly
    // shared one and independent gusts: the lane-wise filters (their normals drawn lane-wise in
    // the lanes' precision, within a few ulp of the plain step's) against each lane's plain
    // `WindState`. The filters contract, so rounding does not grow: within 1e-12 m/s in f64 and
    // 1e-5 m/s in f32 (an f32 normal may differ by a few f32 ulp: a few ulp of a few m/s).
    use fmc::model::step::wind::{Wind, WindState};
    use fmc::run::cpu::lanes::step::LaneWind;
    use fmc::run::cpu::lanes::wide::{Fast, L};
    fn check<R: Fast>(rho: f64, tol: f64) {
        let p = plan(&paper(
            1.0,
            &format!(
                "[wind]\nvelocity_mps = [3.0, -2.0, 0.0]\nturbulence = \"moderate\"\ngust_correlation = {rho}\n"
            ),
        ));
        let wind = Wind::<R>::of(&p.config).unwrap();
        let mut plain: Vec<(WindState<R>, [u32; 2])> = (0..L as u32)
            .map(|l| {
                let key = [l * 7 + 1, 99];
                (WindState::new(&wind, [3.0, -2.0, 0.0], key, p.n), key)
            })
            .collect();
        let mut lanes = LaneWind::new(wind, &plain);
        let mut worst = 0.0f64;
        for k in 1..=500u32 {
            lanes.advance(k);
            for (l, (ws, _)) in plain.iter_mut().enumerate() {
                ws.advance(&wind, k);
                for i in 0..p.n {
                    for c in 0..3 {
                        for (a, b) in [
                            (lanes.now[i][c].0[l], ws.now[i][c]),
                            (lanes.before[i][c].0[l], ws.before[i][c]),
                        ] {
                            worst = worst.max((a.f64() - b.f64()).abs());
                        }
                    }
                }
            }
        }
        println!("{} ρ {rho}: largest |Δ| {worst:.2e} m/s", R::NAME);
        assert!(worst <= tol, "{} ρ {rho}: {worst}", R::NAME);
    }
    for rho in [1.0, 0.5, 0.0] {
        check::<f64>(rho, 1e-12);
        check::<f32>(rho, 1e-5);
    }
}
