//! Where an estimate's rows go: the dataset folder, in part files of `chunk` rollouts cut as
//! `fmc run` cuts them (so `fmc status` and the readers see an ordinary dataset), with a
//! manifest that counts each point's rollouts as they are written.

use crate::data::dataset::{Dataset, Unit};
use crate::data::manifest::{Manifest, RunStatus};
use crate::data::records::RolloutResult;
use crate::error::Result;
use crate::model::sweep::Study;
use crate::run::executor::{Ran, UnitOutput};
use crate::run::writer::ChunkWriter;

/// The rows of an estimate on their way to the dataset.
#[derive(Debug)]
pub struct EstimateSink<'a> {
    dataset: &'a Dataset,
    writer: ChunkWriter<'a>,
    chunk: u32,
    point: u32,
    /// Rows of `point` not written yet, in rollout order.
    pending: Vec<RolloutResult>,
    /// Rollouts of `point` written.
    written: u32,
    ran: Option<Ran>,
    /// The manifest, kept up to date.
    pub manifest: Manifest,
    manifest_name: String,
}

impl<'a> EstimateSink<'a> {
    /// A sink into `dataset` for `study`, starting at the first point, with `manifest` (its
    /// points' rollouts are counted up from 0).
    pub fn new(
        dataset: &'a Dataset,
        study: &'a Study,
        chunk: u32,
        mut manifest: Manifest,
        manifest_name: String,
    ) -> Self {
        for p in &mut manifest.points {
            p.rollouts = 0;
        }
        manifest.rollouts_total = 0;
        manifest.rollouts_this_manifest = 0;
        manifest.agent_steps = 0.0;
        Self {
            dataset,
            writer: ChunkWriter::new(dataset, study),
            chunk: chunk.max(1),
            point: 0,
            pending: Vec::new(),
            written: 0,
            ran: None,
            manifest,
            manifest_name,
        }
    }

    /// The index the next row of `point` will have.
    pub fn next_rollout(&self) -> u32 {
        self.written + self.pending.len() as u32
    }

    /// Starts writing `point` (the previous point ended with [`EstimateSink::end_point`]).
    pub fn begin_point(&mut self, point: u32) {
        debug_assert!(self.pending.is_empty());
        self.point = point;
        self.written = 0;
    }

    /// Takes one row of the current point, numbered [`EstimateSink::next_rollout`] (the caller
    /// numbers it), run by `ran`; full chunks are written at once.
    pub fn push(&mut self, ran: &Ran, row: RolloutResult, agent_steps: f64) -> Result<()> {
        debug_assert_eq!(row.rollout.rollout, self.next_rollout());
        // A chunk's metadata names what ran its first row (chunks stay cut as `fmc run` cuts
        // them; each row's `backend` column says what ran it).
        if self.pending.is_empty() {
            self.ran = Some(ran.clone());
        }
        self.manifest.agent_steps += agent_steps;
        self.pending.push(row);
        if self.pending.len() as u32 >= self.chunk {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let results = std::mem::take(&mut self.pending);
        let unit = Unit {
            point: self.point,
            start: self.written,
            end: self.written + results.len() as u32,
        };
        let out = UnitOutput {
            unit,
            ran: self.ran.clone().expect("a row was pushed"),
            results,
        };
        self.writer.write(&out)?;
        self.written = unit.end;
        let n = u64::from(unit.rollouts());
        if let Some(p) = self.manifest.points.iter_mut().find(|p| p.point == self.point) {
            p.rollouts = self.written;
        }
        self.manifest.rollouts_total += n;
        self.manifest.rollouts_this_manifest += n;
        crate::run::count_unit(&mut self.manifest.executions, &out);
        self.manifest.summarize_executions();
        self.dataset.write_manifest(&self.manifest_name, &self.manifest)
    }

    /// Writes the current point's last rows.
    pub fn end_point(&mut self) -> Result<()> {
        self.flush()
    }

    /// Marks the dataset complete.
    pub fn finish(&mut self, elapsed_s: f64) -> Result<()> {
        self.flush()?;
        self.manifest.status = RunStatus::Complete;
        self.manifest.elapsed_s = Some(elapsed_s);
        self.manifest.files_written = Some(self.writer.files);
        self.manifest.executions.retain(|e| e.units > 0);
        self.dataset.write_manifest(&self.manifest_name, &self.manifest)
    }
}
