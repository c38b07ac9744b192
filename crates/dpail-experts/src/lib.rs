//! The experts that make the locomotion demonstrations, one module per method:
//!
//! - [`sac`]: soft actor-critic, one learner per mode (the mode only changes the reward),
//!   trained with exact resumption; its actor becomes a small deterministic policy file.
//! - [`mpc`]: sampling-based model-predictive control (MPPI) on the simulator itself, for the
//!   modes SAC does not master within this machine's budget; nothing to train.
//!
//! [`record`] runs either for a number of episodes per mode and writes the dataset;
//! [`symmetry`] lets one Ant expert act for every direction of its quarter-turn orbit, and
//! [`steer`] walks it to each of AntGoal's goals.

pub mod mpc;
pub mod record;
pub mod sac;
pub mod steer;
pub mod symmetry;

pub use mpc::{Mpc, MpcConfig, MpcError};
pub use record::{Demonstrator, RecordConfig, RecordError, record};
pub use sac::{
    ExpertConfig, ExpertError, ExpertFileError, ExpertPolicy, ExpertRun, ExpertRunConfig, InputMap,
    Progress, Sac, SacConfig,
};
pub use steer::{GoalSeeker, SteerError};
