//! What is simulated: run files ([`config`]) expanded into sweep points ([`sweep`]), each turned
//! into a [`plan`] a backend can run, with generated formations ([`formation`]), the graph
//! analysis of `fmc check` ([`topology`]), the random streams ([`rng`]) and the step itself
//! ([`step`], the CPU twin of `shaders/`). Nothing here knows how or where a run executes.

pub mod config;
pub mod delay_margin;
pub mod formation;
pub mod plan;
pub mod rng;
pub mod step;
pub mod sweep;
pub mod topology;

pub use step::Precision;
