//! The GPU path: shaders validated by naga (no GPU needed), layouts held against naga's, and —
//! on a real adapter, lavapipe in CI — Threefry known answers and the step against its CPU twin.
//!
//! Tests that need an adapter are `#[ignore]`d: a plain `cargo test` reports them as ignored, and
//! the README's test command runs them (`--include-ignored`, after installing lavapipe), where a
//! missing adapter fails them.

use std::process::Command;

use fmc::model::step::metrics::UavAcc;
use fmc::model::step::{EdgeParams, Obstacle, Params, Terms, UavState};
use fmc::run::cpu;
use fmc::run::gpu::KernelLayout;
use fmc::run::gpu::runner::{GpuContext, numerics_on_device, open_device, threefry_on_device};

use crate::plan;
use fmc::analysis::verify::{check_one_step, probe_states};

fn module(src: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let m = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&m)
    .unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)));
    (m, info)
}

#[test]
fn every_shader_parses_and_validates_with_naga() {
    for layout in fmc::run::gpu::KernelLayout::ALL {
        module(&fmc::run::gpu::step_source(layout));
    }
    // The per-UAV kernel at every workgroup size a run may compile it at.
    for wg in fmc::run::gpu::layout::WG_SIZES {
        module(&fmc::run::gpu::step_source_at(KernelLayout::Workgroup, wg));
    }
    // With a formation's graph compiled in (three UAVs, a ring: row starts, then senders), and
    // the largest graph a kernel takes as constants.
    let ring = [0, 1, 2, 3, 2, 0, 1];
    module(&fmc::run::gpu::step_source_for(
        KernelLayout::Rollout,
        0,
        Some(&ring),
    ));
    let full = vec![0u32; fmc::run::gpu::layout::MAX_GRAPH_CONSTANTS];
    module(&fmc::run::gpu::step_source_for(
        KernelLayout::Rollout,
        0,
        Some(&full),
    ));
    // The per-UAV kernel with subgroup reductions, at every workgroup size; and without room
    // for the sweep's sort (an adapter with little workgroup memory).
    for wg in fmc::run::gpu::layout::WG_SIZES {
        let slots = fmc::run::gpu::layout::sweep_slots(wg);
        module(&fmc::run::gpu::step_source_with(
            KernelLayout::Workgroup,
            wg,
            None,
            true,
            slots,
        ));
        module(&fmc::run::gpu::step_source_with(
            KernelLayout::Workgroup,
            wg,
            None,
            false,
            1,
        ));
    }
    module(&fmc::run::gpu::threefry_source());
    module(&fmc::run::gpu::numerics_source());
}

/// Two runs' rows (rollouts and their UAVs) are the same, bit for bit.
fn assert_same_rows(
    a: &[fmc::data::records::RolloutResult],
    b: &[fmc::data::records::RolloutResult],
    what: &str,
) {
    for (x, y) in a.iter().zip(b) {
        assert_eq!(format!("{:?}", x.rollout), format!("{:?}", y.rollout), "{what}");
        assert_eq!(format!("{:?}", x.uavs), format!("{:?}", y.uavs), "{what}");
    }
}

/// Every `.wgsl` file under `shaders/`, with its text.
fn shader_files() -> Vec<(std::path::PathBuf, String)> {
    fn walk(dir: &std::path::Path, out: &mut Vec<(std::path::PathBuf, String)>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "wgsl") {
                let text = std::fs::read_to_string(&p).unwrap();
                out.push((p, text));
            }
        }
    }
    let mut out = Vec::new();
    walk(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders"),
        &mut out,
    );
    out
}

#[test]
fn every_constant_shared_with_wgsl_is_defined_in_rust_only_and_used() {
    // The shaders get these from src/run/gpu/layout.rs (wgsl_constants); a shader that defined
    // one itself could drift from the Rust value, and one no shader uses is stale.
    let generated = fmc::run::gpu::layout::wgsl_constants();
    let names: Vec<&str> = generated
        .lines()
        .filter_map(|l| l.strip_prefix("const "))
        .map(|l| l.split(':').next().unwrap())
        .collect();
    assert!(names.len() >= 16, "{generated}");
    let files = shader_files();
    for n in &names {
        for (p, text) in &files {
            assert!(
                !text.contains(&format!("const {n}:")),
                "{} defines {n}, which src/run/gpu/layout.rs owns",
                p.display()
            );
        }
        let used = files.iter().any(|(_, t)| {
            t.match_indices(n).any(|(i, _)| {
                let after = t[i + n.len()..].chars().next();
                !after.is_some_and(|c| c.is_alphanumeric() || c == '_')
            })
        });
        assert!(used, "{n} is generated but no shader uses it");
    }
    // The values are the Rust ones (spot checks of each kind).
    use fmc::run::gpu::layout::{LOCAL_UAVS, NO_STEP, SW_LINK, WG_SIZE};
    for line in [
        format!("const SW_LINK: u32 = {SW_LINK}u;"),
        format!("const NO_STEP: u32 = {NO_STEP}u;"),
        format!("const LOCAL_UAVS: u32 = {LOCAL_UAVS}u;"),
        format!("const WG_SIZE: u32 = {WG_SIZE}u;"),
        "const BELOW_SAFETY: u32 = 2u;".to_string(),
        "const NSB_EPS: f32 = 1e-12;".to_string(),
    ] {
        assert!(generated.contains(&line), "{line} not in:\n{generated}");
    }
}

/// Public functions of the CPU stage files with no WGSL function of the same name, and why.
const CPU_ONLY: [(&str, &str); 8] = [
    (
        "wind::transverse_autocorrelation",
        "the continuous Dryden model, a test reference",
    ),
    (
        "wind::steady_wind",
        "drawn per rollout on the host (f64 trig) and uploaded in world_env",
    ),
    (
        "fuse::null_space_matrix",
        "the explicit projector, for tests; both sides apply it as null_space_project",
    ),
    ("integrate::clamp", "WGSL's built-in clamp"),
    (
        "link::loss_threshold",
        "computed on the host and passed in Dispatch",
    ),
    (
        "metrics::formation_error",
        "the GPU folds each edge's term into observe_uav",
    ),
    (
        "potential::g_naive",
        "the literal form of eq (9), a test reference",
    ),
    (
        "potential::k_auto",
        "eq (11) solved on the host when the plan is built",
    ),
];

#[test]
fn every_stage_function_of_the_cpu_step_has_a_wgsl_twin_of_the_same_name() {
    let mut wgsl = std::collections::BTreeSet::new();
    for layout in fmc::run::gpu::KernelLayout::ALL {
        let (m, _) = module(&fmc::run::gpu::step_source(layout));
        for (_, f) in m.functions.iter() {
            wgsl.insert(f.name.clone().unwrap_or_default());
        }
    }
    let step = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/model/step");
    let mut missing = Vec::new();
    let mut exempt_seen = Vec::new();
    for stage in [
        "pair_terms",
        "obstacle_terms",
        "fuse",
        "integrate",
        "metrics",
        "link",
        "potential",
        "world",
        "wind",
        "bank",
    ] {
        assert!(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("shaders")
                .join(format!("{stage}.wgsl"))
                .is_file(),
            "src/model/step/{stage}.rs has no shaders/{stage}.wgsl"
        );
        let text = std::fs::read_to_string(step.join(format!("{stage}.rs"))).unwrap();
        for line in text.lines() {
            let Some(rest) = line.strip_prefix("pub fn ") else {
                continue;
            };
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            let qualified = format!("{stage}::{name}");
            if let Some((_, why)) = CPU_ONLY.iter().find(|(q, _)| *q == qualified) {
                assert!(
                    !wgsl.contains(&name),
                    "{qualified} is listed as CPU-only ({why}) but has a WGSL twin"
                );
                exempt_seen.push(qualified);
            } else if !wgsl.contains(&name) {
                missing.push(qualified);
            }
        }
    }
    assert!(
        missing.is_empty(),
        "stage functions with no WGSL function of the same name: {missing:?}"
    );
    for (q, _) in CPU_ONLY {
        assert!(
            exempt_seen.iter().any(|s| s == q),
            "CPU_ONLY lists {q}, which is not a stage function"
        );
    }
}

/// (size, [(field, offset)]) of a WGSL struct as naga lays it out.
fn naga_layout(m: &naga::Module, name: &str) -> (u32, Vec<(String, u32)>) {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(m.to_ctx()).unwrap();
    for (h, ty) in m.types.iter() {
        if ty.name.as_deref() == Some(name)
            && let naga::TypeInner::Struct { members, span } = &ty.inner
        {
            {
                assert_eq!(layouter[h].size, *span);
                return (
                    *span,
                    members
                        .iter()
                        .map(|mb| (mb.name.clone().unwrap(), mb.offset))
                        .collect(),
                );
            }
        }
    }
    panic!("no struct {name} in the WGSL");
}

macro_rules! check_layout {
    ($m:expr, $wgsl:literal, $t:ty, [$($f:ident),*]) => {{
        let (size, fields) = naga_layout($m, $wgsl);
        assert_eq!(size as usize, std::mem::size_of::<$t>(), "size of {}", $wgsl);
        let rust: Vec<(String, u32)> = vec![$((stringify!($f).to_string(), std::mem::offset_of!($t, $f) as u32)),*];
        assert_eq!(fields, rust, "fields of {}", $wgsl);
    }};
}

#[test]
fn repr_c_structs_match_their_wgsl_twins() {
    use fmc::run::gpu::layout::{Dispatch, RolloutAcc};
    let (m, _) = module(&fmc::run::gpu::step_source(fmc::run::gpu::KernelLayout::Rollout));
    check_layout!(&m, "UavState", UavState<f32>, [pos, vel]);
    check_layout!(&m, "EdgeParams", EdgeParams<f32>, [weight, k, rel_offset]);
    check_layout!(&m, "Obstacle", Obstacle<f32>, [center, radius, vel]);
    check_layout!(&m, "Terms", Terms<f32>, [vt, p, af]);
    check_layout!(
        &m,
        "UavAcc",
        UavAcc<f32>,
        [min_separation, effort, max_speed_deviation]
    );
    check_layout!(
        &m,
        "Params",
        Params<f32>,
        [
            dt,
            d_min,
            r1,
            r2,
            d_max,
            b_over_c,
            c,
            od_min,
            od_max,
            ob_over_c,
            oc,
            gamma,
            tau,
            v_sat,
            v_min,
            v_max,
            theta_max,
            a_t_max,
            a_n_max,
            collision_distance,
            link_pos_sigma,
            link_vel_sigma
        ]
    );
    check_layout!(
        &m,
        "Dispatch",
        Dispatch,
        [
            n,
            m,
            rollouts,
            step0,
            steps,
            switches,
            final_from_step,
            settle_from_step,
            traced,
            trace_every,
            trace_slot0,
            rollout0,
            link_key0,
            link_key1,
            loss_threshold,
            collision_sq,
            d_min_sq,
            r1_sq,
            sweep_dir,
            sweep_norm
        ]
    );
    check_layout!(
        &m,
        "WorldParams",
        fmc::run::gpu::layout::WorldParams,
        [
            flags,
            delay,
            jitter,
            hist_len,
            edges,
            env_stride,
            mem_stride,
            held_base,
            vehicle_base,
            own_pos_sigma,
            own_vel_sigma,
            g,
            bank_max,
            roll_rate_max,
            tau_roll,
            tau_heading,
            gust_u,
            gust_vw,
            gust_mix,
            gust_axes
        ]
    );
    check_layout!(
        &m,
        "RolloutAcc",
        RolloutAcc,
        [
            min_separation,
            min_clearance,
            fe_sq_sum,
            fe_final_sum,
            fe_max,
            fe_last,
            collisions,
            safety_violations,
            obstacle_hits,
            obstacle_violations,
            last_close_step,
            last_step,
            fe_samples,
            fe_final_samples,
            status,
            completed
        ]
    );
}

/// Fails the test, saying what to do, when no GPU adapter can be used. The GPU tests are
/// `#[ignore]`d, so a plain `cargo test` counts them as ignored (never as passed); the README's
/// test command (and CI) runs them with `--include-ignored` after installing lavapipe, and then
/// a missing adapter is a failure.
pub(crate) fn require_gpu(test: &str) {
    if let Err(e) = open_device(true) {
        panic!(
            "{test}: no GPU adapter ({e}). Install lavapipe (scripts/install-test-deps, or apt-get install \
             mesa-vulkan-drivers libvulkan1), or run the tests without --include-ignored to leave the GPU tests out \
             (they are then counted as ignored)"
        );
    }
}

/// Both kernel layouts: one invocation per rollout, one workgroup per rollout.
const LAYOUTS: [KernelLayout; 2] = KernelLayout::ALL;

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn threefry_in_wgsl_matches_known_answers_and_the_cpu_stream() {
    require_gpu("threefry_in_wgsl");
    let (device, queue, _) = open_device(true).unwrap();
    let kat = [
        ([0u32, 0], [0u32, 0], [0x6b200159u32, 0x99ba4efe]),
        (
            [u32::MAX, u32::MAX],
            [u32::MAX, u32::MAX],
            [0x1cb996fc, 0xbb002be7],
        ),
        (
            [0x243f6a88, 0x85a308d3],
            [0x13198a2e, 0x03707344],
            [0xc4923a9c, 0x483df7a0],
        ),
    ];
    let mut inputs: Vec<[u32; 4]> = kat.iter().map(|(c, k, _)| [c[0], c[1], k[0], k[1]]).collect();
    let key = fmc::model::rng::stream_key(42, 3, fmc::model::rng::Stream::Initial);
    for r in 0..1000u32 {
        inputs.push([r, fmc::model::rng::initial_word(r % 7, r % 2), key[0], key[1]]);
    }
    let out = threefry_on_device(&device, &queue, &inputs).unwrap();
    for (i, (_, _, want)) in kat.iter().enumerate() {
        assert_eq!(out[i], *want, "KAT vector {i}");
    }
    for (i, q) in inputs.iter().enumerate() {
        assert_eq!(
            out[i],
            fmc::model::rng::threefry2x32_20([q[0], q[1]], [q[2], q[3]]),
            "stream word {i}"
        );
    }
}

/// Distance in f32 units in the last place.
fn ulps(a: f32, b: f32) -> f64 {
    if a == b {
        return 0.0;
    }
    let key = |x: f32| {
        let i = x.to_bits() as i32;
        if i < 0 {
            i64::from(i32::MIN) - i64::from(i)
        } else {
            i64::from(i)
        }
    };
    (key(a) - key(b)).unsigned_abs() as f64
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn gpu_exponential_and_normals_hold_their_bounds_without_the_adapters_exp_and_log() {
    require_gpu("gpu_numerics");
    let (device, queue, _) = open_device(true).unwrap();
    // Exponents where g needs them: down to −104 (e^x underflows to 0 below), and densely near
    // 0 where e^x − 1 must stay relative-accurate (Kahan's (u − 1)·x / log u needed log there).
    let mut xs: Vec<f32> = vec![
        0.0,
        -0.0,
        -1e-30,
        -1e-10,
        -1e-7,
        -1e-4,
        -0.01,
        -0.3465,
        -std::f32::consts::LN_2,
        -1.0,
        -20.0,
        -87.0,
        -103.0,
        -104.0,
        -200.0,
    ];
    for k in 0..4000 {
        xs.push(-12.0 * (k as f32 / 4000.0).powi(3));
    }
    // Word pairs: the ends of both uniforms (u1 = 1 and u1 = 2^-24; the angle at −π and near π)
    // and a stream of the run's own words.
    let mut words: Vec<[u32; 2]> = vec![
        [0, 0],
        [u32::MAX, 0],
        [0, u32::MAX],
        [u32::MAX, u32::MAX],
        [0x8000_0000, 0x8000_0000],
    ];
    let key = fmc::model::rng::stream_key(7, 0, fmc::model::rng::Stream::Initial);
    while words.len() < xs.len() {
        let r = words.len() as u32;
        let w = fmc::model::rng::threefry2x32_20([r, fmc::model::rng::initial_word(r % 5, r % 16)], key);
        words.push(w);
    }
    words.truncate(xs.len());
    let out = numerics_on_device(&device, &queue, &xs, &words).unwrap();
    // The polynomial is within 1 ULP of the correctly rounded values on the CPU (lanes/wide.rs);
    // an adapter may contract a·b + c into one FMA (NVIDIA does), which moves each of its roundings
    // by at most half an ULP: 2 ULP in all, for e^x and for e^x − 1 alike.
    let (mut worst_e, mut worst_m) = (0.0f64, 0.0f64);
    for (x, o) in xs.iter().zip(&out) {
        let (e, m) = (f64::from(*x).exp() as f32, f64::from(*x).exp_m1() as f32);
        worst_e = worst_e.max(ulps(o[0], e));
        worst_m = worst_m.max(ulps(o[1], m));
        assert!(ulps(o[0], e) <= 2.0, "e^{x}: {} against {e}", o[0]);
        assert!(ulps(o[1], m) <= 2.0, "e^{x} − 1: {} against {m}", o[1]);
    }
    // Normals: WGSL bounds sin and cos on [−π, π] to an absolute 2^-11 and log to 3 ULP (an
    // absolute 2^-21 near 1), so z = r·(cos, sin) may be off by r·2^-11 plus what the log moves
    // r by (|Δr| ≤ 2^-21 / r): we allow r·2^-11 + 2^-20 + 4 ULP of |z|.
    let mut worst_z = 0.0f64;
    for (w, o) in words.iter().zip(&out) {
        let want = fmc::model::rng::normal_pair(*w);
        let r = want[0].hypot(want[1]);
        for k in 0..2 {
            let got = f64::from(o[2 + k]);
            assert!(got.is_finite(), "normal of {w:?} is {got}");
            let err = (got - want[k]).abs();
            worst_z = worst_z.max(err);
            let bound = r * 2f64.powi(-11) + 2f64.powi(-20) + 4.0 * want[k].abs() * f64::from(f32::EPSILON);
            assert!(err <= bound, "normal {k} of {w:?}: {got} against {}", want[k]);
        }
    }
    println!(
        "adapter: e^x within {worst_e} ULP, e^x − 1 within {worst_m} ULP over {} exponents; normals within {worst_z:.2e} of the f64 ones",
        xs.len()
    );
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn one_gpu_step_matches_the_cpu_step_on_random_states() {
    require_gpu("one_gpu_step");
    // Tolerance, per component after one step: positions are ~1e3 m (f32 spacing 6.1e-5 m), and
    // the GPU's exp, atan2, sin, cos differ from Rust's by a few ULP (WGSL allows 3 + 2|x| ULP
    // for exp), which moves the commanded velocity by ~1e-5 relative; through a = Δv/τ and dt that
    // is far below 1e-4 m/s. We allow 2e-4 m and 2e-4 m/s against the f32 CPU step, and 1e-3
    // against the f64 reference (f32 rounding of the inputs themselves adds ~1e-4).
    for obstacles in [
        "",
        "[[obstacles]]\ncenter_m = [1060.0, 1060.0, 997.0]\nradius_m = 10.0\nvelocity_mps = [-5.0, 0.0, 0.0]\n[obstacle_field]\nb = 1000.0\nc = 100.0\n",
    ] {
        let p = plan(&format!(
            "name = \"t\"\n[run]\nduration_s = 0.02\n[formation]\npreset = \"paper\"\n{obstacles}"
        ));
        let init = probe_states(&p, 256);
        let mut ctx = GpuContext::new(true).unwrap();
        for layout in LAYOUTS {
            ctx.layout = Some(layout);
            let gpu = ctx.run_from_states(&p, &init).unwrap();
            let c = check_one_step(&p, &init, &gpu);
            assert_eq!(c.components, 256 * p.n * 6);
            assert!(c.beyond.is_empty(), "{layout:?}: {:#?}", c.beyond);
            // Random states almost never sit within 1 mm of a boundary; a handful at most.
            assert!(
                c.flips <= 6,
                "{layout:?}: {} branch flips on random states",
                c.flips
            );
            assert!(
                c.max_vs_f32 > 0.0,
                "{layout:?}: the comparison saw no arithmetic difference at all"
            );
        }
    }
}

/// One GPU step from each hand-made state against the CPU twins (tolerances of `fmc::analysis::verify`),
/// in both kernel layouts; the check of the last.
fn step_cases(p: &fmc::model::plan::Plan, cases: &[Vec<UavState<f32>>]) -> fmc::analysis::verify::StepCheck {
    let init: Vec<UavState<f32>> = cases.concat();
    let mut ctx = GpuContext::new(true).unwrap();
    let mut last = None;
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        let gpu = ctx.run_from_states(p, &init).unwrap();
        let c = check_one_step(p, &init, &gpu);
        assert_eq!(c.components, cases.len() * p.n * 6);
        assert!(c.beyond.is_empty(), "{layout:?}: {:#?}", c.beyond);
        if let Some(prev) = &last {
            let prev: &fmc::analysis::verify::StepCheck = prev;
            assert_eq!(
                prev.flips, c.flips,
                "{layout:?}: branch flips differ between layouts"
            );
        }
        last = Some(c);
    }
    last.expect("two layouts")
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn one_gpu_step_matches_the_cpu_step_on_hand_made_edge_cases() {
    require_gpu("edge_cases");
    let base = "name = \"t\"\n[run]\nduration_s = 0.02\n";
    let paper = format!("{base}[formation]\npreset = \"paper\"\n");
    for set in ["repulsive", "domain"] {
        let p = plan(&format!("{paper}[nsb]\nactive_set = \"{set}\"\n"));
        let a = &p.config.iapf;
        let v0 = p.initial_velocity.map(|x| x as f32);
        let start: Vec<UavState<f32>> = p
            .positions
            .iter()
            .map(|x| UavState {
                pos: x.map(|c| c as f32),
                vel: v0,
            })
            .collect();
        // Receiver i and sender j of the first edge; j placed at distance d from i along w.
        let (i, j) = (p.edges[0].to, p.edges[0].from);
        let w = [0.6f32, 0.64, 0.48]; // unit length
        let at = |d: f64| {
            let mut s = start.clone();
            s[j].pos = std::array::from_fn(|c| s[i].pos[c] - d as f32 * w[c]);
            s
        };
        // Off every boundary by ≥ 1 cm: no branch may flip.
        let off: Vec<_> = [
            0.5 * a.d_min_m,
            a.d_min_m - 0.01,
            a.d_min_m + 0.01,
            a.r1_m - 0.01,
            a.r1_m + 0.01,
            a.r2_m - 0.01,
            a.r2_m + 0.01,
            a.d_max_m - 0.01,
            a.d_max_m + 0.01,
            0.0, // coincident UAVs: the fixed ±z direction
        ]
        .into_iter()
        .map(at)
        .collect();
        let c = step_cases(&p, &off);
        assert_eq!(c.flips, 0, "{set}: flips off the boundaries");
        // On the boundaries (d_min, r1, r2, d_max, and 1e-4 m from them): either side is right.
        let on: Vec<_> = [a.d_min_m, a.r1_m, a.r2_m, a.d_max_m]
            .into_iter()
            .flat_map(|b| [b, b + 1e-4, b - 1e-4])
            .map(at)
            .collect();
        step_cases(&p, &on);
        // Speeds at, inside and outside the band, and pitched beyond the limit.
        let u = &p.config.uav;
        let mut speeds = Vec::new();
        for v in [u.v_min_mps - 0.5, u.v_min_mps, u.v_max_mps, u.v_max_mps + 0.5] {
            for pitch in [0.0, u.theta_max_deg, u.theta_max_deg + 5.0] {
                let th = (pitch as f32).to_radians();
                let mut s = start.clone();
                for x in &mut s {
                    x.vel = [v as f32 * th.cos(), 0.0, v as f32 * th.sin()];
                }
                speeds.push(s);
            }
        }
        assert_eq!(
            step_cases(&p, &speeds).flips,
            0,
            "{set}: flips at the speed limits"
        );
    }

    // ‖P‖ ≈ 0: UAV 1 between two active neighbours exactly opposite (P = 0, identity projector),
    // and one active neighbour of weight 1e-5 (‖P‖² = 1e-10 > NSB_EPS: a well-defined projection).
    for weight in ["1.0", "1e-5"] {
        let p = plan(&format!(
            "{base}[formation]\noffsets_m = [[0.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, -10.0, 0.0]]\nreference_m = [1000.0, 1000.0, 1000.0]\nallow_disconnected = true\nedges = [{{ from = 2, to = 1, weight = {weight} }}, {{ from = 3, to = 1, weight = 1.0 }}]\n"
        ));
        let v = [27.6f32, 0.0, 0.0];
        let mut s = vec![
            UavState {
                pos: [1000.0, 1000.0, 1000.0],
                vel: v,
            },
            UavState {
                pos: [1000.0, 1003.0, 1000.0],
                vel: v,
            },
            UavState {
                pos: [1000.0, 997.0, 1000.0],
                vel: v,
            },
        ];
        if weight != "1.0" {
            s[2].pos = [1000.0, 980.0, 1000.0]; // beyond d_max: only the light neighbour is active
        }
        assert_eq!(step_cases(&p, &[s]).flips, 0);
    }

    // Obstacles: UAV 1 at surface distance d_o of a sphere (at rest, closing or opening at 20 m/s).
    let p0 = plan(&paper);
    let me = p0.positions[0];
    let w = [0.0, 0.6, 0.8];
    let of = &plan(&format!("{paper}[obstacle_field]\nb = 1000.0\nc = 100.0\n"))
        .config
        .obstacle_field;
    let (od_min, od_max) = (of.d_min_m, of.d_max_m);
    let (r, mut off, mut on) = (10.0, Vec::new(), Vec::new());
    for (d_o, speed, boundary) in [
        (-1.0, 0.0, false),
        (od_min - 0.01, 0.0, false),
        (od_min, 0.0, true),
        (od_min + 0.01, 0.0, false),
        (50.0, -20.0, false),
        (50.0, 20.0, false),
        (50.0, 0.0, false),
        (od_max - 1.0, 20.0, false),
        (od_max, 0.0, true),
        (od_max + 1.0, 0.0, false),
    ] {
        let c: Vec<f64> = (0..3).map(|k| me[k] + (r + d_o) * w[k]).collect();
        let v: Vec<f64> = (0..3).map(|k| -speed * w[k]).collect();
        let p = plan(&format!(
            // States inside and on the sphere on purpose: the start condition is lifted.
            "{paper}[randomize]\nmin_initial_obstacle_clearance_m = -1000.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n[[obstacles]]\ncenter_m = [{}, {}, {}]\nradius_m = {r}\nvelocity_mps = [{}, {}, {}]\n",
            c[0], c[1], c[2], v[0], v[1], v[2]
        ));
        let s: Vec<UavState<f32>> = p
            .positions
            .iter()
            .map(|x| UavState {
                pos: x.map(|c| c as f32),
                vel: p.initial_velocity.map(|x| x as f32),
            })
            .collect();
        if boundary {
            on.push((p, s))
        } else {
            off.push((p, s))
        }
    }
    for (p, s) in &off {
        assert_eq!(
            step_cases(p, std::slice::from_ref(s)).flips,
            0,
            "obstacle case off the boundaries"
        );
    }
    for (p, s) in &on {
        step_cases(p, std::slice::from_ref(s));
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn short_horizon_metrics_match_the_cpu_f32_path() {
    require_gpu("short_horizon");
    // 3 s of the paper scenario, 64 jittered rollouts. Trajectories agree to millimetres over this
    // horizon (the f32/f64 test bounds them at 0.03 m over 5 s), so the separations and errors
    // agree to 5 mm and event counts and recovery times (sampled every 0.02 s) agree exactly
    // except when a distance sits within that margin of a threshold, which we allow for one
    // rollout in 64.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 3.0\nrollouts = 64\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.1\n",
    );
    let mut ctx = GpuContext::new(true).unwrap();
    let c = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..64);
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        let g = ctx.run_batch(&p, 0, 0..64).unwrap();
        let mut mismatched = 0;
        for (g, c) in g.iter().zip(&c) {
            let (g, c) = (&g.rollout, &c.rollout);
            assert_eq!(g.backend, fmc::data::records::Backend::Gpu);
            assert!(
                (g.min_separation_m - c.min_separation_m).abs() < 5e-3,
                "{layout:?}\n{g:?}\n{c:?}"
            );
            assert!(
                (g.formation_error_rms_m - c.formation_error_rms_m).abs() < 5e-3,
                "{layout:?}\n{g:?}\n{c:?}"
            );
            if g.collisions != c.collisions
                || g.safety_violations != c.safety_violations
                || g.recovery_time_s != c.recovery_time_s
            {
                mismatched += 1;
            }
        }
        assert!(
            mismatched <= 1,
            "{layout:?}: {mismatched} rollouts differ in events or recovery time"
        );
    }
}

#[test]
fn a_failing_gpu_falls_back_to_the_cpu_with_a_warning() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = tmp.path().join("p.toml");
    std::fs::write(
        &file,
        "name = \"t\"\n[run]\nduration_s = 2.0\nrollouts = 3\n[formation]\npreset = \"paper\"\n",
    )
    .unwrap();
    let out = tmp.path().join("o");
    let o = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args([
            "run",
            file.to_str().unwrap(),
            "--backend",
            "gpu",
            "--out",
            out.to_str().unwrap(),
        ])
        .env(fmc::run::gpu::runner::FAIL_ENV, "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("warning: --backend gpu") && err.contains("running on the CPU"),
        "{err}"
    );
    let m: serde_json::Value =
        serde_json::from_reader(std::fs::File::open(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["backend"], "cpu");
    assert_eq!(m["status"], "complete");
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn gpu_traces_match_the_cpu_traces_across_dispatches() {
    require_gpu("gpu_traces");
    // 3 traced rollouts of 5, a sample every 7 steps, and dispatches of 13 steps: samples fall
    // at every offset within a dispatch and some dispatches hold none or two. Times, UAVs and
    // rollouts must match exactly; states within the short-horizon tolerance (4 s).
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 4.0\nrollouts = 5\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.1\ninitial_speed_sigma_mps = 0.5\ninitial_heading_sigma_deg = 2.0\n[output]\ntrace_rollouts = 3\ntrace_every_steps = 7\n",
    );
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.agent_steps_per_dispatch = 13 * 5 * 5;
    ctx.grow_dispatches = false;
    let c = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..5);
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        let g = ctx.run_batch(&p, 0, 0..5).unwrap();
        for (r, (g, c)) in g.iter().zip(&c).enumerate() {
            assert_eq!(g.trace.is_some(), r < 3);
            let (Some(gt), Some(ct)) = (&g.trace, &c.trace) else {
                continue;
            };
            // t = 0 and every 7th of 200 steps: 1 + 28 samples × 5 UAVs.
            assert_eq!(gt.t.len(), 29 * 5);
            assert_eq!((&gt.t, &gt.uav, &gt.rollout), (&ct.t, &ct.uav, &ct.rollout));
            // The random draws (position, speed and heading jitter) are the same bit for bit: the
            // t = 0 samples are identical, and the speeds really vary between UAVs.
            for k in 0..3 {
                assert_eq!(gt.pos[k][..5], ct.pos[k][..5], "rollout {r}: initial positions");
                assert_eq!(gt.vel[k][..5], ct.vel[k][..5], "rollout {r}: initial velocities");
            }
            assert!(gt.speed[0] != gt.speed[1] && gt.heading_deg[0] != gt.heading_deg[1]);
            for k in 0..3 {
                for (a, b) in gt.pos[k]
                    .iter()
                    .zip(&ct.pos[k])
                    .chain(gt.vel[k].iter().zip(&ct.vel[k]))
                {
                    assert!((a - b).abs() < 0.03, "rollout {r}: {a} vs {b}");
                }
            }
            for (a, b) in gt.formation_error_m.iter().zip(&ct.formation_error_m) {
                assert!((a - b).abs() < 0.03, "rollout {r}: formation error {a} vs {b}");
            }
        }
    }
}

/// Writes `toml` to a temporary run file and runs `fmc verify` on it with `args`: the file (in
/// its folder, kept alive) and the output.
fn verify_run(
    toml: &str,
    args: &[&str],
) -> (crate::tempdir::TempDir, std::path::PathBuf, std::process::Output) {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = tmp.path().join("v.toml");
    std::fs::write(&file, toml).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .arg("verify")
        .arg(&file)
        .args(args)
        .output()
        .unwrap();
    eprintln!("{}", String::from_utf8_lossy(&o.stdout));
    (tmp, file, o)
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn fmc_verify_finds_1000_rollouts_statistically_alike_on_both_backends() {
    require_gpu("fmc_verify");
    // 1000 jittered rollouts of 60 s (3000 steps, 20× the short horizon, long enough for f32
    // trajectories to part in detail) on each backend; the statistics of `fmc verify` must agree.
    let (_tmp, file, o) = verify_run(
        "name = \"v\"\n[run]\nduration_s = 60.0\nrollouts = 1000\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.5\n",
        &[],
    );
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for want in [
        "1. one step from 320 states",
        "2. short horizon, 64 rollouts × 150 steps (3 s): largest final",
        "3. statistics, 1000 rollouts × 3000 steps",
        "P(safety violation)",
        "min separation m         p50",
        "formation error final m  KS D",
        "verdict: the GPU and CPU paths agree",
    ] {
        assert!(text.contains(want), "missing {want:?}");
    }
    assert!(!text.contains("DISAGREE"));
    for line in text
        .lines()
        .filter(|l| l.contains("min separation m") || l.contains("P("))
    {
        assert!(line.contains(" agree ("), "{line}");
    }
    // Without a GPU, verify cannot compare: exit 2 and a message that says what to install.
    let o = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args(["verify", file.to_str().unwrap()])
        .env(fmc::run::gpu::runner::FAIL_ENV, "1")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("mesa-vulkan-drivers"));
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn fmc_verify_finds_the_workgroup_kernel_statistically_alike_on_a_20_uav_wedge() {
    require_gpu("fmc_verify_workgroup");
    // The workgroup kernel is what a hardware GPU runs from 17 UAVs on; lavapipe runs it ~5×
    // slower than the rollout kernel, so this is a smaller sample than the paper test above:
    // 300 jittered rollouts of a 20-UAV wedge, 10 s (500 steps), checked the same way.
    let (_tmp, file, o) = verify_run(
        "name = \"w\"\n[run]\nduration_s = 10.0\nrollouts = 300\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\ninitial_speed_mps = 35.0\nshape = { kind = \"wedge\", count = 20 }\ntopology = { kind = \"ring\" }\n[iapf]\nk = \"auto\"\n[randomize]\ninitial_position_sigma_m = 0.5\n",
        &["--gpu-kernel", "workgroup"],
    );
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for want in [
        "workgroup kernel",
        "3. statistics, 300 rollouts × 500 steps",
        "verdict: the GPU and CPU paths agree",
    ] {
        assert!(text.contains(want), "missing {want:?}");
    }
    assert!(!text.contains("DISAGREE"));
    // `all` is for `fmc bench`: a clear error naming the flag, exit 2.
    let o = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args(["verify", file.to_str().unwrap(), "--gpu-kernel", "all"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--gpu-kernel"));
}

#[test]
fn the_statistical_comparison_can_tell_different_samples_apart() {
    // The checks of `fmc verify` must be able to fail: shift min separation by 25 cm in one set (its p50 interval is ±5 cm here),
    // and raise the collision rate from 0 to 10%, on otherwise equal samples.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 2.0\nrollouts = 400\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.5\n",
    );
    let a: Vec<_> = cpu::run_batch(&p, fmc::model::step::Precision::F64, 0, 0..400)
        .into_iter()
        .map(|r| r.rollout)
        .collect();
    let (same, ok) = fmc::analysis::verify::compare_statistics(&a, &a, false);
    assert!(ok, "{same}");
    let mut b = a.clone();
    for r in &mut b {
        r.min_separation_m += 0.25;
    }
    let (t, ok) = fmc::analysis::verify::compare_statistics(&a, &b, false);
    assert!(!ok && t.contains("DISAGREE"), "{t}");
    let mut b = a.clone();
    for r in b.iter_mut().step_by(10) {
        r.collisions = 1;
    }
    let (t, ok) = fmc::analysis::verify::compare_statistics(&a, &b, false);
    assert!(!ok, "{t}");
}

/// Link loss, measurement noise and randomized obstacles (every draw of issue 4), for the GPU tests.
const RANDOMIZED: &str = "[randomize]\ninitial_position_sigma_m = 0.2\nneighbour_position_sigma_m = 0.3\nneighbour_velocity_sigma_mps = 0.2\nlink_loss_probability = 0.2\nobstacle_center_sigma_m = 3.0\nobstacle_velocity_sigma_mps = 2.0\n[randomize.random_obstacles]\ncount = 3\nradius_min_m = 3.0\nradius_max_m = 6.0\nalong_min_m = 20.0\nalong_max_m = 80.0\ncorridor_radius_m = 10.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n";

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn randomized_links_and_obstacles_match_the_cpu_on_one_step_and_a_short_horizon() {
    require_gpu("randomized");
    let p = plan(&format!(
        "name = \"t\"\n[run]\nduration_s = 0.02\nrollouts = 64\n[formation]\npreset = \"paper-obstacles\"\n{RANDOMIZED}"
    ));
    assert!(p.rollout_env::<f32>(0, 0).link.active);
    // One step from probe states: the same loss decisions and noise words on both sides (a
    // different loss decision would move a velocity by far more than the tolerance).
    let init = probe_states(&p, 256);
    let mut ctx = GpuContext::new(true).unwrap();
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        let gpu = ctx.run_from_states(&p, &init).unwrap();
        let c = check_one_step(&p, &init, &gpu);
        assert!(c.beyond.is_empty(), "{layout:?}: {:#?}", c.beyond);
        assert!(c.flips <= 6);
    }
    // 3 s, 64 rollouts: min separation and obstacle clearance within 5 mm, as without draws.
    let p = plan(&format!(
        "name = \"t\"\n[run]\nduration_s = 3.0\nrollouts = 64\n[formation]\npreset = \"paper-obstacles\"\n{RANDOMIZED}"
    ));
    let c = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..64);
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        let g = ctx.run_batch(&p, 0, 0..64).unwrap();
        let mut clearances = Vec::new();
        for (g, c) in g.iter().zip(&c) {
            let (g, c) = (&g.rollout, &c.rollout);
            assert_eq!(
                (g.status, c.status),
                (fmc::data::records::Status::Ok, fmc::data::records::Status::Ok)
            );
            assert!(
                (g.min_separation_m - c.min_separation_m).abs() < 5e-3,
                "{g:?}\n{c:?}"
            );
            let (gc, cc) = (
                g.min_obstacle_clearance_m.unwrap(),
                c.min_obstacle_clearance_m.unwrap(),
            );
            assert!((gc - cc).abs() < 5e-3, "clearance {gc} vs {cc}");
            clearances.push(cc);
        }
        // The random spheres lie ahead within reach: clearances differ between rollouts.
        clearances.sort_by(f64::total_cmp);
        assert!(clearances[63] - clearances[0] > 1.0, "{clearances:?}");
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn growing_dispatches_change_no_result() {
    require_gpu("growing_dispatches");
    // A first dispatch of one step that grows (8× at most each time, towards 0.1 s, within the
    // software loop budget) gives the rollouts one-step dispatches give, in far fewer dispatches.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 6.0\nrollouts = 3\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = 0.2\n[output]\ntrace_rollouts = 2\ntrace_every_steps = 4\n",
    );
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.agent_steps_per_dispatch = 1;
    let count = |c: &GpuContext| c.dispatches.load(std::sync::atomic::Ordering::Relaxed);
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        ctx.grow_dispatches = false;
        let d0 = count(&ctx);
        let fixed = ctx.run_batch(&p, 0, 0..3).unwrap();
        assert_eq!(count(&ctx) - d0, 300);
        ctx.grow_dispatches = true;
        let d0 = count(&ctx);
        let grown = ctx.run_batch(&p, 0, 0..3).unwrap();
        let used = count(&ctx) - d0;
        assert!(used < 30, "{layout:?}: {used} dispatches");
        for (a, b) in fixed.iter().zip(&grown) {
            assert_eq!(
                format!("{:?}", a.rollout),
                format!("{:?}", b.rollout),
                "{layout:?}"
            );
            assert_eq!(format!("{:?}", a.uavs), format!("{:?}", b.uavs), "{layout:?}");
            assert_eq!(format!("{:?}", a.trace), format!("{:?}", b.trace), "{layout:?}");
        }
        assert!(grown[1].trace.is_some() && grown[2].trace.is_none());
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn the_host_reads_the_same_few_bytes_after_every_dispatch_whatever_the_batch() {
    require_gpu("bytes_per_dispatch");
    // Without traces, a dispatch costs the host one 8-byte read of the progress count, for 16
    // rollouts as for 1024; the accumulators (and final states) come back once, after the last.
    let p = plan("name = \"t\"\n[run]\nduration_s = 1.0\n[formation]\npreset = \"paper\"\n");
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.grow_dispatches = false;
    ctx.agent_steps_per_dispatch = 1;
    let load = |a: &std::sync::atomic::AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        for rollouts in [16u32, 1024] {
            let (d0, b0) = (load(&ctx.dispatches), load(&ctx.bytes_read));
            let out = ctx.run_batch(&p, 0, 0..rollouts).unwrap();
            assert_eq!(out.len(), rollouts as usize);
            let dispatches = load(&ctx.dispatches) - d0;
            assert_eq!(dispatches, p.steps, "{layout:?}: one step a dispatch");
            let once = u64::from(rollouts)
                * (std::mem::size_of::<fmc::run::gpu::layout::RolloutAcc>()
                    + p.n * std::mem::size_of::<UavAcc<f32>>()) as u64;
            let per_dispatch = (load(&ctx.bytes_read) - b0 - once) as f64 / dispatches as f64;
            // The progress count, and the two timestamps where the adapter has them.
            let want = if ctx.timestamps.is_some() { 24.0 } else { 8.0 };
            assert_eq!(
                per_dispatch, want,
                "{layout:?}, {rollouts} rollouts: bytes read per dispatch"
            );
        }
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn a_two_dimensional_grid_of_workgroups_gives_the_rollouts_of_a_row() {
    require_gpu("two_d_grid");
    // With 3 workgroups allowed a dimension, 300 rollouts take a 3 × 2 grid on the per-rollout
    // kernel (5 workgroups of 64) and 3 × 100 on the per-UAV one: the same rollouts, bit for bit,
    // as one row (the limit is 65,535 on real adapters: past 4,194,240 rollouts for the first).
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 0.4\nrollouts = 300\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.3\n",
    );
    let mut ctx = GpuContext::new(true).unwrap();
    let limit = ctx.workgroups_per_dimension;
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        ctx.workgroups_per_dimension = limit;
        let row = ctx.run_batch(&p, 0, 0..300).unwrap();
        ctx.workgroups_per_dimension = 3;
        let grid = ctx.run_batch(&p, 0, 0..300).unwrap();
        assert_eq!(row.len(), 300);
        assert_same_rows(&row, &grid, &format!("{layout:?}"));
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn kernels_specialized_to_the_formation_give_the_generic_kernels_bits() {
    require_gpu("specialized");
    // The UAV and obstacle counts and whether there is a world, as override constants, change no
    // arithmetic: the same rollouts, bit for bit, as the kernel that reads them from `dispatch`,
    // in both layouts, with and without obstacles and the world, on the private and the storage
    // paths.
    let mut ctx = GpuContext::new(true).unwrap();
    let jitter = "[randomize]\ninitial_position_sigma_m = 0.3\n";
    let world = WORLDS[5].1.replace("[randomize]\n", jitter);
    for (preset, layout, extra) in [
        ("paper", KernelLayout::Rollout, jitter),
        ("paper-obstacles", KernelLayout::Rollout, jitter),
        ("paper-obstacles", KernelLayout::Workgroup, jitter),
        ("paper", KernelLayout::Rollout, world.as_str()),
        ("paper", KernelLayout::Workgroup, world.as_str()),
    ] {
        let p = plan(&format!(
            "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 8\n[formation]\npreset = \"{preset}\"\n{extra}"
        ));
        ctx.layout = Some(layout);
        ctx.specialize = false;
        let generic = ctx.run_batch(&p, 0, 0..8).unwrap();
        ctx.specialize = true;
        let special = ctx.run_batch(&p, 0, 0..8).unwrap();
        assert_same_rows(&generic, &special, &format!("{preset} {layout:?}"));
    }
    // The per-rollout kernels of the five-UAV cases had the edge list compiled in; the per-UAV
    // ones read it from the binding.
    assert_eq!(ctx.kernels_with_graph_constants(), 3);
    let p = wedge(20, 0.4, 4);
    ctx.layout = Some(KernelLayout::Rollout);
    ctx.specialize = false;
    let generic = ctx.run_batch(&p, 0, 0..4).unwrap();
    ctx.specialize = true;
    let special = ctx.run_batch(&p, 0, 0..4).unwrap();
    for (a, b) in generic.iter().zip(&special) {
        assert_eq!(
            format!("{:?}", a.rollout),
            format!("{:?}", b.rollout),
            "20-UAV wedge"
        );
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn kernels_without_bounds_checks_give_the_checked_kernels_bits() {
    require_gpu("unchecked");
    // The step kernels without naga's clamps (the default; FMC_GPU_CHECKED keeps them): on every
    // path (private, workgroup memory, storage; obstacles, link draws, traces across dispatches,
    // the world with its history, held messages, gusts and bank angles) the same rows, bit for
    // bit, as with them.
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.agent_steps_per_dispatch = 5 * 8 * 7;
    for (text, layout) in [
        (
            "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 8\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = 0.3\nneighbour_position_sigma_m = 0.2\nlink_loss_probability = 0.1\n[output]\ntrace_rollouts = 2\ntrace_every_steps = 3\n".to_string(),
            KernelLayout::Rollout,
        ),
        (
            "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 8\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = 0.3\n[output]\ntrace_rollouts = 2\ntrace_every_steps = 3\n".to_string(),
            KernelLayout::Workgroup,
        ),
    ]
    .into_iter()
    .chain([1, 5].into_iter().flat_map(|w| {
        // Per-edge delays with jitter and held messages; bank-to-turn in wind with a delay.
        let world = WORLDS[w].1.replace("[randomize]\n", "[randomize]\ninitial_position_sigma_m = 0.3\n");
        let text = format!("name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 8\n[formation]\npreset = \"paper\"\n{world}");
        [(text.clone(), KernelLayout::Rollout), (text, KernelLayout::Workgroup)]
    })) {
        let p = plan(&text);
        ctx.layout = Some(layout);
        ctx.bounds_checks = true;
        let checked = ctx.run_batch(&p, 0, 0..8).unwrap();
        ctx.bounds_checks = false;
        let unchecked = ctx.run_batch(&p, 0, 0..8).unwrap();
        for (a, b) in checked.iter().zip(&unchecked) {
            assert_eq!(format!("{a:?}"), format!("{b:?}"), "{layout:?}");
        }
    }
    for (n, layout) in [(20, KernelLayout::Rollout), (260, KernelLayout::Workgroup)] {
        let p = wedge(n, 0.2, 2);
        ctx.layout = Some(layout);
        ctx.bounds_checks = true;
        let checked = ctx.run_batch(&p, 0, 0..2).unwrap();
        ctx.bounds_checks = false;
        let unchecked = ctx.run_batch(&p, 0, 0..2).unwrap();
        for (a, b) in checked.iter().zip(&unchecked) {
            assert_eq!(format!("{a:?}"), format!("{b:?}"), "{n} UAVs {layout:?}");
        }
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn long_dispatches_take_every_step_and_a_cut_short_invocation_is_an_error() {
    require_gpu("long_dispatches");
    // 500 steps in one dispatch (the default size), with and without obstacles and per-step
    // draws: every rollout takes every step, as on the CPU. (llvmpipe ends an invocation after
    // about 65535 loop iterations; before the runner kept software dispatches short, these
    // rollouts silently stopped after 345, 312 and 81 steps.)
    let mut ctx = GpuContext::new(true).unwrap();
    for (preset, extra) in [
        ("paper", ""),
        ("paper-obstacles", ""),
        (
            "paper-obstacles",
            "[randomize]\nneighbour_position_sigma_m = 0.3\nlink_loss_probability = 0.1\n",
        ),
    ] {
        let p = plan(&format!(
            "name = \"t\"\n[run]\nduration_s = 10.0\nrollouts = 2\n[formation]\npreset = \"{preset}\"\n{extra}"
        ));
        let c = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..2);
        for layout in LAYOUTS {
            ctx.layout = Some(layout);
            let g = ctx.run_batch(&p, 0, 0..2).unwrap();
            for (g, c) in g.iter().zip(&c) {
                assert_eq!(
                    (g.rollout.status, g.rollout.steps_completed),
                    (c.rollout.status, 500),
                    "{layout:?} {preset} {extra}"
                );
                assert!((g.rollout.formation_error_final_m - c.rollout.formation_error_final_m).abs() < 5e-3);
            }
        }
    }
    ctx.layout = Some(KernelLayout::Rollout);
    // Without the cap, llvmpipe cuts the invocations short, and the runner must say so.
    if ctx.adapter.software && ctx.adapter.name.contains("llvmpipe") {
        ctx.software_step_cap = false;
        let p =
            plan("name = \"t\"\n[run]\nduration_s = 20.0\nrollouts = 2\n[formation]\npreset = \"paper\"\n");
        let e = ctx
            .run_batch(&p, 0, 0..2)
            .expect_err("llvmpipe should stop these invocations early");
        assert!(e.to_string().contains("stopped rollout"), "{e}");
    } else {
        eprintln!(
            "\n!!!!! the cut-short check needs llvmpipe; {} does not cut invocations short !!!!!\n",
            ctx.adapter.name
        );
    }
}

fn wedge(n: usize, seconds: f64, rollouts: u32) -> fmc::model::plan::Plan {
    plan(&format!(
        "name = \"t\"\n[run]\nduration_s = {seconds}\nrollouts = {rollouts}\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\ninitial_speed_mps = 35.0\nshape = {{ kind = \"wedge\", count = {n} }}\ntopology = {{ kind = \"ring\" }}\n[iapf]\nk = \"auto\"\n[randomize]\ninitial_position_sigma_m = 0.3\n[[obstacles]]\ncenter_m = [300.0, 5.0, 1000.0]\nradius_m = 10.0\n[obstacle_field]\nb = 1000.0\nc = 100.0\n"
    ))
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn every_state_layout_of_both_kernels_matches_the_cpu() {
    require_gpu("state_layouts");
    // The per-rollout kernel keeps a rollout's state in private arrays up to 16 UAVs and in the
    // storage buffers above; the per-UAV kernel in workgroup memory up to 256 UAVs and in the
    // storage buffers above, with one UAV per invocation up to 64 and several above. Wedges on
    // each side of every edge: one step from random states within the one-step tolerances of
    // `fmc::analysis::verify`, and a short jittered flight within the short-horizon margins (5 mm; events
    // may differ for one rollout in 16 whose distance sits within that margin of a threshold).
    let mut ctx = GpuContext::new(true).unwrap();
    for (layout, n, rollouts, seconds) in [
        (KernelLayout::Rollout, 16, 16, 2.0),
        (KernelLayout::Rollout, 20, 16, 2.0),
        (KernelLayout::Workgroup, 20, 16, 2.0),
        (KernelLayout::Workgroup, 70, 16, 1.0),
        (KernelLayout::Workgroup, 260, 4, 0.2),
    ] {
        ctx.layout = Some(layout);
        let p = wedge(n, seconds, rollouts);
        let one = fmc::analysis::verify::with_steps(&p, 1);
        let init = probe_states(&one, 16);
        let gpu = ctx.run_from_states(&one, &init).unwrap();
        let c = check_one_step(&one, &init, &gpu);
        assert_eq!(c.components, 16 * n * 6);
        assert!(c.beyond.is_empty(), "{layout:?} n {n}: {:#?}", c.beyond);
        assert!(
            c.max_vs_f32 > 0.0,
            "{layout:?} n {n}: no arithmetic difference at all"
        );
        let g = ctx.run_batch(&p, 0, 0..rollouts).unwrap();
        let cpu = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..rollouts);
        let mut mismatched = 0;
        for (g, c) in g.iter().zip(&cpu) {
            let (g, c) = (&g.rollout, &c.rollout);
            assert_eq!(
                (g.backend, g.steps_completed),
                (fmc::data::records::Backend::Gpu, c.steps_completed)
            );
            // (The max formation error is NaN on both sides: the flight ends before settle_s.)
            let near = |a: f64, b: f64| (a - b).abs() < 5e-3 || (a.is_nan() && b.is_nan());
            assert!(
                near(g.min_separation_m, c.min_separation_m),
                "{layout:?} n {n}\n{g:?}\n{c:?}"
            );
            assert!(
                near(g.formation_error_rms_m, c.formation_error_rms_m),
                "{layout:?} n {n}\n{g:?}\n{c:?}"
            );
            assert!(
                near(g.formation_error_max_m, c.formation_error_max_m),
                "{layout:?} n {n}\n{g:?}\n{c:?}"
            );
            assert!(
                near(
                    g.min_obstacle_clearance_m.unwrap(),
                    c.min_obstacle_clearance_m.unwrap()
                ),
                "{layout:?} n {n}\n{g:?}\n{c:?}"
            );
            if g.collisions != c.collisions || g.safety_violations != c.safety_violations {
                mismatched += 1;
            }
        }
        for (g, c) in g.iter().zip(&cpu) {
            for (gu, cu) in g.uavs.iter().zip(&c.uavs) {
                assert!(
                    (gu.min_separation_m - cu.min_separation_m).abs() < 5e-3
                        && (gu.control_effort - cu.control_effort).abs() < 1e-2 * cu.control_effort.max(1.0)
                        && (gu.max_speed_deviation_mps - cu.max_speed_deviation_mps).abs() < 5e-3,
                    "{layout:?} n {n}\n{gu:?}\n{cu:?}"
                );
            }
        }
        assert!(
            mismatched <= 1,
            "{layout:?} n {n}: {mismatched} rollouts differ in events"
        );
        println!(
            "{layout:?} n {n}: one step max |gpu − cpu f32| {:.2e}",
            c.max_vs_f32
        );
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn both_kernels_sweeps_find_the_metrics_of_every_pair_bit_for_bit() {
    require_gpu("sweep");
    // Above 32 UAVs both kernels sort the UAVs along one direction each sample and compare each
    // only with those within its reach along it (shared/pair_sweep.wgsl): the per-UAV kernel
    // sorts in workgroup memory, the per-rollout kernel repairs an order kept in its scratch by
    // insertion (shared/pair_sweep_rollout.wgsl). Grids whose
    // spacing (3 m) sits just above the collision distance (2.95 m), with spread speeds (σ 8 and
    // 3 m/s) and headings: pairs fall below it and climb above it all the time, some leaving the
    // sweep's reach with their flags set in one step and coming back (each of these cases fails
    // if the flags' stamps are ignored, a reach 1% short, or the reach without the running
    // minima, or a sort stage left out: tried). A line abreast with the collision
    // distance at 1 m: each UAV's reach is its own running minimum instead. Short dispatches
    // carry the flags' step stamps across dispatch ends (and the per-rollout kernel's order).
    // The rows must be those of every pair, bit for bit, in each kernel: in workgroup memory (40
    // UAVs) and in the storage buffers (300), along the direction the host chose and along each
    // axis and two diagonals.
    use std::sync::atomic::Ordering::Relaxed;
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.grow_dispatches = false;
    let cases = [
        ("grid", 40usize, 16u32, 3.0, 2.95, 8.0, 0.0),
        ("grid", 40, 8, 3.0, 2.95, 3.0, 0.0),
        ("line", 40, 8, 3.0, 1.0, 0.0, 0.0),
        ("grid", 300, 3, 0.3, 2.95, 8.0, 1.0),
    ];
    let runs = LAYOUTS.into_iter().flat_map(|l| cases.map(|case| (l, case)));
    for (layout, (shape, n, rollouts, seconds, collision, speed, noise)) in runs {
        ctx.layout = Some(layout);
        let p = plan(&format!(
            "name = \"t\"\n[run]\nduration_s = {seconds}\nrollouts = {rollouts}\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\n\
             initial_speed_mps = 35.0\nshape = {{ kind = \"{shape}\", count = {n}, spacing_m = 3.0 }}\n\
             topology = {{ kind = \"k-nearest\", k = 4 }}\n[iapf]\nk = \"auto\"\n[metrics]\ncollision_distance_m = {collision}\n\
             [randomize]\ninitial_position_sigma_m = 0.05\ninitial_heading_sigma_deg = 5.0\ninitial_speed_sigma_mps = {speed}\n\
             neighbour_position_sigma_m = {noise}\nmin_initial_separation_m = 0.0\n"
        ));
        let n_label = format!("{layout:?} kernel, {n}-UAV {shape}, collisions below {collision} m");
        ctx.agent_steps_per_dispatch = (7 * n * rollouts as usize) as u64;
        assert!(ctx.sweeps(&p, layout), "{n_label}: no sweep");
        ctx.sweep = false;
        let before = ctx.swept_dispatches.load(Relaxed);
        let every = ctx.run_batch(&p, 0, 0..rollouts).unwrap();
        assert_eq!(
            ctx.swept_dispatches.load(Relaxed),
            before,
            "{n_label}: swept with the sweep off"
        );
        ctx.sweep = true;
        let swept = ctx.run_batch(&p, 0, 0..rollouts).unwrap();
        let dispatches = ctx.swept_dispatches.load(Relaxed) - before;
        assert!(
            dispatches >= p.steps / 7,
            "{n_label}: {dispatches} dispatches swept"
        );
        assert_same_rows(&every, &swept, &n_label);
        // Along each axis (along z, across the formations' plane, every UAV is within reach of
        // many: more work, the same rows) and two diagonals. (Not along z for the per-rollout
        // kernel's 300 UAVs: one invocation would scan all 90,000 pairs, beyond llvmpipe's
        // loop limit, docs/gpu.md.)
        for d in [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, -1, 0], [1, 1, -1]] {
            if layout == KernelLayout::Rollout && n > 100 && d == [0, 0, 1] {
                continue;
            }
            ctx.sweep_dir = Some(fmc::run::gpu::layout::sweep_direction_code(d));
            let along = ctx.run_batch(&p, 0, 0..rollouts).unwrap();
            assert_same_rows(&every, &along, &format!("{n_label}, along {d:?}"));
        }
        ctx.sweep_dir = None;
        // (`collisions` counts the events after the start.)
        let events: u32 = swept.iter().map(|r| r.rollout.collisions).sum();

        let at_start: u32 = swept.iter().map(|r| r.rollout.at_start.collisions).sum();
        println!(
            "{n_label}: {events} collisions after the start in {rollouts} rollouts ({at_start} at it), {dispatches} dispatches swept"
        );
        assert!(
            collision < 2.0 || events >= 10 * rollouts,
            "{n_label}: too few events after the start to test the flags ({events})"
        );
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn loops_cut_short_by_the_adapter_are_an_error_not_wrong_metrics() {
    require_gpu("loop_check");
    // llvmpipe ends an invocation's loops after 65,535 iterations in all and runs the code after
    // them. The per-rollout kernel on a 1000-UAV grid (3 m spacing, collisions below 2.95 m)
    // compares 499,500 pairs a step by every pair, and its sweep's scans visit about 100 UAVs
    // per UAV: both used to end "complete" with part of the pairs compared (over 20 steps, 43
    // and 661 collision events where the CPU counts 779, measured; with the check below
    // removed this test sees 34 where the CPU counts 605). The kernel's last loop
    // (`finished_dispatch`) now shows the cut, the batch is an error, and `fmc run` finishes it
    // on the CPU. A hardware GPU has no such limit: there the batch must run. `auto` gives
    // 1000 UAVs the per-UAV kernel on a software adapter; it must count what the CPU counts.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 0.1\nrollouts = 1\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\n\
         initial_speed_mps = 35.0\nshape = { kind = \"grid\", count = 1000, spacing_m = 3.0 }\n\
         topology = { kind = \"k-nearest\", k = 4 }\n[iapf]\nk = \"auto\"\n[metrics]\ncollision_distance_m = 2.95\n\
         [randomize]\ninitial_position_sigma_m = 0.05\ninitial_heading_sigma_deg = 5.0\ninitial_speed_sigma_mps = 8.0\n\
         min_initial_separation_m = 0.0\n",
    );
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.layout = Some(KernelLayout::Rollout);
    for sweep in [false, true] {
        ctx.sweep = sweep;
        let got = ctx.run_batch(&p, 0, 0..1);
        if ctx.adapter.software {
            let e = match got {
                Ok(rows) => panic!(
                    "sweep {sweep}: a cut dispatch passed as complete ({} collisions after the start)",
                    rows[0].rollout.collisions
                ),
                Err(e) => e.to_string(),
            };
            assert!(e.contains("did not reach the end"), "{e}");
            println!("{} (sweep {sweep}): {e}", ctx.adapter.name);
        } else {
            got.unwrap();
        }
    }
    // The per-UAV kernel: every invocation reports its own end (llvmpipe cuts each SIMD batch
    // of a workgroup on its own). One dispatch of 4000 steps of a 40-UAV grid, without the
    // software cap on dispatch length, passes the limit.
    if ctx.adapter.software {
        ctx.layout = Some(KernelLayout::Workgroup);
        ctx.software_step_cap = false;
        ctx.grow_dispatches = false;
        ctx.agent_steps_per_dispatch = u64::MAX;
        let long = plan(
            "name = \"t\"\n[run]\nduration_s = 80.0\nrollouts = 1\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\n\
             initial_speed_mps = 35.0\nshape = { kind = \"grid\", count = 40, spacing_m = 3.0 }\n\
             topology = { kind = \"k-nearest\", k = 4 }\n[iapf]\nk = \"auto\"\n",
        );
        let e = match ctx.run_batch(&long, 0, 0..1) {
            Ok(_) => panic!("a 4000-step dispatch of the per-UAV kernel passed as complete"),
            Err(e) => e.to_string(),
        };
        // (Cut before its last step, the rollout's own step count says so first.)
        assert!(
            e.contains("did not reach the end") || e.contains("stopped rollout 0 at step"),
            "{e}"
        );
        println!(
            "{} (per-UAV kernel, one 4000-step dispatch): {e}",
            ctx.adapter.name
        );
        ctx.software_step_cap = true;
        ctx.agent_steps_per_dispatch = GpuContext::new(true).unwrap().agent_steps_per_dispatch;
    }
    ctx.layout = None;
    ctx.sweep = true;
    assert_eq!(ctx.layout_for(1000), KernelLayout::Workgroup);
    let gpu = ctx.run_batch(&p, 0, 0..1).unwrap();
    let cpu = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..1);
    let (g, c) = (&gpu[0].rollout, &cpu[0].rollout);
    println!(
        "1000-UAV grid, per-UAV kernel: {} collisions, {} safety violations after the start (CPU f32: {}, {})",
        g.collisions, g.safety_violations, c.collisions, c.safety_violations
    );
    // The twins' states differ by rounding, so a pair within an ULP of a threshold may count
    // once on one side only: 1% allows that, a cut (or a missed pair) is far beyond it.
    assert!(c.collisions > 100, "too few events to test: {}", c.collisions);
    for (what, a, b) in [
        ("collisions", g.collisions, c.collisions),
        ("safety violations", g.safety_violations, c.safety_violations),
    ] {
        assert!(a.abs_diff(b) * 100 <= b, "{what}: GPU {a}, CPU {b}");
    }
    assert!((g.min_separation_m - c.min_separation_m).abs() < 1e-4);
}

/// The first `count` rollouts' initial states of point 0, in f32, rollout after rollout.
fn initial_states_f32(p: &fmc::model::plan::Plan, count: u32) -> Vec<UavState<f32>> {
    (0..count)
        .flat_map(|r| fmc::model::step::to_precision::<f32>(&p.initial_states(0, r)))
        .collect()
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn both_kernel_layouts_step_the_same_states_and_split_batches_change_nothing() {
    require_gpu("layouts_agree");
    // The two kernels run the same stage functions on each UAV in the same order, so the states
    // they reach agree closely (on llvmpipe bit for bit; another compiler may contract
    // differently in the two modules, hence 1e-5 m); only the metrics' sums (formation error,
    // mean speed) are added in another order.
    let p = wedge(24, 1.0, 8);
    let init = initial_states_f32(&p, 8);
    let mut ctx = GpuContext::new(true).unwrap();
    let mut finals = Vec::new();
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        finals.push(ctx.run_from_states(&p, &init).unwrap());
    }
    let mut largest = 0.0f32;
    for (a, b) in finals[0].iter().zip(&finals[1]) {
        for c in 0..3 {
            largest = largest
                .max((a.pos[c] - b.pos[c]).abs())
                .max((a.vel[c] - b.vel[c]).abs());
        }
    }
    assert!(largest < 1e-5, "the layouts' states differ by {largest}");
    println!("largest state difference between the layouts after 1 s: {largest:e}");
    // A batch split to fit a small binding limit gives the rollouts a single batch gives.
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        ctx.max_binding_bytes = u64::MAX;
        let whole = ctx.run_batch(&p, 0, 0..8).unwrap();
        ctx.max_binding_bytes = 3 * 4 * (24 * 23 / 2 + 24 + 3 * 24) + 100;
        assert_eq!(ctx.rollouts_per_batch(&p).unwrap(), 3);
        let split = ctx.run_batch(&p, 0, 0..8).unwrap();
        assert_eq!(whole.len(), split.len());
        assert_same_rows(&whole, &split, &format!("{layout:?}"));
        // One rollout that cannot fit is an error (the run then finishes on the CPU).
        ctx.max_binding_bytes = 100;
        assert!(ctx.run_batch(&p, 0, 0..1).is_err());
    }
    // The workgroup kernel holds 1024 UAVs at most: forcing it on 1025 is an error that says so.
    ctx.max_binding_bytes = u64::MAX;
    ctx.layout = Some(KernelLayout::Workgroup);
    let e = ctx
        .run_batch(&wedge(1025, 0.02, 1), 0, 0..1)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("at most 1024 UAVs") && e.contains("--gpu-kernel"),
        "{e}"
    );
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn a_rollout_that_goes_non_finite_leaves_the_others_alone_in_both_layouts() {
    require_gpu("non_finite");
    // Rollout 1 of 3 starts with a NaN in one UAV's position: its first step is non-finite. It
    // must end non-finite, and rollouts 0 and 2 exactly as without it.
    let p = wedge(24, 0.4, 3);
    let init = initial_states_f32(&p, 3);
    let mut ctx = GpuContext::new(true).unwrap();
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        let clean = ctx.run_from_states(&p, &init).unwrap();
        let mut bad = init.clone();
        bad[24 + 5].pos[1] = f32::NAN;
        let got = ctx.run_from_states(&p, &bad).unwrap();
        assert_eq!(got[..24], clean[..24], "{layout:?}: rollout 0 changed");
        assert_eq!(got[48..], clean[48..], "{layout:?}: rollout 2 changed");
        let finite = got[24..48]
            .iter()
            .all(|s| s.pos.iter().chain(&s.vel).all(|x| x.is_finite()));
        assert!(!finite, "{layout:?}: the overflowing rollout stayed finite");
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn fmc_bench_measures_both_gpu_kernels() {
    require_gpu("bench_gpu");
    // A functional check (figures are never asserted): one row per kernel layout, with its
    // dispatches; a formation beyond the workgroup kernel's 1024 UAVs skips that row, saying so.
    let run = |uavs: &str| {
        Command::new(env!("CARGO_BIN_EXE_fmc"))
            .args([
                "bench",
                "--backend",
                "gpu",
                "--gpu-kernel",
                "all",
                "--uavs",
                uavs,
                "--rollouts",
                "2",
                "--steps",
                "2",
                "--repeats",
                "1",
                "--format",
                "json",
            ])
            .output()
            .unwrap()
    };
    // --op-counts: a column per kernel, operations per agent-step (the exact counts are the
    // library test's, counting_operations_changes_no_result_and_counts_what_runs).
    let o = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args([
            "bench",
            "--backend",
            "gpu",
            "--gpu-kernel",
            "all",
            "--op-counts",
            "--rollouts",
            "4",
            "--steps",
            "5",
            "--format",
            "json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let cols = d["op_counts_per_agent_step"].as_array().unwrap();
    assert_eq!(cols.len(), 2, "{d}");
    for (col, kernel) in cols.iter().zip(["rollout", "workgroup"]) {
        assert!(col["kernel"].as_str().unwrap().starts_with(kernel), "{col}");
        assert!(col["counts"]["float op"].as_f64().unwrap() > 100.0, "{col}");
    }
    let o = run("20");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = d["results"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for (row, kernel) in rows.iter().zip(["rollout kernel", "workgroup kernel"]) {
        assert!(row["backend"].as_str().unwrap().contains(kernel), "{row}");
        assert!(row["dispatches_per_run"].as_f64().unwrap() >= 1.0, "{row}");
        // Where the adapter has timestamp queries (lavapipe does), the kernels' own rate: their
        // time is part of each run's wall time, so it is never below the end-to-end rate.
        if let Some(k) = row["kernel_agent_steps_per_s_median"].as_f64() {
            assert!(k >= row["agent_steps_per_s"]["median"].as_f64().unwrap(), "{row}");
        }
    }
    let o = run("1030");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(d["results"].as_array().unwrap().len(), 1);
    let skipped = d["skipped"].as_array().unwrap();
    assert!(
        skipped.len() == 1 && skipped[0].as_str().unwrap().contains("workgroup kernel"),
        "{d}"
    );
}

/// The world of docs/model.md §11-13, one switch set per case (each with the paper formation).
const WORLDS: [(&str, &str); 6] = [
    ("uniform delay", "[links]\ndelay_s = 0.1\n"),
    (
        "per-edge delays, jitter, held messages, raw",
        "[links]\ndelay_s = 0.04\ndelay_max_s = 0.1\ndelay_jitter_steps = 2\nlost_message = \"hold\"\ndelay_compensation = \"none\"\n[randomize]\nlink_loss_probability = 0.3\nneighbour_position_sigma_m = 0.2\n",
    ),
    (
        "own-state error",
        "[randomize]\nown_position_sigma_m = 0.5\nown_velocity_sigma_mps = 0.2\n",
    ),
    (
        "steady wind and gusts",
        "[wind]\nvelocity_mps = [5.0, -3.0, 0.5]\nspeed_sigma_mps = 1.0\ndirection_sigma_deg = 10.0\nturbulence = \"moderate\"\ngust_correlation = 0.6\n",
    ),
    (
        "independent gusts",
        "[wind]\nturbulence = \"severe\"\ngust_correlation = 0.0\n",
    ),
    (
        "bank-to-turn in wind with a delay",
        "[uav]\nmodel = \"bank-to-turn\"\n[wind]\nvelocity_mps = [0.0, 8.0, 0.0]\nturbulence = \"light\"\n[links]\ndelay_s = 0.1\nlost_message = \"hold\"\n[randomize]\nlink_loss_probability = 0.1\n",
    ),
];

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn the_world_runs_on_the_gpu_as_on_the_cpu_step_by_step_and_over_a_horizon() {
    require_gpu("world");
    let mut ctx = GpuContext::new(true).unwrap();
    for (what, world) in WORLDS {
        // One step from probe states (the history holds only the start: the received states are
        // the start flown back), within the tolerances of `fmc verify`.
        let p = plan(&format!(
            "name = \"t\"\n[run]\nduration_s = 0.02\n[formation]\npreset = \"paper\"\n{world}"
        ));
        assert!(p.model::<f32>().world.is_some(), "{what}");
        let init = probe_states(&p, 256);
        for layout in LAYOUTS {
            ctx.layout = Some(layout);
            let gpu = ctx.run_from_states(&p, &init).unwrap();
            let c = check_one_step(&p, &init, &gpu);
            assert!(c.beyond.is_empty(), "{what}, {layout:?}: {:#?}", c.beyond);
            assert!(c.flips <= 6, "{what}, {layout:?}: {} flips", c.flips);
            assert!(c.max_vs_f32 > 0.0, "{what}, {layout:?}: no difference at all");
        }
        // 3 s of 64 jittered rollouts (150 steps: the history ring wraps many times, messages are
        // held and lost, gusts evolve): the metrics within 5 mm of the CPU f32 path, event counts
        // equal but for one rollout in 64 (as without a world), recovery times within a step.
        let p = plan(&format!(
            "name = \"t\"\n[run]\nduration_s = 3.0\nrollouts = 64\n[formation]\npreset = \"paper\"\n{}{}",
            if world.contains("[randomize]") {
                ""
            } else {
                "[randomize]\ninitial_position_sigma_m = 0.2\n"
            },
            world.replace("[randomize]\n", "[randomize]\ninitial_position_sigma_m = 0.2\n")
        ));
        let c = cpu::run_batch(&p, fmc::model::step::Precision::F32, 0, 0..64);
        for layout in LAYOUTS {
            ctx.layout = Some(layout);
            let g = ctx.run_batch(&p, 0, 0..64).unwrap();
            let mut mismatched = 0;
            for (g, c) in g.iter().zip(&c) {
                let (g, c) = (&g.rollout, &c.rollout);
                assert_eq!(g.status, c.status, "{what}, {layout:?}");
                for (name, a, b) in [
                    ("min separation", g.min_separation_m, c.min_separation_m),
                    (
                        "formation error",
                        g.formation_error_rms_m,
                        c.formation_error_rms_m,
                    ),
                    (
                        "final formation error",
                        g.formation_error_final_m,
                        c.formation_error_final_m,
                    ),
                ] {
                    assert!((a - b).abs() < 5e-3, "{what}, {layout:?}: {name} {a} vs {b}");
                }
                if g.collisions != c.collisions || g.safety_violations != c.safety_violations {
                    mismatched += 1;
                }
                // The recovery time is the last step within r1: a distance within rounding of r1
                // moves it by a step (seen here: 0.02 s in 2 of 64 rollouts of the bank-to-turn
                // case, whose f64 and f32 CPU paths differ as much).
                let (gr, cr) = (
                    g.recovery_time_s.unwrap_or(-1.0),
                    c.recovery_time_s.unwrap_or(-1.0),
                );
                assert!(
                    gr == cr || (gr - cr).abs() <= 0.0201,
                    "{what}, {layout:?}: recovery {gr} vs {cr}"
                );
            }
            assert!(
                mismatched <= 1,
                "{what}, {layout:?}: {mismatched} rollouts differ in events"
            );
        }
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn fmc_verify_and_fmc_run_take_the_whole_world_to_the_gpu() {
    require_gpu("world_verify");
    // The flight-test world at once: bank-to-turn, wind with moderate turbulence, a
    // 0.1 s delay with held messages over lossy links. 300 rollouts of 20 s on each backend: the
    // statistics of `fmc verify` agree (its three checks, on the world's draws).
    let world = "[uav]\nmodel = \"bank-to-turn\"\n[wind]\nvelocity_mps = [3.0, 4.0, 0.0]\nturbulence = \"moderate\"\n[links]\ndelay_s = 0.1\nlost_message = \"hold\"\n[randomize]\ninitial_position_sigma_m = 0.5\nlink_loss_probability = 0.1\n";
    let toml = format!(
        "name = \"v\"\n[run]\nduration_s = 20.0\nrollouts = 300\n[formation]\npreset = \"paper\"\n{world}"
    );
    let (tmp, file, o) = verify_run(&toml, &[]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        text.contains("3. statistics, 300 rollouts × 1000 steps") && !text.contains("DISAGREE"),
        "{text}"
    );
    // fmc run --backend gpu writes it from the GPU (no longer refused).
    let out = tmp.path().join("ds");
    let o = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args([
            "run",
            file.to_str().unwrap(),
            "--backend",
            "gpu",
            "--rollouts",
            "16",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let so = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{so}{}", String::from_utf8_lossy(&o.stderr));
    assert!(so.contains("backend: gpu"), "{so}");
    let manifest = std::fs::read_to_string(out.join("manifest.json")).unwrap();
    assert!(manifest.contains("\"gpu\""), "{manifest}");
}

#[test]
fn kernels_rewritten_to_count_their_operations_still_validate() {
    // The op-count rewrite (src/run/gpu/ops.rs) of every step kernel is valid IR, with the
    // counters every kernel has (loads and stores, arithmetic, calls).
    let ring = [0, 1, 2, 3, 2, 0, 1];
    let sources = [
        fmc::run::gpu::step_source(KernelLayout::Rollout),
        fmc::run::gpu::step_source_for(KernelLayout::Rollout, 0, Some(&ring)),
        fmc::run::gpu::step_source(KernelLayout::Workgroup),
    ];
    for src in sources {
        let (m, counters) = fmc::run::gpu::ops::instrument(&src).unwrap();
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&m)
        .unwrap_or_else(|e| panic!("{e:?}"));
        for name in [
            "load storage",
            "store storage",
            "float op",
            "int/bool op",
            "call",
            "length",
        ] {
            assert!(
                counters.names.iter().any(|n| n == name),
                "{name}: {:?}",
                counters.names
            );
        }
    }
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn counting_operations_changes_no_result_and_counts_what_runs() {
    require_gpu("op counts");
    // The counted kernel gives the plain kernel's rollouts bit for bit, and counts known
    // quantities exactly: the per-rollout kernel on its private path keeps state, accumulators
    // and event flags in private memory for a dispatch, so in one dispatch it stores to storage
    // buffers only at its end: per rollout n states, n per-UAV accumulators, one rollout
    // accumulator and one scratch word per flag slot (n(n − 1)/2 pairs + n·m), and makes one
    // atomic add (the progress count). The per-UAV kernel stores flags every sample and
    // synchronizes with workgroup barriers.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 0.5\nrollouts = 16\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = 0.3\n",
    );
    let steps = p.steps;
    let agent_steps = (16 * 5 * steps) as f64;
    assert!(p.obstacles_per_rollout() > 0);
    let mut ctx = GpuContext::new(true).unwrap();
    ctx.agent_steps_per_dispatch = 5 * 16 * steps;
    for layout in LAYOUTS {
        ctx.layout = Some(layout);
        ctx.count_ops = false;
        let plain = ctx.run_batch(&p, 0, 0..16).unwrap();
        ctx.count_ops = true;
        ctx.reset_op_counts();
        let d0 = ctx.dispatches.load(std::sync::atomic::Ordering::Relaxed);
        let counted = ctx.run_batch(&p, 0, 0..16).unwrap();
        // All steps in one dispatch.
        assert_eq!(ctx.dispatches.load(std::sync::atomic::Ordering::Relaxed) - d0, 1);
        assert_same_rows(&plain, &counted, &format!("{layout:?}"));
        let counts = ctx.op_counts().unwrap();
        let per = |name: &str| {
            counts
                .iter()
                .find(|(n, _)| n == name)
                .map_or(0.0, |&(_, v)| v as f64)
                / agent_steps
        };
        println!("{layout:?}: {counts:?}");
        assert!(per("float op") > 100.0, "{layout:?}: {counts:?}");
        let total = |name: &str| counts.iter().find(|(n, _)| n == name).map_or(0, |&(_, v)| v);
        let (n, m) = (5u64, p.obstacles_per_rollout() as u64);
        let once = 16 * (2 * n + 1 + n * (n - 1) / 2 + n * m);
        match layout {
            KernelLayout::Rollout => {
                assert_eq!(total("store storage"), once, "{counts:?}");
                assert_eq!(total("atomic storage"), 16);
                assert_eq!(total("barrier workgroup"), 0);
            }
            KernelLayout::Workgroup => {
                assert!(total("store storage") > 10 * once, "{counts:?}");
                assert_eq!(total("store private"), 0);
                assert!(total("barrier workgroup") > 0);
            }
        }
    }
    // The per-UAV kernel's sweep (40 UAVs in a tight jittered grid, collision events all the
    // time): the same rows counted, and every pair it visits counted.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 0.5\nrollouts = 4\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\n\
         initial_speed_mps = 35.0\nshape = { kind = \"grid\", count = 40, spacing_m = 3.0 }\n\
         topology = { kind = \"k-nearest\", k = 4 }\n[iapf]\nk = \"auto\"\n[metrics]\ncollision_distance_m = 2.95\n\
         [randomize]\ninitial_position_sigma_m = 0.05\ninitial_speed_sigma_mps = 8.0\nmin_initial_separation_m = 0.0\n",
    );
    ctx.layout = Some(KernelLayout::Workgroup);
    assert!(ctx.sweeps(&p, KernelLayout::Workgroup));
    ctx.count_ops = false;
    let plain = ctx.run_batch(&p, 0, 0..4).unwrap();
    ctx.count_ops = true;
    ctx.reset_op_counts();
    let counted = ctx.run_batch(&p, 0, 0..4).unwrap();
    assert_same_rows(&plain, &counted, "sweep");
    let counts = ctx.op_counts().unwrap();
    println!("sweep: {counts:?}");
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn subgroup_reductions_give_the_trees_metrics() {
    require_gpu("subgroups");
    // Where the device has subgroup operations the per-UAV kernel combines its metric parts with
    // them: minima, event counts, recovery and effort equal the tree's exactly; the sums (the
    // formation error, and the mean speed under each UAV's speed deviation) differ by the
    // rounding of another order only.
    let mut ctx = GpuContext::new(true).unwrap();
    if !ctx.subgroups {
        fmc::skipped(&format!(
            "subgroup_reductions_give_the_trees_metrics: the adapter {:?} has no Features::SUBGROUP",
            ctx.adapter.name
        ));
        return;
    }
    ctx.layout = Some(KernelLayout::Workgroup);
    for (text, count) in [
        (
            "name = \"t\"\n[run]\nduration_s = 2.0\nrollouts = 12\n[formation]\npreset = \"paper-obstacles\"\n[randomize]\ninitial_position_sigma_m = 0.5\n".to_string(),
            12u32,
        ),
        (
            "name = \"t\"\n[run]\nduration_s = 1.0\nrollouts = 4\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\ninitial_speed_mps = 35.0\nshape = { kind = \"wedge\", count = 70 }\ntopology = { kind = \"ring\" }\nallow_disconnected = true\n[iapf]\nk = \"auto\"\n[randomize]\ninitial_position_sigma_m = 0.5\n".to_string(),
            4u32,
        ),
    ] {
        let p = plan(&text);
        ctx.subgroups = false;
        let tree = ctx.run_batch(&p, 0, 0..count).unwrap();
        ctx.subgroups = true;
        let sub = ctx.run_batch(&p, 0, 0..count).unwrap();
        for (a, b) in tree.iter().zip(&sub) {
            let (x, y) = (&a.rollout, &b.rollout);
            assert_eq!(
                (x.collisions, x.safety_violations, x.obstacle_hits, x.obstacle_violations, x.steps_completed),
                (y.collisions, y.safety_violations, y.obstacle_hits, y.obstacle_violations, y.steps_completed)
            );
            assert_eq!(x.min_separation_m.to_bits(), y.min_separation_m.to_bits());
            assert_eq!(format!("{:?}", x.recovery_time_s), format!("{:?}", y.recovery_time_s));
            for (u, v) in a.uavs.iter().zip(&b.uavs) {
                assert_eq!(u.min_separation_m.to_bits(), v.min_separation_m.to_bits());
                assert_eq!(u.control_effort.to_bits(), v.control_effort.to_bits());
                // |speed − mean speed|: the mean is a sum of ≤ 70 speeds near 40 m/s.
                let tol = 70.0 * f64::from(f32::EPSILON) * 40.0;
                assert!((u.max_speed_deviation_mps - v.max_speed_deviation_mps).abs() <= tol);
            }
            // f32 sums of ≤ 70 terms in another order: relative 70 · 2^-24 at most.
            for (u, v) in [
                (x.formation_error_final_m, y.formation_error_final_m),
                (x.formation_error_rms_m, y.formation_error_rms_m),
            ] {
                assert!((u - v).abs() <= 70.0 * f64::from(f32::EPSILON) * u.abs().max(1e-6), "{u} vs {v}");
            }
        }
    }
}
