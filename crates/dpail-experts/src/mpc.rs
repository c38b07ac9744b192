//! Sampling-based model-predictive control on the simulator itself (MPPI, Williams et al. 2017):
//! the expert method for the modes SAC does not master within this machine's budget. At every
//! step it rolls `samples` perturbed copies of its current plan `horizon` steps ahead in copies
//! of the environment started from the true state, scores each by the mode's reward (a fall,
//! or a tilt past `max_tilt`, costs `fall_penalty`; reaching an AntGoal goal earns
//! `success_bonus`), and moves the plan to
//! the exp-weighted mean of the samples; the plan's first action is executed and the plan shifts
//! by one step. The simulator is the model, so nothing is learned and nothing is approximate:
//! the expert is as good as its search.

use dpail_env::{self as env, Env, EnvError, SimState};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The planner's settings (`[mpc]` in an expert config, each overridable with `--set`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcConfig {
    /// Steps each sample looks ahead.
    pub horizon: usize,
    /// Perturbed plans scored per iteration (the first is the plan itself, unperturbed).
    pub samples: usize,
    /// Re-weighting rounds per executed step.
    pub iterations: usize,
    /// σ of the perturbation of every action coordinate.
    pub noise_std: f64,
    /// Correlation of a perturbation between consecutive steps (0: white; near 1: smooth).
    pub noise_smoothing: f64,
    /// MPPI's λ relative to the spread of the samples' scores: weights are
    /// exp((score − best) / (temperature · (best − worst))).
    pub temperature: f64,
    /// Discount inside the horizon.
    pub gamma: f64,
    /// Subtracted, undiscounted, from a sample's score when it ends unhealthy (a fall): a fall
    /// anywhere in the horizon costs what the rest of the episode would have paid.
    pub fall_penalty: f64,
    /// Added when it ends by reaching its goal (AntGoal).
    pub success_bonus: f64,
    /// The most progress per step (the mode's velocity) the planner is paid for; unset: no
    /// limit. A walker that plans for ever more speed ends up falling, so its planner is paid
    /// for a steady pace; the recorded rewards are the environment's own.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub progress_cap: Option<f64>,
    /// A sample whose torso tilts further than this from upright (rad, `Info::tilt`) counts as
    /// fallen; unset: only the environment's own termination. The Ant's episodes end only on
    /// its height, so a planner that may tumble learns to run on its back (its legs still
    /// push it along); this keeps it on its feet.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_tilt: Option<f64>,
    /// Fixes the perturbations (with the episode's reset seed).
    pub seed: u64,
}

impl Default for MpcConfig {
    fn default() -> Self {
        Self {
            horizon: 30,
            samples: 64,
            iterations: 1,
            noise_std: 0.3,
            noise_smoothing: 0.5,
            temperature: 0.1,
            gamma: 0.99,
            fall_penalty: 1000.0,
            success_bonus: 100.0,
            progress_cap: None,
            max_tilt: None,
            seed: 0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("mpc.{key} = {value}: {reason}")]
    BadConfig {
        key: &'static str,
        value: String,
        reason: &'static str,
    },
}

impl MpcConfig {
    /// The settings measured to work per environment (docs/results.md): a walker must look
    /// 0.64 s ahead (80 steps of 8 ms) to see a fall coming, with smooth perturbations, and
    /// keeps a steady pace; the Ant looks 1.5 s ahead at 2.5 m/s and stays on its feet (its
    /// AntGoal progress is 10·Δdistance a step of 0.05 s, so 1.25 is the same 2.5 m/s).
    pub fn for_env(env: &str) -> Self {
        let ant = Self {
            horizon: 30,
            samples: 32,
            noise_smoothing: 0.8,
            progress_cap: Some(2.5),
            max_tilt: Some(0.8),
            ..Self::default()
        };
        match env {
            "walker2d-v3" => Self {
                horizon: 80,
                samples: 32,
                noise_smoothing: 0.8,
                progress_cap: Some(3.2),
                ..Self::default()
            },
            "ant-v3" => ant,
            "antgoal-v3" => Self {
                progress_cap: Some(1.25),
                ..ant
            },
            _ => Self::default(),
        }
    }

    pub fn validate(&self) -> Result<(), MpcError> {
        let bad = |key, value: String, reason| Err(MpcError::BadConfig { key, value, reason });
        if self.horizon == 0 {
            return bad("horizon", self.horizon.to_string(), "must be at least 1");
        }
        if self.samples < 2 {
            return bad("samples", self.samples.to_string(), "must be at least 2");
        }
        if self.iterations == 0 {
            return bad(
                "iterations",
                self.iterations.to_string(),
                "must be at least 1",
            );
        }
        if !(self.noise_std.is_finite() && self.noise_std > 0.0) {
            return bad("noise_std", self.noise_std.to_string(), "must be positive");
        }
        if !(0.0..1.0).contains(&self.noise_smoothing) {
            return bad(
                "noise_smoothing",
                self.noise_smoothing.to_string(),
                "must lie in [0, 1)",
            );
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return bad(
                "temperature",
                self.temperature.to_string(),
                "must be positive",
            );
        }
        if let Some(cap) = self.progress_cap
            && !cap.is_finite()
        {
            return bad(
                "progress_cap",
                cap.to_string(),
                "must be finite (leave it unset for none)",
            );
        }
        if let Some(m) = self.max_tilt
            && !(m.is_finite() && m > 0.0)
        {
            return bad(
                "max_tilt",
                m.to_string(),
                "must be positive (leave it unset for none)",
            );
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return bad("gamma", self.gamma.to_string(), "must lie in (0, 1]");
        }
        Ok(())
    }
}

/// One mode's MPPI expert: `samples` environments of its own to roll out in.
pub struct Mpc {
    config: MpcConfig,
    env_name: String,
    mode: usize,
    act_dim: usize,
    rollouts: Vec<Box<dyn Env>>,
    /// The plan: `horizon` actions, row-major.
    plan: Vec<f64>,
    rng: ChaCha8Rng,
}

impl Mpc {
    pub fn new(env_name: &str, mode: usize, config: MpcConfig) -> Result<Self, MpcError> {
        config.validate()?;
        let rollouts = (0..config.samples)
            .map(|_| env::make(env_name, Some(mode)))
            .collect::<Result<Vec<_>, _>>()?;
        let act_dim = rollouts[0].spec().act_dim;
        Ok(Self {
            plan: vec![0.0; config.horizon * act_dim],
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            config,
            env_name: env_name.to_string(),
            mode,
            act_dim,
            rollouts,
        })
    }

    pub fn mode(&self) -> usize {
        self.mode
    }

    pub fn env_name(&self) -> &str {
        &self.env_name
    }

    pub fn config(&self) -> &MpcConfig {
        &self.config
    }

    /// A fresh plan and perturbation stream for an episode whose reset used `seed`.
    pub fn reset(&mut self, seed: u64) {
        self.plan.iter_mut().for_each(|a| *a = 0.0);
        self.rng = ChaCha8Rng::seed_from_u64(self.config.seed ^ seed.wrapping_mul(0x9E37_79B9));
    }

    /// The action to execute in `state`; the plan then moves on by one step.
    pub fn act(&mut self, state: &SimState) -> Result<Vec<f64>, MpcError> {
        let (h, d, k) = (self.config.horizon, self.act_dim, self.config.samples);
        let normal = Normal::new(0.0, 1.0).expect("unit normal");
        let beta = self.config.noise_smoothing;
        let fresh = (1.0 - beta * beta).sqrt();
        for _ in 0..self.config.iterations {
            // Sample 0 keeps the plan; the others perturb it with noise correlated in time.
            let mut candidates = vec![0.0; k * h * d];
            for (s, cand) in candidates.chunks_mut(h * d).enumerate() {
                let mut eps = vec![0.0; d];
                for t in 0..h {
                    for j in 0..d {
                        let n = if s == 0 {
                            0.0
                        } else {
                            self.config.noise_std * normal.sample(&mut self.rng)
                        };
                        eps[j] = if t == 0 { n } else { beta * eps[j] + fresh * n };
                        cand[t * d + j] = (self.plan[t * d + j] + eps[j]).clamp(-1.0, 1.0);
                    }
                }
            }
            let cfg = &self.config;
            let scores: Vec<Score> = self
                .rollouts
                .par_iter_mut()
                .zip(candidates.par_chunks(h * d))
                .map(|(env, cand)| score(env.as_mut(), state, cand, d, cfg))
                .collect::<Result<_, _>>()?;
            // λ follows the spread of the samples that stay healthy, so that one fallen sample
            // does not flatten the weights of all the others (its own weight is then ~0).
            let all: Vec<f64> = scores.iter().map(|s| s.value).collect();
            let healthy: Vec<f64> = scores.iter().filter(|s| !s.fell).map(|s| s.value).collect();
            let spread = if healthy.len() >= 2 { &healthy } else { &all };
            let best = all.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let worst = spread.iter().cloned().fold(f64::INFINITY, f64::min);
            let lambda = cfg.temperature * (best - worst).max(1e-9);
            let weights: Vec<f64> = scores
                .iter()
                .map(|s| ((s.value - best) / lambda).exp())
                .collect();
            let total: f64 = weights.iter().sum();
            self.plan.iter_mut().for_each(|a| *a = 0.0);
            for (w, cand) in weights.iter().zip(candidates.chunks(h * d)) {
                for (p, c) in self.plan.iter_mut().zip(cand) {
                    *p += w / total * c;
                }
            }
        }
        let action = self.plan[..d].to_vec();
        self.plan.copy_within(d.., 0);
        // The plan's tail repeats its last action until the next step refines it.
        let last = (h - 1) * d;
        if h > 1 {
            let tail = self.plan[last - d..last].to_vec();
            self.plan[last..].copy_from_slice(&tail);
        }
        Ok(action)
    }
}

/// A candidate plan's discounted reward over the horizon, with the fall penalty or success
/// bonus added at its end.
struct Score {
    value: f64,
    fell: bool,
}

/// The score of one candidate plan rolled out from `state`.
fn score(
    env: &mut dyn Env,
    state: &SimState,
    plan: &[f64],
    d: usize,
    cfg: &MpcConfig,
) -> Result<Score, EnvError> {
    env.set_state(state)?;
    let mut value = 0.0;
    let mut discount = 1.0;
    for action in plan.chunks(d) {
        let step = env.step(action)?;
        let mut reward = step.reward;
        if let Some(cap) = cfg.progress_cap {
            let progress = step
                .info
                .mode_progress
                .get(env.mode())
                .copied()
                .unwrap_or(0.0);
            reward -= progress - progress.min(cap);
        }
        value += discount * reward;
        let tipped = cfg.max_tilt.is_some_and(|m| step.info.tilt > m);
        if step.terminated || tipped {
            if step.info.success {
                value += discount * cfg.success_bonus;
                break;
            }
            return Ok(Score {
                value: value - cfg.fall_penalty,
                fell: true,
            });
        }
        if step.truncated {
            break;
        }
        discount *= cfg.gamma;
    }
    Ok(Score { value, fell: false })
}
