//! What is stored: the records a rollout produces ([`records`]), the dataset folder and its
//! atomic writes ([`dataset`]), its manifest ([`manifest`]), the Parquet tables ([`parquet`]).

pub mod dataset;
pub mod manifest;
pub mod parquet;
pub mod records;
