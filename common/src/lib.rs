//! DPAIL core library: the environment suite, expert demonstrations, data formats and the
//! pieces the learner and actor binaries stand on.

pub mod config;
pub mod dataset;
pub mod demos;
pub mod env;
pub mod eval;
pub mod io;
pub mod model;
pub mod process;
pub mod proto;
pub mod transport;

pub use dataset::{Dataset, DatasetError, DatasetMeta, Episode};
pub use env::{Env, EnvError, EnvSpec, Info, SimState, Step, VecEnv};
