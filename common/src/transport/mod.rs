//! What travels between actors and the learner, independent of the wire: subtrajectories (with
//! the checks that keep bad input out of a training batch), their flat `f32` encoding for
//! shared-memory slices, weight snapshots cut into checksummed chunks, and the learner's state.
//!
//! Both transports carry these same values: [`shm`] (iceoryx2, one host) and gRPC
//! ([`crate::proto`], anywhere); [`link`] puts them behind one interface for actors.

pub mod link;
pub mod shm;
mod snapshot;
mod state;
mod subtrajectory;

pub use link::{ActorInfo, ActorLink, LinkError, Registration, connect};
pub use snapshot::{Snapshot, SnapshotAssembler, SnapshotChunk, SnapshotError, chunk_snapshot};
pub use state::{LearnerState, Phase};
pub use subtrajectory::{Reject, Subtrajectory};
