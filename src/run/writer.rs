//! The chunk writer: one unit's results into its three part files, with the metadata that says
//! which configuration, backend, kernel and precision made them. Traces and UAVs are written
//! first and rollouts last, so a unit counts as finished once its rollouts file exists.

use arrow_schema::DataType;

use crate::data::dataset::{Dataset, Unit};
use crate::data::parquet::{
    read_metadata, rollouts_batch, sweep_column_type, traces_batch, uavs_batch, with_sweep_columns,
    write_parquet,
};
use crate::data::records::{Backend, RolloutRecord, Trace, UavRecord};
use crate::error::Result;
use crate::model::Precision;
use crate::model::sweep::Study;
use crate::run::executor::UnitOutput;

/// Writes units of one study into one dataset.
#[derive(Debug)]
pub struct ChunkWriter<'a> {
    dataset: &'a Dataset,
    study: &'a Study,
    /// Arrow type of each swept key's column, over all points.
    column_types: Vec<DataType>,
    /// Part files written so far.
    pub files: u64,
}

impl<'a> ChunkWriter<'a> {
    /// A writer for `study`'s units into `dataset`.
    pub fn new(dataset: &'a Dataset, study: &'a Study) -> Self {
        let column_types = (0..study.keys.len())
            .map(|k| sweep_column_type(study.points.iter().map(|p| &p.values[k].1)))
            .collect();
        Self {
            dataset,
            study,
            column_types,
            files: 0,
        }
    }

    /// Writes one unit's part files.
    pub fn write(&mut self, out: &UnitOutput) -> Result<()> {
        let u = &out.unit;
        let point = &self.study.points[u.point as usize];
        let plan = &point.plan;
        let ran = &out.ran;
        let on = |b: Backend| if ran.backend == b { ran.kernel } else { "none" };
        let metadata: Vec<(String, String)> = [
            ("fmc.version", env!("CARGO_PKG_VERSION").to_string()),
            ("fmc.config_hash", self.study.hash.clone()),
            ("fmc.point_config_hash", plan.config_hash.clone()),
            ("fmc.seed", plan.config.run.seed.to_string()),
            ("fmc.point", u.point.to_string()),
            (
                "fmc.adapter",
                ran.adapter.clone().unwrap_or_else(|| "none".into()),
            ),
            ("fmc.config", plan.config_toml.clone()),
            ("fmc.backend", ran.backend.as_str().to_string()),
            ("fmc.cpu_kernel", on(Backend::Cpu).to_string()),
            ("fmc.gpu_kernel", on(Backend::Gpu).to_string()),
            ("fmc.precision", ran.precision.as_str().to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let mut rows: Vec<&RolloutRecord> = Vec::with_capacity(out.results.len());
        let mut uavs: Vec<&UavRecord> = Vec::with_capacity(out.results.len() * plan.n);
        let mut trace = Trace::default();
        for r in &out.results {
            rows.push(&r.rollout);
            uavs.extend(&r.uavs);
            if let Some(t) = &r.trace {
                trace.extend_from(t);
            }
        }
        let name = u.file_name();
        if !trace.is_empty() {
            write_parquet(
                &self.dataset.part_path("traces", &name),
                &traces_batch(&trace),
                &metadata,
            )?;
            self.files += 1;
        }
        write_parquet(
            &self.dataset.part_path("uavs", &name),
            &uavs_batch(&uavs),
            &metadata,
        )?;
        let columns: Vec<(String, DataType, toml::Value)> = point
            .values
            .iter()
            .zip(&self.column_types)
            .map(|((k, v), t)| (k.clone(), t.clone(), v.clone()))
            .collect();
        write_parquet(
            &self.dataset.part_path("rollouts", &name),
            &with_sweep_columns(rollouts_batch(&rows), &columns),
            &metadata,
        )?;
        self.files += 2;
        Ok(())
    }
}

/// Whether `unit`'s files are all in the dataset, written for the study with `hash` at
/// `precision` (a file of another configuration or precision is run again).
pub fn unit_finished(dataset: &Dataset, unit: &Unit, traced: bool, hash: &str, precision: Precision) -> bool {
    let name = unit.file_name();
    let ours = read_metadata(&dataset.part_path("rollouts", &name)).is_some_and(|m| {
        let get = |k: &str| m.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str());
        get("fmc.config_hash") == Some(hash) && get("fmc.precision") == Some(precision.as_str())
    });
    ours && dataset.part_path("uavs", &name).is_file()
        && (!traced || dataset.part_path("traces", &name).is_file())
}
