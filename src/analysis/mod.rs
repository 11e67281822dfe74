//! What the results mean: `fmc stats` ([`stats`]), figures ([`plot`]) and the HTML report
//! ([`report`]) read datasets back, `fmc status` ([`status`]) says what one holds and lacks; `fmc check` ([`check`]) explains a run file before it runs;
//! [`exceedance`] computes the curves P(column ≤ x) that `fmc plot` and the report draw;
//! [`claims`], [`verify`] and [`bench`] run the executors to measure the paper's claims, compare
//! backends and time them.

pub mod bench;
pub mod check;
pub mod claims;
pub mod exceedance;
pub mod export;
pub mod plot;
pub mod report;
pub mod stats;
pub mod status;
pub mod verify;
