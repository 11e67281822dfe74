//! `fmc` end to end: a real process, its exit code, its messages, and the Parquet it writes,
//! read back with arrow-rs.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use arrow_array::{Array, RecordBatch, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

fn fmc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fmc"))
        .args(args)
        .output()
        .expect("run fmc")
}

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// `sweeps/paper.toml` with a shorter horizon and fewer rollouts, written into `dir`.
fn short_paper(dir: &Path, duration: f64, rollouts: u32) -> PathBuf {
    let text = std::fs::read_to_string(repo("sweeps/paper.toml")).unwrap();
    let mut doc: toml::Table = text.parse().unwrap();
    let run = doc["run"].as_table_mut().unwrap();
    run.insert("duration_s".into(), toml::Value::Float(duration));
    run.insert("rollouts".into(), toml::Value::Integer(rollouts.into()));
    let path = dir.join("paper-short.toml");
    std::fs::write(&path, toml::to_string(&doc).unwrap()).unwrap();
    path
}

/// Every batch of every part file of `table`, in file-name order, with the first file's metadata.
fn read_table(dir: &Path, table: &str) -> (Vec<RecordBatch>, Vec<(String, String)>) {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join(table))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no part files in {table}/");
    let mut batches = Vec::new();
    let mut meta = Vec::new();
    for (k, f) in files.iter().enumerate() {
        let b = ParquetRecordBatchReaderBuilder::try_new(File::open(f).unwrap()).unwrap();
        if k == 0 {
            meta = fmc::data::parquet::read_metadata(f).expect("readable Parquet metadata");
        }
        for batch in b.build().unwrap() {
            batches.push(batch.unwrap());
        }
    }
    (batches, meta)
}

fn rows(b: &[RecordBatch]) -> usize {
    b.iter().map(|x| x.num_rows()).sum()
}

#[test]
fn end_to_end_paper_run_reads_back() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = short_paper(tmp.path(), 20.0, 8);
    let out = tmp.path().join("ds");
    let o = fmc(&["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for needle in [
        "backend: cpu",
        "rollouts",
        "collisions",
        "min separation",
        "recovery time",
        "formation error",
        "dataset",
    ] {
        assert!(stdout.contains(needle), "summary lacks {needle:?}:\n{stdout}");
    }
    // 20 s reaches metrics.settle_s: the formation error has a maximum after it.
    assert!(
        stdout.contains("formation error max   min "),
        "no maximum formation error after settling:\n{stdout}"
    );

    let manifest: serde_json::Value =
        serde_json::from_reader(File::open(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["status"], "complete");
    assert_eq!(manifest["points"][0]["rollouts"], 8);
    assert_eq!(manifest["rollouts_total"], 8);
    let hash = manifest["config_hash"].as_str().unwrap().to_string();
    assert_eq!(hash.len(), 64);

    let (r, meta) = read_table(&out, "rollouts");
    assert_eq!(rows(&r), 8);
    let get = |k: &str| meta.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
    assert_eq!(get("fmc.config_hash").as_deref(), Some(hash.as_str()));
    assert_eq!(get("fmc.backend").as_deref(), Some("cpu"));
    assert_eq!(get("fmc.cpu_kernel").as_deref(), Some("lanes"));
    assert_eq!(get("fmc.gpu_kernel").as_deref(), Some("none"));
    assert_eq!(get("fmc.seed").as_deref(), Some("1"));
    // The embedded configuration is complete: it parses back to the same hash's run.
    let embedded = get("fmc.config").unwrap();
    fmc::model::config::parse(&embedded, "embedded").unwrap();
    let schema = r[0].schema();
    for col in [
        "point",
        "rollout",
        "seed",
        "backend",
        "precision",
        "status",
        "min_separation_m",
        "collisions",
        "safety_violations",
        "min_obstacle_clearance_m",
        "obstacle_hits",
        "obstacle_violations",
        "recovery_time_s",
        "formation_error_final_m",
        "formation_error_rms_m",
        "formation_error_max_m",
        "control_effort",
    ] {
        assert!(schema.field_with_name(col).is_ok(), "rollouts/ lacks {col}");
    }
    let status = r[0]
        .column_by_name("status")
        .unwrap()
        .as_any()
        .downcast_ref::<StringArray>()
        .unwrap();
    assert!((0..status.len()).all(|i| status.value(i) == "ok"));
    let idx = r[0]
        .column_by_name("rollout")
        .unwrap()
        .as_any()
        .downcast_ref::<UInt32Array>()
        .unwrap();
    assert_eq!(idx.values().to_vec(), (0..8).collect::<Vec<u32>>());
    let clearance = r[0].column_by_name("min_obstacle_clearance_m").unwrap();
    assert_eq!(clearance.null_count(), 8, "no obstacles: clearance is null");

    let (u, _) = read_table(&out, "uavs");
    assert_eq!(rows(&u), 8 * 5);
    // One traced rollout, every 5 steps of 0.02 s over 20 s, t = 0 included: 201 samples × 5 UAVs.
    let (t, _) = read_table(&out, "traces");
    assert_eq!(rows(&t), 201 * 5);
    // Nothing temporary is left behind.
    for table in ["rollouts", "uavs", "traces"] {
        for e in std::fs::read_dir(out.join(table)).unwrap() {
            let name = e.unwrap().file_name().into_string().unwrap();
            assert!(
                name.ends_with(".parquet") && !name.starts_with('.'),
                "stray file {table}/{name}"
            );
        }
    }
}

#[test]
fn same_seed_gives_identical_parquet_rows_with_one_and_two_threads() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = short_paper(tmp.path(), 10.0, 12);
    let mut tables = Vec::new();
    for threads in ["1", "2"] {
        let out = tmp.path().join(format!("t{threads}"));
        let o = fmc(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--threads",
            threads,
            "--seed",
            "99",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        // 10 s ends before metrics.settle_s (20 s): the summary says why there is no maximum.
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            stdout.contains("formation error max   none: the flights end before metrics.settle_s"),
            "{stdout}"
        );
        tables.push((read_table(&out, "rollouts").0, read_table(&out, "uavs").0));
    }
    assert_eq!(tables[0], tables[1]);
}

/// The backend line says when the lane kernel runs its x86-64 baseline build (several times
/// slower), and that build writes the same rows as the best one the CPU has.
#[test]
fn the_backend_line_names_the_baseline_build_and_its_rows_are_the_same() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = short_paper(tmp.path(), 2.0, 4);
    let mut tables = Vec::new();
    for isa in [None, Some("baseline")] {
        let out = tmp.path().join(format!("isa-{}", isa.unwrap_or("auto")));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_fmc"));
        cmd.args(["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .args(["--backend", "cpu", "--cpu-kernel", "lanes", "--precision", "f32"]);
        match isa {
            Some(v) => cmd.env("FMC_CPU_ISA", v),
            None => cmd.env_remove("FMC_CPU_ISA"),
        };
        let o = cmd.output().expect("run fmc");
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let line = stdout
            .lines()
            .find(|l| l.starts_with("backend: cpu"))
            .unwrap_or_else(|| panic!("{stdout}"));
        let x86 = cfg!(target_arch = "x86_64");
        let capped = "lanes in the baseline build (FMC_CPU_ISA=baseline)";
        match isa {
            Some(_) => assert_eq!(line.contains(capped), x86, "{line}"),
            None => {
                #[cfg(target_arch = "x86_64")]
                let has = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
                #[cfg(not(target_arch = "x86_64"))]
                let has = true;
                assert_eq!(line.contains("baseline build"), !has, "{line}");
            }
        }
        tables.push((read_table(&out, "rollouts").0, read_table(&out, "uavs").0));
    }
    assert_eq!(tables[0], tables[1]);
}

/// Runs `fmc run` on `text`, expects exit 2 with `needle` in stderr and no output folder.
fn rejects(text: &str, needle: &str) {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = tmp.path().join("bad.toml");
    std::fs::write(&file, text).unwrap();
    let out = tmp.path().join("out");
    let o = fmc(&["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(2),
        "expected exit 2 for {needle:?}; stderr: {err}"
    );
    assert!(err.contains(needle), "stderr lacks {needle:?}: {err}");
    assert!(err.contains("bad.toml"), "stderr does not name the file: {err}");
    assert!(!out.exists(), "output folder was created for bad input");
    // `check` agrees.
    let c = fmc(&["check", file.to_str().unwrap()]);
    assert_eq!(c.status.code(), Some(2));
}

const HEAD: &str = "name = \"bad\"\n";

fn explicit(offsets: &str, positions: &str, edges: &str) -> String {
    format!("{HEAD}[formation]\noffsets_m = {offsets}\npositions_m = {positions}\nedges = {edges}\n")
}

#[test]
fn bad_input_is_refused_with_exit_2_and_nothing_written() {
    let paper = format!("{HEAD}[formation]\npreset = \"paper\"\n");
    rejects(&format!("{paper}[run\n"), "bad.toml:4:");
    rejects(
        &format!("{paper}[iapf]\ndmin_m = 2.0\n"),
        "did you mean `d_min_m`",
    );
    rejects(&format!("{paper}[iapf]\ndmin_m = 2.0\n"), "bad.toml:5:1");
    rejects(&format!("{paper}[run]\nrollouts = \"many\"\n"), "run.rollouts");
    rejects(&format!("{paper}[run]\ndt_s = 0.0\n"), "run.dt_s: must be > 0");
    rejects(&format!("{paper}[run]\ndt_s = -0.01\n"), "bad.toml:5:1: run.dt_s");
    rejects(
        &format!("{paper}[iapf]\nr1_m = 5.0\n"),
        "d_min_m < r1_m < r2_m < d_max_m",
    );
    rejects(
        &format!("{paper}[nsb]\nactive_set = \"repulsiv\"\n"),
        "did you mean \"repulsive\"",
    );
    let off = "[[0.0, 0.0, 0.0], [-4.0, 4.0, 0.0], [-4.0, -4.0, 0.0]]";
    rejects(
        &explicit(
            off,
            "\"from-offsets\"",
            "[{ from = 1, to = 2, weight = -1.0 }, { from = 1, to = 3, weight = 1.0 }]",
        ),
        "weight: must be ≥ 0",
    );
    rejects(
        &explicit(off, "\"from-offsets\"", "[{ from = 1, to = 4, weight = 1.0 }]"),
        "UAV 4 does not exist",
    );
    rejects(
        &explicit(off, "\"from-offsets\"", "[{ from = 2, to = 2, weight = 1.0 }]"),
        "self-loop",
    );
    rejects(
        &explicit(
            off,
            "[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]",
            "[{ from = 1, to = 2, weight = 1.0 }]",
        ),
        "3 offsets for 2 UAVs",
    );
    let tree = "[{ from = 1, to = 2, weight = 1.0 }, { from = 3, to = 2, weight = 1.0 }]";
    rejects(
        &explicit(off, "\"from-offsets\"", tree),
        "no directed spanning tree",
    );
    // It names the UAVs the information does not reach: 1 → 2 and 3 → 2, so from U1 not U3.
    rejects(&explicit(off, "\"from-offsets\"", tree), "what U1 knows");
    rejects(&explicit(off, "\"from-offsets\"", tree), "never gets to U3,");
    rejects(&format!("{paper}[formation]\n"), "bad.toml");
    // Names are one folder name: no path, "..", control characters, not empty, not too long.
    for name in [
        "../../x",
        "/tmp/abs",
        "a/b",
        "a\\\\b",
        "",
        "a\\nb",
        " padded",
        &"n".repeat(101),
    ] {
        rejects(
            &format!("name = \"{name}\"\n[formation]\npreset = \"paper\"\n"),
            "the name becomes one folder name",
        );
    }
    // Messages that name what is wrong where it is written.
    rejects(
        &format!("{paper}[run]\ndt_s = 1e-300\n"),
        "bad.toml:5:1: run.dt_s: duration_s / dt_s = 800 s / 1e-300 s = 8e302 steps",
    );
    rejects(
        &format!("{paper}[run]\nduration_s = 1e7\n"),
        "run.duration_s: duration_s / dt_s = 10000000 s / 0.02 s",
    );
    rejects(
        &format!(
            "{HEAD}[formation]\nshape = {{ kind = \"line\", count = 100000 }}\ntopology = {{ kind = \"ring\" }}\n"
        ),
        "bad.toml:3:26: formation.shape.count: must be in 1 ..= 4096",
    );
    rejects(
        &explicit(
            "[[0.0, 0.0, 0.0], [nan, 1.0, 0.0]]",
            "\"from-offsets\"",
            "[{ from = 1, to = 2, weight = 1.0 }]",
        ),
        "formation.offsets_m[1]: must be a finite number",
    );
    rejects(
        &format!("{paper}[run]\nduration_s = 1.0\nduration_s = 2.0\n"),
        "bad.toml:6:1: TOML syntax: duplicate key `duration_s`",
    );
    rejects(
        &format!("{HEAD}[formation]\npreset = \"paper\"\nedges = []\n"),
        "cannot be given together with formation.preset",
    );
    // Mistakes in several sections are reported at once, one line each, in the file's order.
    let several = format!(
        "{paper}[run]\ndt_s = 0.0\n[iapf]\nr1_m = 5.0\n[uav]\ntau_s = -1.0\n[output]\ntrace_every_steps = 0\n"
    );
    rejects(&several, "bad.toml:5:1: run.dt_s: must be > 0, got 0\n");
    rejects(&several, "d_min_m < r1_m < r2_m < d_max_m");
    rejects(&several, "uav.tau_s");
    rejects(&several, "output.trace_every_steps");
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = tmp.path().join("bad.toml");
    std::fs::write(&file, &several).unwrap();
    let err = String::from_utf8(fmc(&["check", file.to_str().unwrap()]).stderr).unwrap();
    let at = |s: &str| err.find(s).unwrap_or_else(|| panic!("{s} not in {err}"));
    assert!(
        at("run.dt_s") < at("uav.tau_s") && at("uav.tau_s") < at("output.trace_every_steps"),
        "{err}"
    );

    // The same graph is accepted when the user says so.
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = tmp.path().join("ok.toml");
    std::fs::write(
        &file,
        explicit(off, "\"from-offsets\"", tree) + "allow_disconnected = true\n[run]\nduration_s = 1.0\n",
    )
    .unwrap();
    let o = fmc(&["check", file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("directed spanning tree: NO"));
}

#[test]
fn bad_files_and_folders_are_refused() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let missing = tmp.path().join("nope.toml");
    let o = fmc(&[
        "run",
        missing.to_str().unwrap(),
        "--out",
        tmp.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope.toml: cannot read the run file"));
    assert!(!tmp.path().join("o").exists());

    let file = short_paper(tmp.path(), 1.0, 1);
    // --out below a regular file cannot be created.
    let blocker = tmp.path().join("a-file");
    std::fs::write(&blocker, "x").unwrap();
    let o = fmc(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        blocker.join("sub").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--out"));

    // An existing folder is refused without --force, replaced with it, and a folder that is not
    // a dataset is never deleted.
    let out = tmp.path().join("ds");
    assert!(
        fmc(&["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .status
            .success()
    );
    let again = fmc(&["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
    assert!(
        fmc(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--force"
        ])
        .status
        .success()
    );
    let precious = tmp.path().join("precious");
    std::fs::create_dir(&precious).unwrap();
    std::fs::write(precious.join("thesis.tex"), "x").unwrap();
    let o = fmc(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        precious.to_str().unwrap(),
        "--force",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(precious.join("thesis.tex").exists());

    // A bad flag value is clap's exit 2 too.
    let o = fmc(&["run", file.to_str().unwrap(), "--rollouts", "0"]);
    assert_eq!(o.status.code(), Some(2));
    // Flags beyond what can run are refused, saying the bound, with nothing written.
    let out = tmp.path().join("bounded");
    for (args, needle) in [
        (vec!["--threads", "100000"], "CPUs this process may use"),
        (
            vec!["--shard", "0/99999999999"],
            "N = 99999999999 is more than the largest shard number",
        ),
    ] {
        let mut a = vec!["run", file.to_str().unwrap(), "--out", out.to_str().unwrap()];
        a.extend_from_slice(&args);
        let o = fmc(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!out.exists());
    }
}

#[test]
fn check_explains_the_paper_topology() {
    let o = fmc(&["check", repo("sweeps/paper.toml").to_str().unwrap()]);
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success());
    for needle in [
        "5 UAVs, 10 edges",
        "directed spanning tree: yes",
        "Laplacian eigenvalues",
        "γ_c",
        "converges",
        "agent-steps",
        "U2–U3 1.980 m",
    ] {
        assert!(s.contains(needle), "check output lacks {needle:?}:\n{s}");
    }
}

#[test]
fn fmc_bench_reports_rates_for_each_backend_it_ran() {
    // A functional check of the command (figures are benchmarks, never asserted): the JSON has
    // one row per backend with consistent fields, and bad sizes are refused.
    let o = fmc(&[
        "bench",
        "--backend",
        "cpu",
        "--rollouts",
        "8",
        "--steps",
        "20",
        "--repeats",
        "3",
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(d["scenario"]["uavs"], 5);
    assert_eq!(d["scenario"]["obstacles"], 2);
    let r = &d["results"][0];
    assert_eq!(r["runs"], 3);
    assert_eq!(r["agent_steps_per_run"], 5.0 * 20.0 * 8.0);
    let a = &r["agent_steps_per_s"];
    assert!(
        a["min"].as_f64().unwrap() <= a["median"].as_f64().unwrap()
            && a["median"].as_f64().unwrap() <= a["max"].as_f64().unwrap()
    );
    let o = fmc(&[
        "bench",
        "--backend",
        "cpu",
        "--uavs",
        "12",
        "--rollouts",
        "4",
        "--steps",
        "10",
        "--repeats",
        "1",
    ]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("12 UAVs, 24 edges"));
    let o = fmc(&["bench", "--uavs", "1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--uavs"));
    // Operation counts are the GPU kernels': asked of the CPU alone, a flag error.
    let o = fmc(&["bench", "--backend", "cpu", "--op-counts"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--op-counts"));
    // --set puts run-file keys on the scenario; what only the plain step has runs there, the
    // lane kernel is skipped (or refused when asked for alone), and a bad key is refused.
    let small = [
        "--backend",
        "cpu",
        "--rollouts",
        "4",
        "--steps",
        "10",
        "--repeats",
        "1",
    ];
    let with = |extra: &[&str]| {
        let mut args = vec!["bench"];
        args.extend_from_slice(&small);
        args.extend_from_slice(extra);
        fmc(&args)
    };
    let o = with(&[
        "--set",
        "links.delay_s=0.1",
        "--set",
        "links.lost_message=hold",
        "--cpu-kernel",
        "all",
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        out.contains("set: links.delay_s=0.1, links.lost_message=hold"),
        "{out}"
    );
    assert!(
        out.contains("cpu f32 lanes") && out.contains("cpu f32 plain"),
        "{out}"
    );
    for (extra, needle) in [
        (&["--set", "links.delay_x=0.1"][..], "delay_x"),
        (&["--set", "links.delay_s"][..], "--set"),
    ] {
        let o = with(extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains(needle), "{extra:?}: {err}");
    }
}

#[test]
fn fmc_claims_measures_every_claim_under_every_reading() {
    // Two rollouts keep it short; the outcome is whatever the model gives (docs/validation.md
    // holds the 100-rollout table), so only the structure is checked here.
    let tmp = crate::tempdir::tempdir().unwrap();
    let out = tmp.path().join("v.md");
    let o = fmc(&["claims", "--rollouts", "2", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(&out).unwrap();
    for needle in [
        "| repulsive |",
        "| domain |",
        "| all |",
        "| on |",
        "| off |",
        "Claim 3",
        "of 2 |",
    ] {
        assert!(md.contains(needle), "{needle:?} missing:\n{md}");
    }
    for line in md
        .lines()
        .filter(|l| l.starts_with("| repulsive") || l.starts_with("| on"))
    {
        assert!(
            line.contains("holds") || line.contains("does not hold") || line.contains("partly"),
            "{line}"
        );
    }
}

#[test]
fn generated_formations_run_and_their_size_can_be_swept() {
    // sweeps/formation-size.toml, shortened: 4 wedge sizes with a ring, 2 rollouts of 2 s.
    let tmp = crate::tempdir::tempdir().unwrap();
    let text = std::fs::read_to_string(repo("sweeps/formation-size.toml"))
        .unwrap()
        .replace("duration_s = 60.0", "duration_s = 2.0")
        .replace("rollouts = 100", "rollouts = 2");
    let file = tmp.path().join("fs.toml");
    std::fs::write(&file, text).unwrap();
    let out = tmp.path().join("o");
    let o = fmc(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backend",
        "cpu",
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (u, _) = read_table(&out, "uavs");
    let rows: usize = u.iter().map(|b| b.num_rows()).sum();
    assert_eq!(
        rows,
        2 * (5 + 10 + 20 + 50),
        "one uavs row per rollout and UAV at every size"
    );
    // A shape together with explicit offsets is refused at its line.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(
        &bad,
        "name = \"b\"\n[formation]\noffsets_m = [[0.0, 0.0, 0.0], [-6.0, 6.0, 0.0]]\nshape = { kind = \"line\", count = 2 }\ntopology = { kind = \"ring\" }\n",
    )
    .unwrap();
    let o = fmc(&["check", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("formation.shape"));
}

/// Width and height of a PNG, from its IHDR chunk.
fn png_size(b: &[u8]) -> (u32, u32) {
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    (
        u32::from_be_bytes(b[16..20].try_into().unwrap()),
        u32::from_be_bytes(b[20..24].try_into().unwrap()),
    )
}

#[test]
fn every_plot_kind_renders_a_png_and_an_svg_of_the_stated_size() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = short_paper(tmp.path(), 4.0, 3);
    let out = tmp.path().join("d");
    assert!(
        fmc(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "-q"
        ])
        .status
        .success()
    );
    let d = out.to_str().unwrap();
    for (kind, size) in [
        ("trajectories", (1000, 860)),
        ("separations", (1000, 900)),
        ("formation-error", (1000, 700)),
        ("speed", (1000, 900)),
        ("effort", (1000, 700)),
    ] {
        let png = tmp.path().join(format!("{kind}.png"));
        let svg = tmp.path().join(format!("{kind}.svg"));
        for f in [&png, &svg] {
            let o = fmc(&["plot", d, "--kind", kind, "--out", f.to_str().unwrap()]);
            assert!(
                o.status.success(),
                "{kind}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
        let b = std::fs::read(&png).unwrap();
        assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{kind}: not a PNG");
        assert_eq!(png_size(&b), size, "{kind}");
        // Not blank: a blank 1000 × 700 white PNG compresses to a few kB.
        assert!(b.len() > 20_000, "{kind}: {} bytes", b.len());
        let s = std::fs::read_to_string(&svg).unwrap();
        assert!(
            s.contains(&format!("width=\"{}\"", size.0)) && s.contains(&format!("height=\"{}\"", size.1)),
            "{kind}"
        );
        // The time series say their window: the first 5 s by default, cut to the 4 s flown.
        if ["separations", "formation-error", "speed"].contains(&kind) {
            assert!(
                s.contains("t = 0–4 s, sampled every"),
                "{kind}: no window in the title"
            );
        }
        assert!(
            s.contains("<polyline") || s.contains("<rect"),
            "{kind}: nothing drawn"
        );
    }
    // Bad requests: exit 2 with the reason.
    let o = fmc(&[
        "plot",
        d,
        "--kind",
        "speed",
        "--out",
        tmp.path().join("x.jpg").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains(".svg or .png"));
    let o = fmc(&[
        "plot",
        d,
        "--kind",
        "speed",
        "--rollout",
        "2",
        "--out",
        tmp.path().join("x.png").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no trace of point 0, rollout 2"));
    // --window picks the seconds drawn; a window after the flight, or a malformed one, is refused.
    let f = tmp.path().join("w.svg");
    let o = fmc(&[
        "plot",
        d,
        "--kind",
        "separations",
        "--window",
        "1:2.5",
        "--out",
        f.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read_to_string(&f).unwrap().contains("t = 1–2.5 s"));
    for (w, needle) in [
        ("9:10", "after the traced flight ends"),
        ("5", "START:END"),
        ("3:1", "START < END"),
    ] {
        let o = fmc(&[
            "plot",
            d,
            "--kind",
            "speed",
            "--window",
            w,
            "--out",
            f.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "--window {w}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("--window") && e.contains(needle), "--window {w}: {e}");
    }
    // --width scales a PNG, the height in proportion.
    let f = tmp.path().join("small.png");
    let o = fmc(&[
        "plot",
        d,
        "--kind",
        "speed",
        "--width",
        "500",
        "--out",
        f.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let b = std::fs::read(&f).unwrap();
    assert_eq!(png_size(&b), (500, 450));
}

/// Chromium for the browser test; a missing one fails the test, saying what to do.
fn chromium() -> &'static str {
    for c in ["/usr/bin/chromium", "/usr/bin/chromium-browser"] {
        if Path::new(c).exists() {
            return c;
        }
    }
    panic!(
        "chromium is missing: scripts/install-test-deps installs it (or run the tests without \
         --include-ignored to leave the browser test out)"
    );
}

/// A short paper dataset with its report written.
fn reported(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let file = short_paper(dir, 4.0, 3);
    let out = dir.join("d");
    assert!(
        fmc(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "-q"
        ])
        .status
        .success()
    );
    let o = fmc(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out.join("report.html")
}

/// A two-key sweep (the paper's formation, its first rollout of each point traced) with its
/// report written.
fn sweep_reported(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let file = dir.join("two-keys.toml");
    std::fs::write(
        &file,
        "name = \"two-keys\"\n[run]\nduration_s = 3.0\nrollouts = 12\n[formation]\npreset = \"paper\"\n\
         [randomize]\ninitial_position_sigma_m = 0.4\n[output]\ntrace_rollouts = 1\ntrace_every_steps = 5\n\
         [sweep]\n\"consensus.gamma\" = [1.5, 3.0]\n\"iapf.d_min_m\" = [1.5, 2.0, 2.5]\n",
    )
    .unwrap();
    let out = dir.join("s");
    let o = fmc(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backend",
        "cpu",
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = fmc(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out.join("report.html")
}

/// Nothing in the page is fetched from anywhere.
fn self_contained(html: &str) {
    for bad in ["src=\"http", "href=\"http", "<link ", "@import", "url("] {
        assert!(!html.contains(bad), "external reference {bad:?} in the report");
    }
}

#[test]
fn the_report_is_self_contained_and_says_what_holds() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let html = std::fs::read_to_string(reported(tmp.path())).unwrap();
    assert!(html.contains("<title>fmc report: paper</title>"));
    assert!(html.contains("name=\"viewport\""), "not made for phones");
    // Five plots of a traced rollout, and the exceedance curve of the minimum separation (the
    // paper's scenario has no obstacles: no clearance curve).
    assert_eq!(html.matches("<figure class=\"plot\"").count(), 6);
    assert!(html.contains("plot-exceedance-min_separation_m"));
    assert!(!html.contains("plot-exceedance-min_obstacle_clearance_m"));
    // The summary says, in words and with intervals, what holds; it comes before the figures.
    let summary = html.find("class=\"summary\"").expect("a summary");
    assert!(summary < html.find("<figure").unwrap());
    for words in [
        "<b>Collisions</b>",
        "<b>Safety violations</b>",
        "<b>Recovery</b>",
        "<b>Formation error</b>",
        "of 3 rollouts (P = ",
        "95% interval",
    ] {
        assert!(html.contains(words), "{words:?} not in the summary");
    }
    // One statistics table, sortable; the resolved configuration.
    assert_eq!(html.matches("class=\"sortable\" id=\"stats\"").count(), 1);
    assert!(html.contains("[run]"));
    self_contained(&html);
}

#[test]
fn the_sweep_report_draws_each_metric_over_the_swept_keys() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let html = std::fs::read_to_string(sweep_reported(tmp.path())).unwrap();
    // A heat map per metric of interest (no obstacles: no obstacle-hit map).
    for m in [
        "p_collision",
        "p_safety_violation",
        "min_separation_m.p5",
        "recovery_time_s.p95",
        "formation_error_final_m.p95",
    ] {
        assert!(
            html.contains(&format!("id=\"plot-sweep-{m}\"")),
            "no chart of {m}"
        );
    }
    assert!(!html.contains("plot-sweep-p_obstacle_hit"));
    assert!(html.contains("P(collision after the start) over consensus.gamma, iapf.d_min_m"));
    // Point 0 in detail: its traced flight, effort and exceedance.
    assert!(html.contains("id=\"plot-trajectories\"") && html.contains("id=\"plot-effort\""));
    // The summary names the best point by its values and how many points it is not apart from.
    assert!(html.contains("points have intervals overlapping the best one"));
    assert!(html.contains("consensus.gamma = "));
    // The statistics table: point, then the swept keys (with units), then the statistics.
    let table = &html[html.find("id=\"stats\"").unwrap()..];
    let head = &table[..table.find("</tr>").unwrap()];
    let (gamma, dmin, rollouts) = (
        head.find(">consensus.gamma<").expect("gamma column"),
        head.find(">iapf.d_min_m, m<")
            .expect("d_min column with its unit"),
        head.find(">rollouts<").unwrap(),
    );
    assert!(
        gamma < dmin && dmin < rollouts,
        "swept values are not the first columns"
    );
    assert_eq!(
        table[..table.find("</table>").unwrap()].matches("<tr>").count(),
        1 + 6
    );
    // The configuration: the run file, each point's values, point 0's resolved configuration.
    assert!(html.contains("two-keys.toml"));
    assert!(html.contains("id=\"points\""));
    assert!(html.contains("d_min_m = 1.5"), "point 0's configuration");
    self_contained(&html);
}

#[test]
#[ignore = "needs chromium: run with --include-ignored (scripts/install-test-deps)"]
fn the_reports_render_in_a_real_browser_at_desktop_and_phone_widths() {
    let chrome = chromium();
    let tmp = crate::tempdir::tempdir().unwrap();
    let flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--hide-scrollbars",
        "--virtual-time-budget=5000",
    ];
    let profile = tmp.path().join("profile");
    let user_dir = format!("--user-data-dir={}", profile.display());
    for (page, title) in [
        (reported(&tmp.path().join("paper")), "paper"),
        (sweep_reported(&tmp.path().join("sweep")), "two-keys"),
    ] {
        let url = format!("file://{}", page.display());
        // The DOM after load at each width: the page's own check marks every figure laid out
        // with a non-empty box and drawn (not blank), and measures how far the page is wider
        // than the window.
        for width in [1400, 400] {
            let dom = Command::new(chrome)
                .args(flags)
                .arg(&user_dir)
                .arg(format!("--window-size={width},900"))
                .args(["--dump-dom", &url])
                .output()
                .unwrap();
            let text = String::from_utf8_lossy(&dom.stdout);
            assert!(
                text.contains(&format!("<title>fmc report: {title}</title>")),
                "{title} at {width} px: no page\n{}",
                String::from_utf8_lossy(&dom.stderr)
            );
            assert!(
                text.contains("data-rendered=\"ok\""),
                "{title} at {width} px: a figure is missing or blank"
            );
            assert!(
                text.contains("data-overflow=\"none\""),
                "{title} at {width} px: the page overflows the window ({})",
                text.split("data-overflow=\"")
                    .nth(1)
                    .and_then(|s| s.split('"').next())
                    .unwrap_or("not measured")
            );
        }
        // A screenshot that is not blank.
        let shot = tmp.path().join(format!("{title}.png"));
        let s = Command::new(chrome)
            .args(flags)
            .arg(&user_dir)
            .args([
                &format!("--screenshot={}", shot.display()),
                "--window-size=1200,2000",
                &url,
            ])
            .output()
            .unwrap();
        let png = std::fs::read(&shot)
            .unwrap_or_else(|_| panic!("no screenshot: {}", String::from_utf8_lossy(&s.stderr)));
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert!(
            png.len() > 30_000,
            "screenshot of {} bytes looks blank",
            png.len()
        );
    }
}

#[test]
fn sweep_heatmap_and_line_charts_render_and_bad_axes_are_refused() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = tmp.path().join("g.toml");
    std::fs::write(
        &file,
        "name = \"g\"\n[run]\nduration_s = 2.0\nrollouts = 6\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.3\n[sweep]\n\"consensus.gamma\" = [1.5, 3.0]\n\"nsb.active_set\" = [\"repulsive\", \"domain\"]\n",
    )
    .unwrap();
    let out = tmp.path().join("d");
    assert!(
        fmc(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "-q"
        ])
        .status
        .success()
    );
    let d = out.to_str().unwrap();
    for (args, name) in [
        (
            vec![
                "--kind",
                "heatmap",
                "--x",
                "consensus.gamma",
                "--y",
                "nsb.active_set",
                "--metric",
                "min_separation_m.p50",
            ],
            "hm",
        ),
        (vec!["--kind", "line", "--x", "consensus.gamma"], "line"),
        // Two swept keys: the heat map takes them without --x and --y.
        (vec!["--kind", "heatmap"], "hm-auto"),
    ] {
        for ext in ["png", "svg"] {
            let f = tmp.path().join(format!("{name}.{ext}"));
            let mut a = vec!["plot", d];
            a.extend_from_slice(&args);
            a.extend_from_slice(&["--out", f.to_str().unwrap()]);
            let o = fmc(&a);
            assert!(
                o.status.success(),
                "{name}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            let b = std::fs::read(&f).unwrap();
            if ext == "png" {
                assert_eq!(png_size(&b), (1000, 700));
                assert!(b.len() > 10_000, "{name}: {} bytes", b.len());
            } else {
                let s = String::from_utf8(b).unwrap();
                assert!(s.contains("width=\"1000\"") && (s.contains("<rect") || s.contains("<polyline")));
            }
        }
    }
    // The line does not pool over the other swept key: one panel per value, and the title says so.
    let line = std::fs::read_to_string(tmp.path().join("line.svg")).unwrap();
    assert!(
        line.contains("one panel per nsb.active_set"),
        "no facets in the title"
    );
    // Panels are titled by the facet key's last dotted part where that is unambiguous.
    assert!(line.contains("active_set = repulsive") && line.contains("active_set = domain"));
    assert!(line.contains("bars: 95% Wilson interval"));
    // The heat map labels every cell with its interval, marks the best, names its scale.
    let hm = std::fs::read_to_string(tmp.path().join("hm-auto.svg")).unwrap();
    assert!(
        hm.contains("95% Wilson interval") && hm.contains("(best)"),
        "heat map labels"
    );
    assert_eq!(hm.matches("(best)").count(), 1);
    assert!(hm.contains("P(collision after the start)"));
    // A string key along x is drawn as categories; --scale log and auto are accepted.
    for args in [
        vec!["--kind", "line", "--x", "nsb.active_set"],
        vec!["--kind", "heatmap", "--scale", "log"],
        vec![
            "--kind",
            "line",
            "--scale",
            "auto",
            "--metric",
            "min_separation_m.p5",
        ],
    ] {
        let f = tmp.path().join("ok.svg");
        let mut a = vec!["plot", d];
        a.extend_from_slice(&args);
        a.extend_from_slice(&["--out", f.to_str().unwrap()]);
        let o = fmc(&a);
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    assert!(
        std::fs::read_to_string(tmp.path().join("ok.svg"))
            .unwrap()
            .contains("95% interval of the quantile")
    );
    // The same key on both axes, an unknown metric: exit 2.
    for (args, needle) in [
        (
            vec![
                "--kind",
                "heatmap",
                "--x",
                "consensus.gamma",
                "--y",
                "consensus.gamma",
            ],
            "its swept keys: consensus.gamma, nsb.active_set",
        ),
        (
            vec!["--kind", "line", "--x", "consensus.gamma", "--metric", "speed"],
            "not a metric",
        ),
    ] {
        let f = tmp.path().join("bad.svg");
        let mut a = vec!["plot", d];
        a.extend_from_slice(&args);
        a.extend_from_slice(&["--out", f.to_str().unwrap()]);
        let o = fmc(&a);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(needle),
            "{needle}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

#[test]
fn delays_are_checked_explained_by_fmc_check_and_run_on_the_cpu() {
    let paper = format!("{HEAD}[formation]\npreset = \"paper\"\n");
    // Whole steps only, within the history limit, the per-edge maximum above the base.
    rejects(
        &format!("{paper}[links]\ndelay_s = 0.03\n"),
        "links.delay_s: 0.03 s is not a whole number of steps of run.dt_s = 0.02 s",
    );
    rejects(
        &format!("{paper}[links]\ndelay_s = 0.1\ndelay_max_s = 0.04\n"),
        "links.delay_max_s: must be ≥ links.delay_s",
    );
    rejects(
        &format!("{paper}[links]\ndelay_s = 30.0\n"),
        "limit of 1000 steps",
    );
    rejects(
        &format!("{paper}[links]\ndelay_compensation = \"predict\"\n"),
        "use one of: extrapolate, none",
    );
    rejects(
        &format!("{paper}[randomize]\nown_position_sigma_m = -1.0\n"),
        "own_position_sigma_m",
    );
    rejects(
        &format!("{paper}[wind]\nturbulence = \"strong\"\n"),
        "use one of: light, moderate, severe",
    );
    rejects(
        &format!("{paper}[wind]\nturbulence = \"light\"\ngust_correlation = 1.5\n"),
        "wind.gust_correlation: must be in [0, 1]",
    );
    rejects(
        &format!("{paper}[wind]\nlength_m = [533.0, 0.0, 533.0]\n"),
        "wind.length_m[1]",
    );

    let tmp = crate::tempdir::tempdir().unwrap();
    // fmc check: the margin always, and a verdict on the configured delay.
    let margin_of = |s: &str| -> f64 {
        let line = s
            .lines()
            .find(|l| l.trim_start().starts_with("delay margin:"))
            .unwrap_or_else(|| panic!("{s}"));
        line.trim_start()["delay margin:".len()..]
            .split_whitespace()
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let o = fmc(&["check", repo("sweeps/paper.toml").to_str().unwrap()]);
    let s = String::from_utf8_lossy(&o.stdout);
    let m = margin_of(&s);
    assert!(m > 0.1 && m < 5.0, "{s}");
    for (delay, verdict) in [("0.2", "is inside it"), ("1.0", "is BEYOND it")] {
        let f = tmp.path().join(format!("d{delay}.toml"));
        std::fs::write(
            &f,
            format!("{paper}[run]\nduration_s = 2.0\nrollouts = 4\n[links]\ndelay_s = {delay}\n"),
        )
        .unwrap();
        let o = fmc(&["check", f.to_str().unwrap()]);
        let s = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success() && s.contains(verdict), "{s}");
        assert_eq!(
            margin_of(&s),
            m,
            "the margin does not depend on the configured delay"
        );
        assert!(
            s.lines().any(|l| l.starts_with("world")
                && l.contains("(dead-reckoned)")
                && l.contains("lane kernel")),
            "{s}"
        );
        // Raw delayed states have their own, smaller margin.
        let raw = tmp.path().join(format!("raw{delay}.toml"));
        std::fs::write(
            &raw,
            format!("{paper}[links]\ndelay_s = {delay}\ndelay_compensation = \"none\"\n"),
        )
        .unwrap();
        let r = String::from_utf8_lossy(&fmc(&["check", raw.to_str().unwrap()]).stdout).to_string();
        assert!(r.contains("raw delayed states"), "{r}");
        assert!(margin_of(&r) != m, "{r}");

        // fmc run on the CPU runs it on the lane kernel (the GPU's run of a delay: tests/fmc/gpu.rs).
        let out = tmp.path().join(format!("ds{delay}"));
        let o = fmc(&[
            "run",
            f.to_str().unwrap(),
            "--backend",
            "cpu",
            "--out",
            out.to_str().unwrap(),
        ]);
        let so = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{so}{}", String::from_utf8_lossy(&o.stderr));
        assert!(so.contains("lanes kernel"), "{so}");
    }
}

/// Runs a port of the step (`scripts/<script>`, python3) on `file` with `extra` arguments.
fn run_port(script: &str, file: &Path, extra: &[&str]) -> std::process::Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts").join(script);
    let mut args = vec![
        script.to_str().unwrap(),
        file.to_str().unwrap(),
        "--format",
        "json",
    ];
    args.extend_from_slice(extra);
    Command::new("python3").args(&args).output().unwrap()
}

/// What both ports must do before they report a rate: fly the exports of the paper scenario and
/// of a 12-UAV k-nearest wedge to fmc's own f64 metrics, and refuse a scenario whose γ was moved
/// by 1e-4 (so the check can fail). Returns the paper scenario's export.
fn port_agrees_with_fmc_and_sees_a_moved_gamma(script: &str, tmp: &Path) -> std::path::PathBuf {
    for (name, extra) in [
        ("paper", &["--steps", "300"][..]),
        (
            "wedge",
            &["--uavs", "12", "--topology", "k-nearest", "--steps", "150"][..],
        ),
    ] {
        let file = tmp.join(format!("{name}.json"));
        let mut args = vec!["bench", "--rollouts", "16", "--export", file.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = fmc(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains("8 rollouts with fmc's f64 metrics"));
        let p = run_port(script, &file, &["--check-only"]);
        let err = String::from_utf8_lossy(&p.stderr);
        assert!(p.status.success(), "{script} {name}: {err}");
        let d: serde_json::Value = serde_json::from_slice(&p.stdout).unwrap();
        assert_eq!(d["check"]["rollouts"], 8, "{d}");
        assert_eq!(d["check"]["agrees"], true, "{d}");
        let worst = d["check"]["largest_relative_difference"].as_f64().unwrap();
        assert!(worst < 1e-9, "{script} {name}: {worst}");
        eprintln!("{name}: {script} agrees with fmc, largest relative difference {worst:.1e}");
        // The same scenario with γ moved by 1e-4 (relative): the port must see it.
        let mut doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
        let g = doc["params"]["gamma"].as_f64().unwrap();
        doc["params"]["gamma"] = serde_json::json!(g * (1.0 + 1e-4));
        let moved = tmp.join(format!("{name}-moved.json"));
        std::fs::write(&moved, serde_json::to_vec(&doc).unwrap()).unwrap();
        let p = run_port(script, &moved, &["--check-only"]);
        let err = String::from_utf8_lossy(&p.stderr);
        assert_eq!(
            p.status.code(),
            Some(1),
            "{script} {name}: a moved γ passed: {err}"
        );
        assert!(err.contains("disagrees with fmc"), "{err}");
    }
    tmp.join("paper.json")
}

#[test]
#[ignore = "needs python3 and a C compiler with OpenMP: run with --include-ignored (scripts/install-test-deps)"]
fn the_c_port_flies_fmc_bench_exports_to_fmc_s_own_metrics() {
    // scripts/c-bench compiles the C port of the step (scripts/c-port/step.c) with the machine's
    // C compiler (the one Rust links with) and, like the JAX port, reports a rate only after it
    // has flown the export's rollouts to fmc's f64 metrics; then a short timed run reports a
    // positive rate.
    let tmp = crate::tempdir::tempdir().unwrap();
    let paper = port_agrees_with_fmc_and_sees_a_moved_gamma("c-bench", tmp.path());
    let p = run_port(
        "c-bench",
        &paper,
        &["--precision", "f32", "--rollouts", "32", "--repeats", "1"],
    );
    assert!(p.status.success(), "{}", String::from_utf8_lossy(&p.stderr));
    let d: serde_json::Value = serde_json::from_slice(&p.stdout).unwrap();
    let rate = d["agent_steps_per_s"]["median"].as_f64().unwrap();
    assert!(
        rate > 0.0 && d["precision"] == "f32" && d["rollouts"] == 32,
        "{d}"
    );
}

#[test]
#[ignore = "needs python3 with jax: run with --include-ignored (scripts/install-test-deps)"]
fn the_jax_port_flies_fmc_bench_exports_to_fmc_s_own_metrics() {
    // scripts/jax-bench is the port the speed comparison of docs/performance.md times; it
    // reports a rate only after it has flown the export's rollouts to fmc's f64 metrics. Here:
    // it agrees and sees a moved γ, and the export refuses what the ports do not model.
    crate::analytics::require_python("jax");
    let tmp = crate::tempdir::tempdir().unwrap();
    port_agrees_with_fmc_and_sees_a_moved_gamma("jax-bench", tmp.path());
    let file = tmp.path().join("wind.json");
    let o = fmc(&[
        "bench",
        "--set",
        "wind.turbulence=moderate",
        "--export",
        file.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--export") && err.contains("wind.turbulence"),
        "{err}"
    );
    assert!(!file.exists(), "nothing half-written");
}
