//! Recording demonstrations from trained experts: each mode's expert acts (deterministically,
//! plus the authors' Gaussian action noise) for a number of episodes, and the executed actions
//! are stored with the states in the project's dataset format, with each mode's expert return
//! and summed progress (the paper's score normaliser) in the dataset's `params`.

use dpail_data::dataset::{Dataset, DatasetMeta, Episode};
use dpail_data::demos::expert_scores;
use dpail_env::{self as env, EnvError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::expert::ExpertPolicy;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    pub episodes_per_mode: usize,
    /// σ of the Gaussian noise added to the expert's action (the authors': 0.01); the noisy
    /// action, clipped to the bounds, is executed and recorded.
    pub action_noise: f64,
    /// Fixes every episode's reset and noise.
    pub seed: u64,
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            episodes_per_mode: 10,
            action_noise: 0.01,
            seed: 0,
        }
    }
}

/// The reset seed of episode `e` of mode `mode`.
pub fn demo_seed(seed: u64, mode: usize, e: usize) -> u64 {
    seed.wrapping_mul(1_000_000)
        .wrapping_add(mode as u64 * 1000 + e as u64)
}

/// Records `config.episodes_per_mode` episodes with each expert (in its own mode) in `env`.
/// `sources` describes each expert (file, training step) for the dataset's metadata.
pub fn record(
    env_name: &str,
    experts: &mut [ExpertPolicy],
    sources: Vec<serde_json::Value>,
    config: &RecordConfig,
    mut progress: impl FnMut(usize),
) -> Result<Dataset, EnvError> {
    let spec = env::spec_of(env_name)?;
    let noise = Normal::new(0.0, config.action_noise.max(0.0)).expect("finite σ");
    let mut episodes = Vec::new();
    for policy in experts.iter_mut() {
        let mode = policy.mode;
        let mut env = env::make(env_name, Some(mode))?;
        for e in 0..config.episodes_per_mode {
            let seed = demo_seed(config.seed, mode, e);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut obs = env.reset(Some(seed));
            let mut ep = Episode {
                observations: Vec::new(),
                actions: Vec::new(),
                rewards: Vec::new(),
                next_observations: Vec::new(),
                terminated: false,
                truncated: false,
                mode,
                seed,
            };
            loop {
                let action: Vec<f64> = policy
                    .act(&obs)
                    .into_iter()
                    .map(|a| {
                        let n = if config.action_noise > 0.0 {
                            noise.sample(&mut rng)
                        } else {
                            0.0
                        };
                        (a + n).clamp(spec.act_low, spec.act_high)
                    })
                    .collect();
                let step = env.step(&action)?;
                ep.observations.extend(obs.iter().map(|&v| v as f32));
                ep.actions.extend(action.iter().map(|&v| v as f32));
                ep.rewards.push(step.reward as f32);
                ep.next_observations
                    .extend(step.obs.iter().map(|&v| v as f32));
                if step.done() {
                    ep.terminated = step.terminated;
                    ep.truncated = step.truncated;
                    break;
                }
                obs = step.obs;
            }
            episodes.push(ep);
            progress(1);
        }
    }
    let mut ds = Dataset {
        meta: DatasetMeta {
            env: env_name.to_string(),
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            seed: config.seed,
            generator: "sac-experts".into(),
            dpail_version: env!("CARGO_PKG_VERSION").into(),
            params: serde_json::json!({
                "episodes_per_mode": config.episodes_per_mode,
                "action_noise": config.action_noise,
                "experts": sources,
            }),
        },
        episodes,
    };
    let (ret, prog) = expert_scores(&ds, spec.num_modes, spec.dt);
    ds.meta.params["expert_return"] = ret.into();
    ds.meta.params["expert_progress"] = prog.into();
    Ok(ds)
}
