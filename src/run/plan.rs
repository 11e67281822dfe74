//! `fmc run`'s options as typed ([`RunOptions`]) validated once into what the run will do
//! ([`RunPlan`]): the study, the output folder and how to open it, the shard, the backend and
//! precision asked for. Every check that needs no disk and no GPU happens here, before anything
//! is written. [`units`] cuts the study into work units.

use std::path::{Path, PathBuf};

use crate::data::dataset::{self, Existing, IDENTITY, OpenMode, Unit};
use crate::data::manifest::{Manifest, Shard};
use crate::error::{Error, Result};
use crate::model::Precision;
use crate::model::sweep::{self, Study};
use crate::run::cpu::CpuKernel;
use crate::run::gpu::KernelLayout;

/// Rollouts per part file, at least: bounds memory and what an interrupted run can lose.
pub const CHUNK_ROLLOUTS: u32 = 1024;

/// Rollouts per part file at most, by default ([`default_chunk`]).
pub const CHUNK_MAX_ROLLOUTS: u32 = 16384;

/// Agent-steps a default part file holds at least, where short rollouts allow (2^22: about
/// 0.06 s of the lane kernel on two cores).
pub const CHUNK_AGENT_STEPS: u64 = 1 << 22;

/// Rollouts per part file when `--chunk-rollouts` does not say: [`CHUNK_ROLLOUTS`] unless the
/// study's heaviest rollout (UAVs × steps over its points) is so short that a file of them
/// would hold fewer than [`CHUNK_AGENT_STEPS`] agent-steps; then as many more as reach that, in
/// multiples of 1024, up to [`CHUNK_MAX_ROLLOUTS`]. Per-file costs (creating and renaming the
/// file, a compression context per column chunk, the footer) were most of a run of a million
/// one-second paper rollouts in files of 1024 (docs/performance.md). Every shard of a run
/// computes the same from the same run file; a resumed dataset keeps its own.
pub fn default_chunk(study: &Study) -> u32 {
    let heaviest = study
        .points
        .iter()
        .map(|p| p.plan.n as u64 * p.plan.steps.max(1))
        .max()
        .unwrap_or(1)
        .max(1);
    let want = CHUNK_AGENT_STEPS / heaviest;
    let rounded = want / u64::from(CHUNK_ROLLOUTS) * u64::from(CHUNK_ROLLOUTS);
    rounded.clamp(u64::from(CHUNK_ROLLOUTS), u64::from(CHUNK_MAX_ROLLOUTS)) as u32
}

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
    /// Which CPU step (default: the vectorized one, at every formation size).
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
    pub output: OpenMode,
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
    /// What it asks of the backend.
    pub fn ask(&self) -> crate::run::BackendAsk<'_> {
        crate::run::BackendAsk {
            backend: self.backend,
            precision: self.precision,
            threads: self.threads,
            cpu_kernel: self.cpu_kernel,
            gpu_kernel: self.gpu_kernel,
            study: &self.study,
            dir: &self.dir,
        }
    }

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
        check_starts(&study, &o.file)?;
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
                OpenMode::Join
            } else {
                OpenMode::Create { force: o.force }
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
    /// configuration hash, same fmc version) and, for a shard, split into as many shards; its
    /// precision is the run's (a `--precision` that differs is refused, naming both), and so is
    /// its chunking. Nothing to check for a new dataset.
    pub fn check_joinable(&self, existing: &Existing) -> Result<Joined> {
        let (identity, manifests) = match (self.output, existing) {
            (OpenMode::Join, Existing::Dataset { identity, manifests }) => (identity.as_ref(), manifests),
            _ => return Ok(Joined::default()),
        };
        if let Some((path, m)) = manifests.iter().find(|(_, m)| m.estimate.is_some()) {
            return Err(Error::Output {
                path: self.dir.clone(),
                message: format!(
                    "was written by fmc estimate (--event {:?}, in {}): its rows carry weights a plain run would mix up; use a new --out for fmc run",
                    m.estimate.as_deref().unwrap_or_default(),
                    path.display()
                ),
            });
        }
        let mut joined = Joined::default();
        let records = identity
            .map(|i| {
                (
                    self.dir.join(IDENTITY),
                    i.config_hash.as_str(),
                    i.fmc_version.as_str(),
                    i.precision,
                    i.chunk_rollouts,
                )
            })
            .into_iter()
            .chain(manifests.iter().map(|(p, m)| {
                (
                    p.clone(),
                    m.config_hash.as_str(),
                    m.fmc_version.as_str(),
                    m.precision,
                    m.chunk_rollouts,
                )
            }));
        for (path, hash, version, precision, chunk) in records {
            self.check_record(&path, hash, version, precision)?;
            if let Some((q, first)) = &joined.precision
                && *q != precision
            {
                return Err(Error::Output {
                    path: self.dir.clone(),
                    message: format!(
                        "holds rows of two precisions ({} says {q}, {} says {precision}); it cannot be continued",
                        first.display(),
                        path.display()
                    ),
                });
            }
            if joined.precision.is_none() {
                joined.precision = Some((precision, path.clone()));
                joined.chunk_rollouts = Some(chunk);
            }
        }
        joined.own = manifests
            .iter()
            .find(|(p, _)| p.file_name().and_then(|n| n.to_str()) == Some(self.manifest_name().as_str()))
            .map(|(_, m)| m.clone());
        self.check_shard_count()?;
        Ok(joined)
    }

    /// One record of a dataset (its identity or a manifest) against this run.
    fn check_record(&self, path: &Path, hash: &str, version: &str, precision: Precision) -> Result<()> {
        let out_err = |message: String| Error::Output {
            path: self.dir.clone(),
            message,
        };
        if hash != self.study.hash {
            return Err(out_err(format!(
                "was made by a different configuration ({} has config hash {hash}, this run file gives {}); \
                 use a new --out, or --force without --resume to start over",
                path.display(),
                self.study.hash
            )));
        }
        if version != env!("CARGO_PKG_VERSION") {
            return Err(out_err(format!(
                "was made by fmc {version} ({}) and this is fmc {}: the model may differ between versions, so their rows \
                 do not belong in one dataset; use a new --out, or the version that made it",
                path.display(),
                env!("CARGO_PKG_VERSION")
            )));
        }
        if let Some(p) = self.precision
            && p != precision
        {
            return Err(Error::Flag {
                flag: "--precision",
                message: format!(
                    "{p}: the dataset in {} is {precision} ({}), and one dataset holds one precision; \
                     continue it with --precision {precision} (or without --precision), or write a new --out",
                    self.dir.display(),
                    path.display()
                ),
            });
        }
        Ok(())
    }

    /// A shard joins only a folder whose other shards split the work the same way (a shard of
    /// another count would run units that overlap theirs).
    fn check_shard_count(&self) -> Result<()> {
        let Some(s) = self.shard else { return Ok(()) };
        match dataset::shard_counts(&self.dir)
            .into_iter()
            .find(|&c| c != s.count)
        {
            Some(c) => Err(Error::Flag {
                flag: "--shard",
                message: format!(
                    "{}/{}: {} holds shards of {c}; every shard of a dataset must split it the same way{}",
                    s.index,
                    s.count,
                    self.dir.display(),
                    if std::env::var_os("SLURM_ARRAY_TASK_ID").is_some() {
                        format!(
                            " (a resubmitted Slurm task? set FMC_SHARD_COUNT={c}: the task id is then the shard)"
                        )
                    } else {
                        String::new()
                    }
                ),
            }),
            None => Ok(()),
        }
    }
}

/// What an existing dataset fixes for a run that joins it.
#[derive(Debug, Default)]
pub struct Joined {
    /// Its precision, and the file that says so.
    pub precision: Option<(Precision, PathBuf)>,
    /// Its rollouts per part file (file names depend on it).
    pub chunk_rollouts: Option<u32>,
    /// This invocation's own manifest from an earlier run (its history is kept and added to).
    pub own: Option<Manifest>,
}

impl Joined {
    /// The dataset's precision, if it has one.
    pub fn precision(&self) -> Option<Precision> {
        self.precision.as_ref().map(|p| p.0)
    }
}

/// The first rollout of (the first 64) points has a start: a condition no draw can meet (a
/// minimum separation larger than the jitter can make) is refused before anything is written;
/// one that only some rollouts miss stops the run when it meets them.
/// The first rollout of each of the first 64 points has a feasible start (else the error
/// naming the setting that no draw met).
pub fn check_starts(study: &Study, file: &Path) -> Result<()> {
    for p in study.points.iter().take(64) {
        let start = p.plan.start(p.index, 0);
        if !start.feasible {
            let c = &p.plan.config;
            let (key, value, what) = if start.initial_redraws >= crate::model::plan::MAX_REDRAWS {
                (
                    "randomize.min_initial_separation_m",
                    c.min_initial_separation_m(),
                    "every pair of UAVs at least that far apart",
                )
            } else {
                (
                    "randomize.min_initial_obstacle_clearance_m",
                    c.randomize.min_initial_obstacle_clearance_m,
                    "every UAV at least that far from every obstacle",
                )
            };
            return Err(Error::Infeasible {
                message: format!(
                    "{}: {key} = {value} m: rollout 0 of point {} found no start with {what} in {} draws; lower it, \
                     or change the jitter",
                    file.display(),
                    p.index,
                    crate::model::plan::MAX_REDRAWS + 1
                ),
            });
        }
    }
    Ok(())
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
    let whole = |part: &str, what: &str| -> Result<u32> {
        let part = part.trim();
        part.parse::<u32>().map_err(|_| {
            bad(if !part.is_empty() && part.bytes().all(|b| b.is_ascii_digit()) {
                format!(
                    "{text:?}: {what} = {part} is more than the largest shard number, {}",
                    u32::MAX
                )
            } else {
                format!("{text:?}: {what} is not a whole number")
            })
        })
    };
    let (k, n) = (whole(k, "K")?, whole(n, "N")?);
    if n == 0 || k >= n {
        return Err(bad(format!(
            "{text:?}: need 0 ≤ K < N (shards are numbered 0 … N−1)"
        )));
    }
    Ok(Shard { index: k, count: n })
}

/// The shard from the environment when `--shard` is not given (docs/scale-out.md):
/// - a Slurm job array: with `FMC_SHARD_COUNT` = N, the task id is the shard index (arrays
///   `--array=0-(N-1)`, and any resubmission of some of their tasks, `--array=7`); without it,
///   only an array submitted whole as `--array=0-(N-1)` (`SLURM_ARRAY_TASK_MIN` = 0, step 1,
///   `SLURM_ARRAY_TASK_COUNT` = `SLURM_ARRAY_TASK_MAX` + 1) tells its size, and anything else (a
///   resubmission, a list, a step) is an error asking for `FMC_SHARD_COUNT`;
/// - a Kubernetes Indexed Job: `JOB_COMPLETION_INDEX` of `FMC_SHARD_COUNT`.
pub fn shard_from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>> {
    let num = |name: &'static str| -> Result<Option<u32>> {
        get(name)
            .map(|v| {
                v.trim().parse::<u32>().map_err(|_| Error::Flag {
                    flag: name,
                    message: format!("{v:?} is not a whole number from 0 to {}", u32::MAX),
                })
            })
            .transpose()
    };
    let count = num("FMC_SHARD_COUNT")?;
    if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
        if let Some(n) = count {
            return parse_shard(&format!("{id}/{n}"), "SLURM_ARRAY_TASK_ID")
                .map(Some)
                .map_err(|_| Error::Flag {
                    flag: "SLURM_ARRAY_TASK_ID",
                    message: format!(
                        "{id} is not a shard of FMC_SHARD_COUNT={n}: with FMC_SHARD_COUNT the array task ids are the shard indices 0..{}; submit --array=0-{}",
                        n.saturating_sub(1),
                        n.saturating_sub(1)
                    ),
                });
        }
        let (min, max, tasks, step) = (
            num("SLURM_ARRAY_TASK_MIN")?,
            num("SLURM_ARRAY_TASK_MAX")?,
            num("SLURM_ARRAY_TASK_COUNT")?,
            num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1),
        );
        return match (min, max, tasks) {
            (Some(0), Some(max), Some(tasks)) if step == 1 && u64::from(tasks) == u64::from(max) + 1 => {
                parse_shard(&format!("{id}/{tasks}"), "SLURM_ARRAY_TASK_ID").map(Some)
            }
            _ => Err(Error::Flag {
                flag: "SLURM_ARRAY_TASK_ID",
                message: format!(
                    "task {id} of a Slurm array {}-{}{} with {} tasks: fmc cannot tell from this how many shards the work \
                     has (a resubmission of some tasks, a list or a step). Set FMC_SHARD_COUNT to the size of the array \
                     as first submitted (--array=0-(N-1)); each task id is then its shard",
                    min.map_or("?".into(), |v| v.to_string()),
                    max.map_or("?".into(), |v| v.to_string()),
                    if step == 1 {
                        String::new()
                    } else {
                        format!(":{step}")
                    },
                    tasks.map_or("?".into(), |v| v.to_string()),
                ),
            }),
        };
    }
    if let Some(id) = num("JOB_COMPLETION_INDEX")? {
        let Some(count) = count else {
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
    dataset::cut_units(study.points.iter().map(|p| (p.index, p.plan.rollouts())), chunk)
}

/// The units of `all` that shard `shard` runs (all of them without a shard).
pub fn shard_units(all: &[Unit], shard: Option<Shard>) -> Vec<Unit> {
    all.iter()
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|s| dataset::in_shard(*i, s)))
        .map(|(_, u)| *u)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_part_files_grow_only_for_very_short_rollouts() {
        let study = |duration: f64, extra: &str| {
            let text = format!(
                "name = \"t\"\n[run]\nduration_s = {duration}\nrollouts = 1000000\n[formation]\npreset = \"paper\"\n{extra}"
            );
            sweep::parse(&text, "t.toml", Default::default()).unwrap()
        };
        // One second of the paper (5 UAVs × 50 steps = 250 agent-steps): 2^22 / 250 = 16777,
        // in multiples of 1024: 16384. Five seconds: 3355 → 3072. The paper's 800 s: 1024.
        assert_eq!(default_chunk(&study(1.0, "")), 16384);
        assert_eq!(default_chunk(&study(5.0, "")), 3072);
        assert_eq!(default_chunk(&study(800.0, "")), CHUNK_ROLLOUTS);
        // A sweep is sized by its heaviest point.
        assert_eq!(
            default_chunk(&study(1.0, "[sweep]\n\"run.duration_s\" = [1.0, 20.0]\n")),
            CHUNK_ROLLOUTS
        );
    }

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
        // An array submitted whole, as `sbatch --array=0-2` sets it.
        let whole: &[(&str, &str)] = &[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ];
        assert_eq!(
            shard_from_env(env(whole)).unwrap(),
            Some(Shard { index: 1, count: 3 })
        );
        // `sbatch --array=7` (a resubmission of one task of 16): its size is not in Slurm's
        // variables; an error asks for FMC_SHARD_COUNT, with which the task id is the shard.
        let again: &[(&str, &str)] = &[
            ("SLURM_ARRAY_TASK_ID", "7"),
            ("SLURM_ARRAY_TASK_MIN", "7"),
            ("SLURM_ARRAY_TASK_MAX", "7"),
            ("SLURM_ARRAY_TASK_COUNT", "1"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ];
        let e = shard_from_env(env(again)).unwrap_err().to_string();
        assert!(e.contains("FMC_SHARD_COUNT") && e.contains("task 7"), "{e}");
        let with_count: &[(&str, &str)] = &[
            ("SLURM_ARRAY_TASK_ID", "7"),
            ("SLURM_ARRAY_TASK_MIN", "7"),
            ("SLURM_ARRAY_TASK_COUNT", "1"),
            ("FMC_SHARD_COUNT", "16"),
        ];
        assert_eq!(
            shard_from_env(env(with_count)).unwrap(),
            Some(Shard { index: 7, count: 16 })
        );
        // A list (`--array=0,4,6`) or a step is not a size either.
        let list: &[(&str, &str)] = &[
            ("SLURM_ARRAY_TASK_ID", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_MAX", "6"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
            ("SLURM_ARRAY_TASK_STEP", "1"),
        ];
        assert!(shard_from_env(env(list)).is_err());
        let high: &[(&str, &str)] = &[("SLURM_ARRAY_TASK_ID", "16"), ("FMC_SHARD_COUNT", "16")];
        assert!(
            shard_from_env(env(high))
                .unwrap_err()
                .to_string()
                .contains("0..15")
        );
        assert_eq!(
            shard_from_env(env(&[("JOB_COMPLETION_INDEX", "2"), ("FMC_SHARD_COUNT", "4")])).unwrap(),
            Some(Shard { index: 2, count: 4 })
        );
        assert!(shard_from_env(env(&[("JOB_COMPLETION_INDEX", "2")])).is_err());
        assert_eq!(shard_from_env(env(&[])).unwrap(), None);
    }
}
