//! Reading a dataset back: its manifests, the part files of a table, their batches and
//! metadata, typed columns, and the traces of one rollout. `fmc stats`, `fmc plot` and
//! `fmc report` all read through this.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Float64Array, RecordBatch, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::data::dataset::{self, Existing};
use crate::data::manifest::Manifest;
use crate::data::records::Trace;
use crate::data::status::Verdict;
use crate::error::{Error, Result};

fn data_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Dataset {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// A dataset folder opened for reading.
#[derive(Debug)]
pub struct DatasetReader {
    /// The folder.
    pub dir: PathBuf,
    /// Its manifests (one, or one per shard), read and checked.
    pub manifests: Vec<(PathBuf, Manifest)>,
}

/// The key-value metadata of a part file.
pub type Metadata = Vec<(String, String)>;

/// The value of `key` in `meta`.
pub fn meta<'a>(meta: &'a Metadata, key: &str) -> Option<&'a str> {
    meta.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
}

impl DatasetReader {
    /// Opens `dir` for reading: an inconsistent dataset (files of two configurations,
    /// precisions or chunkings; a damaged manifest) is refused, naming what differs; an
    /// incomplete one is read with a warning on stderr that says what is missing.
    pub fn open(dir: &Path) -> Result<Self> {
        let status = crate::data::status::survey(dir)?;
        match status.verdict {
            Verdict::Inconsistent => {
                return Err(data_err(
                    dir,
                    format!(
                        "is not one dataset: {} (fmc status {} says more)",
                        status.problems.join("; "),
                        dir.display()
                    ),
                ));
            }
            Verdict::Incomplete => eprintln!(
                "warning: {} is incomplete: {} of {} rollouts written ({}); what follows covers the rollouts written",
                dir.display(),
                status.rollouts_done,
                status.rollouts_total,
                status.problems.join("; ")
            ),
            Verdict::Complete => {}
        }
        Self::open_unchecked(dir)
    }

    /// Opens `dir` without checking what it holds.
    fn open_unchecked(dir: &Path) -> Result<Self> {
        let manifests = match dataset::inspect(dir)? {
            Existing::Dataset { manifests, .. } => manifests,
            Existing::Missing | Existing::NotAFolder => {
                return Err(data_err(
                    dir,
                    "no such folder; give the folder `fmc run --out` wrote",
                ));
            }
            Existing::Fresh | Existing::Foreign(_) => Vec::new(),
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            manifests,
        })
    }

    /// The first manifest (the run's, or shard 0's), if any.
    pub fn manifest(&self) -> Option<&Manifest> {
        self.manifests.first().map(|(_, m)| m)
    }

    /// The part files of `table` (`rollouts`, `uavs`, `traces`), sorted; none is an error that
    /// says why there may be none.
    pub fn parts(&self, table: &str) -> Result<Vec<PathBuf>> {
        let folder = self.dir.join(table);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&folder)
            .map_err(|_| data_err(&self.dir, format!("has no {table}/ folder: not an fmc dataset")))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(data_err(
                &folder,
                match table {
                    "traces" => "holds no .parquet files: set [output] trace_rollouts ≥ 1 in the run file",
                    _ => "holds no .parquet files: nothing to read (has the run finished a chunk?)",
                },
            ));
        }
        Ok(files)
    }

    /// Whether `table` has at least one part file.
    pub fn has(&self, table: &str) -> bool {
        self.parts(table).is_ok()
    }

    /// Reads one part file: its metadata, then every batch handed to `visit`.
    pub fn read(&self, path: &Path, mut visit: impl FnMut(&RecordBatch) -> Result<()>) -> Result<Metadata> {
        let corrupt = |e: &dyn std::fmt::Display| {
            data_err(
                path,
                format!("is not a readable Parquet file ({e}); remove it or rerun that chunk with --resume"),
            )
        };
        let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).map_err(|e| corrupt(&e))?)
            .map_err(|e| corrupt(&e))?;
        let metadata = crate::data::parquet::key_values(builder.metadata().file_metadata());
        for b in builder.build().map_err(|e| corrupt(&e))? {
            visit(&b.map_err(|e| corrupt(&e))?)?;
        }
        Ok(metadata)
    }

    /// The resolved configuration (`fmc.config`) of sweep point `point`, from the metadata of
    /// its first `rollouts/` part file; None when no part of it is here.
    pub fn point_config(&self, point: u32) -> Result<Option<String>> {
        let prefix = format!("part-p{point:05}-");
        for p in self.parts("rollouts")? {
            if !p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(&prefix))
            {
                continue;
            }
            let file = File::open(&p).map_err(|e| data_err(&p, format!("cannot be opened ({e})")))?;
            let builder = ParquetRecordBatchReaderBuilder::try_new(file)
                .map_err(|e| data_err(&p, format!("is not a readable Parquet file ({e})")))?;
            let m = crate::data::parquet::key_values(builder.metadata().file_metadata());
            if let Some(c) = meta(&m, "fmc.config") {
                return Ok(Some(c.to_string()));
            }
        }
        Ok(None)
    }

    /// The trace rows of rollout `rollout` of point `point` (every UAV, in file order), and the
    /// point's configuration (`fmc.config`).
    pub fn trace(&self, point: u32, rollout: u32) -> Result<(Trace, String)> {
        let mut t = Trace::default();
        let mut config = String::new();
        for p in self.parts("traces")? {
            let mut found = false;
            let m = self.read(&p, |b| {
                let (pt, ro, uav) = (
                    u32s(b, "point", &p)?,
                    u32s(b, "rollout", &p)?,
                    u32s(b, "uav", &p)?,
                );
                let c = |n: &str| f64s(b, n, &p);
                let (ts, x, y, z) = (c("t_s")?, c("x_m")?, c("y_m")?, c("z_m")?);
                let (vx, vy, vz) = (c("vx_mps")?, c("vy_mps")?, c("vz_mps")?);
                let (speed, pitch, heading) = (c("speed_mps")?, c("pitch_deg")?, c("heading_deg")?);
                let (fe, dev) = (c("formation_error_m")?, c("reference_deviation_m")?);
                for i in 0..b.num_rows() {
                    if pt.value(i) != point || ro.value(i) != rollout {
                        continue;
                    }
                    found = true;
                    t.point.push(point);
                    t.rollout.push(rollout);
                    t.uav.push(uav.value(i));
                    t.t.push(ts.value(i));
                    for (k, col) in [x, y, z].iter().enumerate() {
                        t.pos[k].push(col.value(i));
                    }
                    for (k, col) in [vx, vy, vz].iter().enumerate() {
                        t.vel[k].push(col.value(i));
                    }
                    t.speed.push(speed.value(i));
                    t.pitch_deg.push(pitch.value(i));
                    t.heading_deg.push(heading.value(i));
                    t.formation_error_m.push(fe.value(i));
                    t.reference_deviation_m.push(dev.value(i));
                }
                Ok(())
            })?;
            if found && config.is_empty() {
                config = meta(&m, "fmc.config").unwrap_or_default().to_string();
            }
        }
        if t.is_empty() {
            return Err(data_err(
                &self.dir,
                format!(
                    "has no trace of point {point}, rollout {rollout}: only the first [output] trace_rollouts rollouts of each point are traced"
                ),
            ));
        }
        Ok((t, config))
    }
}

/// Column `name` of `b` as `T`; a missing or mistyped column names the file.
pub fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| {
            data_err(
                path,
                format!("has no column {name:?} of the expected type: not an fmc part file"),
            )
        })
}

/// A u32 column.
pub fn u32s<'a>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a UInt32Array> {
    column::<UInt32Array>(b, name, path)
}

/// An f64 column.
pub fn f64s<'a>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a Float64Array> {
    column::<Float64Array>(b, name, path)
}

/// A string column.
pub fn strs<'a>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a StringArray> {
    column::<StringArray>(b, name, path)
}
