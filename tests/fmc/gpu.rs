//! The GPU path: shaders validated by naga (no GPU needed), layouts held against naga's, and —
//! on a real adapter, lavapipe in CI — Threefry known answers and the step against its CPU twin.
//!
//! GPU tests need an adapter. Without one they print a loud SKIP line, except under CI
//! (`CI` set), where a missing adapter is a failure: CI installs lavapipe.

use std::process::Command;

use fmc::backend::cpu;
use fmc::gpu::runner::{GpuContext, open_device, threefry_on_device};
use fmc::step::metrics::UavAcc;
use fmc::step::{EdgeParams, Obstacle, Params, Terms, UavState};

use crate::plan;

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
    module(&fmc::gpu::step_source());
    module(&fmc::gpu::threefry_source());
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
    use fmc::gpu::layout::{Dispatch, RolloutAcc};
    let (m, _) = module(&fmc::gpu::step_source());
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
            collision_distance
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
            settle_from_step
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

/// True when a GPU adapter can be used; otherwise prints a loud SKIP (and fails under CI).
fn gpu_or_skip(test: &str) -> bool {
    match open_device(true) {
        Ok(_) => true,
        Err(e) => {
            if std::env::var_os("CI").is_some() {
                panic!(
                    "{test}: no GPU adapter under CI ({e}); CI must install lavapipe (scripts/install-test-deps)"
                );
            }
            eprintln!(
                "\n!!!!! SKIPPED GPU TEST {test}: {e} (install mesa-vulkan-drivers for lavapipe) !!!!!\n"
            );
            false
        }
    }
}

#[test]
fn threefry_in_wgsl_matches_known_answers_and_the_cpu_stream() {
    if !gpu_or_skip("threefry_in_wgsl") {
        return;
    }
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
    let key = fmc::rng::stream_key(42, 3, fmc::rng::Stream::Initial);
    for r in 0..1000u32 {
        inputs.push([r, fmc::rng::initial_word(r % 7, r % 2), key[0], key[1]]);
    }
    let out = threefry_on_device(&device, &queue, &inputs).unwrap();
    for (i, (_, _, want)) in kat.iter().enumerate() {
        assert_eq!(out[i], *want, "KAT vector {i}");
    }
    for (i, q) in inputs.iter().enumerate() {
        assert_eq!(
            out[i],
            fmc::rng::threefry2x32_20([q[0], q[1]], [q[2], q[3]]),
            "stream word {i}"
        );
    }
}

/// Random states around the paper formation: the separations cover every zone of D.
fn random_states(n: usize, count: usize) -> Vec<UavState<f32>> {
    let key = fmc::rng::stream_key(7, 0, fmc::rng::Stream::Initial);
    let p = plan("name = \"t\"\n[run]\nduration_s = 0.02\n[formation]\npreset = \"paper\"\n");
    let mut out = Vec::new();
    for r in 0..count as u32 {
        for i in 0..n as u32 {
            let a = fmc::rng::normal_pair(fmc::rng::threefry2x32_20([r, i * 4], key));
            let b = fmc::rng::normal_pair(fmc::rng::threefry2x32_20([r, i * 4 + 1], key));
            let c = fmc::rng::normal_pair(fmc::rng::threefry2x32_20([r, i * 4 + 2], key));
            let base = p.positions[i as usize];
            out.push(UavState {
                pos: [
                    (base[0] + 2.0 * a[0]) as f32,
                    (base[1] + 2.0 * a[1]) as f32,
                    (base[2] + 2.0 * b[0]) as f32,
                ],
                vel: [
                    (27.6 + 4.0 * b[1]) as f32,
                    (27.6 + 4.0 * c[0]) as f32,
                    (2.0 * c[1]) as f32,
                ],
            });
        }
    }
    out
}

#[test]
fn one_gpu_step_matches_the_cpu_step_on_random_states() {
    if !gpu_or_skip("one_gpu_step") {
        return;
    }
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
        let init = random_states(p.n, 256);
        let ctx = GpuContext::new(true).unwrap();
        let gpu = ctx.run_from_states(&p, &init).unwrap();
        let (m32, m64) = (p.model::<f32>(), p.model::<f64>());
        for r in 0..256 {
            let mut a = init[r * p.n..(r + 1) * p.n].to_vec();
            let mut b: Vec<UavState<f64>> = a
                .iter()
                .map(|s| UavState {
                    pos: s.pos.map(f64::from),
                    vel: s.vel.map(f64::from),
                })
                .collect();
            let (mut ta, mut tb) = (vec![Terms::default(); p.n], vec![Terms::default(); p.n]);
            cpu::step(&m32, &mut a, &mut ta, &mut vec![0.0; p.n], 0.0);
            cpu::step(&m64, &mut b, &mut tb, &mut vec![0.0; p.n], 0.0);
            for i in 0..p.n {
                let g = gpu[r * p.n + i];
                for c in 0..3 {
                    for (what, gv, cv, dv) in [
                        ("pos", g.pos[c], a[i].pos[c], b[i].pos[c]),
                        ("vel", g.vel[c], a[i].vel[c], b[i].vel[c]),
                    ] {
                        assert!(
                            (gv - cv).abs() <= 2e-4,
                            "rollout {r} uav {i} {what}[{c}]: gpu {gv} cpu f32 {cv} |Δ| {} > 2e-4",
                            (gv - cv).abs()
                        );
                        assert!(
                            (f64::from(gv) - dv).abs() <= 1e-3,
                            "rollout {r} uav {i} {what}[{c}]: gpu {gv} f64 {dv}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn short_horizon_metrics_match_the_cpu_f32_path() {
    if !gpu_or_skip("short_horizon") {
        return;
    }
    // 3 s of the paper scenario, 64 jittered rollouts. Trajectories agree to millimetres over this
    // horizon (the f32/f64 test bounds them at 0.03 m over 5 s), so the separations and errors
    // agree to 5 mm and event counts and recovery times (sampled every 0.02 s) agree exactly
    // except when a distance sits within that margin of a threshold, which we allow for one
    // rollout in 64.
    let p = plan(
        "name = \"t\"\n[run]\nduration_s = 3.0\nrollouts = 64\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.1\n",
    );
    let ctx = GpuContext::new(true).unwrap();
    let g = ctx.run_batch(&p, 0, 0..64).unwrap();
    let c = cpu::run_batch(&p, fmc::backend::Precision::F32, 0, 0..64);
    let mut mismatched = 0;
    for (g, c) in g.iter().zip(&c) {
        let (g, c) = (&g.rollout, &c.rollout);
        assert_eq!(g.backend, "gpu");
        assert!(
            (g.min_separation_m - c.min_separation_m).abs() < 5e-3,
            "{g:?}\n{c:?}"
        );
        assert!(
            (g.formation_error_rms_m - c.formation_error_rms_m).abs() < 5e-3,
            "{g:?}\n{c:?}"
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
        "{mismatched} rollouts differ in events or recovery time"
    );
}

#[test]
fn a_failing_gpu_falls_back_to_the_cpu_with_a_warning() {
    let tmp = tempfile::tempdir().unwrap();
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
        .env(fmc::gpu::runner::FAIL_ENV, "1")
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
