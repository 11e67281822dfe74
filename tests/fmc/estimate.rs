//! `fmc estimate`: coverage of every method against plain Monte Carlo at p ≈ 1e-2, the JSON
//! fields scripts read, DuckDB recomputing p from the weighted rows, bad input, and the GPU.

use std::path::Path;
use std::process::Command;

use fmc::data::estimate::{Budget, EstimateFile};
use fmc::run::estimate::{EstimateOptions, Method, estimate};
use fmc::run::plan::BackendChoice;

use crate::sweep::{fmc_env, ok, write};

/// Two UAVs 10 m apart side by side, each position jittered by σ = 1 m, for 1 s: randomness
/// only at t = 0. P(min separation < 7 m) is about 1e-2.
const JITTER: &str = "name = \"pair-jitter\"\n[run]\nduration_s = 1.0\n[formation]\noffsets_m = [[0.0, 0.0, 0.0], [0.0, -10.0, 0.0]]\npositions_m = \"from-offsets\"\nreference_m = [0.0, 0.0, 1000.0]\ninitial_heading_deg = 0.0\nedges = [{ from = 1, to = 2, weight = 1.0 }, { from = 2, to = 1, weight = 1.0 }]\n[randomize]\ninitial_position_sigma_m = 1.0\n";
const JITTER_EVENT: &str = "min_separation_m < 7.0";

/// Two UAVs 6 m apart whose measurements of each other carry σ = 3 m of noise every step, for
/// 1 s: randomness every step, none at t = 0. P(min separation < 5.71 m) is about 1e-2.
const NOISE: &str = "name = \"pair-noise\"\n[run]\nduration_s = 1.0\n[formation]\noffsets_m = [[0.0, 0.0, 0.0], [0.0, -6.0, 0.0]]\npositions_m = \"from-offsets\"\nreference_m = [0.0, 0.0, 1000.0]\ninitial_heading_deg = 0.0\nedges = [{ from = 1, to = 2, weight = 1.0 }, { from = 2, to = 1, weight = 1.0 }]\n[randomize]\nneighbour_position_sigma_m = 3.0\n";
const NOISE_EVENT: &str = "min_separation_m < 5.71";

fn options(file: &Path, out: &Path, event: &str, method: Method, seed: u64) -> EstimateOptions {
    EstimateOptions {
        file: file.to_path_buf(),
        event: event.into(),
        method,
        seed: Some(seed),
        out: Some(out.to_path_buf()),
        force: true,
        quiet: true,
        // In this process: no adapter probe (the GPU test runs the binary).
        backend: BackendChoice::Cpu,
        ..EstimateOptions::default()
    }
}

/// Plain Monte Carlo with 10^5 rollouts (its own seed): (p, standard error).
fn reference(file: &Path, dir: &Path, event: &str) -> (f64, f64) {
    let mut o = options(file, &dir.join("reference"), event, Method::Mc, 987_654);
    o.rel_ci = 1e-9;
    o.budget = Budget {
        max_rollouts: Some(100_000),
        ..Budget::default()
    };
    let f = estimate(&o).unwrap().file;
    let p = &f.points[0];
    assert_eq!(p.rollouts, 100_000);
    let n = p.rollouts as f64;
    (p.p, (p.p * (1.0 - p.p) / n).sqrt())
}

/// 40 estimates by `method` with seeds 1..=40: at least 34 intervals cover the reference, and
/// the mean of the estimates lies within two standard errors of it (the estimates' standard
/// error of the mean and the reference's combined).
fn covers(file: &Path, dir: &Path, event: &str, method: Method, rel_ci: f64, (p_ref, se_ref): (f64, f64)) {
    let mut covered = 0;
    let mut ps = Vec::new();
    for seed in 1..=40u64 {
        let mut o = options(file, &dir.join(format!("{method:?}-{seed}")), event, method, seed);
        o.rel_ci = rel_ci;
        let f: EstimateFile = estimate(&o).unwrap().file;
        let p = &f.points[0];
        assert_eq!(p.method, format!("{method:?}").to_lowercase());
        assert!(p.events > 0, "{method:?} seed {seed}: no event");
        let hi = p.ci_high.expect("an upper end");
        covered += u32::from(p.ci_low <= p_ref && p_ref <= hi);
        ps.push(p.p);
        std::fs::remove_dir_all(dir.join(format!("{method:?}-{seed}"))).unwrap();
    }
    let m = ps.len() as f64;
    let mean = ps.iter().sum::<f64>() / m;
    let sd = (ps.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / (m - 1.0)).sqrt();
    let se = (sd * sd / m + se_ref * se_ref).sqrt();
    eprintln!(
        "{method:?}: {covered}/40 cover {p_ref:.4e}; mean {mean:.4e} ({:.2} SE off), sd {sd:.3e}",
        (mean - p_ref) / se
    );
    assert!(
        covered >= 34,
        "{method:?}: {covered} of 40 intervals cover the reference {p_ref:.4e}: {ps:?}"
    );
    assert!(
        (mean - p_ref).abs() <= 2.0 * se,
        "{method:?}: mean {mean:.4e} is {:.2} standard errors from the reference {p_ref:.4e}",
        (mean - p_ref).abs() / se
    );
}

#[test]
fn mc_and_importance_sampling_cover_plain_monte_carlo_with_jitter_at_t0() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "jitter.toml", JITTER);
    let r = reference(&file, tmp.path(), JITTER_EVENT);
    assert!((0.005..0.02).contains(&r.0), "the scenario's p moved: {}", r.0);
    covers(&file, tmp.path(), JITTER_EVENT, Method::Mc, 0.2, r);
    covers(&file, tmp.path(), JITTER_EVENT, Method::Is, 0.2, r);
}

#[test]
fn splitting_covers_plain_monte_carlo_with_noise_every_step() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "noise.toml", NOISE);
    let r = reference(&file, tmp.path(), NOISE_EVENT);
    assert!((0.005..0.02).contains(&r.0), "the scenario's p moved: {}", r.0);
    covers(&file, tmp.path(), NOISE_EVENT, Method::Ams, 0.3, r);
}

/// The JSON of `fmc estimate --format json` (stdout).
fn json_of(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_str(&ok(out)).unwrap()
}

#[test]
fn the_json_holds_the_fields_scripts_read_and_auto_says_why() {
    let tmp = crate::tempdir::tempdir().unwrap();
    for (name, text, event, method) in [
        ("jitter", JITTER, JITTER_EVENT, "is"),
        ("noise", NOISE, NOISE_EVENT, "ams"),
    ] {
        let file = write(tmp.path(), &format!("{name}.toml"), text);
        let out = tmp.path().join(name);
        let o = fmc_env(
            &[
                "estimate",
                file.to_str().unwrap(),
                "--event",
                event,
                "--out",
                out.to_str().unwrap(),
                "--format",
                "json",
                "-q",
            ],
            &[],
        );
        let j = json_of(&o);
        // Keep these names: scripts outside this repository read them.
        for key in ["p", "ci_low", "ci_high", "rollouts", "agent_steps"] {
            assert!(j[key].is_number(), "{key} in {j}");
        }
        let p = &j["points"][0];
        assert_eq!(p["method"], method, "{p}");
        assert!(p["method_reason"].as_str().unwrap().starts_with("auto"), "{p}");
        assert_eq!(p["stopping"], "rel-ci");
        let (lo, hi, est) = (
            j["ci_low"].as_f64().unwrap(),
            j["ci_high"].as_f64().unwrap(),
            j["p"].as_f64().unwrap(),
        );
        assert!(lo < est && est < hi && (hi - lo) / 2.0 <= 0.2 * est, "{j}");
        // estimate.json says the same.
        let f = EstimateFile::read(&out).unwrap().unwrap();
        assert_eq!(f.p, Some(est));
        assert_eq!(f.status, "complete");
        // And the CSV, one row per point, by the same names.
        let csv = ok(&fmc_env(
            &[
                "estimate",
                file.to_str().unwrap(),
                "--event",
                event,
                "--out",
                out.to_str().unwrap(),
                "--force",
                "--format",
                "csv",
                "-q",
            ],
            &[],
        ));
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 2, "{csv}");
        let col = |name: &str| {
            lines[0]
                .split(',')
                .position(|c| c == name)
                .unwrap_or_else(|| panic!("{name} in {csv}"))
        };
        let cells: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(cells[col("method")], method);
        // The same seed gives the same estimate, to the bit (serde_json reads floats exactly:
        // its float_roundtrip feature).
        assert_eq!(cells[col("p")].parse::<f64>().unwrap(), est);
        // fmc stats reads the weighted rows.
        let s: serde_json::Value = serde_json::from_str(&ok(&fmc_env(
            &["stats", out.to_str().unwrap(), "--format", "json"],
            &[],
        )))
        .unwrap();
        assert!(s["weighting"].as_str().unwrap().contains(method), "{s}");
        let by = fmc_env(&["stats", out.to_str().unwrap(), "--by", "replicate"], &[]);
        assert_eq!(by.status.code(), Some(2));
        // An exceedance curve of the weighted rows.
        let png = tmp.path().join(format!("{name}.png"));
        ok(&fmc_env(
            &[
                "plot",
                out.to_str().unwrap(),
                "--kind",
                "exceedance",
                "--out",
                png.to_str().unwrap(),
            ],
            &[],
        ));
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    }
}

#[test]
#[ignore = "needs python3 with duckdb, pyarrow, polars: run with --include-ignored (scripts/install-test-deps)"]
fn duckdb_recomputes_p_from_the_weighted_rows() {
    crate::analytics::require_python_readers();
    let tmp = crate::tempdir::tempdir().unwrap();
    for (name, text, event, method) in [
        ("mc", JITTER, JITTER_EVENT, "mc"),
        ("is", JITTER, JITTER_EVENT, "is"),
        ("ams", NOISE, NOISE_EVENT, "ams"),
    ] {
        let file = write(tmp.path(), &format!("{name}.toml"), text);
        let out = tmp.path().join(name);
        ok(&fmc_env(
            &[
                "estimate",
                file.to_str().unwrap(),
                "--event",
                event,
                "--method",
                method,
                "--out",
                out.to_str().unwrap(),
                "-q",
            ],
            &[],
        ));
        let f = EstimateFile::read(&out).unwrap().unwrap();
        let sql = &f.points[0].sql;
        let script = format!(
            "import duckdb, sys\ncon = duckdb.connect()\nprint(repr(con.execute({sql:?}).fetchone()[0]))\n"
        );
        let o = Command::new("python3")
            .arg("-c")
            .arg(&script)
            .current_dir(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let p: f64 = String::from_utf8_lossy(&o.stdout).trim().parse().unwrap();
        let want = f.p.unwrap();
        assert!(
            (p - want).abs() <= 1e-9 * want,
            "{method}: DuckDB says {p}, estimate.json {want}: {sql}"
        );
    }
}

#[test]
fn bad_input_is_refused_with_exit_2_and_nothing_written() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let jitter = write(tmp.path(), "jitter.toml", JITTER);
    let noise = write(tmp.path(), "noise.toml", NOISE);
    let out = tmp.path().join("out");
    for (file, args, says) in [
        (&jitter, vec!["--event", "foo > 1"], "no such column"),
        (
            &jitter,
            vec!["--event", "min_separation_m <"],
            "expected a number",
        ),
        (
            &jitter,
            vec!["--event", "collisions > 0 &&  obstacle_hits > 0"],
            "'and' and 'or'",
        ),
        (&jitter, vec!["--event", "min_separation_m < 1e999"], "write inf"),
        (
            &jitter,
            vec!["--event", JITTER_EVENT, "--method", "ams"],
            "draws nothing per step",
        ),
        (&noise, vec!["--event", NOISE_EVENT, "--method", "is"], "has none"),
        (
            &jitter,
            vec!["--event", JITTER_EVENT, "--rel-ci", "0"],
            "--rel-ci",
        ),
        (
            &jitter,
            vec!["--event", JITTER_EVENT, "--confidence", "1.5"],
            "--confidence",
        ),
    ] {
        let mut a = vec!["estimate", file.to_str().unwrap(), "--out", out.to_str().unwrap()];
        a.extend(args.iter().copied());
        let o = fmc_env(&a, &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?} left {}", out.display());
    }
    // An existing folder is not replaced without --force, and an estimate does not resume.
    ok(&fmc_env(
        &[
            "estimate",
            jitter.to_str().unwrap(),
            "--event",
            JITTER_EVENT,
            "--out",
            out.to_str().unwrap(),
            "-q",
        ],
        &[],
    ));
    let again = fmc_env(
        &[
            "estimate",
            jitter.to_str().unwrap(),
            "--event",
            JITTER_EVENT,
            "--out",
            out.to_str().unwrap(),
        ],
        &[],
    );
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("does not resume"));
    // fmc run --resume does not mix plain rows into an estimate's weighted ones.
    let resume = fmc_env(
        &[
            "run",
            jitter.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--resume",
        ],
        &[],
    );
    assert_eq!(resume.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&resume.stderr).contains("written by fmc estimate"));
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn mc_and_importance_sampling_run_on_the_gpu_with_the_cpus_draws() {
    crate::gpu::require_gpu("estimate on the GPU");
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "jitter.toml", JITTER);
    for method in ["mc", "is"] {
        let mut p = Vec::new();
        for backend in ["cpu", "gpu"] {
            let out = tmp.path().join(format!("{method}-{backend}"));
            let j = json_of(&fmc_env(
                &[
                    "estimate",
                    file.to_str().unwrap(),
                    "--event",
                    JITTER_EVENT,
                    "--method",
                    method,
                    "--backend",
                    backend,
                    "--precision",
                    "f32",
                    "--out",
                    out.to_str().unwrap(),
                    "--format",
                    "json",
                    "-q",
                ],
                &[],
            ));
            let m: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
            assert_eq!(
                m["executions"][0]["backend"], backend,
                "{method}: {}",
                m["backend_detail"]
            );
            p.push((j["p"].as_f64().unwrap(), j["rollouts"].as_u64().unwrap()));
        }
        // The same starts (drawn on the CPU) flown in f32 by both: the estimates differ only
        // where a rollout's minimum separation sits within rounding of the threshold.
        let (cpu, gpu) = (p[0], p[1]);
        assert!(
            (cpu.0 - gpu.0).abs() <= 0.02 * cpu.0,
            "{method}: CPU {cpu:?}, GPU {gpu:?}"
        );
    }
}

/// The exceedance curve of the weighted rows is the estimator of every level at once: at the
/// largest value below the threshold it is the estimate itself, for each method; and for a
/// plain run it is k/n with k counted here from the rows.
#[test]
fn the_exceedance_curve_at_the_threshold_is_the_estimate() {
    use fmc::analysis::exceedance::{curve, curve_at};
    use fmc::data::reader::DatasetReader;
    let tmp = crate::tempdir::tempdir().unwrap();
    for (name, text, c, method) in [
        ("mc", JITTER, 7.0, Method::Mc),
        ("is", JITTER, 7.0, Method::Is),
        ("ams", NOISE, 5.71, Method::Ams),
    ] {
        let file = write(tmp.path(), &format!("{name}.toml"), text);
        let out = tmp.path().join(name);
        let event = format!("min_separation_m < {c}");
        let f = estimate(&options(&file, &out, &event, method, 3)).unwrap().file;
        let reader = DatasetReader::open(&out).unwrap();
        let cv = curve(&reader, 0, "min_separation_m", false).unwrap();
        assert_eq!(cv.weighted.is_some(), method != Method::Mc, "{name}");
        assert!(
            cv.points.windows(2).all(|w| w[0].x < w[1].x && w[0].p <= w[1].p),
            "{name}: not monotone"
        );
        // At the threshold itself (no row sits exactly on it: ≤ and < agree).
        let at = curve_at(&reader, 0, "min_separation_m", false, Some(&[c]))
            .unwrap()
            .points[0];
        let want = f.points[0].p;
        assert!(
            (at.p - want).abs() <= 1e-12 * want,
            "{name}: curve {} vs estimate {want}",
            at.p
        );
        assert!(at.lo <= at.p && at.p <= at.hi, "{name}: {at:?}");
    }
    // A plain run: k/n exactly, the Wilson band.
    let file = write(
        tmp.path(),
        "plain.toml",
        &JITTER.replace("[run]\n", "[run]\nrollouts = 300\n"),
    );
    let out = tmp.path().join("plain");
    ok(&fmc_env(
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
    let values: Vec<f64> = crate::sweep::rows(&out, "rollouts")
        .iter()
        .map(|r| {
            let cell = r.split('|').find(|c| c.starts_with("min_separation_m=")).unwrap();
            let inner = cell.split('[').nth(1).unwrap().split(']').next().unwrap();
            inner.trim().trim_end_matches(',').trim().parse().unwrap()
        })
        .collect();
    let reader = DatasetReader::open(&out).unwrap();
    let cv = curve(&reader, 0, "min_separation_m", false).unwrap();
    assert_eq!(cv.rows, 300);
    for p in &cv.points {
        let k = values.iter().filter(|v| **v <= p.x).count();
        assert_eq!(p.p, k as f64 / 300.0, "at {}", p.x);
        let (lo, hi) = fmc::statistics::wilson(k as u64, 300);
        assert_eq!((p.lo, p.hi), (lo, hi));
    }
}

/// With no event, plain Monte Carlo reports the bound of its last look: the Clopper-Pearson
/// upper end 1 − (α_j/2)^(1/n) at α_j = 6α/(π² j²), here j = 2 and n = 2048; importance sampling
/// says it has none.
#[test]
fn no_event_gives_the_upper_bound_of_the_last_look() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "jitter.toml", JITTER);
    let mut o = options(
        &file,
        &tmp.path().join("mc"),
        "min_separation_m < 0.1",
        Method::Mc,
        1,
    );
    o.budget.max_rollouts = Some(2048);
    let p = estimate(&o).unwrap().file.points.remove(0);
    assert_eq!(
        (p.p, p.events, p.rollouts, p.stopping.as_str()),
        (0.0, 0, 2048, "max-rollouts")
    );
    let alpha = 6.0 * 0.05 / (std::f64::consts::PI.powi(2) * 4.0);
    let want = 1.0 - (alpha / 2.0).powf(1.0 / 2048.0);
    let hi = p.ci_high.unwrap();
    assert!((hi - want).abs() <= 1e-9 * want, "{hi} vs {want}");
    let mut o = options(
        &file,
        &tmp.path().join("is"),
        "min_separation_m < 0.1",
        Method::Is,
        1,
    );
    o.budget.max_rollouts = Some(3000);
    let p = estimate(&o).unwrap().file.points.remove(0);
    assert_eq!((p.p, p.ci_high), (0.0, None));
    assert!(p.interval.contains("no bound"), "{}", p.interval);
}
