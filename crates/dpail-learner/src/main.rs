//! `dpail-learner`: the learner process (the same as `dpail learner`).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    // SAFETY: the first thing `main` does, before any thread is started.
    let _ = unsafe { dpail_model::ops::blas::pin_openblas_kernels() };
    dpail_learner::cli::main(dpail_learner::cli::LearnerArgs::parse())
}
