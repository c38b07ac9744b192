//! Demonstrations published by others, converted to the project's dataset format: the DPAIL
//! authors' expert buffers (`torch.save` archives, one per mode, read by [`super::torch_zip`])
//! and D4RL-style HDF5 files (read by [`super::hdf5`]). Each file holds one mode's episodes; the
//! format is told by the file's first bytes, not its name.

use std::path::{Path, PathBuf};

use crate::dataset::{Dataset, DatasetMeta, Episode};
use dpail_env::{self as env, EnvError};

use super::hdf5::{self, Hdf5FileError};
use super::torch_zip::{self, TorchFileError};

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Torch(#[from] TorchFileError),
    #[error(transparent)]
    Hdf5(#[from] Hdf5FileError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error(
        "{path}: neither a torch.save archive (zip) nor an HDF5 file (first bytes {magic:02x?})"
    )]
    UnknownFormat { path: String, magic: Vec<u8> },
    #[error("{path}: {reason}")]
    Layout { path: String, reason: String },
}

/// The mode a buffer file is for, from the authors' names (`mode{k}_size…`).
pub fn mode_from_name(path: &Path) -> Option<usize> {
    let name = path.file_name()?.to_str()?;
    let rest = name.strip_prefix("mode")?;
    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
    digits.parse().ok()
}

/// The progress term of `mode`'s reward between two states (what `info.mode_progress`
/// reports while stepping): the signed velocity along the mode's direction, or for AntGoal
/// 10 · the decrease of the distance to the goal. States are observations with the root's
/// x (and y) first.
pub fn progress_between(env: &str, mode: usize, s: &[f32], s2: &[f32], dt: f64) -> f64 {
    let (x, y, x2, y2) = (s[0] as f64, s[1] as f64, s2[0] as f64, s2[1] as f64);
    match env {
        "halfcheetah-v3" | "walker2d-v3" => [1.0, -1.0][mode] * (x2 - x) / dt,
        "ant-v3" => match mode {
            0 => (x2 - x) / dt,
            1 => (x - x2) / dt,
            2 => (y2 - y) / dt,
            _ => (y - y2) / dt,
        },
        "antgoal-v3" => {
            let g = env::antgoal_goals()[mode];
            let d = |a: f64, b: f64| ((a - g[0]).powi(2) + (b - g[1]).powi(2)).sqrt();
            10.0 * (d(x, y) - d(x2, y2))
        }
        _ => 0.0,
    }
}

/// Per-mode means of the episodes' returns and summed progress: the normalisers of the
/// paper's score, stored in a dataset's `params`.
pub fn expert_scores(ds: &Dataset, num_modes: usize, dt: f64) -> (Vec<f64>, Vec<f64>) {
    let o = ds.meta.obs_dim;
    let (mut ret, mut prog, mut n) = (
        vec![0.0; num_modes],
        vec![0.0; num_modes],
        vec![0usize; num_modes],
    );
    for e in ds.episodes.iter().filter(|e| e.mode < num_modes) {
        ret[e.mode] += e.rewards.iter().map(|&r| r as f64).sum::<f64>();
        prog[e.mode] += (0..e.len())
            .map(|t| {
                progress_between(
                    &ds.meta.env,
                    e.mode,
                    &e.observations[t * o..(t + 1) * o],
                    &e.next_observations[t * o..(t + 1) * o],
                    dt,
                )
            })
            .sum::<f64>();
        n[e.mode] += 1;
    }
    for m in 0..num_modes {
        ret[m] /= n[m].max(1) as f64;
        prog[m] /= n[m].max(1) as f64;
    }
    (ret, prog)
}

/// The formats [`import_demos`] reads, told apart by their first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceFormat {
    /// The DPAIL authors' `torch.save` buffers (a zip archive).
    TorchZip,
    /// D4RL's layout: `observations`, `actions`, `rewards`, `terminals`, `timeouts`.
    Hdf5,
}

impl SourceFormat {
    pub fn name(self) -> &'static str {
        match self {
            SourceFormat::TorchZip => "dpail-authors-buffers",
            SourceFormat::Hdf5 => "d4rl-hdf5",
        }
    }

    /// The format of `path` from its signature: zip's `PK\x03\x04`, HDF5's `\x89HDF\r\n\x1a\n`
    /// (at offset 0; a file with a user block is not one D4RL or h5py writes by default).
    pub fn detect(path: &Path) -> Result<Self, ImportError> {
        use std::io::Read;
        let p = path.display().to_string();
        let io = |source| ImportError::Io {
            path: p.clone(),
            source,
        };
        let mut magic = Vec::with_capacity(8);
        std::fs::File::open(path)
            .map_err(io)?
            .take(8)
            .read_to_end(&mut magic)
            .map_err(io)?;
        if magic.starts_with(b"PK\x03\x04") {
            Ok(SourceFormat::TorchZip)
        } else if magic == b"\x89HDF\r\n\x1a\n" {
            Ok(SourceFormat::Hdf5)
        } else {
            Err(ImportError::UnknownFormat { path: p, magic })
        }
    }
}

/// Reads published demonstrations (one file per mode; the mode from each name unless `modes`
/// gives them) into one dataset for `env`. Each file may be either format of [`SourceFormat`];
/// the dataset's params list every source and store each mode's expert return and progress.
pub fn import_demos(
    files: &[PathBuf],
    modes: Option<&[usize]>,
    env_name: &str,
) -> Result<Dataset, ImportError> {
    let spec = env::spec_of(env_name)?;
    let mut episodes = Vec::new();
    let mut sources = Vec::new();
    let mut formats: Vec<&str> = Vec::new();
    for (k, path) in files.iter().enumerate() {
        let p = path.display().to_string();
        let bad = |reason: String| ImportError::Layout {
            path: p.clone(),
            reason,
        };
        let mode = match modes {
            Some(m) => *m
                .get(k)
                .ok_or_else(|| bad("no mode given for this file".into()))?,
            None => mode_from_name(path).ok_or_else(|| {
                bad("the mode is not in the name (mode<k>_…); give the modes with --modes".into())
            })?,
        };
        if mode >= spec.num_modes {
            return Err(bad(format!(
                "mode {mode}: {env_name} has {} modes",
                spec.num_modes
            )));
        }
        let format = SourceFormat::detect(path)?;
        let (mut eps, mut source) = match format {
            SourceFormat::TorchZip => torch_episodes(path, &spec)?,
            SourceFormat::Hdf5 => hdf5::read_episodes(path, &spec)?,
        };
        for e in &mut eps {
            e.mode = mode;
        }
        if eps.iter().any(|e| {
            e.observations
                .iter()
                .chain(&e.actions)
                .chain(&e.rewards)
                .chain(&e.next_observations)
                .any(|v| !v.is_finite())
        }) {
            return Err(bad("a value is not finite".into()));
        }
        source["file"] = p.clone().into();
        source["format"] = format.name().into();
        source["mode"] = mode.into();
        sources.push(source);
        if !formats.contains(&format.name()) {
            formats.push(format.name());
        }
        episodes.extend(eps);
    }
    let mut ds = Dataset {
        meta: DatasetMeta {
            env: env_name.to_string(),
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            seed: 0,
            generator: format!("import:{}", formats.join("+")),
            dpail_version: env!("CARGO_PKG_VERSION").into(),
            params: serde_json::json!({ "sources": sources }),
        },
        episodes,
    };
    let (ret, prog) = expert_scores(&ds, spec.num_modes, spec.dt);
    ds.meta.params["expert_return"] = ret.into();
    ds.meta.params["expert_progress"] = prog.into();
    ds.validate(
        &files
            .first()
            .map(|p| p.display().to_string())
            .unwrap_or_default(),
    )
    .map_err(|e| ImportError::Layout {
        path: "import".into(),
        reason: e.to_string(),
    })?;
    Ok(ds)
}

/// One of the authors' buffers: episodes split at its `terminated` flags (mode left 0).
fn torch_episodes(
    path: &Path,
    spec: &env::EnvSpec,
) -> Result<(Vec<Episode>, serde_json::Value), ImportError> {
    let (o, a) = (spec.obs_dim, spec.act_dim);
    let p = path.display().to_string();
    let bad = |reason: String| ImportError::Layout {
        path: p.clone(),
        reason,
    };
    let t = torch_zip::read_tensors(path)?;
    let get = |key: &str, width: usize| -> Result<&[f32], ImportError> {
        let v = t.get(key).ok_or_else(|| {
            bad(format!(
                "no '{key}' tensor (has: {:?})",
                t.keys().collect::<Vec<_>>()
            ))
        })?;
        if v.shape.len() != 2 || v.shape[1] != width {
            return Err(bad(format!(
                "'{key}' has shape {:?}, expected (T, {width})",
                v.shape
            )));
        }
        Ok(&v.data)
    };
    let (s, act, r, s2, term) = (
        get("state", o)?,
        get("action", a)?,
        get("reward", 1)?,
        get("next_state", o)?,
        get("terminated", 1)?,
    );
    let n = r.len();
    if s.len() != n * o || act.len() != n * a || s2.len() != n * o || term.len() != n {
        return Err(bad("tensors disagree on the number of transitions".into()));
    }
    let mut episodes = Vec::new();
    let mut start = 0;
    let mut bridges = 0usize;
    for i in 0..n {
        if term[i] != 0.0 || i + 1 == n {
            let len = i + 1 - start;
            // The authors' collector records each later episode's first transition from the
            // previous episode's final state (its state equals the last next_state, and its
            // next_state is the new episode's start): a jump between episodes, not a step.
            let mut first = start;
            let stale = start > 0
                && s[start * o..(start + 1) * o]
                    .iter()
                    .zip(&s2[(start - 1) * o..start * o])
                    .all(|(x, y)| x == y);
            if stale && len > 1 {
                first += 1;
                bridges += 1;
            }
            episodes.push(Episode {
                observations: s[first * o..(i + 1) * o].to_vec(),
                actions: act[first * a..(i + 1) * a].to_vec(),
                rewards: r[first..=i].to_vec(),
                next_observations: s2[first * o..(i + 1) * o].to_vec(),
                // The buffers flag every episode end; one that ran the full time limit was
                // truncated, a shorter one terminated (fell, or reached its goal).
                terminated: len < spec.max_episode_steps,
                truncated: len >= spec.max_episode_steps,
                mode: 0,
                seed: 0,
            });
            start = i + 1;
        }
    }
    let source = serde_json::json!({ "transitions": n, "bridging_transitions_dropped": bridges });
    Ok((episodes, source))
}
