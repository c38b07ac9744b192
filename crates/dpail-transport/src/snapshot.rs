//! Weight snapshots (θ_old, versioned) cut into chunks small enough for any message limit,
//! each carrying the whole snapshot's CRC-32 so the receiver can tell a complete, intact copy.

use std::collections::BTreeMap;

/// A published θ_old: its version and the weights bytes (burnpack, as
/// [`dpail_model::checkpoint::weights_to_bytes`] writes them).
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    pub version: u64,
    pub bytes: Vec<u8>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SnapshotChunk {
    pub version: u64,
    pub index: u32,
    pub total: u32,
    /// Length and CRC-32 of the whole snapshot.
    pub total_len: u64,
    pub crc32: u32,
    pub data: Vec<u8>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SnapshotError {
    #[error("chunk {index} of {total} is out of range")]
    BadIndex { index: u32, total: u32 },
    #[error("chunk of version {got} while assembling version {expected}")]
    MixedVersions { expected: u64, got: u64 },
    #[error("chunks disagree on the snapshot's size or checksum")]
    Inconsistent,
    #[error("assembled snapshot fails its checksum (corrupt chunk)")]
    Checksum,
    #[error("assembled snapshot is {got} bytes, the chunks announced {expected}")]
    WrongLength { expected: u64, got: u64 },
}

/// Cuts a snapshot into chunks of at most `max_chunk` bytes (at least one chunk, even when
/// empty).
pub fn chunk_snapshot(snapshot: &Snapshot, max_chunk: usize) -> Vec<SnapshotChunk> {
    let max_chunk = max_chunk.max(1);
    let crc32 = crc32fast::hash(&snapshot.bytes);
    let pieces: Vec<&[u8]> = if snapshot.bytes.is_empty() {
        vec![&[]]
    } else {
        snapshot.bytes.chunks(max_chunk).collect()
    };
    let total = pieces.len() as u32;
    pieces
        .into_iter()
        .enumerate()
        .map(|(i, p)| SnapshotChunk {
            version: snapshot.version,
            index: i as u32,
            total,
            total_len: snapshot.bytes.len() as u64,
            crc32,
            data: p.to_vec(),
        })
        .collect()
}

/// Collects the chunks of one version in any order; a chunk of a newer version restarts it,
/// one of an older version is refused.
#[derive(Default)]
pub struct SnapshotAssembler {
    current: Option<(u64, u32, u64, u32)>,
    parts: BTreeMap<u32, Vec<u8>>,
}

impl SnapshotAssembler {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a chunk; returns the snapshot once every chunk of its version is in and checks out.
    pub fn push(&mut self, chunk: SnapshotChunk) -> Result<Option<Snapshot>, SnapshotError> {
        if chunk.total == 0 || chunk.index >= chunk.total {
            return Err(SnapshotError::BadIndex {
                index: chunk.index,
                total: chunk.total,
            });
        }
        let key = (chunk.version, chunk.total, chunk.total_len, chunk.crc32);
        match self.current {
            Some((v, ..)) if chunk.version < v => {
                return Err(SnapshotError::MixedVersions {
                    expected: v,
                    got: chunk.version,
                });
            }
            Some(k) if chunk.version == k.0 && k != key => return Err(SnapshotError::Inconsistent),
            Some(k) if k == key => {}
            _ => {
                self.current = Some(key);
                self.parts.clear();
            }
        }
        self.parts.insert(chunk.index, chunk.data);
        if self.parts.len() < chunk.total as usize {
            return Ok(None);
        }
        let bytes: Vec<u8> = std::mem::take(&mut self.parts)
            .into_values()
            .flatten()
            .collect();
        self.current = None;
        if bytes.len() as u64 != chunk.total_len {
            return Err(SnapshotError::WrongLength {
                expected: chunk.total_len,
                got: bytes.len() as u64,
            });
        }
        if crc32fast::hash(&bytes) != chunk.crc32 {
            return Err(SnapshotError::Checksum);
        }
        Ok(Some(Snapshot {
            version: chunk.version,
            bytes,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snap(version: u64, n: usize) -> Snapshot {
        Snapshot {
            version,
            bytes: (0..n).map(|i| (i * 31 % 251) as u8).collect(),
        }
    }

    #[test]
    fn chunks_reassemble_in_any_order() {
        let s = snap(4, 10_000);
        let mut chunks = chunk_snapshot(&s, 1024);
        assert_eq!(chunks.len(), 10);
        assert!(chunks.iter().all(|c| c.data.len() <= 1024));
        chunks.reverse();
        let mut asm = SnapshotAssembler::new();
        let last = chunks.pop().unwrap();
        for c in chunks {
            assert_eq!(asm.push(c), Ok(None));
        }
        assert_eq!(asm.push(last), Ok(Some(s)));
        let empty = snap(1, 0);
        let mut asm = SnapshotAssembler::new();
        assert_eq!(
            asm.push(chunk_snapshot(&empty, 8).remove(0)),
            Ok(Some(empty))
        );
    }

    #[test]
    fn corrupt_stale_and_inconsistent_chunks_are_refused() {
        let s = snap(9, 3000);
        let mut chunks = chunk_snapshot(&s, 1000);
        chunks[1].data[5] ^= 1;
        let mut asm = SnapshotAssembler::new();
        assert_eq!(asm.push(chunks[0].clone()), Ok(None));
        assert_eq!(asm.push(chunks[1].clone()), Ok(None));
        assert_eq!(asm.push(chunks[2].clone()), Err(SnapshotError::Checksum));

        let mut asm = SnapshotAssembler::new();
        let newer = chunk_snapshot(&snap(10, 3000), 1000);
        assert_eq!(asm.push(newer[0].clone()), Ok(None));
        assert!(matches!(
            asm.push(chunks[0].clone()),
            Err(SnapshotError::MixedVersions { .. })
        ));
        let mut odd = newer[1].clone();
        odd.total_len += 1;
        assert_eq!(asm.push(odd), Err(SnapshotError::Inconsistent));
        let mut out_of_range = newer[1].clone();
        out_of_range.index = 7;
        assert!(matches!(
            asm.push(out_of_range),
            Err(SnapshotError::BadIndex { .. })
        ));
        // A newer version replaces a half-assembled older one.
        let newest = chunk_snapshot(&snap(11, 1500), 1000);
        assert_eq!(asm.push(newest[1].clone()), Ok(None));
        assert_eq!(asm.push(newest[0].clone()), Ok(Some(snap(11, 1500))));
    }
}
