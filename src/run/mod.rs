//! How a run executes. `fmc run` is a sequence of stages with a type between each:
//! [`RunOptions`] → [`RunPlan`] (every check that needs no disk) → what the output folder holds
//! and what a joined dataset fixes (precision, chunking) → an [`executor`] (the CPU, or the GPU
//! falling back to the CPU) → the [`Work`] left to do → each finished unit through the
//! [`writer`], the manifest, the [`summary`]'s tally and the [`progress`] bar → a
//! [`RunSummary`].
//!
//! The step itself runs in [`cpu`] (plain and lane kernels) and [`gpu`] (wgpu); [`record`] turns
//! a rollout's accumulators into its records for all of them.

pub mod cpu;
pub mod estimate;
pub mod executor;
pub mod gpu;
pub mod plan;
pub mod progress;
pub mod record;
pub mod summary;
pub mod writer;

use std::time::Instant;

use crate::data::dataset::{self, Dataset, Existing, Identity, OpenMode, Opening, Unit};
use crate::data::manifest::{Execution, Manifest, PointEntry, RunStatus, Tables, utc_stamp};
use crate::data::records::Backend;
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::sweep::Study;
use crate::run::executor::{CpuExecutor, Executor, Fallback, GpuExecutor, UnitOutput};
use crate::run::plan::{BackendChoice, Joined, default_chunk, shard_units, units};
use crate::run::progress::Progress;
use crate::run::summary::Tally;
use crate::run::writer::{ChunkWriter, unit_finished};

pub use plan::{RunOptions, RunPlan};
pub use summary::RunSummary;

/// Runs a run file (every sweep point, or one shard of them) and writes the dataset.
pub fn run(opts: &RunOptions) -> Result<RunSummary> {
    let plan = RunPlan::from_options(opts)?;
    // What the folder holds and what a dataset there fixes, before anything is written.
    let existing = dataset::inspect(&plan.dir)?;
    let joined = plan.check_joinable(&existing)?;
    let mut opened = open_executor(&plan.ask(), joined.precision())?;
    let (dataset, joined) = open_dataset(&plan, &existing, opened.planned.precision)?;
    if let Some(p) = joined.precision()
        && p != opened.planned.precision
    {
        // A shard that started at the same moment made the dataset first, in another precision.
        opened = open_executor(&plan.ask(), Some(p))?;
    }
    let work = Work::survey(&plan, &dataset, &joined, opened.planned.precision);
    let mut manifest = start_manifest(&plan, &work, &opened, joined.own);
    dataset.write_manifest(&plan.manifest_name(), &manifest)?;
    let shown = show_backend_line(&opened.line, plan.quiet);
    let history = manifest.executions.len() - 1;
    let done = execute(&plan, &work, opened.executor, &dataset, &mut manifest)?;
    finish_manifest(&mut manifest, &work, &done);
    dataset.write_manifest(&plan.manifest_name(), &manifest)?;
    Ok(RunSummary {
        backend_line: if shown { String::new() } else { opened.line },
        shard: plan.shard,
        ran: work.rollouts - work.skipped,
        skipped: work.skipped,
        elapsed_s: done.elapsed_s,
        executions: manifest.executions.get(history..).unwrap_or_default().to_vec(),
        tally: done.tally,
        dir: plan.dir.clone(),
        manifest_name: plan.manifest_name(),
        study: plan.study,
    })
}

/// The executor of a run, with what it plans to run.
pub struct Opened {
    /// The executor.
    pub executor: Box<dyn Executor>,
    /// `backend: …`, printed at the start and in the summary.
    pub line: String,
    /// What it will run: the backend, the precision of every row, the adapter, and the kernels
    /// the study's points take (nothing counted yet).
    pub planned: Execution,
}

impl std::fmt::Debug for Opened {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Opened")
            .field("line", &self.line)
            .finish_non_exhaustive()
    }
}

/// What a command asks of the backend ([`open_executor`]).
#[derive(Clone, Copy, Debug)]
pub struct BackendAsk<'a> {
    /// The backend asked for.
    pub backend: BackendChoice,
    /// The precision asked for.
    pub precision: Option<Precision>,
    /// Worker threads asked for.
    pub threads: Option<usize>,
    /// The CPU step asked for.
    pub cpu_kernel: cpu::CpuKernel,
    /// The GPU layout asked for.
    pub gpu_kernel: Option<gpu::KernelLayout>,
    /// The study it runs.
    pub study: &'a Study,
    /// The output folder (named in messages).
    pub dir: &'a std::path::Path,
}

/// The CPU, or the GPU with the CPU to fall back on. The rows' precision is the one asked for,
/// else the joined dataset's, else the backend's own (f32 on a GPU, f64 on the CPU); a run that
/// must be f64 does not use the GPU.
pub fn open_executor(plan: &BackendAsk<'_>, dataset_precision: Option<Precision>) -> Result<Opened> {
    let wanted = plan.precision.or(dataset_precision);
    let study = plan.study;
    let mut note = String::new();
    if plan.backend != BackendChoice::Cpu {
        if wanted == Some(Precision::F64) {
            if plan.backend == BackendChoice::Gpu {
                return Err(Error::Flag {
                    flag: "--backend",
                    message: format!(
                        "gpu: the dataset in {} is f64 and the GPU path runs f32 only; continue it with --backend cpu",
                        plan.dir.display()
                    ),
                });
            }
            note = format!(
                "; {} f64, which the GPU path does not run",
                if plan.precision.is_some() {
                    "--precision"
                } else {
                    "the dataset is"
                }
            );
        } else {
            match GpuExecutor::open(plan.backend == BackendChoice::Gpu, plan.gpu_kernel) {
                Ok(gpu) => {
                    let cpu = CpuExecutor::new(plan.threads, Precision::F32, plan.cpu_kernel)?;
                    return Ok(Opened {
                        line: format!("backend: {}", gpu.describe(study)),
                        planned: planned(
                            Backend::Gpu,
                            Precision::F32,
                            gpu.kernels(study),
                            Some(gpu.adapter()),
                        ),
                        executor: Box::new(Fallback { gpu: Some(gpu), cpu }),
                    });
                }
                Err(e) => {
                    if plan.backend == BackendChoice::Gpu {
                        eprintln!("warning: --backend gpu: {e}; running on the CPU instead");
                    }
                    note = format!("; {e}");
                }
            }
        }
    }
    let precision = wanted.unwrap_or(Precision::F64);
    let cpu = CpuExecutor::new(plan.threads, precision, plan.cpu_kernel)?;
    let kernels = cpu.kernels(study);
    let isa = if kernels.contains("lanes") {
        baseline_note()
    } else {
        ""
    };
    Ok(Opened {
        line: format!(
            "backend: cpu ({precision}, {kernels} kernel, {} threads{note}{isa})",
            cpu.threads
        ),
        planned: planned(Backend::Cpu, precision, kernels, None),
        executor: Box::new(cpu),
    })
}

/// What the backend line says where the lane kernel runs its x86-64 baseline build: several
/// times slower than the AVX2 one, above all since its polynomials' fused multiply-adds are
/// libm calls there (docs/performance.md, "Fused multiply-adds in the polynomials"). Empty
/// where an AVX2 or AVX-512 build runs, and off x86-64 (where the baseline is the only build).
fn baseline_note() -> &'static str {
    if !cfg!(target_arch = "x86_64") || cpu::lanes::Isa::detect() != cpu::lanes::Isa::Baseline {
        return "";
    }
    if std::env::var("FMC_CPU_ISA").is_ok_and(|v| v == "baseline") {
        "; lanes in the baseline build (FMC_CPU_ISA=baseline): several times slower than the AVX2 build"
    } else {
        "; lanes in the baseline build: this CPU has no AVX2 + FMA, several times slower than a CPU with them"
    }
}

/// Creates the output folder or joins the dataset there, under its open lock: what the folder
/// holds is checked again there (another process may have made it a dataset since the first
/// look), then the dataset is claimed with this run's identity (written if it is the first) and
/// this run's lock on its manifest taken. Returns what the dataset fixes.
fn open_dataset(plan: &RunPlan, existing: &Existing, precision: Precision) -> Result<(Dataset, Joined)> {
    let opening = Opening::begin(&plan.dir, plan.output, existing)?;
    let joined = plan.check_joinable(&opening.inspect()?)?;
    let identity = Identity {
        name: plan.study.points[0].plan.config.name.clone(),
        config_hash: plan.study.hash.clone(),
        precision: joined.precision().unwrap_or(precision),
        fmc_version: env!("CARGO_PKG_VERSION").into(),
        chunk_rollouts: joined
            .chunk_rollouts
            .or(plan.chunk_rollouts)
            .unwrap_or_else(|| default_chunk(&plan.study)),
        created_utc: utc_stamp(),
    };
    let dataset = opening.claim(&identity, &plan.manifest_name())?;
    Ok((dataset, joined))
}

/// The units this invocation is responsible for, and which of them are still to run.
#[derive(Debug)]
pub struct Work {
    /// Rollouts per part file.
    pub chunk: u32,
    /// Every unit of this invocation (its shard's).
    pub mine: Vec<Unit>,
    /// The ones not finished yet.
    pub todo: Vec<Unit>,
    /// Rollouts of `mine`.
    pub rollouts: u64,
    /// Rollouts of the finished ones.
    pub skipped: u64,
}

impl Work {
    /// Cuts the study into units (a joined dataset keeps its chunking), keeps this shard's, and
    /// skips those a joined dataset already holds at `precision`. Temporary files a killed
    /// write left are removed.
    fn survey(plan: &RunPlan, dataset: &Dataset, joined: &Joined, precision: Precision) -> Self {
        let chunk = joined
            .chunk_rollouts
            .or(plan.chunk_rollouts)
            .unwrap_or_else(|| default_chunk(&plan.study));
        let mine = shard_units(&units(&plan.study, chunk), plan.shard);
        let joining = plan.output == OpenMode::Join;
        let mut todo = Vec::with_capacity(mine.len());
        let mut skipped = 0;
        for u in &mine {
            dataset.remove_temporaries(u);
            let traced = u.start
                < plan.study.points[u.point as usize]
                    .plan
                    .config
                    .output
                    .trace_rollouts;
            if joining && unit_finished(dataset, u, traced, &plan.study.hash, precision) {
                skipped += u64::from(u.rollouts());
            } else {
                todo.push(*u);
            }
        }
        Self {
            chunk,
            rollouts: mine.iter().map(|u| u64::from(u.rollouts())).sum(),
            mine,
            todo,
            skipped,
        }
    }
}

/// The manifest at the start: what the dataset is and what will run (`status: running`).
fn start_manifest(plan: &RunPlan, work: &Work, opened: &Opened, own: Option<Manifest>) -> Manifest {
    let study = &plan.study;
    let first = &study.points[0].plan;
    // What earlier invocations of this manifest ran (a killed one's entry may undercount: its
    // manifest is rewritten every few seconds, not after every unit).
    let mut executions: Vec<Execution> = own
        .as_ref()
        .map(|m| m.executions.iter().filter(|e| e.units > 0).cloned().collect())
        .unwrap_or_default();
    executions.push(opened.planned.clone());
    let (backend, kernels) = (opened.planned.backend, &opened.planned.kernel);
    let mut m = Manifest {
        fmc_version: env!("CARGO_PKG_VERSION").into(),
        name: first.config.name.clone(),
        source_file: plan.file.display().to_string(),
        config_hash: study.hash.clone(),
        seed: first.config.run.seed,
        backend: backend.as_str().into(),
        adapter: opened.planned.adapter.clone(),
        backend_detail: opened.line.clone(),
        precision: opened.planned.precision,
        cpu_kernel: (backend == Backend::Cpu).then(|| kernels.clone()),
        gpu_kernel: (backend == Backend::Gpu).then(|| kernels.clone()),
        created_utc: own.map_or_else(utc_stamp, |m| m.created_utc),
        status: RunStatus::Running,
        shard: plan.shard,
        chunk_rollouts: work.chunk,
        sweep_keys: study.keys.clone(),
        points: point_entries(study),
        rollouts_total: study.rollouts(),
        rollouts_this_manifest: work.rollouts,
        steps: first.steps,
        uavs: first.n,
        agent_steps: study.agent_steps(),
        config_toml: (study.points.len() == 1).then(|| first.config_toml.clone()),
        tables: Tables::default(),
        executions,
        elapsed_s: None,
        files_written: None,
        rollouts_skipped_as_finished: None,
        estimate: None,
    };
    if m.executions.len() > 1 {
        // A resumed dataset: the summary fields cover what ran before as well.
        m.summarize_executions();
    }
    m
}

fn point_entries(study: &Study) -> Vec<PointEntry> {
    study
        .points
        .iter()
        .map(|p| PointEntry {
            point: p.index,
            values: p.values.clone(),
            rollouts: p.plan.rollouts(),
            config_hash: p.plan.config_hash.clone(),
        })
        .collect()
}

/// An execution that has run nothing yet.
fn planned(backend: Backend, precision: Precision, kernel: String, adapter: Option<String>) -> Execution {
    Execution {
        backend,
        precision,
        kernel,
        adapter,
        started_utc: utc_stamp(),
        units: 0,
        rollouts: 0,
    }
}

/// How often a running manifest's executions are brought up to date (and at once when another
/// backend takes over).
const MANIFEST_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// What the execution stage produced.
struct Done {
    tally: Tally,
    elapsed_s: f64,
    files: u64,
}

/// Finished units waiting for the writer, at most: the executor runs the next unit while the
/// writer encodes and writes this one, and stops to wait when the writer falls this far behind.
const WRITE_QUEUE: usize = 1;

/// Runs the work: every finished unit is written, counted in the manifest's executions (the
/// manifest is rewritten when another backend takes over), tallied and shown as progress.
///
/// The writing runs on a thread of its own, beside the executor, so that encoding and writing
/// one unit's part files overlaps running the next. Units are written in the order they finish,
/// each one whole. Where the executor fails, the writer still writes every unit handed to it
/// before it stopped, so an error loses no finished unit. Where the writer fails, its error is
/// the one returned and the executor stops at its next unit.
fn execute(
    plan: &RunPlan,
    work: &Work,
    mut executor: Box<dyn Executor>,
    dataset: &Dataset,
    manifest: &mut Manifest,
) -> Result<Done> {
    let study = &plan.study;
    let started = Instant::now();
    let (queue, finished) = std::sync::mpsc::sync_channel::<UnitOutput>(WRITE_QUEUE);
    std::thread::scope(|scope| {
        let writer = scope.spawn(move || -> Result<(Tally, u64)> {
            let mut writer = ChunkWriter::new(dataset, study);
            let mut tally = Tally::new(study);
            let mut progress =
                Progress::new(work.rollouts, study.points.len() as u64, work.skipped, plan.quiet);
            let mut written = Instant::now();
            for out in finished {
                writer.write(&out)?;
                if count_unit(&mut manifest.executions, &out) || written.elapsed() >= MANIFEST_EVERY {
                    manifest.summarize_executions();
                    dataset.write_manifest(&plan.manifest_name(), manifest)?;
                    written = Instant::now();
                }
                tally.add(study, &out);
                let u = out.unit;
                progress.advance(
                    u64::from(u.rollouts()),
                    u.end == study.points[u.point as usize].plan.rollouts(),
                );
            }
            progress.finish();
            Ok((tally, writer.files))
        });
        let ran = executor.execute(study, &work.todo, &mut |out: UnitOutput| {
            // A closed queue means the writer stopped on an error: that error is returned below.
            queue.send(out).map_err(|_| Error::Write {
                path: dataset.dir.clone(),
                message: "the writer stopped".into(),
            })
        });
        drop(queue);
        let (tally, files) = match writer.join() {
            Ok(written) => written?,
            Err(panic) => std::panic::resume_unwind(panic),
        };
        ran?;
        Ok(Done {
            tally,
            elapsed_s: started.elapsed().as_secs_f64(),
            files,
        })
    })
}

/// Counts a finished unit in the last execution if that one ran it (the planned one, before
/// its first unit), else in a new one (the CPU taking over from a failed GPU). True when an
/// execution was added.
/// Prints the backend line on stderr (unless quiet) as the work starts, and says whether the
/// reader has seen it there: when stdout is the same terminal, the text printed after the run
/// leaves it out, so each line shows once; piped or redirected, stdout keeps it.
pub(crate) fn show_backend_line(line: &str, quiet: bool) -> bool {
    use std::io::IsTerminal as _;
    if quiet {
        return false;
    }
    eprintln!("{line}");
    std::io::stderr().is_terminal() && std::io::stdout().is_terminal()
}

pub(crate) fn count_unit(executions: &mut Vec<Execution>, out: &UnitOutput) -> bool {
    let ran = &out.ran;
    let last = executions.last_mut().expect("the planned execution");
    let added =
        if last.backend == ran.backend && last.precision == ran.precision && last.adapter == ran.adapter {
            if last.units == 0 {
                // The plan named every kernel the study's points may take; keep those that ran.
                last.kernel.clear();
            }
            false
        } else {
            executions.push(planned(
                ran.backend,
                ran.precision,
                String::new(),
                ran.adapter.clone(),
            ));
            true
        };
    let e = executions.last_mut().expect("one at least");
    if !e.kernel.split('+').any(|k| k == ran.kernel) {
        let mut k: Vec<&str> = e.kernel.split('+').filter(|k| !k.is_empty()).collect();
        k.push(ran.kernel);
        k.sort_unstable();
        e.kernel = k.join("+");
    }
    e.units += 1;
    e.rollouts += out.results.len() as u64;
    added
}

/// The manifest at the end: complete, with what ran (executions that ran nothing dropped).
fn finish_manifest(manifest: &mut Manifest, work: &Work, done: &Done) {
    manifest.status = RunStatus::Complete;
    manifest.elapsed_s = Some(done.elapsed_s);
    manifest.files_written = Some(done.files);
    manifest.rollouts_skipped_as_finished = Some(work.skipped);
    manifest.executions.retain(|e| e.units > 0);
    manifest.summarize_executions();
}
