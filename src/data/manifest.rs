//! `manifest.json` (or a shard's `manifest-shard-K-of-N.json`): what a dataset holds and how it
//! was made, one typed schema for writing and reading (documented field by field in
//! `docs/dataset.md`). Scripts outside the repository read these fields: add fields, never
//! rename them.

use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::data::records::Backend;
use crate::error::{Error, Result};
use crate::model::Precision;

/// Whether the run (or shard) that writes a manifest has finished.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    /// Started, not finished (or killed).
    Running,
    /// Every unit of this manifest is written.
    Complete,
}

/// One shard of a run split over machines: the work units u with u mod count = index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// 0-based shard index.
    pub index: u32,
    /// Number of shards.
    pub count: u32,
}

impl Shard {
    /// The name of this shard's manifest.
    pub fn manifest_name(shard: Option<Shard>) -> String {
        match shard {
            Some(s) => format!("manifest-shard-{}-of-{}.json", s.index, s.count),
            None => "manifest.json".to_string(),
        }
    }
}

/// One sweep point as the manifest lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointEntry {
    /// Point index (the `point` column).
    pub point: u32,
    /// The value of every swept key, in the order of `sweep_keys`.
    #[serde(with = "ordered")]
    pub values: Vec<(String, toml::Value)>,
    /// Rollouts of the point.
    pub rollouts: u32,
    /// SHA-256 of the point's resolved configuration (`fmc.point_config_hash`).
    pub config_hash: String,
}

/// What ran some of a dataset's units: one entry per invocation and backend, in the order they
/// ran (a GPU that fails mid-run adds a CPU entry after its own; `--resume` appends).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Execution {
    /// The backend.
    pub backend: Backend,
    /// The precision its rows have.
    pub precision: Precision,
    /// The CPU step (`lanes`, `plain`) or GPU kernel layout (`rollout`, `workgroup`); several
    /// joined by `+` when the points of a sweep took different ones.
    pub kernel: String,
    /// The GPU adapter, `name (API, driver)`; null on the CPU.
    pub adapter: Option<String>,
    /// When this invocation started, UTC.
    pub started_utc: String,
    /// Units (part files) it wrote.
    pub units: u64,
    /// Rollouts it ran.
    pub rollouts: u64,
}

/// The file locations of the three tables.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tables {
    /// Glob of `rollouts/`.
    pub rollouts: String,
    /// Glob of `uavs/`.
    pub uavs: String,
    /// Glob of `traces/`.
    pub traces: String,
}

impl Default for Tables {
    fn default() -> Self {
        Self {
            rollouts: "rollouts/*.parquet".into(),
            uavs: "uavs/*.parquet".into(),
            traces: "traces/*.parquet".into(),
        }
    }
}

/// A dataset's manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// fmc version that wrote it.
    pub fmc_version: String,
    /// The run file's `name`.
    pub name: String,
    /// The run file as given on the command line.
    pub source_file: String,
    /// The study hash: SHA-256 over every point's configuration and the swept keys
    /// (`fmc.config_hash` of every part file).
    pub config_hash: String,
    /// Run seed.
    pub seed: u64,
    /// Every backend that ran, in the order of first use, joined by `+` (`cpu`, `gpu`,
    /// `gpu+cpu` after a GPU failure).
    pub backend: String,
    /// The GPU adapter, when one ran.
    pub adapter: Option<String>,
    /// The backend line printed at the start of the last invocation.
    pub backend_detail: String,
    /// The precision of every row of the dataset.
    pub precision: Precision,
    /// The CPU steps that ran (`lanes`, `plain`, `lanes+plain`); null if the CPU ran nothing.
    pub cpu_kernel: Option<String>,
    /// The GPU kernel layouts that ran; null if the GPU ran nothing.
    pub gpu_kernel: Option<String>,
    /// When the dataset was started, UTC.
    pub created_utc: String,
    /// `running` until this manifest's units are all written.
    pub status: RunStatus,
    /// The shard this manifest describes; null for an unsharded run.
    pub shard: Option<Shard>,
    /// Rollouts per part file.
    pub chunk_rollouts: u32,
    /// The swept dotted paths.
    pub sweep_keys: Vec<String>,
    /// Every sweep point.
    pub points: Vec<PointEntry>,
    /// Rollouts over all points.
    pub rollouts_total: u64,
    /// Rollouts this manifest's run (or shard) is responsible for.
    pub rollouts_this_manifest: u64,
    /// Steps per rollout (of point 0).
    pub steps: u64,
    /// UAVs (of point 0).
    pub uavs: usize,
    /// Agent-steps over all points.
    pub agent_steps: f64,
    /// The resolved configuration of a run without a sweep; null for a sweep (each point's is in
    /// its part files' `fmc.config`).
    pub config_toml: Option<String>,
    /// Where the tables are.
    pub tables: Tables,
    /// What ran, invocation by invocation.
    #[serde(default)]
    pub executions: Vec<Execution>,
    /// Seconds the last invocation took (set when it completes).
    #[serde(default)]
    pub elapsed_s: Option<f64>,
    /// Part files the last invocation wrote.
    #[serde(default)]
    pub files_written: Option<u64>,
    /// Rollouts the last invocation found finished and skipped.
    #[serde(default)]
    pub rollouts_skipped_as_finished: Option<u64>,
    /// The event of an `fmc estimate` dataset (its rows are weighted: `estimate.json`); absent
    /// for `fmc run`'s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate: Option<String>,
}

impl Manifest {
    /// Reads a manifest; an unreadable or malformed one is an error naming the file.
    pub fn read(path: &Path) -> Result<Manifest> {
        let bytes = std::fs::read(path).map_err(|e| Error::Dataset {
            path: path.to_path_buf(),
            message: format!("cannot read it: {e}"),
        })?;
        serde_json::from_slice(&bytes).map_err(|e| Error::Dataset {
            path: path.to_path_buf(),
            message: format!("is not an fmc manifest ({e}); it was damaged, or written by another program"),
        })
    }

    /// Sets the summary fields (`backend`, `adapter`, `cpu_kernel`, `gpu_kernel`) from
    /// [`Manifest::executions`]; with no execution yet they keep what the run planned.
    pub fn summarize_executions(&mut self) {
        if self.executions.is_empty() {
            return;
        }
        let distinct = |f: &dyn Fn(&Execution) -> Option<String>| -> Option<String> {
            let mut seen: Vec<String> = Vec::new();
            for e in &self.executions {
                if let Some(v) = f(e) {
                    for part in v.split('+') {
                        if !seen.iter().any(|s| s == part) {
                            seen.push(part.to_string());
                        }
                    }
                }
            }
            (!seen.is_empty()).then(|| seen.join("+"))
        };
        self.backend = distinct(&|e| Some(e.backend.as_str().to_string())).unwrap_or_default();
        self.adapter = distinct(&|e| e.adapter.clone());
        self.cpu_kernel = distinct(&|e| (e.backend == Backend::Cpu).then(|| e.kernel.clone()));
        self.gpu_kernel = distinct(&|e| (e.backend == Backend::Gpu).then(|| e.kernel.clone()));
    }
}

/// UTC time as `YYYYmmddTHHMMSSZ` (no date crate: days-to-civil of Howard Hinnant).
pub fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// (key, value) pairs as a JSON object in their own order (serde_json's map would sort them).
mod ordered {
    use super::*;

    pub fn serialize<S: Serializer>(
        v: &[(String, toml::Value)],
        s: S,
    ) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(v.len()))?;
        for (k, x) in v {
            m.serialize_entry(k, x)?;
        }
        m.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> std::result::Result<Vec<(String, toml::Value)>, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Vec<(String, toml::Value)>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object of swept values")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> std::result::Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = a.next_entry::<String, toml::Value>()? {
                    out.push((k, v));
                }
                Ok(out)
            }
        }
        d.deserialize_map(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn execution(backend: Backend, kernel: &str) -> Execution {
        Execution {
            backend,
            precision: Precision::F32,
            kernel: kernel.into(),
            adapter: (backend == Backend::Gpu).then(|| "llvmpipe (Vulkan, Mesa)".into()),
            started_utc: "20261216T000000Z".into(),
            units: 1,
            rollouts: 3,
        }
    }

    #[test]
    fn a_manifest_round_trips_with_its_values_in_order_and_sums_its_executions() {
        let mut m = Manifest {
            fmc_version: "0.1.0".into(),
            name: "t".into(),
            source_file: "t.toml".into(),
            config_hash: "ab".repeat(32),
            seed: 1,
            backend: "gpu".into(),
            adapter: None,
            backend_detail: "backend: gpu".into(),
            precision: Precision::F32,
            cpu_kernel: None,
            gpu_kernel: Some("rollout".into()),
            created_utc: utc_stamp(),
            status: RunStatus::Running,
            shard: Some(Shard { index: 1, count: 3 }),
            chunk_rollouts: 1024,
            sweep_keys: vec!["z.b".into(), "a.c".into()],
            points: vec![PointEntry {
                point: 0,
                values: vec![
                    ("z.b".into(), toml::Value::Float(1.5)),
                    ("a.c".into(), toml::Value::String("x".into())),
                ],
                rollouts: 3,
                config_hash: "cd".repeat(32),
            }],
            rollouts_total: 3,
            rollouts_this_manifest: 3,
            steps: 10,
            uavs: 5,
            agent_steps: 150.0,
            config_toml: None,
            tables: Tables::default(),
            executions: vec![
                execution(Backend::Gpu, "rollout"),
                execution(Backend::Cpu, "lanes"),
                execution(Backend::Cpu, "plain+lanes"),
            ],
            elapsed_s: None,
            files_written: None,
            rollouts_skipped_as_finished: None,
            estimate: None,
        };
        m.summarize_executions();
        assert_eq!(m.backend, "gpu+cpu");
        assert_eq!(m.cpu_kernel.as_deref(), Some("lanes+plain"));
        assert_eq!(m.gpu_kernel.as_deref(), Some("rollout"));
        assert_eq!(m.adapter.as_deref(), Some("llvmpipe (Vulkan, Mesa)"));
        let text = serde_json::to_string_pretty(&m).unwrap();
        assert!(
            text.find("\"z.b\"").unwrap() < text.find("\"a.c\": \"x\"").unwrap(),
            "{text}"
        );
        assert!(text.contains("\"precision\": \"f32\"") && text.contains("\"status\": \"running\""));
        let back: Manifest = serde_json::from_str(&text).unwrap();
        assert_eq!(back, m);
        assert_eq!(Shard::manifest_name(m.shard), "manifest-shard-1-of-3.json");
        assert_eq!(Shard::manifest_name(None), "manifest.json");
    }

    #[test]
    fn a_damaged_manifest_is_an_error_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("fmc-manifest-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("manifest.json");
        std::fs::write(&p, "{\"name\": 3").unwrap();
        let e = Manifest::read(&p).unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            e.contains("manifest.json") && e.contains("not an fmc manifest"),
            "{e}"
        );
    }
}
