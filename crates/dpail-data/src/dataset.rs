//! The one on-disk format for demonstrations (and, later, any recorded episodes).
//!
//! A dataset is a single safetensors file (readable from Python with `safetensors.numpy` or by
//! hand: 8-byte little-endian header length, JSON header, raw little-endian arrays). Its
//! tensors, with T transitions over E episodes laid end to end:
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `observations` | f32 | (T, obs_dim) | state before each action |
//! | `actions` | f32 | (T, act_dim) | action taken |
//! | `rewards` | f32 | (T,) | reward of the step |
//! | `next_observations` | f32 | (T, obs_dim) | state after the step |
//! | `terminals` | u8 | (T,) | 1 on an episode's last step when it terminated |
//! | `timeouts` | u8 | (T,) | 1 on an episode's last step when it was truncated |
//! | `episode_lengths` | i64 | (E,) | transitions per episode |
//! | `episode_modes` | i64 | (E,) | goal (mazes) or mode (locomotion) index per episode |
//! | `episode_seeds` | u64 | (E,) | reset seed of each episode |
//!
//! The safetensors metadata holds one key, `dpail`, whose value is a JSON object (sorted keys,
//! so equal content gives equal bytes): `format` = `dpail-dataset`, `format_version`, `env`,
//! `obs_dim`, `act_dim`, `seed`, `generator`, `dpail_version`, `params` (the generator's
//! settings) and `checksum` (CRC-32 over the tensors, checked on every read). In Python:
//!
//! ```python
//! from safetensors import safe_open
//! with safe_open("demos.safetensors", "numpy") as f:
//!     header = json.loads(f.metadata()["dpail"])
//!     obs = f.get_tensor("observations")
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use dpail_env::EnvSpec;
use dpail_io::{Metadata, TensorData, TensorFile, TensorFileError, write_tensor_file};

pub const DATASET_FORMAT: &str = "dpail-dataset";
pub const DATASET_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
    #[error("{path}: dataset is for {found}, expected {expected}")]
    Mismatch {
        path: String,
        expected: String,
        found: String,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub seed: u64,
    pub generator: String,
    pub dpail_version: String,
    /// The generator's settings, so a file says how to make it again.
    pub params: serde_json::Value,
}

/// One episode, arrays flattened row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
    pub mode: usize,
    pub seed: u64,
}

impl Episode {
    /// An episode of `mode` from the reset with `seed`, with no steps yet.
    pub fn new(mode: usize, seed: u64) -> Self {
        Self {
            observations: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_observations: Vec::new(),
            terminated: false,
            truncated: false,
            mode,
            seed,
        }
    }

    /// Appends one transition, stored in float32 as the dataset keeps it.
    pub fn push(&mut self, obs: &[f64], action: &[f64], reward: f64, next_obs: &[f64]) {
        self.observations.extend(obs.iter().map(|&v| v as f32));
        self.actions.extend(action.iter().map(|&v| v as f32));
        self.rewards.push(reward as f32);
        self.next_observations
            .extend(next_obs.iter().map(|&v| v as f32));
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    pub episodes: Vec<Episode>,
}

impl Dataset {
    /// Every transition as a row `[observation, action]`, episodes in order (T × (obs + act)).
    pub fn transition_rows(&self) -> Vec<f32> {
        let (o, a) = (self.meta.obs_dim, self.meta.act_dim);
        let mut rows = Vec::with_capacity(self.num_transitions() * (o + a));
        for e in &self.episodes {
            for t in 0..e.len() {
                rows.extend_from_slice(&e.observations[t * o..(t + 1) * o]);
                rows.extend_from_slice(&e.actions[t * a..(t + 1) * a]);
            }
        }
        rows
    }

    pub fn num_transitions(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// One dataset from several of the same environment (e.g. one file per mode), episodes in
    /// the order given. `params` keeps each part's metadata under `parts` and recomputes the
    /// per-mode expert normalisers (`expert_return`, `expert_progress`) over all episodes.
    pub fn merge(parts: Vec<(String, Dataset)>) -> Result<Dataset, DatasetError> {
        let Some((first_path, first)) = parts.first() else {
            return Err(DatasetError::Invalid {
                path: "merge".into(),
                reason: "no datasets to merge".into(),
            });
        };
        let (env, o, a) = (
            first.meta.env.clone(),
            first.meta.obs_dim,
            first.meta.act_dim,
        );
        let seed = first.meta.seed;
        let spec = dpail_env::spec_of(&env).map_err(|e| DatasetError::Invalid {
            path: first_path.clone(),
            reason: e.to_string(),
        })?;
        let mut episodes = Vec::new();
        let mut infos = Vec::new();
        for (path, ds) in &parts {
            if (ds.meta.env.as_str(), ds.meta.obs_dim, ds.meta.act_dim) != (env.as_str(), o, a) {
                return Err(DatasetError::Mismatch {
                    path: path.clone(),
                    expected: format!("{env} ({o}/{a})"),
                    found: format!("{} ({}/{})", ds.meta.env, ds.meta.obs_dim, ds.meta.act_dim),
                });
            }
            infos.push(serde_json::json!({
                "file": path, "generator": ds.meta.generator, "seed": ds.meta.seed,
                "episodes": ds.episodes.len(), "params": ds.meta.params,
            }));
        }
        for (_, ds) in parts {
            episodes.extend(ds.episodes);
        }
        let mut out = Dataset {
            meta: DatasetMeta {
                env,
                obs_dim: o,
                act_dim: a,
                seed,
                generator: "merge".into(),
                dpail_version: env!("CARGO_PKG_VERSION").into(),
                params: serde_json::json!({ "parts": infos }),
            },
            episodes,
        };
        let (ret, prog) = crate::demos::expert_scores(&out, spec.num_modes, spec.dt);
        out.meta.params["expert_return"] = ret.into();
        out.meta.params["expert_progress"] = prog.into();
        Ok(out)
    }

    /// Checks every array against the declared sizes and for non-finite values.
    pub fn validate(&self, path: &str) -> Result<(), DatasetError> {
        let bad = |reason: String| DatasetError::Invalid {
            path: path.to_string(),
            reason,
        };
        let (o, a) = (self.meta.obs_dim, self.meta.act_dim);
        for (i, e) in self.episodes.iter().enumerate() {
            let t = e.len();
            if t == 0 {
                return Err(bad(format!("episode {i} is empty")));
            }
            if e.observations.len() != t * o
                || e.next_observations.len() != t * o
                || e.actions.len() != t * a
            {
                return Err(bad(format!(
                    "episode {i}: arrays do not match {t} steps of obs {o} / action {a}"
                )));
            }
            let finite = e
                .observations
                .iter()
                .chain(&e.actions)
                .chain(&e.rewards)
                .chain(&e.next_observations)
                .all(|v| v.is_finite());
            if !finite {
                return Err(bad(format!("episode {i} holds a NaN or infinite value")));
            }
        }
        Ok(())
    }

    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let p = path.display().to_string();
        self.validate(&p)?;
        let cat = |f: fn(&Episode) -> &Vec<f32>| -> Vec<f32> {
            self.episodes
                .iter()
                .flat_map(|e| f(e).iter().copied())
                .collect()
        };
        let obs = cat(|e| &e.observations);
        let next_obs = cat(|e| &e.next_observations);
        let actions = cat(|e| &e.actions);
        let rewards = cat(|e| &e.rewards);
        let last_flag = |f: fn(&Episode) -> bool| -> Vec<u8> {
            self.episodes
                .iter()
                .flat_map(|e| (0..e.len()).map(move |t| u8::from(t + 1 == e.len() && f(e))))
                .collect()
        };
        let terminals = last_flag(|e| e.terminated);
        let timeouts = last_flag(|e| e.truncated);
        let lengths: Vec<i64> = self.episodes.iter().map(|e| e.len() as i64).collect();
        let modes: Vec<i64> = self.episodes.iter().map(|e| e.mode as i64).collect();
        let seeds: Vec<u64> = self.episodes.iter().map(|e| e.seed).collect();
        let (t, n, o, a) = (
            rewards.len(),
            self.episodes.len(),
            self.meta.obs_dim,
            self.meta.act_dim,
        );
        let m = &self.meta;
        let metadata: Metadata = [
            ("format", DATASET_FORMAT.into()),
            ("format_version", DATASET_VERSION.into()),
            ("env", m.env.clone().into()),
            ("obs_dim", o.into()),
            ("act_dim", a.into()),
            ("seed", m.seed.into()),
            ("generator", m.generator.clone().into()),
            ("dpail_version", m.dpail_version.clone().into()),
            ("params", m.params.clone()),
        ]
        .into_iter()
        .map(|(k, v): (&str, serde_json::Value)| (k.to_string(), v))
        .collect();
        write_tensor_file(
            path,
            metadata,
            &[
                ("observations", vec![t, o], TensorData::F32(&obs)),
                ("actions", vec![t, a], TensorData::F32(&actions)),
                ("rewards", vec![t], TensorData::F32(&rewards)),
                ("next_observations", vec![t, o], TensorData::F32(&next_obs)),
                ("terminals", vec![t], TensorData::U8(&terminals)),
                ("timeouts", vec![t], TensorData::U8(&timeouts)),
                ("episode_lengths", vec![n], TensorData::I64(&lengths)),
                ("episode_modes", vec![n], TensorData::I64(&modes)),
                ("episode_seeds", vec![n], TensorData::U64(&seeds)),
            ],
        )?;
        Ok(())
    }

    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let f = TensorFile::read(path)?;
        let p = f.path.clone();
        let bad = |reason: String| DatasetError::Invalid {
            path: p.clone(),
            reason,
        };
        if f.meta_str("format")? != DATASET_FORMAT {
            return Err(bad(format!(
                "not a dpail dataset (format '{}')",
                f.meta_str("format")?
            )));
        }
        let version = f.meta_u64("format_version")?;
        if version != u64::from(DATASET_VERSION) {
            return Err(bad(format!(
                "dataset format version {version}, this build reads version {DATASET_VERSION}"
            )));
        }
        let meta = DatasetMeta {
            env: f.meta_str("env")?.to_string(),
            obs_dim: f.meta_u64("obs_dim")? as usize,
            act_dim: f.meta_u64("act_dim")? as usize,
            seed: f.meta_u64("seed")?,
            generator: f.meta_str("generator")?.to_string(),
            dpail_version: f.meta_str("dpail_version")?.to_string(),
            params: f.meta("params")?.clone(),
        };
        let (o, a) = (meta.obs_dim, meta.act_dim);
        let (s_obs, obs) = f.f32("observations")?;
        let (s_act, actions) = f.f32("actions")?;
        let (_, rewards) = f.f32("rewards")?;
        let (s_next, next_obs) = f.f32("next_observations")?;
        let (_, terminals) = f.u8("terminals")?;
        let (_, timeouts) = f.u8("timeouts")?;
        let (_, lengths) = f.i64("episode_lengths")?;
        let (_, modes) = f.i64("episode_modes")?;
        let (_, seeds) = f.u64("episode_seeds")?;
        let t = rewards.len();
        if s_obs != [t, o]
            || s_next != [t, o]
            || s_act != [t, a]
            || terminals.len() != t
            || timeouts.len() != t
        {
            return Err(bad(format!(
                "tensor shapes do not agree with {t} transitions of obs {o} / action {a}"
            )));
        }
        if lengths.len() != modes.len() || lengths.len() != seeds.len() {
            return Err(bad("episode arrays differ in length".into()));
        }
        // Summed with overflow checks: crafted lengths could otherwise wrap around to `t`.
        let total = lengths.iter().try_fold(0usize, |acc, &l| {
            usize::try_from(l)
                .ok()
                .filter(|&l| l > 0)
                .and_then(|l| acc.checked_add(l))
        });
        if total != Some(t) {
            return Err(bad(format!(
                "episode lengths do not add up to {t} transitions"
            )));
        }
        let mut episodes = Vec::with_capacity(lengths.len());
        let mut start = 0usize;
        for ((&len, &mode), &seed) in lengths.iter().zip(&modes).zip(&seeds) {
            let (s, e) = (start, start + len as usize);
            if terminals[s..e - 1]
                .iter()
                .chain(&timeouts[s..e - 1])
                .any(|&f| f != 0)
            {
                return Err(bad(format!(
                    "an episode boundary inside the episode at transition {s}"
                )));
            }
            episodes.push(Episode {
                observations: obs[s * o..e * o].to_vec(),
                actions: actions[s * a..e * a].to_vec(),
                rewards: rewards[s..e].to_vec(),
                next_observations: next_obs[s * o..e * o].to_vec(),
                terminated: terminals[e - 1] != 0,
                truncated: timeouts[e - 1] != 0,
                mode: usize::try_from(mode).map_err(|_| bad("negative mode".into()))?,
                seed,
            });
            start = e;
        }
        let ds = Self { meta, episodes };
        ds.validate(&p)?;
        Ok(ds)
    }

    /// Reads a dataset and checks that it was made for `spec`'s environment.
    pub fn read_for_env(path: &Path, spec: &EnvSpec) -> Result<Self, DatasetError> {
        let ds = Self::read(path)?;
        let found = format!(
            "{} (obs {}, action {})",
            ds.meta.env, ds.meta.obs_dim, ds.meta.act_dim
        );
        let expected = format!(
            "{} (obs {}, action {})",
            spec.name, spec.obs_dim, spec.act_dim
        );
        if found != expected {
            return Err(DatasetError::Mismatch {
                path: path.display().to_string(),
                expected,
                found,
            });
        }
        Ok(ds)
    }
}
