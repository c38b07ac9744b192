//! What `dpail train` does with processes, as library types with tests of their own: the
//! learner and every actor slot are child processes started from a [`ProcessSpec`]; an
//! [`ActorPool`] restarts actors that fail (up to a limit per slot) and stops them at the end;
//! an [`EvalSchedule`] decides when a new policy file is evaluated. The binary only wires them
//! to the learner's gRPC status and the progress bar.

mod pool;
mod process;
mod schedule;

pub use pool::{ActorPool, PoolEvent, Stalls};
pub use process::{
    ProcessSpec, log_tail, terminate, wait_for_exit, wait_or_kill, wait_until_serving,
};
pub use schedule::EvalSchedule;

use std::path::PathBuf;

/// Why starting, watching or stopping a child process failed. Each variant names the process
/// (`learner`, `actor 3`, `eval`) it concerns.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// Its log file could not be opened for appending.
    #[error("{name}: opening the log {}: {source}", path.display())]
    Log {
        name: String,
        path: PathBuf,
        source: std::io::Error,
    },
    /// The operating system refused to start it.
    #[error("starting {name} ({}): {source}", program.display())]
    Spawn {
        name: String,
        program: PathBuf,
        source: std::io::Error,
    },
    /// Asking whether it had exited failed.
    #[error("{name}: waiting for it: {source}")]
    Wait {
        name: String,
        source: std::io::Error,
    },
    /// It exited before it was ready to serve; `log_tail` holds the end of its log.
    #[error("{name} exited ({status}) before serving; {}:\n{log_tail}", log.display())]
    ExitedEarly {
        name: String,
        status: std::process::ExitStatus,
        log: PathBuf,
        log_tail: String,
    },
    /// It was still not serving when the limit ran out (it has been sent SIGTERM).
    #[error("{name} did not start serving within {limit_s} s")]
    NotServing { name: String, limit_s: u64 },
}
