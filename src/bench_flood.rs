//! `dpail bench flood`: hostile subtrajectories sent to a running learner, as fast as it takes
//! them, over gRPC or shared memory: NaN, wrong sizes, unknown versions and actors, too long,
//! bad episode boundaries, empty, stale versions (when the learner is far enough on for one to
//! exist), and (gRPC) past the message limit. Every message is one the
//! learner must refuse and count by reason (`dpail status` shows the counts) while its honest
//! actors go on; the command prints what it sent, by kind, and what the learner answered.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::Context;
use dpail_config::{RunConfig, TransportKind};
use dpail_proto::{self as proto, learner_client::LearnerClient};
use dpail_transport::Subtrajectory;
use dpail_transport::link::ActorInfo;

#[derive(clap::Args, Debug)]
pub struct FloodArgs {
    /// The learner's gRPC address (host:port), plaintext and without a token.
    #[arg(long)]
    addr: String,
    /// The run's config (its environment sizes and shared-memory limits).
    #[arg(long)]
    config: std::path::PathBuf,
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// grpc or shm.
    #[arg(long, default_value = "grpc")]
    transport: String,
    /// Hostile messages to send (the kinds in turn).
    #[arg(long, default_value_t = 10_000)]
    messages: u64,
    /// Messages past the gRPC message limit, sent before the others (gRPC only).
    #[arg(long, default_value_t = 10)]
    oversized: u64,
    /// Transitions in each message that has a length of its own.
    #[arg(long, default_value_t = 16)]
    len: usize,
    /// gRPC streams in flight at once.
    #[arg(long, default_value_t = 8)]
    concurrency: usize,
    /// Instead of hostile messages: this many synthetic actors, each registered on its own
    /// link, sending valid subtrajectories of the learner's current version as fast as their
    /// link takes them, for `--seconds`.
    #[arg(long, default_value_t = 0)]
    synthetic: usize,
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
}

/// The kinds of hostile message, each named as the learner's refusal reason for it.
const KINDS: [&str; 8] = [
    "stale_version",
    "non_finite",
    "wrong_dimensions",
    "unknown_version",
    "unknown_actor",
    "too_long",
    "bad_boundaries",
    "empty",
];

/// The message of `kind` from actor `id`, on an `o` × `a` environment, `max` transitions per
/// message at most.
fn hostile(kind: &str, id: u32, o: usize, a: usize, len: usize, max: usize) -> Subtrajectory {
    let t = if kind == "too_long" { max + 1 } else { len };
    let mut s = Subtrajectory {
        actor_id: id,
        version: 0,
        seed: 0,
        obs_dim: o,
        act_dim: a,
        states: (0..t * o).map(|i| (i % 5) as f32 * 0.1).collect(),
        actions: vec![0.1; t * a],
        episode_starts: vec![],
        terminal_ends: vec![],
        episode_codes: vec![],
    };
    match kind {
        "non_finite" => s.actions[t * a / 2] = f32::NAN,
        "wrong_dimensions" => {
            s.obs_dim = o + 1;
            s.states.resize(t * (o + 1), 0.0);
        }
        "unknown_version" => s.version = 1 << 40,
        // Version 0 is stale once the learner is past `max_version_lag` (checked by `run`).
        "stale_version" => s.version = 0,
        "unknown_actor" => s.actor_id = id.wrapping_add(1_000_000),
        "bad_boundaries" => s.episode_starts = vec![t as u32],
        "empty" => {
            s.states.clear();
            s.actions.clear();
        }
        _ => {}
    }
    s
}

pub fn run(a: FloodArgs) -> anyhow::Result<()> {
    let cfg = RunConfig::load(&a.config, &a.overrides)?;
    if a.synthetic > 0 {
        return synthetic(&a, &cfg);
    }
    let (o, d) = (cfg.model.obs_dim, cfg.model.act_dim);
    // A stale version exists only once the learner's version is past the allowed lag; before
    // that, version 0 would be a valid message, so the kind is left out.
    let version = learner_version(&a.addr)?;
    let kinds: Vec<&str> = KINDS
        .iter()
        .copied()
        .filter(|k| *k != "stale_version" || version > cfg.learner.max_version_lag)
        .collect();
    let kind_of = |i: u64| kinds[(i % kinds.len() as u64) as usize];
    let mut sent: BTreeMap<&str, u64> = BTreeMap::new();
    let mut answered: BTreeMap<String, u64> = BTreeMap::new();
    let start = Instant::now();
    let transport = transport_kind(&a.transport)?;
    match transport {
        TransportKind::Shm => {
            // A real actor link registers and opens the learner's shared memory; what it
            // publishes there has no answer, so the learner's counts are the record.
            let mut link = dpail_transport::connect(&a.addr, &actor_info(&cfg, transport))?;
            let reg = link.registration().clone();
            let max = reg.max_subtrajectory_len as usize;
            for i in 0..a.messages {
                let kind = kind_of(i);
                let s = hostile(kind, reg.actor_id, o, d, a.len, max);
                link.send(&s)
                    .with_context(|| format!("sending message {i} ({kind})"))?;
                *sent.entry(kind).or_default() += 1;
            }
            link.close();
        }
        TransportKind::Grpc => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let channel =
                    tonic::transport::Endpoint::from_shared(format!("http://{}", a.addr))?
                        .connect()
                        .await
                        .with_context(|| format!("connecting to {}", a.addr))?;
                let mut client = LearnerClient::new(channel)
                    .max_encoding_message_size(usize::MAX)
                    .max_decoding_message_size(usize::MAX);
                let reg = client
                    .register(proto::RegisterRequest {
                        env: cfg.env().into(),
                        obs_dim: o as u32,
                        act_dim: d as u32,
                        transport: "grpc".into(),
                        host: "flood".into(),
                        pid: std::process::id(),
                        ..Default::default()
                    })
                    .await?
                    .into_inner();
                let max = reg.max_subtrajectory_len as usize;
                let mut tasks = tokio::task::JoinSet::new();
                let total = a.messages + a.oversized;
                for i in 0..total {
                    let (kind, msg) = if i < a.oversized {
                        // Past the learner's message limit (64 KB plus about 5 bytes per float
                        // of the longest subtrajectory): 8 times that length.
                        (
                            "oversized",
                            hostile("", reg.actor_id, o, d, 8 * max + 1024, max),
                        )
                    } else {
                        let k = kind_of(i - a.oversized);
                        (k, hostile(k, reg.actor_id, o, d, a.len, max))
                    };
                    *sent.entry(kind).or_default() += 1;
                    let mut c = client.clone();
                    tasks.spawn(async move { push_one(&mut c, (&msg).into()).await });
                    while tasks.len() >= a.concurrency.max(1) {
                        let why = tasks.join_next().await.expect("a task")?;
                        *answered.entry(why).or_default() += 1;
                    }
                }
                while let Some(r) = tasks.join_next().await {
                    *answered.entry(r?).or_default() += 1;
                }
                anyhow::Ok(())
            })?;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let n: u64 = sent.values().sum();
    outln!(
        "{}",
        serde_json::json!({
            "bench": "flood",
            "transport": a.transport,
            "learner_version": version,
            "sent": sent,
            "answered": answered,
            "messages": n,
            "secs": secs,
            "value": n as f64 / secs,
            "unit": "messages/s",
        })
    )?;
    Ok(())
}

fn transport_kind(name: &str) -> anyhow::Result<TransportKind> {
    match name {
        "grpc" => Ok(TransportKind::Grpc),
        "shm" => Ok(TransportKind::Shm),
        other => anyhow::bail!("unknown transport '{other}' (grpc, shm)"),
    }
}

/// What a link registers with: the run's environment and sizes, any free slot.
fn actor_info(cfg: &RunConfig, transport: TransportKind) -> ActorInfo {
    ActorInfo {
        env: cfg.env().into(),
        obs_dim: cfg.model.obs_dim,
        act_dim: cfg.model.act_dim,
        transport,
        num_envs: 1,
        slot: None,
        shm_limits: cfg.shm_limits(),
        token: None,
        tls: None,
    }
}

/// `--synthetic N`: N actors on real links, each sending valid messages of the learner's
/// current version as fast as its link takes them (a gRPC link blocks under HTTP/2 flow
/// control, a shared-memory one when its buffer is full), so a learner that cannot keep up
/// shows where the excess goes: counted as surplus or stale in `dpail status`, not held.
fn synthetic(a: &FloodArgs, cfg: &RunConfig) -> anyhow::Result<()> {
    let transport = transport_kind(&a.transport)?;
    let info = actor_info(cfg, transport);
    let (o, d) = (cfg.model.obs_dim, cfg.model.act_dim);
    let until = Instant::now() + std::time::Duration::from_secs_f64(a.seconds);
    let start = Instant::now();
    let sent: Vec<(u32, u64)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..a.synthetic)
            .map(|k| {
                let info = &info;
                scope.spawn(move || -> anyhow::Result<(u32, u64)> {
                    let mut link = dpail_transport::connect(&a.addr, info)
                        .with_context(|| format!("synthetic actor {k}: registering"))?;
                    let reg = link.registration().clone();
                    let max = reg.max_subtrajectory_len;
                    let mut transitions = 0u64;
                    while Instant::now() < until {
                        let Some(state) = link.state()? else {
                            std::thread::sleep(std::time::Duration::from_millis(10));
                            continue;
                        };
                        if state.phase == dpail_transport::Phase::Finished {
                            break;
                        }
                        let mut s = hostile("", reg.actor_id, o, d, a.len.min(max), max);
                        s.version = state.version;
                        link.send(&s)
                            .with_context(|| format!("synthetic actor {k}: sending"))?;
                        transitions += s.len() as u64;
                    }
                    link.close();
                    Ok((reg.actor_id, transitions))
                })
            })
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().expect("a synthetic actor panicked"))
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    let secs = start.elapsed().as_secs_f64();
    let total: u64 = sent.iter().map(|(_, n)| n).sum();
    let by_actor: BTreeMap<String, u64> = sent.iter().map(|(id, n)| (id.to_string(), *n)).collect();
    outln!(
        "{}",
        serde_json::json!({
            "bench": "flood-synthetic",
            "transport": a.transport,
            "actors": a.synthetic,
            "transitions_sent": by_actor,
            "transitions": total,
            "secs": secs,
            "value": total as f64 / secs,
            "unit": "transitions/s",
        })
    )?;
    Ok(())
}

/// The learner's snapshot version now (from its status).
fn learner_version(addr: &str) -> anyhow::Result<u64> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut client = LearnerClient::connect(format!("http://{addr}"))
            .await
            .with_context(|| format!("connecting to {addr}"))?;
        let status = client.status(proto::StatusRequest {}).await?.into_inner();
        anyhow::Ok(status.state.map_or(0, |s| s.version))
    })
}

/// Pushes one message on a fresh stream (a refusal ends the stream); the learner's answer:
/// "accepted", the refusal's reason (the word of the status message naming one), or the code.
async fn push_one(
    client: &mut LearnerClient<tonic::transport::Channel>,
    msg: proto::SubtrajectoryMessage,
) -> String {
    let stream = tokio_stream::iter([msg]);
    let status = match client.push_subtrajectories(stream).await {
        Ok(r) => {
            let mut acks = r.into_inner();
            loop {
                match acks.message().await {
                    Ok(Some(ack)) if ack.accepted => return "accepted".into(),
                    Ok(Some(ack)) if !ack.reject_reason.is_empty() => return ack.reject_reason,
                    Ok(Some(_)) => continue,
                    Ok(None) => return "closed".into(),
                    Err(s) => break s,
                }
            }
        }
        Err(s) => s,
    };
    const REASONS: [&str; 10] = [
        "wrong_dimensions",
        "malformed",
        "non_finite",
        "empty",
        "too_long",
        "bad_boundaries",
        "stale_version",
        "unknown_version",
        "oversized",
        "unknown_actor",
    ];
    REASONS
        .iter()
        .find(|r| status.message().contains(*r))
        .map(|r| r.to_string())
        .unwrap_or_else(|| format!("{:?}", status.code()))
}
