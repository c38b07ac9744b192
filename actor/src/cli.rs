//! The actor's command line, shared by `dpail-actor` and `dpail actor`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use dpail_common::config::RunConfig;
use dpail_common::transport::shm::ShmLimits;

#[derive(clap::Args, Debug, Clone)]
pub struct ActorFlags {
    /// The run's TOML config (the same file the learner was given).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config field: `--set section.key=value` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
    /// The learner's gRPC address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub learner: String,
    /// This actor's slot: its seeds derive from the run's seed and the slot.
    #[arg(long, default_value_t = 0)]
    pub slot: u32,
    #[arg(long, default_value = "flex")]
    pub backend: String,
}

#[derive(clap::Parser, Debug)]
#[command(
    name = "dpail-actor",
    about = "DPAIL actor (Algorithm 2): rolls out θ_old for the learner"
)]
pub struct ActorArgs {
    #[command(flatten)]
    pub flags: ActorFlags,
}

/// Sets `stop` on Ctrl-C or SIGTERM, so the actor leaves between steps with its
/// shared-memory ports closed properly.
fn stop_on_signal(stop: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(async {
            let mut term =
                match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                    Ok(t) => t,
                    Err(_) => return,
                };
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        });
        stop.store(true, Ordering::SeqCst);
    });
}

pub fn run_flags(flags: ActorFlags) -> anyhow::Result<()> {
    let config = RunConfig::load(&flags.config, &flags.overrides)?;
    let stop = Arc::new(AtomicBool::new(false));
    stop_on_signal(stop.clone());
    let opts = crate::ActorOptions {
        shm_limits: ShmLimits::for_run(&config),
        config,
        learner: flags.learner,
        slot: flags.slot,
        backend: flags.backend,
    };
    let summary = crate::run(&opts, stop)?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

pub fn init_logging() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .try_init();
    dpail_common::env::route_mujoco_logs();
}

pub fn main(args: ActorArgs) -> anyhow::Result<()> {
    init_logging();
    run_flags(args.flags)
}
