//! The dataset on disk: `DIR/manifest.json` plus Parquet part files in `DIR/rollouts/`,
//! `DIR/uavs/` and `DIR/traces/`, one per work [`Unit`]. Every file is written under a temporary
//! name, synced and renamed, so a reader (or an interrupted run) never sees half a file.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::data::manifest::Manifest;
use crate::error::{Error, Result};

/// Folder names of the three tables.
pub const TABLES: [&str; 3] = ["rollouts", "uavs", "traces"];

/// Writes `bytes` to `path` atomically: a hidden temporary file in the same folder, fsync, rename.
pub fn write_atomic(path: &Path, write: impl FnOnce(&mut fs::File) -> Result<()>) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(".{name}.tmp"));
    let werr = |e: std::io::Error| Error::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let result = (|| {
        let mut f = fs::File::create(&tmp).map_err(werr)?;
        write(&mut f)?;
        f.flush().map_err(werr)?;
        f.sync_all().map_err(werr)?;
        fs::rename(&tmp, path).map_err(werr)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// One part file's worth of work: rollouts `start..end` of point `point`. The three tables hold
/// one part file per unit, of the same name.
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

    /// Rollouts in the unit.
    pub fn rollouts(&self) -> u32 {
        self.end - self.start
    }
}

/// What an output folder holds before a run touches it.
#[derive(Debug)]
pub enum Existing {
    /// Nothing at that path.
    Missing,
    /// An empty folder.
    Empty,
    /// An fmc dataset: its manifests (one, or one per shard), read and checked.
    Dataset(Vec<(PathBuf, Manifest)>),
    /// A folder with other content and no manifest.
    Foreign,
    /// A file, not a folder.
    NotAFolder,
}

fn is_manifest_name(name: &str) -> bool {
    name.starts_with("manifest") && name.ends_with(".json")
}

/// Looks at `dir` without changing it; a manifest that cannot be read is an error.
pub fn inspect(dir: &Path) -> Result<Existing> {
    if !dir.exists() {
        return Ok(Existing::Missing);
    }
    if !dir.is_dir() {
        return Ok(Existing::NotAFolder);
    }
    let entries: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(|e| Error::Output {
            path: dir.to_path_buf(),
            message: format!("cannot read it: {e}"),
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    if entries.is_empty() {
        return Ok(Existing::Empty);
    }
    let mut manifests: Vec<PathBuf> = entries
        .into_iter()
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(is_manifest_name)
        })
        .collect();
    manifests.sort();
    if manifests.is_empty() {
        return Ok(Existing::Foreign);
    }
    let read = manifests
        .into_iter()
        .map(|p| Manifest::read(&p).map(|m| (p, m)))
        .collect::<Result<Vec<_>>>()?;
    Ok(Existing::Dataset(read))
}

/// An output folder being filled.
#[derive(Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
}

impl Dataset {
    /// Creates `dir` with its table folders. An existing folder is refused unless `force`, and
    /// even then only replaced when it is empty or holds an fmc dataset (a manifest), so a
    /// mistyped `--out` cannot delete unrelated files.
    pub fn create(dir: &Path, force: bool, existing: &Existing) -> Result<Self> {
        let out_err = |message: String| Error::Output {
            path: dir.to_path_buf(),
            message,
        };
        match existing {
            Existing::Missing => {}
            _ if !force => {
                return Err(out_err(
                    "already exists; choose another folder or pass --force to replace it".into(),
                ));
            }
            Existing::NotAFolder => return Err(out_err("exists and is not a folder".into())),
            Existing::Foreign => {
                return Err(out_err(
                    "exists and does not look like an fmc dataset (no manifest.json); --force only replaces fmc datasets".into(),
                ));
            }
            Existing::Empty | Existing::Dataset(_) => {
                fs::remove_dir_all(dir).map_err(|e| out_err(format!("cannot remove it for --force: {e}")))?;
            }
        }
        Self::make(dir)
    }

    /// Opens `dir` to continue a dataset (`--resume`, shards), creating it when missing. The
    /// caller has checked that `existing` is this run's dataset (or missing or empty).
    pub fn join(dir: &Path, existing: &Existing) -> Result<Self> {
        let out_err = |message: &str| Error::Output {
            path: dir.to_path_buf(),
            message: message.into(),
        };
        match existing {
            Existing::NotAFolder => Err(out_err("exists and is not a folder")),
            Existing::Foreign => Err(out_err(
                "exists and is not an fmc dataset (no manifest*.json); choose another folder",
            )),
            Existing::Missing | Existing::Empty | Existing::Dataset(_) => Self::make(dir),
        }
    }

    /// The folder and its table folders, and a write probe so a run cannot fail only at its end.
    fn make(dir: &Path) -> Result<Self> {
        let out_err = |message: String| Error::Output {
            path: dir.to_path_buf(),
            message,
        };
        fs::create_dir_all(dir).map_err(|e| out_err(format!("cannot create it: {e}")))?;
        for t in TABLES {
            fs::create_dir_all(dir.join(t)).map_err(|e| out_err(format!("cannot create {t}/: {e}")))?;
        }
        let probe = dir.join(".fmc-write-probe");
        fs::write(&probe, b"ok").map_err(|e| out_err(format!("cannot write into it: {e}")))?;
        let _ = fs::remove_file(probe);
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    /// Path of a part file of `table`.
    pub fn part_path(&self, table: &str, name: &str) -> PathBuf {
        self.dir.join(table).join(name)
    }

    /// Removes what a killed write of `unit` left behind (its hidden temporary files).
    pub fn remove_temporaries(&self, unit: &Unit) {
        for t in TABLES {
            let _ = fs::remove_file(self.dir.join(t).join(format!(".{}.tmp", unit.file_name())));
        }
    }

    /// Writes a manifest (`manifest.json`, or a shard's `manifest-shard-K-of-N.json`) atomically.
    pub fn write_manifest(&self, name: &str, manifest: &Manifest) -> Result<()> {
        let path = self.dir.join(name);
        let werr = |e: String| Error::Write {
            path: path.clone(),
            message: e,
        };
        let mut text = serde_json::to_string_pretty(manifest).map_err(|e| werr(e.to_string()))?;
        text.push('\n');
        write_atomic(&path, |f| {
            f.write_all(text.as_bytes()).map_err(|e| werr(e.to_string()))
        })
    }
}
