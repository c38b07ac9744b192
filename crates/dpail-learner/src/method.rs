//! What the learner's loop (Algorithm 1, [`crate::train`]) asks of the method it trains: the
//! policy the actors sample with, what a step does with expert and generated windows, how
//! θ_old follows θ, and what a checkpoint holds. The loop itself (collection in lockstep,
//! batches, checkpoints, status, metrics) is the same for every method.
//!
//! - [`DpailMethod`]: DPAIL (`learner.method = "dpail"`), the diffusion policy and the bound.
//! - [`AsafMethod`]: ASAF (`"asaf"`), the Gaussian policy as its structured discriminator.

use std::ops::Range;
use std::path::Path;
use std::time::Instant;

use dpail_algo::asaf::AsafTrainer;
use dpail_algo::bc::{Batch, Pairs};
use dpail_algo::objective::Windows;
use dpail_algo::{StepStats, Trainer, TrainerState};
use dpail_config::{LearnerConfig, RunConfig};
use dpail_io::Metadata;
use dpail_model::checkpoint::{module_to_bytes, weights_to_bytes};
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
    fn step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats;
    /// The end of an iteration: θ_old follows θ.
    fn update_snapshot(&mut self);
    /// θ_old's weights as the actors load them.
    fn snapshot_bytes(&self) -> Vec<u8>;
    /// θ, θ_old, the optimiser and the method's own random stream, for a checkpoint.
    fn state(&self) -> TrainerState;
    /// Puts [`Method::state`] back; nothing changes on an error.
    fn restore(&mut self, state: &TrainerState) -> Result<(), LearnerError>;
    /// θ_old as a stand-alone policy file (what `dpail eval` reads).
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

    fn step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        self.trainer.dpail_step(expert, generated)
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
        self.policy.net = self.trainer.snapshot.clone();
        Ok(save_policy(path, &self.policy, meta)?)
    }
}

/// ASAF: the Gaussian MLP policy fitted as its own structured discriminator against θ_old
/// ([`dpail_algo::asaf`]); a warm start takes BC's maximum-likelihood steps (`[bc]`).
pub struct AsafMethod {
    pub trainer: AsafTrainer,
    /// The policy's shape and normaliser (its net is replaced by θ_old when saved).
    pub policy: GaussianPolicy,
    /// Pairs per warm-start step.
    pub bc_batch: usize,
    batch: Batch,
    states: Vec<f32>,
    actions: Vec<f32>,
}

impl AsafMethod {
    pub fn new(cfg: &RunConfig, policy: GaussianPolicy, device: &burn::prelude::Device) -> Self {
        let trainer = AsafTrainer::new(&policy, cfg.asaf.clone(), cfg.bc.clone(), device);
        Self {
            trainer,
            policy,
            bc_batch: cfg.bc.batch_size,
            batch: Batch::default(),
            states: Vec::new(),
            actions: Vec::new(),
        }
    }
}

impl Method for AsafMethod {
    fn name(&self) -> &'static str {
        "asaf"
    }

    fn warm_start_name(&self) -> &'static str {
        "BC"
    }

    fn window(&self) -> usize {
        self.trainer.config.window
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

    fn step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        self.trainer.step(expert, generated)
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
        Ok(self.trainer.restore(state)?)
    }

    fn save_policy(&mut self, path: &Path, meta: Metadata) -> Result<(), LearnerError> {
        self.policy.net = self.trainer.snapshot().clone();
        Ok(save_gaussian_policy(path, &self.policy, meta)?)
    }
}
