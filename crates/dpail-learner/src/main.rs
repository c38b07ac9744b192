//! `dpail-learner`: the learner process (the same as `dpail learner`).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    dpail_learner::cli::main(dpail_learner::cli::LearnerArgs::parse())
}
