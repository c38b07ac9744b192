//! The actor's command line, shared by `dpail-actor` and `dpail actor`.

use std::io::Write as _;
use std::path::PathBuf;

use dpail_config::RunConfig;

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
    /// The slot to ask for: its seeds derive from the run's seed and the slot. Default: the
    /// learner gives the lowest free one (as for a Deployment's replicas).
    #[arg(long)]
    pub slot: Option<u32>,
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// A file holding the learner's bearer token (default: the DPAIL_TOKEN environment
    /// variable; neither: no token).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// When the run ends, stay up and idle until stopped instead of exiting: a Deployment
    /// restarts replicas that exit, which would register them again and again.
    #[arg(long)]
    pub idle_when_finished: bool,
    /// A learner that stops before its run's last iteration is waited for (reconnecting with
    /// backoff), not taken as the end: a StatefulSet's learner pod comes back and resumes.
    #[arg(long)]
    pub follow_resumes: bool,
    /// Serve Prometheus metrics (`GET /metrics`, text format) on this address (port 0: any
    /// free one, named in the log); default: none.
    #[arg(long)]
    pub metrics_listen: Option<std::net::SocketAddr>,
    #[command(flatten)]
    pub tls: TlsClientFlags,
}

/// How a client reaches a TLS learner (shared by the actor, `dpail status`, `dpail eval`).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct TlsClientFlags {
    /// Connect with TLS, trusting this CA certificate (PEM); default: plaintext.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// The name the learner's certificate must hold (default: the host of the address).
    #[arg(long, requires = "tls_ca")]
    pub tls_domain: Option<String>,
}

impl TlsClientFlags {
    pub fn client_tls(&self) -> Option<dpail_transport::tls::ClientTls> {
        self.tls_ca
            .as_ref()
            .map(|ca| dpail_transport::tls::ClientTls {
                ca: ca.clone(),
                domain: self.tls_domain.clone(),
            })
    }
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

pub fn run_flags(flags: ActorFlags) -> anyhow::Result<()> {
    let config = RunConfig::load(&flags.config, &flags.overrides)?;
    // Leaves between steps, with its shared-memory ports closed properly.
    let stop = dpail_io::process::stop_on_signal();
    let opts = crate::ActorOptions {
        shm_limits: config.shm_limits(),
        config,
        learner: flags.learner,
        slot: flags.slot,
        backend: flags.backend,
        token: dpail_transport::auth::Token::resolve(flags.token_file.as_deref())?,
        tls: flags.tls.client_tls(),
        follow_resumes: flags.follow_resumes,
        metrics_listen: flags.metrics_listen,
    };
    let summary = crate::run(&opts, stop.clone())?;
    // An error, not println!'s panic, when the reader has gone: `dpail` ends quietly on it.
    writeln!(
        std::io::stdout().lock(),
        "{}",
        serde_json::to_string(&summary)?
    )?;
    if flags.idle_when_finished && summary.finished {
        tracing::info!("the run has ended; idle until stopped");
        while !stop.load(std::sync::atomic::Ordering::SeqCst) {
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
    }
    Ok(())
}

pub fn main(args: ActorArgs) -> anyhow::Result<()> {
    dpail_io::process::init_logging();
    dpail_env::route_mujoco_logs();
    run_flags(args.flags)
}
