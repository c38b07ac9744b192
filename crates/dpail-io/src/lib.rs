//! What every dpail crate writes and sets up the same way: crash-safe files (atomic writes,
//! JSON lines, checksummed safetensors files with a JSON metadata key), RNG state to resume
//! from, and a process's logging and stop-on-signal flag ([`process`]).

pub mod process;

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::Path;

/// Appends `line` and a newline to a JSON-lines record (metrics, evaluations), synced before
/// returning so a crash loses at most the line being written.
pub fn append_json_line(path: &Path, line: &serde_json::Value) -> io::Result<()> {
    let mut f = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    writeln!(f, "{line}")?;
    f.sync_data()
}

/// Keeps the lines of a JSON-lines file whose `key` is a number at most `upto` (a run resumed
/// from a checkpoint drops the lines written after it); a missing file is left missing.
pub fn truncate_json_lines(path: &Path, key: &str, upto: u64) -> io::Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get(key).and_then(|i| i.as_u64()))
                .is_some_and(|i| i <= upto)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    atomic_write(path, kept.as_bytes())
}

/// Writes `bytes` to `path` so that a crash leaves either the old file or the new one, never a
/// torn mix: temp file in the same folder, fsync, rename over the target, fsync the folder.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)?;
        // The rename itself is only durable once the folder's entry is on disk.
        File::open(dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_record_round_trips_and_bad_ones_are_refused() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        rand::Rng::random::<u64>(&mut rng);
        let state = RngState::of(&rng);
        assert_eq!(RngState::from_json(&state.to_json()), Some(state.clone()));
        let with_seed = |seed: &str| {
            let mut v = state.to_json();
            v["seed"] = seed.into();
            RngState::from_json(&v)
        };
        // 64 bytes, but '€' is three of them: byte slicing would cut inside a character.
        assert_eq!(with_seed(&format!("{}a", "€".repeat(21))), None);
        assert_eq!(with_seed(&"zz".repeat(32)), None);
        assert_eq!(with_seed("00"), None);
        let mut v = state.to_json();
        v["word_pos"] = "-1".into();
        assert_eq!(RngState::from_json(&v), None);
    }

    #[test]
    fn replaces_whole_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        atomic_write(&p, b"first version").unwrap();
        atomic_write(&p, b"2nd").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"2nd");
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "temp file left behind: {names:?}");
    }

    #[test]
    fn truncating_json_lines_keeps_the_lines_up_to_the_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        truncate_json_lines(&p, "step", 5).unwrap();
        assert!(!p.exists(), "a missing file stays missing");
        fs::write(
            &p,
            "{\"step\":1}\n{\"step\":5,\"x\":2}\nnot json\n{\"other\":3}\n{\"step\":6}\n",
        )
        .unwrap();
        truncate_json_lines(&p, "step", 5).unwrap();
        assert_eq!(
            fs::read_to_string(&p).unwrap(),
            "{\"step\":1}\n{\"step\":5,\"x\":2}\n"
        );
    }
}

/// A noise stream's exact position, as checkpoints store it (JSON in a tensor file's header).
#[derive(Clone, Debug, PartialEq)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos: u128,
}

impl RngState {
    pub fn of(rng: &rand_chacha::ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos(),
        }
    }

    pub fn rng(&self) -> rand_chacha::ChaCha8Rng {
        use rand::SeedableRng;
        let mut r = rand_chacha::ChaCha8Rng::from_seed(self.seed);
        r.set_stream(self.stream);
        r.set_word_pos(self.word_pos);
        r
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "seed": self.seed.iter().map(|b| format!("{b:02x}")).collect::<String>(),
            "stream": self.stream,
            "word_pos": self.word_pos.to_string(),
        })
    }

    pub fn from_json(v: &serde_json::Value) -> Option<Self> {
        let hex = v.get("seed")?.as_str()?;
        // Byte offsets below are only char boundaries when every character is one byte.
        if hex.len() != 64 || !hex.is_ascii() {
            return None;
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(Self {
            seed,
            stream: v.get("stream")?.as_u64()?,
            word_pos: v.get("word_pos")?.as_str()?.parse().ok()?,
        })
    }
}

/// A named tensor for [`write_tensor_file`]: f32, i64, u64 or u8 data in little-endian order.
pub enum TensorData<'a> {
    F32(&'a [f32]),
    I64(&'a [i64]),
    U64(&'a [u64]),
    U8(&'a [u8]),
}

/// The integrity check stored with every tensor file: CRC-32 over the tensors' names and bytes
/// in name order, so a flipped bit anywhere in the data is caught on read.
fn tensors_crc<'a>(items: impl Iterator<Item = (&'a str, &'a [u8])>) -> String {
    let mut h = crc32fast::Hasher::new();
    for (name, bytes) in items {
        h.update(name.as_bytes());
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    }
    format!("{:08x}", h.finalize())
}

#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    #[error("{path}: {source}")]
    Io { path: String, source: io::Error },
    #[error("{path}: not a valid safetensors file: {reason}")]
    Malformed { path: String, reason: String },
    #[error(
        "{path}: checksum mismatch (file says {stored}, data gives {actual}): the file is corrupt"
    )]
    Checksum {
        path: String,
        stored: String,
        actual: String,
    },
}

/// The safetensors metadata key under which the project keeps its own header: one JSON object
/// (sorted keys) so that the same content always gives the same bytes.
pub const METADATA_KEY: &str = "dpail";

pub type Metadata = serde_json::Map<String, serde_json::Value>;

/// Writes tensors plus a JSON header as one safetensors file, atomically. The header gains a
/// `checksum` entry.
pub fn write_tensor_file(
    path: &Path,
    mut metadata: Metadata,
    tensors: &[(&str, Vec<usize>, TensorData<'_>)],
) -> Result<(), TensorFileError> {
    use safetensors::tensor::{Dtype, TensorView};
    let err = |reason: String| TensorFileError::Malformed {
        path: path.display().to_string(),
        reason,
    };
    let raw: Vec<(&str, Vec<usize>, Dtype, Vec<u8>)> = tensors
        .iter()
        .map(|(name, shape, data)| {
            let (dtype, bytes) = match data {
                TensorData::F32(v) => {
                    (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::I64(v) => {
                    (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::U64(v) => {
                    (Dtype::U64, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::U8(v) => (Dtype::U8, v.to_vec()),
            };
            (*name, shape.clone(), dtype, bytes)
        })
        .collect();
    let mut sorted: Vec<_> = raw.iter().map(|(n, _, _, b)| (*n, b.as_slice())).collect();
    sorted.sort_by_key(|(n, _)| *n);
    metadata.insert("checksum".into(), tensors_crc(sorted.into_iter()).into());
    let views = raw
        .iter()
        .map(|(name, shape, dtype, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.to_string(), v))
                .map_err(|e| err(format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let header = std::collections::HashMap::from([(
        METADATA_KEY.to_string(),
        serde_json::Value::Object(metadata).to_string(),
    )]);
    let bytes = safetensors::serialize(views, Some(header)).map_err(|e| err(e.to_string()))?;
    atomic_write(path, &bytes).map_err(|source| TensorFileError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// A tensor file read back and checked against its checksum.
pub struct TensorFile {
    pub path: String,
    pub metadata: Metadata,
    bytes: Vec<u8>,
}

impl TensorFile {
    pub fn read(path: &Path) -> Result<Self, TensorFileError> {
        let p = path.display().to_string();
        let bytes = fs::read(path).map_err(|source| TensorFileError::Io {
            path: p.clone(),
            source,
        })?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
            TensorFileError::Malformed {
                path: p.clone(),
                reason: e.to_string(),
            }
        })?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| {
            TensorFileError::Malformed {
                path: p.clone(),
                reason: e.to_string(),
            }
        })?;
        let metadata: Metadata = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(METADATA_KEY))
            .and_then(|j| serde_json::from_str(j).ok())
            .ok_or_else(|| TensorFileError::Malformed {
                path: p.clone(),
                reason: format!("no '{METADATA_KEY}' JSON header in the metadata"),
            })?;
        let mut items: Vec<_> = st.iter().map(|(n, v)| (n, v.data())).collect();
        items.sort_by_key(|(n, _)| *n);
        let actual = tensors_crc(items.into_iter());
        match metadata.get("checksum").and_then(|c| c.as_str()) {
            Some(stored) if stored == actual => {}
            Some(stored) => {
                return Err(TensorFileError::Checksum {
                    path: p,
                    stored: stored.to_string(),
                    actual,
                });
            }
            None => {
                return Err(TensorFileError::Malformed {
                    path: p,
                    reason: "no checksum in the metadata".into(),
                });
            }
        }
        Ok(Self {
            path: p,
            metadata,
            bytes,
        })
    }

    fn view(&self, name: &str) -> Result<safetensors::tensor::TensorView<'_>, TensorFileError> {
        let st = safetensors::SafeTensors::deserialize(&self.bytes)
            .map_err(|e| self.malformed(e.to_string()))?;
        st.tensor(name)
            .map_err(|_| self.malformed(format!("missing tensor '{name}'")))
    }

    pub fn malformed(&self, reason: String) -> TensorFileError {
        TensorFileError::Malformed {
            path: self.path.clone(),
            reason,
        }
    }

    /// The tensor's shape and its elements, checking the stored type.
    fn typed<T, const N: usize>(
        &self,
        name: &str,
        dtype: safetensors::tensor::Dtype,
        conv: fn([u8; N]) -> T,
    ) -> Result<(Vec<usize>, Vec<T>), TensorFileError> {
        let v = self.view(name)?;
        if v.dtype() != dtype {
            return Err(self.malformed(format!(
                "tensor '{name}' is {:?}, expected {dtype:?}",
                v.dtype()
            )));
        }
        let data = v
            .data()
            .chunks_exact(N)
            .map(|c| conv(c.try_into().expect("chunk of N bytes")))
            .collect();
        Ok((v.shape().to_vec(), data))
    }

    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), TensorFileError> {
        self.typed(name, safetensors::tensor::Dtype::F32, f32::from_le_bytes)
    }
    pub fn i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>), TensorFileError> {
        self.typed(name, safetensors::tensor::Dtype::I64, i64::from_le_bytes)
    }
    pub fn u64(&self, name: &str) -> Result<(Vec<usize>, Vec<u64>), TensorFileError> {
        self.typed(name, safetensors::tensor::Dtype::U64, u64::from_le_bytes)
    }
    pub fn u8(&self, name: &str) -> Result<(Vec<usize>, Vec<u8>), TensorFileError> {
        self.typed(name, safetensors::tensor::Dtype::U8, |b: [u8; 1]| b[0])
    }
    pub fn meta(&self, key: &str) -> Result<&serde_json::Value, TensorFileError> {
        self.metadata
            .get(key)
            .ok_or_else(|| self.malformed(format!("metadata has no '{key}'")))
    }
    pub fn meta_str(&self, key: &str) -> Result<&str, TensorFileError> {
        self.meta(key)?
            .as_str()
            .ok_or_else(|| self.malformed(format!("metadata '{key}' is not a string")))
    }
    pub fn meta_u64(&self, key: &str) -> Result<u64, TensorFileError> {
        self.meta(key)?
            .as_u64()
            .ok_or_else(|| self.malformed(format!("metadata '{key}' is not an unsigned integer")))
    }
}
