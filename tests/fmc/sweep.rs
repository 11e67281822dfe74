//! Sweeps end to end: shards, resume after SIGKILL, thread and chunk independence, sweep
//! columns, and bad sweep input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use arrow_array::{Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

pub(crate) fn fmc_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fmc"));
    c.args(args);
    for v in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_MAX",
        "SLURM_ARRAY_TASK_STEP",
        "SLURM_CPUS_PER_TASK",
        "JOB_COMPLETION_INDEX",
        "FMC_SHARD_COUNT",
    ] {
        c.env_remove(v);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run fmc")
}

pub(crate) fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A 2 × 2 grid, 12 rollouts a point, one traced rollout, 4 s.
pub(crate) const GRID: &str = "name = \"g\"\n[run]\nduration_s = 4.0\nrollouts = 12\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.2\ninitial_speed_sigma_mps = 0.5\ninitial_heading_sigma_deg = 2.0\n[output]\ntrace_rollouts = 1\ntrace_every_steps = 10\n[sweep]\n\"nsb.active_set\" = [\"repulsive\", \"domain\"]\n\"consensus.gamma\" = [1.5, 3.0]\n";

pub(crate) fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Every row of `table` as text, sorted: the dataset's content whatever its file layout.
pub(crate) fn rows(dir: &Path, table: &str) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir.join(table)).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "parquet") {
            continue;
        }
        let r = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&p).unwrap())
            .unwrap()
            .build()
            .unwrap();
        for b in r {
            let b: RecordBatch = b.unwrap();
            for i in 0..b.num_rows() {
                let cells: Vec<String> = b
                    .columns()
                    .iter()
                    .zip(b.schema().fields())
                    .map(|(c, f)| format!("{}={:?}", f.name(), c.slice(i, 1)))
                    .collect();
                out.push(cells.join("|"));
            }
        }
    }
    out.sort();
    out
}

pub(crate) fn dataset(dir: &Path) -> Vec<Vec<String>> {
    ["rollouts", "uavs", "traces"]
        .iter()
        .map(|t| rows(dir, t))
        .collect()
}

#[test]
fn a_sweep_run_whole_equals_the_same_sweep_run_as_three_shards() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "g.toml", GRID);
    let f = file.to_str().unwrap();
    let whole = tmp.path().join("whole");
    ok(&fmc_env(
        &[
            "run",
            f,
            "--out",
            whole.to_str().unwrap(),
            "--chunk-rollouts",
            "5",
            "-q",
        ],
        &[],
    ));
    let split = tmp.path().join("split");
    let s = split.to_str().unwrap();
    // Shard 0 by flag, shard 1 as a Slurm array task (ids 0..2), shard 2 as a Kubernetes index.
    ok(&fmc_env(
        &[
            "run",
            f,
            "--out",
            s,
            "--chunk-rollouts",
            "5",
            "--shard",
            "0/3",
            "-q",
        ],
        &[],
    ));
    ok(&fmc_env(
        &["run", f, "--out", s, "--chunk-rollouts", "5", "-q"],
        &[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ],
    ));
    ok(&fmc_env(
        &["run", f, "--out", s, "--chunk-rollouts", "5", "-q"],
        &[("JOB_COMPLETION_INDEX", "2"), ("FMC_SHARD_COUNT", "3")],
    ));
    let (a, b) = (dataset(&whole), dataset(&split));
    assert_eq!(a[0].len(), 4 * 12, "4 points × 12 rollouts");
    assert_eq!(a[1].len(), 4 * 12 * 5);
    assert_eq!(
        a[2].len(),
        4 * 21 * 5,
        "one traced rollout per point, 200 steps / 10 + 1 samples"
    );
    assert_eq!(a, b);
    for k in 0..3 {
        assert!(split.join(format!("manifest-shard-{k}-of-3.json")).is_file());
    }
    // Sweep values are columns named by their dotted paths, and listed in the manifest.
    assert!(
        a[0][0].contains("nsb.active_set=StringArray")
            && a[0][0].contains("consensus.gamma=PrimitiveArray<Float64>"),
        "{}",
        a[0][0]
    );
    let m: serde_json::Value =
        serde_json::from_reader(std::fs::File::open(whole.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["points"][3]["values"]["nsb.active_set"], "domain");
    assert_eq!(m["points"][3]["values"]["consensus.gamma"], 3.0);
    // `fmc check` shows the expanded plan before anything runs.
    let c = ok(&fmc_env(&["check", f], &[]));
    assert!(
        c.contains("4 points over nsb.active_set, consensus.gamma: 48 rollouts"),
        "{c}"
    );
}

#[test]
fn rows_do_not_depend_on_threads_or_chunk_size() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "g.toml", GRID);
    let f = file.to_str().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    ok(&fmc_env(
        &[
            "run",
            f,
            "--out",
            a.to_str().unwrap(),
            "--threads",
            "1",
            "--chunk-rollouts",
            "3",
            "-q",
        ],
        &[],
    ));
    ok(&fmc_env(
        &["run", f, "--out", b.to_str().unwrap(), "--threads", "2", "-q"],
        &[],
    ));
    assert_eq!(dataset(&a), dataset(&b));
    assert_eq!(std::fs::read_dir(a.join("rollouts")).unwrap().count(), 16);
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn gpu_rows_do_not_depend_on_chunk_size_though_one_gpu_call_runs_several_chunks() {
    crate::gpu::require_gpu("gpu_chunks");
    // With chunks of 3 grouped (as on a hardware GPU; forced here, lavapipe does not group), one
    // GPU call runs a point's 4 chunks at once (run::executor::GPU_GROUP_AGENTS) and the run writes them one
    // by one: the same rows as ungrouped chunks of 12, 16 part files, each saying which kernel
    // wrote it. Both layouts.
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "g.toml", GRID);
    let f = file.to_str().unwrap();
    for kernel in ["rollout", "workgroup"] {
        let (a, b) = (
            tmp.path().join(format!("a-{kernel}")),
            tmp.path().join(format!("b-{kernel}")),
        );
        let run = |out: &Path, chunk: &str, group: &str| {
            ok(&fmc_env(
                &[
                    "run",
                    f,
                    "--out",
                    out.to_str().unwrap(),
                    "--backend",
                    "gpu",
                    "--gpu-kernel",
                    kernel,
                    "--chunk-rollouts",
                    chunk,
                    "-q",
                ],
                &[(fmc::run::executor::GPU_GROUP_ENV, group)],
            ))
        };
        let text = run(&a, "3", "1");
        assert!(text.contains(&format!("{kernel} kernel")), "{text}");
        run(&b, "12", "0");
        assert_eq!(dataset(&a), dataset(&b), "{kernel}");
        let parts: Vec<PathBuf> = std::fs::read_dir(a.join("rollouts"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(parts.len(), 16);
        for p in &parts {
            // Each file holds its own chunk: the rollouts its name starts at, three of them.
            let name = p.file_name().unwrap().to_str().unwrap();
            let start: u32 = name[name.find("-r").unwrap() + 2..name.find(".parquet").unwrap()]
                .parse()
                .unwrap();
            let mut got = Vec::new();
            for b in ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(p).unwrap())
                .unwrap()
                .build()
                .unwrap()
            {
                let b = b.unwrap();
                let col = b
                    .column_by_name("rollout")
                    .unwrap()
                    .as_any()
                    .downcast_ref::<arrow_array::UInt32Array>()
                    .unwrap()
                    .clone();
                got.extend(col.values().iter().copied());
            }
            assert_eq!(got, vec![start, start + 1, start + 2], "{name}");
            let meta = fmc::data::parquet::read_metadata(p).unwrap();
            let get = |k: &str| meta.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str());
            assert_eq!(get("fmc.backend"), Some("gpu"), "{}", p.display());
            assert_eq!(get("fmc.gpu_kernel"), Some(kernel), "{}", p.display());
            assert_eq!(get("fmc.cpu_kernel"), Some("none"), "{}", p.display());
        }
        let m: serde_json::Value =
            serde_json::from_reader(std::fs::File::open(a.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(m["gpu_kernel"], kernel);
    }
}

#[test]
fn the_run_summary_of_many_points_gives_each_rate_with_the_interval_fmc_stats_gives() {
    let tmp = crate::tempdir::tempdir().unwrap();
    // 6 points (more than the 4 summarized in full): one line each, with the rate's interval.
    let text = "name = \"m\"\n[run]\nduration_s = 4.0\nrollouts = 40\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.5\n[sweep]\n\"consensus.gamma\" = [0.5, 1.0, 1.5, 2.0, 3.0, 4.0]\n";
    let file = write(tmp.path(), "m.toml", text);
    let out = tmp.path().join("m");
    let o = out.to_str().unwrap();
    let summary = ok(&fmc_env(&["run", file.to_str().unwrap(), "--out", o, "-q"], &[]));
    assert!(
        summary
            .contains("P(collision): rollouts with a collision after the start, non-finite ones counted in"),
        "{summary}"
    );
    let stats: serde_json::Value =
        serde_json::from_slice(&fmc_env(&["stats", o, "--format", "json"], &[]).stdout).unwrap();
    let mut seen = 0;
    let mut collided = 0;
    for g in stats["groups"].as_array().unwrap() {
        let point = g["group"]["point"].as_u64().unwrap();
        let line = summary
            .lines()
            .find(|l| l.split_whitespace().next() == Some(&point.to_string()))
            .unwrap_or_else(|| panic!("no line for point {point}: {summary}"));
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(f[1], "40", "{line}");
        let c = &g["p_collision"];
        let (lo, hi) = (c["lo"].as_f64().unwrap(), c["hi"].as_f64().unwrap());
        assert_eq!(f[2], format!("{:.3}", c["p"].as_f64().unwrap()), "{line}");
        assert_eq!(f[3], format!("[{lo:.3},{hi:.3}]"), "{line}");
        collided += c["count"].as_u64().unwrap();
        seen += 1;
    }
    assert_eq!(seen, 6);
    println!("6 points, {collided} rollouts with a collision in all");
    // A resumed run that ran nothing has no figures to qualify.
    let again = ok(&fmc_env(
        &["run", file.to_str().unwrap(), "--out", o, "--resume", "-q"],
        &[],
    ));
    assert!(again.contains("0 rollouts run, 240 already finished"), "{again}");
    assert!(!again.contains("this invocation ran"), "nothing ran: {again}");
}

#[test]
fn a_run_killed_part_way_resumes_to_the_same_dataset() {
    let tmp = crate::tempdir::tempdir().unwrap();
    // 40 chunks of 2 rollouts × 300 s on one thread: about a second, so the kill lands mid-run.
    let text = "name = \"k\"\n[run]\nduration_s = 300.0\nrollouts = 40\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.2\n[sweep]\n\"consensus.gamma\" = [1.5, 3.0]\n";
    let file = write(tmp.path(), "k.toml", text);
    let f = file.to_str().unwrap();
    let whole = tmp.path().join("whole");
    ok(&fmc_env(
        &[
            "run",
            f,
            "--out",
            whole.to_str().unwrap(),
            "--chunk-rollouts",
            "2",
            "--threads",
            "1",
            "-q",
        ],
        &[],
    ));
    let out = tmp.path().join("killed");
    let o = out.to_str().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args([
            "run",
            f,
            "--out",
            o,
            "--chunk-rollouts",
            "2",
            "--threads",
            "1",
            "-q",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let parts = |d: &Path| {
        std::fs::read_dir(d.join("rollouts"))
            .map(|r| {
                r.filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .path()
                        .extension()
                        .is_some_and(|x| x == "parquet")
                })
                .count()
            })
            .unwrap_or(0)
    };
    let t0 = std::time::Instant::now();
    while parts(&out) < 3 {
        assert!(t0.elapsed().as_secs() < 120, "the run wrote nothing in 2 minutes");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let before = parts(&out);
    assert!(
        before < 40,
        "the run finished before the kill ({before} parts): make it longer"
    );
    // A stray temporary file, as a kill during a write leaves, must be cleaned up.
    std::fs::write(
        out.join("rollouts").join(".part-p00001-r0000000038.parquet.tmp"),
        b"junk",
    )
    .unwrap();
    let text = ok(&fmc_env(&["run", f, "--out", o, "--resume", "-q"], &[]));
    assert!(text.contains("already finished"), "{text}");
    assert!(!text.contains(" 0 already finished"), "nothing was kept: {text}");
    assert!(
        text.contains("rollouts this invocation ran; `fmc stats"),
        "a resumed run's summary must say it covers only what it ran: {text}"
    );
    assert_eq!(dataset(&whole), dataset(&out));
    assert!(
        !out.join("rollouts")
            .join(".part-p00001-r0000000038.parquet.tmp")
            .exists()
    );
    // Resuming a finished dataset runs nothing; a different configuration is refused.
    let again = ok(&fmc_env(&["run", f, "--out", o, "--resume", "-q"], &[]));
    assert!(again.contains(": 0 rollouts run, 80 already finished"), "{again}");
    let other = write(
        tmp.path(),
        "other.toml",
        &std::fs::read_to_string(&file).unwrap().replace("300.0", "250.0"),
    );
    let r = fmc_env(&["run", other.to_str().unwrap(), "--out", o, "--resume"], &[]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("different configuration"));
}

/// `fmc run` on `text` exits 2 with `needles` in stderr and writes nothing.
fn rejects(text: &str, extra: &[&str], needles: &[&str]) {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "bad.toml", text);
    let out = tmp.path().join("out");
    let mut args = vec!["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = fmc_env(&args, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{text}\n{err}");
    for n in needles {
        assert!(err.contains(n), "{n:?} not in: {err}");
    }
    assert!(!out.exists(), "something was written for: {text}");
}

#[test]
fn bad_sweep_input_is_named_at_its_line_with_exit_2() {
    let base = "name = \"b\"\n[run]\nduration_s = 1.0\n[formation]\npreset = \"paper\"\n[sweep]\n";
    rejects(
        &format!("{base}\"consensus.gama\" = [1.0, 2.0]\n"),
        &[],
        &["bad.toml:7:1", "unknown dotted path", "consensus.gamma"],
    );
    rejects(
        &format!("{base}\"consensus.gamma\" = []\n"),
        &[],
        &["bad.toml:7", "empty list"],
    );
    rejects(
        &format!(
            "{base}sample = \"lhs\"\nsamples = 4\n\"obstacle_field.c\" = {{ min = 200.0, max = 10.0 }}\n"
        ),
        &[],
        &["bad.toml:9", "min 200 > max 10"],
    );
    rejects(
        &format!(
            "{base}sample = \"random\"\nsamples = 0\n\"obstacle_field.c\" = {{ min = 1.0, max = 10.0 }}\n"
        ),
        &[],
        &["bad.toml:8", "samples", "≥ 1"],
    );
    rejects(
        &format!("{base}\"obstacle_field.c\" = {{ min = 1.0, max = 10.0 }}\n"),
        &[],
        &["needs sample"],
    );
    rejects(
        &format!("{base}\"consensus.gamma\" = [2.0, \"fast\"]\n"),
        &[],
        &["bad.toml:7", "point 1", "consensus.gamma"],
    );
    rejects(
        &format!("{base}\"iapf.r1_m\" = [3.0, 5.0]\n"),
        &[],
        &["bad.toml:7", "point 1 (iapf.r1_m = 5.0)"],
    );
    rejects(&format!("{base}\"iapf\" = [1.0]\n"), &[], &["names a section"]);
    rejects(
        &format!(
            "{base}sample = \"random\"\nsamples = 1e15\n\"obstacle_field.c\" = {{ min = 1.0, max = 10.0 }}\n"
        ),
        &[],
        &["bad.toml:8", "1e15 is written as a float"],
    );
    rejects(
        &format!(
            "{base}sample = \"random\"\nsamples = 1000000\n\"obstacle_field.c\" = {{ min = 1.0, max = 10.0 }}\n"
        ),
        &[],
        &["more than the limit of 100000"],
    );
    rejects(
        &format!("{base}sample = \"lhs\"\nsamples = 4\n\"obstacle_field.c\" = {{ min = nan, max = 10.0 }}\n"),
        &[],
        &["bad.toml:9", "range min must be a finite number, got NaN"],
    );
    // A 1000 × 1000 grid is counted, and refused, before anything is expanded.
    let thousand: Vec<String> = (0..1000).map(|i| format!("{}.0", i + 1)).collect();
    let grid = format!(
        "{base}\"obstacle_field.c\" = [{}]\n\"obstacle_field.b\" = [{}]\n",
        thousand.join(", "),
        thousand.join(", ")
    );
    let t0 = std::time::Instant::now();
    rejects(
        &grid,
        &[],
        &[
            "1000000 sweep points",
            "obstacle_field.c: 1000 values × obstacle_field.b: 1000 values",
            "limit of 100000",
        ],
    );
    assert!(
        t0.elapsed() < std::time::Duration::from_secs(30),
        "the count came after an expansion"
    );
    rejects(
        &format!("{base}\"consensus.gamma\" = [2.0]\n"),
        &["--shard", "3/3"],
        &["--shard", "0 ≤ K < N"],
    );
    rejects(
        &format!("{base}\"consensus.gamma\" = [2.0]\n"),
        &["--shard", "x"],
        &["--shard", "K/N"],
    );
}

#[test]
fn every_example_sweep_loads_and_world_keys_sweep_like_any_key() {
    // Every file of sweeps/ is a valid run file; in the three that sweep the world's keys
    // (docs/model.md §11-13), each point's plan has the swept value.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("sweeps");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 13, "{files:?}");
    for f in &files {
        fmc::model::sweep::load(f, Default::default()).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
    }
    let load = |name: &str| fmc::model::sweep::load(&dir.join(name), Default::default()).unwrap();
    let s = load("delay-gamma.toml");
    assert_eq!(s.points.len(), 18);
    for p in &s.points {
        let want = p.values[1].1.as_float().unwrap();
        assert_eq!(p.plan.config.links.delay_s, want);
        assert_eq!(p.plan.config.consensus.gamma, p.values[0].1.as_float().unwrap());
    }
    let s = load("wind-turbulence.toml");
    assert_eq!(s.points.len(), 12);
    for p in &s.points {
        let sigma = p.values[1].1.as_float().unwrap();
        assert_eq!(
            p.plan.config.wind.gust_sigma(),
            (sigma > 0.0).then_some([sigma; 3])
        );
        assert_eq!(p.plan.config.wind.gust_correlation, 0.5);
    }
    let s = load("vehicle-obstacles.toml");
    let models: Vec<&str> = s
        .points
        .iter()
        .map(|p| p.plan.config.uav.model.as_str())
        .collect();
    assert_eq!(models, ["kinematic", "kinematic", "bank-to-turn", "bank-to-turn"]);
}
