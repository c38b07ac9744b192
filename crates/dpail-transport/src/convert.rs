//! Conversions between the gRPC messages ([`dpail_proto`]) and the transport's own values.

use dpail_proto::{LearnerState, Phase, SnapshotChunk, SubtrajectoryMessage};

use crate::{Snapshot, SnapshotChunk as Chunk, Subtrajectory};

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
            terminal_ends: s.terminal_ends.clone(),
            episode_codes: s.episode_codes.clone(),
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
            terminal_ends: m.terminal_ends,
            episode_codes: m.episode_codes,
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

/// Snapshot chunk messages for one snapshot.
pub fn snapshot_chunks(snapshot: &Snapshot, max_chunk: usize) -> Vec<SnapshotChunk> {
    crate::chunk_snapshot(snapshot, max_chunk)
        .into_iter()
        .map(Into::into)
        .collect()
}

impl From<crate::LearnerState> for LearnerState {
    fn from(s: crate::LearnerState) -> Self {
        use crate::Phase as P;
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

/// A state message as the transport layer knows it; `None` for an unknown phase.
pub fn to_state(m: &LearnerState) -> Option<crate::LearnerState> {
    use crate::Phase as P;
    let phase = match Phase::try_from(m.phase).ok()? {
        Phase::WarmStart => P::WarmStart,
        Phase::Collecting => P::Collecting,
        Phase::Updating => P::Updating,
        Phase::Finished => P::Finished,
        Phase::Unspecified => return None,
    };
    Some(crate::LearnerState {
        phase,
        version: m.version,
        iteration: m.iteration,
        iterations: m.iterations,
    })
}
