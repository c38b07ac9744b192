//! The gRPC protocol (`proto/dpail/v1/learner.proto`, compiled by protox at build time) and
//! conversions between its messages and the transport values.

#![allow(clippy::all, missing_docs)]

tonic::include_proto!("dpail.v1");

/// The encoded descriptor set of the .proto files, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/dpail_descriptor.bin"));

/// The service's full name, as health checks and reflection name it.
pub const LEARNER_SERVICE: &str = "dpail.v1.Learner";

use crate::transport::{Snapshot, SnapshotChunk as Chunk, Subtrajectory};

impl From<&Subtrajectory> for SubtrajectoryMessage {
    fn from(s: &Subtrajectory) -> Self {
        Self {
            actor_id: s.actor_id,
            version: s.version,
            seed: s.seed,
            obs_dim: s.obs_dim as u32,
            act_dim: s.act_dim as u32,
            states: s.states.clone(),
            actions: s.actions.clone(),
            episode_starts: s.episode_starts.clone(),
        }
    }
}

impl From<SubtrajectoryMessage> for Subtrajectory {
    fn from(m: SubtrajectoryMessage) -> Self {
        Self {
            actor_id: m.actor_id,
            version: m.version,
            seed: m.seed,
            obs_dim: m.obs_dim as usize,
            act_dim: m.act_dim as usize,
            states: m.states,
            actions: m.actions,
            episode_starts: m.episode_starts,
        }
    }
}

impl From<Chunk> for SnapshotChunk {
    fn from(c: Chunk) -> Self {
        Self {
            version: c.version,
            index: c.index,
            total: c.total,
            total_len: c.total_len,
            crc32: c.crc32,
            data: c.data,
        }
    }
}

impl From<SnapshotChunk> for Chunk {
    fn from(c: SnapshotChunk) -> Self {
        Self {
            version: c.version,
            index: c.index,
            total: c.total,
            total_len: c.total_len,
            crc32: c.crc32,
            data: c.data,
        }
    }
}

impl From<&crate::model::StepStats> for StepStats {
    fn from(s: &crate::model::StepStats) -> Self {
        Self {
            loss: s.loss,
            l_expert: s.l_expert,
            l_generated: s.l_generated,
            gap_expert: s.gap_expert,
            gap_generated: s.gap_generated,
            grad_norm: s.grad_norm,
        }
    }
}

/// Snapshot chunk messages for one snapshot.
pub fn snapshot_chunks(snapshot: &Snapshot, max_chunk: usize) -> Vec<SnapshotChunk> {
    crate::transport::chunk_snapshot(snapshot, max_chunk)
        .into_iter()
        .map(Into::into)
        .collect()
}

impl From<crate::transport::LearnerState> for LearnerState {
    fn from(s: crate::transport::LearnerState) -> Self {
        use crate::transport::Phase as P;
        let phase = match s.phase {
            P::WarmStart => Phase::WarmStart,
            P::Collecting => Phase::Collecting,
            P::Updating => Phase::Updating,
            P::Finished => Phase::Finished,
        };
        Self {
            phase: phase as i32,
            version: s.version,
            iteration: s.iteration,
            iterations: s.iterations,
        }
    }
}

impl LearnerState {
    /// The state as the transport layer knows it; `None` for an unknown phase.
    pub fn to_state(&self) -> Option<crate::transport::LearnerState> {
        use crate::transport::Phase as P;
        let phase = match Phase::try_from(self.phase).ok()? {
            Phase::WarmStart => P::WarmStart,
            Phase::Collecting => P::Collecting,
            Phase::Updating => P::Updating,
            Phase::Finished => P::Finished,
            Phase::Unspecified => return None,
        };
        Some(crate::transport::LearnerState {
            phase,
            version: self.version,
            iteration: self.iteration,
            iterations: self.iterations,
        })
    }
}
