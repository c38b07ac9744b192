//! An actor's connection to the learner, one interface over both transports: registration
//! and the learner's state always go over gRPC; subtrajectories and snapshots over gRPC or
//! shared memory as the run's config says.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::runtime::Runtime;
use tokio::sync::mpsc;
use tonic::transport::Channel;

use super::shm::{ShmActorEnd, ShmError, ShmLimits};
use super::{LearnerState, Snapshot, SnapshotAssembler, Subtrajectory};
use crate::TransportKind;
use dpail_model::{Normalizer, PolicyKind, PolicyShape};
use dpail_proto::{self as proto, watch_event::Event};

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("cannot reach the learner at {addr}: {detail}")]
    Connect { addr: String, detail: String },
    /// The learner refused this actor (e.g. another environment): retrying will not help.
    #[error("the learner refused registration: {0}")]
    Refused(String),
    #[error("lost the learner: {0}")]
    Disconnected(String),
    #[error(transparent)]
    Shm(#[from] ShmError),
}

impl LinkError {
    /// Whether reconnecting may help.
    pub fn is_retryable(&self) -> bool {
        !matches!(self, Self::Refused(_))
    }
}

/// What an actor tells the learner about itself.
#[derive(Clone, Debug)]
pub struct ActorInfo {
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub transport: TransportKind,
    pub num_envs: usize,
    /// The slot to ask for; `None`: the learner gives a free one ([`Registration::slot`]).
    pub slot: Option<u32>,
    /// Shared-memory sizes (only used with [`TransportKind::Shm`]).
    pub shm_limits: ShmLimits,
    /// The learner's bearer token, attached to every call (registration and the watch stream
    /// are gRPC on either transport).
    pub token: Option<crate::auth::Token>,
    /// TLS to the learner: the CA to trust (and the name to check); `None`: plaintext.
    pub tls: Option<crate::tls::ClientTls>,
}

/// What the learner answered.
#[derive(Clone, Debug)]
pub struct Registration {
    pub actor_id: u32,
    pub run_id: String,
    pub seed: u64,
    /// The policy the actor samples with (its weights come as snapshots).
    pub policy: PolicyShape,
    pub normalizer: Normalizer,
    pub max_subtrajectory_len: usize,
    pub shm_prefix: String,
    /// Transitions owed per snapshot version in a lockstep run (0: none, send freely).
    pub quota: u64,
    /// The slot this actor holds; its seeds derive from it.
    pub slot: u32,
}

/// One actor's link to the learner.
pub trait ActorLink: Send {
    fn registration(&self) -> &Registration;
    /// Sends one subtrajectory; blocks while the learner is behind (back-pressure).
    fn send(&mut self, sub: &Subtrajectory) -> Result<(), LinkError>;
    /// The learner's newest known state (`None` before the first one arrives).
    fn state(&mut self) -> Result<Option<LearnerState>, LinkError>;
    /// A snapshot newer than any this link returned before, if one was published.
    fn newest_snapshot(&mut self) -> Result<Option<Snapshot>, LinkError>;
    /// Subtrajectories the learner acknowledged as not taken (stale version), so far.
    fn not_taken(&self) -> u64;
    /// Waits (briefly) until what was sent has reached the learner, before the actor leaves.
    fn close(&mut self);
}

/// What the background tasks of a gRPC link learn.
#[derive(Default)]
struct Shared {
    state: Option<LearnerState>,
    snapshot: Option<Snapshot>,
    error: Option<String>,
    not_taken: u64,
}

/// Registers over gRPC and opens the configured transport.
pub fn connect(addr: &str, info: &ActorInfo) -> Result<Box<dyn ActorLink>, LinkError> {
    let link = GrpcLink::connect(addr, info)?;
    Ok(match info.transport {
        TransportKind::Grpc => Box::new(link),
        TransportKind::Shm => {
            if link.reg.shm_prefix.is_empty() {
                return Err(LinkError::Refused(
                    "the learner serves no shared memory (learner.shm = false); use actor.transport = \"grpc\"".into(),
                ));
            }
            let shm = ShmActorEnd::open(&link.reg.shm_prefix, &info.shm_limits)?;
            Box::new(ShmLink {
                grpc: link,
                shm,
                have: None,
            })
        }
    })
}

/// Both directions over gRPC: a bidirectional push stream and a watch stream, each driven by
/// a task on the link's own small runtime so the actor's rollout code stays synchronous.
pub struct GrpcLink {
    rt: Runtime,
    reg: Registration,
    tx: Option<mpsc::Sender<proto::SubtrajectoryMessage>>,
    acks: Option<tokio::task::JoinHandle<()>>,
    shared: Arc<Mutex<Shared>>,
    have: Option<u64>,
}

/// A transport error with its causes (tonic's own message is only "transport error"; the
/// cause says e.g. that the certificate is not trusted).
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        // Some errors repeat their source in their own message.
        let text = c.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        cause = c.source();
    }
    out
}

impl GrpcLink {
    pub fn connect(addr: &str, info: &ActorInfo) -> Result<Self, LinkError> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| LinkError::Connect {
                addr: addr.into(),
                detail: e.to_string(),
            })?;
        let connect_err = |e: &dyn std::fmt::Display| LinkError::Connect {
            addr: addr.into(),
            detail: e.to_string(),
        };
        // A TLS file that cannot be read will not become readable by retrying.
        let ep = crate::tls::endpoint(addr, info.tls.as_ref())
            .map_err(|e| LinkError::Refused(e.to_string()))?;
        let channel: Channel = rt
            .block_on(ep.connect_timeout(Duration::from_secs(3)).connect())
            .map_err(|e| connect_err(&error_chain(&e)))?;
        let mut client = crate::auth::learner_client(channel, info.token.as_ref())
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        // A deadline on the call itself: a learner that accepted the connection but never
        // answers (frozen) must not hold the actor here for ever.
        let mut request = tonic::Request::new(proto::RegisterRequest {
            env: info.env.clone(),
            obs_dim: info.obs_dim as u32,
            act_dim: info.act_dim as u32,
            transport: info.transport.name().into(),
            num_envs: info.num_envs as u32,
            host: hostname(),
            pid: std::process::id(),
            slot: info.slot,
        });
        request.set_timeout(CALL_TIMEOUT);
        let reply = rt
            .block_on(async {
                tokio::time::timeout(CALL_TIMEOUT, client.register(request))
                    .await
                    .unwrap_or_else(|_| {
                        Err(tonic::Status::deadline_exceeded("registration timed out"))
                    })
            })
            .map_err(|s| match s.code() {
                // A wrong token does not become right by retrying.
                tonic::Code::FailedPrecondition
                | tonic::Code::InvalidArgument
                | tonic::Code::Unauthenticated => LinkError::Refused(s.message().to_string()),
                _ => connect_err(&s.message()),
            })?
            .into_inner();
        let policy = policy_shape(&reply)?;
        let normalizer: Normalizer = serde_json::from_str(&reply.normalizer_json)
            .map_err(|e| LinkError::Refused(format!("normaliser from the learner: {e}")))?;
        check_registration(&policy, &normalizer, info)?;
        let reg = Registration {
            actor_id: reply.actor_id,
            run_id: reply.run_id,
            seed: reply.seed,
            policy,
            normalizer,
            max_subtrajectory_len: reply.max_subtrajectory_len as usize,
            shm_prefix: reply.shm_prefix,
            quota: reply.quota,
            slot: reply.slot,
        };
        let shared = Arc::new(Mutex::new(Shared::default()));
        let fail = |shared: &Arc<Mutex<Shared>>, why: String| {
            let mut s = shared.lock().unwrap();
            s.error.get_or_insert(why);
        };

        // Push stream: bounded, so a learner that reads slowly holds `send` back.
        let (tx, rx) = mpsc::channel::<proto::SubtrajectoryMessage>(4);
        let mut push_client = client.clone();
        let sh = shared.clone();
        let acks = rt.spawn(async move {
            let acks = push_client
                .push_subtrajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await;
            let mut acks = match acks {
                Ok(r) => r.into_inner(),
                Err(s) => return fail(&sh, format!("push stream: {}", s.message())),
            };
            loop {
                match acks.message().await {
                    Ok(Some(ack)) => {
                        let mut s = sh.lock().unwrap();
                        if !ack.accepted {
                            s.not_taken += 1;
                        }
                        if let Some(st) = ack.state.as_ref().and_then(crate::convert::to_state) {
                            s.state = Some(st);
                        }
                    }
                    Ok(None) => return fail(&sh, "the learner closed the push stream".into()),
                    Err(s) => {
                        return fail(
                            &sh,
                            format!("push stream ended: {:?}: {}", s.code(), s.message()),
                        );
                    }
                }
            }
        });

        // Watch stream: the learner's state, plus snapshots when they come over gRPC.
        let snapshots = info.transport == TransportKind::Grpc;
        let sh = shared.clone();
        let actor_id = reg.actor_id;
        rt.spawn(async move {
            let events = client
                .watch(proto::WatchRequest {
                    actor_id,
                    have_version: None,
                    snapshots,
                })
                .await;
            let mut events = match events {
                Ok(r) => r.into_inner(),
                Err(s) => return fail(&sh, format!("watch stream: {}", s.message())),
            };
            let mut assembler = SnapshotAssembler::default();
            loop {
                match events.message().await {
                    Ok(Some(ev)) => match ev.event {
                        Some(Event::State(st)) => {
                            if let Some(st) = crate::convert::to_state(&st) {
                                sh.lock().unwrap().state = Some(st);
                            }
                        }
                        Some(Event::Chunk(c)) => match assembler.push(c.into()) {
                            Ok(Some(snap)) => sh.lock().unwrap().snapshot = Some(snap),
                            Ok(None) => {}
                            Err(e) => tracing::warn!("snapshot chunk refused: {e}"),
                        },
                        None => {}
                    },
                    Ok(None) => return fail(&sh, "the learner closed the watch stream".into()),
                    Err(s) => {
                        return fail(
                            &sh,
                            format!("watch stream ended: {:?}: {}", s.code(), s.message()),
                        );
                    }
                }
            }
        });
        Ok(Self {
            rt,
            reg,
            tx: Some(tx),
            acks: Some(acks),
            shared,
            have: None,
        })
    }

    fn check(&self) -> Result<(), LinkError> {
        let s = self.shared.lock().unwrap();
        // A finished run closes its streams; that is the news, not an error.
        if s.state.is_some_and(|st| st.phase == super::Phase::Finished) {
            return Ok(());
        }
        match &s.error {
            Some(e) => Err(LinkError::Disconnected(e.clone())),
            None => Ok(()),
        }
    }
}

impl ActorLink for GrpcLink {
    fn registration(&self) -> &Registration {
        &self.reg
    }

    fn send(&mut self, sub: &Subtrajectory) -> Result<(), LinkError> {
        self.check()?;
        let msg = proto::SubtrajectoryMessage::from(sub);
        let tx = self
            .tx
            .clone()
            .ok_or_else(|| LinkError::Disconnected("link closed".into()))?;
        self.rt
            .block_on(tx.send(msg))
            .map_err(|_| LinkError::Disconnected("push stream closed".into()))?;
        Ok(())
    }

    fn state(&mut self) -> Result<Option<LearnerState>, LinkError> {
        self.check()?;
        Ok(self.shared.lock().unwrap().state)
    }

    fn newest_snapshot(&mut self) -> Result<Option<Snapshot>, LinkError> {
        self.check()?;
        let snap = self.shared.lock().unwrap().snapshot.take();
        Ok(match snap {
            Some(s) if self.have.is_none_or(|h| s.version > h) => {
                self.have = Some(s.version);
                Some(s)
            }
            _ => None,
        })
    }

    fn not_taken(&self) -> u64 {
        self.shared.lock().unwrap().not_taken
    }

    fn close(&mut self) {
        // Ending the push stream lets the learner answer the rest; the ack task ends with it.
        self.tx = None;
        if let Some(acks) = self.acks.take() {
            let _ = self
                .rt
                .block_on(async { tokio::time::timeout(Duration::from_secs(3), acks).await });
        }
    }
}

/// Subtrajectories and snapshots over shared memory; registration and state over gRPC.
pub struct ShmLink {
    grpc: GrpcLink,
    shm: ShmActorEnd,
    have: Option<u64>,
}

impl ActorLink for ShmLink {
    fn registration(&self) -> &Registration {
        &self.grpc.reg
    }

    fn send(&mut self, sub: &Subtrajectory) -> Result<(), LinkError> {
        self.grpc.check()?;
        Ok(self.shm.send(sub)?)
    }

    fn state(&mut self) -> Result<Option<LearnerState>, LinkError> {
        self.grpc.state()
    }

    fn newest_snapshot(&mut self) -> Result<Option<Snapshot>, LinkError> {
        self.grpc.check()?;
        let snap = self.shm.newest_snapshot(self.have)?;
        if let Some(s) = &snap {
            self.have = Some(s.version);
        }
        Ok(snap)
    }

    fn not_taken(&self) -> u64 {
        0
    }

    fn close(&mut self) {
        // iceoryx2 drops samples still queued when their publisher goes: give the learner's
        // pump (which polls every few ms) time to drain them.
        std::thread::sleep(Duration::from_millis(300));
        self.grpc.close();
    }
}

/// The deadline of a one-shot call to the learner (registration).
const CALL_TIMEOUT: Duration = Duration::from_secs(10);

/// The policy a registration reply describes: the diffusion model of `model_json`, or the
/// Gaussian MLP of `gaussian_json` when `policy_kind` says "gaussian".
fn policy_shape(reply: &proto::RegisterReply) -> Result<PolicyShape, LinkError> {
    let refused = |what: &str, e: serde_json::Error| {
        LinkError::Refused(format!("{what} from the learner: {e}"))
    };
    match PolicyKind::parse(&reply.policy_kind).or(reply
        .policy_kind
        .is_empty()
        .then_some(PolicyKind::Diffusion))
    {
        Some(PolicyKind::Diffusion) => Ok(PolicyShape::Diffusion(
            serde_json::from_str(&reply.model_json).map_err(|e| refused("model config", e))?,
        )),
        Some(PolicyKind::Gaussian) => Ok(PolicyShape::Gaussian(
            serde_json::from_str(&reply.gaussian_json)
                .map_err(|e| refused("Gaussian policy shape", e))?,
        )),
        None => Err(LinkError::Refused(format!(
            "the learner's policy kind {:?} is not one this actor samples (diffusion, gaussian)",
            reply.policy_kind
        ))),
    }
}

/// A learner's policy shape and normaliser are checked before the actor builds a policy from
/// them: a shape the network cannot be built with would otherwise panic inside the model, and
/// one for another environment would fail at the first window.
fn check_registration(
    policy: &PolicyShape,
    normalizer: &Normalizer,
    info: &ActorInfo,
) -> Result<(), LinkError> {
    policy
        .validate()
        .map_err(|e| LinkError::Refused(format!("policy shape from the learner: {e}")))?;
    let (obs, act) = policy.dims();
    if (obs, act) != (info.obs_dim, info.act_dim) {
        return Err(LinkError::Refused(format!(
            "the learner's policy is for obs {obs} / action {act}, this actor's env {} has obs {} / action {}",
            info.env, info.obs_dim, info.act_dim
        )));
    }
    normalizer
        .check(obs + act)
        .map_err(|e| LinkError::Refused(format!("from the learner: {e}")))
}

pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use dpail_model::ModelConfig;

    #[test]
    fn a_registration_the_actor_cannot_build_a_policy_from_is_refused() {
        let info = ActorInfo {
            env: "maze2d-medium-v1".into(),
            obs_dim: 4,
            act_dim: 2,
            transport: TransportKind::Grpc,
            num_envs: 1,
            slot: None,
            shm_limits: ShmLimits::new(6, 32),
            token: None,
            tls: None,
        };
        let model = ModelConfig::default();
        let diffusion = |m: &ModelConfig| PolicyShape::Diffusion(m.clone());
        let norm = Normalizer::identity(6);
        assert!(check_registration(&diffusion(&model), &norm, &info).is_ok());
        let refused = |p: &PolicyShape, n: &Normalizer| match check_registration(p, n, &info) {
            Err(LinkError::Refused(why)) => why,
            other => panic!("not refused: {other:?}"),
        };
        // A U-Net of 3 levels cannot take a horizon of 6 (it would panic inside the model).
        let odd = ModelConfig {
            horizon: 6,
            ..model.clone()
        };
        assert!(refused(&diffusion(&odd), &norm).contains("horizon"));
        let other_env = ModelConfig {
            obs_dim: 29,
            act_dim: 8,
            ..model.clone()
        };
        assert!(
            refused(&diffusion(&other_env), &Normalizer::identity(37)).contains("maze2d-medium-v1")
        );
        let model = diffusion(&model);
        assert!(refused(&model, &Normalizer::identity(5)).contains("normaliser"));
        let unusable = Normalizer {
            mins: vec![0.0; 6],
            maxs: vec![f32::NAN; 6],
        };
        assert!(refused(&model, &unusable).contains("range of dimension 0"));
        // A Gaussian policy is checked alike: its shape, then its dimensions.
        let gaussian = dpail_model::GaussianConfig {
            obs_dim: 4,
            act_dim: 2,
            ..Default::default()
        };
        assert!(check_registration(&PolicyShape::Gaussian(gaussian.clone()), &norm, &info).is_ok());
        let empty = dpail_model::GaussianConfig {
            layers: 0,
            ..gaussian.clone()
        };
        assert!(refused(&PolicyShape::Gaussian(empty), &norm).contains("layers"));
        let wide = dpail_model::GaussianConfig {
            act_dim: 3,
            ..gaussian
        };
        assert!(
            refused(&PolicyShape::Gaussian(wide), &Normalizer::identity(7)).contains("action 3")
        );
    }

    #[test]
    fn a_reply_names_its_policy_kind_or_is_a_diffusion_one() {
        let model = ModelConfig {
            obs_dim: 4,
            act_dim: 2,
            ..ModelConfig::default()
        };
        let gaussian = dpail_model::GaussianConfig {
            obs_dim: 4,
            act_dim: 2,
            ..Default::default()
        };
        let reply = proto::RegisterReply {
            model_json: serde_json::to_string(&model).unwrap(),
            gaussian_json: serde_json::to_string(&gaussian).unwrap(),
            ..Default::default()
        };
        // A learner that predates policy kinds sends none: its policy is the diffusion model.
        assert_eq!(policy_shape(&reply).unwrap(), PolicyShape::Diffusion(model));
        let g = proto::RegisterReply {
            policy_kind: "gaussian".into(),
            ..reply.clone()
        };
        assert_eq!(policy_shape(&g).unwrap(), PolicyShape::Gaussian(gaussian));
        for (kind, gaussian_json, says) in [
            ("flow", "{}", "policy kind"),
            ("gaussian", "{\"hidden\": -1}", "Gaussian policy shape"),
        ] {
            let bad = proto::RegisterReply {
                policy_kind: kind.into(),
                gaussian_json: gaussian_json.into(),
                ..reply.clone()
            };
            match policy_shape(&bad) {
                Err(LinkError::Refused(why)) => assert!(why.contains(says), "{why}"),
                other => panic!("not refused: {other:?}"),
            }
        }
    }
}
