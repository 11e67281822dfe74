//! How a run executes: `fmc run` from its options to the dataset and the summary, on the CPU
//! ([`cpu`]) or the GPU ([`gpu`]), with progress on stderr ([`progress`]) and the one-screen
//! summary ([`summary`]).

pub mod cpu;
pub mod gpu;
pub mod progress;
pub mod record;
pub mod summary;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::json;

use crate::data::dataset::Dataset;
use crate::data::parquet::{
    rollouts_batch, sweep_column_type, traces_batch, uavs_batch, with_sweep_columns, write_parquet,
};
use crate::data::records::{RolloutRecord, RolloutResult, Trace, UavRecord};
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::config;
use crate::model::plan::Plan;
use crate::model::sweep::Study;
use crate::run::cpu::CpuKernel;
use crate::run::summary::summarize;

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

/// One shard of a run split over machines: the work units u with u mod count = index.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// 0-based shard index.
    pub index: u32,
    /// Number of shards.
    pub count: u32,
}

impl Shard {
    /// Parses `K/N` (0 ≤ K < N); `flag` names where the text came from.
    pub fn parse(text: &str, flag: &'static str) -> Result<Self> {
        let bad = |m: String| Error::Flag { flag, message: m };
        let (k, n) = text.split_once('/').ok_or_else(|| {
            bad(format!(
                "{text:?}: write K/N, for example 0/4 (shards are numbered from 0)"
            ))
        })?;
        let k: u32 = k
            .trim()
            .parse()
            .map_err(|_| bad(format!("{text:?}: K is not a whole number")))?;
        let n: u32 = n
            .trim()
            .parse()
            .map_err(|_| bad(format!("{text:?}: N is not a whole number")))?;
        if n == 0 || k >= n {
            return Err(bad(format!(
                "{text:?}: need 0 ≤ K < N (shards are numbered 0 … N−1)"
            )));
        }
        Ok(Self { index: k, count: n })
    }

    /// The shard from the environment when `--shard` is not given: Slurm job arrays
    /// (`SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN` of `SLURM_ARRAY_TASK_COUNT`) or a
    /// Kubernetes Indexed Job (`JOB_COMPLETION_INDEX` of `FMC_SHARD_COUNT`).
    pub fn from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Self>> {
        let num = |name: &'static str| -> Result<Option<u32>> {
            get(name)
                .map(|v| {
                    v.trim().parse::<u32>().map_err(|_| Error::Flag {
                        flag: name,
                        message: format!("{v:?} is not a whole number"),
                    })
                })
                .transpose()
        };
        if let (Some(id), Some(count)) = (num("SLURM_ARRAY_TASK_ID")?, num("SLURM_ARRAY_TASK_COUNT")?) {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let k = id.checked_sub(min).unwrap_or(u32::MAX);
            return Self::parse(&format!("{k}/{count}"), "SLURM_ARRAY_TASK_ID").map(Some);
        }
        if let Some(id) = num("JOB_COMPLETION_INDEX")? {
            let Some(count) = num("FMC_SHARD_COUNT")? else {
                return Err(Error::Flag {
                    flag: "JOB_COMPLETION_INDEX",
                    message: "is set but FMC_SHARD_COUNT is not: set it to the Job's completions".into(),
                });
            };
            return Self::parse(&format!("{id}/{count}"), "JOB_COMPLETION_INDEX").map(Some);
        }
        Ok(None)
    }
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
    /// Which CPU step (default: the vectorized one up to 2048 UAVs).
    pub cpu_kernel: CpuKernel,
    /// Which GPU kernel layout (None: by formation size, `gpu::runner::auto_layout`).
    pub gpu_kernel: Option<crate::run::gpu::KernelLayout>,
    /// Worker threads (default: all cores).
    pub threads: Option<usize>,
    /// Replace an existing dataset folder.
    pub force: bool,
    /// Continue a dataset: keep its finished chunks, run the rest.
    pub resume: bool,
    /// Run one shard of the work (sharded runs always skip what is finished).
    pub shard: Option<Shard>,
    /// No progress output.
    pub quiet: bool,
    /// Rollouts per part file (default [`CHUNK_ROLLOUTS`]).
    pub chunk_rollouts: Option<u32>,
}

/// What `fmc run` did.
#[derive(Debug)]
pub struct RunReport {
    /// The dataset folder.
    pub dir: PathBuf,
    /// The text to print.
    pub text: String,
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

/// One part file's worth of work: rollouts `start..end` of point `point`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Unit {
    /// Sweep point.
    pub point: u32,
    /// First rollout.
    pub start: u32,
    /// One past the last rollout.
    pub end: u32,
}

impl Unit {
    /// The part file name shared by the three tables.
    pub fn file_name(&self) -> String {
        format!("part-p{:05}-r{:010}.parquet", self.point, self.start)
    }
}

/// The work units of a study in order: points, then chunks of `chunk` rollouts.
pub fn units(study: &Study, chunk: u32) -> Vec<Unit> {
    let mut u = Vec::new();
    for p in &study.points {
        let mut start = 0;
        while start < p.plan.rollouts() {
            let end = start.saturating_add(chunk).min(p.plan.rollouts());
            u.push(Unit {
                point: p.index,
                start,
                end,
            });
            start = end;
        }
    }
    u
}

/// Whether `unit`'s files are all in `dir`, written for the study with `hash`.
fn unit_finished(dir: &Path, unit: &Unit, traced: bool, hash: &str) -> bool {
    let name = unit.file_name();
    let rollouts = dir.join("rollouts").join(&name);
    let ok = crate::data::parquet::read_metadata(&rollouts)
        .is_some_and(|m| m.iter().any(|(k, v)| k == "fmc.config_hash" && v == hash));
    ok && dir.join("uavs").join(&name).is_file() && (!traced || dir.join("traces").join(&name).is_file())
}

/// Per point: the rollouts this invocation ran (the first `cap` of them kept for quantiles).
#[derive(Debug, Default)]
struct PointTally {
    rows: Vec<RolloutRecord>,
    ran: u64,
    effort_sum: Vec<f64>,
}

/// Runs a run file (every sweep point) and writes the dataset.
pub fn run(opts: &RunOptions) -> Result<RunReport> {
    let study = crate::model::sweep::load(
        &opts.file,
        crate::model::sweep::Overrides {
            rollouts: opts.rollouts,
            seed: opts.seed,
        },
    )?;
    let (pool, threads) = thread_pool(opts.threads)?;
    let shard = match opts.shard {
        Some(s) => Some(s),
        None => Shard::from_env(|k| std::env::var(k).ok())?,
    };
    if (opts.resume || shard.is_some()) && opts.out.is_none() {
        return Err(Error::Flag {
            flag: if opts.resume { "--resume" } else { "--shard" },
            message: "needs --out DIR: the folder every part of the run writes into".into(),
        });
    }
    if opts.resume && opts.force {
        return Err(Error::Flag {
            flag: "--resume",
            message: "and --force contradict each other: --force starts over, --resume continues".into(),
        });
    }
    if opts.chunk_rollouts == Some(0) {
        return Err(Error::Flag {
            flag: "--chunk-rollouts",
            message: "must be ≥ 1".into(),
        });
    }
    let first = &study.points[0].plan;
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(format!("{}-{}", first.config.name, utc_stamp())));
    let joining = opts.resume || shard.is_some();
    let (ds, previous) = if joining {
        Dataset::join(&dir, &study.hash)?
    } else {
        (Dataset::create(&dir, opts.force)?, None)
    };
    // A resumed dataset keeps the chunking it was started with (file names depend on it).
    let chunk = previous
        .as_ref()
        .and_then(|m| m["chunk_rollouts"].as_u64())
        .map_or(opts.chunk_rollouts.unwrap_or(CHUNK_ROLLOUTS), |c| c as u32);

    let mut notes = Vec::new();
    let mut gpu = match opts.backend {
        BackendChoice::Cpu => None,
        BackendChoice::Auto | BackendChoice::Gpu => {
            match crate::run::gpu::runner::GpuContext::new(opts.backend == BackendChoice::Gpu) {
                Ok(mut ctx) => {
                    ctx.layout = opts.gpu_kernel;
                    Some(ctx)
                }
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
    // The CPU step of each point (a sweep over formation sizes can take both).
    let kernel = distinct(
        study
            .points
            .iter()
            .map(|p| opts.cpu_kernel.resolve(p.plan.n, precision).as_str()),
    );
    // The GPU kernel layout of each point, likewise.
    let gpu_kernel = gpu
        .as_ref()
        .map(|ctx| distinct(study.points.iter().map(|p| ctx.layout_for(p.plan.n).name())));
    let backend_line = match &gpu {
        Some(ctx) => format!(
            "backend: gpu ({} via {}, driver {}{}, f32, {} kernel)",
            ctx.adapter.name,
            ctx.adapter.api,
            ctx.adapter.driver,
            if ctx.adapter.software {
                ", software adapter"
            } else {
                ""
            },
            gpu_kernel.as_deref().unwrap_or_default()
        ),
        None => format!(
            "backend: cpu ({precision}, {kernel} kernel, {threads} threads{})",
            notes.first().map(|n| format!("; {n}")).unwrap_or_default()
        ),
    };
    if !opts.quiet {
        eprintln!("{backend_line}");
    }
    let adapter = gpu
        .as_ref()
        .map(|c| format!("{} ({}, {})", c.adapter.name, c.adapter.api, c.adapter.driver));

    // Sweep columns: one per swept key, typed over all points.
    let column_types: Vec<arrow_schema::DataType> = study
        .keys
        .iter()
        .enumerate()
        .map(|(k, _)| sweep_column_type(study.points.iter().map(|p| &p.values[k].1)))
        .collect();
    let points_json: Vec<serde_json::Value> = study
        .points
        .iter()
        .map(|p| {
            let values: serde_json::Map<String, serde_json::Value> = p
                .values
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or_default()))
                .collect();
            json!({
                "point": p.index,
                "values": values,
                "rollouts": p.plan.rollouts(),
                "config_hash": p.plan.config_hash,
            })
        })
        .collect();
    let all_units = units(&study, chunk);
    let mine: Vec<Unit> = all_units
        .iter()
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|s| *i as u64 % u64::from(s.count) == u64::from(s.index)))
        .map(|(_, u)| *u)
        .collect();
    let traced = |u: &Unit| u.start < study.points[u.point as usize].plan.config.output.trace_rollouts;
    // What is already there (resume, or another run of this shard), and stray temporary files.
    let mut todo = Vec::with_capacity(mine.len());
    let mut skipped = 0u64;
    for u in &mine {
        for t in crate::data::dataset::TABLES {
            let _ = std::fs::remove_file(dir.join(t).join(format!(".{}.tmp", u.file_name())));
        }
        if joining && unit_finished(&dir, u, traced(u), &study.hash) {
            skipped += u64::from(u.end - u.start);
        } else {
            todo.push(*u);
        }
    }
    let my_rollouts: u64 = mine.iter().map(|u| u64::from(u.end - u.start)).sum();
    let manifest_name = match shard {
        Some(s) => format!("manifest-shard-{}-of-{}.json", s.index, s.count),
        None => "manifest.json".to_string(),
    };
    let mut manifest = json!({
        "fmc_version": env!("CARGO_PKG_VERSION"),
        "name": first.config.name,
        "source_file": opts.file.display().to_string(),
        "config_hash": study.hash,
        "seed": first.config.run.seed,
        "backend": if gpu.is_some() { "gpu" } else { "cpu" },
        "adapter": adapter,
        "backend_detail": backend_line,
        "precision": precision.as_str(),
        "cpu_kernel": kernel,
        "gpu_kernel": gpu_kernel,
        "created_utc": utc_stamp(),
        "status": "running",
        "shard": shard.map(|s| json!({"index": s.index, "count": s.count})),
        "chunk_rollouts": chunk,
        "sweep_keys": study.keys,
        "points": points_json,
        "rollouts_total": study.rollouts(),
        "rollouts_this_manifest": my_rollouts,
        "steps": first.steps,
        "uavs": first.n,
        "agent_steps": study.agent_steps(),
        "config_toml": if study.points.len() == 1 { json!(first.config_toml) } else { json!(null) },
        "tables": { "rollouts": "rollouts/*.parquet", "uavs": "uavs/*.parquet", "traces": "traces/*.parquet" },
    });
    ds.write_named_manifest(&manifest_name, &manifest)?;

    let started = Instant::now();
    let mut progress =
        crate::run::progress::Progress::new(my_rollouts, study.points.len() as u64, skipped, opts.quiet);
    let cap = (200_000 / study.points.len()).max(200);
    let mut tallies: Vec<PointTally> = (0..study.points.len()).map(|_| PointTally::default()).collect();
    let mut files = 0usize;
    let mut agent_steps_run = 0.0f64;
    // GPU results of the units after the current one, when one GPU call ran several (see
    // `gpu_group`): (point, first rollout not yet taken, results in rollout order).
    let mut ahead: Option<(u32, u32, std::collections::VecDeque<RolloutResult>)> = None;
    for (idx, u) in todo.iter().enumerate() {
        let point = &study.points[u.point as usize];
        let plan = &point.plan;
        let cpu_run = || {
            pool.install(|| {
                cpu::run_batch_with(plan, opts.precision, opts.cpu_kernel, u.point, u.start..u.end)
            })
        };
        let results = match &gpu {
            None => cpu_run(),
            Some(ctx) => {
                let have = matches!(&ahead, Some((p, s, _)) if *p == u.point && *s == u.start);
                let got = if have {
                    Ok(())
                } else {
                    // A software adapter's lanes are full with one chunk, and grouping would
                    // only delay its files and progress.
                    // (`FMC_GPU_GROUP_CHUNKS=1` or `0` overrides this, for tests and tuning.)
                    let group = match std::env::var(GPU_GROUP_ENV).as_deref() {
                        Ok("1") => true,
                        Ok("0") => false,
                        _ => !ctx.adapter.software,
                    };
                    let end = if group {
                        gpu_group(&todo[idx..], plan.n)
                    } else {
                        u.end
                    };
                    ctx.run_batch(plan, u.point, u.start..end)
                        .map(|r| ahead = Some((u.point, u.start, r.into())))
                };
                match got {
                    Ok(()) => {
                        let (_, next, queue) = ahead.as_mut().expect("filled above");
                        *next = u.end;
                        queue.drain(..(u.end - u.start) as usize).collect()
                    }
                    Err(e) => {
                        // Never lose finished work: the chunks already written stay, the rest
                        // runs on the CPU.
                        eprintln!(
                            "warning: {e}; finishing rollouts {}.. of point {} on the CPU path",
                            u.start, u.point
                        );
                        gpu = None;
                        ahead = None;
                        cpu_run()
                    }
                }
            }
        };
        let mut metadata: Vec<(String, String)> = vec![
            ("fmc.version".into(), env!("CARGO_PKG_VERSION").into()),
            ("fmc.config_hash".into(), study.hash.clone()),
            ("fmc.point_config_hash".into(), plan.config_hash.clone()),
            ("fmc.seed".into(), plan.config.run.seed.to_string()),
            ("fmc.point".into(), u.point.to_string()),
            (
                "fmc.adapter".into(),
                adapter.clone().unwrap_or_else(|| "none".into()),
            ),
            ("fmc.config".into(), plan.config_toml.clone()),
        ];
        metadata.push((
            "fmc.backend".into(),
            results
                .first()
                .map_or("cpu", |r| r.rollout.backend.as_str())
                .into(),
        ));
        // The CPU step that produced the chunk ("none" for a GPU chunk).
        let cpu_chunk = results
            .first()
            .is_none_or(|r| r.rollout.backend == crate::data::records::Backend::Cpu);
        metadata.push((
            "fmc.cpu_kernel".into(),
            if cpu_chunk {
                opts.cpu_kernel.resolve(plan.n, opts.precision).as_str()
            } else {
                "none"
            }
            .into(),
        ));
        // The GPU kernel layout that produced the chunk ("none" for a CPU chunk).
        metadata.push((
            "fmc.gpu_kernel".into(),
            match (&gpu, cpu_chunk) {
                (Some(ctx), false) => ctx.layout_for(plan.n).name(),
                _ => "none",
            }
            .into(),
        ));
        metadata.push((
            "fmc.precision".into(),
            results
                .first()
                .map_or("f64", |r| r.rollout.precision.as_str())
                .into(),
        ));
        let mut rows: Vec<RolloutRecord> = Vec::with_capacity(results.len());
        let mut uavs: Vec<UavRecord> = Vec::with_capacity(results.len() * plan.n);
        let mut trace = Trace::default();
        let tally = &mut tallies[u.point as usize];
        tally.effort_sum.resize(plan.n, 0.0);
        for mut r in results {
            for x in &r.uavs {
                tally.effort_sum[x.uav as usize - 1] += x.control_effort;
            }
            rows.push(r.rollout);
            uavs.append(&mut r.uavs);
            if let Some(t) = r.trace.as_mut() {
                trace.append(t);
            }
        }
        let name = u.file_name();
        // Traces and UAVs first, rollouts last: a unit counts as finished once its rollouts file exists.
        if !trace.is_empty() {
            write_parquet(&ds.part_path("traces", &name), &traces_batch(&trace), &metadata)?;
            files += 1;
        }
        write_parquet(&ds.part_path("uavs", &name), &uavs_batch(&uavs), &metadata)?;
        let columns: Vec<(String, arrow_schema::DataType, toml::Value)> = point
            .values
            .iter()
            .zip(&column_types)
            .map(|((k, v), t)| (k.clone(), t.clone(), v.clone()))
            .collect();
        write_parquet(
            &ds.part_path("rollouts", &name),
            &with_sweep_columns(rollouts_batch(&rows), &columns),
            &metadata,
        )?;
        files += 2;
        agent_steps_run += plan.n as f64 * plan.steps as f64 * f64::from(u.end - u.start);
        tally.ran += rows.len() as u64;
        let room = cap.saturating_sub(tally.rows.len());
        tally.rows.extend(rows.into_iter().take(room));
        let point_done = u.end == plan.rollouts();
        progress.advance(u64::from(u.end - u.start), point_done);
    }
    progress.finish();
    let elapsed = started.elapsed().as_secs_f64();
    manifest["status"] = json!("complete");
    manifest["elapsed_s"] = json!(elapsed);
    manifest["files_written"] = json!(files);
    manifest["rollouts_skipped_as_finished"] = json!(skipped);
    ds.write_named_manifest(&manifest_name, &manifest)?;

    let mut text = String::new();
    let _ = writeln!(text, "{backend_line}");
    let _ = writeln!(
        text,
        "run {}: {} point{} × {} UAVs{}: {} rollouts run, {} already finished; {:.3e} agent-steps in {:.2} s ({:.3e} agent-steps/s)",
        first.config.name,
        study.points.len(),
        if study.points.len() == 1 { "" } else { "s" },
        first.n,
        shard
            .map(|s| format!(", shard {}/{}", s.index, s.count))
            .unwrap_or_default(),
        my_rollouts - skipped,
        skipped,
        agent_steps_run,
        elapsed,
        agent_steps_run / elapsed.max(1e-9)
    );
    text.push_str(&point_summaries(&study, &tallies));
    let _ = writeln!(
        text,
        "\n{:<22}{}/ (rollouts/, uavs/, traces/, {manifest_name})",
        "dataset",
        dir.display()
    );
    Ok(RunReport { dir, text })
}

/// The distinct names, sorted, joined by "+" ("lanes+plain").
fn distinct<'a>(names: impl Iterator<Item = &'a str>) -> String {
    let mut k: Vec<&str> = names.collect();
    k.sort_unstable();
    k.dedup();
    k.join("+")
}

/// UAV-rollouts one GPU call holds at most: on a hardware adapter, consecutive units of a point
/// run as one GPU batch up to this size, so the GPU sees tens of thousands of invocations rather
/// than one unit's 1024 (the part files are still written unit by unit). 2^18 holds 52,428 paper rollouts, 2,621
/// of 100 UAVs, and keeps the records held for writing to tens of MB.
pub const GPU_GROUP_AGENTS: u64 = 1 << 18;
/// Set to `1` or `0` to group chunks into GPU calls or not whatever the adapter.
pub const GPU_GROUP_ENV: &str = "FMC_GPU_GROUP_CHUNKS";

/// One past the last rollout of the GPU call that starts with `units[0]`: the following units
/// of the same point that continue its range, while the group holds at most
/// [`GPU_GROUP_AGENTS`] UAV-rollouts (always at least the first unit).
fn gpu_group(units: &[Unit], n: usize) -> u32 {
    let first = units[0];
    let mut end = first.end;
    for u in &units[1..] {
        let total = u64::from(u.end - first.start) * n as u64;
        if u.point != first.point || u.start != end || total > GPU_GROUP_AGENTS {
            break;
        }
        end = u.end;
    }
    end
}

/// The end-of-run summary: the full summary of each point for a few points, one line each for many.
fn point_summaries(study: &Study, tallies: &[PointTally]) -> String {
    let mut o = String::new();
    let ran: Vec<usize> = (0..tallies.len()).filter(|&i| tallies[i].ran > 0).collect();
    let label = |i: usize| {
        let v: Vec<String> = study.points[i]
            .values
            .iter()
            .map(|(k, v)| format!("{k} = {}", crate::model::sweep::show(v)))
            .collect();
        v.join(", ")
    };
    if ran.len() <= 4 {
        for &i in &ran {
            let t = &tallies[i];
            let plan = &study.points[i].plan;
            if study.points.len() > 1 {
                let _ = writeln!(o, "\npoint {i}: {}", label(i));
            } else {
                o.push('\n');
            }
            if (t.rows.len() as u64) < t.ran {
                let _ = writeln!(o, "(summary of the first {} of {} rollouts)", t.rows.len(), t.ran);
            }
            let effort: Vec<f64> = t.effort_sum.iter().map(|e| e / t.ran as f64).collect();
            o.push_str(&summarize(&t.rows, &effort, !plan.config.obstacles.is_empty()));
        }
    } else {
        let _ = writeln!(
            o,
            "\n{:>6} {:>9} {:>13} {:>16} {:>13}  values",
            "point", "rollouts", "P(collision)", "min sep p50 m", "final e p50"
        );
        for &i in ran.iter().take(60) {
            let t = &tallies[i];
            let coll = t.rows.iter().filter(|r| r.collisions > 0).count();
            let ms: Vec<f64> = t.rows.iter().map(|r| r.min_separation_m).collect();
            let fe: Vec<f64> = t.rows.iter().map(|r| r.formation_error_final_m).collect();
            let _ = writeln!(
                o,
                "{:>6} {:>9} {:>13.3} {:>16.3} {:>13.3}  {}",
                i,
                t.ran,
                coll as f64 / t.rows.len().max(1) as f64,
                crate::statistics::quantile(&ms, 0.5),
                crate::statistics::quantile(&fe, 0.5),
                label(i)
            );
        }
        if ran.len() > 60 {
            let _ = writeln!(
                o,
                "… {} more points (fmc stats DIR --by point for all)",
                ran.len() - 60
            );
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::{GPU_GROUP_AGENTS, Unit, gpu_group};

    fn u(point: u32, start: u32, end: u32) -> Unit {
        Unit { point, start, end }
    }

    #[test]
    fn a_gpu_group_takes_the_following_chunks_of_its_point_up_to_its_size() {
        let units = [u(0, 0, 3), u(0, 3, 6), u(0, 6, 9), u(1, 0, 3), u(1, 3, 6)];
        assert_eq!(gpu_group(&units, 5), 9);
        assert_eq!(gpu_group(&units[3..], 5), 6);
        // A gap (a finished chunk skipped on resume) ends the group.
        assert_eq!(gpu_group(&[u(0, 0, 3), u(0, 6, 9)], 5), 3);
        // Size: 2^18 UAV-rollouts; one chunk always.
        let big = GPU_GROUP_AGENTS as usize / 3;
        assert_eq!(gpu_group(&units, big), 3);
        assert_eq!(gpu_group(&units, big / 2), 6);
        assert_eq!(gpu_group(&units[..1], usize::MAX / 8), 3);
    }
}
