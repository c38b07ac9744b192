//! What travels between actors and the learner, independent of the wire: subtrajectories (with
//! the checks that keep bad input out of a training batch), their flat `f32` encoding for
//! shared-memory slices, and weight snapshots cut into checksummed chunks.
//!
//! Both transports (iceoryx2 on one host, gRPC between hosts) carry these same values.

mod snapshot;
mod subtrajectory;

pub use snapshot::{Snapshot, SnapshotAssembler, SnapshotChunk, SnapshotError, chunk_snapshot};
pub use subtrajectory::{Reject, Subtrajectory};
