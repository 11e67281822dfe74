//! `fmc estimate`: P(event) with an interval, by plain Monte Carlo ([`mc`]), importance
//! sampling with a cross-entropy proposal ([`is`]) or adaptive multilevel splitting ([`ams`]),
//! each point of a sweep on its own, stopping when the interval's relative half-width is at
//! most `--rel-ci` or a budget is spent (docs/estimate.md). Every rollout it runs is a row of
//! the dataset with its stage and weight; `estimate.json` holds the estimates and how to
//! recompute them from the rows.

pub mod ams;
pub mod event;
pub mod is;
pub mod mc;
pub mod sink;

use std::path::PathBuf;
use std::time::Instant;

use crate::data::dataset::{self, Identity, OpenMode, Opening, Unit};
use crate::data::estimate::{Budget, ESTIMATE, EstimateFile, PointEstimate, Stage};
use crate::data::manifest::{Manifest, PointEntry, RunStatus, Tables, utc_stamp};
use crate::data::records::{RolloutRecord, RolloutResult};
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::plan::Plan;
use crate::model::sweep::{self, Study};
use crate::run::cpu::CpuKernel;
use crate::run::executor::{Executor, Ran, UnitOutput};
use crate::run::plan::BackendChoice;
use crate::run::{BackendAsk, open_executor};
use event::Event;
use sink::EstimateSink;

/// Rollouts per part file of an estimate's dataset.
pub const CHUNK: u32 = 1024;
/// Rollouts per point when no budget is given.
pub const DEFAULT_MAX_ROLLOUTS: u64 = 1_000_000;

/// Which estimator, `--method`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Method {
    /// Splitting for per-step randomness and a running event, importance sampling for
    /// randomness at t = 0, plain Monte Carlo otherwise.
    #[default]
    Auto,
    /// Plain Monte Carlo.
    Mc,
    /// Importance sampling of the initial jitter, its proposal by cross-entropy.
    Is,
    /// Adaptive multilevel splitting on the event's running score.
    Ams,
}

impl Method {
    /// `auto`, `mc`, `is`, `ams`.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Auto => "auto",
            Method::Mc => "mc",
            Method::Is => "is",
            Method::Ams => "ams",
        }
    }
}

/// `fmc estimate`'s options.
#[derive(Clone, Debug)]
pub struct EstimateOptions {
    /// The run file.
    pub file: PathBuf,
    /// The event, as typed.
    pub event: String,
    /// The estimator.
    pub method: Method,
    /// Confidence level of the interval.
    pub confidence: f64,
    /// Stop when (ci_high − ci_low) / 2 ≤ rel_ci · p.
    pub rel_ci: f64,
    /// Budgets per point.
    pub budget: Budget,
    /// Overrides `run.seed`.
    pub seed: Option<u64>,
    /// Only this sweep point.
    pub point: Option<u32>,
    /// The dataset folder.
    pub out: Option<PathBuf>,
    /// Replace it.
    pub force: bool,
    /// Backend of Monte Carlo and importance sampling (splitting runs on the CPU).
    pub backend: BackendChoice,
    /// Precision of the rows.
    pub precision: Option<Precision>,
    /// Worker threads.
    pub threads: Option<usize>,
    /// Particles per splitting replicate.
    pub particles: u32,
    /// No progress on stderr.
    pub quiet: bool,
}

impl Default for EstimateOptions {
    fn default() -> Self {
        Self {
            file: PathBuf::new(),
            event: String::new(),
            method: Method::Auto,
            confidence: 0.95,
            rel_ci: 0.2,
            budget: Budget::default(),
            seed: None,
            point: None,
            out: None,
            force: false,
            backend: BackendChoice::Auto,
            precision: None,
            threads: None,
            particles: ams::PARTICLES,
            quiet: false,
        }
    }
}

/// What a method needs at one point.
pub struct Ctx<'a> {
    /// The study (its points' plans as written).
    pub study: &'a Study,
    /// The point.
    pub point: u32,
    /// The event.
    pub event: &'a Event,
    /// 1 − confidence.
    pub alpha: f64,
    /// Stop at this relative half-width.
    pub rel_ci: f64,
    /// Budgets.
    pub budget: &'a Budget,
    /// When the point started.
    pub started: Instant,
    /// Print each look.
    pub verbose: bool,
}

impl std::fmt::Debug for Ctx<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ctx")
            .field("point", &self.point)
            .finish_non_exhaustive()
    }
}

impl Ctx<'_> {
    /// The point's plan.
    pub fn plan(&self) -> &Plan {
        &self.study.points[self.point as usize].plan
    }

    /// UAV-steps of one whole rollout.
    pub fn rollout_agent_steps(&self) -> f64 {
        self.plan().n as f64 * self.plan().steps as f64
    }

    /// The budget spent (its name), if one is.
    pub fn spent(&self, s: &Spent) -> Option<&'static str> {
        let b = self.budget;
        if b.max_rollouts.is_some_and(|m| s.rollouts >= m) {
            return Some("max-rollouts");
        }
        if b.max_agent_steps.is_some_and(|m| s.agent_steps >= m) {
            return Some("max-agent-steps");
        }
        if b.max_seconds
            .is_some_and(|m| self.started.elapsed().as_secs_f64() >= m)
        {
            return Some("max-seconds");
        }
        None
    }

    /// At most `wanted` rollouts that fit what is left of the budgets (at least 1 while any is
    /// left), judging time by the rate so far.
    pub fn fit(&self, s: &Spent, wanted: u64) -> u64 {
        let b = self.budget;
        let mut n = wanted;
        if let Some(m) = b.max_rollouts {
            n = n.min(m.saturating_sub(s.rollouts));
        }
        if let Some(m) = b.max_agent_steps {
            n = n.min(
                ((m - s.agent_steps) / self.rollout_agent_steps().max(1.0))
                    .ceil()
                    .max(0.0) as u64,
            );
        }
        if let Some(m) = b.max_seconds
            && s.rollouts > 0
        {
            let per = self.started.elapsed().as_secs_f64() / s.rollouts as f64;
            let left = m - self.started.elapsed().as_secs_f64();
            n = n.min((left / per.max(1e-12)).ceil().max(0.0) as u64);
        }
        n
    }

    /// The level of look `j` (from 1) under the union bound α_j = 6α / (π² j²), Σ α_j = α.
    pub fn look_alpha(&self, j: u32) -> f64 {
        6.0 * self.alpha / (std::f64::consts::PI.powi(2) * f64::from(j).powi(2))
    }

    /// A line of progress.
    pub fn say(&self, line: &str) {
        if self.verbose {
            eprintln!("point {}: {line}", self.point);
        }
    }
}

/// What a point has spent.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Spent {
    /// Rollouts (flights).
    pub rollouts: u64,
    /// UAV-steps simulated.
    pub agent_steps: f64,
}

/// Runs rollouts through an executor into the sink, numbering them in order.
pub struct Runner<'a, 'b> {
    /// The executor (CPU, or GPU with the CPU to fall back on).
    pub executor: &'a mut dyn Executor,
    /// The dataset.
    pub sink: &'a mut EstimateSink<'b>,
    /// What this point has spent.
    pub spent: Spent,
}

impl std::fmt::Debug for Runner<'_, '_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runner")
            .field("spent", &self.spent)
            .finish_non_exhaustive()
    }
}

impl Runner<'_, '_> {
    /// Runs `count` rollouts of `point` of `study` (whose plan may be tilted) as the next
    /// rollouts of the point, each row marked with `stage` and `counted` and shown to `each`
    /// (with the plan it ran under) before it is written.
    pub fn run(
        &mut self,
        study: &Study,
        point: u32,
        count: u64,
        stage: u32,
        counted: bool,
        each: &mut dyn FnMut(&RolloutRecord, &Plan),
    ) -> Result<()> {
        let first = self.sink.next_rollout();
        let end = u32::try_from(u64::from(first) + count).map_err(|_| Error::Flag {
            flag: "--max-rollouts",
            message: "more than 2^32 rollouts at one point; lower it".into(),
        })?;
        let units: Vec<Unit> = dataset::cut_units([(point, end - first)], CHUNK)
            .into_iter()
            .map(|u| Unit {
                point,
                start: u.start + first,
                end: u.end + first,
            })
            .collect();
        let plan = &study.points[point as usize].plan;
        let n = plan.n as f64;
        let (sink, spent) = (&mut *self.sink, &mut self.spent);
        self.executor.execute(study, &units, &mut |out: UnitOutput| {
            for mut r in out.results {
                let w = &mut r.rollout.weighting;
                w.stage = stage;
                w.counted = counted;
                each(&r.rollout, plan);
                let steps = n * r.rollout.steps_completed as f64;
                spent.rollouts += 1;
                spent.agent_steps += steps;
                sink.push(&out.ran, r, steps)?;
            }
            Ok(())
        })?;
        Ok(())
    }
}

/// What a method found at one point.
#[derive(Clone, Debug, PartialEq)]
pub struct Found {
    /// The estimate.
    pub p: f64,
    /// Interval.
    pub ci_low: f64,
    /// Upper end (None: no bound).
    pub ci_high: Option<f64>,
    /// How the interval is made.
    pub interval: String,
    /// Counted rows with the event.
    pub events: u64,
    /// Kish effective sample size of the counted rows.
    pub ess: f64,
    /// Why it stopped.
    pub stopping: String,
    /// The normalizer of p.
    pub normalizer: f64,
    /// The stages.
    pub stages: Vec<Stage>,
}

/// The options checked and the run file loaded, before anything is written.
#[derive(Debug)]
struct Checked {
    study: Study,
    event: Event,
    points: Vec<u32>,
    /// Per point: the method and why.
    methods: Vec<(Method, String)>,
    dir: PathBuf,
}

fn flag(flag: &'static str, message: impl Into<String>) -> Error {
    Error::Flag {
        flag,
        message: message.into(),
    }
}

fn check(o: &EstimateOptions) -> Result<Checked> {
    if !(o.confidence > 0.0 && o.confidence < 1.0) {
        return Err(flag(
            "--confidence",
            format!("{} is not between 0 and 1 (0.95 is a 95% interval)", o.confidence),
        ));
    }
    if !(o.rel_ci > 0.0 && o.rel_ci.is_finite()) {
        return Err(flag(
            "--rel-ci",
            format!("{} must be a positive number (0.2: ±20%)", o.rel_ci),
        ));
    }
    let b = &o.budget;
    if b.max_rollouts == Some(0) {
        return Err(flag("--max-rollouts", "must be ≥ 1"));
    }
    if b.max_agent_steps.is_some_and(|x| !(x > 0.0 && x.is_finite())) {
        return Err(flag("--max-agent-steps", "must be a positive number"));
    }
    if b.max_seconds.is_some_and(|x| !(x > 0.0 && x.is_finite())) {
        return Err(flag("--max-seconds", "must be a positive number of seconds"));
    }
    if o.particles < 10 {
        return Err(flag(
            "--particles",
            format!(
                "{} is too few; splitting needs at least 10 particles (default {})",
                o.particles,
                ams::PARTICLES
            ),
        ));
    }
    let event = Event::parse(&o.event).map_err(|m| flag("--event", m))?;
    let study = sweep::load(
        &o.file,
        sweep::Overrides {
            rollouts: None,
            seed: o.seed,
        },
    )?;
    crate::run::plan::check_starts(&study, &o.file)?;
    let points: Vec<u32> = match o.point {
        Some(p) if p as usize >= study.points.len() => {
            return Err(flag(
                "--point",
                format!(
                    "{p}: {} has {} point(s), 0 to {}",
                    o.file.display(),
                    study.points.len(),
                    study.points.len() - 1
                ),
            ));
        }
        Some(p) => vec![p],
        None => (0..study.points.len() as u32).collect(),
    };
    let mut methods = Vec::with_capacity(points.len());
    for &p in &points {
        let plan = &study.points[p as usize].plan;
        if plan.obstacles_per_rollout() == 0
            && let Some(a) = event.atoms().iter().find(|a| {
                matches!(
                    a.column,
                    event::Column::MinObstacleClearance
                        | event::Column::ObstacleHits
                        | event::Column::ObstacleViolations
                )
            })
        {
            return Err(flag(
                "--event",
                format!(
                    "{} names {} but point {p} of {} has no obstacles",
                    o.event,
                    a.column.name(),
                    o.file.display()
                ),
            ));
        }
        methods.push(choose(o.method, plan, &event).map_err(|m| flag("--method", m))?);
    }
    if o.backend == BackendChoice::Gpu && methods.iter().all(|(m, _)| *m == Method::Ams) {
        return Err(flag(
            "--backend",
            "gpu: splitting (ams) restarts flights one by one on the CPU, and every point here uses it; \
             leave --backend out, or ask for --method is or mc to run on the GPU"
                .to_string(),
        ));
    }
    let dir = o.out.clone().unwrap_or_else(|| {
        let name = &study.points[0].plan.config.name;
        PathBuf::from("results").join(format!("{name}-estimate-{}", utc_stamp()))
    });
    Ok(Checked {
        study,
        event,
        points,
        methods,
        dir,
    })
}

/// Whether the plan draws anything every step (link loss or measurement noise).
pub fn per_step_randomness(plan: &Plan) -> bool {
    plan.rollout_env::<f64>(0, 0).link.active
}

/// The method that estimates `event` at `plan`, and why; an error says why the one asked for
/// cannot.
fn choose(asked: Method, plan: &Plan, event: &Event) -> std::result::Result<(Method, String), String> {
    let jitter = plan.jitter_active().iter().any(|&b| b);
    let steps = per_step_randomness(plan);
    let running = event.not_running(plan);
    let scored = event.no_score(plan);
    match asked {
        Method::Mc => Ok((Method::Mc, "asked for".into())),
        Method::Is => {
            if !jitter {
                return Err("is: importance sampling tilts the UAVs' initial jitter, and this run file has none \
                            (randomize.initial_position_sigma_m, initial_speed_sigma_mps and initial_heading_sigma_deg are 0); \
                            use --method ams for per-step randomness, or mc"
                    .into());
            }
            if let Some(why) = scored {
                return Err(format!("is: {why}; use --method mc"));
            }
            Ok((Method::Is, "asked for".into()))
        }
        Method::Ams => {
            if !steps {
                return Err("ams: splitting restarts flights with fresh per-step draws, and this run file draws nothing per step \
                            (randomize.link_loss_probability and neighbour_*_sigma are 0); use --method is for initial jitter, or mc"
                    .into());
            }
            if let Some(why) = running {
                return Err(format!("ams: {why}; use --method is or mc"));
            }
            Ok((Method::Ams, "asked for".into()))
        }
        Method::Auto => {
            Ok(if steps && running.is_none() {
                (Method::Ams, "auto: randomness every step and an event whose margin only grows during a flight: splitting".into())
            } else if jitter && scored.is_none() {
                (
                    Method::Is,
                    "auto: randomness in the initial jitter and an event with a margin: importance sampling"
                        .into(),
                )
            } else {
                let why = if !steps && !jitter {
                    "no randomness splitting or importance sampling can work on"
                } else {
                    "the event has no margin the variance-reduction methods can use"
                };
                (Method::Mc, format!("auto: {why}: plain Monte Carlo"))
            })
        }
    }
}

/// What `fmc estimate` produced.
#[derive(Debug)]
pub struct EstimateSummary {
    /// `estimate.json` as written.
    pub file: EstimateFile,
    /// The dataset folder.
    pub dir: PathBuf,
    /// The backend line; empty when the terminal already showed it on stderr.
    pub backend_line: String,
}

/// Runs `fmc estimate`.
pub fn estimate(o: &EstimateOptions) -> Result<EstimateSummary> {
    let c = check(o)?;
    let study = &c.study;
    let existing = dataset::inspect(&c.dir)?;
    if !o.force
        && matches!(
            existing,
            dataset::Existing::Fresh | dataset::Existing::Dataset { .. }
        )
    {
        return Err(Error::Output {
            path: c.dir.clone(),
            message: "already exists; choose another folder, or pass --force to replace it (an estimate does not resume: it starts again)".into(),
        });
    }
    let needs_executor = c.methods.iter().any(|(m, _)| *m != Method::Ams);
    let only_ams = !needs_executor;
    let ask = BackendAsk {
        backend: if only_ams { BackendChoice::Cpu } else { o.backend },
        precision: o.precision,
        threads: o.threads,
        cpu_kernel: CpuKernel::Auto,
        gpu_kernel: None,
        study,
        dir: &c.dir,
    };
    let mut opened = open_executor(&ask, None)?;
    let precision = opened.planned.precision;
    if only_ams {
        opened.planned.kernel = "plain".into();
        opened.line = format!(
            "backend: cpu ({precision}, plain kernel, {} threads; splitting restarts flights on the CPU path)",
            pool_threads(o.threads)?
        );
    }
    let opening = Opening::begin(&c.dir, OpenMode::Create { force: o.force }, &existing)?;
    let identity = Identity {
        name: study.points[0].plan.config.name.clone(),
        config_hash: study.hash.clone(),
        precision,
        fmc_version: env!("CARGO_PKG_VERSION").into(),
        chunk_rollouts: CHUNK,
        created_utc: utc_stamp(),
    };
    let manifest_name = crate::data::manifest::Shard::manifest_name(None);
    let dataset = opening.claim(&identity, &manifest_name)?;
    let manifest = start_manifest(o, study, &c, &opened, precision);
    dataset.write_manifest(&manifest_name, &manifest)?;
    let shown = crate::run::show_backend_line(&opened.line, o.quiet);
    let mut sink = EstimateSink::new(&dataset, study, CHUNK, manifest, manifest_name);
    let mut file = EstimateFile {
        fmc_version: env!("CARGO_PKG_VERSION").into(),
        source_file: o.file.display().to_string(),
        event: c.event.to_string(),
        event_sql: c.event.to_sql(),
        method_asked: o.method.as_str().into(),
        confidence: o.confidence,
        rel_ci: o.rel_ci,
        budget: Budget {
            max_rollouts: match &o.budget {
                Budget {
                    max_rollouts: None,
                    max_agent_steps: None,
                    max_seconds: None,
                } => Some(DEFAULT_MAX_ROLLOUTS),
                b => b.max_rollouts,
            },
            ..o.budget.clone()
        },
        seed: study.points[0].plan.config.run.seed,
        status: "running".into(),
        nonfinite: "a rollout that went non-finite has the event (conservative)".into(),
        p: None,
        ci_low: None,
        ci_high: None,
        rollouts: 0,
        agent_steps: 0.0,
        points: Vec::new(),
    };
    let started = Instant::now();
    let mut work = study.clone();
    for (&point, (method, reason)) in c.points.iter().zip(&c.methods) {
        sink.begin_point(point);
        let ctx = Ctx {
            study,
            point,
            event: &c.event,
            alpha: 1.0 - o.confidence,
            rel_ci: o.rel_ci,
            budget: &file.budget,
            started: Instant::now(),
            verbose: !o.quiet,
        };
        ctx.say(&format!("{} ({reason})", method.as_str()));
        let mut runner = Runner {
            executor: opened.executor.as_mut(),
            sink: &mut sink,
            spent: Spent::default(),
        };
        let found = match method {
            Method::Mc => mc::estimate(&ctx, &mut runner)?,
            Method::Is => is::estimate(&ctx, &mut runner, &mut work)?,
            Method::Ams | Method::Auto => {
                ams::estimate(&ctx, &mut runner, precision, o.particles, o.threads)?
            }
        };
        let spent = runner.spent;
        sink.end_point()?;
        let p = &study.points[point as usize];
        let est = PointEstimate {
            point,
            values: p
                .values
                .iter()
                .map(|(k, v)| {
                    (
                        k.clone(),
                        serde_json::to_value(v).unwrap_or(serde_json::Value::Null),
                    )
                })
                .collect(),
            method: method.as_str().into(),
            method_reason: reason.clone(),
            p: found.p,
            ci_low: found.ci_low,
            ci_high: found.ci_high,
            rel_half_width: found
                .ci_high
                .filter(|_| found.p > 0.0)
                .map(|hi| (hi - found.ci_low) / 2.0 / found.p),
            interval: found.interval,
            events: found.events,
            rollouts: spent.rollouts,
            agent_steps: spent.agent_steps,
            seconds: ctx.started.elapsed().as_secs_f64(),
            ess: found.ess,
            stopping: found.stopping,
            normalizer: found.normalizer,
            stages: found.stages,
            sql: point_sql(&c.event, point, found.normalizer),
            plain_mc_agent_steps: (found.p > 0.0 && found.p < 1.0).then(|| {
                let z = crate::statistics::normal_quantile(1.0 - (1.0 - o.confidence) / 2.0);
                z * z * (1.0 - found.p) / (o.rel_ci * o.rel_ci * found.p) * ctx.rollout_agent_steps()
            }),
        };
        file.rollouts += est.rollouts;
        file.agent_steps += est.agent_steps;
        file.points.push(est);
        write_file(&c.dir, &file)?;
    }
    if file.points.len() == 1 {
        let p = &file.points[0];
        (file.p, file.ci_low, file.ci_high) = (Some(p.p), Some(p.ci_low), p.ci_high);
    }
    file.status = "complete".into();
    write_file(&c.dir, &file)?;
    sink.finish(started.elapsed().as_secs_f64())?;
    Ok(EstimateSummary {
        file,
        dir: c.dir.clone(),
        backend_line: if shown { String::new() } else { opened.line },
    })
}

fn pool_threads(threads: Option<usize>) -> Result<usize> {
    Ok(crate::run::executor::thread_pool(threads)?.1)
}

/// The DuckDB query that recomputes a point's estimate from its rows.
pub fn point_sql(event: &Event, point: u32, normalizer: f64) -> String {
    format!(
        "SELECT sum(weight) FILTER (WHERE {}) / {normalizer:?} AS p FROM read_parquet('rollouts/*.parquet') WHERE counted AND point = {point}",
        event.to_sql()
    )
}

fn write_file(dir: &std::path::Path, file: &EstimateFile) -> Result<()> {
    let text = serde_json::to_string_pretty(file).expect("serializable") + "\n";
    dataset::write_atomic(&dir.join(ESTIMATE), |f| {
        use std::io::Write;
        f.write_all(text.as_bytes()).map_err(|e| Error::Write {
            path: dir.join(ESTIMATE),
            message: e.to_string(),
        })
    })
}

fn start_manifest(
    o: &EstimateOptions,
    study: &Study,
    c: &Checked,
    opened: &crate::run::Opened,
    precision: Precision,
) -> Manifest {
    let first = &study.points[0].plan;
    let backend = opened.planned.backend;
    let kernels = &opened.planned.kernel;
    Manifest {
        fmc_version: env!("CARGO_PKG_VERSION").into(),
        name: first.config.name.clone(),
        source_file: o.file.display().to_string(),
        config_hash: study.hash.clone(),
        seed: first.config.run.seed,
        backend: backend.as_str().into(),
        adapter: opened.planned.adapter.clone(),
        backend_detail: opened.line.clone(),
        precision,
        cpu_kernel: (backend == crate::data::records::Backend::Cpu).then(|| kernels.clone()),
        gpu_kernel: (backend == crate::data::records::Backend::Gpu).then(|| kernels.clone()),
        created_utc: utc_stamp(),
        status: RunStatus::Running,
        shard: None,
        chunk_rollouts: CHUNK,
        sweep_keys: study.keys.clone(),
        points: study
            .points
            .iter()
            .filter(|p| c.points.contains(&p.index))
            .map(|p| PointEntry {
                point: p.index,
                values: p.values.clone(),
                rollouts: 0,
                config_hash: p.plan.config_hash.clone(),
            })
            .collect(),
        rollouts_total: 0,
        rollouts_this_manifest: 0,
        steps: first.steps,
        uavs: first.n,
        agent_steps: 0.0,
        config_toml: (study.points.len() == 1).then(|| first.config_toml.clone()),
        tables: Tables::default(),
        executions: vec![opened.planned.clone()],
        elapsed_s: None,
        files_written: None,
        rollouts_skipped_as_finished: None,
        estimate: Some(c.event.to_string()),
    }
}

/// The Kish effective sample size of weights, (Σw)² / Σw².
pub fn kish(sum: f64, sum_sq: f64) -> f64 {
    if sum_sq > 0.0 { sum * sum / sum_sq } else { 0.0 }
}

/// Rows of a method held in memory (splitting) are numbered and written with this.
pub fn push_rows(runner: &mut Runner<'_, '_>, ran: &Ran, rows: Vec<(RolloutResult, f64)>) -> Result<()> {
    for (mut r, steps) in rows {
        let idx = runner.sink.next_rollout();
        r.rollout.rollout = idx;
        for u in &mut r.uavs {
            u.rollout = idx;
        }
        runner.sink.push(ran, r, steps)?;
    }
    Ok(())
}

/// "12.3× fewer" or "2.0× more".
fn ratio_words(r: f64) -> String {
    let show = |x: f64| {
        if x < 1000.0 {
            format!("{x:.1}")
        } else {
            format!("{x:.2e}")
        }
    };
    if r >= 1.0 {
        format!("{}× fewer", show(r))
    } else {
        format!("{}× more", show(1.0 / r))
    }
}

/// One CSV row per point: its swept values, then the estimate (the names of `estimate.json`).
pub fn render_csv(s: &EstimateSummary) -> String {
    let f = &s.file;
    let keys: Vec<String> = f
        .points
        .first()
        .map(|p| p.values.keys().cloned().collect())
        .unwrap_or_default();
    let quote = |t: String| {
        if t.contains([',', '"', '\n']) {
            format!("\"{}\"", t.replace('"', "\"\""))
        } else {
            t
        }
    };
    let num = |x: Option<f64>| x.map_or(String::new(), |x| x.to_string());
    let mut head = vec!["point".to_string()];
    head.extend(keys.iter().cloned());
    head.extend(
        [
            "method",
            "p",
            "ci_low",
            "ci_high",
            "rel_half_width",
            "events",
            "rollouts",
            "agent_steps",
            "seconds",
            "ess",
            "stopping",
        ]
        .map(String::from),
    );
    let mut out = head.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n";
    for p in &f.points {
        let mut row = vec![p.point.to_string()];
        for k in &keys {
            row.push(match p.values.get(k) {
                Some(serde_json::Value::String(t)) => t.clone(),
                Some(v) => v.to_string(),
                None => String::new(),
            });
        }
        row.extend([
            p.method.clone(),
            num(Some(p.p)),
            num(Some(p.ci_low)),
            num(p.ci_high),
            num(p.rel_half_width),
            p.events.to_string(),
            p.rollouts.to_string(),
            num(Some(p.agent_steps)),
            num(Some(p.seconds)),
            num(Some(p.ess)),
            p.stopping.clone(),
        ]);
        out += &(row.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n");
    }
    out
}

/// Renders the summary as a table.
pub fn render_table(s: &EstimateSummary) -> String {
    use std::fmt::Write as _;
    let f = &s.file;
    let mut out = String::new();
    if !s.backend_line.is_empty() {
        let _ = writeln!(out, "{}", s.backend_line);
    }
    let _ = writeln!(out, "event: {}  (a non-finite rollout has it)", f.event);
    let _ = writeln!(
        out,
        "{:>5}  {:<4} {:>11}  {:>25}  {:>7}  {:>7}  {:>10}  {:>10}  {:>8}  stopped",
        "point",
        "meth",
        "p",
        format!("{:.0}% interval", f.confidence * 100.0),
        "±rel",
        "events",
        "rollouts",
        "agent-steps",
        "seconds"
    );
    for p in &f.points {
        let hi = p.ci_high.map_or("no bound".to_string(), |h| format!("{h:.3e}"));
        let _ = writeln!(
            out,
            "{:>5}  {:<4} {:>11.3e}  {:>25}  {:>7}  {:>7}  {:>10}  {:>10.3e}  {:>8.1}  {}",
            p.point,
            p.method,
            p.p,
            format!("[{:.3e}, {hi}]", p.ci_low),
            p.rel_half_width
                .map_or("-".into(), |r| format!("{:.0}%", r * 100.0)),
            p.events,
            p.rollouts,
            p.agent_steps,
            p.seconds,
            p.stopping
        );
    }
    for p in &f.points {
        if p.events == 0 {
            let _ = match p.ci_high {
                Some(hi) => writeln!(
                    out,
                    "point {}: no event in {} rollouts: p < {hi:.3e} with {:.0}% confidence ({})",
                    p.point,
                    p.rollouts,
                    f.confidence * 100.0,
                    p.interval
                ),
                None => writeln!(out, "point {}: no event: {}", p.point, p.interval),
            };
        }
        if let Some(plain) = p.plain_mc_agent_steps {
            let _ = writeln!(
                out,
                "point {}: plain Monte Carlo needs about {plain:.2e} agent-steps for ±{}% at this p (z²(1 − p)/(ε²p) rollouts); this used {:.2e}: {}",
                p.point,
                f.rel_ci * 100.0,
                p.agent_steps,
                ratio_words(plain / p.agent_steps.max(1.0))
            );
        }
    }
    let _ = writeln!(
        out,
        "dataset: {} (estimate.json holds the stages and the SQL that recomputes p)",
        s.dir.display()
    );
    out
}
