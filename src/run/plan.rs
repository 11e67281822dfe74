//! `fmc run`'s options as typed ([`RunOptions`]) validated once into what the run will do
//! ([`RunPlan`]): the study, the output folder and how to open it, the shard, the backend and
//! precision asked for. Every check that needs no disk and no GPU happens here, before anything
//! is written. [`units`] cuts the study into work units.

use std::path::PathBuf;

use crate::data::dataset::Unit;
use crate::data::manifest::{Manifest, Shard};
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::sweep::{self, Study};
use crate::run::cpu::CpuKernel;
use crate::run::gpu::KernelLayout;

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

/// Options of `fmc run`, as typed on the command line.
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
    /// Float precision of the rows; None: the dataset's when continuing one, else f32 on a GPU
    /// and f64 on the CPU.
    pub precision: Option<Precision>,
    /// Which CPU step (default: the vectorized one up to 2048 UAVs).
    pub cpu_kernel: CpuKernel,
    /// Which GPU kernel layout (None: by formation size, `gpu::runner::auto_layout`).
    pub gpu_kernel: Option<KernelLayout>,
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

/// How the output folder is opened.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputMode {
    /// A new dataset; `force` replaces an existing one.
    Create {
        /// Replace an existing dataset folder.
        force: bool,
    },
    /// Continue the dataset there (`--resume`, or a shard joining the others).
    Join,
}

/// A validated `fmc run`.
#[derive(Debug)]
pub struct RunPlan {
    /// The run file.
    pub file: PathBuf,
    /// The run file expanded into sweep points.
    pub study: Study,
    /// The output folder.
    pub dir: PathBuf,
    /// Create or join it.
    pub output: OutputMode,
    /// This invocation's shard (flag or environment).
    pub shard: Option<Shard>,
    /// Rollouts per part file asked for (a joined dataset keeps its own).
    pub chunk_rollouts: Option<u32>,
    /// Backend asked for.
    pub backend: BackendChoice,
    /// Precision asked for.
    pub precision: Option<Precision>,
    /// CPU step asked for.
    pub cpu_kernel: CpuKernel,
    /// GPU kernel layout asked for.
    pub gpu_kernel: Option<KernelLayout>,
    /// Worker threads asked for.
    pub threads: Option<usize>,
    /// No progress output.
    pub quiet: bool,
}

impl RunPlan {
    /// Checks the options and loads the run file.
    pub fn from_options(o: &RunOptions) -> Result<Self> {
        check_flags(o)?;
        let study = sweep::load(
            &o.file,
            sweep::Overrides {
                rollouts: o.rollouts,
                seed: o.seed,
            },
        )?;
        let shard = match o.shard {
            Some(s) => Some(s),
            None => shard_from_env(|k| std::env::var(k).ok())?,
        };
        if shard.is_some() && o.out.is_none() {
            return Err(Error::Flag {
                flag: "--shard",
                message: "needs --out DIR: the folder every part of the run writes into".into(),
            });
        }
        let dir = o.out.clone().unwrap_or_else(|| {
            let name = &study.points[0].plan.config.name;
            PathBuf::from("results").join(format!("{name}-{}", crate::data::manifest::utc_stamp()))
        });
        Ok(Self {
            file: o.file.clone(),
            study,
            dir,
            output: if o.resume || shard.is_some() {
                OutputMode::Join
            } else {
                OutputMode::Create { force: o.force }
            },
            shard,
            chunk_rollouts: o.chunk_rollouts,
            backend: o.backend,
            precision: o.precision,
            cpu_kernel: o.cpu_kernel,
            gpu_kernel: o.gpu_kernel,
            threads: o.threads,
            quiet: o.quiet,
        })
    }

    /// The manifest this invocation writes.
    pub fn manifest_name(&self) -> String {
        Shard::manifest_name(self.shard)
    }

    /// What a dataset being joined fixes for this run: it must be this study's (same
    /// configuration hash, same fmc version), and its precision is the run's (a `--precision`
    /// that differs is refused, naming both). Returns the precision and the chunk size found.
    pub fn check_joinable(&self, manifests: &[(PathBuf, Manifest)]) -> Result<Joined> {
        let out_err = |message: String| Error::Output {
            path: self.dir.clone(),
            message,
        };
        let mut joined = Joined::default();
        for (path, m) in manifests {
            if m.config_hash != self.study.hash {
                return Err(out_err(format!(
                    "was made by a different configuration ({} has config hash {}, this run file gives {}); \
                     use a new --out, or --force without --resume to start over",
                    path.display(),
                    m.config_hash,
                    self.study.hash
                )));
            }
            if m.fmc_version != env!("CARGO_PKG_VERSION") {
                return Err(out_err(format!(
                    "was made by fmc {} ({}) and this is fmc {}: the model may differ between versions, so their rows \
                     do not belong in one dataset; use a new --out, or the version that made it",
                    m.fmc_version,
                    path.display(),
                    env!("CARGO_PKG_VERSION")
                )));
            }
            if let Some(p) = self.precision
                && p != m.precision
            {
                return Err(Error::Flag {
                    flag: "--precision",
                    message: format!(
                        "{p}: the dataset in {} is {} ({}), and one dataset holds one precision; \
                         continue it with --precision {} (or without --precision), or write a new --out",
                        self.dir.display(),
                        m.precision,
                        path.display(),
                        m.precision
                    ),
                });
            }
            if let Some((q, first)) = &joined.precision
                && *q != m.precision
            {
                return Err(out_err(format!(
                    "holds manifests of two precisions ({} is {q}, {} is {}); it cannot be continued",
                    first.display(),
                    path.display(),
                    m.precision
                )));
            }
            joined.precision = Some((m.precision, path.clone()));
            joined.chunk_rollouts = Some(m.chunk_rollouts);
            if path.file_name().and_then(|n| n.to_str()) == Some(self.manifest_name().as_str()) {
                joined.own = Some(m.clone());
            }
        }
        Ok(joined)
    }
}

/// What an existing dataset fixes for a run that joins it.
#[derive(Debug, Default)]
pub struct Joined {
    /// Its precision, and the manifest that says so.
    pub precision: Option<(Precision, PathBuf)>,
    /// Its rollouts per part file (file names depend on it).
    pub chunk_rollouts: Option<u32>,
    /// This invocation's own manifest from an earlier run (its history is kept and added to).
    pub own: Option<Manifest>,
}

fn check_flags(o: &RunOptions) -> Result<()> {
    if o.resume && o.out.is_none() {
        return Err(Error::Flag {
            flag: "--resume",
            message: "needs --out DIR: the folder every part of the run writes into".into(),
        });
    }
    if o.resume && o.force {
        return Err(Error::Flag {
            flag: "--resume",
            message: "and --force contradict each other: --force starts over, --resume continues".into(),
        });
    }
    for (flag, v) in [
        ("--chunk-rollouts", o.chunk_rollouts.map(u64::from)),
        ("--rollouts", o.rollouts.map(u64::from)),
        ("--threads", o.threads.map(|t| t as u64)),
    ] {
        if v == Some(0) {
            return Err(Error::Flag {
                flag,
                message: "must be ≥ 1".into(),
            });
        }
    }
    if o.backend == BackendChoice::Gpu && o.precision == Some(Precision::F64) {
        return Err(Error::Flag {
            flag: "--precision",
            message: "f64: the GPU path runs f32 only; use --backend cpu (or auto) for f64, or leave --precision out".into(),
        });
    }
    Ok(())
}

/// Parses `K/N` (0 ≤ K < N); `flag` names where the text came from.
pub fn parse_shard(text: &str, flag: &'static str) -> Result<Shard> {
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
    Ok(Shard { index: k, count: n })
}

/// The shard from the environment when `--shard` is not given: Slurm job arrays
/// (`SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN` of `SLURM_ARRAY_TASK_COUNT`) or a
/// Kubernetes Indexed Job (`JOB_COMPLETION_INDEX` of `FMC_SHARD_COUNT`).
pub fn shard_from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>> {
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
        return parse_shard(&format!("{k}/{count}"), "SLURM_ARRAY_TASK_ID").map(Some);
    }
    if let Some(id) = num("JOB_COMPLETION_INDEX")? {
        let Some(count) = num("FMC_SHARD_COUNT")? else {
            return Err(Error::Flag {
                flag: "JOB_COMPLETION_INDEX",
                message: "is set but FMC_SHARD_COUNT is not: set it to the Job's completions".into(),
            });
        };
        return parse_shard(&format!("{id}/{count}"), "JOB_COMPLETION_INDEX").map(Some);
    }
    Ok(None)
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

/// The units of `all` that shard `shard` runs (all of them without a shard).
pub fn shard_units(all: &[Unit], shard: Option<Shard>) -> Vec<Unit> {
    all.iter()
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|s| *i as u64 % u64::from(s.count) == u64::from(s.index)))
        .map(|(_, u)| *u)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_from_flags_and_engines() {
        assert_eq!(
            parse_shard("1/3", "--shard").unwrap(),
            Shard { index: 1, count: 3 }
        );
        for bad in ["3/3", "x", "1/x", "0/0"] {
            assert!(parse_shard(bad, "--shard").is_err(), "{bad}");
        }
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| pairs.iter().find(|(a, _)| *a == k).map(|(_, v)| v.to_string())
        };
        assert_eq!(
            shard_from_env(env(&[
                ("SLURM_ARRAY_TASK_ID", "5"),
                ("SLURM_ARRAY_TASK_MIN", "4"),
                ("SLURM_ARRAY_TASK_COUNT", "3")
            ]))
            .unwrap(),
            Some(Shard { index: 1, count: 3 })
        );
        assert_eq!(
            shard_from_env(env(&[("JOB_COMPLETION_INDEX", "2"), ("FMC_SHARD_COUNT", "4")])).unwrap(),
            Some(Shard { index: 2, count: 4 })
        );
        assert!(shard_from_env(env(&[("JOB_COMPLETION_INDEX", "2")])).is_err());
        assert_eq!(shard_from_env(env(&[])).unwrap(), None);
    }
}
