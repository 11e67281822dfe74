//! Backends step rollouts and fill [`crate::metrics`] records. The CPU backend is the reference;
//! every backend starts from [`crate::plan::Plan::initial_states`].

pub mod cpu;
pub mod lanes;

use std::fmt;

/// Float precision of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    /// Single precision, what GPUs run.
    F32,
    /// Double precision, the reference.
    #[default]
    F64,
}

impl Precision {
    /// "f32" or "f64".
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F64 => "f64",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Which CPU step runs the rollouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum CpuKernel {
    /// [`CpuKernel::Lanes`] up to [`lanes::max_uavs`] UAVs (2048),
    /// [`CpuKernel::Plain`] above.
    #[default]
    Auto,
    /// The vectorized step, rollouts in SIMD lanes ([`lanes`]).
    Lanes,
    /// The plain step, one rollout at a time, the WGSL twin ([`cpu::step`]).
    Plain,
}

impl CpuKernel {
    /// The kernel that runs a formation of `n` UAVs at `precision`.
    pub fn resolve(self, n: usize, precision: Precision) -> CpuKernel {
        match self {
            CpuKernel::Auto if n <= lanes::max_uavs(precision) => CpuKernel::Lanes,
            CpuKernel::Auto => CpuKernel::Plain,
            k => k,
        }
    }
    /// "auto", "lanes" or "plain".
    pub fn as_str(self) -> &'static str {
        match self {
            CpuKernel::Auto => "auto",
            CpuKernel::Lanes => "lanes",
            CpuKernel::Plain => "plain",
        }
    }
}
