//! The `fmc` commands as library functions: options in, a report out. `main` only parses
//! arguments, calls these, prints, and maps errors to exit codes.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::json;

use crate::backend::{Precision, cpu};
use crate::config::{self, KSpec};
use crate::error::{Error, Result};
use crate::metrics::{RolloutRecord, Trace, UavRecord};
use crate::output::Dataset;
use crate::output::parquet::{rollouts_batch, traces_batch, uavs_batch, write_parquet};
use crate::plan::Plan;
use crate::summary::summarize;
use crate::topology;

/// Rollouts per part file: bounds memory and what an interrupted run can lose.
pub const CHUNK_ROLLOUTS: u32 = 1024;

/// Which backend `fmc run` uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BackendChoice {
    /// A hardware GPU when there is one, else the CPU.
    #[default]
    Auto,
    /// Any GPU adapter, software ones (lavapipe) included; the CPU if none works.
    Gpu,
    /// The CPU path.
    Cpu,
}

/// Options of `fmc run`.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// The run file.
    pub file: PathBuf,
    /// Output folder; default `results/<name>-<timestamp>/`.
    pub out: Option<PathBuf>,
    /// Overrides `run.rollouts`.
    pub rollouts: Option<u32>,
    /// Overrides `run.seed`.
    pub seed: Option<u64>,
    /// Backend.
    pub backend: BackendChoice,
    /// Float precision of the CPU path (the GPU path runs f32).
    pub precision: Precision,
    /// Worker threads (default: all cores).
    pub threads: Option<usize>,
    /// Replace an existing dataset folder.
    pub force: bool,
}

/// What `fmc run` did.
#[derive(Debug)]
pub struct RunReport {
    /// The dataset folder.
    pub dir: PathBuf,
    /// The text to print.
    pub text: String,
    /// Every rollout row, in (point, rollout) order.
    pub rollouts: Vec<RolloutRecord>,
}

/// Loads a run file and applies command-line overrides, re-validating the result.
pub fn load_with_overrides(file: &Path, rollouts: Option<u32>, seed: Option<u64>) -> Result<Plan> {
    let mut cfg = config::load(file)?;
    if let Some(r) = rollouts {
        if r == 0 {
            return Err(Error::Flag {
                flag: "--rollouts",
                message: "must be ≥ 1".into(),
            });
        }
        cfg.run.rollouts = r;
    }
    if let Some(s) = seed {
        cfg.run.seed = s;
    }
    Ok(Plan::new(cfg))
}

/// UTC time as `YYYYmmddTHHMMSSZ` (no date crate: days-to-civil of Howard Hinnant).
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// A rayon pool of `threads` workers (default: all cores) and its size.
pub fn thread_pool(threads: Option<usize>) -> Result<(rayon::ThreadPool, usize)> {
    let threads = match threads {
        Some(0) => {
            return Err(Error::Flag {
                flag: "--threads",
                message: "must be ≥ 1".into(),
            });
        }
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Flag {
            flag: "--threads",
            message: e.to_string(),
        })?;
    Ok((pool, threads))
}

/// Runs a configuration and writes the dataset.
pub fn run(opts: &RunOptions) -> Result<RunReport> {
    let plan = load_with_overrides(&opts.file, opts.rollouts, opts.seed)?;
    let (pool, threads) = thread_pool(opts.threads)?;
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(format!("{}-{}", plan.config.name, utc_stamp())));
    let ds = Dataset::create(&dir, opts.force)?;

    let mut notes = Vec::new();
    let mut gpu = match opts.backend {
        BackendChoice::Cpu => None,
        BackendChoice::Auto | BackendChoice::Gpu => {
            match crate::gpu::runner::GpuContext::new(opts.backend == BackendChoice::Gpu) {
                Ok(ctx) => Some(ctx),
                Err(e) => {
                    if opts.backend == BackendChoice::Gpu {
                        eprintln!("warning: --backend gpu: {e}; running on the CPU instead");
                    }
                    notes.push(format!("{e}"));
                    None
                }
            }
        }
    };
    let precision = if gpu.is_some() {
        Precision::F32
    } else {
        opts.precision
    };
    let backend_line = match &gpu {
        Some(ctx) => format!(
            "backend: gpu ({} via {}, driver {}{}, f32)",
            ctx.adapter.name,
            ctx.adapter.api,
            ctx.adapter.driver,
            if ctx.adapter.software {
                ", software adapter"
            } else {
                ""
            }
        ),
        None => format!(
            "backend: cpu ({precision}, {threads} threads{})",
            notes.first().map(|n| format!("; {n}")).unwrap_or_default()
        ),
    };
    eprintln!("{backend_line}");
    let adapter = gpu
        .as_ref()
        .map(|c| format!("{} ({}, {})", c.adapter.name, c.adapter.api, c.adapter.driver));
    let metadata: Vec<(String, String)> = vec![
        ("fmc.version".into(), env!("CARGO_PKG_VERSION").into()),
        ("fmc.config_hash".into(), plan.config_hash.clone()),
        ("fmc.seed".into(), plan.config.run.seed.to_string()),
        (
            "fmc.adapter".into(),
            adapter.clone().unwrap_or_else(|| "none".into()),
        ),
        ("fmc.config".into(), plan.config_toml.clone()),
    ];
    let mut manifest = json!({
        "fmc_version": env!("CARGO_PKG_VERSION"),
        "name": plan.config.name,
        "source_file": opts.file.display().to_string(),
        "config_hash": plan.config_hash,
        "seed": plan.config.run.seed,
        "backend": if gpu.is_some() { "gpu" } else { "cpu" },
        "adapter": adapter,
        "backend_detail": backend_line,
        "precision": precision.as_str(),
        "created_utc": utc_stamp(),
        "status": "running",
        "points": 1,
        "rollouts_per_point": plan.rollouts(),
        "steps": plan.steps,
        "uavs": plan.n,
        "edges": plan.edges.len(),
        "obstacles": plan.config.obstacles.len(),
        "agent_steps": plan.agent_steps(),
        "config": plan.config,
        "config_toml": plan.config_toml,
        "tables": { "rollouts": "rollouts/*.parquet", "uavs": "uavs/*.parquet", "traces": "traces/*.parquet" },
    });
    ds.write_manifest(&manifest)?;

    let started = Instant::now();
    let point = 0u32;
    let mut all = Vec::with_capacity(plan.rollouts() as usize);
    let mut files = 0usize;
    let mut effort_sum = vec![0.0f64; plan.n];
    let mut start = 0u32;
    while start < plan.rollouts() {
        let end = start.saturating_add(CHUNK_ROLLOUTS).min(plan.rollouts());
        let results = match gpu.as_ref().map(|ctx| ctx.run_batch(&plan, point, start..end)) {
            Some(Ok(r)) => r,
            Some(Err(e)) => {
                // Never lose finished work: the chunks already written stay, the rest runs on the CPU.
                eprintln!("warning: {e}; finishing rollouts {start}.. on the CPU path");
                gpu = None;
                pool.install(|| cpu::run_batch(&plan, opts.precision, point, start..end))
            }
            None => pool.install(|| cpu::run_batch(&plan, opts.precision, point, start..end)),
        };
        let chunk_backend = results.first().map_or("cpu", |r| r.rollout.backend);
        let mut metadata = metadata.clone();
        metadata.push(("fmc.backend".into(), chunk_backend.into()));
        metadata.push((
            "fmc.precision".into(),
            results.first().map_or("f64", |r| r.rollout.precision).into(),
        ));
        let mut rows: Vec<RolloutRecord> = Vec::with_capacity(results.len());
        let mut uavs: Vec<UavRecord> = Vec::with_capacity(results.len() * plan.n);
        let mut trace = Trace::default();
        for mut r in results {
            for u in &r.uavs {
                effort_sum[u.uav as usize - 1] += u.control_effort;
            }
            rows.push(r.rollout);
            uavs.append(&mut r.uavs);
            if let Some(t) = r.trace.as_mut() {
                trace.append(t);
            }
        }
        let name = format!("part-p{point:05}-r{start:010}.parquet");
        write_parquet(
            &ds.part_path("rollouts", &name),
            &rollouts_batch(&rows),
            &metadata,
        )?;
        write_parquet(&ds.part_path("uavs", &name), &uavs_batch(&uavs), &metadata)?;
        files += 2;
        if !trace.is_empty() {
            write_parquet(&ds.part_path("traces", &name), &traces_batch(&trace), &metadata)?;
            files += 1;
        }
        all.extend(rows);
        start = end;
    }
    let elapsed = started.elapsed().as_secs_f64();
    manifest["status"] = json!("complete");
    manifest["elapsed_s"] = json!(elapsed);
    manifest["files"] = json!(files);
    ds.write_manifest(&manifest)?;

    let mut text = String::new();
    let _ = writeln!(text, "{backend_line}");
    let _ = writeln!(
        text,
        "run {}: {} UAVs, {} rollouts × {} steps of {} s = {:.3e} agent-steps in {:.2} s ({:.3e} agent-steps/s)",
        plan.config.name,
        plan.n,
        plan.rollouts(),
        plan.steps,
        plan.config.run.dt_s,
        plan.agent_steps(),
        elapsed,
        plan.agent_steps() / elapsed.max(1e-9)
    );
    text.push('\n');
    let effort_mean: Vec<f64> = effort_sum
        .iter()
        .map(|e| e / f64::from(plan.rollouts()))
        .collect();
    text.push_str(&summarize(&all, &effort_mean, !plan.config.obstacles.is_empty()));
    let _ = writeln!(
        text,
        "\n{:<22}{}/ (rollouts/, uavs/, traces/, manifest.json)",
        "dataset",
        dir.display()
    );
    Ok(RunReport {
        dir,
        text,
        rollouts: all,
    })
}

/// `fmc check`: the resolved plan and the topology analysis, as text.
pub fn check(file: &Path) -> Result<String> {
    let plan = load_with_overrides(file, None, None)?;
    let c = &plan.config;
    let mut o = String::new();
    let _ = writeln!(o, "{}: valid", file.display());
    let _ = writeln!(o, "{:<12}{}", "name", c.name);
    let _ = writeln!(
        o,
        "{:<12}{} UAVs, {} edges, {} obstacles",
        "formation",
        plan.n,
        plan.edges.len(),
        c.obstacles.len()
    );
    let _ = writeln!(
        o,
        "{:<12}1 point × {} rollouts × {} steps ({} s at dt {} s) × {} UAVs = {:.3e} agent-steps",
        "work",
        plan.rollouts(),
        plan.steps,
        c.run.duration_s,
        c.run.dt_s,
        plan.n,
        plan.agent_steps()
    );
    let _ = writeln!(
        o,
        "{:<12}IAPF {}, NSB {} (active set {}), aux term {}, k {}, γ {}, seed {}, position jitter σ {} m",
        "readings",
        if c.iapf.enabled { "on" } else { "off" },
        if c.nsb.enabled { "on" } else { "off" },
        c.nsb.active_set.as_str(),
        if c.obstacle_field.aux { "on" } else { "off" },
        match c.iapf.k {
            KSpec::Auto => "auto (eq 11 per edge)".to_string(),
            KSpec::Value(k) => k.to_string(),
        },
        c.consensus.gamma,
        c.run.seed,
        c.randomize.initial_position_sigma_m
    );
    let _ = writeln!(
        o,
        "\nedges (i receives from j)\n  {:>4} {:>4} {:>8} {:>10} {:>12}  field at the desired length",
        "i", "j", "a_ij", "k_ij 1/s", "desired m"
    );
    let a = &c.iapf;
    for e in &plan.edges {
        let d = e.desired_length;
        let zone = if d <= a.d_min_m {
            "inside d_min!"
        } else if d <= a.r1_m {
            "repulsive part of D"
        } else if d <= a.r2_m {
            "deadband (r1, r2]: no IAPF"
        } else if d <= a.d_max_m {
            "attractive part of D: IAPF acts at rest"
        } else {
            "beyond d_max: no IAPF"
        };
        let _ = writeln!(
            o,
            "  {:>4} {:>4} {:>8} {:>10.5} {:>12.3}  {zone}",
            e.to + 1,
            e.from + 1,
            e.weight,
            e.k,
            d
        );
    }
    if !c.obstacles.is_empty() {
        let _ = writeln!(o, "\nobstacles (centre at t = 0, radius, velocity)");
        for (k, ob) in c.obstacles.iter().enumerate() {
            let _ = writeln!(
                o,
                "  {:>3}  ({:.1}, {:.1}, {:.1}) m  r {} m  v ({}, {}, {}) m/s",
                k + 1,
                ob.center_m[0],
                ob.center_m[1],
                ob.center_m[2],
                ob.radius_m,
                ob.velocity_mps[0],
                ob.velocity_mps[1],
                ob.velocity_mps[2]
            );
        }
    }
    let weighted: Vec<(usize, usize, f64)> = plan.edges.iter().map(|e| (e.from, e.to, e.weight)).collect();
    let an = topology::analyse(plan.n, &weighted, c.consensus.gamma);
    let _ = writeln!(o, "\ntopology");
    if an.roots.is_empty() {
        let _ = writeln!(
            o,
            "  directed spanning tree: NO — consensus cannot bring the formation together"
        );
    } else {
        let roots: Vec<String> = an.roots.iter().map(|r| format!("U{r}")).collect();
        let _ = writeln!(
            o,
            "  directed spanning tree: yes (possible roots: {})",
            roots.join(" ")
        );
    }
    let ev: Vec<String> = an
        .eigenvalues
        .iter()
        .map(|m| {
            if m.im.abs() < 1e-9 {
                format!("{:.4}", m.re)
            } else {
                format!("{:.4}{:+.4}i", m.re, m.im)
            }
        })
        .collect();
    let _ = writeln!(o, "  Laplacian eigenvalues (L = D − A): {}", ev.join(", "));
    let _ = writeln!(o, "  critical gain γ_c = {:.4}", an.gamma_critical);
    let verdict = if c.consensus.gamma > an.gamma_critical && an.decay_rate < 0.0 {
        format!(
            "γ = {} > γ_c: the double-integrator consensus (22) converges (slowest closed-loop root Re = {:.4} 1/s)",
            c.consensus.gamma, an.decay_rate
        )
    } else {
        format!(
            "γ = {} ≤ γ_c: the double-integrator consensus (22) does NOT converge",
            c.consensus.gamma
        )
    };
    let _ = writeln!(o, "  {verdict}");
    let _ = writeln!(
        o,
        "  (the autopilot lag and limits of the UAV model make this necessary, not sufficient)"
    );
    if c.metrics.settle_s >= c.run.duration_s {
        let _ = writeln!(
            o,
            "\nnote: metrics.settle_s = {} s is not inside the {} s horizon: formation_error_max_m will be NaN",
            c.metrics.settle_s, c.run.duration_s
        );
    }
    // Initial pairs already inside the safety distance.
    let init = &plan.positions; // before jitter
    let mut close = Vec::new();
    for i in 0..plan.n {
        for j in i + 1..plan.n {
            let d = crate::step::norm(crate::step::sub(init[i], init[j]));
            if d < a.d_min_m {
                close.push(format!("U{}–U{} {:.3} m", i + 1, j + 1, d));
            }
        }
    }
    if !close.is_empty() {
        let _ = writeln!(
            o,
            "\nnote: initial pairs closer than d_min = {} m: {}",
            a.d_min_m,
            close.join(", ")
        );
    }
    Ok(o)
}
