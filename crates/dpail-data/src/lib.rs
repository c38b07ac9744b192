//! Demonstrations: the one on-disk dataset format ([`dataset`]), the experts that make them for
//! the mazes, and imports of files others published ([`demos`]).

pub mod dataset;
pub mod demos;

pub use dataset::{Dataset, DatasetError, DatasetMeta, Episode};
