//! What is stored: the records a rollout produces ([`records`]), the dataset folder and its
//! atomic writes ([`dataset`]), its manifest ([`manifest`]), the Parquet tables ([`parquet`]), reading it all back
//! ([`reader`]) and what it holds and lacks ([`status`]).

pub mod dataset;
pub mod estimate;
pub mod manifest;
pub mod parquet;
pub mod reader;
pub mod records;
pub mod status;
