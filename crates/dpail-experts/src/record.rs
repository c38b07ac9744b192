//! Recording demonstrations from experts: each mode's expert acts (plus the authors' Gaussian
//! action noise) for a number of episodes, and the executed actions are stored with the states
//! in the project's dataset format, with each mode's expert return and summed progress (the
//! paper's score normaliser) in the dataset's `params`.
//!
//! Any [`Demonstrator`] records: a trained SAC policy ([`ExpertPolicy`]) or the MPPI planner
//! ([`Mpc`]), which needs the simulator's state rather than the observation. A recording can
//! resume: [`record`] starts after the episodes it is given and reports each finished episode,
//! so a caller that saves them loses at most one episode to a stop.

use dpail_data::dataset::{Dataset, DatasetMeta, Episode};
use dpail_data::demos::expert_scores;
use dpail_env::{self as env, Env, EnvError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::mpc::{Mpc, MpcError};
use crate::sac::policy::ExpertPolicy;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    pub episodes_per_mode: usize,
    /// σ of the Gaussian noise added to the expert's action (the authors': 0.01); the noisy
    /// action, clipped to the bounds, is executed and recorded.
    pub action_noise: f64,
    /// Fixes every episode's reset and noise.
    pub seed: u64,
    /// Tries per episode: one that ends early (a fall) or, in AntGoal, does not end at its goal
    /// is recorded again from another reset, up to this many times, the last try kept
    /// whatever it did. Each try's seed says which try it is ([`attempt_seed`]), so the dataset shows how many
    /// episodes were recorded again. 1: every episode as it comes.
    pub max_attempts: usize,
    /// A try whose torso tilts further than this from upright (rad) at any step has failed
    /// like a fall and is recorded again (within `max_attempts`): an Ant that flips onto its
    /// back crawls on, and the environment does not end its episode. `None`: only falls.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_tilt: Option<f64>,
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            episodes_per_mode: 10,
            action_noise: 0.01,
            seed: 0,
            max_attempts: 1,
            max_tilt: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Mpc(#[from] MpcError),
    /// The episodes to resume from are not the start of this recording.
    #[error("cannot resume: {0}")]
    Resume(String),
    /// The caller's saving of the episodes recorded so far failed.
    #[error("saving the episodes recorded so far: {0}")]
    Save(#[source] Box<dyn std::error::Error + Send + Sync>),
}

/// An expert that acts for one mode.
pub trait Demonstrator {
    fn mode(&self) -> usize;
    /// A new episode begins from the reset with `seed`.
    fn begin_episode(&mut self, _seed: u64) {}
    /// The action for `env`'s current state, whose observation is `obs`.
    fn act(&mut self, env: &dyn Env, obs: &[f64]) -> Result<Vec<f64>, RecordError>;
}

impl Demonstrator for ExpertPolicy {
    fn mode(&self) -> usize {
        self.mode
    }
    fn act(&mut self, _env: &dyn Env, obs: &[f64]) -> Result<Vec<f64>, RecordError> {
        Ok(ExpertPolicy::act(self, obs))
    }
}

impl Demonstrator for Mpc {
    fn mode(&self) -> usize {
        Mpc::mode(self)
    }
    fn begin_episode(&mut self, seed: u64) {
        self.reset(seed);
    }
    fn act(&mut self, env: &dyn Env, _obs: &[f64]) -> Result<Vec<f64>, RecordError> {
        Ok(Mpc::act(self, &env.state())?)
    }
}

/// The reset seed of episode `e` of mode `mode`.
pub fn demo_seed(seed: u64, mode: usize, e: usize) -> u64 {
    seed.wrapping_mul(1_000_000)
        .wrapping_add(mode as u64 * 1000 + e as u64)
}

/// The seed's bits above this count the try ([`attempt_seed`]).
const ATTEMPT_SHIFT: u32 = 48;

/// The reset seed of try `attempt` (0: the first) of episode `e` of mode `mode`.
pub fn attempt_seed(seed: u64, mode: usize, e: usize, attempt: usize) -> u64 {
    demo_seed(seed, mode, e).wrapping_add((attempt as u64) << ATTEMPT_SHIFT)
}

/// Which try of its episode a recorded `seed` is, given the episode's first-try seed.
fn attempt_of(seed: u64, first: u64) -> Option<usize> {
    let d = seed.wrapping_sub(first);
    (d & ((1 << ATTEMPT_SHIFT) - 1) == 0).then_some((d >> ATTEMPT_SHIFT) as usize)
}

/// Why a try is recorded again.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Failure {
    /// The environment ended it early (a fall), not on a reached goal.
    Fell,
    /// The torso tilted past [`RecordConfig::max_tilt`].
    Flipped,
    /// A goal task's episode ran to its time limit and did not end at its goal (AntGoal's
    /// demonstrations walk to their goal and stay, as the authors' do).
    Missed,
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Fell => "ended early (a fall)",
            Self::Flipped => "tilted past max_tilt (flipped)",
            Self::Missed => "did not end at its goal",
        })
    }
}

/// How far a recording is, for progress displays.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RecordProgress {
    /// One environment step of the episode in progress.
    Step,
    /// An episode ended with this return; `done` episodes are recorded in all.
    Episode { done: usize, ret: f64 },
    /// Try `attempt` (0: the first) of an episode failed after `steps` steps and is recorded
    /// again.
    Retry {
        mode: usize,
        attempt: usize,
        steps: usize,
        ret: f64,
        why: Failure,
    },
}

/// Records `config.episodes_per_mode` episodes with each expert (in its own mode) in
/// `env_name`, after the `resume` episodes already recorded (a prefix of this very recording,
/// checked by mode and seed). `sources` describes each expert for the dataset's metadata, and
/// `generator` names the method (`sac-experts`, `mpc`). `on_episode` sees all episodes so far
/// after each new one (to save them).
#[allow(clippy::too_many_arguments)]
pub fn record<D: Demonstrator>(
    env_name: &str,
    experts: &mut [D],
    generator: &str,
    sources: Vec<serde_json::Value>,
    config: &RecordConfig,
    resume: Vec<Episode>,
    mut on_episode: impl FnMut(&[Episode]) -> Result<(), RecordError>,
    mut progress: impl FnMut(RecordProgress),
) -> Result<Dataset, RecordError> {
    let spec = env::spec_of(env_name)?;
    let noise = Normal::new(0.0, config.action_noise.max(0.0)).expect("finite σ");
    let plan: Vec<(usize, u64)> = experts
        .iter()
        .flat_map(|d| {
            let m = d.mode();
            (0..config.episodes_per_mode).map(move |e| (m, demo_seed(config.seed, m, e)))
        })
        .collect();
    if resume.len() > plan.len() {
        return Err(RecordError::Resume(format!(
            "{} episodes recorded, this recording has {}",
            resume.len(),
            plan.len()
        )));
    }
    let tries = config.max_attempts.max(1);
    if let Some((i, (ep, want))) = resume
        .iter()
        .zip(&plan)
        .enumerate()
        .find(|(_, (ep, want))| {
            ep.mode != want.0 || attempt_of(ep.seed, want.1).is_none_or(|a| a >= tries)
        })
    {
        return Err(RecordError::Resume(format!(
            "episode {i} has mode {} and seed {}, this recording's has mode {} and seed {} (or a retry's, up to {tries} tries)",
            ep.mode, ep.seed, want.0, want.1
        )));
    }
    // `resume` is checked to be the plan's first episodes: go on after them.
    let n = config.episodes_per_mode;
    let done = resume.len();
    let mut episodes = resume;
    // Tries `first..tries` of episode `e`, until one does not fail (the last is kept).
    let tries_from = |env: &mut dyn Env,
                      expert: &mut D,
                      e: usize,
                      first: usize,
                      progress: &mut dyn FnMut(RecordProgress)|
     -> Result<(Episode, f64), RecordError> {
        let mode = expert.mode();
        let mut attempt = first;
        loop {
            let seed = attempt_seed(config.seed, mode, e, attempt);
            let (ep, failed) =
                run_episode(env, expert, seed, &noise, config, &spec, &mut *progress)?;
            let ret: f64 = ep.rewards.iter().map(|&r| r as f64).sum();
            let Some(why) = failed.filter(|_| attempt + 1 < tries) else {
                return Ok((ep, ret));
            };
            progress(RecordProgress::Retry {
                mode,
                attempt,
                steps: ep.len(),
                ret,
                why,
            });
            attempt += 1;
        }
    };
    // A recording resumed with more tries than it had (or a tilt limit) redoes, in place,
    // each kept try that failed, from the next try on: the earlier tries are the same seeded
    // failures, so the dataset is the one a recording with these settings from the start
    // makes (where the earlier tries also fail the new test).
    for i in 0..done {
        let (mode, first) = plan[i];
        let kept = attempt_of(episodes[i].seed, first).unwrap_or(0);
        if kept + 1 >= tries || failure(&episodes[i], env_name, spec.obs_dim, config).is_none() {
            continue;
        }
        let expert = &mut experts[i / n];
        let mut env = env::make(env_name, Some(mode))?;
        let (ep, ret) = tries_from(env.as_mut(), expert, i % n, kept + 1, &mut progress)?;
        episodes[i] = ep;
        on_episode(&episodes)?;
        progress(RecordProgress::Episode { done, ret });
    }
    for (i, expert) in experts.iter_mut().enumerate() {
        if (i + 1) * n <= done {
            continue;
        }
        let mode = expert.mode();
        let mut env = env::make(env_name, Some(mode))?;
        for e in done.saturating_sub(i * n)..n {
            let (ep, ret) = tries_from(env.as_mut(), expert, e, 0, &mut progress)?;
            episodes.push(ep);
            on_episode(&episodes)?;
            progress(RecordProgress::Episode {
                done: episodes.len(),
                ret,
            });
        }
    }
    let mut ds = Dataset {
        meta: DatasetMeta {
            env: env_name.to_string(),
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            seed: config.seed,
            generator: generator.into(),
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
    if tries > 1 {
        // Tries before the kept one, per mode: the episodes that ended early and were redone.
        let mut retried = vec![0usize; spec.num_modes];
        for (ep, (_, first)) in ds.episodes.iter().zip(&plan) {
            retried[ep.mode] += attempt_of(ep.seed, *first).unwrap_or(0);
        }
        ds.meta.params["max_attempts"] = tries.into();
        ds.meta.params["early_ends_redone"] = retried.into();
    }
    if let Some(m) = config.max_tilt {
        ds.meta.params["max_tilt"] = m.into();
    }
    Ok(ds)
}

/// Why a recorded episode failed, if it did, by the test [`run_episode`] makes as it runs:
/// it ended early ([`ended_early`]), a goal task's did not end at its goal, or, with
/// `config.max_tilt`, some state's torso tilts past it.
fn failure(ep: &Episode, env_name: &str, obs_dim: usize, config: &RecordConfig) -> Option<Failure> {
    if ended_early(ep, env_name, obs_dim) {
        return Some(Failure::Fell);
    }
    if missed_goal(ep, env_name, obs_dim) {
        return Some(Failure::Missed);
    }
    let (kind, limit) = (env::LocomotionKind::by_name(env_name)?, config.max_tilt?);
    // The observation begins with qpos, whose first 7 entries are all the tilt reads.
    ep.next_observations
        .chunks_exact(obs_dim)
        .any(|s| {
            let q: [f64; 7] = std::array::from_fn(|k| s.get(k).map_or(0.0, |&v| f64::from(v)));
            kind.tilt(&q) > limit
        })
        .then_some(Failure::Flipped)
}

/// Whether a goal task's episode (AntGoal's) ran to its time limit and did not end within
/// `ANTGOAL_SUCCESS` of its goal: the authors' expert buffers walk to the goal and stay there.
fn missed_goal(ep: &Episode, env_name: &str, obs_dim: usize) -> bool {
    let Some(kind @ env::LocomotionKind::AntGoal) = env::LocomotionKind::by_name(env_name) else {
        return false;
    };
    if ep.terminated || !ep.truncated || ep.next_observations.len() < obs_dim {
        return false;
    }
    let last = &ep.next_observations[ep.next_observations.len() - obs_dim..];
    !within_goal(kind, last, ep.mode)
}

/// Whether the state `last` (float32, as stored) lies within `ANTGOAL_SUCCESS` of goal `mode`.
fn within_goal(kind: env::LocomotionKind, last: &[f32], mode: usize) -> bool {
    let at = kind.ground_position(&[f64::from(last[0]), f64::from(last[1])]);
    env::antgoal_goals().get(mode).is_some_and(|g| {
        ((at[0] - g[0]).powi(2) + (at[1] - g[1]).powi(2)).sqrt() < env::ANTGOAL_SUCCESS
    })
}

/// Whether a recorded episode ended early: terminated, and not on AntGoal's goal (within
/// `ANTGOAL_SUCCESS` of it at its last state: AntGoal's episodes ended at the goal when the
/// MPPI dataset was recorded; they now go on, as the authors' do).
fn ended_early(ep: &Episode, env_name: &str, obs_dim: usize) -> bool {
    if !ep.terminated || ep.next_observations.len() < obs_dim {
        return false;
    }
    match env::LocomotionKind::by_name(env_name) {
        Some(kind @ env::LocomotionKind::AntGoal) => {
            let last = &ep.next_observations[ep.next_observations.len() - obs_dim..];
            !within_goal(kind, last, ep.mode)
        }
        _ => true,
    }
}

/// One episode from the reset with `seed`; why it failed, if it did: it ended early (a fall,
/// not a goal), with `config.max_tilt` its torso tilted past that, or a goal task's ran out of
/// time away from its goal.
fn run_episode<D: Demonstrator>(
    env: &mut dyn Env,
    expert: &mut D,
    seed: u64,
    noise: &Normal<f64>,
    config: &RecordConfig,
    spec: &env::EnvSpec,
    progress: &mut dyn FnMut(RecordProgress),
) -> Result<(Episode, Option<Failure>), RecordError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut obs = env.reset(Some(seed));
    expert.begin_episode(seed);
    let mut ep = Episode::new(expert.mode(), seed);
    let mut flipped = false;
    loop {
        let action: Vec<f64> = expert
            .act(env, &obs)?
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
        progress(RecordProgress::Step);
        ep.push(&obs, &action, step.reward, &step.obs);
        flipped |= config.max_tilt.is_some_and(|m| step.info.tilt > m);
        if step.done() {
            ep.terminated = step.terminated;
            ep.truncated = step.truncated;
            // A goal task's try that ran out of time away from its goal (AntGoal's episodes go
            // on at the goal, so a truncated one that ends there arrived and stayed).
            let goal_task =
                env::LocomotionKind::by_name(&spec.name) == Some(env::LocomotionKind::AntGoal);
            let why = if step.terminated && !step.info.success {
                Some(Failure::Fell)
            } else if flipped {
                Some(Failure::Flipped)
            } else {
                (step.truncated && goal_task && !step.info.success).then_some(Failure::Missed)
            };
            return Ok((ep, why));
        }
        obs = step.obs;
    }
}
