//! `dpail-actor`: one actor process (the same as `dpail actor`).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    dpail_actor::cli::main(dpail_actor::cli::ActorArgs::parse())
}
