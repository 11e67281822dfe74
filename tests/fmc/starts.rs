//! The start apart from the flight, and rollouts that leave the finite range: hand-made cases
//! with their exact columns, the conditional (truncated) start, and both precisions flagging the
//! same rollouts.

use std::path::Path;

use arrow_array::{Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::sweep::{fmc_env, ok, write};

/// Every batch of `rollouts/`.
fn rollouts(dir: &Path) -> Vec<RecordBatch> {
    let mut out = Vec::new();
    let mut files: Vec<_> = std::fs::read_dir(dir.join("rollouts"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    files.sort();
    for f in files {
        for b in ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(f).unwrap())
            .unwrap()
            .build()
            .unwrap()
        {
            out.push(b.unwrap());
        }
    }
    out
}

fn u32_at(b: &RecordBatch, name: &str, i: usize) -> Option<u32> {
    let c = b
        .column_by_name(name)
        .unwrap_or_else(|| panic!("no column {name}"))
        .as_any()
        .downcast_ref::<UInt32Array>()
        .unwrap();
    c.is_valid(i).then(|| c.value(i))
}

fn str_at(b: &RecordBatch, name: &str, i: usize) -> String {
    b.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<StringArray>()
        .unwrap()
        .value(i)
        .to_string()
}

/// Two UAVs, each the other's neighbour, `gap` m apart side by side, flying level.
fn pair(gap: f64, extra: &str) -> String {
    format!(
        "name = \"pair\"\n[run]\nduration_s = 5.0\n[formation]\noffsets_m = [[0.0, 0.0, 0.0], [0.0, -{gap}, 0.0]]\npositions_m = \"from-offsets\"\nreference_m = [0.0, 0.0, 1000.0]\ninitial_heading_deg = 0.0\nedges = [{{ from = 1, to = 2, weight = 1.0 }}, {{ from = 2, to = 1, weight = 1.0 }}]\n[iapf]\n{extra}"
    )
}

#[test]
fn two_uavs_starting_half_a_metre_apart_are_a_start_event_not_a_collision_of_the_flight() {
    let tmp = crate::tempdir::tempdir().unwrap();
    // The default condition (no start in contact) refuses it before anything runs: there is no
    // jitter to draw again.
    let refused = write(tmp.path(), "r.toml", &pair(0.5, ""));
    let o = fmc_env(&["check", refused.to_str().unwrap()], &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("randomize.min_initial_separation_m")
            && err.contains("UAVs 1 and 2 start 0.500 m apart"),
        "{err}"
    );
    // Allowed on purpose: the pair starts below both the collision distance and d_min — two
    // events of the start — and the push inside d_min separates them for good, so the flight
    // itself has none. (d_min is lowered below the gap, so only the collision distance, 0.6 m,
    // is below it at the start.)
    let text = pair(
        0.5,
        "d_min_m = 0.4\nr1_m = 3.5\n[metrics]\ncollision_distance_m = 0.6\n[randomize]\nmin_initial_separation_m = 0.0\n",
    );
    let file = write(
        tmp.path(),
        "p.toml",
        &text.replace("d_min_m = 0.4", "d_min_m = 0.45"),
    );
    let out = tmp.path().join("o");
    let summary = ok(&fmc_env(
        &[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    ));
    let b = &rollouts(&out)[0];
    assert_eq!(b.num_rows(), 1);
    assert_eq!(str_at(b, "status", 0), "ok");
    assert_eq!(
        u32_at(b, "collisions_at_start", 0),
        Some(1),
        "below 0.6 m at t = 0"
    );
    assert_eq!(
        u32_at(b, "safety_violations_at_start", 0),
        Some(0),
        "0.5 m is above d_min = 0.45 m"
    );
    assert_eq!(
        u32_at(b, "collisions", 0),
        Some(0),
        "no collision after the start"
    );
    assert_eq!(u32_at(b, "initial_redraws", 0), Some(0));
    assert!(
        summary.contains("0 of 1 [0.000, 0.793] rollouts after the start")
            && summary.contains("1 start in one"),
        "{summary}"
    );
    let stats: serde_json::Value =
        serde_json::from_slice(&fmc_env(&["stats", out.to_str().unwrap(), "--format", "json"], &[]).stdout)
            .unwrap();
    let g = &stats["groups"][0];
    assert_eq!(g["p_collision"]["count"], 0);
    assert_eq!(g["p_collision_at_start"]["count"], 1);
    assert!(stats["rates_count"].as_str().unwrap().contains("after the start"));
}

#[test]
fn the_start_is_drawn_again_until_every_pair_is_far_enough_apart() {
    // Offsets 2 m apart with 1 m of jitter: without the condition many starts put a pair
    // within 1.5 m; with it every start keeps every pair at least 1.5 m apart, redraws are
    // counted, a rollout that needed none is the unconditioned draw, and all of it repeats.
    let base = "name = \"t\"\n[run]\nduration_s = 0.02\nrollouts = 300\n[formation]\nreference_m = [0.0, 0.0, 1000.0]\nshape = { kind = \"wedge\", count = 6, spacing_m = 2.0 }\ntopology = { kind = \"ring\" }\nallow_disconnected = true\n[iapf]\nk = \"auto\"\nd_min_m = 1.0\n[randomize]\ninitial_position_sigma_m = 1.0\n";
    let free = crate::plan(&format!("{base}min_initial_separation_m = 0.0\n"));
    let held = crate::plan(&format!("{base}min_initial_separation_m = 1.5\n"));
    let min_pair = |s: &[fmc::model::step::UavState<f64>]| {
        let mut m = f64::INFINITY;
        for i in 0..s.len() {
            for j in i + 1..s.len() {
                let d: f64 = (0..3)
                    .map(|k| (s[i].pos[k] - s[j].pos[k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                m = m.min(d);
            }
        }
        m
    };
    let (mut closer, mut redrawn) = (0, 0);
    for r in 0..300 {
        let (a, b) = (free.start(0, r), held.start(0, r));
        assert!(a.feasible && b.feasible);
        closer += usize::from(min_pair(&a.states) < 1.5);
        assert!(min_pair(&b.states) >= 1.5, "rollout {r}");
        if b.initial_redraws == 0 {
            assert_eq!(
                a.states, b.states,
                "rollout {r}: draw 0 is the unconditioned draw"
            );
        } else {
            redrawn += 1;
            assert_ne!(a.states, b.states);
        }
        assert_eq!(
            b,
            held.start(0, r),
            "rollout {r}: a start depends on (seed, point, rollout) only"
        );
    }
    assert!(
        closer > 30,
        "only {closer} of 300 free starts put a pair within 1.5 m"
    );
    assert_eq!(
        redrawn, closer,
        "exactly the starts that broke the condition were drawn again"
    );
    // The redraws reach the dataset, on the CPU and in both precisions alike.
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(
        tmp.path(),
        "t.toml",
        &format!("{base}min_initial_separation_m = 1.5\n"),
    );
    let mut counts = Vec::new();
    for precision in ["f32", "f64"] {
        let out = tmp.path().join(precision);
        ok(&fmc_env(
            &[
                "run",
                file.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--backend",
                "cpu",
                "--precision",
                precision,
                "-q",
            ],
            &[],
        ));
        let mut c: Vec<u32> = Vec::new();
        for b in rollouts(&out) {
            for i in 0..b.num_rows() {
                c.push(u32_at(&b, "initial_redraws", i).unwrap());
            }
        }
        counts.push(c);
    }
    assert_eq!(counts[0], counts[1]);
    assert_eq!(counts[0].iter().filter(|&&c| c > 0).count(), redrawn);
    // A condition no draw can meet is refused before anything is written, naming the setting.
    let file = write(
        tmp.path(),
        "x.toml",
        &format!("{base}min_initial_separation_m = 50.0\n"),
    );
    let out = tmp.path().join("x");
    let o = fmc_env(
        &["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()],
        &[],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("randomize.min_initial_separation_m = 50 m") && err.contains("x.toml"),
        "{err}"
    );
    assert!(!out.exists());
}

/// Runs `text` on the CPU at `precision` (and on the GPU when `gpu`), returning per rollout
/// (status, steps completed, whether every metric column is null).
fn outcomes(dir: &Path, text: &str, args: &[&str]) -> Vec<(String, u64, bool)> {
    let file = write(dir, "n.toml", text);
    let out = dir.join(format!("o{}", args.join("-")));
    let mut a = vec![
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--force",
        "-q",
    ];
    a.extend_from_slice(args);
    ok(&fmc_env(&a, &[]));
    let mut v = Vec::new();
    for b in rollouts(&out) {
        let steps = b
            .column_by_name("steps_completed")
            .unwrap()
            .as_any()
            .downcast_ref::<UInt64Array>()
            .unwrap()
            .clone();
        for i in 0..b.num_rows() {
            let nulls = [
                "min_separation_m",
                "collisions",
                "safety_violations",
                "recovery_time_s",
                "formation_error_final_m",
                "control_effort",
                "collisions_at_start",
            ]
            .iter()
            .all(|c| b.column_by_name(c).unwrap().is_null(i));
            v.push((str_at(&b, "status", i), steps.value(i), nulls));
        }
    }
    v
}

#[test]
fn rollouts_that_leave_the_finite_range_are_counted_with_null_metrics_in_both_precisions() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let paper = "name = \"n\"\n[run]\nduration_s = 1.0\nrollouts = 20\n[formation]\npreset = \"paper\"\n[randomize]\n";
    // Non-finite at step 0: a start beyond f32's range (1e300 m of jitter), in both precisions.
    // Non-finite at step 1: neighbour noise of 1e308 m makes every command leave the range.
    for (extra, steps) in [
        ("initial_position_sigma_m = 1e300\n", 0),
        (
            "initial_position_sigma_m = 0.1\nneighbour_position_sigma_m = 1e308\n",
            0,
        ),
    ] {
        for precision in ["f32", "f64"] {
            let got = outcomes(
                tmp.path(),
                &format!("{paper}{extra}"),
                &["--backend", "cpu", "--precision", precision],
            );
            assert_eq!(got.len(), 20);
            for (k, (status, done, nulls)) in got.iter().enumerate() {
                assert_eq!(
                    (status.as_str(), *done, *nulls),
                    ("nonfinite", steps, true),
                    "{extra} {precision} rollout {k}"
                );
            }
        }
    }
    // Counted as failures by default, left out on request; the summary says how many.
    let file = write(
        tmp.path(),
        "m.toml",
        &format!("{paper}initial_position_sigma_m = 0.1\nneighbour_position_sigma_m = 1e308\n"),
    );
    let out = tmp.path().join("m");
    let text = ok(&fmc_env(
        &[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    ));
    assert!(text.contains("20 (0 ok, 20 nonfinite)"), "{text}");
    let stats = |policy: &str| -> serde_json::Value {
        serde_json::from_slice(
            &fmc_env(
                &[
                    "stats",
                    out.to_str().unwrap(),
                    "--format",
                    "json",
                    "--nonfinite",
                    policy,
                ],
                &[],
            )
            .stdout,
        )
        .unwrap()
    };
    let fail = stats("fail");
    assert_eq!(fail["groups"][0]["nonfinite"]["count"], 20);
    assert_eq!(fail["groups"][0]["p_collision"]["count"], 20);
    assert_eq!(fail["groups"][0]["p_collision"]["p"], 1.0);
    assert!(fail["groups"][0]["quantiles"]["min_separation_m"].is_null());
    let exclude = stats("exclude");
    assert_eq!(exclude["groups"][0]["p_collision"]["count"], 0);
    assert!(
        exclude["groups"][0]["p_collision"]["p"].is_null(),
        "0 of 0: no rate"
    );
    assert!(exclude["rates_count"].as_str().unwrap().contains("left out"));
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn the_gpu_flags_the_same_rollouts_as_the_cpu() {
    crate::gpu::require_gpu("gpu_nonfinite");
    let tmp = crate::tempdir::tempdir().unwrap();
    let paper = "name = \"n\"\n[run]\nduration_s = 1.0\nrollouts = 20\n[formation]\npreset = \"paper\"\n[randomize]\n";
    for extra in [
        "initial_position_sigma_m = 1e300\n",
        "initial_position_sigma_m = 0.1\nneighbour_position_sigma_m = 1e308\n",
        "initial_position_sigma_m = 0.1\n",
    ] {
        let text = format!("{paper}{extra}");
        let cpu = outcomes(tmp.path(), &text, &["--backend", "cpu", "--precision", "f32"]);
        for kernel in ["rollout", "workgroup"] {
            let gpu = outcomes(tmp.path(), &text, &["--backend", "gpu", "--gpu-kernel", kernel]);
            assert_eq!(gpu, cpu, "{extra} {kernel}");
        }
    }
}
