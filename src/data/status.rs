//! What a dataset folder holds and lacks: its identity and manifests checked against each other,
//! every part file against the units they describe, each shard finished, running or missing.
//! `fmc status` prints it; `fmc stats`, `plot` and `report` refuse an inconsistent dataset and
//! warn on an incomplete one through it ([`crate::data::reader::DatasetReader::open`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::data::dataset::{self, Existing, IDENTITY, Identity, TABLES, Unit, cut_units, in_shard};
use crate::data::manifest::{Manifest, RunStatus, Shard};
use crate::data::parquet::{parquet_rows, read_metadata};
use crate::error::{Error, Result};

/// The verdict on a dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// Every unit of the study is written, once, by this configuration.
    Complete,
    /// Consistent, but units are missing (or still being run).
    Incomplete,
    /// Files that do not belong together: two configurations, precisions or chunkings.
    Inconsistent,
}

/// One shard of the work (the whole run, `index` 0 of `count` 1, without shards).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ShardStatus {
    /// Shard index.
    pub index: u32,
    /// Shard count.
    pub count: u32,
    /// Its manifest, when written.
    pub manifest: Option<String>,
    /// `complete`, `running` (a process holds its lock now), `incomplete` (a manifest, units
    /// missing, nobody running it) or `missing` (no manifest).
    pub state: &'static str,
    /// Units of this shard.
    pub units: u64,
    /// Of them, written.
    pub finished: u64,
}

/// Units of the study by state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct UnitCounts {
    /// All units of the study.
    pub total: u64,
    /// Written.
    pub finished: u64,
    /// Not written, in a shard a process is running now.
    pub in_flight: u64,
    /// Not written, and nobody running them.
    pub missing: u64,
}

/// What ran the part files: backend, precision, kernel, and how many files.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RanFiles {
    /// `cpu` or `gpu`.
    pub backend: String,
    /// `f32` or `f64`.
    pub precision: String,
    /// The CPU step or GPU layout.
    pub kernel: String,
    /// Part files of `rollouts/` it wrote.
    pub files: u64,
}

/// The state of a dataset folder.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DatasetStatus {
    /// The folder.
    pub dataset: String,
    /// The verdict.
    pub verdict: Verdict,
    /// What makes it incomplete or inconsistent, one sentence each.
    pub problems: Vec<String>,
    /// The run file's name.
    pub name: Option<String>,
    /// The study hash.
    pub config_hash: Option<String>,
    /// The fmc version that made it.
    pub fmc_version: Option<String>,
    /// The precision of its rows.
    pub precision: Option<String>,
    /// Rollouts per part file.
    pub chunk_rollouts: Option<u32>,
    /// Sweep points.
    pub points: u64,
    /// The swept keys.
    pub sweep_keys: Vec<String>,
    /// Rollouts of the study.
    pub rollouts_total: u64,
    /// Rollouts written.
    pub rollouts_done: u64,
    /// Units by state.
    pub units: UnitCounts,
    /// Every shard (one for an unsharded run).
    pub shards: Vec<ShardStatus>,
    /// Rows per table.
    pub rows: BTreeMap<String, u64>,
    /// What wrote the part files.
    pub ran: Vec<RanFiles>,
}

fn unreadable(dir: &Path, message: impl Into<String>) -> Error {
    Error::Dataset {
        path: dir.to_path_buf(),
        message: message.into(),
    }
}

/// The (point, first rollout) a part file name stands for.
fn unit_of_name(name: &str) -> Option<(u32, u32)> {
    let rest = name.strip_prefix("part-p")?.strip_suffix(".parquet")?;
    let (p, r) = rest.split_once("-r")?;
    Some((p.parse().ok()?, r.parse().ok()?))
}

/// Surveys `dir`. An error is a folder that is not a dataset or a file that cannot be read
/// (exit 2); everything else is in the status.
pub fn survey(dir: &Path) -> Result<DatasetStatus> {
    let (identity, manifests) = match dataset::inspect(dir)? {
        Existing::Missing | Existing::NotAFolder => {
            return Err(unreadable(
                dir,
                "no such folder; give the folder `fmc run --out` wrote",
            ));
        }
        Existing::Foreign(names) => {
            return Err(unreadable(
                dir,
                format!("is not an fmc dataset (it holds {})", names.join(", ")),
            ));
        }
        Existing::Fresh => (None, Vec::new()),
        Existing::Dataset { identity, manifests } => (identity, manifests),
    };
    let mut s = DatasetStatus {
        dataset: dir.display().to_string(),
        verdict: Verdict::Complete,
        problems: Vec::new(),
        name: None,
        config_hash: None,
        fmc_version: None,
        precision: None,
        chunk_rollouts: None,
        points: 0,
        sweep_keys: Vec::new(),
        rollouts_total: 0,
        rollouts_done: 0,
        units: UnitCounts::default(),
        shards: Vec::new(),
        rows: BTreeMap::new(),
        ran: Vec::new(),
    };
    let mut inconsistent = Vec::new();
    agree(identity.as_ref(), &manifests, &mut s, &mut inconsistent);
    let Some(reference) = manifests.first().map(|(_, m)| m) else {
        s.problems.push(if identity.is_some() {
            "no run has written its manifest yet (a run that was killed at its start, or one starting now)"
                .into()
        } else {
            "no run has written its identity or manifest yet (a run killed at its start)".into()
        });
        s.verdict = Verdict::Incomplete;
        count_rows(dir, &mut s);
        return Ok(s);
    };
    s.points = reference.points.len() as u64;
    s.sweep_keys = reference.sweep_keys.clone();
    s.rollouts_total = reference.rollouts_total;
    let chunk = s.chunk_rollouts.unwrap_or(reference.chunk_rollouts);
    let units = cut_units(reference.points.iter().map(|p| (p.point, p.rollouts)), chunk);
    let (finished, ran) = finished_units(dir, &units, &s, &mut inconsistent)?;
    s.ran = ran;
    check_twins(dir, &s, &mut inconsistent)?;
    s.shards = shards(dir, &manifests, &units, &finished, &mut inconsistent);
    s.units.total = units.len() as u64;
    s.units.finished = finished.len() as u64;
    s.rollouts_done = units
        .iter()
        .filter(|u| finished.contains(&(u.point, u.start)))
        .map(|u| u64::from(u.rollouts()))
        .sum();
    // Units not written are in flight when a process is running their shard.
    for (i, u) in units.iter().enumerate() {
        if finished.contains(&(u.point, u.start)) {
            continue;
        }
        let running = s.shards.iter().any(|sh| {
            sh.state == "running"
                && in_shard(
                    i,
                    Shard {
                        index: sh.index,
                        count: sh.count,
                    },
                )
        });
        if running {
            s.units.in_flight += 1;
        } else {
            s.units.missing += 1;
        }
    }
    count_rows(dir, &mut s);
    for sh in &s.shards {
        match sh.state {
            "running" => s.problems.push(format!(
                "{}: running now ({} of {} units written)",
                shard_label(sh),
                sh.finished,
                sh.units
            )),
            "missing" => s.problems.push(format!(
                "{}: has not started (no manifest; {} of {} units written)",
                shard_label(sh),
                sh.finished,
                sh.units
            )),
            "incomplete" => s.problems.push(format!(
                "{}: stopped before its end ({} of {} units written); run it again with --resume",
                shard_label(sh),
                sh.finished,
                sh.units
            )),
            _ => {}
        }
    }
    s.verdict = if !inconsistent.is_empty() {
        s.problems.splice(0..0, inconsistent);
        Verdict::Inconsistent
    } else if s.units.finished < s.units.total {
        Verdict::Incomplete
    } else {
        Verdict::Complete
    };
    Ok(s)
}

fn shard_label(sh: &ShardStatus) -> String {
    if sh.count == 1 && sh.manifest.as_deref() != Some("manifest-shard-0-of-1.json") {
        "the run".to_string()
    } else {
        format!("shard {}/{}", sh.index, sh.count)
    }
}

/// The identity and every manifest describe one study at one precision by one version.
fn agree(
    identity: Option<&Identity>,
    manifests: &[(PathBuf, Manifest)],
    s: &mut DatasetStatus,
    inconsistent: &mut Vec<String>,
) {
    let mut records: Vec<(String, String, String, String, u32, String)> = Vec::new();
    if let Some(i) = identity {
        records.push((
            IDENTITY.into(),
            i.config_hash.clone(),
            i.precision.as_str().into(),
            i.fmc_version.clone(),
            i.chunk_rollouts,
            i.name.clone(),
        ));
    }
    for (p, m) in manifests {
        records.push((
            p.file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
            m.config_hash.clone(),
            m.precision.as_str().into(),
            m.fmc_version.clone(),
            m.chunk_rollouts,
            m.name.clone(),
        ));
    }
    let Some(first) = records.first().cloned() else {
        return;
    };
    s.config_hash = Some(first.1.clone());
    s.precision = Some(first.2.clone());
    s.fmc_version = Some(first.3.clone());
    s.chunk_rollouts = Some(first.4);
    s.name = Some(first.5.clone());
    for r in &records[1..] {
        for (what, a, b) in [
            ("configuration (config hash)", &first.1, &r.1),
            ("precision", &first.2, &r.2),
            ("fmc version", &first.3, &r.3),
        ] {
            if a != b {
                inconsistent.push(format!("{} and {} differ in {what}: {a} vs {b}", first.0, r.0));
            }
        }
        if first.4 != r.4 {
            inconsistent.push(format!(
                "{} and {} differ in chunking: {} vs {} rollouts per part file",
                first.0, r.0, first.4, r.4
            ));
        }
    }
}

/// The units whose part files are all there, of this configuration and precision; a part file
/// that belongs to no unit, or to another configuration or precision, is a problem.
type Finished = (BTreeSet<(u32, u32)>, Vec<RanFiles>);

fn finished_units(
    dir: &Path,
    units: &[Unit],
    s: &DatasetStatus,
    inconsistent: &mut Vec<String>,
) -> Result<Finished> {
    let by_start: BTreeMap<(u32, u32), &Unit> = units.iter().map(|u| ((u.point, u.start), u)).collect();
    let mut finished = BTreeSet::new();
    let folder = dir.join("rollouts");
    let mut names: Vec<String> = std::fs::read_dir(&folder)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".parquet"))
        .collect();
    names.sort();
    let mut strays = 0usize;
    let mut ran: BTreeMap<(String, String, String), u64> = BTreeMap::new();
    for name in names {
        let path = folder.join(&name);
        let Some(meta) = read_metadata(&path) else {
            return Err(unreadable(
                &path,
                "is not a readable Parquet file; remove it, then --resume rewrites that chunk",
            ));
        };
        let get = |k: &str| meta.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        let hash = get("fmc.config_hash");
        if hash != s.config_hash {
            let short =
                |h: Option<&String>| h.map_or("none".to_string(), |h| format!("{}…", &h[..12.min(h.len())]));
            inconsistent.push(format!(
                "mixes files of two configurations: rollouts/{name} has config hash {}, the dataset {}",
                short(hash.as_ref()),
                short(s.config_hash.as_ref())
            ));
            continue;
        }
        let key = unit_of_name(&name);
        let Some(u) = key.and_then(|k| by_start.get(&k)) else {
            strays += 1;
            if strays <= 3 {
                inconsistent.push(format!(
                    "rollouts/{name} is not a part file of this dataset's units (another chunking or sweep?)"
                ));
            }
            continue;
        };
        if s.precision.is_some() && get("fmc.precision") != s.precision {
            inconsistent.push(format!(
                "rollouts/{name} holds {} rows in a {} dataset",
                get("fmc.precision").unwrap_or_default(),
                s.precision.clone().unwrap_or_default()
            ));
            continue;
        }
        if parquet_rows(&path) != Some(i64::from(u.rollouts())) {
            inconsistent.push(format!(
                "rollouts/{name} holds {} rows for a unit of {} rollouts",
                parquet_rows(&path).unwrap_or(-1),
                u.rollouts()
            ));
            continue;
        }
        if !dir.join("uavs").join(&name).is_file() {
            continue; // its writer was stopped between the files of the unit
        }
        let backend = get("fmc.backend").unwrap_or_default();
        let kernel = match backend.as_str() {
            "gpu" => get("fmc.gpu_kernel"),
            _ => get("fmc.cpu_kernel"),
        }
        .unwrap_or_default();
        *ran.entry((backend, get("fmc.precision").unwrap_or_default(), kernel))
            .or_default() += 1;
        finished.insert((u.point, u.start));
    }
    if strays > 3 {
        inconsistent.push(format!(
            "… {} more part files that are not this dataset's",
            strays - 3
        ));
    }
    let ran = ran
        .into_iter()
        .map(|((backend, precision, kernel), files)| RanFiles {
            backend,
            precision,
            kernel,
            files,
        })
        .collect();
    Ok((finished, ran))
}

/// The `uavs/` and `traces/` part files are this configuration's too (a folder that mixed
/// traces of two runs would draw both).
fn check_twins(dir: &Path, s: &DatasetStatus, inconsistent: &mut Vec<String>) -> Result<()> {
    for table in ["uavs", "traces"] {
        let mut names: Vec<String> = std::fs::read_dir(dir.join(table))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".parquet"))
            .collect();
        names.sort();
        for name in names {
            let path = dir.join(table).join(&name);
            let meta = read_metadata(&path).ok_or_else(|| {
                unreadable(
                    &path,
                    "is not a readable Parquet file; remove it, then --resume rewrites that chunk",
                )
            })?;
            let hash = meta
                .iter()
                .find(|(k, _)| k == "fmc.config_hash")
                .map(|(_, v)| v.clone());
            if hash != s.config_hash {
                inconsistent.push(format!(
                    "mixes files of two configurations: {table}/{name} is not of this dataset's configuration"
                ));
                break;
            }
        }
    }
    Ok(())
}

/// Every shard's state: from the manifests (one layout: unsharded, or shards of one count) and
/// the run locks held now.
fn shards(
    dir: &Path,
    manifests: &[(PathBuf, Manifest)],
    units: &[Unit],
    finished: &BTreeSet<(u32, u32)>,
    inconsistent: &mut Vec<String>,
) -> Vec<ShardStatus> {
    let names: Vec<(String, &Manifest)> = manifests
        .iter()
        .map(|(p, m)| {
            (
                p.file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
                m,
            )
        })
        .collect();
    let counts: BTreeSet<u32> = names
        .iter()
        .filter_map(|(_, m)| m.shard.map(|s| s.count))
        .collect();
    if counts.len() > 1 {
        inconsistent.push(format!(
            "holds shards of {} counts ({}); every shard of a dataset must split it the same way",
            counts.len(),
            counts.iter().map(u32::to_string).collect::<Vec<_>>().join(", ")
        ));
    }
    let whole = names.iter().find(|(n, _)| n == "manifest.json").map(|(_, m)| *m);
    let count = counts.iter().next().copied();
    let sharded = |c: u32| -> Vec<(Shard, String)> {
        (0..c)
            .map(|k| {
                let s = Shard { index: k, count: c };
                (s, Shard::manifest_name(Some(s)))
            })
            .collect()
    };
    // An unsharded manifest covers every unit, unless it is unfinished and shards are there too.
    let layout: Vec<(Shard, String)> = match (whole, count) {
        (Some(m), Some(c)) if m.status != RunStatus::Complete => sharded(c),
        (Some(_), _) => vec![(Shard { index: 0, count: 1 }, "manifest.json".to_string())],
        (None, Some(c)) => sharded(c),
        (None, None) => Vec::new(),
    };
    layout
        .into_iter()
        .map(|(s, name)| {
            let of_shard: Vec<&Unit> = units
                .iter()
                .enumerate()
                .filter(|(i, _)| in_shard(*i, s))
                .map(|(_, u)| u)
                .collect();
            let done = of_shard
                .iter()
                .filter(|u| finished.contains(&(u.point, u.start)))
                .count() as u64;
            let manifest = names.iter().find(|(n, _)| *n == name).map(|(_, m)| *m);
            let state = if dataset::is_running(dir, &name) {
                "running"
            } else if done == of_shard.len() as u64 {
                "complete"
            } else if manifest.is_some() {
                "incomplete"
            } else {
                "missing"
            };
            ShardStatus {
                index: s.index,
                count: s.count,
                manifest: manifest.map(|_| name.clone()),
                state,
                units: of_shard.len() as u64,
                finished: done,
            }
        })
        .collect()
}

/// Rows per table, from the part files' footers.
fn count_rows(dir: &Path, s: &mut DatasetStatus) {
    for t in TABLES {
        let rows: u64 = std::fs::read_dir(dir.join(t))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
            .filter_map(|p| parquet_rows(&p))
            .map(|r| r.max(0) as u64)
            .sum();
        s.rows.insert(t.to_string(), rows);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn part_file_names_give_their_unit() {
        assert_eq!(unit_of_name("part-p00003-r0000001024.parquet"), Some((3, 1024)));
        assert_eq!(unit_of_name("part-p3.parquet"), None);
        assert_eq!(unit_of_name("notes.parquet"), None);
    }
}
