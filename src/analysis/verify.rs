//! `fmc verify`: the GPU path checked against the CPU path on a user's scenario, three ways.
//!
//! 1. **One step** from identical states (the scenario's initial states and random probe states
//!    around them): every position and velocity component of the GPU step within
//!    [`STEP_TOL_F32`] (+ 2 ULP of the value) of the f32 CPU step and within [`STEP_TOL_F64`] of
//!    the f64 reference. A component beyond that counts as a *branch flip*, not a failure, when
//!    its UAV has a neighbour or obstacle within [`FLIP_MARGIN_M`] of a boundary where the model
//!    jumps (d_min, r1, r2, d_max, d_min,o, d_max,o): there f32 rounding may pick either side.
//! 2. **Short horizon**: the first [`SHORT_HORIZON_S`] s of every probed rollout, final states
//!    within [`HORIZON_TOL`] of the CPU f32 path (the deviation from f64 is printed as well).
//! 3. **Statistics** over the whole horizon: rates (collision, safety violation, obstacle hit,
//!    nonfinite) whose 95% Wilson intervals must overlap, and quantiles p5/p50/p95 of each
//!    continuous metric whose distribution-free 95% intervals must overlap (or differ by less
//!    than the metric's resolution, [`RESOLUTION_M`]), and a two-sample Kolmogorov-Smirnov test
//!    at α = 0.001 that must pass unless every quantile is within the resolution (then the
//!    samples are distinguishable but equivalent at that resolution, and the output says so).
//!
//! Why these tolerances: positions are ~10³ m, where f32 spacing is 6e-5 m; WGSL's exp may be off
//! by 3 + 2|x| ULP and atan2/sin/cos by a few ULP, which moves the commanded velocity by ~1e-5
//! relative and the state after one step by far less than 2e-4. Against f64, the f32 rounding of
//! the inputs adds ~1e-4. Over 5 s of the paper scenario f32 and f64 trajectories stay within a
//! few millimetres (the precision test allows 0.03 m); beyond that they diverge in detail, which
//! is why long horizons are compared by statistics. Both backends run the same (seed, point,
//! rollout) draws, so the samples are paired; the tests are conservative for paired samples.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::data::records::{RolloutRecord, Status};
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::plan::Plan;
use crate::model::rng::{Stream, normal_pair, stream_key, threefry2x32_20};
use crate::model::step::obstacle_terms::{obstacle_center, obstacle_geometry};
use crate::model::step::{Obstacle, Terms, UavState, norm, sub};
use crate::run::cpu;
use crate::run::cpu::CpuKernel;
use crate::run::executor::{CpuExecutor, Executor, GpuExecutor, collect};
use crate::run::plan::{CHUNK_ROLLOUTS, units};
use crate::statistics::{
    Z95, ks_critical_001, ks_statistic, overlap, quantile_ci, quantile_sorted, sorted, wilson,
};

/// One-step tolerance against the f32 CPU step, m and m/s (plus 2 ULP of the value).
pub const STEP_TOL_F32: f64 = 2e-4;
/// One-step tolerance against the f64 reference step, m and m/s.
pub const STEP_TOL_F64: f64 = 1e-3;
/// Distance to a model discontinuity within which a one-step difference is a branch flip, m.
pub const FLIP_MARGIN_M: f64 = 1e-3;
/// Length of the short-horizon comparison, s.
pub const SHORT_HORIZON_S: f64 = 3.0;
/// Short-horizon tolerance on final positions (m) and velocities (m/s).
pub const HORIZON_TOL: f64 = 0.03;
/// Random probe states per one-step check (besides the scenario's own initial states).
pub const PROBES: usize = 256;

/// Options of `fmc verify`.
#[derive(Clone, Debug, Default)]
pub struct VerifyOptions {
    /// The run file.
    pub file: PathBuf,
    /// Rollouts of the statistical comparison (overrides `run.rollouts`).
    pub rollouts: Option<u32>,
    /// Overrides `run.seed`.
    pub seed: Option<u64>,
    /// Precision of the CPU side of the statistics (the GPU runs f32).
    pub precision: Precision,
    /// CPU worker threads.
    pub threads: Option<usize>,
    /// GPU kernel layout to check (None: the one `fmc run` would pick).
    pub gpu_kernel: Option<crate::run::gpu::KernelLayout>,
}

/// What `fmc verify` found.
#[derive(Debug)]
pub struct VerifyReport {
    /// The text to print.
    pub text: String,
    /// Whether every check passed.
    pub agree: bool,
}

/// Result of comparing GPU one-step outputs with the CPU twins.
#[derive(Debug, Default)]
pub struct StepCheck {
    /// Components compared (positions and velocities).
    pub components: usize,
    /// Largest |GPU − CPU f32| outside branch flips.
    pub max_vs_f32: f64,
    /// Largest |GPU − CPU f64| outside branch flips.
    pub max_vs_f64: f64,
    /// Components beyond tolerance at a discontinuity (allowed).
    pub flips: usize,
    /// Components beyond tolerance away from any discontinuity (failures), described.
    pub beyond: Vec<String>,
}

/// One ULP of f32 at |x|.
fn ulp32(x: f64) -> f64 {
    let x = (x.abs() as f32).max(f32::MIN_POSITIVE);
    f64::from(f32::from_bits(x.to_bits() + 1) - x)
}

/// Whether UAV `i` of state `s` has an incoming neighbour or an obstacle (at time `t`) within
/// [`FLIP_MARGIN_M`] of a distance where the model is discontinuous.
pub fn near_discontinuity(
    plan: &Plan,
    obstacles: &[Obstacle<f64>],
    s: &[UavState<f64>],
    i: usize,
    t: f64,
) -> bool {
    let m = plan.model::<f64>();
    let p = &m.params;
    let near = |d: f64, marks: &[f64]| marks.iter().any(|b| (d - b).abs() < FLIP_MARGIN_M);
    let pair = m.graph.row(i).any(|e| {
        let j = m.graph.src[e] as usize;
        near(norm(sub(s[i].pos, s[j].pos)), &[p.d_min, p.r1, p.r2, p.d_max])
    });
    pair || obstacles.iter().any(|o| {
        let (_, r) = obstacle_geometry(&s[i], obstacle_center(o, t));
        near(r - o.radius, &[p.od_min, p.od_max])
    })
}

/// Compares GPU one-step outputs `gpu` from `init` (rollout after rollout, `plan.n` each, at
/// t = 0; probe r stands for rollout r of point 0: its obstacles and link draws) with the CPU
/// step in f32 and in f64.
pub fn check_one_step(plan: &Plan, init: &[UavState<f32>], gpu: &[UavState<f32>]) -> StepCheck {
    let n = plan.n;
    let (m32, m64) = (plan.model::<f32>(), plan.model::<f64>());
    let mut out = StepCheck::default();
    for (r, (s0, g)) in init.chunks(n).zip(gpu.chunks(n)).enumerate() {
        let mut a = s0.to_vec();
        let b0: Vec<UavState<f64>> = crate::model::step::to_precision(s0);
        let mut b = b0.clone();
        let (e32, e64) = (
            plan.rollout_env::<f32>(0, r as u32),
            plan.rollout_env::<f64>(0, r as u32),
        );
        cpu_flight(plan, &m32, &e32, &mut a, 1);
        cpu_flight(plan, &m64, &e64, &mut b, 1);
        for i in 0..n {
            for c in 0..3 {
                for (what, gv, cv, dv) in [
                    ("pos", g[i].pos[c], a[i].pos[c], b[i].pos[c]),
                    ("vel", g[i].vel[c], a[i].vel[c], b[i].vel[c]),
                ] {
                    out.components += 1;
                    let (gv, cv) = (f64::from(gv), f64::from(cv));
                    let (d32, d64) = ((gv - cv).abs(), (gv - dv).abs());
                    let tol32 = STEP_TOL_F32 + 2.0 * ulp32(cv);
                    let ok = d32 <= tol32 && d64 <= STEP_TOL_F64 && gv.is_finite() == cv.is_finite();
                    if ok {
                        out.max_vs_f32 = out.max_vs_f32.max(d32);
                        out.max_vs_f64 = out.max_vs_f64.max(d64);
                    } else if near_discontinuity(plan, &e64.obstacles, &b0, i, 0.0) {
                        out.flips += 1;
                    } else {
                        out.beyond.push(format!(
                            "probe {r} UAV {} {what}[{c}]: gpu {gv} cpu f32 {cv} (|Δ| {d32:.2e}, tol {tol32:.2e}) f64 {dv} (|Δ| {d64:.2e}, tol {STEP_TOL_F64:.0e})",
                            i + 1
                        ));
                    }
                }
            }
        }
    }
    out
}

/// Random probe states around the scenario's initial formation: positions jittered by d_min
/// (so the separations cover every zone of D), velocities by 15% of the initial speed.
pub fn probe_states(plan: &Plan, count: usize) -> Vec<UavState<f32>> {
    // A key of its own (point u32::MAX is never a sweep point), so probes never alias rollouts.
    let key = stream_key(plan.config.run.seed, u32::MAX, Stream::Initial);
    let sp = plan.config.iapf.d_min_m;
    let sv = 0.15 * norm(plan.initial_velocity).max(plan.config.uav.v_min_mps);
    let mut out = Vec::with_capacity(count * plan.n);
    for r in 0..count as u32 {
        for i in 0..plan.n as u32 {
            let z = |w: u32| normal_pair(threefry2x32_20([r, (i << 4) | w], key));
            let (a, b, c) = (z(0), z(1), z(2));
            let (p0, v0) = (plan.positions[i as usize], plan.initial_velocity);
            out.push(UavState {
                pos: [
                    (p0[0] + sp * a[0]) as f32,
                    (p0[1] + sp * a[1]) as f32,
                    (p0[2] + sp * b[0]) as f32,
                ],
                vel: [
                    (v0[0] + sv * b[1]) as f32,
                    (v0[1] + sv * c[0]) as f32,
                    (v0[2] + sv * c[1]) as f32,
                ],
            });
        }
    }
    out
}

/// A copy of `plan` that runs `steps` steps (for the one-step and short-horizon checks).
pub fn with_steps(plan: &Plan, steps: u64) -> Plan {
    let mut p = plan.clone();
    p.steps = steps;
    p
}

/// Steps `s` (at t = 0) through steps 1..=`steps` on the CPU's plain step, with the run's world
/// (docs/model.md §11-13) when it has one, its history starting from `s`, as the GPU's does.
fn cpu_flight<R: crate::model::step::Real>(
    plan: &Plan,
    model: &crate::model::plan::Model<R>,
    env: &crate::model::plan::RolloutEnv<R>,
    s: &mut [UavState<R>],
    steps: u64,
) {
    let n = plan.n;
    let dt = plan.config.run.dt_s;
    let (mut terms, mut effort) = (vec![Terms::default(); n], vec![R::zero(); n]);
    let mut world = model.world.as_ref().map(|w| {
        crate::model::step::world::WorldState::new(
            w,
            env.world.as_ref().expect("a world's draws"),
            s,
            model.graph.src.len(),
        )
    });
    for k in 1..=steps {
        match world.as_mut() {
            None => cpu::step(model, env, k, dt, s, &mut terms, &mut effort),
            Some(ws) => {
                cpu::step_world(model, env, ws, k, dt, s, &mut terms, &mut effort);
                ws.push(k, s);
            }
        }
    }
}

/// The CPU's final states in precision R after `plan.steps` steps from `init`, in f64.
fn cpu_finals<R: crate::model::step::Real>(plan: &Plan, init: &[UavState<f32>]) -> Vec<UavState<f64>> {
    let model = plan.model::<R>();
    let n = plan.n;
    let mut out = Vec::with_capacity(init.len());
    for (r, s0) in init.chunks(n).enumerate() {
        let env = plan.rollout_env::<R>(0, r as u32);
        let mut s: Vec<UavState<R>> = crate::model::step::to_precision(s0);
        cpu_flight(plan, &model, &env, &mut s, plan.steps);
        out.extend(s.iter().map(|u| UavState {
            pos: u.pos.map(|x| x.f64()),
            vel: u.vel.map(|x| x.f64()),
        }));
    }
    out
}

/// Largest |Δpos| and |Δvel| over every component of two sets of states.
fn largest_deviation(a: &[UavState<f64>], b: &[UavState<f64>]) -> (f64, f64) {
    let (mut dp, mut dv) = (0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        for c in 0..3 {
            dp = dp.max((x.pos[c] - y.pos[c]).abs());
            dv = dv.max((x.vel[c] - y.vel[c]).abs());
        }
    }
    (dp, dv)
}

/// One metric's comparison between the two backends.
struct Row {
    name: &'static str,
    gpu: String,
    cpu: String,
    agree: bool,
    how: String,
}

fn rate_row(
    name: &'static str,
    g: &[RolloutRecord],
    c: &[RolloutRecord],
    f: fn(&RolloutRecord) -> bool,
) -> Row {
    let (kg, kc) = (
        g.iter().filter(|r| f(r)).count() as u64,
        c.iter().filter(|r| f(r)).count() as u64,
    );
    let (wg, wc) = (wilson(kg, g.len() as u64), wilson(kc, c.len() as u64));
    let show = |k: u64, n: usize, w: (f64, f64)| format!("{k}/{n} [{:.3}, {:.3}]", w.0, w.1);
    Row {
        name,
        gpu: show(kg, g.len(), wg),
        cpu: show(kc, c.len(), wc),
        agree: overlap(wg, wc),
        how: "95% Wilson intervals overlap".into(),
    }
}

/// Resolution of the statistical comparison per kind of metric: single precision itself moves
/// the final formation error of the paper scenario by 1.7-2.9 mm against f64 (60 s, 1000
/// rollouts; docs/gpu.md), so two f32 implementations that round differently (a GPU compiler may
/// contract a·b + c into one fused operation, Rust never does) cannot be asked to agree closer than
/// that. Quantiles agree when their 95% intervals overlap or they differ by less than the
/// resolution; a KS rejection only counts when some quantile differs by more.
pub const RESOLUTION_M: f64 = 5e-3;
/// Resolution of times: one step of the paper scenario, s.
pub const RESOLUTION_S: f64 = 0.02;
/// Resolution of the control effort (m/s per rollout).
pub const RESOLUTION_EFFORT: f64 = 0.05;

fn quantile_rows(
    name: &'static str,
    resolution: f64,
    g: &[RolloutRecord],
    c: &[RolloutRecord],
    f: fn(&RolloutRecord) -> f64,
) -> Vec<Row> {
    let sg = sorted(&g.iter().map(f).collect::<Vec<_>>());
    let sc = sorted(&c.iter().map(f).collect::<Vec<_>>());
    if sg.is_empty() && sc.is_empty() {
        return Vec::new();
    }
    let mut rows = Vec::new();
    let mut all_within = true;
    for (q, label) in [(0.05, "p5"), (0.5, "p50"), (0.95, "p95")] {
        let (ig, ic) = (quantile_ci(&sg, q), quantile_ci(&sc, q));
        let (qg, qc) = (quantile_sorted(&sg, q), quantile_sorted(&sc, q));
        let within = (qg - qc).abs() <= resolution || qg == qc;
        all_within &= within;
        rows.push(Row {
            name,
            gpu: format!("{label} {qg:.4} [{:.4}, {:.4}]", ig.0, ig.1),
            cpu: format!("{label} {qc:.4} [{:.4}, {:.4}]", ic.0, ic.1),
            agree: overlap(ig, ic) || within,
            how: if overlap(ig, ic) {
                "95% order-statistic intervals overlap".into()
            } else {
                format!(
                    "intervals apart, |Δ| {:.2e} vs resolution {resolution}",
                    (qg - qc).abs()
                )
            },
        });
    }
    let d = ks_statistic(&sg, &sc);
    let crit = ks_critical_001(sg.len().max(1), sc.len().max(1));
    rows.push(Row {
        name,
        gpu: format!("KS D = {d:.4}"),
        cpu: format!("critical {crit:.4}"),
        agree: d <= crit || all_within,
        how: if d <= crit {
            "two-sample KS, α = 0.001".into()
        } else {
            format!("KS tells the samples apart, but every quantile is within the resolution {resolution}")
        },
    });
    rows
}

/// The statistical comparison of two sets of rollouts of the same plan: (rows as text, agree).
pub fn compare_statistics(g: &[RolloutRecord], c: &[RolloutRecord], obstacles: bool) -> (String, bool) {
    let mut rows = vec![
        rate_row("P(collision)", g, c, |r| r.collisions > 0),
        rate_row("P(safety violation)", g, c, |r| r.safety_violations > 0),
        rate_row("P(nonfinite)", g, c, |r| r.status == Status::Nonfinite),
    ];
    if obstacles {
        rows.push(rate_row("P(obstacle hit)", g, c, |r| r.obstacle_hits > 0));
    }
    let (m, s) = (RESOLUTION_M, RESOLUTION_S);
    rows.extend(quantile_rows("min separation m", m, g, c, |r| r.min_separation_m));
    rows.extend(quantile_rows("formation error final m", m, g, c, |r| {
        r.formation_error_final_m
    }));
    rows.extend(quantile_rows("recovery time s", s, g, c, |r| {
        r.recovery_time_s.unwrap_or(f64::NAN)
    }));
    rows.extend(quantile_rows("control effort", RESOLUTION_EFFORT, g, c, |r| {
        r.control_effort
    }));
    if obstacles {
        rows.extend(quantile_rows("obstacle clearance m", m, g, c, |r| {
            r.min_obstacle_clearance_m.unwrap_or(f64::NAN)
        }));
    }
    let mut o = String::new();
    let _ = writeln!(o, "  {:<24} {:<34} {:<34} verdict", "metric", "gpu", "cpu");
    let mut agree = true;
    for r in &rows {
        agree &= r.agree;
        let _ = writeln!(
            o,
            "  {:<24} {:<34} {:<34} {} ({})",
            r.name,
            r.gpu,
            r.cpu,
            match (r.agree, r.how.contains("resolution")) {
                (false, _) => "DISAGREE",
                (true, true) => "equivalent",
                (true, false) => "agree",
            },
            r.how
        );
    }
    (o, agree)
}

/// Runs `fmc verify`.
pub fn verify(opts: &VerifyOptions) -> Result<VerifyReport> {
    let study = crate::model::sweep::load(
        &opts.file,
        crate::model::sweep::Overrides {
            rollouts: opts.rollouts,
            seed: opts.seed,
        },
    )?;
    let plan = &study.points[0].plan;
    let mut cpu = CpuExecutor::new(opts.threads, opts.precision, CpuKernel::Auto)?;
    let mut gpu = GpuExecutor::open(true, opts.gpu_kernel).map_err(|e| Error::Gpu {
        message: format!(
            "fmc verify needs a GPU adapter to compare with the CPU: {e}. Install a Vulkan driver \
             (on Debian: apt-get install mesa-vulkan-drivers libvulkan1 for lavapipe) or select one with WGPU_ADAPTER_NAME"
        ),
    })?;
    let ctx = &gpu.ctx;
    let gpu_err = |e: crate::run::gpu::runner::GpuError| Error::Gpu {
        message: e.to_string(),
    };
    let mut o = String::new();
    let _ = writeln!(
        o,
        "verify {}: gpu {} ({}, driver {}, {} kernel); one step and short horizon against cpu f32 and f64, statistics against cpu {}",
        plan.config.name,
        ctx.adapter.name,
        ctx.adapter.api,
        ctx.adapter.driver,
        ctx.layout_for(plan.n).name(),
        opts.precision
    );
    if study.points.len() > 1 {
        let _ = writeln!(
            o,
            "(a sweep of {} points: point 0 is verified, {})",
            study.points.len(),
            study.points[0]
                .values
                .iter()
                .map(|(k, v)| format!("{k} = {}", crate::model::sweep::show(v)))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let mut agree = true;

    // The scenario's own initial states (up to 64 rollouts), shared by checks 1 and 2.
    let starts: Vec<UavState<f32>> = (0..plan.rollouts().min(64))
        .flat_map(|r| crate::model::step::to_precision::<f32>(&plan.initial_states(0, r)))
        .collect();

    // 1. One step from identical states.
    let one = with_steps(plan, 1);
    let mut init = starts.clone();
    init.extend(probe_states(plan, PROBES));
    let stepped = ctx.run_from_states(&one, &init).map_err(gpu_err)?;
    let sc = check_one_step(&one, &init, &stepped);
    let pass1 = sc.beyond.is_empty();
    agree &= pass1;
    let _ = writeln!(
        o,
        "\n1. one step from {} states ({} components): largest |gpu − cpu f32| {:.2e} (tolerance {:.0e} + 2 ULP), |gpu − cpu f64| {:.2e} (tolerance {:.0e}); {} branch flips within {} m of a discontinuity; {} beyond tolerance: {}",
        init.len() / plan.n,
        sc.components,
        sc.max_vs_f32,
        STEP_TOL_F32,
        sc.max_vs_f64,
        STEP_TOL_F64,
        sc.flips,
        FLIP_MARGIN_M,
        sc.beyond.len(),
        if pass1 { "agree" } else { "DISAGREE" }
    );
    for b in sc.beyond.iter().take(5) {
        let _ = writeln!(o, "   {b}");
    }

    // 2. Short horizon.
    let steps = ((SHORT_HORIZON_S / plan.config.run.dt_s).round() as u64).clamp(1, plan.steps);
    let short = with_steps(plan, steps);
    let init = starts;
    let stepped = ctx.run_from_states(&short, &init).map_err(gpu_err)?;
    let on_gpu: Vec<UavState<f64>> = crate::model::step::to_precision(&stepped);
    let (c32, c64) = (cpu_finals::<f32>(&short, &init), cpu_finals::<f64>(&short, &init));
    let (p32, v32) = largest_deviation(&on_gpu, &c32);
    let (p64, v64) = largest_deviation(&on_gpu, &c64);
    // The verdict is on the twin (CPU f32). How far two single-precision computations of the
    // same flights may part over the horizon is bounded by how far single precision itself takes
    // them from f64: each f32 path is within that spread S of f64, so the two within 2S. The
    // paper's flights stay within millimetres (HORIZON_TOL decides there); close encounters and
    // the bank-to-turn vehicle's clamped loops spread more (random spheres dead ahead: 3.9e-2 m
    // in 3 s; bank-to-turn in moderate turbulence 5e-2 m), and the tolerance is then 2S.
    let spread = largest_deviation(&c32, &c64);
    let tol = HORIZON_TOL.max(2.0 * spread.0.max(spread.1));
    let pass2 = [p32, v32].iter().all(|d| *d <= tol);
    agree &= pass2;
    let _ = writeln!(
        o,
        "\n2. short horizon, {} rollouts × {} steps ({} s): largest final |Δpos| {:.2e} m / |Δvel| {:.2e} m/s vs cpu f32 (tolerance {:.2e} m, m/s: the larger of {} and twice the cpu f32 − f64 spread, {:.2e} m / {:.2e} m/s): {}; vs cpu f64 (single precision itself, for information) {:.2e} m / {:.2e} m/s",
        init.len() / plan.n,
        steps,
        steps as f64 * plan.config.run.dt_s,
        p32,
        v32,
        tol,
        HORIZON_TOL,
        spread.0,
        spread.1,
        if pass2 { "agree" } else { "DISAGREE" },
        p64,
        v64
    );

    // 3. Statistics over the whole horizon: point 0 in the run's chunks on each backend.
    let work: Vec<_> = units(&study, CHUNK_ROLLOUTS)
        .into_iter()
        .filter(|u| u.point == 0)
        .collect();
    let records = |ex: &mut dyn Executor| -> Result<Vec<RolloutRecord>> {
        Ok(collect(ex, &study, &work)?
            .into_iter()
            .flat_map(|u| u.results.into_iter().map(|r| r.rollout))
            .collect())
    };
    let g = records(&mut gpu)?;
    let c = records(&mut cpu)?;
    let (table, pass3) = compare_statistics(&g, &c, !plan.config.obstacles.is_empty());
    agree &= pass3;
    let _ = writeln!(
        o,
        "\n3. statistics, {} rollouts × {} steps ({} s) on each backend (same draws, z = {:.2}): {}",
        plan.rollouts(),
        plan.steps,
        plan.config.run.duration_s,
        Z95,
        if pass3 { "agree" } else { "DISAGREE" }
    );
    o.push_str(&table);
    let _ = writeln!(
        o,
        "\nverdict: {}",
        if agree {
            "the GPU and CPU paths agree within the stated tolerances"
        } else {
            "the GPU and CPU paths DISAGREE (exit 1)"
        }
    );
    Ok(VerifyReport { text: o, agree })
}
