//! ASAF, Adversarial Soft Advantage Fitting (Barde et al. 2020; the paper's section 3 and
//! Algorithm 4; reference.md D.1): the adversarial baseline DPAIL builds on. Its discriminator
//! is structured from two Gaussian policies, the one that generated the windows (π_G = θ_old,
//! the published snapshot) and the one being trained (θ):
//!
//!   D(τ) = σ(S_θ(τ) − S_old(τ)),  S(τ) = Σ_{t in τ} log π(a_t | s_t)
//!
//! over windows τ of `window` transitions, fitted by binary cross-entropy with expert windows
//! labelled 1 and generated ones 0. The trained discriminator's policy is the next generator:
//! no reward, no RL step. DPAIL is this objective with the diffusion bound standing for the
//! intractable S; here S is exact, so the learner's loop, its lockstep and its statistics are
//! the same and only the policy and the likelihood differ.
//!
//! The hyperparameters are in [`AsafConfig`] (the `[asaf]` section of a run's TOML), the
//! policy's shape in `dpail_model::GaussianConfig` (`[gaussian]`); steps per iteration and
//! windows per step are the learner's (`learner.updates_per_iteration`, `learner.batch_size`).

use burn::prelude::*;
use burn::tensor::activation::log_sigmoid;
use serde::{Deserialize, Serialize};

use dpail_model::GaussianPolicy;
use dpail_model::checkpoint::{gaussian_from_bytes, module_to_bytes};
use dpail_model::gaussian::GaussianMlp;

use crate::bc::{BcConfig, BcRestoreError, BcState, BcTrainer, Pairs};
use crate::objective::{WindowTag, Windows, quantiles, saturated, scalar, values};
use crate::{StepStats, TermDiagnostics, TrainerState};

/// ASAF's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AsafConfig {
    /// Adam's learning rate (the paper's Table 2: 3e-4).
    pub lr: f64,
    /// Transitions per window, w (the paper's Table 2: 64 on every task). Windows lie inside
    /// one episode piece, so `actor.subtrajectory_len` must be at least this.
    pub window: usize,
    /// Global gradient-norm clip (0: none; ASAF's HalfCheetah example: 10).
    pub grad_clip: f64,
}

impl Default for AsafConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            window: 64,
            grad_clip: 10.0,
        }
    }
}

impl AsafConfig {
    pub fn validate(&self) -> Result<(), String> {
        crate::check_positive("asaf", "lr", self.lr)?;
        if self.window == 0 {
            return Err("[asaf] window must be positive".into());
        }
        crate::check_grad_clip("asaf", self.grad_clip)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AsafRestoreError {
    /// θ or Adam's moments.
    #[error(transparent)]
    Theta(#[from] BcRestoreError),
    #[error("ASAF state, θ_old: {0}")]
    Snapshot(#[source] dpail_model::WeightsError),
}

/// θ under training with Adam, and θ_old (π_G), the snapshot the actors sample with.
pub struct AsafTrainer {
    pub config: AsafConfig,
    /// θ and Adam; its maximum-likelihood step is the warm start's.
    theta: BcTrainer,
    snapshot: GaussianMlp,
}

impl AsafTrainer {
    /// θ = θ_old = the policy's weights; `bc` configures the warm start's steps.
    pub fn new(policy: &GaussianPolicy, config: AsafConfig, bc: BcConfig, device: &Device) -> Self {
        Self {
            config,
            theta: BcTrainer::new(policy, bc, device),
            snapshot: policy.net.clone(),
        }
    }

    /// θ_old, the generator of the windows the next step calls generated.
    pub fn snapshot(&self) -> &GaussianMlp {
        &self.snapshot
    }

    /// θ without autodiff.
    pub fn policy_net(&self) -> GaussianMlp {
        self.theta.policy_net()
    }

    pub fn steps_done(&self) -> u64 {
        self.theta.steps_done
    }

    /// One maximum-likelihood step on expert pairs (the warm start; ASAF itself starts from a
    /// random policy). Returns (loss before the step, gradient norm).
    pub fn bc_step(&mut self, pairs: Pairs<'_>) -> (f64, f64) {
        self.theta.step(pairs)
    }

    /// Ends an iteration: the fitted discriminator's policy becomes the generator, θ_old ← θ.
    pub fn update_snapshot(&mut self) {
        self.snapshot = self.theta.policy_net();
    }

    /// One step of Adam down the cross-entropy on a batch of expert and generated windows
    /// (each B × w × (obs + act), normalised). Returns the batch's statistics before the step.
    pub fn step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        self.step_tagged(expert, generated, &[])
    }

    /// [`Self::step`] with the generated windows' tags (empty: none padded): a padded window's
    /// sums S_θ and S_old leave its padding rows out ([`WindowTag::pad`]).
    pub fn step_tagged(
        &mut self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats {
        let (loss, mut stats) = self.surrogate(expert, generated, tags);
        let (_, norm) = self
            .theta
            .descend(loss, self.config.lr, self.config.grad_clip);
        stats.grad_norm = norm;
        stats
    }

    /// The batch's statistics under θ, without a step.
    pub fn evaluate(&self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        self.surrogate(expert, generated, &[]).1
    }

    /// −(mean_E log D + mean_G log(1 − D)) under θ (on the autodiff device), and its
    /// statistics. An empty side adds nothing.
    fn surrogate(
        &self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> (Tensor<1>, StepStats) {
        let dims = (self.theta.shape.obs_dim, self.theta.shape.act_dim);
        let inner = self.theta.device();
        let device = &inner.clone().autodiff();
        let theta = self.theta.theta();
        let mut stats = StepStats::default();
        let mut loss = Tensor::<1>::zeros([1], device);
        let mut diagnostics = TermDiagnostics {
            kappa_generated: 1.0,
            ..TermDiagnostics::default()
        };
        // Expert: log D = log σ(S_θ − S_old); generated: log(1 − D) = log σ(S_old − S_θ).
        for (windows, sign, tags) in [(expert, 1.0, &[][..]), (generated, -1.0, tags)] {
            if windows.count == 0 {
                continue;
            }
            let old = window_log_probs(&self.snapshot, &windows, tags, dims, inner);
            let old = Tensor::<1>::from_data(old.into_data(), device);
            let arg = (window_log_probs(theta, &windows, tags, dims, device) - old) * sign;
            let l = log_sigmoid(arg.clone()).mean();
            loss = loss - l.clone();
            let args = values(arg.inner());
            let l = scalar(l.inner());
            let gap = args.iter().sum::<f64>() / args.len() as f64;
            if sign > 0.0 {
                (stats.l_expert, stats.gap_expert) = (l, gap);
                diagnostics.arg_expert = quantiles(&args);
                diagnostics.saturated_expert = saturated(&args);
            } else {
                (stats.l_generated, stats.gap_generated) = (l, gap);
                diagnostics.arg_generated = quantiles(&args);
                diagnostics.saturated_generated = saturated(&args);
            }
        }
        stats.loss = -(stats.l_expert + stats.l_generated);
        stats.terms = diagnostics;
        (loss, stats)
    }

    /// θ, θ_old, Adam and the steps taken, in the learner checkpoint's fields (ASAF draws no
    /// noise of its own: the random stream's fields stay zero).
    pub fn state(&self) -> TrainerState {
        let BcState {
            theta,
            optimizer,
            steps_done,
        } = self.theta.state();
        TrainerState {
            theta,
            snapshot: module_to_bytes(&self.snapshot),
            optimizer,
            rng_seed: [0; 32],
            rng_stream: 0,
            rng_word_pos: 0,
            steps_done,
            kappa_generated: None,
            extra: Vec::new(),
        }
    }

    /// Restores what [`AsafTrainer::state`] saved (the shape must match); on an error nothing
    /// changes.
    pub fn restore(&mut self, state: &TrainerState) -> Result<(), AsafRestoreError> {
        let snapshot = gaussian_from_bytes(&self.theta.shape, &state.snapshot, self.theta.device())
            .map_err(AsafRestoreError::Snapshot)?;
        self.theta.restore(&BcState {
            theta: state.theta.clone(),
            optimizer: state.optimizer.clone(),
            steps_done: state.steps_done,
        })?;
        self.snapshot = snapshot;
        Ok(())
    }
}

/// S(τ) = Σ_t log π(a_t | s_t) for each of the B windows, as a B-vector on `device`: the
/// likelihood of the clipped actions the actors execute and send
/// ([`GaussianMlp::log_prob_clipped`]), so S_old is the generator's own. With `tags` (one per
/// window), the sum runs over each window's transitions alone ([`WindowTag::rows`]).
fn window_log_probs(
    net: &GaussianMlp,
    windows: &Windows<'_>,
    tags: &[WindowTag],
    (obs, act): (usize, usize),
    device: &Device,
) -> Tensor<1> {
    let d = obs + act;
    let rows = windows.data.len() / d;
    let (b, len) = (windows.count, rows / windows.count);
    assert_eq!(
        b * len * d,
        windows.data.len(),
        "windows must be B × w × (obs + act)"
    );
    let x = Tensor::<2>::from_data(TensorData::new(windows.data.to_vec(), [rows, d]), device);
    let states = x.clone().slice([0..rows, 0..obs]);
    let actions = x.slice([0..rows, obs..d]);
    let log_probs = net.log_prob_clipped(states, actions).reshape([b, len]);
    if !tags.iter().any(|t| t.pad > 0) {
        return log_probs.sum_dim(1).reshape([b]);
    }
    assert_eq!(tags.len(), b, "one tag per window");
    let mask: Vec<f32> = tags
        .iter()
        .flat_map(|t| (0..len).map(|i| if t.rows(len).contains(&i) { 1.0 } else { 0.0 }))
        .collect();
    let mask = Tensor::<2>::from_data(TensorData::new(mask, [b, len]), device);
    (log_probs * mask).sum_dim(1).reshape([b])
}
