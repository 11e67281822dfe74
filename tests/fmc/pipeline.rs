//! The run pipeline end to end: a GPU run of many chunks, a GPU that fails mid-run and hands the
//! rest to the CPU, and datasets that hold one precision.

use std::path::{Path, PathBuf};

use arrow_array::{Array, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::sweep::{GRID, fmc_env, ok, rows, write};

/// (point, rollout, backend, precision) of a row.
type Row = (u32, u32, String, String);
/// A part file, its `fmc.backend` metadata and the backends of its rows.
type Part = (PathBuf, String, Vec<String>);

/// Every row of `rollouts/` as a [`Row`], sorted, and every part file as a [`Part`].
fn who_ran(dir: &Path) -> (Vec<Row>, Vec<Part>) {
    let mut out = Vec::new();
    let mut files = Vec::new();
    let mut parts: Vec<PathBuf> = std::fs::read_dir(dir.join("rollouts"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    parts.sort();
    for p in parts {
        let meta = fmc::data::parquet::read_metadata(&p).unwrap();
        let backend_meta = meta
            .iter()
            .find(|(k, _)| k == "fmc.backend")
            .map(|(_, v)| v.clone())
            .unwrap();
        let mut backends = Vec::new();
        for b in ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&p).unwrap())
            .unwrap()
            .build()
            .unwrap()
        {
            let b = b.unwrap();
            let u = |n: &str| {
                b.column_by_name(n)
                    .unwrap()
                    .as_any()
                    .downcast_ref::<UInt32Array>()
                    .unwrap()
                    .clone()
            };
            let s = |n: &str| {
                b.column_by_name(n)
                    .unwrap()
                    .as_any()
                    .downcast_ref::<StringArray>()
                    .unwrap()
                    .clone()
            };
            let (point, rollout, backend, precision) =
                (u("point"), u("rollout"), s("backend"), s("precision"));
            for i in 0..b.num_rows() {
                out.push((
                    point.value(i),
                    rollout.value(i),
                    backend.value(i).to_string(),
                    precision.value(i).to_string(),
                ));
                backends.push(backend.value(i).to_string());
            }
        }
        files.push((p, backend_meta, backends));
    }
    out.sort();
    (out, files)
}

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_reader(std::fs::File::open(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn a_gpu_run_of_many_chunks_on_a_software_adapter_writes_the_rows_the_cpu_would() {
    crate::gpu::require_gpu("gpu_many_chunks");
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(
        tmp.path(),
        "p.toml",
        "name = \"p\"\n[run]\nduration_s = 2.0\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.3\n[output]\ntrace_rollouts = 1\n",
    );
    let f = file.to_str().unwrap();
    let (g, c) = (tmp.path().join("gpu"), tmp.path().join("cpu"));
    let common = ["--rollouts", "5", "--chunk-rollouts", "2", "-q"];
    let mut a = vec!["run", f, "--out", g.to_str().unwrap(), "--backend", "gpu"];
    a.extend_from_slice(&common);
    let text = ok(&fmc_env(&a, &[]));
    assert!(text.contains("backend: gpu"), "{text}");
    let mut a = vec![
        "run",
        f,
        "--out",
        c.to_str().unwrap(),
        "--backend",
        "cpu",
        "--precision",
        "f32",
    ];
    a.extend_from_slice(&common);
    ok(&fmc_env(&a, &[]));
    let (gr, _) = who_ran(&g);
    let (cr, _) = who_ran(&c);
    let key = |v: &[Row]| v.iter().map(|r| (r.0, r.1)).collect::<Vec<_>>();
    assert_eq!(key(&gr), (0..5).map(|r| (0, r)).collect::<Vec<_>>());
    assert_eq!(key(&gr), key(&cr));
    assert!(gr.iter().all(|r| r.2 == "gpu" && r.3 == "f32"), "{gr:?}");
    for table in ["rollouts", "uavs", "traces"] {
        assert_eq!(
            rows(&g, table).len(),
            rows(&c, table).len(),
            "{table}: as many rows as the CPU writes"
        );
        let names = |d: &Path| {
            let mut n: Vec<String> = std::fs::read_dir(d.join(table))
                .unwrap()
                .map(|e| e.unwrap().file_name().into_string().unwrap())
                .collect();
            n.sort();
            n
        };
        assert_eq!(names(&g), names(&c), "{table}: the same part files");
    }
    assert_eq!(manifest(&g)["executions"][0]["units"], 3);
}

#[test]
#[ignore = "needs a GPU adapter: run with --include-ignored (lavapipe: scripts/install-test-deps)"]
fn a_gpu_that_fails_mid_run_hands_the_rest_to_the_cpu_and_each_row_says_what_ran_it() {
    crate::gpu::require_gpu("gpu_fails_mid_run");
    // 4 points × 12 rollouts in chunks of 3: 16 units. The CPU's own f32 rows are the reference
    // for every unit the CPU takes over (the CPU path is deterministic).
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "g.toml", GRID);
    let f = file.to_str().unwrap();
    let reference = tmp.path().join("cpu");
    ok(&fmc_env(
        &[
            "run",
            f,
            "--out",
            reference.to_str().unwrap(),
            "--backend",
            "cpu",
            "--precision",
            "f32",
            "--chunk-rollouts",
            "3",
            "-q",
        ],
        &[],
    ));
    // Ungrouped, GPU call k runs unit k: call 5 fails, units 5..15 go to the CPU. Grouped (as on
    // a hardware adapter), a call runs a point's four units: call 1 fails, points 1-3 go.
    for (group, fail_at, gpu_units) in [("0", 5u32, 5u32), ("1", 1, 4)] {
        let out = tmp.path().join(format!("g{group}"));
        let o = fmc_env(
            &[
                "run",
                f,
                "--out",
                out.to_str().unwrap(),
                "--backend",
                "gpu",
                "--chunk-rollouts",
                "3",
                "-q",
            ],
            &[
                (
                    fmc::run::gpu::runner::FAIL_ENV,
                    format!("batch:{fail_at}").as_str(),
                ),
                (fmc::run::executor::GPU_GROUP_ENV, group),
            ],
        );
        let text = ok(&o);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("fails on purpose") && err.contains("on the CPU path"),
            "group {group}: {err}"
        );
        assert!(text.contains("ran on: gpu f32"), "{text}");
        let (ran, files) = who_ran(&out);
        // Every row once.
        let keys: Vec<(u32, u32)> = ran.iter().map(|r| (r.0, r.1)).collect();
        let all: Vec<(u32, u32)> = (0..4).flat_map(|p| (0..12).map(move |r| (p, r))).collect();
        assert_eq!(keys, all, "group {group}: every (point, rollout) exactly once");
        // Each row's columns say what ran it: the GPU up to the failure, the CPU after, f32 all.
        let on_gpu = |p: u32, r: u32| (p * 12 + r) < gpu_units * 3;
        for (p, r, backend, precision) in &ran {
            let want = if on_gpu(*p, *r) { "gpu" } else { "cpu" };
            assert_eq!(
                (backend.as_str(), precision.as_str()),
                (want, "f32"),
                "point {p} rollout {r}"
            );
        }
        for (path, meta, backends) in &files {
            assert!(
                backends.iter().all(|b| b == meta),
                "{}: {meta} vs {backends:?}",
                path.display()
            );
        }
        // The units the CPU took over are the CPU's own, byte for byte, in every table.
        for unit in gpu_units..16 {
            let name = format!("part-p{:05}-r{:010}.parquet", unit / 4, unit % 4 * 3);
            for table in ["rollouts", "uavs", "traces"] {
                let (a, b) = (out.join(table).join(&name), reference.join(table).join(&name));
                if table == "traces" && !b.exists() {
                    assert!(!a.exists(), "{table}/{name}");
                    continue;
                }
                assert_eq!(
                    std::fs::read(&a).unwrap(),
                    std::fs::read(&b).unwrap(),
                    "{table}/{name}"
                );
            }
        }
        for table in ["rollouts", "uavs", "traces"] {
            assert_eq!(
                rows(&out, table).len(),
                rows(&reference, table).len(),
                "{table}: row count"
            );
        }
        // The manifest records both, in the order they ran, and the dataset's one precision.
        let m = manifest(&out);
        assert_eq!(m["status"], "complete");
        assert_eq!(m["backend"], "gpu+cpu");
        assert_eq!(m["precision"], "f32");
        let ex = m["executions"].as_array().unwrap();
        assert_eq!(ex.len(), 2, "{ex:?}");
        assert_eq!(
            (ex[0]["backend"].as_str(), ex[0]["units"].as_u64()),
            (Some("gpu"), Some(u64::from(gpu_units)))
        );
        assert_eq!(
            (ex[1]["backend"].as_str(), ex[1]["units"].as_u64()),
            (Some("cpu"), Some(u64::from(16 - gpu_units)))
        );
        assert_eq!(ex[1]["precision"], "f32");
        assert!(m["gpu_kernel"].is_string() && m["cpu_kernel"] == "lanes", "{m}");
    }
}

#[test]
fn a_dataset_holds_one_precision_and_a_resume_that_differs_is_refused_naming_it() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(
        tmp.path(),
        "p.toml",
        "name = \"p\"\n[run]\nduration_s = 1.0\nrollouts = 6\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.3\n",
    );
    let f = file.to_str().unwrap();
    let d64 = tmp.path().join("d64");
    let o64 = d64.to_str().unwrap();
    let run = |extra: &[&str], out: &str| {
        let mut a = vec!["run", f, "--out", out, "--chunk-rollouts", "2", "-q"];
        a.extend_from_slice(extra);
        fmc_env(&a, &[])
    };
    ok(&run(&["--backend", "cpu"], o64));
    assert_eq!(manifest(&d64)["precision"], "f64", "the CPU's own precision");
    let before = rows(&d64, "rollouts");
    // Another precision on resume: exit 2, the flag and both precisions named, nothing changed.
    let r = run(&["--resume", "--precision", "f32", "--backend", "cpu"], o64);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--precision") && err.contains("f32") && err.contains("is f64"),
        "{err}"
    );
    assert_eq!(rows(&d64, "rollouts"), before);
    // A GPU cannot continue an f64 dataset; asking for one says so (before any GPU is opened).
    let r = run(&["--resume", "--backend", "gpu"], o64);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("f32 only"));
    let r = run(
        &["--backend", "gpu", "--precision", "f64"],
        tmp.path().join("x").to_str().unwrap(),
    );
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("--precision"));
    assert!(!tmp.path().join("x").exists());
    // The same precision, given or not, continues it.
    assert!(
        ok(&run(&["--resume", "--precision", "f64", "--backend", "cpu"], o64))
            .contains("0 rollouts run, 6 already finished")
    );
    // An f32 dataset resumed without --precision continues in f32 (not the CPU's default f64).
    let d32 = tmp.path().join("d32");
    let o32 = d32.to_str().unwrap();
    ok(&run(&["--backend", "cpu", "--precision", "f32"], o32));
    let whole = rows(&d32, "rollouts");
    for t in ["rollouts", "uavs"] {
        std::fs::remove_file(d32.join(t).join("part-p00000-r0000000002.parquet")).unwrap();
    }
    let text = ok(&run(&["--resume", "--backend", "cpu"], o32));
    assert!(
        text.contains("backend: cpu (f32") && text.contains("2 rollouts run, 4 already finished"),
        "{text}"
    );
    assert_eq!(rows(&d32, "rollouts"), whole);
    let m = manifest(&d32);
    assert_eq!(m["precision"], "f32");
    // Both invocations are on record.
    assert_eq!(m["executions"].as_array().unwrap().len(), 2, "{m}");
}

#[test]
fn a_write_that_fails_part_way_keeps_every_unit_written_before_it() {
    // The writer runs beside the executor (docs/architecture.md, "Executors"). A run resumes
    // two deleted units, and the second of them cannot be written (a directory stands where its
    // temporary file goes): the run fails naming that file, with exit code 1, and the first is
    // written whole before it.
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(
        tmp.path(),
        "w.toml",
        "name = \"w\"\n[run]\nduration_s = 1.0\nrollouts = 6\n[formation]\npreset = \"paper\"\n\
         [randomize]\ninitial_position_sigma_m = 0.3\n",
    );
    let out = tmp.path().join("d");
    let run = |extra: &[&str]| {
        let mut a = vec![
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--chunk-rollouts",
            "2",
            "--backend",
            "cpu",
            "-q",
        ];
        a.extend_from_slice(extra);
        fmc_env(&a, &[])
    };
    ok(&run(&[]));
    let whole = who_ran(&out).0;
    let part = |table: &str, start: u32| out.join(table).join(format!("part-p00000-r{start:010}.parquet"));
    for start in [2, 4] {
        for table in ["rollouts", "uavs"] {
            std::fs::remove_file(part(table, start)).unwrap();
        }
    }
    let blocker = out.join("uavs").join(".part-p00000-r0000000004.parquet.tmp");
    std::fs::create_dir(&blocker).unwrap();
    let r = run(&["--resume"]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("part-p00000-r0000000004.parquet"), "{err}");
    // Unit 2 is back, whole; unit 4 is not there at all.
    assert!(part("rollouts", 2).is_file() && part("uavs", 2).is_file());
    assert!(!part("rollouts", 4).exists() && !part("uavs", 4).exists());
    let rows = who_ran(&out).0;
    assert_eq!(
        rows,
        whole.iter().filter(|r| r.1 < 4).cloned().collect::<Vec<_>>()
    );
    // With the way clear, a resume finishes the dataset as the first run wrote it.
    std::fs::remove_dir(&blocker).unwrap();
    ok(&run(&["--resume"]));
    assert_eq!(who_ran(&out).0, whole);
}
