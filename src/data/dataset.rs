//! The dataset on disk: `DIR/manifest.json` plus Parquet part files in `DIR/rollouts/`,
//! `DIR/uavs/` and `DIR/traces/`. Every file is written under a temporary name, synced and
//! renamed, so a reader (or an interrupted run) never sees half a file.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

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

/// An output folder being filled.
#[derive(Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
}

impl Dataset {
    /// Creates `dir` with its table folders. An existing folder is refused unless `force`, and
    /// even then only replaced when it is empty or holds an fmc dataset (a `manifest.json`), so a
    /// mistyped `--out` cannot delete unrelated files.
    pub fn create(dir: &Path, force: bool) -> Result<Self> {
        let out_err = |message: String| Error::Output {
            path: dir.to_path_buf(),
            message,
        };
        if dir.exists() {
            if !force {
                return Err(out_err(
                    "already exists; choose another folder or pass --force to replace it".into(),
                ));
            }
            if !dir.is_dir() {
                return Err(out_err("exists and is not a folder".into()));
            }
            let empty = fs::read_dir(dir).map(|mut d| d.next().is_none()).unwrap_or(false);
            let has_manifest = fs::read_dir(dir).into_iter().flatten().flatten().any(|e| {
                e.file_name()
                    .to_str()
                    .is_some_and(|n| n.starts_with("manifest") && n.ends_with(".json"))
            });
            if !empty && !has_manifest {
                return Err(out_err(
                    "exists and does not look like an fmc dataset (no manifest.json); --force only replaces fmc datasets".into(),
                ));
            }
            fs::remove_dir_all(dir).map_err(|e| out_err(format!("cannot remove it for --force: {e}")))?;
        }
        fs::create_dir_all(dir).map_err(|e| out_err(format!("cannot create it: {e}")))?;
        for t in TABLES {
            fs::create_dir_all(dir.join(t)).map_err(|e| out_err(format!("cannot create {t}/: {e}")))?;
        }
        // Probe writability now, so the run cannot fail only at the end.
        let probe = dir.join(".fmc-write-probe");
        fs::write(&probe, b"ok").map_err(|e| out_err(format!("cannot write into it: {e}")))?;
        let _ = fs::remove_file(probe);
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    /// Opens `dir` to continue a dataset (`--resume`, shards): creates it when missing; an
    /// existing folder must hold an fmc manifest with config hash `hash` (any shard's manifest
    /// will do), or be empty. Returns the dataset and the manifest found.
    pub fn join(dir: &Path, hash: &str) -> Result<(Self, Option<serde_json::Value>)> {
        let out_err = |message: String| Error::Output {
            path: dir.to_path_buf(),
            message,
        };
        let mut found = None;
        if dir.exists() {
            let entries: Vec<PathBuf> = fs::read_dir(dir)
                .map_err(|e| out_err(format!("cannot read it: {e}")))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .collect();
            let manifests: Vec<&PathBuf> = entries
                .iter()
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("manifest") && n.ends_with(".json"))
                })
                .collect();
            if manifests.is_empty() && !entries.is_empty() {
                return Err(out_err(
                    "exists and is not an fmc dataset (no manifest*.json); choose another folder".into(),
                ));
            }
            for m in manifests {
                let v: serde_json::Value = fs::read(m)
                    .ok()
                    .and_then(|b| serde_json::from_slice(&b).ok())
                    .ok_or_else(|| out_err(format!("{} is not readable JSON", m.display())))?;
                if v["config_hash"].as_str() != Some(hash) {
                    return Err(out_err(format!(
                        "was made by a different configuration ({} has config hash {}, this run file gives {hash}); \
                         use a new --out, or --force without --resume to start over",
                        m.display(),
                        v["config_hash"].as_str().unwrap_or("none")
                    )));
                }
                found = Some(v);
            }
        }
        fs::create_dir_all(dir).map_err(|e| out_err(format!("cannot create it: {e}")))?;
        for t in TABLES {
            fs::create_dir_all(dir.join(t)).map_err(|e| out_err(format!("cannot create {t}/: {e}")))?;
        }
        Ok((
            Self {
                dir: dir.to_path_buf(),
            },
            found,
        ))
    }

    /// Path of a part file of `table`.
    pub fn part_path(&self, table: &str, name: &str) -> PathBuf {
        self.dir.join(table).join(name)
    }

    /// Writes `manifest.json` atomically.
    pub fn write_manifest(&self, manifest: &serde_json::Value) -> Result<()> {
        self.write_named_manifest("manifest.json", manifest)
    }

    /// Writes a manifest (`manifest.json`, or a shard's `manifest-shard-K-of-N.json`) atomically.
    pub fn write_named_manifest(&self, name: &str, manifest: &serde_json::Value) -> Result<()> {
        let path = self.dir.join(name);
        write_atomic(&path, |f| {
            serde_json::to_writer_pretty(&mut *f, manifest).map_err(|e| Error::Write {
                path: path.clone(),
                message: e.to_string(),
            })?;
            f.write_all(b"\n").map_err(|e| Error::Write {
                path: path.clone(),
                message: e.to_string(),
            })
        })
    }
}
