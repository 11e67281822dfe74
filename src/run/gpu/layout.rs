//! GPU-only `#[repr(C)]` layouts, kept in sync with `shaders/shared/types.wgsl` (a test holds
//! their sizes and offsets, and those of the shared `step` layouts, against naga's).

use bytemuck::{Pod, Zeroable};

use crate::model::config::ActiveSet;
use crate::model::step::Switches;
use crate::model::step::metrics::RolloutAcc as CpuAcc;

/// Switch bits of `Dispatch::switches`.
pub const SW_IAPF: u32 = 1;
/// Auxiliary obstacle term.
pub const SW_AUX: u32 = 2;
/// NSB projection.
pub const SW_NSB: u32 = 4;
/// Active set `domain`.
pub const SW_SET_DOMAIN: u32 = 8;
/// Active set `all`.
pub const SW_SET_ALL: u32 = 16;
/// Link loss or measurement noise on (stage 0 draws).
pub const SW_LINK: u32 = 32;
/// `last_close_step` when no neighbour was ever within r1.
pub const NO_STEP: u32 = u32::MAX;
/// `status` of a rollout that went non-finite.
pub const STATUS_NONFINITE: u32 = 1;

/// What one dispatch does.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Dispatch {
    /// UAVs per rollout.
    pub n: u32,
    /// Obstacles.
    pub m: u32,
    /// Rollouts in this batch.
    pub rollouts: u32,
    /// First step taken by this dispatch (≥ 1).
    pub step0: u32,
    /// Steps taken by this dispatch.
    pub steps: u32,
    /// `SW_*` bits.
    pub switches: u32,
    /// Metric window: final formation error from this step.
    pub final_from_step: u32,
    /// Metric window: max formation error from this step.
    pub settle_from_step: u32,
    /// Rollouts 0..traced of the batch record trace samples.
    pub traced: u32,
    /// A sample every this many steps.
    pub trace_every: u32,
    /// Sample number (step / trace_every) stored in slot 0 of the trace buffer this dispatch.
    pub trace_slot0: u32,
    /// Rollout index of the batch's first invocation (for the per-rollout link key).
    pub rollout0: u32,
    /// The point's key of the link stream (`rng::stream_key(seed, point, Link)`).
    pub link_key0: u32,
    /// Second word of that key.
    pub link_key1: u32,
    /// Link-loss threshold on the 24-bit uniform (`step::link::loss_threshold`).
    pub loss_threshold: u32,
    /// Padding to a multiple of 16 bytes (uniform layout).
    pub pad: u32,
}

/// f32 words per traced rollout and sample: each UAV's position and velocity, then the
/// formation error.
pub fn trace_words(n: usize) -> usize {
    6 * n + 1
}

/// The switches as bits.
pub fn switch_bits(sw: &Switches) -> u32 {
    let mut b = 0;
    if sw.iapf {
        b |= SW_IAPF;
    }
    if sw.aux {
        b |= SW_AUX;
    }
    if sw.nsb {
        b |= SW_NSB;
    }
    match sw.active_set {
        ActiveSet::Repulsive => {}
        ActiveSet::Domain => b |= SW_SET_DOMAIN,
        ActiveSet::All => b |= SW_SET_ALL,
    }
    b
}

/// Per-rollout accumulators, the GPU form of [`crate::model::step::metrics::RolloutAcc`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct RolloutAcc {
    /// See the CPU twin.
    pub min_separation: f32,
    /// See the CPU twin.
    pub min_clearance: f32,
    /// See the CPU twin.
    pub fe_sq_sum: f32,
    /// See the CPU twin.
    pub fe_final_sum: f32,
    /// See the CPU twin.
    pub fe_max: f32,
    /// See the CPU twin.
    pub fe_last: f32,
    /// See the CPU twin.
    pub collisions: u32,
    /// See the CPU twin.
    pub safety_violations: u32,
    /// See the CPU twin.
    pub obstacle_hits: u32,
    /// See the CPU twin.
    pub obstacle_violations: u32,
    /// Step, or `NO_STEP`.
    pub last_close_step: u32,
    /// See the CPU twin.
    pub last_step: u32,
    /// See the CPU twin.
    pub fe_samples: u32,
    /// See the CPU twin.
    pub fe_final_samples: u32,
    /// 0 ok, `STATUS_NONFINITE`.
    pub status: u32,
    /// Steps completed.
    pub completed: u32,
}

impl RolloutAcc {
    /// From the CPU accumulators (after the t = 0 sample, computed on the host in f32).
    pub fn from_cpu(a: &CpuAcc<f32>) -> Self {
        Self {
            min_separation: a.min_separation,
            min_clearance: a.min_clearance,
            fe_sq_sum: a.fe_sq_sum,
            fe_final_sum: a.fe_final_sum,
            fe_max: a.fe_max,
            fe_last: a.fe_last,
            collisions: a.collisions,
            safety_violations: a.safety_violations,
            obstacle_hits: a.obstacle_hits,
            obstacle_violations: a.obstacle_violations,
            last_close_step: a.last_close_step.map_or(NO_STEP, |s| s as u32),
            last_step: a.last_step as u32,
            fe_samples: a.fe_samples as u32,
            fe_final_samples: a.fe_final_samples as u32,
            status: 0,
            completed: 0,
        }
    }

    /// Back into the CPU accumulators (per-UAV parts and flags are filled by the caller).
    pub fn to_cpu(&self, into: &mut CpuAcc<f32>) {
        into.min_separation = self.min_separation;
        into.min_clearance = self.min_clearance;
        into.fe_sq_sum = self.fe_sq_sum;
        into.fe_final_sum = self.fe_final_sum;
        into.fe_max = self.fe_max;
        into.fe_last = self.fe_last;
        into.collisions = self.collisions;
        into.safety_violations = self.safety_violations;
        into.obstacle_hits = self.obstacle_hits;
        into.obstacle_violations = self.obstacle_violations;
        into.last_close_step = (self.last_close_step != NO_STEP).then_some(u64::from(self.last_close_step));
        into.last_step = u64::from(self.last_step);
        into.fe_samples = u64::from(self.fe_samples);
        into.fe_final_samples = u64::from(self.fe_final_samples);
    }
}
