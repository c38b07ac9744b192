//! Soft actor-critic experts for the locomotion demonstrations: one SAC learner per mode (the
//! mode only changes the reward), trained with exact resumption, and the trained actor as a
//! deterministic expert policy for `dpail demos generate`.
//!
//! The networks are small MLPs with hand-written backward passes over the same single-thread
//! BLAS product as the U-Net (`dpail_model::ops::blas::sgemm`); see [`mlp`] for why.

pub mod adam;
pub mod agent;
pub mod expert;
pub mod mlp;
pub mod record;
pub mod replay;
pub mod symmetry;
pub mod train;

pub use agent::{Batch, Sac, SacConfig, UpdateStats};
pub use expert::{ExpertFileError, ExpertPolicy, InputMap};
pub use train::{ExpertConfig, ExpertError, ExpertRun, ExpertRunConfig, Progress};
