//! The DPAIL learner: Algorithm 1 ([`train`]) behind a gRPC service ([`service`]) with
//! health and reflection, plus the shared-memory ingest for actors on this host.
//!
//! [`run`] takes a bound listener and a shutdown future, so tests bind `127.0.0.1:0` and stop
//! it when they like; the `dpail-learner` binary (and `dpail learner`) is a thin front-end.

pub mod bc;
pub mod checkpoint;
pub mod cli;
pub mod gaussian_bc;
pub mod hub;
pub mod method;
pub mod metrics;
pub mod service;
pub mod train;
pub mod windows;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use burn::prelude::Device;
use dpail_algo::{Trainer, WindowTag};
use dpail_config::RunConfig;
use dpail_data::Dataset;
use dpail_data::demos::generate_maze_demos;
use dpail_model::{DiffusionPolicy, GaussianPolicy, Normalizer};
use dpail_proto::{self as proto, learner_server::LearnerServer};
use dpail_transport::auth::RequireToken;
use dpail_transport::shm::{ShmLearnerEnd, ShmLimits, prefix_for_run};
use dpail_transport::{LearnerState, Phase, Reject, Subtrajectory};
use rand::SeedableRng;
use tokio::net::TcpListener;
use tonic::service::interceptor::InterceptedService;

pub use checkpoint::Checkpoint;
pub use hub::{Hub, RunFacts};
pub use train::Summary;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Config(#[from] dpail_config::ConfigError),
    #[error(transparent)]
    Dataset(#[from] dpail_data::DatasetError),
    #[error(transparent)]
    Env(#[from] dpail_env::EnvError),
    #[error("generating demonstrations: {0}")]
    Demos(#[from] dpail_data::demos::maze::DemoError),
    #[error("no expert episode is as long as the horizon {horizon}")]
    EpisodesTooShort { horizon: usize },
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    #[error(transparent)]
    Policy(#[from] dpail_model::CheckpointError),
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// A file of the run folder could not be made or written.
    #[error("{}: {source}", path.display())]
    RunFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("resume: {0}")]
    Resume(String),
    #[error("resume: {0}")]
    Restore(#[from] dpail_algo::RestoreError),
    #[error("resume: {0}")]
    AsafRestore(#[from] dpail_algo::asaf::AsafRestoreError),
    #[error("resume: {0}")]
    GailRestore(#[from] dpail_algo::gail::GailRestoreError),
    #[error(transparent)]
    Backend(#[from] dpail_model::backend::BackendError),
    #[error(transparent)]
    Shm(#[from] dpail_transport::shm::ShmError),
    #[error("gRPC server: {0}")]
    Server(#[from] tonic::transport::Error),
    #[error(transparent)]
    Tls(#[from] dpail_transport::tls::TlsError),
    #[error("the training thread panicked")]
    Panicked,
    /// The config names a method this entry point does not train.
    #[error("{0}")]
    Method(String),
}

/// What the learner is told to do.
#[derive(Clone, Debug)]
pub struct LearnerOptions {
    pub config: RunConfig,
    pub run_dir: PathBuf,
    /// Continue from the newest checkpoint in `run_dir/checkpoints`.
    pub resume: bool,
    /// burn backend name (`flex`, or `wgpu` with that feature).
    pub backend: String,
    /// Keep serving (status, late subtrajectories counted as surplus) this long after the
    /// run ends, so actors can flush and tools can read the final state.
    pub linger: Duration,
    /// Every call but health needs `authorization: Bearer <token>` when set.
    pub token: Option<dpail_transport::auth::Token>,
    /// Serve TLS with this certificate and key; `None`: plaintext.
    pub tls: Option<dpail_transport::tls::ServerTls>,
    /// Serve Prometheus metrics (`GET /metrics`) here; `None`: no metrics port.
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Serve grpc.health.v1 alone here as well, plaintext and open (for probes that speak
    /// neither TLS nor tokens); `None`: health only on the main port.
    pub health_listen: Option<std::net::SocketAddr>,
}

/// The expert data: the configured file, or demonstrations generated into the run folder
/// (kept there, so a resumed run reads the same ones).
pub(crate) fn expert_dataset(cfg: &RunConfig, run_dir: &Path) -> Result<Dataset, LearnerError> {
    let spec = dpail_env::spec_of(cfg.env())?;
    if !cfg.learner.dataset.is_empty() {
        return Ok(Dataset::read_for_env(
            Path::new(&cfg.learner.dataset),
            &spec,
        )?);
    }
    let path = run_dir.join("expert.safetensors");
    if path.is_file() {
        return Ok(Dataset::read_for_env(&path, &spec)?);
    }
    tracing::info!(
        env = cfg.env(),
        episodes = cfg.demos.episodes,
        "generating demonstrations"
    );
    let ds = generate_maze_demos(&cfg.demos, |_, _| {})?;
    ds.write(&path)?;
    Ok(ds)
}

pub(crate) fn new_run_id(seed: u64) -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!(
        "{:x}{:05x}s{seed}",
        t.as_secs(),
        std::process::id() & 0xfffff
    )
}

/// Keeps metrics lines only up to `iteration` (a crash may have left lines of iterations the
/// checkpoint does not hold).
fn truncate_metrics(run_dir: &Path, iteration: u64) -> Result<(), LearnerError> {
    truncate_metrics_by(run_dir, "iteration", iteration)
}

/// Keeps the lines of RUN/metrics.jsonl whose `key` is at most `upto`.
pub(crate) fn truncate_metrics_by(
    run_dir: &Path,
    key: &str,
    upto: u64,
) -> Result<(), LearnerError> {
    dpail_io::truncate_json_lines(&run_dir.join("metrics.jsonl"), key, upto)?;
    Ok(())
}

/// What a fresh run starts from: θ = θ_old at initialisation, the expert windows and the
/// batch stream. Shared by DPAIL ([`prepare`]) and the Diffusion-BC baseline ([`bc`]).
pub struct Setup {
    pub policy: DiffusionPolicy,
    pub normalizer: Normalizer,
    pub trainer: Trainer,
    pub expert: windows::WindowBank,
    pub batch_rng: rand_chacha::ChaCha8Rng,
}

/// Validates the config, makes the run folder, reads (or generates) the expert data, and
/// seeds the device that initialises the policy.
pub(crate) fn open_run(
    cfg: &RunConfig,
    run_dir: &Path,
    backend: &str,
) -> Result<(burn::prelude::Device, Dataset), LearnerError> {
    cfg.validate()?;
    std::fs::create_dir_all(run_dir).map_err(|source| LearnerError::RunFile {
        path: run_dir.to_path_buf(),
        source,
    })?;
    let device = dpail_model::backend::device(backend)?;
    let dataset = expert_dataset(cfg, run_dir)?;
    device.seed(cfg.learner.seed);
    Ok((device, dataset))
}

/// The normaliser every policy kind reads and writes: fitted once to the expert's transitions
/// [state, action].
/// `rows` are the dataset's transition rows.
pub(crate) fn fitted_normalizer(cfg: &RunConfig, rows: &[f32]) -> Normalizer {
    let (o, a) = (cfg.model.obs_dim, cfg.model.act_dim);
    Normalizer::fit(rows, o + a, o, false)
}

/// Validates the config, makes the run folder, reads (or generates) the expert data and
/// initialises the model from the seeds.
pub fn setup(cfg: &RunConfig, run_dir: &Path, backend: &str) -> Result<Setup, LearnerError> {
    let (device, dataset) = open_run(cfg, run_dir, backend)?;
    let (o, a) = (cfg.model.obs_dim, cfg.model.act_dim);
    let policy = if cfg.learner.init_policy.is_empty() {
        DiffusionPolicy::new(
            cfg.model.clone(),
            fitted_normalizer(cfg, &dataset.transition_rows()),
            &device,
        )
    } else {
        let path = Path::new(&cfg.learner.init_policy);
        let (policy, _) = dpail_model::load_policy(path, Some(&cfg.model), &device)?;
        tracing::info!(path = %path.display(), "θ and θ_old start from this policy");
        policy
    };
    let normalizer = policy.normalizer.clone();
    let mut dcfg = cfg.dpail.clone();
    dcfg.seed = cfg
        .learner
        .seed
        .wrapping_mul(0x9E37_79B9)
        .wrapping_add(dcfg.seed);
    let trainer = Trainer::new(&policy, dcfg, &device);
    let mut expert = windows::WindowBank::new(cfg.model.horizon, o, a);
    for e in &dataset.episodes {
        expert.add_piece(
            &e.observations,
            &e.actions,
            WindowTag::default(),
            &normalizer,
        );
    }
    if expert.num_windows() == 0 {
        return Err(LearnerError::EpisodesTooShort {
            horizon: cfg.model.horizon,
        });
    }
    let batch_rng = batch_rng_of(cfg);
    Ok(Setup {
        policy,
        normalizer,
        trainer,
        expert,
        batch_rng,
    })
}

/// Checks that a checkpoint was written for the policy the config given now trains: the
/// same kind (diffusion or Gaussian) and the same shape ([model] or [gaussian]).
pub(crate) fn check_resumable(
    path: &Path,
    ck: &Checkpoint,
    cfg: &RunConfig,
) -> Result<(), LearnerError> {
    let saved = RunConfig::from_toml(&ck.config, &[], &path.display().to_string())?;
    let (was, is) = (saved.learner.method, cfg.learner.method);
    let refuse = |why: String| Err(LearnerError::Resume(format!("{}: {why}", path.display())));
    // The two Gaussian methods keep different states (BC: no θ_old), so they must match; a
    // diffusion checkpoint (DPAIL's, or a `dpail bc` Diffusion-BC start's) resumes as either.
    if was.is_gaussian() != is.is_gaussian() || (is.is_gaussian() && was != is) {
        return refuse(format!(
            "written by learner.method = \"{}\", not resumable as \"{}\"",
            was.name(),
            is.name()
        ));
    }
    if is.is_gaussian() {
        if saved.gaussian_shape() != cfg.gaussian_shape() {
            return refuse("written with another [gaussian] than the config given now".into());
        }
    } else if saved.model != cfg.model {
        return refuse("was written with another [model] than the config given now".into());
    }
    Ok(())
}

/// The learner's batch-sampling stream at the start of a run.
pub(crate) fn batch_rng_of(cfg: &RunConfig) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(cfg.learner.seed ^ 0x00ba_7c11)
}

/// Puts a checkpoint's θ, θ_old, Adam and both random streams back into a diffusion trainer,
/// after checking it was written with the [model] given now (Diffusion-BC resumes this way).
pub(crate) fn restore(
    path: &Path,
    ck: &Checkpoint,
    cfg: &RunConfig,
    trainer: &mut Trainer,
    batch_rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<(), LearnerError> {
    check_resumable(path, ck, cfg)?;
    trainer.restore(&ck.trainer)?;
    *batch_rng = ck.batch_rng.rng();
    Ok(())
}

/// The learner trains the online methods (DPAIL, ASAF); the behaviour-cloning baselines
/// learn from the demonstrations alone and are trained by `dpail bc` (their rollouts are
/// evaluation's, not the actors').
pub fn check_method(cfg: &RunConfig) -> Result<(), LearnerError> {
    let m = cfg.learner.method;
    if m.is_online() {
        return Ok(());
    }
    Err(LearnerError::Method(format!(
        "learner.method = \"{}\" is trained offline by `dpail bc`; `dpail train` and the \
         learner service train \"dpail\", \"asaf\", \"gail\", \"drail\" and \"diffail\"",
        m.name()
    )))
}

/// A Gaussian-policy method's fresh start (ASAF's, GAIL's): the policy (from
/// `learner.init_policy` when set, else initialised from the seed) and the expert windows of
/// the method's window length.
fn gaussian_setup(
    cfg: &RunConfig,
    run_dir: &Path,
    backend: &str,
    window: usize,
) -> Result<(GaussianPolicy, windows::WindowBank, Device), LearnerError> {
    let (device, dataset) = open_run(cfg, run_dir, backend)?;
    let (o, a) = (cfg.model.obs_dim, cfg.model.act_dim);
    let policy = if cfg.learner.init_policy.is_empty() {
        GaussianPolicy::new(
            cfg.gaussian_shape(),
            fitted_normalizer(cfg, &dataset.transition_rows()),
            &device,
        )
    } else {
        let path = Path::new(&cfg.learner.init_policy);
        let (policy, _) = dpail_model::load_gaussian_policy(path, &device)?;
        if policy.config != cfg.gaussian_shape() {
            return Err(LearnerError::Resume(format!(
                "{}: its Gaussian policy is not of the config's [gaussian] shape",
                path.display()
            )));
        }
        tracing::info!(path = %path.display(), "θ and θ_old start from this policy");
        policy
    };
    if cfg.actor.temperature != 1.0 {
        // ASAF's structured discriminator and PPO's ratio compare the likelihoods of the
        // policy that generated the windows; samples at another temperature come from another
        // policy.
        tracing::warn!(
            temperature = cfg.actor.temperature,
            method = cfg.learner.method.name(),
            "the actors sample at a temperature other than 1: θ_old's likelihood is not the generator's"
        );
    }
    let mut expert = windows::WindowBank::new(window, o, a);
    for e in &dataset.episodes {
        expert.add_piece(
            &e.observations,
            &e.actions,
            WindowTag::default(),
            &policy.normalizer,
        );
    }
    if expert.num_windows() == 0 {
        return Err(LearnerError::EpisodesTooShort { horizon: window });
    }
    Ok((policy, expert, device))
}

/// Builds the training state: a fresh run, or the newest checkpoint's.
pub fn prepare(opts: &LearnerOptions) -> Result<(train::Training, RunFacts), LearnerError> {
    let cfg = &opts.config;
    check_method(cfg)?;
    let (mut method, expert, mut batch_rng): (Box<dyn method::Method>, _, _) =
        match cfg.learner.method {
            dpail_config::Method::Asaf => {
                let (policy, expert, device) =
                    gaussian_setup(cfg, &opts.run_dir, &opts.backend, cfg.asaf.window)?;
                let trainer = dpail_algo::asaf::AsafTrainer::new(
                    &policy,
                    cfg.asaf.clone(),
                    cfg.bc.clone(),
                    &device,
                );
                let m = method::AsafMethod::new(trainer, policy, cfg.bc.batch_size);
                (Box::new(m), expert, batch_rng_of(cfg))
            }
            m if m.is_gail_like() => {
                let (policy, expert, device) =
                    gaussian_setup(cfg, &opts.run_dir, &opts.backend, cfg.gail.window)?;
                let trainer = dpail_algo::gail::GailTrainer::with_discriminator(
                    &policy,
                    cfg.gail.clone(),
                    cfg.discriminator()
                        .expect("a GAIL-like method has a discriminator"),
                    cfg.learner.seed,
                    cfg.bc.clone(),
                    &device,
                );
                let m = method::GailMethod::new(trainer, policy, cfg.bc.batch_size);
                (Box::new(m), expert, batch_rng_of(cfg))
            }
            _ => {
                let Setup {
                    policy,
                    trainer,
                    expert,
                    batch_rng,
                    ..
                } = setup(cfg, &opts.run_dir, &opts.backend)?;
                let m = method::DpailMethod {
                    trainer,
                    policy,
                    learner: cfg.learner.clone(),
                };
                (Box::new(m), expert, batch_rng)
            }
        };
    let (o, a) = (cfg.model.obs_dim, cfg.model.act_dim);
    let (mut iteration, mut version, mut elapsed, mut run_id) =
        (0, 0, 0.0, new_run_id(cfg.learner.seed));
    let mut transitions_total = 0;
    let dir = opts.run_dir.join("checkpoints");
    let newest = if opts.resume {
        Checkpoint::newest(&dir)?
    } else {
        None
    };
    let warm_start_steps = match newest {
        Some((path, ck)) => {
            check_resumable(&path, &ck, cfg)?;
            method.restore(&ck.trainer)?;
            batch_rng = ck.batch_rng.rng();
            (iteration, version, elapsed, run_id) =
                (ck.iteration, ck.version, ck.elapsed_s, ck.run_id);
            transitions_total = ck.transitions_total;
            truncate_metrics(&opts.run_dir, iteration)?;
            tracing::info!(path = %path.display(), iteration, version, "resuming");
            0
        }
        None if !opts.resume => {
            // A fresh run: metrics lines left in the folder by an earlier one are not its own.
            truncate_metrics(&opts.run_dir, 0)?;
            cfg.learner.warm_start_steps
        }
        None if cfg.learner.warm_start_steps == 0 => {
            return Err(checkpoint::CheckpointError::None(dir.display().to_string()).into());
        }
        None => {
            // Stopped during the warm start, before iteration 0 was saved: nothing to
            // resume, so the warm start runs again (deterministic: the same steps and result).
            tracing::info!("no checkpoint yet: the warm start starts over");
            cfg.learner.warm_start_steps
        }
    };
    let shape = method.policy_shape();
    let facts = RunFacts {
        shm_prefix: if cfg.learner.shm {
            prefix_for_run(&run_id)
        } else {
            String::new()
        },
        run_id,
        env: cfg.env().to_string(),
        obs_dim: o,
        act_dim: a,
        seed: cfg.learner.seed,
        model_json: serde_json::to_string(&cfg.model).expect("serialises"),
        method: cfg.learner.method.name().to_string(),
        policy_kind: shape.kind().name().to_string(),
        gaussian_json: match &shape {
            dpail_model::PolicyShape::Gaussian(g) => serde_json::to_string(g).expect("serialises"),
            dpail_model::PolicyShape::Diffusion(_) => String::new(),
        },
        normalizer_json: serde_json::to_string(method.normalizer()).expect("serialises"),
        max_subtrajectory_len: cfg.learner.max_subtrajectory_len,
        transitions_per_iteration: cfg.learner.transitions_per_iteration,
        updates_per_iteration: cfg.learner.updates_per_iteration,
        max_version_lag: cfg.learner.max_version_lag,
        lockstep_actors: cfg.learner.lockstep(),
        latent_codes: shape.latent_codes(),
    };
    let state = LearnerState {
        phase: if warm_start_steps > 0 {
            Phase::WarmStart
        } else {
            Phase::Updating
        },
        version,
        iteration,
        iterations: cfg.learner.iterations,
    };
    let hub = Hub::new(facts.clone(), state, transitions_total);
    Ok((
        train::Training {
            hub,
            method,
            expert,
            config: cfg.clone(),
            run_dir: opts.run_dir.clone(),
            iteration,
            version,
            batch_rng,
            elapsed_before_s: elapsed,
            warm_start_steps,
        },
        facts,
    ))
}

/// Moves subtrajectories from shared memory into the hub and snapshots the other way, until
/// the hub stops. iceoryx2 ports are polled: a 1 ms nap when idle costs nothing measurable.
fn shm_pump(hub: Arc<Hub>, end: ShmLearnerEnd, done: Arc<std::sync::atomic::AtomicBool>) {
    let snaps = hub.subscribe_snapshots();
    let mut published: Option<u64> = None;
    let mut idle = 0u32;
    while !done.load(std::sync::atomic::Ordering::SeqCst) {
        let mut got = false;
        let newest = snaps.borrow().clone();
        if let Some(s) = newest
            && published != Some(s.version)
        {
            published = Some(s.version);
            if let Err(e) = end.publish_snapshot(&s) {
                tracing::error!("publishing snapshot to shared memory: {e}");
            }
        }
        if let Err(e) = end.serve_late_subscribers() {
            tracing::warn!("{e}");
        }
        loop {
            match end.receive() {
                Ok(Some(data)) => {
                    got = true;
                    match Subtrajectory::decode(&data) {
                        Ok(sub) => {
                            if let Err(r) = hub.offer(sub)
                                && r != Reject::StaleVersion
                            {
                                tracing::warn!(
                                    reason = r.name(),
                                    "shared-memory subtrajectory dropped"
                                );
                            }
                        }
                        Err(r) => {
                            hub.count_reject(r);
                            tracing::warn!(
                                reason = r.name(),
                                "undecodable shared-memory sample dropped"
                            );
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::error!("shared-memory receive: {e}");
                    break;
                }
            }
        }
        idle = if got { 0 } else { idle.saturating_add(1) };
        // Short naps while data flows, longer ones once actors have gone quiet (updates).
        if idle > 0 {
            std::thread::sleep(Duration::from_micros(if idle > 2000 { 2000 } else { 50 }));
        }
    }
}

/// The grpc.health.v1 service name that is SERVING for as long as the learner serves, ended
/// run included: what a liveness probe asks, while readiness asks for "" or the learner
/// service, which serve only while the run takes data.
pub const LIVENESS_SERVICE: &str = "liveness";

/// The accepted connections of `listener` with TCP_NODELAY set: tonic applies its own
/// `tcp_nodelay` default only to listeners it binds, and without it every short exchange (a
/// refusal, a status call, a snapshot chunk's acknowledgement) waits on Nagle's algorithm and
/// the peer's delayed ACK, tens of milliseconds each.
fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// Serves a hub until `stop` resolves: the learner service, grpc.health.v1 (NOT_SERVING until
/// the first snapshot and again once the run ends; [`LIVENESS_SERVICE`] SERVING throughout),
/// reflection v1 and v1alpha, and, with `shm`, the shared-memory ingest. With
/// `health_listener`, health alone is served there too, plaintext and without the token.
#[allow(clippy::too_many_arguments)]
pub async fn serve(
    listener: TcpListener,
    health_listener: Option<TcpListener>,
    hub: Arc<Hub>,
    shm: Option<ShmLimits>,
    chunk_bytes: usize,
    auth: RequireToken,
    tls: Option<&dpail_transport::tls::ServerTls>,
    stop: impl Future<Output = ()> + Send + 'static,
) -> Result<(), LearnerError> {
    // Read before anything starts, so a bad file fails the learner at once.
    let tls = tls.map(|t| t.config()).transpose()?;
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status(
            proto::LEARNER_SERVICE,
            tonic_health::ServingStatus::NotServing,
        )
        .await;
    health
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    health
        .set_service_status(LIVENESS_SERVICE, tonic_health::ServingStatus::Serving)
        .await;
    {
        // SERVING once a snapshot exists, NOT_SERVING again when the run ends or stops.
        let hub = hub.clone();
        let mut snaps = hub.subscribe_snapshots();
        let mut states = hub.subscribe_state();
        tokio::spawn(async move {
            loop {
                let serving = snaps.borrow_and_update().is_some()
                    && states.borrow_and_update().phase != Phase::Finished
                    && !hub.stopping();
                let st = if serving {
                    tonic_health::ServingStatus::Serving
                } else {
                    tonic_health::ServingStatus::NotServing
                };
                health.set_service_status(proto::LEARNER_SERVICE, st).await;
                health.set_service_status("", st).await;
                tokio::select! {
                    r = snaps.changed() => if r.is_err() { return },
                    r = states.changed() => if r.is_err() { return },
                }
            }
        });
    }

    let facts = hub.facts.clone();
    let pump_done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let pump = match shm {
        Some(limits) => {
            let end = ShmLearnerEnd::open(&facts.shm_prefix, &limits)?;
            let (h, d) = (hub.clone(), pump_done.clone());
            Some(std::thread::spawn(move || shm_pump(h, end, d)))
        }
        None => None,
    };
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("descriptor set is valid");
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .expect("descriptor set is valid");
    // The decoder limit: the longest allowed subtrajectory plus room for the framing.
    let d = facts.obs_dim + facts.act_dim;
    let max_msg = 64 * 1024 + facts.max_subtrajectory_len * (d + 1) * 5;
    let learner = LearnerServer::new(service::LearnerService {
        hub: hub.clone(),
        chunk_bytes,
    })
    .max_decoding_message_size(max_msg)
    .max_encoding_message_size(chunk_bytes + 64 * 1024);
    // The token guards everything but health, which probes read without a secret.
    let learner = InterceptedService::new(learner, auth.clone());
    let reflection_v1 = InterceptedService::new(reflection_v1, auth.clone());
    let reflection_v1alpha = InterceptedService::new(reflection_v1alpha, auth);

    // The probe port ends with the main one (aborted once it returns).
    let probe_port = health_listener.map(|l| {
        let service = health_service.clone();
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming(incoming(l)),
        )
    });
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(dpail_transport::KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(dpail_transport::KEEPALIVE_TIMEOUT));
    if let Some(t) = tls {
        builder = builder.tls_config(t)?;
    }
    let served = builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(learner)
        .serve_with_incoming_shutdown(incoming(listener), stop)
        .await;
    if let Some(p) = probe_port {
        p.abort();
    }
    pump_done.store(true, std::sync::atomic::Ordering::SeqCst);
    if let Some(p) = pump {
        let _ = p.join();
    }
    Ok(served?)
}

/// Runs the learner until the configured iterations are done or `shutdown` resolves.
pub async fn run(
    listener: TcpListener,
    opts: LearnerOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<Summary, LearnerError> {
    let o2 = opts.clone();
    let (training, facts) = tokio::task::spawn_blocking(move || prepare(&o2))
        .await
        .map_err(|_| LearnerError::Panicked)??;
    let hub = training.hub.clone();
    let auth = RequireToken::counting_into(opts.token.clone(), hub.unauthenticated_counter());
    // The metrics port, bound before learner.json names it (port 0: any free one).
    let metrics = match opts.metrics_listen {
        Some(addr) => {
            let l = TcpListener::bind(addr).await?;
            let bound = l.local_addr()?;
            let task = tokio::spawn(metrics::serve(l, metrics::registry(hub.clone())));
            tracing::info!(addr = %bound, "metrics served at /metrics");
            Some((bound, task))
        }
        None => None,
    };
    let health_listener = match opts.health_listen {
        Some(addr) => Some(TcpListener::bind(addr).await?),
        None => None,
    };
    let health_listen = health_listener
        .as_ref()
        .and_then(|l| l.local_addr().ok())
        .map(|a| a.to_string());
    let record = serde_json::json!({
        "run_id": facts.run_id,
        // The process to signal (a supervisor's or an operator's), beside the address.
        "pid": std::process::id(),
        "env": facts.env,
        "seed": facts.seed,
        "resumed": opts.resume,
        "listen": listener.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        "metrics_listen": metrics.as_ref().map(|(a, _)| a.to_string()),
        "health_listen": health_listen,
        "shm_prefix": facts.shm_prefix,
        "backend": opts.backend,
        "dpail_version": env!("CARGO_PKG_VERSION"),
    });
    write_run_file(&opts.run_dir.join("learner.json"), &record)?;

    let (done_tx, done_rx) = tokio::sync::oneshot::channel();
    let trainer_thread = std::thread::Builder::new()
        .name("dpail-train".into())
        .spawn(move || {
            dpail_model::backend::init_cpu_threads();
            let r = training.run();
            let _ = done_tx.send(());
            r
        })?;
    let stop_hub = hub.clone();
    let linger = opts.linger;
    let stop = async move {
        tokio::pin!(shutdown);
        let completed = tokio::select! {
            _ = &mut shutdown => {
                tracing::info!("shutting down");
                stop_hub.request_stop();
                false
            }
            _ = done_rx => true,
        };
        stop_hub.finish();
        // Let watchers see the final state (and actors flush) before connections close: the
        // whole linger after the run's end unless told to stop, a second at most when told to
        // stop (a pod being replaced must not outlive its grace period).
        if completed {
            tokio::select! {
                _ = tokio::time::sleep(linger) => {}
                _ = &mut shutdown => tracing::info!("shutting down"),
            }
        } else {
            tokio::time::sleep(linger.min(Duration::from_secs(1))).await;
        }
    };
    let shm = opts.config.learner.shm.then(|| opts.config.shm_limits());
    let served = serve(
        listener,
        health_listener,
        hub.clone(),
        shm,
        opts.config.learner.snapshot_chunk_bytes,
        auth,
        opts.tls.as_ref(),
        stop,
    )
    .await;
    if let Some((_, task)) = metrics {
        task.abort();
    }
    // A server that could not start (or failed) leaves no actor to feed the trainer: stop it
    // (it checkpoints as on a shutdown) rather than leave its thread running.
    if served.is_err() {
        hub.request_stop();
        hub.finish();
    }
    let result = tokio::task::spawn_blocking(move || trainer_thread.join())
        .await
        .map_err(|_| LearnerError::Panicked)?
        .map_err(|_| LearnerError::Panicked)?;
    served?;
    let summary = result?;
    write_run_file(&opts.run_dir.join("summary.json"), &summary)?;
    Ok(summary)
}

/// Writes `value` as pretty JSON to `path`, atomically; an error names the file.
fn write_run_file(path: &Path, value: &impl serde::Serialize) -> Result<(), LearnerError> {
    let json = serde_json::to_string_pretty(value).expect("serialises");
    dpail_io::atomic_write(path, json.as_bytes()).map_err(|source| LearnerError::RunFile {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The names of this process's threads.
    fn threads() -> Vec<String> {
        std::fs::read_dir("/proc/self/task")
            .unwrap()
            .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
            .map(|name| name.trim().to_string())
            .collect()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_server_that_cannot_start_stops_the_trainer() {
        let dir = tempfile::tempdir().unwrap();
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../configs/maze2d-medium.toml"
        );
        let overrides: Vec<String> = [
            "model.dim=8",
            "model.dim_mults=[1,2]",
            "model.horizon=8",
            "model.steps=10",
            "learner.warm_start_steps=0",
            "learner.iterations=5",
            "demos.episodes=3",
            "actor.execute=8",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let opts = LearnerOptions {
            config: RunConfig::load(Path::new(path), &overrides).unwrap(),
            run_dir: dir.path().join("run"),
            resume: false,
            backend: "flex".into(),
            linger: Duration::ZERO,
            token: None,
            // The certificate is read when the server starts, after the trainer has.
            tls: Some(dpail_transport::tls::ServerTls {
                cert: dir.path().join("missing-cert.pem"),
                key: dir.path().join("missing-key.pem"),
            }),
            metrics_listen: None,
            health_listen: None,
        };
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let ran = tokio::time::timeout(
            Duration::from_secs(120),
            run(listener, opts, std::future::pending()),
        )
        .await
        .expect("run returns");
        let err = ran.expect_err("a server without its certificate cannot start");
        assert!(err.to_string().contains("missing-cert.pem"), "{err}");
        let names = threads();
        assert!(
            !names.iter().any(|n| n == "dpail-train"),
            "the trainer thread was left running: {names:?}"
        );
    }
}
