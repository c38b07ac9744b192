//! `dpail`: the one front-end command. Subcommands are thin: the work lives in the library crates
//! (and, for the service, in the learner and actor crates).

/// `println!` that returns the write's error instead of panicking, so that a reader who closes
/// the pipe early (`dpail status | head`) ends the command quietly ([`main`]).
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($t)*).map_err(crate::StdoutClosed::or_io)
    }};
}

/// Standard output was closed by its reader (`dpail status | head -1`): not a failure of the
/// command. Only a write to stdout is marked so; a broken pipe anywhere else (a socket the
/// learner closed) stays an error.
#[derive(Debug)]
pub(crate) struct StdoutClosed;

impl std::fmt::Display for StdoutClosed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("standard output was closed")
    }
}

impl std::error::Error for StdoutClosed {}

impl StdoutClosed {
    /// A failed write to stdout as an error: [`StdoutClosed`] for a broken pipe, else itself.
    pub(crate) fn or_io(e: std::io::Error) -> anyhow::Error {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            anyhow::Error::new(StdoutClosed)
        } else {
            e.into()
        }
    }
}

mod bench;
mod bench_flood;
mod bench_transport;
mod cmd_bc;
mod cmd_demos;
mod cmd_env;
mod cmd_eval;
mod cmd_experts;
mod cmd_plot;
mod cmd_train;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "dpail",
    version,
    about = "Diffusion policies by adversarial imitation learning (DPAIL)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Inspect and replay environments.
    #[command(subcommand)]
    Env(cmd_env::EnvCommand),
    /// Train and evaluate the SAC experts that record the locomotion demonstrations.
    #[command(subcommand)]
    Experts(cmd_experts::ExpertsCommand),
    /// Make and inspect expert demonstrations.
    #[command(subcommand)]
    Demos(cmd_demos::DemosCommand),
    /// Train: the learner plus N actor processes on this host.
    Train(cmd_train::TrainArgs),
    /// Train the Diffusion-BC baseline (paper Eq. 3) into a run folder.
    Bc(cmd_bc::BcArgs),
    /// Evaluate a run's policy as the paper does (score, mode entropy, MMD) into RUN/eval.json.
    Eval(cmd_eval::EvalArgs),
    /// Draw a run's pictures (learning curves; trajectories like the paper's Figure 1).
    Plot(cmd_plot::PlotArgs),
    /// The learner's state over gRPC.
    Status(cmd_train::StatusArgs),
    /// The learner process alone (what `train` starts; use it to deploy by hand).
    Learner(dpail_learner::cli::LearnerFlags),
    /// One actor process (what `train` starts; point it at any learner).
    Actor(dpail_actor::cli::ActorFlags),
    /// Benchmarks that print JSON lines (same records as the PyTorch peer).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn main() -> anyhow::Result<()> {
    // SAFETY: the first thing `main` does, before any thread is started.
    let pin = unsafe { dpail_model::ops::blas::pin_openblas_kernels() };
    dpail_io::process::init_logging();
    if let Some(dpail_model::ops::blas::KernelPin {
        core,
        replaced: Some(was),
    }) = pin
    {
        // Debug, not info: hosts that set the variable for everything would print it on every
        // command. docs/model.md says what is chosen and why.
        tracing::debug!(
            "OpenBLAS: {core} kernels for this CPU, not the environment's OPENBLAS_CORETYPE={was} \
             (set DPAIL_OPENBLAS_CORETYPE to choose)"
        );
    }
    dpail_env::route_mujoco_logs();
    dpail_model::backend::init_cpu_threads();
    let result = match Cli::parse().command {
        Command::Env(c) => cmd_env::run(c),
        Command::Experts(c) => cmd_experts::run(c),
        Command::Demos(c) => cmd_demos::run(c),
        Command::Bench(c) => bench::run(c),
        Command::Train(a) => cmd_train::train(a),
        Command::Status(a) => cmd_train::status(a),
        Command::Bc(a) => cmd_bc::run(a),
        Command::Eval(a) => cmd_eval::eval(a),
        Command::Plot(a) => cmd_plot::plot(a),
        Command::Learner(f) => dpail_learner::cli::run_flags(f),
        Command::Actor(f) => dpail_actor::cli::run_flags(f),
    };
    // A closed stdout is the reader's choice, not a failure of the command (as for `cat`).
    match result {
        Err(e) if is_broken_pipe(&e) => Ok(()),
        r => r,
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain()
        .any(|c| c.downcast_ref::<StdoutClosed>().is_some())
}
