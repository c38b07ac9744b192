//! What the learner's loop (Algorithm 1, [`crate::train`]) asks of the method it trains: the
//! policy the actors sample with, what a step does with expert and generated windows, how
//! θ_old follows θ, and what a checkpoint holds. The loop itself (collection in lockstep,
//! batches, checkpoints, status, metrics) is the same for every method.
//!
//! - [`DpailMethod`]: DPAIL (`learner.method = "dpail"`), the diffusion policy and the bound.
//! - [`AsafMethod`]: ASAF (`"asaf"`), the Gaussian policy as its structured discriminator.
//! - [`GailMethod`]: GAIL (`"gail"`), PPO on the Gaussian policy with a discriminator's reward;
//!   DRAIL (`"drail"`) and DiffAIL (`"diffail"`) are the same loop with a diffusion model as
//!   the discriminator ([`dpail_algo::discriminator`]).

use std::ops::Range;
use std::path::Path;
use std::time::Instant;

use dpail_algo::asaf::AsafTrainer;
use dpail_algo::bc::{Batch, Pairs};
use dpail_algo::gail::GailTrainer;
use dpail_algo::objective::Windows;
use dpail_algo::{EpisodeCodes, StepStats, Trainer, TrainerState, WindowTag};
use dpail_config::LearnerConfig;
use dpail_io::Metadata;
use dpail_model::checkpoint::{module_to_bytes, weights_to_bytes};
use dpail_model::gaussian::GaussianMlp;
use dpail_model::{
    DiffusionPolicy, GaussianPolicy, Normalizer, PolicyShape, save_gaussian_policy, save_policy,
};
use rand_chacha::ChaCha8Rng;

use crate::LearnerError;
use crate::windows::WindowBank;

/// A method the learner service trains through its actors.
pub trait Method: Send {
    /// Its `learner.method` name.
    fn name(&self) -> &'static str;
    /// What its warm start is called in logs ("Diffusion-BC", "BC").
    fn warm_start_name(&self) -> &'static str;
    /// Transitions per window of its update, expert and generated alike.
    fn window(&self) -> usize;
    /// What the actors build their policy from (its weights come as snapshots).
    fn policy_shape(&self) -> PolicyShape;
    /// The normaliser windows are stored in.
    fn normalizer(&self) -> &Normalizer;
    /// Warm-start steps `range` on expert data alone (maximum likelihood), `stop` asked before
    /// each. Returns the mean loss and the step reached (`range.end` unless stopped).
    fn warm_start(
        &mut self,
        expert: &WindowBank,
        rng: &mut ChaCha8Rng,
        range: Range<u64>,
        stop: &dyn Fn() -> bool,
    ) -> (f64, u64);
    /// After the warm start: θ and θ_old from its result.
    fn end_warm_start(&mut self);
    /// One step on a batch of expert and generated windows; the statistics before it.
    /// `tags`, one per generated window (or empty): whether its last transition ended an
    /// episode by termination, so nothing follows it (what a method that bootstraps values
    /// reads), and its episode's latent code (what a policy with codes was given).
    /// `expert_episodes`: per expert window, [`Method::episode_windows`] windows of its
    /// demonstration (None where that is 0).
    fn step(
        &mut self,
        expert: Windows<'_>,
        expert_episodes: Option<&[f32]>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats;
    /// How many windows of each expert window's demonstration a step reads (latent DPAIL's
    /// episode posterior); 0: none.
    fn episode_windows(&self) -> usize {
        0
    }
    /// Whether its steps take padded generated windows ([`WindowTag::pad`]), so that an
    /// episode ending by termination before it fills a window still reaches the update
    /// ([`WindowBank::with_short_terminal_windows`]). The diffusion policy's windows are its
    /// H-step plans, every row a transition: false.
    fn reads_padded_windows(&self) -> bool {
        false
    }
    /// The end of an iteration: θ_old follows θ.
    fn update_snapshot(&mut self);
    /// θ_old's weights as the actors load them.
    fn snapshot_bytes(&self) -> Vec<u8>;
    /// θ, θ_old, the optimiser and the method's own random stream, for a checkpoint.
    fn state(&self) -> TrainerState;
    /// Puts [`Method::state`] back; nothing changes on an error.
    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError>;
    /// The policy as a stand-alone file (what `dpail eval` reads): θ_old, or DPAIL's moving
    /// average of θ where `dpail.eval_ema` keeps one.
    fn save_policy(&mut self, path: &Path, meta: Metadata) -> Result<(), LearnerError>;
}

/// DPAIL: the diffusion policy maximising the bound (Eq. 9 and 10), Diffusion-BC as its warm
/// start.
pub struct DpailMethod {
    pub trainer: Trainer,
    /// The policy's config and normaliser (its net is replaced by θ_old when saved).
    pub policy: DiffusionPolicy,
    /// Batch size, EMA and action weight of the Diffusion-BC warm start.
    pub learner: LearnerConfig,
}

impl Method for DpailMethod {
    fn name(&self) -> &'static str {
        "dpail"
    }

    fn warm_start_name(&self) -> &'static str {
        "Diffusion-BC"
    }

    fn window(&self) -> usize {
        self.policy.config.horizon
    }

    fn policy_shape(&self) -> PolicyShape {
        PolicyShape::Diffusion(self.policy.config.clone())
    }

    fn normalizer(&self) -> &Normalizer {
        &self.policy.normalizer
    }

    fn warm_start(
        &mut self,
        expert: &WindowBank,
        rng: &mut ChaCha8Rng,
        range: Range<u64>,
        stop: &dyn Fn() -> bool,
    ) -> (f64, u64) {
        let lr = self.trainer.config.lr;
        if self.learner.bc_lr > 0.0 {
            self.trainer.config.lr = self.learner.bc_lr;
        }
        let r = crate::bc::steps(
            &mut self.trainer,
            expert,
            rng,
            &self.learner,
            range,
            |_, _| {},
            stop,
        );
        self.trainer.config.lr = lr;
        r
    }

    fn end_warm_start(&mut self) {
        // θ_old starts from the warm-started weights: BC's average where it kept one.
        if self.learner.bc_ema > 0.0 {
            self.trainer.theta_from_snapshot();
        } else {
            self.trainer.snapshot = self.trainer.theta_plain();
        }
    }

    fn step(
        &mut self,
        expert: Windows<'_>,
        expert_episodes: Option<&[f32]>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats {
        if self.trainer.episode_windows() == 0 {
            return self.trainer.dpail_step(expert, generated);
        }
        // The episode posterior: the generated windows keep their actors' codes.
        let codes: Vec<u32> = tags.iter().map(|t| t.code).collect();
        let episodes = EpisodeCodes {
            expert_episodes,
            generated: (codes.len() == generated.count).then_some(&codes[..]),
        };
        self.trainer.dpail_step_coded(expert, generated, episodes)
    }

    fn episode_windows(&self) -> usize {
        self.trainer.episode_windows()
    }

    fn update_snapshot(&mut self) {
        self.trainer.update_snapshot();
    }

    fn snapshot_bytes(&self) -> Vec<u8> {
        weights_to_bytes(&self.trainer.snapshot)
    }

    fn state(&self) -> TrainerState {
        self.trainer.state()
    }

    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError> {
        Ok(self.trainer.restore(state)?)
    }

    fn save_policy(&mut self, path: &Path, meta: Metadata) -> Result<(), LearnerError> {
        self.policy.net = self.trainer.evaluated().clone();
        Ok(save_policy(path, &self.policy, meta)?)
    }
}

/// What the learner needs of a Gaussian-policy method's trainer (ASAF's, GAIL's): its steps,
/// its warm start's maximum-likelihood step, θ_old, and its state.
pub trait GaussianTrainer: Send {
    /// Its `learner.method` name.
    fn name(&self) -> &'static str;
    /// Transitions per window of its steps.
    fn window(&self) -> usize;
    /// One maximum-likelihood step on expert pairs: (loss, gradient norm).
    fn bc_step(&mut self, pairs: Pairs<'_>) -> (f64, f64);
    /// As [`Method::step`].
    fn step(
        &mut self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats;
    /// θ_old ← θ.
    fn update_snapshot(&mut self);
    fn snapshot(&self) -> &GaussianMlp;
    fn state(&self) -> TrainerState;
    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError>;
}

impl GaussianTrainer for AsafTrainer {
    fn name(&self) -> &'static str {
        "asaf"
    }
    fn window(&self) -> usize {
        self.config.window
    }
    fn bc_step(&mut self, pairs: Pairs<'_>) -> (f64, f64) {
        AsafTrainer::bc_step(self, pairs)
    }
    fn step(
        &mut self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats {
        // ASAF's windows are log-likelihood sums: nothing is bootstrapped past their end, but
        // a padded window's sum leaves its padding out.
        AsafTrainer::step_tagged(self, expert, generated, tags)
    }
    fn update_snapshot(&mut self) {
        AsafTrainer::update_snapshot(self)
    }
    fn snapshot(&self) -> &GaussianMlp {
        AsafTrainer::snapshot(self)
    }
    fn state(&self) -> TrainerState {
        AsafTrainer::state(self)
    }
    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError> {
        Ok(AsafTrainer::restore(self, state)?)
    }
}

impl GaussianTrainer for GailTrainer {
    fn name(&self) -> &'static str {
        GailTrainer::method_name(self)
    }
    fn window(&self) -> usize {
        self.config.window
    }
    fn bc_step(&mut self, pairs: Pairs<'_>) -> (f64, f64) {
        GailTrainer::bc_step(self, pairs)
    }
    fn step(
        &mut self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats {
        GailTrainer::step_tagged(self, expert, generated, tags)
    }
    fn update_snapshot(&mut self) {
        GailTrainer::update_snapshot(self)
    }
    fn snapshot(&self) -> &GaussianMlp {
        GailTrainer::snapshot(self)
    }
    fn state(&self) -> TrainerState {
        GailTrainer::state(self)
    }
    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError> {
        Ok(GailTrainer::restore(self, state)?)
    }
}

/// A Gaussian MLP policy's method through the actors: ASAF (the policy fitted as its own
/// structured discriminator against θ_old, [`dpail_algo::asaf`]) or GAIL (PPO on a
/// discriminator's reward, [`dpail_algo::gail`]); a warm start takes BC's maximum-likelihood
/// steps (`[bc]`).
pub struct GaussianMethod<T> {
    pub trainer: T,
    /// The policy's shape and normaliser (its net is replaced by θ_old when saved).
    pub policy: GaussianPolicy,
    /// Pairs per warm-start step.
    pub bc_batch: usize,
    batch: Batch,
    states: Vec<f32>,
    actions: Vec<f32>,
}

/// ASAF through the actors.
pub type AsafMethod = GaussianMethod<AsafTrainer>;
/// GAIL (and DRAIL, DiffAIL) through the actors.
pub type GailMethod = GaussianMethod<GailTrainer>;

impl<T> GaussianMethod<T> {
    pub fn new(trainer: T, policy: GaussianPolicy, bc_batch: usize) -> Self {
        Self {
            trainer,
            policy,
            bc_batch,
            batch: Batch::default(),
            states: Vec::new(),
            actions: Vec::new(),
        }
    }
}

impl<T: GaussianTrainer> Method for GaussianMethod<T> {
    fn name(&self) -> &'static str {
        self.trainer.name()
    }

    fn warm_start_name(&self) -> &'static str {
        "BC"
    }

    fn window(&self) -> usize {
        self.trainer.window()
    }

    fn reads_padded_windows(&self) -> bool {
        // ASAF's and GAIL's steps mask a window's padding (a fall sooner than the window is
        // what these methods must see on the walkers).
        true
    }

    fn policy_shape(&self) -> PolicyShape {
        PolicyShape::Gaussian(self.policy.config.clone())
    }

    fn normalizer(&self) -> &Normalizer {
        &self.policy.normalizer
    }

    fn warm_start(
        &mut self,
        expert: &WindowBank,
        rng: &mut ChaCha8Rng,
        range: Range<u64>,
        stop: &dyn Fn() -> bool,
    ) -> (f64, u64) {
        if self.states.is_empty() {
            (self.states, self.actions) = expert.pairs();
        }
        let dims = (self.policy.config.obs_dim, self.policy.config.act_dim);
        let from = Pairs {
            states: &self.states,
            actions: &self.actions,
        };
        let (mut sum, mut n, mut end) = (0.0, 0u64, range.start);
        let t = Instant::now();
        for k in range {
            if stop() {
                break;
            }
            self.batch.draw(from, dims, self.bc_batch, rng);
            sum += self.trainer.bc_step(self.batch.pairs()).0;
            n += 1;
            end = k + 1;
        }
        tracing::debug!(
            steps = n,
            secs = t.elapsed().as_secs_f64(),
            "BC warm-start steps"
        );
        (sum / n.max(1) as f64, end)
    }

    fn end_warm_start(&mut self) {
        self.trainer.update_snapshot();
    }

    fn step(
        &mut self,
        expert: Windows<'_>,
        _: Option<&[f32]>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats {
        self.trainer.step(expert, generated, tags)
    }

    fn update_snapshot(&mut self) {
        self.trainer.update_snapshot();
    }

    fn snapshot_bytes(&self) -> Vec<u8> {
        module_to_bytes(self.trainer.snapshot())
    }

    fn state(&self) -> TrainerState {
        self.trainer.state()
    }

    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError> {
        self.trainer.restore(state)
    }

    fn save_policy(&mut self, path: &Path, meta: Metadata) -> Result<(), LearnerError> {
        self.policy.net = self.trainer.snapshot().clone();
        Ok(save_gaussian_policy(path, &self.policy, meta)?)
    }
}
