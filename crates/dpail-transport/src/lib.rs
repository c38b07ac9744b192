//! What travels between actors and the learner, independent of the wire: subtrajectories (with
//! the checks that keep bad input out of a training batch), their flat `f32` encoding for
//! shared-memory slices, weight snapshots cut into checksummed chunks, and the learner's state.
//!
//! Both transports carry these same values: [`shm`] (iceoryx2, one host) and gRPC
//! ([`dpail_proto`], anywhere); [`link`] puts them behind one interface for actors.

pub mod auth;
pub mod convert;
pub mod link;
pub mod shm;
mod snapshot;
mod state;
mod subtrajectory;
pub mod tls;

pub use link::{ActorInfo, ActorLink, LinkError, Registration, connect};
pub use snapshot::{
    MAX_SNAPSHOT_BYTES, Snapshot, SnapshotAssembler, SnapshotChunk, SnapshotError, chunk_snapshot,
};
pub use state::{LearnerState, Phase};
pub use subtrajectory::{Reject, Subtrajectory};

use serde::{Deserialize, Serialize};
use std::time::Duration;

/// HTTP/2 keepalive on every gRPC connection, both ends: a PING every interval, and a peer that
/// does not answer within the timeout is dropped. A frozen process (SIGSTOP) or a half-open
/// connection keeps its TCP socket, so without this the learner would count such an actor as
/// holding its slot for ever, and an actor would wait for a frozen learner for ever.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(5);
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);

/// How actors reach the learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransportKind {
    /// iceoryx2 shared memory: actors on the learner's host.
    Shm,
    /// gRPC: actors anywhere.
    Grpc,
}

impl TransportKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Shm => "shm",
            Self::Grpc => "grpc",
        }
    }
}
