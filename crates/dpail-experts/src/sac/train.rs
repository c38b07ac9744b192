//! Training one mode's expert: SAC in one locomotion environment under that mode's reward,
//! with exact resumption. A run folder holds
//!
//! - `config.toml`: the [expert] and [sac] sections the run was started with;
//! - `checkpoint.safetensors`: everything the next step depends on (networks, optimisers,
//!   temperature, the replay memory, the noise stream, the step and episode counters), written
//!   atomically at the first episode end after every `save_every` steps, so that a resumed run
//!   takes the same next step as one never stopped;
//! - `metrics.jsonl`: one line per episode, per 1000 updates (means) and per evaluation;
//! - `expert.safetensors`: the actor with the best evaluation so far, and
//!   `actors/step-N.safetensors` the actor at every evaluation.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use dpail_env::{self as env, Env, EnvError};
use dpail_io::{
    Metadata, RngState, TensorData, TensorFile, TensorFileError, append_json_line, atomic_write,
    write_tensor_file,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::sac::agent::{Sac, SacConfig, UpdateStats};
use crate::sac::mlp::Mlp;
use crate::sac::policy::{ExpertPolicy, InputMap};
use crate::sac::replay::{Replay, Sampled};

pub const CHECKPOINT_FORMAT: &str = "dpail-sac-checkpoint";
pub const CHECKPOINT_VERSION: u64 = 1;
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
pub const EXPERT_FILE: &str = "expert.safetensors";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const CONFIG_FILE: &str = "config.toml";

/// What one expert run trains on and how long.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    pub env: String,
    /// The mode whose reward is maximised (direction or goal).
    pub mode: usize,
    /// Fixes the networks' initialisation, the noise, and every training episode's reset.
    pub seed: u64,
    /// Environment steps in all (one update per step after `random_steps`).
    pub steps: u64,
    /// Uniformly random actions first, and no updates, for this many steps.
    pub random_steps: u64,
    pub replay_capacity: usize,
    /// Checkpoint at the first episode end after this many steps since the last one.
    pub save_every: u64,
    /// Evaluate the deterministic actor (tanh μ) every this many steps.
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// A demonstration dataset (the `dpail demos` format) whose episodes of this mode fill a
    /// second, fixed replay memory; every batch then draws `demo_fraction` of its rows from it
    /// and the rest from the run's own (the symmetric sampling of RLPD, Ball et al. 2023). A
    /// planner's demonstrations show the critics high-return transitions long before the
    /// actor finds them, while the expert trained stays a policy of the state. Empty: none.
    pub demos: String,
    pub demo_fraction: f64,
    /// Taken off the reward of a step that ends the episode by falling (termination without
    /// AntGoal's success), in what the agent learns from only: the recorded and evaluated
    /// returns stay the environment's. The DPAIL authors' Walker2d pays −100 instead of the
    /// healthy +1 on that step (101 here), which teaches their experts not to fall.
    pub fall_penalty: f64,
}

impl ExpertConfig {
    /// The reward the agent learns from for a step the environment paid `reward`:
    /// `fall_penalty` less where the step fell.
    pub fn learned_reward(&self, reward: f64, fell: bool) -> f64 {
        if fell {
            reward - self.fall_penalty
        } else {
            reward
        }
    }
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            env: "halfcheetah-v3".into(),
            mode: 0,
            seed: 0,
            steps: 1_000_000,
            random_steps: 10_000,
            replay_capacity: 1_000_000,
            save_every: 20_000,
            eval_every: 10_000,
            eval_episodes: 5,
            demos: String::new(),
            demo_fraction: 0.5,
            fall_penalty: 0.0,
        }
    }
}

/// The run's whole configuration, as `config.toml` stores it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertRunConfig {
    pub expert: ExpertConfig,
    pub sac: SacConfig,
}

impl ExpertRunConfig {
    /// Parses TOML and applies `section.key=value` overrides.
    pub fn from_toml(text: &str, overrides: &[String]) -> Result<Self, ExpertError> {
        let mut table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ExpertError::Config(e.to_string()))?;
        for o in overrides {
            dpail_config::apply_override(&mut table, o)
                .map_err(|e| ExpertError::Config(e.to_string()))?;
        }
        let cfg: Self = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| ExpertError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ExpertError> {
        self.sac.validate().map_err(ExpertError::Config)?;
        let e = &self.expert;
        let spec = env::spec_of(&e.env)?;
        if e.mode >= spec.num_modes {
            return Err(EnvError::BadMode {
                env: e.env.clone(),
                mode: e.mode,
                num_modes: spec.num_modes,
            }
            .into());
        }
        if e.replay_capacity == 0 || e.save_every == 0 || e.eval_every == 0 {
            return Err(ExpertError::Config(
                "[expert] replay_capacity, save_every and eval_every must be positive".into(),
            ));
        }
        if !(e.fall_penalty.is_finite() && e.fall_penalty >= 0.0) {
            return Err(ExpertError::Config(format!(
                "[expert] fall_penalty {} must be finite and ≥ 0",
                e.fall_penalty
            )));
        }
        if !(0.0..1.0).contains(&e.demo_fraction) {
            return Err(ExpertError::Config(format!(
                "[expert] demo_fraction {} must be in [0, 1)",
                e.demo_fraction
            )));
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Whether `self` continues the run `other` describes: equal but for how long it runs and
    /// how often it saves and evaluates (the only fields a resumed run may change).
    pub fn same_run_as(&self, other: &Self) -> bool {
        let mut a = self.clone();
        a.expert.steps = other.expert.steps;
        a.expert.save_every = other.expert.save_every;
        a.expert.eval_every = other.expert.eval_every;
        a.expert.eval_episodes = other.expert.eval_episodes;
        a == *other
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExpertError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error(transparent)]
    Demos(#[from] dpail_data::DatasetError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
    #[error("{0}: no checkpoint to resume from")]
    NoCheckpoint(String),
    #[error("{0} already holds a run (resume it with --resume, or use another folder)")]
    Exists(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ExpertError + '_ {
    move |source| ExpertError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The reset seed of training episode `k`: distinct per (seed, episode) for runs of under a
/// million episodes.
pub fn episode_seed(seed: u64, k: u64) -> u64 {
    seed.wrapping_mul(1_000_000).wrapping_add(k)
}

/// Evaluation episodes reset from seeds no training episode of seed < 1000 uses.
pub const EVAL_SEED_BASE: u64 = 1_000_000_000_000;

/// What an evaluation of the deterministic actor measured (means over its episodes).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    pub returns: Vec<f64>,
    pub return_mean: f64,
    /// Σ over steps of the mode's progress term (the authors' expert score).
    pub progress_mean: f64,
    /// Metres moved along the mode's direction (progress × dt summed).
    pub displacement_mean: f64,
    /// Episodes ended by termination (unhealthy, or AntGoal's success) before the time limit.
    pub terminated: usize,
    /// Episodes that reached their goal (AntGoal).
    pub successes: usize,
}

/// Runs `episodes` deterministic episodes of `policy` in `env` from the evaluation seeds.
pub fn evaluate(
    policy: &mut ExpertPolicy,
    env: &mut dyn Env,
    episodes: usize,
) -> Result<EvalResult, EnvError> {
    let mode = env.mode();
    let dt = env.spec().dt;
    let mut r = EvalResult::default();
    for k in 0..episodes {
        let mut obs = env.reset(Some(EVAL_SEED_BASE + k as u64));
        let (mut ret, mut progress) = (0.0, 0.0);
        loop {
            let step = env.step(&policy.act(&obs))?;
            ret += step.reward;
            progress += step.info.mode_progress.get(mode).copied().unwrap_or(0.0);
            r.successes += step.info.success as usize;
            if step.done() {
                r.terminated += step.terminated as usize;
                break;
            }
            obs = step.obs;
        }
        r.returns.push(ret);
        r.progress_mean += progress / episodes as f64;
        r.displacement_mean += progress * dt / episodes as f64;
    }
    r.return_mean = r.returns.iter().sum::<f64>() / episodes.max(1) as f64;
    Ok(r)
}

/// What a progress display shows.
#[derive(Clone, Debug, Default)]
pub struct Progress {
    pub step: u64,
    pub total: u64,
    pub episode: u64,
    pub last_return: Option<f64>,
    pub last_eval: Option<f64>,
    /// Environment steps (with their updates) per second over the last stretch.
    pub steps_per_s: f64,
}

/// One expert's training: environment, agent, replay and counters.
pub struct ExpertRun {
    pub config: ExpertRunConfig,
    dir: PathBuf,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
    input: InputMap,
    pub sac: Sac,
    replay: Replay,
    /// The demonstrations of `expert.demos` (never written to: rebuilt from the file on resume).
    demos: Option<Replay>,
    rng: ChaCha8Rng,
    /// Steps and episodes completed.
    pub step: u64,
    pub episode: u64,
    best_eval: f64,
    last_save: u64,
    wall_before: f64,
    started: Instant,
    obs: Vec<f64>,
    ep_return: f64,
    ep_progress: f64,
    ep_len: u64,
    stats: (UpdateStats, u64),
    sampled: Sampled,
}

impl ExpertRun {
    /// A new run in `dir` (created; refused if it already holds a checkpoint).
    pub fn create(config: ExpertRunConfig, dir: &Path) -> Result<Self, ExpertError> {
        let e = &config.expert;
        let env = env::make(&e.env, Some(e.mode))?;
        let eval_env = env::make(&e.env, Some(e.mode))?;
        Self::with_envs(config, dir, env, eval_env)
    }

    /// A new run on the given environments (tests bring small ones of their own).
    pub fn with_envs(
        config: ExpertRunConfig,
        dir: &Path,
        env: Box<dyn Env>,
        eval_env: Box<dyn Env>,
    ) -> Result<Self, ExpertError> {
        config.sac.validate().map_err(ExpertError::Config)?;
        if dir.join(CHECKPOINT_FILE).exists() {
            return Err(ExpertError::Exists(dir.display().to_string()));
        }
        // Everything that can refuse the run comes before the folder is touched.
        let mut run = Self::fresh(config, dir, env, eval_env);
        run.load_demos()?;
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let cfg_path = dir.join(CONFIG_FILE);
        atomic_write(&cfg_path, run.config.to_toml().as_bytes()).map_err(io_err(&cfg_path))?;
        let metrics = dir.join(METRICS_FILE);
        if metrics.exists() {
            std::fs::remove_file(&metrics).map_err(io_err(&metrics))?;
        }
        run.obs = run.env.reset(Some(episode_seed(run.config.expert.seed, 0)));
        Ok(run)
    }

    fn fresh(
        config: ExpertRunConfig,
        dir: &Path,
        env: Box<dyn Env>,
        eval_env: Box<dyn Env>,
    ) -> Self {
        let input = InputMap::for_env(&env.spec().name, env.spec().obs_dim);
        let act_dim = env.spec().act_dim;
        let mut rng = ChaCha8Rng::seed_from_u64(config.expert.seed);
        let sac = Sac::new(config.sac.clone(), input.dim(), act_dim, &mut rng);
        let replay = Replay::new(config.expert.replay_capacity, input.dim(), act_dim);
        Self {
            dir: dir.to_path_buf(),
            env,
            eval_env,
            input,
            sac,
            replay,
            demos: None,
            rng,
            step: 0,
            episode: 0,
            best_eval: f64::NEG_INFINITY,
            last_save: 0,
            wall_before: 0.0,
            started: Instant::now(),
            obs: Vec::new(),
            ep_return: 0.0,
            ep_progress: 0.0,
            ep_len: 0,
            stats: (UpdateStats::default(), 0),
            sampled: Sampled::default(),
            config,
        }
    }

    /// Reopens the run in `dir` at its checkpoint; `overrides` may change only how long it
    /// runs and how often it saves and evaluates.
    pub fn resume(dir: &Path, overrides: &[String]) -> Result<Self, ExpertError> {
        let cfg_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&cfg_path).map_err(io_err(&cfg_path))?;
        let stored = ExpertRunConfig::from_toml(&text, &[])?;
        let config = ExpertRunConfig::from_toml(&text, overrides)?;
        if !config.same_run_as(&stored) {
            return Err(ExpertError::Config(
                "a resumed run can change only expert.steps, save_every, eval_every and eval_episodes"
                    .into(),
            ));
        }
        let e = &config.expert;
        let env = env::make(&e.env, Some(e.mode))?;
        let eval_env = env::make(&e.env, Some(e.mode))?;
        Self::resume_with_envs(config, dir, env, eval_env)
    }

    /// [`Self::resume`] on the given environments, with the config already settled.
    pub fn resume_with_envs(
        config: ExpertRunConfig,
        dir: &Path,
        env: Box<dyn Env>,
        eval_env: Box<dyn Env>,
    ) -> Result<Self, ExpertError> {
        let path = dir.join(CHECKPOINT_FILE);
        if !path.exists() {
            return Err(ExpertError::NoCheckpoint(dir.display().to_string()));
        }
        let mut run = Self::fresh(config, dir, env, eval_env);
        run.load_demos()?;
        run.load_checkpoint(&path)?;
        let cfg_path = dir.join(CONFIG_FILE);
        atomic_write(&cfg_path, run.config.to_toml().as_bytes()).map_err(io_err(&cfg_path))?;
        run.obs = run
            .env
            .reset(Some(episode_seed(run.config.expert.seed, run.episode)));
        // Lines written after the checkpoint belong to steps the resumed run takes again.
        truncate_metrics(&dir.join(METRICS_FILE), run.step)?;
        Ok(run)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The run's own replay memory (with the rewards it learns from).
    pub fn replay(&self) -> &Replay {
        &self.replay
    }

    /// Transitions in the demonstration memory (0 without `expert.demos`).
    pub fn demo_transitions(&self) -> usize {
        self.demos.as_ref().map_or(0, |d| d.len)
    }

    /// Fills the demonstration memory from `expert.demos`: every transition of the episodes
    /// recorded for this run's mode, with their recorded rewards (the environment's, under
    /// that mode) and a terminal flag on an episode's last step only if it ended by
    /// termination.
    fn load_demos(&mut self) -> Result<(), ExpertError> {
        let e = &self.config.expert;
        if e.demos.is_empty() {
            return Ok(());
        }
        let path = Path::new(&e.demos);
        let data = dpail_data::Dataset::read_for_env(path, self.env.spec())?;
        let (od, ad) = (data.meta.obs_dim, data.meta.act_dim);
        let episodes: Vec<_> = data
            .episodes
            .iter()
            .filter(|ep| ep.mode == e.mode)
            .collect();
        let rows: usize = episodes.iter().map(|ep| ep.len()).sum();
        if rows == 0 {
            return Err(ExpertError::Invalid {
                path: e.demos.clone(),
                reason: format!("no demonstrations of mode {}", e.mode),
            });
        }
        let mut demos = Replay::new(rows, self.input.dim(), ad);
        for ep in episodes {
            for t in 0..ep.len() {
                // A recorded episode that terminated counts as a fall (the datasets' AntGoal
                // episodes, which end at the goal, want fall_penalty 0).
                let fell = t + 1 == ep.len() && ep.terminated;
                demos.push(
                    self.input.apply_f32(&ep.observations[t * od..(t + 1) * od]),
                    &ep.actions[t * ad..(t + 1) * ad],
                    e.learned_reward(ep.rewards[t] as f64, fell) as f32,
                    self.input
                        .apply_f32(&ep.next_observations[t * od..(t + 1) * od]),
                    fell,
                );
            }
        }
        self.demos = Some(demos);
        Ok(())
    }

    /// The actor as a stand-alone expert policy.
    pub fn policy(&self) -> ExpertPolicy {
        ExpertPolicy::new(
            self.sac.actor.clone(),
            self.input.clone(),
            self.config.expert.env.clone(),
            self.config.expert.mode,
        )
    }

    /// Trains until `config.expert.steps` (or until `stop` is set, at the next episode end),
    /// checkpointing on the way and once more at the end.
    pub fn train(
        &mut self,
        stop: &AtomicBool,
        observer: &mut dyn FnMut(&Progress),
    ) -> Result<(), ExpertError> {
        let total = self.config.expert.steps;
        let batch = self.sac.config.batch_size;
        let (random_steps, mode) = (self.config.expert.random_steps, self.config.expert.mode);
        // Rows of every batch drawn from the demonstrations (none without them).
        let from_demos = self.demos.as_ref().map_or(0, |_| {
            (batch as f64 * self.config.expert.demo_fraction).round() as usize
        });
        let act_dim = self.env.spec().act_dim;
        let (mut rate_step, mut rate_time) = (self.step, Instant::now());
        let mut progress = Progress {
            total,
            ..Default::default()
        };
        while self.step < total {
            let inp = self.input.apply(&self.obs);
            let action: Vec<f32> = if self.step < random_steps {
                (0..act_dim)
                    .map(|_| self.rng.random_range(-1.0f32..=1.0))
                    .collect()
            } else {
                self.sac.act(&inp, false, &mut self.rng)
            };
            let a64: Vec<f64> = action.iter().map(|&a| a as f64).collect();
            let step = self.env.step(&a64)?;
            let next = self.input.apply(&step.obs);
            let fell = step.terminated && !step.info.success;
            let learned = self.config.expert.learned_reward(step.reward, fell);
            self.replay
                .push(&inp, &action, learned as f32, &next, step.terminated);
            if self.step >= random_steps {
                self.replay
                    .sample(batch - from_demos, &mut self.rng, &mut self.sampled);
                if let Some(d) = self.demos.as_ref().filter(|_| from_demos > 0) {
                    d.sample_more(from_demos, &mut self.rng, &mut self.sampled);
                }
                let s = self.sac.update(&self.sampled.batch(), &mut self.rng);
                accumulate(&mut self.stats, &s);
            }
            self.step += 1;
            self.ep_return += step.reward;
            self.ep_progress += step.info.mode_progress.get(mode).copied().unwrap_or(0.0);
            self.ep_len += 1;
            if self.stats.1 == 1000 {
                self.write_update_line()?;
            }
            if self.step.is_multiple_of(self.config.expert.eval_every) {
                progress.last_eval = Some(self.evaluate_and_save()?);
            }
            if step.done() {
                progress.last_return = Some(self.ep_return);
                self.end_episode(step.terminated)?;
                if self.step - self.last_save >= self.config.expert.save_every
                    || self.step >= total
                    || stop.load(Ordering::Relaxed)
                {
                    self.save_checkpoint()?;
                }
                if stop.load(Ordering::Relaxed) {
                    break;
                }
            } else {
                self.obs = step.obs;
            }
            if self.step.is_multiple_of(200) || self.step == total {
                let dt = rate_time.elapsed().as_secs_f64();
                if dt > 2.0 {
                    progress.steps_per_s = (self.step - rate_step) as f64 / dt;
                    (rate_step, rate_time) = (self.step, Instant::now());
                }
                progress.step = self.step;
                progress.episode = self.episode;
                observer(&progress);
            }
        }
        if self.last_save != self.step && !stop.load(Ordering::Relaxed) {
            // Ended mid-episode (steps reached): this checkpoint resumes at a fresh episode.
            self.end_episode(false)?;
            self.save_checkpoint()?;
        }
        Ok(())
    }

    fn end_episode(&mut self, terminated: bool) -> Result<(), ExpertError> {
        self.line(serde_json::json!({
            "kind": "episode",
            "step": self.step,
            "episode": self.episode,
            "return": self.ep_return,
            "progress": self.ep_progress,
            "length": self.ep_len,
            "terminated": terminated,
            "wall_s": self.wall_s(),
        }))?;
        self.episode += 1;
        self.ep_return = 0.0;
        self.ep_progress = 0.0;
        self.ep_len = 0;
        self.obs = self
            .env
            .reset(Some(episode_seed(self.config.expert.seed, self.episode)));
        Ok(())
    }

    fn write_update_line(&mut self) -> Result<(), ExpertError> {
        let (s, k) = std::mem::take(&mut self.stats);
        let k = k.max(1) as f64;
        self.line(serde_json::json!({
            "kind": "update",
            "step": self.step,
            "q_loss": s.q_loss / k,
            "actor_loss": s.actor_loss / k,
            "alpha": s.alpha / k,
            "entropy": s.entropy / k,
            "q_mean": s.q_mean / k,
            "wall_s": self.wall_s(),
        }))
    }

    /// Evaluates the deterministic actor; saves it, and as the expert when it is the best yet.
    fn evaluate_and_save(&mut self) -> Result<f64, ExpertError> {
        let mut policy = self.policy();
        let r = evaluate(
            &mut policy,
            self.eval_env.as_mut(),
            self.config.expert.eval_episodes,
        )?;
        let mut meta = Metadata::new();
        meta.insert("step".into(), self.step.into());
        meta.insert("eval".into(), serde_json::to_value(&r).expect("serialises"));
        let actors = self.dir.join("actors");
        policy.save(
            &actors.join(format!("step-{:08}.safetensors", self.step)),
            meta.clone(),
        )?;
        if r.return_mean > self.best_eval {
            self.best_eval = r.return_mean;
            policy.save(&self.dir.join(EXPERT_FILE), meta)?;
        }
        self.line(serde_json::json!({
            "kind": "eval",
            "step": self.step,
            "return_mean": r.return_mean,
            "returns": r.returns,
            "progress_mean": r.progress_mean,
            "displacement_mean": r.displacement_mean,
            "terminated": r.terminated,
            "successes": r.successes,
            "wall_s": self.wall_s(),
        }))?;
        Ok(r.return_mean)
    }

    fn wall_s(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }

    fn line(&self, v: serde_json::Value) -> Result<(), ExpertError> {
        let path = self.dir.join(METRICS_FILE);
        append_json_line(&path, &v).map_err(io_err(&path))
    }

    fn save_checkpoint(&mut self) -> Result<(), ExpertError> {
        let mut meta = Metadata::new();
        meta.insert("format".into(), CHECKPOINT_FORMAT.into());
        meta.insert("version".into(), CHECKPOINT_VERSION.into());
        meta.insert("config".into(), self.config.to_toml().into());
        meta.insert("step".into(), self.step.into());
        meta.insert("episode".into(), self.episode.into());
        meta.insert("rng".into(), RngState::of(&self.rng).to_json());
        meta.insert("log_alpha".into(), (self.sac.log_alpha as f64).into());
        meta.insert("best_eval".into(), self.best_eval.into());
        meta.insert("wall_s".into(), self.wall_s().into());
        meta.insert("replay_len".into(), self.replay.len.into());
        meta.insert("replay_pos".into(), self.replay.pos.into());
        let s = &self.sac;
        let opt_steps = [
            s.actor_opt.t,
            s.critics[0].opt.t,
            s.critics[1].opt.t,
            s.alpha_opt.t,
        ];
        let alpha_mv = [s.alpha_opt.m[0], s.alpha_opt.v[0]];
        let mut tensors: Vec<(&str, Vec<usize>, TensorData<'_>)> = vec![
            (
                "actor",
                vec![s.actor.params.len()],
                TensorData::F32(&s.actor.params),
            ),
            (
                "actor.m",
                vec![s.actor.params.len()],
                TensorData::F32(&s.actor_opt.m),
            ),
            (
                "actor.v",
                vec![s.actor.params.len()],
                TensorData::F32(&s.actor_opt.v),
            ),
            ("alpha.mv", vec![2], TensorData::F32(&alpha_mv)),
            ("opt_steps", vec![4], TensorData::U64(&opt_steps)),
        ];
        const NAMES: [[&str; 4]; 2] = [
            ["q0", "q0.target", "q0.m", "q0.v"],
            ["q1", "q1.target", "q1.m", "q1.v"],
        ];
        for (c, names) in s.critics.iter().zip(NAMES) {
            let n = c.net.params.len();
            for (name, data) in
                names
                    .into_iter()
                    .zip([&c.net.params, &c.target.params, &c.opt.m, &c.opt.v])
            {
                tensors.push((name, vec![n], TensorData::F32(data)));
            }
        }
        let r = &self.replay;
        let (od, ad) = (r.obs_dim, r.act_dim);
        tensors.extend([
            ("replay.obs", vec![r.len, od], TensorData::F32(&r.obs)),
            ("replay.act", vec![r.len, ad], TensorData::F32(&r.act)),
            ("replay.rew", vec![r.len], TensorData::F32(&r.rew)),
            (
                "replay.next_obs",
                vec![r.len, od],
                TensorData::F32(&r.next_obs),
            ),
            ("replay.done", vec![r.len], TensorData::F32(&r.done)),
        ]);
        write_tensor_file(&self.dir.join(CHECKPOINT_FILE), meta, &tensors)?;
        self.last_save = self.step;
        tracing::debug!(step = self.step, "expert checkpoint written");
        Ok(())
    }

    fn load_checkpoint(&mut self, path: &Path) -> Result<(), ExpertError> {
        let f = TensorFile::read(path)?;
        let bad = |reason: String| ExpertError::Invalid {
            path: path.display().to_string(),
            reason,
        };
        if f.meta_str("format")? != CHECKPOINT_FORMAT
            || f.meta_u64("version")? != CHECKPOINT_VERSION
        {
            return Err(bad(format!(
                "not a {CHECKPOINT_FORMAT} version {CHECKPOINT_VERSION} file"
            )));
        }
        let stored = ExpertRunConfig::from_toml(f.meta_str("config")?, &[])?;
        if !self.config.same_run_as(&stored) {
            return Err(bad(
                "the checkpoint was written by a run of another config".into()
            ));
        }
        let vec_of = |name: &str, len: usize| -> Result<Vec<f32>, ExpertError> {
            let (_, v) = f.f32(name)?;
            if v.len() != len {
                return Err(bad(format!(
                    "{name} holds {} values, expected {len}",
                    v.len()
                )));
            }
            Ok(v)
        };
        let sac = &mut self.sac;
        let na = sac.actor.params.len();
        sac.actor = Mlp::from_params(sac.actor.sizes(), vec_of("actor", na)?).map_err(bad)?;
        sac.actor_opt.m = vec_of("actor.m", na)?;
        sac.actor_opt.v = vec_of("actor.v", na)?;
        for (k, c) in sac.critics.iter_mut().enumerate() {
            let n = c.net.params.len();
            c.net = c.net.reloaded(vec_of(&format!("q{k}"), n)?).map_err(bad)?;
            c.target = c
                .target
                .reloaded(vec_of(&format!("q{k}.target"), n)?)
                .map_err(bad)?;
            c.opt.m = vec_of(&format!("q{k}.m"), n)?;
            c.opt.v = vec_of(&format!("q{k}.v"), n)?;
        }
        let mv = vec_of("alpha.mv", 2)?;
        sac.alpha_opt.m = vec![mv[0]];
        sac.alpha_opt.v = vec![mv[1]];
        let (_, steps) = f.u64("opt_steps")?;
        let [ta, t0, t1, tl] = steps[..] else {
            return Err(bad("opt_steps must hold 4 counts".into()));
        };
        (
            sac.actor_opt.t,
            sac.critics[0].opt.t,
            sac.critics[1].opt.t,
            sac.alpha_opt.t,
        ) = (ta, t0, t1, tl);
        let num = |key: &str| -> Result<f64, ExpertError> {
            f.meta(key)?
                .as_f64()
                .ok_or_else(|| bad(format!("{key} is not a number")))
        };
        sac.log_alpha = num("log_alpha")? as f32;
        self.best_eval = f
            .meta("best_eval")
            .ok()
            .and_then(|v| v.as_f64())
            .unwrap_or(f64::NEG_INFINITY);
        self.wall_before = num("wall_s")?;
        self.step = f.meta_u64("step")?;
        self.episode = f.meta_u64("episode")?;
        self.last_save = self.step;
        self.rng = RngState::from_json(f.meta("rng")?)
            .ok_or_else(|| bad("rng state unreadable".into()))?
            .rng();
        let r = &mut self.replay;
        let len = f.meta_u64("replay_len")? as usize;
        let pos = f.meta_u64("replay_pos")? as usize;
        if len > r.capacity || pos >= r.capacity || (len < r.capacity && pos != len) {
            return Err(bad(format!(
                "replay length {len} / position {pos} do not fit capacity {}",
                r.capacity
            )));
        }
        let (od, ad) = (r.obs_dim, r.act_dim);
        r.obs = vec_of("replay.obs", len * od)?;
        r.act = vec_of("replay.act", len * ad)?;
        r.rew = vec_of("replay.rew", len)?;
        r.next_obs = vec_of("replay.next_obs", len * od)?;
        r.done = vec_of("replay.done", len)?;
        (r.len, r.pos) = (len, pos);
        Ok(())
    }
}

fn accumulate(acc: &mut (UpdateStats, u64), s: &UpdateStats) {
    let a = &mut acc.0;
    a.q_loss += s.q_loss;
    a.actor_loss += s.actor_loss;
    a.alpha += s.alpha;
    a.entropy += s.entropy;
    a.q_mean += s.q_mean;
    acc.1 += 1;
}

/// Drops metrics lines of steps after `step` (written after the checkpoint a run resumes from).
fn truncate_metrics(path: &Path, step: u64) -> Result<(), ExpertError> {
    dpail_io::truncate_json_lines(path, "step", step).map_err(io_err(path))
}
