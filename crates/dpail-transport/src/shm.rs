//! The shared-memory transport (iceoryx2) for actors on the learner's host.
//!
//! Two publish–subscribe services per run, named `<prefix>/…` with the run's id in the prefix
//! so two runs on one host never mix:
//! - `subtrajectories`: `[f32]` slices ([`Subtrajectory::encode`]), many actors → the learner.
//!   A full learner buffer is not overwritten: the sample is not delivered and the actor retries
//!   (back-pressure), so a slow learner holds actors back instead of growing memory.
//! - `snapshot`: `[u8]` slices, the learner → every actor, history 1 so an actor that starts
//!   late still gets the newest version; older ones are overwritten.
//!
//! Registration, the learner's state and status stay on gRPC (a dead learner ends the actor's
//! state stream at once, which shared memory would not tell).

use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::{Snapshot, Subtrajectory};

type Svc = ipc_threadsafe::Service;

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    #[error("shared memory: service name {name}: {source}")]
    ServiceName {
        name: String,
        source: iceoryx2::service::service_name::ServiceNameError,
    },
    #[error("shared memory: creating the iceoryx2 node: {0}")]
    Node(#[source] iceoryx2::node::NodeCreationFailure),
    #[error("shared memory: opening or creating the {service} service: {source}")]
    Service {
        service: &'static str,
        source: iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
    },
    #[error("shared memory: creating the {service} subscriber: {source}")]
    Subscriber {
        service: &'static str,
        source: iceoryx2::port::subscriber::SubscriberCreateError,
    },
    #[error("shared memory: creating the {service} publisher: {source}")]
    Publisher {
        service: &'static str,
        source: iceoryx2::port::publisher::PublisherCreateError,
    },
    #[error("shared memory: receiving a {service} sample: {source}")]
    Receive {
        service: &'static str,
        source: iceoryx2::port::ReceiveError,
    },
    #[error("shared memory: connecting late snapshot subscribers: {0}")]
    Connections(#[source] iceoryx2::port::update_connections::ConnectionFailure),
    #[error("shared memory: loaning a {service} sample: {source}")]
    Loan {
        service: &'static str,
        source: iceoryx2::port::LoanError,
    },
    #[error("shared memory: publishing a {service} sample: {source}")]
    Send {
        service: &'static str,
        source: iceoryx2::port::SendError,
    },
    #[error("shared memory: the learner took no subtrajectory for {0:?} (gone or stalled)")]
    NotDelivered(Duration),
    #[error("shared memory: snapshot sample is malformed ({0})")]
    BadSnapshot(&'static str),
}

const SUBTRAJECTORY: &str = "subtrajectory";
const SNAPSHOT: &str = "snapshot";

/// Sizes the services are created with; the learner and its actors must agree, so both take
/// them from the run's config.
#[derive(Clone, Debug)]
pub struct ShmLimits {
    pub max_actors: usize,
    /// Subtrajectory samples buffered per actor before back-pressure applies.
    pub buffer: usize,
    /// Typical encoded subtrajectory length in floats (larger ones grow the allocation).
    pub subtrajectory_floats: usize,
    /// Typical snapshot size in bytes.
    pub snapshot_bytes: usize,
}

/// Actors one learner's shared-memory services hold: each is a publisher of subtrajectories
/// and a subscriber of snapshots, and iceoryx2 sizes its services for a fixed count when they
/// are created. A run that needs more uses gRPC (`actor.transport = "grpc"`).
pub const MAX_ACTORS: usize = 32;

impl ShmLimits {
    /// The sizes for subtrajectories of `subtrajectory_len` transitions of `transition_dim`
    /// floats (`RunConfig::shm_limits` gives a run's, so the learner and its actors agree).
    pub fn new(transition_dim: usize, subtrajectory_len: usize) -> Self {
        Self {
            max_actors: MAX_ACTORS,
            buffer: 64,
            // The header, T transitions, and at most T each of episode starts, terminal ends
            // and episode codes.
            subtrajectory_floats: 16 + subtrajectory_len * (transition_dim + 3),
            snapshot_bytes: 4 << 20,
        }
    }
}

/// The run's service names.
pub fn prefix_for_run(run_id: &str) -> String {
    format!("dpail/{run_id}")
}

fn name(prefix: &str, what: &str) -> Result<ServiceName, ShmError> {
    let n = format!("{prefix}/{what}");
    n.as_str()
        .try_into()
        .map_err(|source| ShmError::ServiceName {
            name: n.clone(),
            source,
        })
}

// Snapshot sample: version (u64 LE), CRC-32 (u32 LE), 4 bytes padding, then the bytes.
const SNAP_HEADER: usize = 16;

fn node() -> Result<Node<Svc>, ShmError> {
    // Its notice that no config file was found (defaults are what we want) is not news.
    set_log_level(LogLevel::Error);
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(ShmError::Node)?;
    // A killed process leaves its ports behind; without this they count as live readers.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

struct Services {
    node: Node<Svc>,
    subtrajectories: PortFactory<Svc, [f32], ()>,
    snapshot: PortFactory<Svc, [u8], ()>,
}

type PortFactory<S, P, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, P, H>;

impl Services {
    fn open(prefix: &str, limits: &ShmLimits) -> Result<Self, ShmError> {
        let node = node()?;
        let subtrajectories = node
            .service_builder(&name(prefix, "subtrajectories")?)
            .publish_subscribe::<[f32]>()
            .max_publishers(limits.max_actors.max(1) + 1)
            .max_subscribers(2)
            // Every actor process is a node of its own (iceoryx2's default, 20, stopped the
            // 20th actor on a host with ExceedsMaxNumberOfNodes); the learner, and a
            // benchmark's or a test's extra node, besides.
            .max_nodes(limits.max_actors.max(1) + 2)
            .subscriber_max_buffer_size(limits.buffer.max(1))
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|source| ShmError::Service {
                service: SUBTRAJECTORY,
                source,
            })?;
        let snapshot = node
            .service_builder(&name(prefix, "snapshot")?)
            .publish_subscribe::<[u8]>()
            .max_publishers(2)
            .max_subscribers(limits.max_actors.max(1) + 2)
            .max_nodes(limits.max_actors.max(1) + 2)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|source| ShmError::Service {
                service: SNAPSHOT,
                source,
            })?;
        Ok(Self {
            node,
            subtrajectories,
            snapshot,
        })
    }
}

/// The learner's end: receives subtrajectories, publishes snapshots.
pub struct ShmLearnerEnd {
    _services: Services,
    subtrajectories: Subscriber<Svc, [f32], ()>,
    snapshot: Publisher<Svc, [u8], ()>,
}

impl ShmLearnerEnd {
    pub fn open(prefix: &str, limits: &ShmLimits) -> Result<Self, ShmError> {
        let s = Services::open(prefix, limits)?;
        let subtrajectories =
            s.subtrajectories
                .subscriber_builder()
                .create()
                .map_err(|source| ShmError::Subscriber {
                    service: SUBTRAJECTORY,
                    source,
                })?;
        let snapshot = s
            .snapshot
            .publisher_builder()
            .initial_max_slice_len(limits.snapshot_bytes + SNAP_HEADER)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|source| ShmError::Publisher {
                service: SNAPSHOT,
                source,
            })?;
        Ok(Self {
            _services: s,
            subtrajectories,
            snapshot,
        })
    }

    /// The next waiting subtrajectory sample, copied out (the caller decodes and validates it).
    pub fn receive(&self) -> Result<Option<Vec<f32>>, ShmError> {
        match self
            .subtrajectories
            .receive()
            .map_err(|source| ShmError::Receive {
                service: SUBTRAJECTORY,
                source,
            })? {
            Some(sample) => Ok(Some(sample.payload().to_vec())),
            None => Ok(None),
        }
    }

    /// Hands the newest snapshot to actors that subscribed since the last publish (iceoryx2
    /// delivers history only when the publisher looks at its connections); call it often.
    pub fn serve_late_subscribers(&self) -> Result<(), ShmError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.snapshot
            .update_connections()
            .map_err(ShmError::Connections)
    }

    pub fn publish_snapshot(&self, snapshot: &Snapshot) -> Result<(), ShmError> {
        let n = SNAP_HEADER + snapshot.bytes.len();
        let sample = self
            .snapshot
            .loan_slice_uninit(n)
            .map_err(|source| ShmError::Loan {
                service: SNAPSHOT,
                source,
            })?;
        let mut bytes = Vec::with_capacity(n);
        bytes.extend_from_slice(&snapshot.version.to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(&snapshot.bytes).to_le_bytes());
        bytes.extend_from_slice(&[0; 4]);
        bytes.extend_from_slice(&snapshot.bytes);
        sample
            .write_from_slice(&bytes)
            .send()
            .map_err(|source| ShmError::Send {
                service: SNAPSHOT,
                source,
            })?;
        Ok(())
    }
}

/// An actor's end: sends subtrajectories, reads the newest snapshot.
pub struct ShmActorEnd {
    services: Services,
    subtrajectories: Publisher<Svc, [f32], ()>,
    snapshot: Subscriber<Svc, [u8], ()>,
    /// How long `send` keeps retrying a full learner buffer before giving up.
    pub send_timeout: Duration,
}

impl ShmActorEnd {
    pub fn open(prefix: &str, limits: &ShmLimits) -> Result<Self, ShmError> {
        let s = Services::open(prefix, limits)?;
        let subtrajectories = s
            .subtrajectories
            .publisher_builder()
            .initial_max_slice_len(limits.subtrajectory_floats.max(16))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|source| ShmError::Publisher {
                service: SUBTRAJECTORY,
                source,
            })?;
        let snapshot = s
            .snapshot
            .subscriber_builder()
            .history_request(1)
            .create()
            .map_err(|source| ShmError::Subscriber {
                service: SNAPSHOT,
                source,
            })?;
        Ok(Self {
            services: s,
            subtrajectories,
            snapshot,
            send_timeout: Duration::from_secs(10),
        })
    }

    /// Publishes one subtrajectory, waiting while the learner's buffer is full.
    pub fn send(&self, sub: &Subtrajectory) -> Result<(), ShmError> {
        let data = sub.encode();
        let start = Instant::now();
        let mut tries = 0u32;
        loop {
            let sample = self
                .subtrajectories
                .loan_slice_uninit(data.len())
                .map_err(|source| ShmError::Loan {
                    service: SUBTRAJECTORY,
                    source,
                })?;
            match sample.write_from_slice(&data).send() {
                Ok(n) if n > 0 => return Ok(()),
                Ok(_) | Err(iceoryx2::port::SendError::UnableToDeliver) => {}
                Err(source) => {
                    return Err(ShmError::Send {
                        service: SUBTRAJECTORY,
                        source,
                    });
                }
            }
            if start.elapsed() > self.send_timeout {
                let _ = self.services.node.try_cleanup_dead_nodes();
                return Err(ShmError::NotDelivered(self.send_timeout));
            }
            // A full buffer usually drains within microseconds: yield first, then nap.
            tries += 1;
            if tries < 64 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(if tries < 1000 { 50 } else { 1000 }));
            }
        }
    }

    /// The newest snapshot if it is newer than `have`.
    pub fn newest_snapshot(&self, have: Option<u64>) -> Result<Option<Snapshot>, ShmError> {
        let mut newest = None;
        while let Some(sample) = self
            .snapshot
            .receive()
            .map_err(|source| ShmError::Receive {
                service: SNAPSHOT,
                source,
            })?
        {
            let p = sample.payload();
            if p.len() < SNAP_HEADER {
                return Err(ShmError::BadSnapshot("shorter than its header"));
            }
            let version = u64::from_le_bytes(p[..8].try_into().unwrap());
            let crc = u32::from_le_bytes(p[8..12].try_into().unwrap());
            if have.is_some_and(|h| version <= h) {
                continue;
            }
            let bytes = &p[SNAP_HEADER..];
            if crc32fast::hash(bytes) != crc {
                return Err(ShmError::BadSnapshot("checksum mismatch"));
            }
            newest = Some(Snapshot {
                version,
                bytes: bytes.to_vec(),
            });
        }
        Ok(newest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> ShmLimits {
        ShmLimits {
            max_actors: 2,
            buffer: 4,
            subtrajectory_floats: 256,
            snapshot_bytes: 1024,
        }
    }

    fn sub(t: usize) -> Subtrajectory {
        Subtrajectory {
            actor_id: 1,
            version: 3,
            seed: 9,
            obs_dim: 2,
            act_dim: 1,
            states: (0..2 * t).map(|v| v as f32).collect(),
            actions: (0..t).map(|v| v as f32 * 0.5).collect(),
            episode_starts: vec![],
            terminal_ends: vec![],
            episode_codes: vec![],
        }
    }

    #[test]
    fn round_trip_back_pressure_and_late_snapshot() {
        let prefix = prefix_for_run(&format!("test-{}", std::process::id()));
        let learner = ShmLearnerEnd::open(&prefix, &limits()).unwrap();
        learner
            .publish_snapshot(&Snapshot {
                version: 1,
                bytes: vec![1; 100],
            })
            .unwrap();
        learner
            .publish_snapshot(&Snapshot {
                version: 2,
                bytes: vec![2; 3000],
            })
            .unwrap();

        // An actor that arrives after both snapshots gets the newest one only.
        let mut actor = ShmActorEnd::open(&prefix, &limits()).unwrap();
        learner.serve_late_subscribers().unwrap();
        let snap = actor.newest_snapshot(None).unwrap().unwrap();
        assert_eq!((snap.version, snap.bytes.len()), (2, 3000));
        assert!(actor.newest_snapshot(Some(2)).unwrap().is_none());

        // Sizes beyond the initial slice length grow the allocation.
        actor.send(&sub(10)).unwrap();
        actor.send(&sub(200)).unwrap();
        assert_eq!(
            Subtrajectory::decode(&learner.receive().unwrap().unwrap()).unwrap(),
            sub(10)
        );
        assert_eq!(
            Subtrajectory::decode(&learner.receive().unwrap().unwrap()).unwrap(),
            sub(200)
        );
        assert!(learner.receive().unwrap().is_none());

        // A learner that stops reading makes the actor wait and then fail, never overwrite.
        actor.send_timeout = Duration::from_millis(200);
        for _ in 0..4 {
            actor.send(&sub(5)).unwrap();
        }
        assert!(matches!(
            actor.send(&sub(5)),
            Err(ShmError::NotDelivered(_))
        ));
        for _ in 0..4 {
            assert!(learner.receive().unwrap().is_some());
        }
        assert!(learner.receive().unwrap().is_none());
    }
}
