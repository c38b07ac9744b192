//! Soft actor-critic (Haarnoja et al. 2018) as the authors trained their experts: twin Q with
//! target networks, learned entropy temperature, tanh-squashed Gaussian actor, 256-256 MLPs.
//!
//! The networks are small MLPs with hand-written backward passes over the same single-thread
//! BLAS product as the U-Net (`dpail_model::ops::blas::sgemm`); see [`mlp`] for why.

pub mod adam;
pub mod agent;
pub mod mlp;
pub mod policy;
pub mod replay;
pub mod train;

pub use agent::{Batch, Sac, SacConfig, UpdateStats};
pub use policy::{ExpertFileError, ExpertPolicy, InputMap};
pub use train::{ExpertConfig, ExpertError, ExpertRun, ExpertRunConfig, Progress};
