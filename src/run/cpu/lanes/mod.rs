//! The vectorized CPU path: rollouts in groups of [`L`], one lane each, state as structure of
//! arrays ([`step::LaneState`]), the five stages of [`crate::model::step`] written lane-wise so that
//! the compiler turns them into SIMD instructions, rayon over groups. `docs/performance.md`
//! explains the layout and its figures.
//!
//! A lane only ever reads its own lane, so a rollout's numbers depend on (seed, point, rollout)
//! alone, never on which rollouts share its group (a short group repeats its last rollout in
//! the spare lanes and drops their results). On x86-64 the group loop is compiled three times,
//! for the baseline, for AVX2 + FMA and for AVX-512 (F, VL, DQ, BW: a 16-lane f32 value in one
//! register, 32 registers), and the best the CPU has is picked at run time ([`Isa::detect`]);
//! Rust never fuses a multiply and an add on its own, and the polynomials' explicit `mul_add`
//! ([`wide::Fast`]) rounds once in every build (the FMA instruction, or libm's correctly
//! rounded `fma` in the baseline build), so all give the same bits.
//!
//! It is equivalent to the plain step within a stated tolerance, not bit for bit: exp and
//! expm1 are polynomials here ([`wide::Fast`]) and the orders (32) skip the trigonometry
//! ([`step`]); a test in `tests/fmc/model.rs` holds the tolerance on random states.

pub mod metrics;
pub mod step;
pub mod wide;

use std::ops::Range;

use rayon::prelude::*;

use self::metrics::LaneAcc;
use self::step::{
    Derived, LaneBank, LaneDelays, LaneEnv, LaneHeld, LaneHistory, LaneObstacle, LaneOwn, LaneState,
    LaneVehicle, LaneWind, Scratch,
};
use self::wide::{Fast, L, V3, W};
use crate::data::records::Backend;
use crate::data::records::{RolloutResult, Status, Trace};
use crate::model::plan::{Model, Plan, RolloutEnv, Start};
use crate::model::step::metrics::{PairMethod, RolloutAcc};
use crate::model::step::wind::WindState;
use crate::model::step::{Real, UavState, states_in_range, to_precision};
use crate::run::record::{Outcome, finish, sample};

/// The largest formation the lane path runs by default, in either precision: every formation
/// a run file may have ([`crate::model::config::MAX_UAVS`]). With the candidate list folded
/// lane-wise (above [`metrics::GRID_ABOVE_UAVS_F32`]) the lanes lead the plain step 3-5× at
/// 2048-4096 UAVs (docs/performance.md, "Where `auto` switches"); until then `auto` took the
/// plain step above 2048.
pub fn max_uavs(_precision: crate::model::step::Precision) -> usize {
    crate::model::config::MAX_UAVS
}

/// Runs rollouts `range` of sweep point `point` in groups of `L`, in parallel.
pub fn run_typed<R: Fast>(plan: &Plan, point: u32, range: Range<u32>) -> Vec<RolloutResult> {
    let model = plan.model::<R>();
    let starts: Vec<u32> = range.clone().step_by(L).collect();
    starts
        .into_par_iter()
        .flat_map_iter(|s| {
            run_group_dispatch(
                plan,
                &model,
                point,
                s..(s + L as u32).min(range.end),
                metrics::pair_method::<R>(plan.n),
            )
        })
        .collect()
}

fn run_group_dispatch<R: Fast>(
    plan: &Plan,
    m: &Model<R>,
    point: u32,
    r: Range<u32>,
    pairs: PairMethod,
) -> Vec<RolloutResult> {
    match Isa::detect() {
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        // SAFETY: `detect` found the CPU supports the AVX-512 subsets the function is compiled
        // with, the only requirement of calling it.
        Isa::Avx512 => unsafe { run_group_avx512(plan, m, point, r, pairs) },
        #[cfg(target_arch = "x86_64")]
        #[allow(unsafe_code)]
        // SAFETY: `detect` found AVX2 and FMA.
        Isa::Avx2 => unsafe { run_group_avx2(plan, m, point, r, pairs) },
        _ => run_group(plan, m, point, r, pairs),
    }
}

/// The instruction sets the group loop is compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// The target's baseline (SSE2 on x86-64).
    Baseline,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512 F, VL, DQ and BW (with AVX2 + FMA).
    Avx512,
}

impl Isa {
    /// The best build this CPU runs. `FMC_CPU_ISA=baseline|avx2` caps it (for comparisons).
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            let cap = std::env::var("FMC_CPU_ISA").ok();
            let (allow512, allow2) = match cap.as_deref() {
                Some("baseline") => (false, false),
                Some("avx2") => (false, true),
                _ => (true, true),
            };
            let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            let avx512 = avx2
                && std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512vl")
                && std::is_x86_feature_detected!("avx512dq")
                && std::is_x86_feature_detected!("avx512bw");
            if avx512 && allow512 {
                return Isa::Avx512;
            }
            if avx2 && allow2 {
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    }

    /// "baseline", "avx2" or "avx512".
    pub fn as_str(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

/// [`run_group`] compiled for AVX-512 (its callees are `#[inline(always)]`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
fn run_group_avx512<R: Fast>(
    plan: &Plan,
    m: &Model<R>,
    point: u32,
    r: Range<u32>,
    pairs: PairMethod,
) -> Vec<RolloutResult> {
    run_group(plan, m, point, r, pairs)
}

/// [`run_group`] compiled for AVX2 + FMA (its callees are `#[inline(always)]`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_group_avx2<R: Fast>(
    plan: &Plan,
    m: &Model<R>,
    point: u32,
    r: Range<u32>,
    pairs: PairMethod,
) -> Vec<RolloutResult> {
    run_group(plan, m, point, r, pairs)
}

/// Runs up to `L` rollouts to the horizon, one per lane (the lane twin of
/// [`crate::run::cpu::simulate`]), the all-pairs metrics by `pairs`.
#[inline(always)]
pub fn run_group<R: Fast>(
    plan: &Plan,
    m: &Model<R>,
    point: u32,
    r: Range<u32>,
    pairs: PairMethod,
) -> Vec<RolloutResult> {
    let count = r.len();
    assert!((1..=L).contains(&count), "a group holds 1..={L} rollouts");
    let rollouts: [u32; L] = std::array::from_fn(|l| r.start + l.min(count - 1) as u32);
    let n = plan.n;
    let dt = plan.config.run.dt_s;
    let starts: [Start; L] = std::array::from_fn(|l| plan.start(point, rollouts[l]));
    let states: [Vec<_>; L] = std::array::from_fn(|l| to_precision::<R>(&starts[l].states));
    let mut s = LaneState::pack(&states);
    let envs: [_; L] = std::array::from_fn(|l| plan.env_of::<R>(point, rollouts[l], &starts[l].obstacles));
    let mut env = lane_env(&envs);
    let dv = Derived::new(&m.params);
    let mut scratch = Scratch::new(m);
    let mut effort = vec![W::zero(); n];
    // The run's world (docs/model.md §11-13): the delay history starts from state 0 (flown back
    // before it), each lane's wind and own-state error from its draws, the banks level, no
    // message held.
    let mut history = m.world.as_ref().and_then(|w| {
        let most = u64::from(w.delay_max.max(w.delay) + w.jitter);
        let varying = (w.delay_max > w.delay || w.jitter > 0).then(|| LaneDelays {
            edge: (0..m.graph.src.len())
                .map(|e| {
                    std::array::from_fn(|l| envs[l].world.as_ref().expect("a world's draws").edge_delay[e])
                })
                .collect(),
            jitter: w.jitter,
            keys: std::array::from_fn(|l| envs[l].world.as_ref().expect("a world's draws").delay_key),
        });
        (most > 0).then(|| LaneHistory::new(&s, u64::from(w.delay), most, w.dt, w.extrapolate, varying))
    });
    let mut held = m.world.as_ref().and_then(|w| {
        w.hold
            .then(|| LaneHeld::new(m.graph.src.len(), w.dt, w.extrapolate))
    });
    let mut own = m.world.as_ref().and_then(|w| {
        (w.own_pos_sigma > R::zero() || w.own_vel_sigma > R::zero()).then(|| LaneOwn {
            world: *w,
            envs: envs
                .iter()
                .map(|e| e.world.clone().expect("a world's draws"))
                .collect(),
            pos: vec![[W::zero(); 3]; n],
            vel: vec![[W::zero(); 3]; n],
        })
    });
    let mut vehicle = m.world.as_ref().and_then(|w| {
        (w.wind.is_some() || w.bank.is_some()).then(|| LaneVehicle {
            wind: w.wind.map(|wind| {
                let lanes: Vec<_> = envs
                    .iter()
                    .map(|e| {
                        let we = e.world.as_ref().expect("a world's draws");
                        (WindState::new(&wind, we.steady_wind, we.wind_key, n), we.wind_key)
                    })
                    .collect();
                LaneWind::new(wind, &lanes)
            }),
            bank: w.bank.map(|b| (LaneBank::new(&b, &m.params), vec![W::zero(); n])),
        })
    });
    let mut acc = LaneAcc::new(n, &env.obstacles, pairs, &m.params);
    acc.active = std::array::from_fn(|l| l < count);
    let out = &plan.config.output;
    let every = u64::from(out.trace_every_steps);
    let mut traces: [Option<Trace>; L] =
        std::array::from_fn(|l| (l < count && rollouts[l] < out.trace_rollouts).then(Trace::default));
    let traced = traces.iter().any(Option::is_some);
    // A lane that goes non-finite keeps its accumulators as they were (the plain path stops there).
    let mut ended: [Option<(RolloutAcc<R>, u64)>; L] = std::array::from_fn(|_| None);
    let sample_all = |traces: &mut [Option<Trace>; L],
                      ended: &[Option<(RolloutAcc<R>, u64)>; L],
                      acc: &LaneAcc<R>,
                      s: &LaneState<R>,
                      t: f64| {
        for l in 0..L {
            if let Some(tr) = traces[l].as_mut()
                && ended[l].is_none()
            {
                sample(
                    tr,
                    plan,
                    point,
                    rollouts[l],
                    t,
                    &s.lane(l),
                    acc.fe_last.0[l].f64(),
                );
            }
        }
    };

    env.move_obstacles(R::zero());
    metrics::observe(
        &mut acc,
        &m.params,
        &m.graph,
        &env.obstacles,
        &plan.windows,
        0,
        &s,
        &effort,
    );
    if traced {
        sample_all(&mut traces, &ended, &acc, &s, 0.0);
    }
    let mut live = count;
    // A start outside the finite range, or one no draw made feasible, does not step.
    for l in 0..count {
        if !(starts[l].feasible && states_in_range(&states[l])) {
            ended[l] = Some((acc.lane(l), 0));
            acc.active[l] = false;
            live -= 1;
        }
    }
    let steps = if live == 0 { 0 } else { plan.steps };
    for k in 1..=steps {
        step::step(
            m,
            &dv,
            &env,
            k,
            &mut s,
            &mut scratch,
            &mut effort,
            history.as_ref(),
            vehicle.as_mut(),
            own.as_mut(),
            held.as_mut(),
        );
        if let Some(h) = history.as_mut() {
            h.push(k, &s);
        }
        let ok = s.finite_after_step();
        if (0..count).any(|l| !ok.get(l)) {
            for l in 0..count {
                if !ok.get(l) && ended[l].is_none() {
                    ended[l] = Some((acc.lane(l), k - 1));
                    acc.active[l] = false;
                    live -= 1;
                }
            }
            if live == 0 {
                break;
            }
        }
        let t = k as f64 * dt;
        env.move_obstacles(R::of(t));
        metrics::observe(
            &mut acc,
            &m.params,
            &m.graph,
            &env.obstacles,
            &plan.windows,
            k,
            &s,
            &effort,
        );
        if traced && k % every == 0 {
            sample_all(&mut traces, &ended, &acc, &s, t);
        }
    }
    let mut out = Vec::with_capacity(count);
    for l in 0..count {
        let trace = traces[l].take();
        let (lane_acc, status, completed) = match ended[l].take() {
            Some((a, done)) => (a, Status::Nonfinite, done),
            None => (acc.lane(l), Status::Ok, plan.steps),
        };
        out.push(finish(
            plan,
            point,
            rollouts[l],
            Backend::Cpu,
            Outcome::of(&starts[l], status, completed),
            &lane_acc,
            trace,
        ));
    }
    out
}

/// One step (k − 1 → k) of up to `L` rollouts from the given states, for tests and `fmc
/// verify`-style comparisons against [`crate::run::cpu::step`]: each lane's new states and
/// each UAV's ‖a‖. The obstacles are placed at t = (k − 1)·dt, as the run loop places them.
pub fn step_states<R: Fast>(
    m: &Model<R>,
    envs: &[RolloutEnv<R>],
    k: u64,
    dt: f64,
    states: &[Vec<UavState<R>>],
) -> Vec<(Vec<UavState<R>>, Vec<R>)> {
    let count = states.len();
    assert!(
        (1..=L).contains(&count) && envs.len() == count,
        "1..={L} lanes, one env each"
    );
    let lanes: [Vec<UavState<R>>; L] = std::array::from_fn(|l| states[l.min(count - 1)].clone());
    let mut s = LaneState::pack(&lanes);
    let mut env = lane_env(&std::array::from_fn(|l| envs[l.min(count - 1)].clone()));
    env.move_obstacles(R::of((k - 1) as f64 * dt));
    let n = states[0].len();
    let mut scratch = Scratch::new(m);
    let mut effort = vec![W::zero(); n];
    step::step(
        m,
        &Derived::new(&m.params),
        &env,
        k,
        &mut s,
        &mut scratch,
        &mut effort,
        None,
        None,
        None,
        None,
    );
    (0..count)
        .map(|l| (s.lane(l), effort.iter().map(|w| w.0[l]).collect()))
        .collect()
}

/// The lane layout of `L` rollouts' obstacles and links.
fn lane_env<R: Real>(envs: &[RolloutEnv<R>; L]) -> LaneEnv<R> {
    let lane3 = |f: &dyn Fn(usize) -> [R; 3]| -> V3<R> {
        std::array::from_fn(|c| W(std::array::from_fn(|l| f(l)[c])))
    };
    LaneEnv {
        obstacles: (0..envs[0].obstacles.len())
            .map(|k| LaneObstacle {
                center: lane3(&|l| envs[l].obstacles[k].center),
                now: [W::zero(); 3],
                radius: W(std::array::from_fn(|l| envs[l].obstacles[k].radius)),
                vel: lane3(&|l| envs[l].obstacles[k].vel),
            })
            .collect(),
        links: std::array::from_fn(|l| envs[l].link),
        link_active: envs.iter().any(|e| e.link.active),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::cpu;

    fn plan(extra: &str) -> Plan {
        plan_sigma(0.5, extra)
    }

    fn plan_sigma(sigma: f64, extra: &str) -> Plan {
        Plan::new(
            crate::model::config::parse(
                &format!(
                    "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 40\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = {sigma:e}\n{extra}"
                ),
                "t.toml",
            )
            .unwrap_or_else(|e| panic!("{e}")),
        )
    }

    /// Records as text: NaN fields (a max over an empty window) compare equal that way.
    fn text(r: &[RolloutResult]) -> Vec<String> {
        r.iter().map(|x| format!("{x:?}")).collect()
    }

    #[test]
    fn a_rollout_does_not_depend_on_the_rollouts_beside_it() {
        let p = plan("neighbour_position_sigma_m = 0.2\nlink_loss_probability = 0.1\n");
        let m = p.model::<f32>();
        let all = run_typed::<f32>(&p, 0, 0..40);
        assert_eq!(all.len(), 40);
        for r in [0u32, 7, 16, 31, 39] {
            let alone = run_group_dispatch(&p, &m, 0, r..r + 1, PairMethod::Direct);
            assert_eq!(
                text(&alone),
                text(&all[r as usize..r as usize + 1]),
                "rollout {r}"
            );
        }
        // A group starting elsewhere: rollouts 3..19 against the same rollouts of the big run.
        let shifted = run_typed::<f32>(&p, 0, 3..19);
        assert_eq!(text(&shifted), text(&all[3..19]));
    }

    #[test]
    fn the_avx2_and_avx512_builds_give_the_bits_of_the_baseline_build() {
        #[cfg(target_arch = "x86_64")]
        {
            if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
                crate::skipped(
                    "the AVX2 and AVX-512 builds' bits: this CPU has no AVX2/FMA, so there is only the baseline build to run",
                );
                return;
            }
            let avx512 = Isa::detect() == Isa::Avx512;
            if !avx512 {
                crate::skipped(
                    "in part, the AVX-512 build's bits: this CPU has no AVX-512 (F, VL, DQ, BW), so only the AVX2 build is compared with the baseline",
                );
            }
            // The builds as `unsafe fn` pointers (a target-feature function coerces to one).
            type Build<R> = unsafe fn(&Plan, &Model<R>, u32, Range<u32>, PairMethod) -> Vec<RolloutResult>;
            let mut builds: Vec<(&str, Build<f32>, Build<f64>)> =
                vec![("avx2", run_group_avx2, run_group_avx2)];
            if avx512 {
                builds.push(("avx512", run_group_avx512, run_group_avx512));
            }
            // Obstacles 10-30 m ahead (the obstacle terms' general path); the preset's alone,
            // 3 and 8 km ahead (beyond d_max,o: every step takes the far shortcut); and the
            // world of docs/model.md §11-13 (the bank-to-turn step's atan2 and sin/cos, the
            // gusts' and the own-state error's Box–Muller logarithms and sines, each UAV its
            // own draws), so that every polynomial's fused multiply-adds are compared.
            for extra in [
                "[randomize.random_obstacles]\ncount = 2\nalong_min_m = 10.0\nalong_max_m = 30.0\ncorridor_radius_m = 5.0\n",
                "",
                "own_position_sigma_m = 0.3\n[uav]\nmodel = \"bank-to-turn\"\n[wind]\nturbulence = \"moderate\"\ngust_correlation = 0.5\n[links]\ndelay_s = 0.1\n",
            ] {
                let p = plan(extra);
                let (m32, m64) = (p.model::<f32>(), p.model::<f64>());
                let base32 = text(&run_group(&p, &m32, 0, 0..L as u32, PairMethod::Direct));
                let base64 = text(&run_group(&p, &m64, 0, 5..9, PairMethod::Grid));
                for &(name, b32, b64) in &builds {
                    #[allow(unsafe_code)]
                    // SAFETY: the CPU was checked above for every build in the list.
                    let (a, b) = unsafe {
                        (
                            text(&b32(&p, &m32, 0, 0..L as u32, PairMethod::Direct)),
                            text(&b64(&p, &m64, 0, 5..9, PairMethod::Grid)),
                        )
                    };
                    assert_eq!(a, base32, "{name} f32 {extra}");
                    assert_eq!(b, base64, "{name} f64 {extra}");
                }
            }
        }
    }

    #[test]
    fn the_grid_gives_the_lane_wise_pairs_records_bit_for_bit() {
        // 40 UAVs 2 m apart with 1 m of jitter: pairs cross the collision distance and d_min both
        // ways. Every record (separations, per-UAV minima, events) is the same whether the
        // all-pairs metrics go lane-wise over every pair or over the grid's candidate list, in a
        // full group and in a short one (whose spare lanes the list leaves out), in both
        // precisions.
        let p = Plan::new(
            crate::model::config::parse(
                "name = \"t\"\n[run]\nduration_s = 2.0\nrollouts = 20\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\ninitial_speed_mps = 35.0\nshape = { kind = \"wedge\", count = 40, spacing_m = 2.0 }\ntopology = { kind = \"k-nearest\", k = 3 }\n[iapf]\nk = \"auto\"\n[randomize]\ninitial_position_sigma_m = 1.0\nmin_initial_separation_m = 0.0\n",
                "t.toml",
            )
            .unwrap_or_else(|e| panic!("{e}")),
        );
        let mut events = 0;
        for r in [0..L as u32, 16..20] {
            let m = p.model::<f32>();
            let direct = run_group_dispatch(&p, &m, 0, r.clone(), PairMethod::Direct);
            let grid = run_group_dispatch(&p, &m, 0, r.clone(), PairMethod::Grid);
            assert_eq!(text(&direct), text(&grid), "f32, rollouts {r:?}");
            events += direct
                .iter()
                .map(|x| {
                    let r = &x.rollout;
                    r.collisions + r.safety_violations + r.at_start.collisions + r.at_start.safety_violations
                })
                .sum::<u32>();
            let m = p.model::<f64>();
            let direct = run_group_dispatch(&p, &m, 0, r.clone(), PairMethod::Direct);
            let grid = run_group_dispatch(&p, &m, 0, r.clone(), PairMethod::Grid);
            assert_eq!(text(&direct), text(&grid), "f64, rollouts {r:?}");
        }
        assert!(events > 20, "only {events} pair events to compare");
        assert_eq!(metrics::pair_method::<f32>(450), PairMethod::Direct);
        assert_eq!(metrics::pair_method::<f32>(451), PairMethod::Grid);
        assert_eq!(metrics::pair_method::<f64>(251), PairMethod::Grid);
    }

    /// The states and efforts after `steps` lane steps of `m` from `states`, pairs shared or not,
    /// with a delay's history when given (pushed after each step, as `run_group` does).
    fn fly(
        m: &Model<f32>,
        dv: &Derived<f32>,
        env: &LaneEnv<f32>,
        states: &[Vec<UavState<f32>>; L],
        share_pairs: bool,
        mut hist: Option<LaneHistory<f32>>,
        steps: u64,
    ) -> (LaneState<f32>, Vec<W<f32>>) {
        let mut s = LaneState::pack(states);
        let mut scratch = Scratch::new(m);
        scratch.share_pairs = share_pairs;
        let mut effort = vec![W::zero(); s.pos.len()];
        for k in 1..=steps {
            step::step(
                m,
                dv,
                env,
                k,
                &mut s,
                &mut scratch,
                &mut effort,
                hist.as_ref(),
                None,
                None,
                None,
            );
            if let Some(h) = hist.as_mut() {
                h.push(k, &s);
            }
        }
        (s, effort)
    }

    #[test]
    fn sharing_a_pairs_geometry_between_its_two_edges_changes_no_number() {
        // Without a link model the step computes d, u and g once per pair of UAVs; per edge, as
        // with a link model, it must give the same states and efforts (== compares −0 and 0
        // equal, the one difference the negated unit vector can make). The paper's graph is
        // all pairs; a tree's edges run one way.
        for extra in [
            "",
            "[formation]\nshape = { kind = \"wedge\", count = 9 }\ntopology = { kind = \"tree\" }\n",
        ] {
            let text = format!(
                "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 16\n{}[randomize]\ninitial_position_sigma_m = 2.0\n",
                if extra.is_empty() {
                    "[formation]\npreset = \"paper-obstacles\"\n"
                } else {
                    extra
                }
            );
            let p = Plan::new(crate::model::config::parse(&text, "t.toml").unwrap_or_else(|e| panic!("{e}")));
            let m = p.model::<f32>();
            let table = step::PairTable::new(&m.graph);
            assert!(table.pairs.len() <= m.graph.src.len());
            let states: [Vec<UavState<f32>>; L] =
                std::array::from_fn(|l| to_precision::<f32>(&p.initial_states(0, l as u32)));
            let mut env = lane_env(&std::array::from_fn(|l| p.rollout_env::<f32>(0, l as u32)));
            assert!(!env.link_active);
            env.move_obstacles(0.0);
            let dv = Derived::new(&m.params);
            let out: Vec<_> = [true, false]
                .into_iter()
                .map(|share| fly(&m, &dv, &env, &states, share, None, 20))
                .collect();
            assert_eq!(out[0].0.pos, out[1].0.pos, "{extra}");
            assert_eq!(out[0].0.vel, out[1].0.vel, "{extra}");
            assert_eq!(out[0].1, out[1].1, "{extra}");
        }
    }

    #[test]
    fn messages_that_all_arrive_take_the_direct_path_and_its_numbers_are_the_general_paths() {
        // Without a link model or held messages, and with every lane's messages equally old,
        // the step reads the senders' states straight from the state or the history's slot
        // (`terms_arrived`); the general path (`terms`, taken when some lane has a link model)
        // must give the same bits. A link model whose lanes are all inactive delivers every
        // message as sent, so switching `link_active` on forces the general path alone.
        let p = plan("");
        let m = p.model::<f32>();
        let states: [Vec<UavState<f32>>; L] =
            std::array::from_fn(|l| to_precision::<f32>(&p.initial_states(0, l as u32)));
        let mut env = lane_env(&std::array::from_fn(|l| p.rollout_env::<f32>(0, l as u32)));
        assert!(!env.link_active && env.links.iter().all(|l| !l.active));
        env.move_obstacles(0.0);
        let dv = Derived::new(&m.params);
        for delay in [None, Some(false), Some(true)] {
            let mut out = Vec::new();
            for general in [false, true] {
                env.link_active = general;
                let s0 = LaneState::pack(&states);
                let hist =
                    delay.map(|extrapolate| LaneHistory::new(&s0, 5, 5, m.params.dt, extrapolate, None));
                out.push(fly(&m, &dv, &env, &states, false, hist, 30));
            }
            assert_eq!(out[0].0.pos, out[1].0.pos, "delay {delay:?}");
            assert_eq!(out[0].0.vel, out[1].0.vel, "delay {delay:?}");
            assert_eq!(out[0].1, out[1].1, "delay {delay:?}");
        }
    }

    #[test]
    fn a_lane_that_goes_non_finite_stops_there_and_leaves_the_others_alone() {
        // Positions of order 5e37 m overflow f32 sums of position errors in some rollouts: their
        // commands leave the finite range and they turn NaN in step 1; the others fly on.
        let p = plan_sigma(5e37, "");
        let m = p.model::<f32>();
        let all = run_typed::<f32>(&p, 0, 0..L as u32);
        let bad: Vec<usize> = (0..L)
            .filter(|&r| all[r].rollout.status == Status::Nonfinite)
            .collect();
        assert!(
            !bad.is_empty() && bad.len() < L,
            "need both kinds in one group: {bad:?}"
        );
        for r in 0..L {
            // Each rollout alone in a group (its spare lanes copies of it) gives the same record:
            // a NaN lane does not leak into its neighbours.
            let alone = run_group_dispatch(&p, &m, 0, r as u32..r as u32 + 1, PairMethod::Direct);
            assert_eq!(text(&alone), text(&all[r..r + 1]), "rollout {r}");
            // And a rollout is non-finite exactly when its state after step 1 is.
            let s0 = to_precision::<f32>(&p.initial_states(0, r as u32));
            let env = p.rollout_env::<f32>(0, r as u32);
            let (s1, _) = &step_states(&m, &[env], 1, p.config.run.dt_s, &[s0])[0];
            let finite = s1
                .iter()
                .all(|u| u.pos.iter().chain(&u.vel).all(|x| x.is_finite()));
            assert_eq!(finite, !bad.contains(&r), "rollout {r}");
            if !finite {
                assert_eq!(all[r].rollout.steps_completed, 0);
            }
        }
        // Where floats overflow the two kernels need not agree on which rollouts survive (they
        // round differently); printed for information.
        let plain = cpu::run_batch_with(
            &p,
            crate::model::step::Precision::F32,
            crate::run::cpu::CpuKernel::Plain,
            0,
            0..L as u32,
        );
        let same = (0..L)
            .filter(|&r| plain[r].rollout.status == all[r].rollout.status)
            .count();
        println!("overflowing states: lanes and plain agree on the status of {same} of {L} rollouts");
    }
}
