//! Backends step rollouts and fill [`crate::metrics`] records. The CPU backend is the reference;
//! every backend starts from [`crate::plan::Plan::initial_states`].

pub mod cpu;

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
