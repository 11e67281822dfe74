//! The one integration-test binary (one binary keeps link time down): the model's behaviour on
//! the paper scenario, and the `fmc` command line end to end.

mod analytics;
mod architecture;
mod cli;
mod estimate;
mod gpu;
mod model;
mod pipeline;
mod scaleout;
mod starts;
mod sweep;
mod tempdir;

use fmc::model::config::parse;
use fmc::model::plan::Plan;

/// A plan from run-file text.
pub fn plan(toml: &str) -> Plan {
    Plan::new(parse(toml, "test.toml").unwrap_or_else(|e| panic!("{e}")))
}
