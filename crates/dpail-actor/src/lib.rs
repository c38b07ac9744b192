//! The DPAIL actor (Algorithm 2): takes the newest snapshot θ_old, steps a vector of
//! environments, samples one batch of windows for every environment that needs a plan (a
//! Gaussian policy's, for ASAF, plans one action),
//! executes the first `execute` actions of each, and streams the executed subtrajectories to
//! the learner. Reconnects with backoff when the learner goes away.

pub mod cli;
pub mod metrics;

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dpail_config::RunConfig;
use dpail_env::VecEnv;
use dpail_model::Policy;
use dpail_transport::link::ActorInfo;
use dpail_transport::shm::ShmLimits;
use dpail_transport::{ActorLink, LinkError, Phase, Subtrajectory, connect};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Env(#[from] dpail_env::EnvError),
    #[error("snapshot {version}: {source}")]
    BadSnapshot {
        version: u64,
        source: dpail_model::WeightsError,
    },
    /// The snapshot's weights are finite but so large that the sampled windows overflow: the
    /// actor stops rather than step an environment with NaN (its supervisor decides what next).
    #[error("snapshot {version} plans actions that are not finite")]
    NonFiniteActions { version: u64 },
    #[error(transparent)]
    Backend(#[from] dpail_model::backend::BackendError),
    /// The metrics port could not be opened.
    #[error("metrics port {addr}: {source}")]
    MetricsPort {
        addr: std::net::SocketAddr,
        source: std::io::Error,
    },
}

#[derive(Clone, Debug)]
pub struct ActorOptions {
    pub config: RunConfig,
    /// The learner's gRPC address (host:port).
    pub learner: String,
    /// The slot to ask for (its seeds derive from the run's seed and the slot); `None`: the
    /// learner gives a free one, which this actor then asks for again when it reconnects.
    pub slot: Option<u32>,
    pub backend: String,
    /// Shared-memory sizes; must match the learner's ([`ShmLimits::for_run`]).
    pub shm_limits: ShmLimits,
    /// The learner's bearer token, if it has one.
    pub token: Option<dpail_transport::auth::Token>,
    /// TLS to the learner; `None`: plaintext.
    pub tls: Option<dpail_transport::tls::ClientTls>,
    /// A learner that stops before its run's last iteration may come back (a pod restarted
    /// on its volume resumes): wait for it, reconnecting with backoff, instead of leaving.
    pub follow_resumes: bool,
    /// Serve Prometheus metrics (`GET /metrics`) here; `None`: no metrics port.
    pub metrics_listen: Option<std::net::SocketAddr>,
}

/// What an actor did before it left.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ActorSummary {
    /// Environment steps taken, over all environments.
    pub env_steps: u64,
    /// Windows sampled from the snapshot (one per environment whose plan ran out).
    pub windows_sampled: u64,
    pub transitions_sent: u64,
    pub subtrajectories_sent: u64,
    pub snapshots: u64,
    pub connections: u64,
    pub last_version: Option<u64>,
    /// The learner said the run is over (rather than this actor being stopped).
    pub finished: bool,
    /// Where the time went: sampling windows, stepping environments, sending (transfer
    /// including back-pressure), waiting for the learner (updates, snapshots).
    pub sample_s: f64,
    pub env_s: f64,
    pub send_s: f64,
    pub wait_s: f64,
}

/// splitmix64: independent seeds from (run seed, slot, version).
pub fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0x632B_E59B_D9B3_E7A5);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn nap(stop: &AtomicBool, d: Duration) {
    let end = Instant::now() + d;
    while !stop.load(Ordering::SeqCst) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(10).min(d));
    }
}

/// Runs until the learner finishes the run or `stop` is set.
pub fn run(opts: &ActorOptions, stop: Arc<AtomicBool>) -> Result<ActorSummary, ActorError> {
    dpail_model::backend::init_cpu_threads();
    let cfg = &opts.config;
    let spec = dpail_env::spec_of(cfg.env())?;
    let mut info = ActorInfo {
        env: spec.name.clone(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        transport: cfg.actor.transport,
        num_envs: cfg.actor.num_envs,
        slot: opts.slot,
        shm_limits: opts.shm_limits.clone(),
        token: opts.token.clone(),
        tls: opts.tls.clone(),
    };
    let initial = Duration::from_secs_f64(cfg.actor.backoff_initial_s.max(0.01));
    let longest = Duration::from_secs_f64(cfg.actor.backoff_max_s.max(0.01));
    let mut backoff = initial;
    let mut summary = ActorSummary::default();
    let view = opts.metrics_listen.map(|_| metrics::View::default());
    if let (Some(addr), Some(v)) = (opts.metrics_listen, &view) {
        let bound = metrics::start(addr, v.clone())
            .map_err(|source| ActorError::MetricsPort { addr, source })?;
        tracing::info!(addr = %bound, "metrics served at /metrics");
    }
    while !stop.load(Ordering::SeqCst) {
        let mut link = match connect(&opts.learner, &info) {
            Ok(l) => l,
            Err(e) if !e.is_retryable() => return Err(e.into()),
            Err(e) => {
                tracing::warn!("{e}; retrying in {:.1} s", backoff.as_secs_f64());
                nap(&stop, backoff);
                backoff = (backoff * 2).min(longest);
                continue;
            }
        };
        backoff = initial;
        summary.connections += 1;
        // A slot the learner gave is asked for again on reconnecting, so the seeds stay.
        let slot = link.registration().slot;
        info.slot = Some(slot);
        tracing::info!(
            actor = link.registration().actor_id,
            slot,
            transport = cfg.actor.transport.name(),
            "connected to the learner"
        );
        metrics::publish(view.as_ref(), &summary);
        let r = rollouts(opts, link.as_mut(), &stop, &mut summary, view.as_ref());
        metrics::publish(view.as_ref(), &summary);
        match r {
            Ok(()) => {
                link.close();
                return Ok(summary);
            }
            Err(ActorError::Link(e)) if e.is_retryable() => {
                tracing::warn!("{e}; reconnecting");
                nap(&stop, backoff);
            }
            Err(e) => return Err(e),
        }
    }
    Ok(summary)
}

/// Per environment: the queued actions of its current plan and the transitions not yet sent.
struct EnvTrack {
    plan: VecDeque<Vec<f64>>,
    states: Vec<f32>,
    actions: Vec<f32>,
    episode_starts: Vec<u32>,
    terminal_ends: Vec<u32>,
    /// Each piece's episode code (for a policy with latent codes).
    episode_codes: Vec<u32>,
    new_episode: bool,
}

impl EnvTrack {
    fn clear(&mut self) {
        self.plan.clear();
        self.states.clear();
        self.actions.clear();
        self.episode_starts.clear();
        self.terminal_ends.clear();
        self.episode_codes.clear();
        self.new_episode = false;
    }
}

fn rollouts(
    opts: &ActorOptions,
    link: &mut dyn ActorLink,
    stop: &AtomicBool,
    summary: &mut ActorSummary,
    view: Option<&metrics::View>,
) -> Result<(), ActorError> {
    let mut published = Instant::now();
    let cfg = &opts.config.actor;
    let reg = link.registration().clone();
    let device = dpail_model::backend::device(&opts.backend)?;
    let mut policy = Policy::new(&reg.policy, reg.normalizer.clone(), &device);
    policy.set_sampler(cfg.sampler());
    let (o, a) = reg.policy.dims();
    let h = policy.horizon();
    let execute = cfg.execute.min(h);
    let sub_len = cfg.subtrajectory_len.min(reg.max_subtrajectory_len).max(1);
    let env_seed = mix(reg.seed, reg.slot as u64 + 1);
    let mut venv = VecEnv::new(opts.config.env(), None, cfg.num_envs)?;
    let mut obs = venv.reset(env_seed);
    let mut tracks: Vec<EnvTrack> = (0..cfg.num_envs)
        .map(|_| EnvTrack {
            plan: VecDeque::new(),
            states: Vec::new(),
            actions: Vec::new(),
            episode_starts: Vec::new(),
            terminal_ends: Vec::new(),
            episode_codes: Vec::new(),
            new_episode: false,
        })
        .collect();
    let mut version: Option<u64> = None;
    // Transitions sent for `version`; in a lockstep run the actor stops at its quota, so the
    // environments' states at every snapshot depend on the seed alone.
    let mut sent_this_version = 0u64;
    let owed = |sent: u64| reg.quota == 0 || sent < reg.quota;
    let mut rng = ChaCha8Rng::seed_from_u64(env_seed);
    // A latent-conditioned policy's code z for each environment's episode, drawn from the
    // uniform prior when the episode starts (appendix F's q(z)) and kept for all its windows,
    // from a stream of its own so that the plans' noise does not depend on it.
    let k = policy.latent_codes();
    let mut code_rng = ChaCha8Rng::seed_from_u64(mix(env_seed, 0xc0de));
    let mut draw_code = move || {
        if k > 0 {
            code_rng.random_range(0..k)
        } else {
            0
        }
    };
    let mut codes: Vec<usize> = (0..cfg.num_envs).map(|_| draw_code()).collect();
    loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        if let Some(snap) = link.newest_snapshot()? {
            policy
                .load_weights(&snap.bytes)
                .map_err(|source| ActorError::BadSnapshot {
                    version: snap.version,
                    source,
                })?;
            version = Some(snap.version);
            summary.snapshots += 1;
            summary.last_version = version;
            // Data and plans of the previous snapshot are not this version's.
            rng = ChaCha8Rng::seed_from_u64(mix(env_seed, snap.version));
            tracks.iter_mut().for_each(EnvTrack::clear);
            sent_this_version = 0;
            tracing::debug!(version = snap.version, "snapshot loaded");
        }
        let state = match link.state()? {
            Some(s) => s,
            None => {
                nap(stop, Duration::from_millis(5));
                continue;
            }
        };
        if state.phase == Phase::Finished {
            if opts.follow_resumes && state.iteration < state.iterations {
                return Err(LinkError::Disconnected(format!(
                    "the learner stopped at iteration {} of {}",
                    state.iteration, state.iterations
                ))
                .into());
            }
            summary.finished = true;
            return Ok(());
        }
        if state.phase != Phase::Collecting
            || version != Some(state.version)
            || !owed(sent_this_version)
        {
            let t = Instant::now();
            nap(stop, Duration::from_millis(5));
            summary.wait_s += t.elapsed().as_secs_f64();
            continue;
        }
        let v = state.version;

        // One planning batch for every environment whose plan ran out.
        let need: Vec<usize> = (0..tracks.len())
            .filter(|&i| tracks[i].plan.is_empty())
            .collect();
        if !need.is_empty() {
            let t = Instant::now();
            let plans = policy.plan(
                &obs,
                &need,
                Some(&codes),
                execute,
                cfg.temperature,
                &mut rng,
            );
            if plans.iter().flatten().flatten().any(|x| !x.is_finite()) {
                return Err(ActorError::NonFiniteActions {
                    version: version.unwrap_or_default(),
                });
            }
            summary.sample_s += t.elapsed().as_secs_f64();
            summary.windows_sampled += need.len() as u64;
            for (&i, plan) in need.iter().zip(plans) {
                tracks[i].plan = plan;
            }
        }
        let actions: Vec<Vec<f64>> = tracks
            .iter_mut()
            .map(|t| t.plan.pop_front().expect("planned above"))
            .collect();
        for (i, t) in tracks.iter_mut().enumerate() {
            let starts_piece = t.actions.is_empty();
            if t.new_episode && !starts_piece {
                t.episode_starts.push((t.actions.len() / a) as u32);
            }
            // The code the learner reads this piece's actions under (InfoGAIL's policy and
            // critic take it as an input).
            if k > 0 && (starts_piece || t.new_episode) {
                t.episode_codes.push(codes[i] as u32);
            }
            t.new_episode = false;
            t.states.extend(obs[i].iter().map(|&x| x as f32));
            t.actions.extend(actions[i].iter().map(|&x| x as f32));
        }
        let t = Instant::now();
        let step = venv.step(&actions)?;
        summary.env_s += t.elapsed().as_secs_f64();
        summary.env_steps += actions.len() as u64;
        if view.is_some() && published.elapsed() > Duration::from_millis(100) {
            metrics::publish(view, summary);
            published = Instant::now();
        }
        obs = step.obs;
        for (i, t) in tracks.iter_mut().enumerate() {
            if step.steps[i].done() {
                t.new_episode = true;
                t.plan.clear();
                codes[i] = draw_code();
            }
            if step.steps[i].terminated {
                t.terminal_ends.push((t.actions.len() / a) as u32);
            }
            if owed(sent_this_version) && t.actions.len() / a >= sub_len {
                let sub = Subtrajectory {
                    actor_id: reg.actor_id,
                    version: v,
                    seed: env_seed,
                    obs_dim: o,
                    act_dim: a,
                    states: std::mem::take(&mut t.states),
                    actions: std::mem::take(&mut t.actions),
                    episode_starts: std::mem::take(&mut t.episode_starts),
                    terminal_ends: std::mem::take(&mut t.terminal_ends),
                    episode_codes: std::mem::take(&mut t.episode_codes),
                };
                let t = Instant::now();
                link.send(&sub)?;
                summary.send_s += t.elapsed().as_secs_f64();
                summary.transitions_sent += sub.len() as u64;
                sent_this_version += sub.len() as u64;
                summary.subtrajectories_sent += 1;
            }
        }
    }
}
