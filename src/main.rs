//! `fmc`: thin command-line front end of the formation-mc library.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use fmc::model::Precision;
use fmc::run::cpu::CpuKernel;
use fmc::run::plan::{BackendChoice, RunOptions, parse_shard};

#[derive(Parser)]
#[command(
    name = "fmc",
    version,
    about = "Monte Carlo safety evaluation of multi-UAV formation controllers (IAPF + consensus + NSB)",
    after_help = "Examples:\n  fmc check sweeps/paper.toml                      explain a run file before it runs\n  fmc run sweeps/paper.toml                        fly it; rows in results/paper-<UTC time>/\n  fmc stats results/paper-<UTC time>               rates with intervals, quantiles\n  fmc estimate sweeps/rare-jitter.toml --event \"min_separation_m < 4.3\"\n                                                   a rare probability to ±20%\n  fmc report results/paper-<UTC time>              one HTML page with the figures\n\nDocumentation (in the repository): README.md; docs/config.md (run files), docs/dataset.md\n(columns), docs/analytics.md (stats, plots, report), docs/estimate.md (rare events),\ndocs/sweeps.md and docs/scale-out.md, docs/model.md (the model, equation by equation)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum PrecisionArg {
    F32,
    F64,
}

impl From<PrecisionArg> for Precision {
    fn from(p: PrecisionArg) -> Self {
        match p {
            PrecisionArg::F32 => Precision::F32,
            PrecisionArg::F64 => Precision::F64,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum CpuKernelArg {
    /// The vectorized step (at every formation size up to the limit of 4096 UAVs).
    Auto,
    /// The vectorized step: rollouts in SIMD lanes.
    Lanes,
    /// The plain step, one rollout at a time (the WGSL twin).
    Plain,
    /// Both, one after the other (`fmc bench` only).
    All,
}

impl CpuKernelArg {
    fn kernel(self, flag: &'static str) -> Result<CpuKernel, fmc::Error> {
        Ok(match self {
            CpuKernelArg::Auto => CpuKernel::Auto,
            CpuKernelArg::Lanes => CpuKernel::Lanes,
            CpuKernelArg::Plain => CpuKernel::Plain,
            CpuKernelArg::All => {
                return Err(fmc::Error::Flag {
                    flag,
                    message: "`all` is for `fmc bench`; pick auto, lanes or plain".into(),
                });
            }
        })
    }
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum GpuKernelArg {
    /// One invocation per rollout up to 16 UAVs (256 on a software adapter such as lavapipe),
    /// one workgroup per rollout up to 1024, the first again above.
    Auto,
    /// One invocation per rollout (shaders/step.wgsl).
    Rollout,
    /// One workgroup per rollout, one invocation per UAV (shaders/step_workgroup.wgsl).
    Workgroup,
    /// Both, one after the other (`fmc bench` only).
    All,
}

impl GpuKernelArg {
    fn layout(self, flag: &'static str) -> Result<Option<fmc::run::gpu::KernelLayout>, fmc::Error> {
        use fmc::run::gpu::KernelLayout;
        Ok(match self {
            GpuKernelArg::Auto => None,
            GpuKernelArg::Rollout => Some(KernelLayout::Rollout),
            GpuKernelArg::Workgroup => Some(KernelLayout::Workgroup),
            GpuKernelArg::All => {
                return Err(fmc::Error::Flag {
                    flag,
                    message: "`all` is for `fmc bench`; pick auto, rollout or workgroup".into(),
                });
            }
        })
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ScaleArg {
    Auto,
    Zero,
    Log,
}

#[derive(Clone, Copy, ValueEnum)]
enum PlotKindArg {
    /// A traced rollout from above: formation frame, ground frame, altitude (Figs. 12-13).
    Trajectories,
    /// Neighbour distances with d_min, r1, r2; planar and altitudinal (Fig. 10).
    Separations,
    /// Formation error and each UAV's reference-point deviation over time.
    FormationError,
    /// Speed, pitch, heading per UAV over time (Figs. 9, 11).
    Speed,
    /// Mean control effort per UAV with 95% intervals.
    Effort,
    /// A metric over two swept keys (--x, --y), the others faceted.
    Heatmap,
    /// A metric over one swept key (--x) with its 95% band.
    Line,
    /// P(column ≤ x) against x on a log axis with its 95% band (--column, --above).
    Exceedance,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum BenchBackendArg {
    Cpu,
    Gpu,
    All,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum MethodArg {
    Auto,
    Mc,
    Is,
    Ams,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum NonfiniteArg {
    /// Counted as rollouts with every event.
    Fail,
    /// Left out of every rate.
    Exclude,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum FormatArg {
    Table,
    Csv,
    Json,
}

#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    /// A hardware GPU when there is one, else the CPU.
    Auto,
    /// Any GPU adapter, software ones (lavapipe) included; the CPU if none works.
    Gpu,
    /// The CPU path (rayon).
    Cpu,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario and write its dataset (Parquet + manifest.json).
    #[command(
        after_help = "Example:\n  fmc run sweeps/paper.toml --rollouts 1000 --out results/paper --force"
    )]
    Run {
        /// The run file (TOML; see docs/config.md).
        file: PathBuf,
        /// Output folder [default: results/<name>-<timestamp>/].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Rollouts per point (overrides run.rollouts).
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
        rollouts: Option<u32>,
        /// Run seed (overrides run.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Backend.
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// Float precision of the rows [default: the dataset's when continuing one, else f32 on a
        /// GPU and f64 (the reference) on the CPU]; f64 runs on the CPU.
        #[arg(long, value_enum)]
        precision: Option<PrecisionArg>,
        /// CPU step: the vectorized one (lanes), the plain one, or auto (lanes, at every size).
        #[arg(long, value_enum, default_value = "auto")]
        cpu_kernel: CpuKernelArg,
        /// GPU kernel layout: per rollout, per UAV (a workgroup per rollout), or auto
        /// (per rollout up to 16 UAVs, 256 on a software adapter; per UAV up to 1024).
        #[arg(long, value_enum, default_value = "auto")]
        gpu_kernel: GpuKernelArg,
        /// Worker threads [default: all cores].
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        threads: Option<u64>,
        /// Replace an existing dataset folder.
        #[arg(long)]
        force: bool,
        /// Continue the dataset in --out: keep its finished part files (same config hash only),
        /// remove stray temporary files, run the rest.
        #[arg(long)]
        resume: bool,
        /// Run shard K of N (0 ≤ K < N) of the (point, chunk) work into --out; without it,
        /// SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT or JOB_COMPLETION_INDEX/FMC_SHARD_COUNT.
        #[arg(long, value_name = "K/N")]
        shard: Option<String>,
        /// No progress output on stderr.
        #[arg(long, short)]
        quiet: bool,
        /// Rollouts per part file [default: 1024, more for very short rollouts, up to 16384:
        /// docs/dataset.md]; a resumed dataset keeps its own.
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
        chunk_rollouts: Option<u32>,
    },
    /// Estimate P(event) at each point with an interval, stopping when it is tight enough or a
    /// budget is spent (docs/estimate.md).
    #[command(
        after_help = "Every rollout it runs is written to the dataset with its stage and weight; estimate.json holds\nthe estimates, the stages and the SQL that recomputes each p from the rows. Budgets are per point;\nwithout any, at most 1,000,000 rollouts a point.\n\nExamples:\n  fmc estimate sweeps/paper.toml --event \"collisions > 0\" --rel-ci 0.3 --max-seconds 600\n  fmc estimate run.toml --event \"min_separation_m < 1.5 or obstacle_hits > 0\" --method ams --format json"
    )]
    Estimate {
        /// The run file.
        file: PathBuf,
        /// The event: comparisons of rollout metrics with numbers (<, <=, >, >=, ==, !=),
        /// joined by `and`, `or` and parentheses, e.g. "min_separation_m < 1.5 and collisions > 0".
        #[arg(long)]
        event: String,
        /// mc (plain Monte Carlo), is (importance sampling of the initial jitter, cross-entropy
        /// proposal), ams (adaptive multilevel splitting, for per-step randomness), or auto
        /// (ams, else is, else mc, by the run file's randomness and the event; it says why).
        #[arg(long, value_enum, default_value = "auto")]
        method: MethodArg,
        /// Confidence level of the interval.
        #[arg(long, default_value_t = 0.95)]
        confidence: f64,
        /// Stop when the interval's half-width is at most this fraction of p.
        #[arg(long, default_value_t = 0.2)]
        rel_ci: f64,
        /// Rollouts per point at most (splitting: every branch counts) [default: 1,000,000
        /// when no budget is given].
        #[arg(long)]
        max_rollouts: Option<u64>,
        /// UAV-steps per point at most.
        #[arg(long)]
        max_agent_steps: Option<f64>,
        /// Seconds per point at most.
        #[arg(long)]
        max_seconds: Option<f64>,
        /// Run seed (overrides run.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Only this sweep point [default: every point].
        #[arg(long)]
        point: Option<u32>,
        /// The dataset folder [default: results/<name>-estimate-<timestamp>/].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace an existing dataset folder.
        #[arg(long)]
        force: bool,
        /// Output format.
        #[arg(long, value_enum, default_value = "table")]
        format: FormatArg,
        /// Backend of mc and is (ams runs on the CPU).
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendArg,
        /// Float precision of the rows [default: f32 on a GPU, f64 on the CPU].
        #[arg(long, value_enum)]
        precision: Option<PrecisionArg>,
        /// Worker threads [default: all cores].
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        threads: Option<u64>,
        /// Particles per splitting replicate.
        #[arg(long, default_value_t = 100)]
        particles: u32,
        /// No progress on stderr.
        #[arg(long, short)]
        quiet: bool,
    },
    /// Run a scenario on the GPU and the CPU and compare: one step, a short horizon, statistics.
    #[command(
        after_help = "Exit status: 0 when the backends agree within the stated tolerances, 1 when they\ndo not, 2 for bad input or no GPU adapter.\n\nExample:\n  fmc verify sweeps/paper.toml --rollouts 1000"
    )]
    Verify {
        /// The run file.
        file: PathBuf,
        /// Rollouts of the statistical comparison (overrides run.rollouts).
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
        rollouts: Option<u32>,
        /// Run seed (overrides run.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Precision of the CPU side (the GPU runs f32): f32 compares the twins like for like;
        /// f64 also shows what single precision itself changes.
        #[arg(long, value_enum, default_value = "f32")]
        precision: PrecisionArg,
        /// Worker threads of the CPU side [default: all cores].
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        threads: Option<u64>,
        /// GPU kernel layout to check: auto (the one `fmc run` picks), rollout or workgroup.
        #[arg(long, value_enum, default_value = "auto")]
        gpu_kernel: GpuKernelArg,
    },
    /// Statistics of a dataset: rates with Wilson intervals, quantiles, effort, per group.
    #[command(
        after_help = "Examples:\n  fmc stats results/paper\n  fmc stats results/sweep --by nsb.active_set --by iapf.k --format json"
    )]
    Stats {
        /// The dataset folder (what `fmc run --out` wrote).
        dir: PathBuf,
        /// Group by these columns of rollouts/ (repeatable) [default: point].
        #[arg(long)]
        by: Vec<String>,
        /// Output format [default: table on a terminal, json otherwise].
        #[arg(long, value_enum)]
        format: Option<FormatArg>,
        /// How the rates count rollouts that went non-finite: as rollouts with every event
        /// (fail, the conservative default) or not at all (exclude).
        #[arg(long, value_enum, default_value = "fail")]
        nonfinite: NonfiniteArg,
        /// The table with every column (the start's events, all quantiles, clearance, formation
        /// error, effort); by default it fits 100 columns.
        #[arg(long)]
        wide: bool,
    },
    /// Measure agent-steps per second of the step on the CPU and/or GPU (not a test).
    #[command(
        after_help = "Examples:\n  fmc bench --backend all --rollouts 4096 --obstacles 2 --precision f32\n  fmc bench --uavs 100 --rollouts 256 --steps 200 --format json"
    )]
    Bench {
        /// Which backends.
        #[arg(long, value_enum, default_value = "all")]
        backend: BenchBackendArg,
        /// UAVs: with --topology paper (the default) and 5 UAVs the paper scenario; otherwise a
        /// wedge of this many UAVs.
        #[arg(long, default_value_t = 5)]
        uavs: usize,
        /// Topology of a generated wedge: ring, k-nearest, tree, random-spanning, complete
        /// [default: paper for 5 UAVs, else ring].
        #[arg(long)]
        topology: Option<String>,
        /// Random spheres ahead of the formation.
        #[arg(long, default_value_t = 2)]
        obstacles: u32,
        /// Rollouts per timed run.
        #[arg(long, default_value_t = 4096)]
        rollouts: u32,
        /// Steps per rollout.
        #[arg(long, default_value_t = 500)]
        steps: u64,
        /// Timed runs after one warm-up.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Precision of the CPU path.
        #[arg(long, value_enum, default_value = "f32")]
        precision: PrecisionArg,
        /// CPU step: auto (lanes, at every size), lanes, plain, or all.
        #[arg(long, value_enum, default_value = "auto")]
        cpu_kernel: CpuKernelArg,
        /// GPU kernel layout: auto, rollout, workgroup, or all (both).
        #[arg(long, value_enum, default_value = "auto")]
        gpu_kernel: GpuKernelArg,
        /// CPU threads [default: all cores].
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        threads: Option<u64>,
        /// Output format.
        #[arg(long, value_enum, default_value = "table")]
        format: FormatArg,
        /// A run-file key set on top of the bench's scenario, KEY=VALUE (repeatable), such as
        /// links.delay_s=0.1, wind.turbulence=moderate or uav.model=bank-to-turn.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Instead of timing, count what the GPU kernels execute per agent-step (loads and
        /// stores by address space, barriers, arithmetic, built-in functions), from their naga
        /// IR rewritten with counters; one run each, slow (docs/gpu.md).
        #[arg(long)]
        op_counts: bool,
        /// Instead of timing, write the bench's scenario resolved to what the step reads
        /// (parameters, graph, the first 8 rollouts' starts and obstacles) with fmc's f64
        /// metrics of those rollouts, as JSON, for a port of the step to fly and check
        /// (scripts/jax-bench, scripts/c-bench; docs/performance.md, "Ports of the step").
        #[arg(long, value_name = "FILE", conflicts_with = "op_counts")]
        export: Option<PathBuf>,
    },
    /// Measure the paper's Section V claims under each NSB reading and print them as Markdown.
    #[command(
        after_help = "Example (how docs/validation.md is made):\n  fmc claims --rollouts 100 --out docs/validation.md"
    )]
    Claims {
        /// Rollouts per scenario and reading.
        #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(2..))]
        rollouts: u32,
        /// CPU threads [default: all cores].
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        threads: Option<u64>,
        /// Write the Markdown to this file instead of standard output.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Draw a chart of a dataset into a PNG or SVG file.
    #[command(
        after_help = "Examples:\n  fmc plot results/paper --kind trajectories --out paper-top.png\n  fmc plot results/paper --kind separations --out fig10.svg            the first 5 s\n  fmc plot results/paper --kind speed --window all --out fig11.png\n  fmc plot results/gains --kind heatmap --metric min_separation_m.p5 --out gains.png\n\nDocumentation: docs/analytics.md."
    )]
    Plot {
        /// The dataset folder.
        dir: PathBuf,
        /// What to draw.
        #[arg(long, value_enum)]
        kind: PlotKindArg,
        /// Output file, .png or .svg.
        #[arg(long)]
        out: PathBuf,
        /// Sweep point.
        #[arg(long, default_value_t = 0)]
        point: u32,
        /// Rollout (a traced one) for the time-series kinds.
        #[arg(long, default_value_t = 0)]
        rollout: u32,
        /// Swept key along x (heatmap, line) [default: the swept key(s), when one (line) or two
        /// (heatmap)].
        #[arg(long)]
        x: Option<String>,
        /// Swept key along y (heatmap) [default: the other swept key of two].
        #[arg(long)]
        y: Option<String>,
        /// Metric of heatmap and line: p_collision, p_safety_violation, p_obstacle_hit, or
        /// <metric>.<p1|p5|p50|p95> such as min_separation_m.p5.
        #[arg(long, default_value = "p_collision")]
        metric: String,
        /// Column of an exceedance curve (min_separation_m, min_obstacle_clearance_m,
        /// recovery_time_s, formation_error_final_m, formation_error_rms_m,
        /// formation_error_max_m, control_effort).
        #[arg(long, default_value = "min_separation_m")]
        column: String,
        /// Exceedance: draw P(column ≥ x) instead of P(column ≤ x).
        #[arg(long)]
        above: bool,
        /// Time window of the time-series kinds, START:END in seconds or `all` [default: 0:5 for
        /// separations, formation-error and speed; all for trajectories].
        #[arg(long, value_parser = fmc::analysis::plot::Window::parse)]
        window: Option<fmc::analysis::plot::Window>,
        /// Value scale of heatmap and line: auto (the data's range), zero (from 0), log
        /// [default: zero for probabilities, auto otherwise].
        #[arg(long, value_enum)]
        scale: Option<ScaleArg>,
        /// Width of a PNG in pixels, the height in proportion [default: the chart's own size,
        /// 1000 px wide].
        #[arg(long, value_parser = clap::value_parser!(u32).range(100..=8000))]
        width: Option<u32>,
    },
    /// Write one self-contained HTML report (configuration, statistics, plots) of a dataset.
    #[command(after_help = "Example:\n  fmc report results/paper   # writes results/paper/report.html")]
    Report {
        /// The dataset folder.
        dir: PathBuf,
        /// Output file [default: DIR/report.html].
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// What a dataset holds and lacks: configuration, points, units and shards finished,
    /// running or missing, rows per table, what ran, and a verdict.
    #[command(
        after_help = "Exit status: 0 complete, 1 incomplete (units missing or still running), 2 inconsistent\n(files of two configurations, precisions or chunkings) or not a readable dataset.\n\nExample:\n  fmc status results/sweep"
    )]
    Status {
        /// The dataset folder.
        dir: PathBuf,
        /// Output format.
        #[arg(long, value_enum, default_value = "table")]
        format: FormatArg,
    },
    /// Validate a run file and explain its plan and communication topology.
    #[command(after_help = "Example:\n  fmc check sweeps/paper.toml")]
    Check {
        /// The run file.
        file: PathBuf,
    },
}

fn print(text: &str) {
    // A closed pipe (`fmc check x | head`) is a normal end, not an error.
    let _ = std::io::stdout().write_all(text.as_bytes());
}

/// The Vulkan loader's window-system layers print "error: XDG_RUNTIME_DIR is invalid or not set
/// in the environment." to the terminal when the variable is missing (a CI job, ssh, a
/// container) while fmc only looks for a compute adapter. A missing or invalid one is pointed at
/// a private folder of fmc's under the temporary directory, made owner-only; a valid one is left
/// alone.
#[cfg(unix)]
fn quiet_vulkan_loader() {
    use std::os::unix::fs::DirBuilderExt;
    let valid = std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir());
    if valid {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("fmc-runtime-{user}"));
    let made = std::fs::DirBuilder::new().mode(0o700).create(&dir);
    if made.is_ok() || dir.is_dir() {
        // SAFETY: called first thing in main, before any thread exists that could read the
        // environment concurrently.
        #[allow(unsafe_code)]
        unsafe {
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}

#[cfg(not(unix))]
fn quiet_vulkan_loader() {}

fn main() -> ExitCode {
    quiet_vulkan_loader();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run {
            file,
            out,
            rollouts,
            seed,
            backend,
            precision,
            cpu_kernel,
            gpu_kernel,
            threads,
            force,
            resume,
            shard,
            quiet,
            chunk_rollouts,
        } => (|| {
            let shard = shard.map(|s| parse_shard(&s, "--shard")).transpose()?;
            let opts = RunOptions {
                file,
                out,
                rollouts,
                seed,
                backend: match backend {
                    BackendArg::Auto => BackendChoice::Auto,
                    BackendArg::Gpu => BackendChoice::Gpu,
                    BackendArg::Cpu => BackendChoice::Cpu,
                },
                precision: precision.map(Into::into),
                cpu_kernel: cpu_kernel.kernel("--cpu-kernel")?,
                gpu_kernel: gpu_kernel.layout("--gpu-kernel")?,
                threads: threads.map(|t| t as usize),
                force,
                resume,
                shard,
                quiet,
                chunk_rollouts,
            };
            fmc::run::run(&opts).map(|r| r.render())
        })(),
        Command::Estimate {
            file,
            event,
            method,
            confidence,
            rel_ci,
            max_rollouts,
            max_agent_steps,
            max_seconds,
            seed,
            point,
            out,
            force,
            format,
            backend,
            precision,
            threads,
            particles,
            quiet,
        } => (|| {
            use fmc::run::estimate::{EstimateOptions, Method, estimate, render_csv, render_table};
            let opts = EstimateOptions {
                file,
                event,
                method: match method {
                    MethodArg::Auto => Method::Auto,
                    MethodArg::Mc => Method::Mc,
                    MethodArg::Is => Method::Is,
                    MethodArg::Ams => Method::Ams,
                },
                confidence,
                rel_ci,
                budget: fmc::data::estimate::Budget {
                    max_rollouts,
                    max_agent_steps,
                    max_seconds,
                },
                seed,
                point,
                out,
                force,
                backend: match backend {
                    BackendArg::Auto => BackendChoice::Auto,
                    BackendArg::Gpu => BackendChoice::Gpu,
                    BackendArg::Cpu => BackendChoice::Cpu,
                },
                precision: precision.map(Into::into),
                threads: threads.map(|t| t as usize),
                particles,
                quiet,
            };
            let s = estimate(&opts)?;
            Ok(match format {
                FormatArg::Json => serde_json::to_string_pretty(&s.file).expect("serializable") + "\n",
                FormatArg::Csv => render_csv(&s),
                FormatArg::Table => render_table(&s),
            })
        })(),
        Command::Status { dir, format } => {
            if format == FormatArg::Csv {
                Err(fmc::Error::Flag {
                    flag: "--format",
                    message: "csv is for fmc stats; fmc status writes table or json".into(),
                })
            } else {
                match fmc::analysis::status::status(&dir, format == FormatArg::Json) {
                    Ok((text, code)) => {
                        print(&text);
                        return ExitCode::from(code);
                    }
                    Err(e) => Err(e),
                }
            }
        }
        Command::Check { file } => fmc::analysis::check::check(&file),
        Command::Report { dir, out } => {
            fmc::analysis::report::report(&dir, out.as_deref()).map(|p| format!("wrote {}\n", p.display()))
        }
        Command::Plot {
            dir,
            kind,
            out,
            point,
            rollout,
            x,
            y,
            metric,
            column,
            above,
            window,
            scale,
            width,
        } => {
            use fmc::analysis::plot::Kind;
            let kind = match kind {
                PlotKindArg::Trajectories => Kind::Trajectories,
                PlotKindArg::Separations => Kind::Separations,
                PlotKindArg::FormationError => Kind::FormationError,
                PlotKindArg::Speed => Kind::Speed,
                PlotKindArg::Effort => Kind::Effort,
                PlotKindArg::Heatmap => Kind::Heatmap,
                PlotKindArg::Line => Kind::Line,
                PlotKindArg::Exceedance => Kind::Exceedance,
            };
            let axes = fmc::analysis::plot::Axes {
                x,
                y,
                metric,
                column: Some(column),
                above,
                window: window.unwrap_or_default(),
                scale: match scale {
                    None => fmc::analysis::plot::Scale::Default,
                    Some(ScaleArg::Auto) => fmc::analysis::plot::Scale::Auto,
                    Some(ScaleArg::Zero) => fmc::analysis::plot::Scale::Zero,
                    Some(ScaleArg::Log) => fmc::analysis::plot::Scale::Log,
                },
            };
            fmc::analysis::plot::plot_width(&dir, kind, point, rollout, &axes, &out, width)
                .map(|()| format!("wrote {}\n", out.display()))
        }
        Command::Claims {
            rollouts,
            threads,
            out,
        } => fmc::analysis::claims::claims(&fmc::analysis::claims::ClaimsOptions {
            rollouts,
            threads: threads.map(|t| t as usize),
        })
        .and_then(|md| match out {
            None => Ok(md),
            Some(path) => fmc::data::dataset::write_atomic(&path, |f| {
                use std::io::Write as _;
                f.write_all(md.as_bytes()).map_err(|e| fmc::Error::Write {
                    path: path.clone(),
                    message: e.to_string(),
                })
            })
            .map(|()| format!("wrote {}\n", path.display())),
        }),
        Command::Bench {
            backend,
            uavs,
            topology,
            obstacles,
            rollouts,
            steps,
            repeats,
            precision,
            cpu_kernel,
            gpu_kernel,
            threads,
            format,
            sets,
            op_counts,
            export,
        } => fmc::analysis::bench::bench(&fmc::analysis::bench::BenchOptions {
            sets,
            op_counts,
            export,
            gpu_layouts: match gpu_kernel {
                GpuKernelArg::All => fmc::run::gpu::KernelLayout::ALL
                    .iter()
                    .map(|&l| Some(l))
                    .collect(),
                k => vec![k.layout("--gpu-kernel").expect("not all")],
            },
            kernels: match cpu_kernel {
                CpuKernelArg::All => vec![CpuKernel::Lanes, CpuKernel::Plain],
                k => vec![k.kernel("--cpu-kernel").expect("not all")],
            },
            topology: topology.unwrap_or_else(|| if uavs == 5 { "paper".into() } else { "ring".into() }),
            cpu: backend != BenchBackendArg::Gpu,
            gpu: backend != BenchBackendArg::Cpu,
            uavs,
            obstacles,
            rollouts,
            steps,
            repeats,
            precision: precision.into(),
            threads: threads.map(|t| t as usize),
            json: format == FormatArg::Json,
        }),
        Command::Stats {
            dir,
            by,
            format,
            nonfinite,
            wide,
        } => fmc::data::reader::DatasetReader::open(&dir)
            .and_then(|r| {
                fmc::analysis::stats::Stats::of(
                    &r,
                    &by,
                    match nonfinite {
                        NonfiniteArg::Fail => fmc::analysis::stats::Nonfinite::Fail,
                        NonfiniteArg::Exclude => fmc::analysis::stats::Nonfinite::Exclude,
                    },
                )
            })
            .map(|s| {
                s.render(
                    match format.unwrap_or_else(|| {
                        use std::io::IsTerminal;
                        if std::io::stdout().is_terminal() {
                            FormatArg::Table
                        } else {
                            FormatArg::Json
                        }
                    }) {
                        FormatArg::Table if wide => fmc::analysis::stats::Format::Wide,
                        FormatArg::Table => fmc::analysis::stats::Format::Table,
                        FormatArg::Csv => fmc::analysis::stats::Format::Csv,
                        FormatArg::Json => fmc::analysis::stats::Format::Json,
                    },
                )
            }),
        Command::Verify {
            file,
            rollouts,
            seed,
            precision,
            threads,
            gpu_kernel,
        } => {
            let report = gpu_kernel.layout("--gpu-kernel").and_then(|gpu_kernel| {
                fmc::analysis::verify::verify(&fmc::analysis::verify::VerifyOptions {
                    file,
                    rollouts,
                    seed,
                    precision: precision.into(),
                    threads: threads.map(|t| t as usize),
                    gpu_kernel,
                })
            });
            match report {
                Ok(r) => {
                    print(&r.text);
                    return if r.agree {
                        ExitCode::SUCCESS
                    } else {
                        ExitCode::from(1)
                    };
                }
                Err(e) => Err(e),
            }
        }
    };
    match result {
        Ok(text) => {
            print(&text);
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}
