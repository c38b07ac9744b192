//! A trained expert as a stand-alone policy: the SAC actor's deterministic action tanh(μ(s))
//! from the environment's observation, saved as a small safetensors file.

use std::path::Path;

use dpail_io::{Metadata, TensorData, TensorFile, TensorFileError, write_tensor_file};

use crate::sac::agent::deterministic_action;
use crate::sac::mlp::{Mlp, Tape};
use crate::symmetry;

pub const EXPERT_FORMAT: &str = "dpail-sac-expert";
pub const EXPERT_VERSION: u64 = 1;

/// Which observation coordinates the networks see. The locomotion observations keep the
/// root's x (and for Ant y) position, which grows without bound as the agent runs and tells a
/// directional expert nothing (gym's own observations leave it out); AntGoal keeps it, since
/// where the goal lies depends on it.
#[derive(Clone, Debug, PartialEq)]
pub struct InputMap {
    /// Leading coordinates dropped.
    pub skip: usize,
    pub obs_dim: usize,
}

impl InputMap {
    pub fn for_env(env: &str, obs_dim: usize) -> Self {
        let skip = match env {
            "halfcheetah-v3" | "walker2d-v3" => 1,
            "ant-v3" => 2,
            _ => 0,
        };
        Self { skip, obs_dim }
    }

    pub fn dim(&self) -> usize {
        self.obs_dim - self.skip
    }

    pub fn apply(&self, obs: &[f64]) -> Vec<f32> {
        obs[self.skip..].iter().map(|&v| v as f32).collect()
    }

    /// [`Self::apply`] on an observation stored in float32 (a dataset's).
    pub fn apply_f32<'a>(&self, obs: &'a [f32]) -> &'a [f32] {
        &obs[self.skip..]
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExpertFileError {
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
}

/// The deterministic actor of one mode's expert.
#[derive(Clone, Debug)]
pub struct ExpertPolicy {
    pub actor: Mlp,
    pub input: InputMap,
    pub env: String,
    /// The mode this policy acts for.
    pub mode: usize,
    /// Quarter turns between this mode's frame and the one the actor was trained in (Ant and
    /// AntGoal, [`crate::symmetry`]); 0: the actor was trained for `mode` itself.
    pub turns: usize,
    tape: Tape,
}

impl ExpertPolicy {
    pub fn new(actor: Mlp, input: InputMap, env: String, mode: usize) -> Self {
        Self {
            actor,
            input,
            env,
            mode,
            turns: 0,
            tape: Tape::default(),
        }
    }

    /// This expert acting for `mode` through the Ant's symmetry: refused unless `mode` lies
    /// in the orbit of the mode the actor was trained for.
    pub fn for_mode(mut self, mode: usize) -> Result<Self, String> {
        if mode == self.mode {
            return Ok(self);
        }
        let (Some((a, t_from)), Some((b, t_to))) = (
            symmetry::orbit(&self.env, self.mode),
            symmetry::orbit(&self.env, mode),
        ) else {
            return Err(format!(
                "{}: no symmetry maps mode {} to mode {mode}",
                self.env, self.mode
            ));
        };
        if a != b {
            return Err(format!(
                "{}: modes {} and {mode} lie in different orbits of the quarter turn",
                self.env, self.mode
            ));
        }
        // The actor's own frame lies t_from − turns along the orbit; mode is t_to along it.
        self.turns = (t_to + 4 - t_from + self.turns) % 4;
        self.mode = mode;
        Ok(self)
    }

    pub fn act_dim(&self) -> usize {
        self.actor.output_dim() / 2
    }

    /// tanh(μ(s)) for one observation as the environment gives it.
    pub fn act(&mut self, obs: &[f64]) -> Vec<f64> {
        let turned;
        let obs = if self.turns > 0 {
            turned = symmetry::turn_obs(obs, self.turns);
            &turned
        } else {
            obs
        };
        let x = self.input.apply(obs);
        let a: Vec<f64> = deterministic_action(&self.actor, &x, self.act_dim(), &mut self.tape)
            .into_iter()
            .map(|a| a as f64)
            .collect();
        symmetry::unturn_action(&a, self.turns)
    }

    /// Writes the policy with `extra` metadata (training step, evaluation) atomically.
    pub fn save(&self, path: &Path, mut extra: Metadata) -> Result<(), TensorFileError> {
        extra.insert("format".into(), EXPERT_FORMAT.into());
        extra.insert("version".into(), EXPERT_VERSION.into());
        extra.insert("env".into(), self.env.clone().into());
        extra.insert("mode".into(), self.mode.into());
        extra.insert("turns".into(), self.turns.into());
        extra.insert("sizes".into(), self.actor.sizes().to_vec().into());
        extra.insert("obs_skip".into(), self.input.skip.into());
        extra.insert("obs_dim".into(), self.input.obs_dim.into());
        let p = &self.actor.params;
        write_tensor_file(path, extra, &[("actor", vec![p.len()], TensorData::F32(p))])
    }

    /// Reads a policy written by [`Self::save`], with its metadata.
    pub fn load(path: &Path) -> Result<(Self, Metadata), ExpertFileError> {
        let f = TensorFile::read(path)?;
        let bad = |reason: String| ExpertFileError::Invalid {
            path: path.display().to_string(),
            reason,
        };
        if f.meta_str("format")? != EXPERT_FORMAT {
            return Err(bad(format!("not a {EXPERT_FORMAT} file")));
        }
        if f.meta_u64("version")? != EXPERT_VERSION {
            return Err(bad(format!("version is not {EXPERT_VERSION}")));
        }
        let sizes: Vec<usize> = f
            .meta("sizes")?
            .as_array()
            .and_then(|a| a.iter().map(|v| v.as_u64().map(|u| u as usize)).collect())
            .ok_or_else(|| bad("sizes is not a list of counts".into()))?;
        if sizes.len() < 2 || sizes.contains(&0) || !sizes[sizes.len() - 1].is_multiple_of(2) {
            return Err(bad(format!("sizes {sizes:?} are not an actor's")));
        }
        let (_, params) = f.f32("actor")?;
        let actor = Mlp::from_params(&sizes, params).map_err(bad)?;
        let input = InputMap {
            skip: f.meta_u64("obs_skip")? as usize,
            obs_dim: f.meta_u64("obs_dim")? as usize,
        };
        if input.dim() + input.skip != input.obs_dim || input.dim() != sizes[0] {
            return Err(bad("obs_skip/obs_dim do not match the actor's input".into()));
        }
        let env = f.meta_str("env")?.to_string();
        let mode = f.meta_u64("mode")? as usize;
        let mut policy = Self::new(actor, input, env, mode);
        policy.turns = f.meta("turns").ok().and_then(|v| v.as_u64()).unwrap_or(0) as usize % 4;
        Ok((policy, f.metadata.clone()))
    }
}
