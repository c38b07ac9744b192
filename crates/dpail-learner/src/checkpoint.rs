//! Learner checkpoints: θ, θ_old, Adam, both noise streams, the iteration and snapshot version
//! and the run's config, in one checksummed file written atomically. `--resume` continues from
//! the newest one.

use std::path::{Path, PathBuf};

use dpail_algo::TrainerState;
use dpail_io::{Metadata, TensorData, TensorFile, TensorFileError, write_tensor_file};

pub const CHECKPOINT_FORMAT: &str = "dpail-checkpoint";
pub const CHECKPOINT_VERSION: u64 = 1;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
    #[error("{0}: no checkpoint to resume from")]
    None(String),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

pub use dpail_io::RngState;

#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// Iterations completed.
    pub iteration: u64,
    /// The newest published snapshot version.
    pub version: u64,
    pub trainer: TrainerState,
    /// The learner's batch-sampling stream.
    pub batch_rng: RngState,
    pub transitions_total: u64,
    pub run_id: String,
    /// The run's config as TOML.
    pub config: String,
    /// Seconds of training wall-clock before this checkpoint.
    pub elapsed_s: f64,
}

pub fn path_for(dir: &Path, iteration: u64) -> PathBuf {
    dir.join(format!("iter-{iteration:06}.ckpt"))
}

impl Checkpoint {
    pub fn write(&self, path: &Path) -> Result<(), CheckpointError> {
        let mut meta = Metadata::new();
        meta.insert("format".into(), CHECKPOINT_FORMAT.into());
        meta.insert("format_version".into(), CHECKPOINT_VERSION.into());
        meta.insert("iteration".into(), self.iteration.into());
        meta.insert("version".into(), self.version.into());
        meta.insert("steps_done".into(), self.trainer.steps_done.into());
        meta.insert(
            "trainer_rng".into(),
            RngState {
                seed: self.trainer.rng_seed,
                stream: self.trainer.rng_stream,
                word_pos: self.trainer.rng_word_pos,
            }
            .to_json(),
        );
        meta.insert("batch_rng".into(), self.batch_rng.to_json());
        meta.insert("transitions_total".into(), self.transitions_total.into());
        meta.insert("run_id".into(), self.run_id.clone().into());
        meta.insert("config".into(), self.config.clone().into());
        meta.insert("elapsed_s".into(), self.elapsed_s.into());
        if let Some(k) = self.trainer.kappa_generated {
            meta.insert("kappa_generated".into(), k.into());
        }
        let t = &self.trainer;
        // A method's own networks as tensors "extra.NAME", their names listed in the metadata.
        let names: Vec<String> = t.extra.iter().map(|(n, _)| format!("extra.{n}")).collect();
        if !t.extra.is_empty() {
            meta.insert(
                "extra".into(),
                t.extra
                    .iter()
                    .map(|(n, _)| n.clone())
                    .collect::<Vec<_>>()
                    .into(),
            );
        }
        let mut tensors = vec![
            ("theta", vec![t.theta.len()], TensorData::U8(&t.theta)),
            (
                "snapshot",
                vec![t.snapshot.len()],
                TensorData::U8(&t.snapshot),
            ),
            (
                "optimizer",
                vec![t.optimizer.len()],
                TensorData::U8(&t.optimizer),
            ),
        ];
        for (name, (_, bytes)) in names.iter().zip(&t.extra) {
            tensors.push((name.as_str(), vec![bytes.len()], TensorData::U8(bytes)));
        }
        write_tensor_file(path, meta, &tensors)?;
        Ok(())
    }

    pub fn read(path: &Path) -> Result<Self, CheckpointError> {
        let f = TensorFile::read(path)?;
        let bad = |reason: &str| CheckpointError::Invalid {
            path: f.path.clone(),
            reason: reason.into(),
        };
        if f.meta_str("format")? != CHECKPOINT_FORMAT {
            return Err(bad("not a dpail learner checkpoint"));
        }
        if f.meta_u64("format_version")? != CHECKPOINT_VERSION {
            return Err(bad("checkpoint format version this build does not read"));
        }
        let trainer_rng =
            RngState::from_json(f.meta("trainer_rng")?).ok_or_else(|| bad("trainer_rng"))?;
        let batch_rng =
            RngState::from_json(f.meta("batch_rng")?).ok_or_else(|| bad("batch_rng"))?;
        Ok(Self {
            iteration: f.meta_u64("iteration")?,
            version: f.meta_u64("version")?,
            trainer: TrainerState {
                theta: f.u8("theta")?.1,
                snapshot: f.u8("snapshot")?.1,
                optimizer: f.u8("optimizer")?.1,
                rng_seed: trainer_rng.seed,
                rng_stream: trainer_rng.stream,
                rng_word_pos: trainer_rng.word_pos,
                steps_done: f.meta_u64("steps_done")?,
                // Absent from checkpoints written before κ_G could adapt.
                kappa_generated: match f.metadata.get("kappa_generated") {
                    Some(v) => Some(v.as_f64().ok_or_else(|| bad("kappa_generated"))?),
                    None => None,
                },
                // Absent where the method has no networks of its own.
                extra: match f.metadata.get("extra") {
                    Some(v) => {
                        let names = v.as_array().ok_or_else(|| bad("extra"))?;
                        let mut extra = Vec::with_capacity(names.len());
                        for n in names {
                            let n = n.as_str().ok_or_else(|| bad("extra"))?;
                            extra.push((n.to_string(), f.u8(&format!("extra.{n}"))?.1));
                        }
                        extra
                    }
                    None => Vec::new(),
                },
            },
            batch_rng,
            transitions_total: f.meta_u64("transitions_total")?,
            run_id: f.meta_str("run_id")?.to_string(),
            config: f.meta_str("config")?.to_string(),
            elapsed_s: f
                .meta("elapsed_s")?
                .as_f64()
                .ok_or_else(|| bad("elapsed_s"))?,
        })
    }

    /// The newest checkpoint in `dir` (by iteration in the name). A damaged newest file is an
    /// error, not silently skipped: the user decides whether to fall back.
    pub fn newest(dir: &Path) -> Result<Option<(PathBuf, Self)>, CheckpointError> {
        match Self::files(dir)?.pop() {
            Some(p) => {
                let c = Self::read(&p)?;
                Ok(Some((p, c)))
            }
            None => Ok(None),
        }
    }

    /// The checkpoint files in `dir`, oldest first (none when `dir` does not exist), unread.
    pub fn files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
        let mut found: Vec<PathBuf> = match std::fs::read_dir(dir) {
            Ok(rd) => rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("iter-") && n.ends_with(".ckpt"))
                })
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(e),
        };
        found.sort();
        Ok(found)
    }
}

/// Removes all but the newest `keep` checkpoints.
pub fn prune(dir: &Path, keep: usize) -> std::io::Result<()> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "ckpt"))
        .collect();
    found.sort();
    let n = found.len().saturating_sub(keep.max(1));
    for p in &found[..n] {
        std::fs::remove_file(p)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkpoint(kappa_generated: Option<f64>) -> Checkpoint {
        Checkpoint {
            iteration: 3,
            version: 3,
            trainer: TrainerState {
                theta: vec![1, 2, 3],
                snapshot: vec![4, 5],
                optimizer: vec![6],
                rng_seed: [7; 32],
                rng_stream: 8,
                rng_word_pos: 9,
                steps_done: 300,
                kappa_generated,
                extra: vec![
                    ("critic".into(), vec![10, 11]),
                    ("discriminator".into(), vec![12]),
                ],
            },
            batch_rng: RngState {
                seed: [1; 32],
                stream: 2,
                word_pos: 3,
            },
            transitions_total: 9000,
            run_id: "test".into(),
            config: "[learner]\n".into(),
            elapsed_s: 12.5,
        }
    }

    #[test]
    fn a_checkpoint_reads_back_as_written_with_and_without_an_adapted_kappa_and_extras() {
        // κ_G is written when the trainer has one and read back; a checkpoint without it (as
        // written before κ_G could adapt) reads as None, so the config's κ_G stands.
        let dir = tempfile::tempdir().unwrap();
        // A method's own networks (GAIL's) come back by name; a checkpoint without any reads
        // back with none.
        for (k, keep_extra) in [(Some(37.5), true), (None, false)] {
            let mut c = checkpoint(k);
            if !keep_extra {
                c.trainer.extra.clear();
            }
            let path = path_for(dir.path(), c.iteration);
            c.write(&path).unwrap();
            assert_eq!(Checkpoint::read(&path).unwrap(), c);
        }
    }
}
