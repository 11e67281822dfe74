//! Scale-out for real: shards started in the same instant, the same shard started twice, runs
//! killed from their first milliseconds, and a real one-node Slurm running a job array.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::sweep::{dataset, fmc_env, ok, write};

/// 2 points × 8 rollouts of 2 s, chunks of 2: 8 units.
const SMALL: &str = "name = \"s\"\n[run]\nduration_s = 2.0\nrollouts = 8\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.3\n[output]\ntrace_rollouts = 1\ntrace_every_steps = 10\n[sweep]\n\"consensus.gamma\" = [1.5, 3.0]\n";

/// `fmc run` as a child process (no engine variables from the environment of the test).
fn spawn(args: &[&str], env: &[(&str, &str)]) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fmc"));
    c.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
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
    c.spawn().expect("run fmc")
}

fn finished(c: Child) -> (Option<i32>, String) {
    let o = c.wait_with_output().unwrap();
    (
        o.status.code(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        ),
    )
}

#[test]
fn three_shards_started_in_the_same_instant_all_succeed_and_merge_to_the_whole() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "s.toml", SMALL);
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
            "-q",
        ],
        &[],
    ));
    let want = dataset(&whole);
    for trial in 0..10 {
        let out = tmp.path().join(format!("split{trial}"));
        let o = out.to_str().unwrap();
        // Half the trials with the default backend (its adapter probe delays the start, as on
        // the machines where the race was found), half on the CPU.
        let backend = if trial % 2 == 0 { "auto" } else { "cpu" };
        let children: Vec<Child> = (0..3)
            .map(|k| {
                let shard = format!("{k}/3");
                spawn(
                    &[
                        "run",
                        f,
                        "--out",
                        o,
                        "--chunk-rollouts",
                        "2",
                        "--shard",
                        &shard,
                        "--backend",
                        backend,
                        "--threads",
                        "1",
                        "-q",
                    ],
                    &[],
                )
            })
            .collect();
        for (k, c) in children.into_iter().enumerate() {
            let (code, text) = finished(c);
            assert_eq!(code, Some(0), "trial {trial}, shard {k}: {text}");
        }
        assert_eq!(
            dataset(&out),
            want,
            "trial {trial}: the shards' rows are the whole run's"
        );
        for k in 0..3 {
            let m: serde_json::Value = serde_json::from_reader(
                std::fs::File::open(out.join(format!("manifest-shard-{k}-of-3.json"))).unwrap(),
            )
            .unwrap();
            assert_eq!(m["status"], "complete", "trial {trial}, shard {k}");
        }
    }
}

#[test]
fn the_same_shard_started_twice_is_refused_while_it_runs_and_never_doubles_a_row() {
    let tmp = crate::tempdir::tempdir().unwrap();
    // Long enough (40 units of 300 s rollouts on one thread) that the second start meets the first.
    let text = "name = \"k\"\n[run]\nduration_s = 300.0\nrollouts = 40\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.2\n";
    let file = write(tmp.path(), "k.toml", text);
    let f = file.to_str().unwrap();
    let out = tmp.path().join("o");
    let o = out.to_str().unwrap();
    let args = [
        "run",
        f,
        "--out",
        o,
        "--chunk-rollouts",
        "1",
        "--threads",
        "1",
        "--backend",
        "cpu",
        "--shard",
        "0/1",
        "-q",
    ];
    let first = spawn(&args, &[]);
    let t0 = std::time::Instant::now();
    while !out.join(".fmc-lock-manifest-shard-0-of-1.json").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the first run never started"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let (code, text) = finished(spawn(&args, &[]));
    let (first_code, first_text) = finished(first);
    assert_eq!(first_code, Some(0), "{first_text}");
    if code == Some(0) {
        // It started after the first had finished: it found every unit done.
        assert!(text.contains("0 rollouts run, 40 already finished"), "{text}");
    } else {
        assert_eq!(code, Some(2), "{text}");
        assert!(
            text.contains("another fmc process is running the shard of manifest-shard-0-of-1.json"),
            "{text}"
        );
    }
    let reference = tmp.path().join("ref");
    ok(&fmc_env(
        &[
            "run",
            f,
            "--out",
            reference.to_str().unwrap(),
            "--chunk-rollouts",
            "1",
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    ));
    assert_eq!(dataset(&out), dataset(&reference), "every row once");
}

/// Stray files a kill can leave, besides part files: none outside fmc's own names.
fn only_fmc_files(dir: &Path) {
    for e in std::fs::read_dir(dir).into_iter().flatten() {
        let n = e.unwrap().file_name().into_string().unwrap();
        let own = ["rollouts", "uavs", "traces", "dataset.json"].contains(&n.as_str())
            || n.starts_with("manifest")
            || n.starts_with(".fmc-")
            || n.ends_with(".tmp");
        assert!(own, "{}: {n} is not fmc's", dir.display());
    }
}

#[test]
fn a_run_killed_in_its_first_milliseconds_can_be_resumed_or_restarted_with_force() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "s.toml", SMALL);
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
            "-q",
        ],
        &[],
    ));
    let want = dataset(&whole);
    for (k, delay_ms) in [0u64, 2, 5, 10, 20, 40, 80].into_iter().enumerate() {
        for restart in ["--resume", "--force"] {
            let out = tmp.path().join(format!("killed-{k}-{}", &restart[2..]));
            let o = out.to_str().unwrap();
            let mut child = spawn(
                &[
                    "run",
                    f,
                    "--out",
                    o,
                    "--chunk-rollouts",
                    "2",
                    "--threads",
                    "1",
                    "-q",
                ],
                &[],
            );
            std::thread::sleep(Duration::from_millis(delay_ms));
            let _ = child.kill(); // SIGKILL
            let _ = child.wait();
            if !out.exists() {
                continue; // killed before it made anything: nothing to recover
            }
            only_fmc_files(&out);
            let text = ok(&fmc_env(&["run", f, "--out", o, restart, "-q"], &[]));
            assert!(text.contains("rollouts run"), "{text}");
            assert_eq!(dataset(&out), want, "killed after {delay_ms} ms, then {restart}");
        }
    }
    // Killed before its manifest, a plain rerun says what to do instead of "not a dataset".
    let out = tmp.path().join("fresh");
    std::fs::create_dir_all(out.join("rollouts")).unwrap();
    std::fs::create_dir_all(out.join("uavs")).unwrap();
    let o = fmc_env(&["run", f, "--out", out.to_str().unwrap(), "-q"], &[]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--force") && err.contains("--resume"), "{err}");
}

fn status(dir: &Path) -> (Option<i32>, serde_json::Value, String) {
    let o = fmc_env(&["status", dir.to_str().unwrap(), "--format", "json"], &[]);
    let table = fmc_env(&["status", dir.to_str().unwrap()], &[]);
    assert_eq!(o.status.code(), table.status.code());
    let doc = serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null);
    (
        o.status.code(),
        doc,
        format!(
            "{}{}",
            String::from_utf8_lossy(&table.stdout),
            String::from_utf8_lossy(&table.stderr)
        ),
    )
}

#[test]
fn fmc_status_says_what_a_dataset_holds_and_lacks_and_readers_agree() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let file = write(tmp.path(), "s.toml", SMALL);
    let f = file.to_str().unwrap();
    let out = tmp.path().join("d");
    let o = out.to_str().unwrap();
    let shard = |k: &str| {
        ok(&fmc_env(
            &[
                "run",
                f,
                "--out",
                o,
                "--chunk-rollouts",
                "2",
                "--shard",
                k,
                "--backend",
                "cpu",
                "-q",
            ],
            &[],
        ))
    };
    // Two of three shards: incomplete, exit 1, the third named as not started.
    shard("0/3");
    shard("2/3");
    let (code, doc, text) = status(&out);
    assert_eq!(code, Some(1), "{text}");
    assert_eq!(doc["verdict"], "incomplete");
    assert_eq!(doc["units"]["total"], 8);
    assert_eq!(
        doc["units"]["finished"], 5,
        "shards 0 and 2 hold units 0, 2, 3, 5, 6"
    );
    assert_eq!(doc["units"]["missing"], 3);
    assert_eq!(doc["rollouts_done"], 10);
    assert_eq!(doc["rollouts_total"], 16);
    assert_eq!(doc["shards"][1]["state"], "missing");
    assert_eq!(doc["shards"][0]["state"], "complete");
    assert_eq!(doc["rows"]["rollouts"], 10);
    assert_eq!(doc["rows"]["uavs"], 50);
    assert_eq!(doc["ran"][0]["backend"], "cpu");
    assert_eq!(doc["precision"], "f64");
    assert!(
        text.contains("shard 1/3: has not started") && text.contains("verdict: incomplete"),
        "{text}"
    );
    // stats, plot and report read it, each warning that it is incomplete.
    let png = tmp.path().join("e.png");
    for args in [
        vec!["stats", o, "--format", "json"],
        vec!["plot", o, "--kind", "effort", "--out", png.to_str().unwrap()],
        vec!["report", o],
    ] {
        let r = fmc_env(&args, &[]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(r.status.success(), "{args:?}: {err}");
        assert!(
            err.contains("is incomplete: 10 of 16 rollouts written") && err.contains("shard 1/3"),
            "{args:?}: {err}"
        );
    }
    // The last shard makes it complete: exit 0, no warnings.
    shard("1/3");
    let (code, doc, text) = status(&out);
    assert_eq!(code, Some(0), "{text}");
    assert_eq!(doc["verdict"], "complete");
    assert_eq!(doc["units"]["finished"], 8);
    let r = fmc_env(&["stats", o, "--format", "json"], &[]);
    assert!(r.status.success() && !String::from_utf8_lossy(&r.stderr).contains("warning"));
    // A shard running now: its units are in flight.
    let slow = write(
        tmp.path(),
        "slow.toml",
        "name = \"k\"\n[run]\nduration_s = 300.0\nrollouts = 40\n[formation]\npreset = \"paper\"\n",
    );
    let running = tmp.path().join("running");
    let child = spawn(
        &[
            "run",
            slow.to_str().unwrap(),
            "--out",
            running.to_str().unwrap(),
            "--chunk-rollouts",
            "1",
            "--threads",
            "1",
            "--backend",
            "cpu",
            "--shard",
            "0/2",
            "-q",
        ],
        &[],
    );
    let t0 = std::time::Instant::now();
    while !running.join("manifest-shard-0-of-2.json").exists() {
        assert!(t0.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(5));
    }
    let (code, doc, text) = status(&running);
    let (run_code, run_text) = finished(child);
    assert_eq!(run_code, Some(0), "{run_text}");
    assert_eq!(code, Some(1), "{text}");
    assert_eq!(doc["shards"][0]["state"], "running", "{text}");
    assert_eq!(doc["shards"][1]["state"], "missing");
    assert_eq!(doc["units"]["missing"], 20, "shard 1's units");
    assert!(doc["units"]["in_flight"].as_u64().unwrap() > 0, "{text}");
    // Files of another configuration: inconsistent, exit 2, and every reader refuses alike.
    let other = tmp.path().join("other");
    ok(&fmc_env(
        &[
            "run",
            slow.to_str().unwrap(),
            "--out",
            other.to_str().unwrap(),
            "--rollouts",
            "1",
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    ));
    std::fs::copy(
        other.join("rollouts/part-p00000-r0000000000.parquet"),
        out.join("rollouts/part-p00000-r0000000000.parquet"),
    )
    .unwrap();
    let (code, doc, text) = status(&out);
    assert_eq!(code, Some(2), "{text}");
    assert_eq!(doc["verdict"], "inconsistent");
    for args in [
        vec!["stats", o],
        vec!["plot", o, "--kind", "effort", "--out", png.to_str().unwrap()],
        vec!["report", o],
    ] {
        let r = fmc_env(&args, &[]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("mixes files of two configurations"),
            "{args:?}: {err}"
        );
    }
    // A damaged manifest: unreadable, exit 2, named, by every reader.
    std::fs::write(out.join("manifest-shard-1-of-3.json"), "{\"name\": ").unwrap();
    for args in [vec!["status", o], vec!["stats", o], vec!["report", o]] {
        let r = fmc_env(&args, &[]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("manifest-shard-1-of-3.json") && err.contains("not an fmc manifest"),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn plot_refuses_a_folder_holding_traces_of_two_configurations() {
    let tmp = crate::tempdir::tempdir().unwrap();
    let a = write(tmp.path(), "a.toml", SMALL);
    let b = write(
        tmp.path(),
        "b.toml",
        &SMALL.replace("duration_s = 2.0", "duration_s = 1.0"),
    );
    let (da, db) = (tmp.path().join("a"), tmp.path().join("b"));
    for (f, d) in [(&a, &da), (&b, &db)] {
        ok(&fmc_env(
            &[
                "run",
                f.to_str().unwrap(),
                "--out",
                d.to_str().unwrap(),
                "--backend",
                "cpu",
                "-q",
            ],
            &[],
        ));
    }
    std::fs::copy(
        db.join("traces/part-p00000-r0000000000.parquet"),
        da.join("traces/part-p00001-r0000000000.parquet"),
    )
    .unwrap();
    let png = tmp.path().join("t.png");
    let o = fmc_env(
        &[
            "plot",
            da.to_str().unwrap(),
            "--kind",
            "trajectories",
            "--out",
            png.to_str().unwrap(),
        ],
        &[],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("mixes files of two configurations: traces/"),
        "{err}"
    );
    assert!(!png.exists());
}

/// A one-node Slurm on 127.0.0.1 for one test: munged (as the munge user), slurmctld and
/// slurmd started as background daemons without systemd, everything — configuration, state,
/// spool, logs, the munge socket — under a temporary folder that `SLURM_CONF` points at. Dropped,
/// it cancels what is left and stops the daemons by their pid files.
struct Slurm {
    dir: crate::tempdir::TempDir,
}

impl Slurm {
    fn conf(&self) -> String {
        self.dir.path().join("slurm.conf").display().to_string()
    }

    fn path(&self, p: &str) -> std::path::PathBuf {
        self.dir.path().join(p)
    }

    /// A Slurm command with this cluster's configuration.
    fn cmd(&self, program: &str, args: &[&str]) -> std::process::Output {
        Command::new(program)
            .args(args)
            .env("SLURM_CONF", self.conf())
            .output()
            .unwrap_or_else(|e| panic!("{program}: {e}"))
    }

    fn start() -> Slurm {
        let why = "the Slurm test needs Debian's slurm-wlm and munge (scripts/install-test-deps installs them) and \
                   root to run slurmd; run the tests without --include-ignored to leave it out";
        for program in ["munged", "slurmctld", "slurmd", "sbatch", "runuser"] {
            let found = Command::new("sh")
                .args(["-c", &format!("command -v {program}")])
                .output()
                .is_ok_and(|o| o.status.success());
            assert!(found, "{program} is not installed: {why}");
        }
        let uid = String::from_utf8(Command::new("id").arg("-u").output().unwrap().stdout).unwrap();
        assert_eq!(uid.trim(), "0", "not root: {why}");
        let dir = crate::tempdir::tempdir().unwrap();
        let t = dir.path();
        // munged, running as munge, must be able to reach its socket folder.
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(t, std::fs::Permissions::from_mode(0o755)).unwrap();
        let munge = t.join("munge");
        for d in ["munge", "state", "spool", "logs"] {
            std::fs::create_dir(t.join(d)).unwrap();
        }
        let id = |flag: &str| {
            let o = Command::new("id").args([flag, "munge"]).output().unwrap();
            assert!(o.status.success(), "no munge user: {why}");
            String::from_utf8(o.stdout)
                .unwrap()
                .trim()
                .parse::<u32>()
                .unwrap()
        };
        let (muid, mgid) = (id("-u"), id("-g"));
        std::os::unix::fs::chown(&munge, Some(muid), Some(mgid)).unwrap();
        let key = std::path::Path::new("/etc/munge/munge.key");
        let key = if key.exists() {
            key.to_path_buf()
        } else {
            let k = munge.join("munge.key");
            let bytes: Vec<u8> = (0..1024u32)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect();
            std::fs::write(&k, bytes).unwrap();
            std::fs::set_permissions(&k, std::fs::Permissions::from_mode(0o400)).unwrap();
            std::os::unix::fs::chown(&k, Some(muid), Some(mgid)).unwrap();
            k
        };
        let socket = munge.join("munge.socket.2");
        let s = |p: &std::path::Path| p.display().to_string();
        let o = Command::new("runuser")
            .args(["-u", "munge", "--", "munged"])
            .arg(format!("--socket={}", s(&socket)))
            .arg(format!("--pid-file={}", s(&munge.join("munged.pid"))))
            .arg(format!("--log-file={}", s(&munge.join("munged.log"))))
            .arg(format!("--seed-file={}", s(&munge.join("munged.seed"))))
            .arg(format!("--key-file={}", s(&key)))
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "munged did not start: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let port = || {
            std::net::TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port()
        };
        let (ctld_port, d_port) = (port(), port());
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let conf = format!(
            "ClusterName=fmctest\nSlurmctldHost=localhost(127.0.0.1)\nSlurmUser=root\nSlurmdUser=root\n\
             AuthType=auth/munge\nAuthInfo=socket={socket}\nSlurmctldPort={ctld_port}\nSlurmdPort={d_port}\n\
             StateSaveLocation={state}\nSlurmdSpoolDir={spool}\nSlurmctldPidFile={t}/slurmctld.pid\n\
             SlurmdPidFile={t}/slurmd.pid\nSlurmctldLogFile={t}/logs/slurmctld.log\nSlurmdLogFile={t}/logs/slurmd.log\n\
             ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nSelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\nSchedulerType=sched/builtin\nReturnToService=2\nMpiDefault=none\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\n\
             JobCompType=jobcomp/none\nSwitchType=switch/none\n\
             NodeName=fmcnode NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN\n\
             PartitionName=test Nodes=fmcnode Default=YES MaxTime=INFINITE State=UP\n",
            socket = s(&socket),
            state = s(&t.join("state")),
            spool = s(&t.join("spool")),
            t = s(t),
        );
        std::fs::write(t.join("slurm.conf"), conf).unwrap();
        let cluster = Slurm { dir };
        for (program, args) in [("slurmctld", vec!["-i"]), ("slurmd", vec!["-N", "fmcnode"])] {
            let o = cluster.cmd(program, &args);
            assert!(
                o.status.success(),
                "{program} did not start: {}{}",
                String::from_utf8_lossy(&o.stderr),
                std::fs::read_to_string(cluster.path(&format!("logs/{program}.log"))).unwrap_or_default()
            );
        }
        let t0 = std::time::Instant::now();
        loop {
            let o = cluster.cmd("sinfo", &["-h", "-o", "%t"]);
            if String::from_utf8_lossy(&o.stdout).trim() == "idle" {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the Slurm node did not come up: {}{}",
                String::from_utf8_lossy(&o.stdout),
                std::fs::read_to_string(cluster.path("logs/slurmctld.log")).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        cluster
    }

    /// Submits a batch job; its id.
    fn sbatch(&self, args: &[&str]) -> String {
        let mut a = vec!["--parsable"];
        a.extend_from_slice(args);
        let o = self.cmd("sbatch", &a);
        assert!(
            o.status.success(),
            "sbatch {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8(o.stdout).unwrap().trim().to_string()
    }

    /// The job steps still queued or running, `JOBID_TASK STATE` each.
    fn queue(&self) -> Vec<String> {
        let o = self.cmd("squeue", &["-h", "-r", "-o", "%i %T"]);
        String::from_utf8_lossy(&o.stdout)
            .lines()
            .map(str::to_string)
            .collect()
    }

    fn wait_idle(&self, limit: Duration) {
        let t0 = std::time::Instant::now();
        while !self.queue().is_empty() {
            assert!(t0.elapsed() < limit, "jobs still queued: {:?}", self.queue());
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        let _ = self.cmd("scancel", &["--user=root"]);
        for pid in ["slurmd.pid", "slurmctld.pid", "munge/munged.pid"] {
            if let Ok(p) = std::fs::read_to_string(self.path(pid)) {
                let _ = Command::new("kill").arg(p.trim()).status();
            }
        }
        // Let them go before the folder does.
        std::thread::sleep(Duration::from_millis(500));
    }
}

#[test]
#[ignore = "needs Slurm (slurm-wlm, munge) and root: run with --include-ignored (scripts/install-test-deps)"]
fn a_slurm_job_array_with_a_task_cancelled_and_resubmitted_merges_to_the_unsharded_rows() {
    let slurm = Slurm::start();
    // 2 points × 480 rollouts of 300 s in chunks of 4: 240 units, 80 per shard, a few seconds
    // each on one CPU, so a cancel lands part-way.
    let text = "name = \"slurm\"\n[run]\nduration_s = 300.0\nrollouts = 480\n[formation]\npreset = \"paper\"\n[randomize]\ninitial_position_sigma_m = 0.2\n[sweep]\n\"consensus.gamma\" = [1.5, 3.0]\n";
    let file = write(slurm.dir.path(), "s.toml", text);
    let whole = slurm.path("whole");
    ok(&fmc_env(
        &[
            "run",
            file.to_str().unwrap(),
            "--out",
            whole.to_str().unwrap(),
            "--chunk-rollouts",
            "4",
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    ));
    // The job script of docs/scale-out.md: no --shard, no retry wrapper; FMC_SHARD_COUNT makes
    // any resubmitted task its own shard.
    let out = slurm.path("out");
    let script = slurm.path("job.sh");
    std::fs::write(
        &script,
        format!(
            "#!/bin/bash\nexport FMC_SHARD_COUNT=3\nexec {} run {} --out {} --chunk-rollouts 4 --backend cpu --quiet\n",
            env!("CARGO_BIN_EXE_fmc"),
            file.display(),
            out.display()
        ),
    )
    .unwrap();
    let logs = slurm.path("logs").join("%A_%a.out");
    let logs = logs.to_str().unwrap();
    let job = slurm.sbatch(&[
        "--array=0-2",
        "--cpus-per-task=1",
        "--output",
        logs,
        script.to_str().unwrap(),
    ]);
    // Cancel task 1 once it has written a few of its units.
    let parts_of_1 = || {
        (0..240)
            .filter(|u| u % 3 == 1)
            .filter(|u| {
                out.join("rollouts")
                    .join(format!("part-p{:05}-r{:010}.parquet", u / 120, u % 120 * 4))
                    .exists()
            })
            .count()
    };
    let t0 = std::time::Instant::now();
    while parts_of_1() < 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "task 1 wrote nothing in 2 minutes: {:?}",
            slurm.queue()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = slurm.cmd("scancel", &[&format!("{job}_1")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    slurm.wait_idle(Duration::from_secs(300));
    let cancelled = parts_of_1();
    assert!(
        cancelled < 80,
        "task 1 finished before the cancel ({cancelled} units): make it longer"
    );
    let (code, doc, text) = status(&out);
    assert_eq!(code, Some(1), "{text}");
    assert_eq!(doc["shards"][1]["state"], "incomplete", "{text}");
    // Resubmitted as is, the one task runs shard 1 of 3 and keeps what it had written.
    let again = slurm.sbatch(&[
        "--array=1",
        "--cpus-per-task=1",
        "--output",
        logs,
        script.to_str().unwrap(),
    ]);
    slurm.wait_idle(Duration::from_secs(300));
    let log = std::fs::read_to_string(slurm.path(&format!("logs/{again}_1.out"))).unwrap();
    let want = format!(
        ", shard 1/3: {} rollouts run, {} already finished",
        (80 - cancelled) * 4,
        cancelled * 4
    );
    assert!(
        log.contains(&want),
        "{cancelled} units were written before the cancel, so {want:?}: {log}"
    );
    assert!(
        log.contains("1 threads"),
        "SLURM_CPUS_PER_TASK=1 is the default thread count: {log}"
    );
    let (code, doc, text) = status(&out);
    assert_eq!(code, Some(0), "{text}");
    assert_eq!(doc["verdict"], "complete");
    assert_eq!(
        dataset(&out),
        dataset(&whole),
        "the array's rows are the unsharded run's"
    );
}
