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
    /// The announced size is above the assembler's limit, or the chunks in hand already hold
    /// more bytes than announced: refused before it is kept, so a sender cannot grow the
    /// receiver's memory past the limit.
    #[error("snapshot of {announced} bytes announced, {held} held; the limit is {limit} bytes")]
    TooLarge {
        announced: u64,
        held: u64,
        limit: u64,
    },
}

/// The largest snapshot a receiver assembles unless told otherwise: 1 GiB, a model of 250 M
/// f32 parameters (the service's models are 0.25–13 M).
pub const MAX_SNAPSHOT_BYTES: u64 = 1 << 30;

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
/// one of an older version is refused. The bytes it holds never exceed the announced size,
/// nor that size `max_len`.
pub struct SnapshotAssembler {
    current: Option<(u64, u32, u64, u32)>,
    parts: BTreeMap<u32, Vec<u8>>,
    held: u64,
    max_len: u64,
}

impl Default for SnapshotAssembler {
    fn default() -> Self {
        Self::new(MAX_SNAPSHOT_BYTES)
    }
}

impl SnapshotAssembler {
    /// An assembler that refuses snapshots announced above `max_len` bytes.
    pub fn new(max_len: u64) -> Self {
        Self {
            current: None,
            parts: BTreeMap::new(),
            held: 0,
            max_len,
        }
    }

    /// The chunk bytes held for the snapshot being assembled.
    pub fn held_bytes(&self) -> u64 {
        self.held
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
                self.held = 0;
            }
        }
        let replaced = self.parts.get(&chunk.index).map_or(0, |p| p.len() as u64);
        let held = self.held - replaced + chunk.data.len() as u64;
        if chunk.total_len > self.max_len || held > chunk.total_len {
            return Err(SnapshotError::TooLarge {
                announced: chunk.total_len,
                held,
                limit: self.max_len,
            });
        }
        self.held = held;
        self.parts.insert(chunk.index, chunk.data);
        if self.parts.len() < chunk.total as usize {
            return Ok(None);
        }
        let bytes: Vec<u8> = std::mem::take(&mut self.parts)
            .into_values()
            .flatten()
            .collect();
        self.current = None;
        self.held = 0;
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
        let mut asm = SnapshotAssembler::default();
        let last = chunks.pop().unwrap();
        for c in chunks {
            assert_eq!(asm.push(c), Ok(None));
        }
        assert_eq!(asm.push(last), Ok(Some(s)));
        let empty = snap(1, 0);
        let mut asm = SnapshotAssembler::default();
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
        let mut asm = SnapshotAssembler::default();
        assert_eq!(asm.push(chunks[0].clone()), Ok(None));
        assert_eq!(asm.push(chunks[1].clone()), Ok(None));
        assert_eq!(asm.push(chunks[2].clone()), Err(SnapshotError::Checksum));

        let mut asm = SnapshotAssembler::default();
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

    #[test]
    fn an_assembler_holds_no_more_than_announced_nor_its_limit() {
        let s = snap(3, 3000);
        let chunks = chunk_snapshot(&s, 1000);
        let mut small = SnapshotAssembler::new(2999);
        assert!(matches!(
            small.push(chunks[0].clone()),
            Err(SnapshotError::TooLarge { limit: 2999, .. })
        ));
        assert_eq!(small.held_bytes(), 0);
        // Chunks that claim a small snapshot but carry more: refused once they exceed it.
        let mut asm = SnapshotAssembler::new(1 << 20);
        let mut liar = chunks[0].clone();
        liar.total = 1000;
        assert_eq!(asm.push(liar.clone()), Ok(None));
        liar.index = 1;
        assert_eq!(asm.push(liar.clone()), Ok(None));
        liar.index = 2;
        assert_eq!(asm.push(liar.clone()), Ok(None));
        liar.index = 3;
        assert!(matches!(
            asm.push(liar.clone()),
            Err(SnapshotError::TooLarge { held: 4000, .. })
        ));
        assert_eq!(asm.held_bytes(), 3000);
        // A chunk sent again replaces its first copy instead of adding to the count.
        liar.index = 2;
        assert_eq!(asm.push(liar), Ok(None));
        assert_eq!(asm.held_bytes(), 3000);
        let mut asm = SnapshotAssembler::new(3000);
        for c in &chunks[..2] {
            assert_eq!(asm.push(c.clone()), Ok(None));
        }
        assert_eq!(asm.push(chunks[2].clone()), Ok(Some(s)));
        assert_eq!(asm.held_bytes(), 0);
    }
}
