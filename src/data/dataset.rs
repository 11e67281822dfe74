//! The dataset on disk: `DIR/manifest.json` plus Parquet part files in `DIR/rollouts/`,
//! `DIR/uavs/` and `DIR/traces/`, one per work [`Unit`]. Every file is written under a temporary
//! name, synced and renamed, so a reader (or an interrupted run) never sees half a file.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::data::manifest::{Manifest, Shard};
use crate::error::{Error, Result};
use crate::model::Precision;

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

/// The units of points with these (index, rollouts), in order: points, then chunks of `chunk`
/// rollouts. Unit i of the list belongs to shard i mod N ([`in_shard`]).
pub fn cut_units(points: impl IntoIterator<Item = (u32, u32)>, chunk: u32) -> Vec<Unit> {
    let chunk = chunk.max(1);
    let mut u = Vec::new();
    for (point, rollouts) in points {
        let mut start = 0;
        while start < rollouts {
            let end = start.saturating_add(chunk).min(rollouts);
            u.push(Unit { point, start, end });
            start = end;
        }
    }
    u
}

/// Whether unit `index` (in the order of [`cut_units`]) belongs to shard `s`.
pub fn in_shard(index: usize, s: Shard) -> bool {
    index as u64 % u64::from(s.count) == u64::from(s.index)
}

/// `DIR/dataset.json`: what every run writing into a dataset agrees on, written once, atomically,
/// by the run that creates the dataset (docs/dataset.md, "What makes rows belong to one dataset").
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Identity {
    /// The run file's `name`.
    pub name: String,
    /// The study hash.
    pub config_hash: String,
    /// The precision of every row.
    pub precision: Precision,
    /// The fmc version that made it.
    pub fmc_version: String,
    /// Rollouts per part file (file names depend on it).
    pub chunk_rollouts: u32,
    /// When the dataset was started, UTC.
    pub created_utc: String,
}

/// The name of the identity file.
pub const IDENTITY: &str = "dataset.json";
/// The lock every process takes while it creates or joins a dataset (held for milliseconds).
const OPEN_LOCK: &str = ".fmc-lock";

impl Identity {
    /// Reads `DIR/dataset.json`.
    pub fn read(path: &Path) -> Result<Identity> {
        let bytes = fs::read(path).map_err(|e| Error::Dataset {
            path: path.to_path_buf(),
            message: format!("cannot read it: {e}"),
        })?;
        serde_json::from_slice(&bytes).map_err(|e| Error::Dataset {
            path: path.to_path_buf(),
            message: format!(
                "is not an fmc dataset identity ({e}); it was damaged, or written by another program"
            ),
        })
    }
}

/// What an output folder holds.
#[derive(Debug)]
pub enum Existing {
    /// Nothing at that path.
    Missing,
    /// A file, not a folder.
    NotAFolder,
    /// A folder holding something fmc did not write (its first few names).
    Foreign(Vec<String>),
    /// An empty folder, or one holding only fmc's own start-up files (empty table folders, a
    /// write probe, lock or temporary files): a run interrupted before its dataset existed.
    Fresh,
    /// An fmc dataset: its identity (absent in datasets of earlier versions) and manifests.
    Dataset {
        /// `dataset.json`.
        identity: Option<Identity>,
        /// Every `manifest*.json`, read and checked, sorted by name.
        manifests: Vec<(PathBuf, Manifest)>,
    },
}

fn is_manifest_name(name: &str) -> bool {
    name.starts_with("manifest") && name.ends_with(".json")
}

/// Whether `name`, an entry of a dataset folder, is one fmc writes there.
fn is_own_entry(dir: &Path, name: &str) -> bool {
    if TABLES.contains(&name) {
        // A table folder holds part files and their temporaries only.
        return fs::read_dir(dir.join(name)).is_ok_and(|entries| {
            entries.flatten().all(|e| {
                let n = e.file_name();
                let n = n.to_string_lossy();
                n.ends_with(".parquet") || (n.starts_with('.') && n.ends_with(".tmp"))
            })
        });
    }
    is_manifest_name(name)
        || name == IDENTITY
        || name == crate::data::estimate::ESTIMATE
        || name == "report.html"
        || name.starts_with(".fmc-")
        || (name.starts_with('.') && name.ends_with(".tmp"))
}

/// Looks at `dir` without changing it; a manifest or identity that cannot be read is an error.
pub fn inspect(dir: &Path) -> Result<Existing> {
    if !dir.exists() {
        return Ok(Existing::Missing);
    }
    if !dir.is_dir() {
        return Ok(Existing::NotAFolder);
    }
    let mut names: Vec<String> = fs::read_dir(dir)
        .map_err(|e| Error::Output {
            path: dir.to_path_buf(),
            message: format!("cannot read it: {e}"),
        })?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .collect();
    names.sort();
    let foreign: Vec<String> = names
        .iter()
        .filter(|n| !is_own_entry(dir, n))
        .take(3)
        .cloned()
        .collect();
    if !foreign.is_empty() {
        return Ok(Existing::Foreign(foreign));
    }
    let identity = names
        .iter()
        .any(|n| n == IDENTITY)
        .then(|| Identity::read(&dir.join(IDENTITY)))
        .transpose()?;
    let manifests = names
        .iter()
        .filter(|n| is_manifest_name(n))
        .map(|n| Manifest::read(&dir.join(n)).map(|m| (dir.join(n), m)))
        .collect::<Result<Vec<_>>>()?;
    if identity.is_none() && manifests.is_empty() {
        return Ok(Existing::Fresh);
    }
    Ok(Existing::Dataset { identity, manifests })
}

/// How a run opens its output folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OpenMode {
    /// A new dataset; `force` replaces an existing one (an fmc dataset or fmc's own start-up
    /// files only).
    Create {
        /// Replace an existing dataset.
        force: bool,
    },
    /// Continue the dataset there, or start it (`--resume`, shards).
    Join,
}

/// The open lock of a dataset folder, held while a run checks and claims the folder.
#[derive(Debug)]
pub struct Opening {
    dir: PathBuf,
    _lock: fs::File,
}

/// An output folder being filled, with this run's lock on its manifest: no other process can
/// run the same shard into it while this lives.
#[derive(Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    _run_lock: fs::File,
}

fn out_err(dir: &Path, message: impl Into<String>) -> Error {
    Error::Output {
        path: dir.to_path_buf(),
        message: message.into(),
    }
}

impl Opening {
    /// Makes the folder (a new one for [`OpenMode::Create`]) and takes its open lock, waiting
    /// for another process that holds it. `existing` is what the folder held before: a
    /// [`OpenMode::Create`] refuses anything there unless `force`, and even then replaces only
    /// an fmc dataset or fmc's own start-up files, so a mistyped `--out` cannot delete unrelated
    /// files.
    pub fn begin(dir: &Path, mode: OpenMode, existing: &Existing) -> Result<Opening> {
        match (mode, existing) {
            (_, Existing::NotAFolder) => return Err(out_err(dir, "exists and is not a folder")),
            (OpenMode::Join, Existing::Foreign(names)) => {
                return Err(out_err(
                    dir,
                    format!(
                        "exists and is not an fmc dataset (it holds {}); choose another folder",
                        names.join(", ")
                    ),
                ));
            }
            (OpenMode::Create { force: false }, Existing::Missing) | (OpenMode::Join, _) => {}
            (OpenMode::Create { force: false }, _) => {
                return Err(out_err(
                    dir,
                    "already exists; choose another folder, pass --force to replace it, or --resume to continue it",
                ));
            }
            (OpenMode::Create { force: true }, Existing::Foreign(names)) => {
                return Err(out_err(
                    dir,
                    format!(
                        "exists and does not look like an fmc dataset (no manifest.json; it holds {}); --force only replaces fmc datasets",
                        names.join(", ")
                    ),
                ));
            }
            (OpenMode::Create { force: true }, Existing::Missing) => {}
            (OpenMode::Create { force: true }, Existing::Fresh | Existing::Dataset { .. }) => {
                fs::remove_dir_all(dir)
                    .map_err(|e| out_err(dir, format!("cannot remove it for --force: {e}")))?;
            }
        }
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            fs::create_dir_all(parent).map_err(|e| out_err(dir, format!("cannot create it: {e}")))?;
        }
        match mode {
            // A new dataset is a folder this process made: another one's mkdir fails.
            OpenMode::Create { .. } => fs::create_dir(dir).map_err(|e| match e.kind() {
                std::io::ErrorKind::AlreadyExists => out_err(
                    dir,
                    "was created by another process just now; choose another folder, or --resume to join it",
                ),
                _ => out_err(dir, format!("cannot create it: {e}")),
            })?,
            OpenMode::Join => {
                fs::create_dir_all(dir).map_err(|e| out_err(dir, format!("cannot create it: {e}")))?
            }
        }
        let lock = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(OPEN_LOCK))
            .map_err(|e| out_err(dir, format!("cannot write into it: {e}")))?;
        lock.lock()
            .map_err(|e| out_err(dir, format!("cannot lock {OPEN_LOCK} in it: {e}")))?;
        Ok(Opening {
            dir: dir.to_path_buf(),
            _lock: lock,
        })
    }

    /// What the folder holds now, under the lock (another process may have just made it a
    /// dataset).
    pub fn inspect(&self) -> Result<Existing> {
        inspect(&self.dir)
    }

    /// Takes this run's lock on `manifest_name` (refusing when another process holds it: that
    /// shard is running now), writes `dataset.json` unless it exists, makes the table folders
    /// and probes that files can be written. The open lock is released.
    pub fn claim(self, identity: &Identity, manifest_name: &str) -> Result<Dataset> {
        let dir = &self.dir;
        let run_lock_path = dir.join(run_lock_name(manifest_name));
        let run_lock = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&run_lock_path)
            .map_err(|e| out_err(dir, format!("cannot write into it: {e}")))?;
        match run_lock.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                return Err(out_err(
                    dir,
                    format!(
                        "another fmc process is running {} into it now (it holds {}); wait for it to finish, or stop it and --resume",
                        if manifest_name == "manifest.json" {
                            "this run".to_string()
                        } else {
                            format!("the shard of {manifest_name}")
                        },
                        run_lock_path.display()
                    ),
                ));
            }
            Err(fs::TryLockError::Error(e)) => {
                return Err(out_err(
                    dir,
                    format!("cannot lock {}: {e}", run_lock_path.display()),
                ));
            }
        }
        let identity_path = dir.join(IDENTITY);
        if !identity_path.exists() {
            let mut text = serde_json::to_string_pretty(identity).expect("serializable");
            text.push('\n');
            write_atomic(&identity_path, |f| {
                f.write_all(text.as_bytes()).map_err(|e| Error::Write {
                    path: identity_path.clone(),
                    message: e.to_string(),
                })
            })?;
        }
        for t in TABLES {
            fs::create_dir_all(dir.join(t)).map_err(|e| out_err(dir, format!("cannot create {t}/: {e}")))?;
        }
        let probe = dir.join(".fmc-write-probe");
        fs::write(&probe, b"ok").map_err(|e| out_err(dir, format!("cannot write into it: {e}")))?;
        let _ = fs::remove_file(probe);
        Ok(Dataset {
            dir: self.dir.clone(),
            _run_lock: run_lock,
        })
    }
}

/// The lock file a run holds on its manifest `manifest_name` while it runs.
pub fn run_lock_name(manifest_name: &str) -> String {
    format!(".fmc-lock-{manifest_name}")
}

/// Whether a process holds the run lock of `manifest_name` in `dir` now.
pub fn is_running(dir: &Path, manifest_name: &str) -> bool {
    let Ok(f) = fs::File::open(dir.join(run_lock_name(manifest_name))) else {
        return false;
    };
    matches!(f.try_lock_shared(), Err(fs::TryLockError::WouldBlock))
}

/// The shard counts the folder's shard manifests and run locks name (`…-of-N.json`).
pub fn shard_counts(dir: &Path) -> Vec<u32> {
    let mut out: Vec<u32> = fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            let rest = n.strip_suffix(".json")?;
            let (_, count) = rest.split_once("manifest-shard-")?.1.split_once("-of-")?;
            count.parse().ok()
        })
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

impl Dataset {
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
