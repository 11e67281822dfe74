//! Executors run work units and hand each unit's results on as soon as they are complete. One
//! interface, three implementations: [`CpuExecutor`] (rayon, the plain or the lane step),
//! [`GpuExecutor`] (wgpu; it groups consecutive units of a point into one GPU call on a
//! hardware adapter) and [`Fallback`] (the GPU until it fails, then the CPU for every unit it had
//! not delivered). `fmc run`, `fmc bench`, `fmc verify` and `fmc claims` all run through these.

use crate::data::dataset::Unit;
use crate::data::records::{Backend, RolloutResult, Status};
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::plan::MAX_REDRAWS;
use crate::model::sweep::Study;
use crate::run::cpu::{self, CpuKernel};
use crate::run::gpu::KernelLayout;
use crate::run::gpu::runner::{GpuContext, GpuError};

/// What ran a unit: the backend, the precision of its rows and the kernel.
#[derive(Clone, Debug, PartialEq)]
pub struct Ran {
    /// The backend.
    pub backend: Backend,
    /// The precision of its rows.
    pub precision: Precision,
    /// The CPU step (`lanes`, `plain`) or the GPU kernel layout (`rollout`, `workgroup`).
    pub kernel: &'static str,
    /// The GPU adapter, `name (API, driver)`.
    pub adapter: Option<String>,
}

/// One unit's results, with what ran them.
#[derive(Debug)]
pub struct UnitOutput {
    /// The unit.
    pub unit: Unit,
    /// What ran it.
    pub ran: Ran,
    /// One result per rollout, in rollout order.
    pub results: Vec<RolloutResult>,
}

/// Where an executor hands each finished unit (the chunk writer, a collector, a benchmark's
/// black box). An error stops the executor and comes back as [`ExecError::Sink`].
pub type Sink<'a> = dyn FnMut(UnitOutput) -> Result<()> + 'a;

/// Why an executor stopped.
#[derive(Debug)]
pub enum ExecError {
    /// The sink failed (a write error): nothing to fall back from.
    Sink(Error),
    /// The GPU failed; the units it had not delivered are unfinished.
    Gpu(GpuError),
}

impl From<ExecError> for Error {
    fn from(e: ExecError) -> Self {
        match e {
            ExecError::Sink(e) => e,
            ExecError::Gpu(e) => Error::Gpu {
                message: e.to_string(),
            },
        }
    }
}

/// Runs work units.
pub trait Executor {
    /// Runs `units` (of `study`'s points) in order, handing each one's results to `sink` as soon
    /// as they are complete.
    fn execute(
        &mut self,
        study: &Study,
        units: &[Unit],
        sink: &mut Sink<'_>,
    ) -> std::result::Result<(), ExecError>;

    /// One line for the user: what runs and where.
    fn describe(&self, study: &Study) -> String;
}

/// The error for a unit holding a rollout whose start no draw made feasible ([`Status::Infeasible`]).
fn refuse_infeasible(
    study: &Study,
    unit: &Unit,
    results: &[RolloutResult],
) -> std::result::Result<(), ExecError> {
    let Some(r) = results.iter().find(|r| r.rollout.status == Status::Infeasible) else {
        return Ok(());
    };
    let config = &study.points[unit.point as usize].plan.config;
    let rec = &r.rollout;
    let message = if rec.initial_redraws >= MAX_REDRAWS {
        format!(
            "randomize.min_initial_separation_m = {} m: rollout {} of point {} found no start with every pair of UAVs at \
             least that far apart in {} draws of its jitter; lower it (absent, it is metrics.collision_distance_m; 0 turns \
             it off), or the position jitter",
            config.min_initial_separation_m(),
            rec.rollout,
            rec.point,
            MAX_REDRAWS + 1
        )
    } else {
        format!(
            "randomize.min_initial_obstacle_clearance_m = {} m: rollout {} of point {} found no draw of its obstacles \
             leaving every UAV that far from every surface in {} draws; lower it, or move the obstacles away from the start",
            config.randomize.min_initial_obstacle_clearance_m,
            rec.rollout,
            rec.point,
            MAX_REDRAWS + 1
        )
    };
    Err(ExecError::Sink(Error::Infeasible { message }))
}

/// Runs every unit and collects the results in unit order (for the commands that keep them all).
pub fn collect(executor: &mut dyn Executor, study: &Study, units: &[Unit]) -> Result<Vec<UnitOutput>> {
    let mut out = Vec::with_capacity(units.len());
    executor.execute(study, units, &mut |u| {
        out.push(u);
        Ok(())
    })?;
    Ok(out)
}

/// The CPUs this process may use: its CPU affinity and cgroup quota (what
/// `std::thread::available_parallelism` reads).
pub fn available_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A rayon pool of `threads` workers and its size. The default is the CPUs this process may use,
/// or fewer when Slurm allotted fewer (`SLURM_CPUS_PER_TASK`); more than the CPUs it may use is
/// refused, naming the bound.
pub fn thread_pool(threads: Option<usize>) -> Result<(rayon::ThreadPool, usize)> {
    let cpus = available_cpus();
    let threads = match threads {
        Some(0) => {
            return Err(Error::Flag {
                flag: "--threads",
                message: "must be ≥ 1".into(),
            });
        }
        Some(t) if t > cpus => {
            return Err(Error::Flag {
                flag: "--threads",
                message: format!(
                    "{t} is more than the {cpus} CPUs this process may use (its CPU affinity and cgroup); pass at most {cpus}"
                ),
            });
        }
        Some(t) => t,
        None => std::env::var("SLURM_CPUS_PER_TASK")
            .ok()
            .and_then(|v| v.trim().parse::<usize>().ok())
            .filter(|&n| n >= 1)
            .map_or(cpus, |n| n.min(cpus)),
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

/// The distinct names, sorted, joined by "+" ("lanes+plain").
pub fn distinct<'a>(names: impl Iterator<Item = &'a str>) -> String {
    let mut k: Vec<&str> = names.collect();
    k.sort_unstable();
    k.dedup();
    k.join("+")
}

/// The CPU path: each unit's rollouts in parallel on a rayon pool.
#[derive(Debug)]
pub struct CpuExecutor {
    pool: rayon::ThreadPool,
    /// Worker threads.
    pub threads: usize,
    /// Precision of the rows.
    pub precision: Precision,
    /// Which step (resolved per point by formation size).
    pub kernel: CpuKernel,
}

impl CpuExecutor {
    /// A CPU executor on `threads` workers (default: all cores).
    pub fn new(threads: Option<usize>, precision: Precision, kernel: CpuKernel) -> Result<Self> {
        let (pool, threads) = thread_pool(threads)?;
        Ok(Self {
            pool,
            threads,
            precision,
            kernel,
        })
    }

    /// The step each point runs, distinct names joined ("lanes+plain").
    pub fn kernels(&self, study: &Study) -> String {
        distinct(
            study
                .points
                .iter()
                .map(|p| self.kernel.resolve(&p.plan, self.precision).as_str()),
        )
    }
}

impl Executor for CpuExecutor {
    fn execute(
        &mut self,
        study: &Study,
        units: &[Unit],
        sink: &mut Sink<'_>,
    ) -> std::result::Result<(), ExecError> {
        for u in units {
            let plan = &study.points[u.point as usize].plan;
            let (precision, kernel) = (self.precision, self.kernel.resolve(plan, self.precision));
            let results = self
                .pool
                .install(|| cpu::run_batch_with(plan, precision, kernel, u.point, u.start..u.end));
            refuse_infeasible(study, u, &results)?;
            let ran = Ran {
                backend: Backend::Cpu,
                precision,
                kernel: kernel.as_str(),
                adapter: None,
            };
            sink(UnitOutput {
                unit: *u,
                ran,
                results,
            })
            .map_err(ExecError::Sink)?;
        }
        Ok(())
    }

    fn describe(&self, study: &Study) -> String {
        format!(
            "cpu ({}, {} kernel, {} threads)",
            self.precision,
            self.kernels(study),
            self.threads
        )
    }
}

/// UAV-rollouts one GPU call holds at least: on a hardware adapter, consecutive units of a point
/// run as one GPU call, so the GPU sees hundreds of thousands of invocations rather than one
/// unit's 1024 (results are still handed on unit by unit). 2^18 holds 52,428 paper rollouts.
pub const GPU_GROUP_AGENTS: u64 = 1 << 18;
/// UAV-rollouts one GPU call holds at most: 2^21 is 419,430 paper rollouts, three times the
/// 135k threads an H100 keeps resident, with about 200 MB of records held on the host.
pub const GPU_GROUP_AGENTS_MAX: u64 = 1 << 21;

/// The size of a GPU call of `n`-UAV rollouts with `m` obstacles each on an adapter whose
/// largest binding is `binding_bytes`: as many UAV-rollouts as that binding holds of the largest
/// per-UAV buffer (state, accumulators, event-flag scratch), within
/// [`GPU_GROUP_AGENTS`]..=[`GPU_GROUP_AGENTS_MAX`].
pub fn gpu_group_agents(binding_bytes: u64, n: usize, m: usize) -> u64 {
    let per_uav = [
        std::mem::size_of::<crate::model::step::UavState<f32>>(),
        std::mem::size_of::<crate::model::step::metrics::UavAcc<f32>>(),
        4 * (n.saturating_sub(1) / 2 + m + 1),
    ]
    .into_iter()
    .max()
    .unwrap_or(1) as u64;
    (binding_bytes / per_uav).clamp(GPU_GROUP_AGENTS, GPU_GROUP_AGENTS_MAX)
}
/// Set to `1` or `0` to group units into GPU calls or not whatever the adapter.
pub const GPU_GROUP_ENV: &str = "FMC_GPU_GROUP_CHUNKS";

/// One past the last rollout of the GPU call that starts with `units[0]`: the following units
/// of the same point that continue its range, while the group holds at most `agents`
/// UAV-rollouts (always at least the first unit).
pub fn gpu_group(units: &[Unit], n: usize, agents: u64) -> u32 {
    let first = units[0];
    let mut end = first.end;
    for u in &units[1..] {
        let total = u64::from(u.end - first.start) * n as u64;
        if u.point != first.point || u.start != end || total > agents {
            break;
        }
        end = u.end;
    }
    end
}

/// The GPU path, f32, in the layout `auto` or `--gpu-kernel` picks per point.
#[derive(Debug)]
pub struct GpuExecutor {
    /// The device and its pipelines.
    pub ctx: GpuContext,
    /// Group consecutive units of a point into one GPU call (on by default on a hardware
    /// adapter: a software adapter's lanes are full with one unit, and grouping would only delay
    /// its files and progress; [`GPU_GROUP_ENV`] overrides).
    pub group: bool,
}

impl GpuExecutor {
    /// Opens an adapter (a software one only when `allow_software`) with the kernel `layout`
    /// (None: by formation size).
    pub fn open(allow_software: bool, layout: Option<KernelLayout>) -> std::result::Result<Self, GpuError> {
        let mut ctx = GpuContext::new(allow_software)?;
        ctx.layout = layout;
        let group = match std::env::var(GPU_GROUP_ENV).as_deref() {
            Ok("1") => true,
            Ok("0") => false,
            _ => !ctx.adapter.software,
        };
        Ok(Self { ctx, group })
    }

    /// `name (API, driver)` of the adapter.
    pub fn adapter(&self) -> String {
        let a = &self.ctx.adapter;
        format!("{} ({}, {})", a.name, a.api, a.driver)
    }

    /// The layout each point runs, distinct names joined ("rollout+workgroup").
    pub fn kernels(&self, study: &Study) -> String {
        distinct(study.points.iter().map(|p| self.ctx.layout_for(p.plan.n).name()))
    }
}

impl Executor for GpuExecutor {
    fn execute(
        &mut self,
        study: &Study,
        units: &[Unit],
        sink: &mut Sink<'_>,
    ) -> std::result::Result<(), ExecError> {
        let mut i = 0;
        while i < units.len() {
            let first = units[i];
            let plan = &study.points[first.point as usize].plan;
            let end = if self.group {
                let agents =
                    gpu_group_agents(self.ctx.max_binding_bytes, plan.n, plan.obstacles_per_rollout());
                gpu_group(&units[i..], plan.n, agents)
            } else {
                first.end
            };
            let mut results = self
                .ctx
                .run_batch(plan, first.point, first.start..end)
                .map_err(ExecError::Gpu)?
                .into_iter();
            let ran = Ran {
                backend: Backend::Gpu,
                precision: Precision::F32,
                kernel: self.ctx.layout_for(plan.n).name(),
                adapter: Some(self.adapter()),
            };
            // The call ran units i.. up to `end`; hand them on one by one.
            while i < units.len() && units[i].point == first.point && units[i].end <= end {
                let u = units[i];
                let part: Vec<RolloutResult> = results.by_ref().take(u.rollouts() as usize).collect();
                refuse_infeasible(study, &u, &part)?;
                sink(UnitOutput {
                    unit: u,
                    ran: ran.clone(),
                    results: part,
                })
                .map_err(ExecError::Sink)?;
                i += 1;
            }
        }
        Ok(())
    }

    fn describe(&self, study: &Study) -> String {
        let a = &self.ctx.adapter;
        format!(
            "gpu ({} via {}, driver {}{}, f32, {} kernel)",
            a.name,
            a.api,
            a.driver,
            if a.software { ", software adapter" } else { "" },
            self.kernels(study)
        )
    }
}

/// The GPU until it fails, then the CPU: a GPU failure at any call hands every unit it had not
/// delivered to the CPU executor (at the GPU's precision, so the dataset keeps one), with a
/// warning on stderr. The units the GPU delivered stay as they are.
#[derive(Debug)]
pub struct Fallback {
    /// The GPU, until it fails.
    pub gpu: Option<GpuExecutor>,
    /// The CPU that takes over.
    pub cpu: CpuExecutor,
}

impl Executor for Fallback {
    fn execute(
        &mut self,
        study: &Study,
        units: &[Unit],
        sink: &mut Sink<'_>,
    ) -> std::result::Result<(), ExecError> {
        let Some(gpu) = self.gpu.as_mut() else {
            return self.cpu.execute(study, units, sink);
        };
        let mut delivered = 0;
        let result = gpu.execute(study, units, &mut |out| {
            delivered += 1;
            sink(out)
        });
        match result {
            Err(ExecError::Gpu(e)) => {
                let u = units[delivered];
                eprintln!(
                    "warning: {e}; finishing rollouts {}.. of point {} and the {} units after them on the CPU path ({}, {} kernel)",
                    u.start,
                    u.point,
                    units.len() - delivered - 1,
                    self.cpu.precision,
                    self.cpu.kernels(study)
                );
                self.gpu = None;
                self.cpu.execute(study, &units[delivered..], sink)
            }
            other => other,
        }
    }

    fn describe(&self, study: &Study) -> String {
        match &self.gpu {
            Some(g) => g.describe(study),
            None => self.cpu.describe(study),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn u(point: u32, start: u32, end: u32) -> Unit {
        Unit { point, start, end }
    }

    #[test]
    fn a_gpu_group_takes_the_following_chunks_of_its_point_up_to_its_size() {
        let units = [u(0, 0, 3), u(0, 3, 6), u(0, 6, 9), u(1, 0, 3), u(1, 3, 6)];
        let a = GPU_GROUP_AGENTS;
        assert_eq!(gpu_group(&units, 5, a), 9);
        assert_eq!(gpu_group(&units[3..], 5, a), 6);
        // A gap (a finished chunk skipped on resume) ends the group.
        assert_eq!(gpu_group(&[u(0, 0, 3), u(0, 6, 9)], 5, a), 3);
        // Size: `a` UAV-rollouts; one chunk always.
        let big = a as usize / 3;
        assert_eq!(gpu_group(&units, big, a), 3);
        assert_eq!(gpu_group(&units, big / 2, a), 6);
        assert_eq!(gpu_group(&units[..1], usize::MAX / 8, a), 3);
    }

    #[test]
    fn a_large_adapter_gets_calls_well_beyond_2_18_uav_rollouts() {
        // A 128 MiB binding (WebGPU's default): the scratch of 5 UAVs is 12 bytes, the per-UAV
        // accumulators larger; the call is bounded by them, then by the maximum.
        let small = gpu_group_agents(128 << 20, 5, 2);
        assert!(
            (GPU_GROUP_AGENTS..=GPU_GROUP_AGENTS_MAX).contains(&small),
            "{small}"
        );
        // A card with 4 GiB bindings: the maximum, 8× the old fixed size.
        assert_eq!(gpu_group_agents(4 << 30, 5, 2), GPU_GROUP_AGENTS_MAX);
        // 1000 UAVs: 2 kB of scratch a UAV; a 128 MiB binding holds 67k UAV-rollouts, below the
        // floor (the batches inside the call then split to fit, as before).
        assert_eq!(gpu_group_agents(128 << 20, 1000, 0), GPU_GROUP_AGENTS);
    }
}
