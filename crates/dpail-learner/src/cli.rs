//! The learner's command line, shared by `dpail-learner` and `dpail learner`.

use std::io::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use dpail_config::RunConfig;
use dpail_transport::auth::Token;
use dpail_transport::tls::ServerTls;

#[derive(clap::Args, Debug, Clone)]
pub struct LearnerFlags {
    /// The run's TOML config.
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config field: `--set section.key=value` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Where the run is written (config, checkpoints, metrics).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Address to serve gRPC on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Allow listening on an address other than loopback.
    #[arg(long)]
    pub allow_remote: bool,
    /// Continue from the newest checkpoint in RUN_DIR/checkpoints.
    #[arg(long)]
    pub resume: bool,
    /// Continue from the newest checkpoint if RUN_DIR/checkpoints holds one, else start the
    /// run: the one command for a pod that restarts on its volume.
    #[arg(long, conflicts_with = "resume")]
    pub resume_if_present: bool,
    /// burn backend: flex (CPU), or wgpu when built with that feature.
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// A file holding the bearer token every call but health must carry (default: the
    /// DPAIL_TOKEN environment variable; neither: no token). Required with --allow-remote.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Serve TLS with this certificate chain (PEM); with --tls-key. Required with
    /// --allow-remote.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Serve Prometheus metrics (`GET /metrics`, text format) on this address (port 0: any
    /// free one, named in RUN_DIR/learner.json); default: none.
    #[arg(long)]
    pub metrics_listen: Option<SocketAddr>,
    /// Serve grpc.health.v1 alone on this address too, plaintext and without the token:
    /// Kubernetes' gRPC probes speak neither TLS nor tokens. Default: none.
    #[arg(long)]
    pub health_listen: Option<SocketAddr>,
    /// Seconds to keep serving after the run ends (final status, actors flushing).
    #[arg(long, default_value_t = 1.0)]
    pub linger_s: f64,
}

#[derive(clap::Parser, Debug)]
#[command(
    name = "dpail-learner",
    about = "DPAIL learner (Algorithm 1) with its gRPC service"
)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub flags: LearnerFlags,
}

/// Refuses a non-loopback address unless explicitly allowed, and then only with TLS and a
/// token.
pub fn check_listen(
    addr: &SocketAddr,
    allow_remote: bool,
    token: Option<&Token>,
    tls: bool,
) -> anyhow::Result<()> {
    if addr.ip().is_loopback() {
        return Ok(());
    }
    if !allow_remote {
        anyhow::bail!(
            "refusing to listen on {addr}: not a loopback address; pass --allow-remote to serve other hosts"
        );
    }
    if !tls {
        anyhow::bail!(
            "refusing to serve other hosts on {addr} in plaintext: give --tls-cert and --tls-key"
        );
    }
    if token.is_none() {
        anyhow::bail!(
            "refusing to serve other hosts on {addr} without a bearer token: give --token-file or set {}",
            dpail_transport::auth::TOKEN_ENV
        );
    }
    Ok(())
}

/// Resolves after Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}

pub fn run_flags(flags: LearnerFlags) -> anyhow::Result<()> {
    dpail_model::backend::init_cpu_threads();
    let token = Token::resolve(flags.token_file.as_deref())?;
    let tls = ServerTls::from_flags(flags.tls_cert.as_deref(), flags.tls_key.as_deref())
        .map_err(anyhow::Error::msg)?;
    check_listen(
        &flags.listen,
        flags.allow_remote,
        token.as_ref(),
        tls.is_some(),
    )?;
    let config = RunConfig::load(&flags.config, &flags.overrides)?;
    let opts = crate::LearnerOptions {
        config,
        run_dir: flags.run_dir.clone(),
        // Only whether one is there (an unreadable folder counts as there): the resume reads
        // the newest and reports a damaged one.
        resume: flags.resume
            || (flags.resume_if_present
                && !crate::checkpoint::Checkpoint::files(&flags.run_dir.join("checkpoints"))
                    .is_ok_and(|f| f.is_empty())),
        backend: flags.backend.clone(),
        linger: std::time::Duration::from_secs_f64(flags.linger_s.max(0.0)),
        token,
        tls,
        metrics_listen: flags.metrics_listen,
        health_listen: flags.health_listen,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let summary = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind(flags.listen)
            .await
            .with_context(|| format!("binding {}", flags.listen))?;
        tracing::info!(addr = %listener.local_addr()?, run_dir = %flags.run_dir.display(), "learner listening");
        crate::run(listener, opts, shutdown_signal())
            .await
            .map_err(anyhow::Error::from)
    })?;
    // An error, not println!'s panic, when the reader has gone: `dpail` ends quietly on it.
    writeln!(
        std::io::stdout().lock(),
        "{}",
        serde_json::to_string(&summary)?
    )?;
    Ok(())
}

pub fn main(args: LearnerArgs) -> anyhow::Result<()> {
    dpail_io::process::init_logging();
    dpail_env::route_mujoco_logs();
    run_flags(args.flags)
}
