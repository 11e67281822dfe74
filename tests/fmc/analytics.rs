//! `fmc stats` end to end: real clients (DuckDB, pyarrow, polars) compute the same numbers from
//! the dataset, and bad datasets are refused with exit 2.

use std::path::Path;
use std::process::{Command, Output};

fn fmc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args(args)
        .output()
        .expect("run fmc")
}

/// A 3-point sweep of 40 rollouts each, chunks of 16, on the CPU.
fn sweep_dataset(dir: &Path) -> std::path::PathBuf {
    let file = dir.join("s.toml");
    std::fs::write(
        &file,
        "name = \"s\"\n[run]\nduration_s = 6.0\nrollouts = 40\n[formation]\npreset = \"paper\"\n[iapf]\nr1_m = 2.1\n[randomize]\ninitial_position_sigma_m = 0.5\n[sweep]\n\"consensus.gamma\" = [1.5, 2.0, 3.0]\n",
    )
    .unwrap();
    let out = dir.join("out");
    let o = fmc(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backend",
        "cpu",
        "--chunk-rollouts",
        "16",
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// Fails the test, saying what to do, when python3 cannot import `modules` (comma-separated).
pub(crate) fn require_python(modules: &str) {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "python3 with {modules} is missing: scripts/install-test-deps installs it \
         (or run the tests without --include-ignored to leave this test out)"
    );
}

/// Fails the test, saying what to do, when python3 lacks the readers it compares with.
pub(crate) fn require_python_readers() {
    require_python("duckdb, pyarrow, polars");
}

#[test]
fn fmc_stats_gives_one_result_as_json_a_table_and_csv() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let out = sweep_dataset(tmp.path());
    let o = fmc(&[
        "stats",
        out.to_str().unwrap(),
        "--by",
        "consensus.gamma",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let groups = doc["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 3);
    assert_eq!(groups[2]["group"]["consensus.gamma"], 3.0);
    assert_eq!(groups[0]["rollouts"], 40);
    // With r1 = 2.1 m some rollouts never bring a neighbour within r1: they have no recovery
    // time (counted, and left out of the quantiles), the others do.
    let never: u64 = groups
        .iter()
        .map(|g| g["recovery_never_within_r1"].as_u64().unwrap())
        .sum();
    assert!(never > 0 && never < 120, "{never} rollouts never within r1");
    assert!(
        groups
            .iter()
            .all(|g| g["quantiles"]["recovery_time_s"]["p50"].as_f64().unwrap() > 0.0)
    );
    // Wilson bounds bracket the rate; the p5 ≤ p50 ≤ p95 order holds.
    for g in groups {
        let r = &g["p_safety_violation"];
        assert!(
            r["lo"].as_f64().unwrap() <= r["p"].as_f64().unwrap()
                && r["p"].as_f64().unwrap() <= r["hi"].as_f64().unwrap()
        );
        let q = &g["quantiles"]["min_separation_m"];
        assert!(
            q["p5"].as_f64().unwrap() <= q["p50"].as_f64().unwrap()
                && q["p50"].as_f64().unwrap() <= q["p95"].as_f64().unwrap()
        );
    }
    // Not a terminal (a pipe, as here): JSON by default, for programs.
    let piped: serde_json::Value =
        serde_json::from_slice(&fmc(&["stats", out.to_str().unwrap()]).stdout).unwrap();
    assert_eq!(piped["groups"].as_array().unwrap().len(), 3);
    // The table and CSV forms carry the same groups.
    let t = String::from_utf8(
        fmc(&[
            "stats",
            out.to_str().unwrap(),
            "--by",
            "consensus.gamma",
            "--format",
            "table",
        ])
        .stdout,
    )
    .unwrap();
    // Three groups under one header row, within 100 columns; --wide adds the other columns.
    assert!(t.contains("P(collision)") && t.contains("nonfinite"), "{t}");
    let header = t
        .lines()
        .position(|l| l.trim_start().starts_with("consensus.gamma"))
        .expect("a header row");
    let rows = t.lines().skip(header + 1).take_while(|l| l.starts_with(' '));
    assert_eq!(rows.count(), 3, "{t}");
    assert!(t.lines().all(|l| l.chars().count() <= 100), "{t}");
    let w = String::from_utf8(
        fmc(&[
            "stats",
            out.to_str().unwrap(),
            "--by",
            "consensus.gamma",
            "--format",
            "table",
            "--wide",
        ])
        .stdout,
    )
    .unwrap();
    assert!(
        w.contains("at start coll/viol/hit") && w.contains("effort/UAV"),
        "{w}"
    );
    // Grouped by point, the table names each point's swept values.
    let by_point =
        String::from_utf8(fmc(&["stats", out.to_str().unwrap(), "--format", "table"]).stdout).unwrap();
    assert!(by_point.contains("gamma"), "{by_point}");
    let c = String::from_utf8(fmc(&["stats", out.to_str().unwrap(), "--format", "csv"]).stdout).unwrap();
    assert_eq!(c.lines().count(), 4, "{c}");
    assert!(c.starts_with("point,rollouts,p_collision_p"));
}

#[test]
#[ignore = "needs python3 with duckdb, pyarrow, polars: run with --include-ignored (scripts/install-test-deps)"]
fn duckdb_pyarrow_and_polars_compute_what_fmc_stats_says() {
    require_python_readers();
    let tmp = crate::tempdir::tempdir().unwrap();
    let out = sweep_dataset(tmp.path());
    let o = fmc(&[
        "stats",
        out.to_str().unwrap(),
        "--by",
        "consensus.gamma",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json = tmp.path().join("stats.json");
    std::fs::write(&json, &o.stdout).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/readers_agree.py");
    let p = Command::new("python3")
        .args([
            script.to_str().unwrap(),
            out.to_str().unwrap(),
            json.to_str().unwrap(),
            "consensus.gamma",
        ])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&p.stdout),
        String::from_utf8_lossy(&p.stderr)
    );
    eprintln!("{text}");
    assert!(p.status.success(), "{text}");
    assert!(text.contains("3 groups agree"));
}

fn refuses(dir: &Path, needle: &str) {
    let o = fmc(&["stats", dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(needle), "{needle:?} not in {err}");
}

#[test]
fn bad_datasets_are_refused_with_exit_2() {
    let tmp = crate::tempdir::tempdir().unwrap();
    refuses(&tmp.path().join("missing"), "no such folder");
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(empty.join("rollouts")).unwrap();
    refuses(&empty, "holds no .parquet files");
    let out = sweep_dataset(tmp.path());
    // Unknown --by column: named, with the columns there are.
    let o = fmc(&["stats", out.to_str().unwrap(), "--by", "gama"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("consensus.gamma"));
    // A file from another configuration.
    let other = tmp.path().join("o.toml");
    std::fs::write(
        &other,
        "name = \"o\"\n[run]\nduration_s = 1.0\nrollouts = 2\n[formation]\npreset = \"paper\"\n",
    )
    .unwrap();
    let o2 = tmp.path().join("o");
    assert!(
        fmc(&[
            "run",
            other.to_str().unwrap(),
            "--out",
            o2.to_str().unwrap(),
            "--backend",
            "cpu",
            "-q"
        ])
        .status
        .success()
    );
    std::fs::copy(
        o2.join("rollouts/part-p00000-r0000000000.parquet"),
        out.join("rollouts/part-p00099-r0000000000.parquet"),
    )
    .unwrap();
    refuses(&out, "mixes files of two configurations");
    // A corrupt file.
    std::fs::write(
        out.join("rollouts/part-p00099-r0000000000.parquet"),
        b"not parquet",
    )
    .unwrap();
    refuses(&out, "is not a readable Parquet file");
}
