//! `dpail-actor`: one actor process (the same as `dpail actor`).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    // SAFETY: the first thing `main` does, before any thread is started.
    let _ = unsafe { dpail_model::ops::blas::pin_openblas_kernels() };
    dpail_actor::cli::main(dpail_actor::cli::ActorArgs::parse())
}
