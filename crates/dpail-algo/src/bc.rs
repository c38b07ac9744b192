//! BC, the paper's first baseline (section 5.1): a Gaussian MLP policy fitted to the expert's
//! (state, action) pairs by maximum likelihood, minimising −mean log π_θ(a | s) with Adam.
//! It learns from the demonstrations alone (no rollouts), so it cannot recover from states the
//! expert never visited, and one Gaussian per state averages the modes where they part.
//!
//! The hyperparameters are in [`BcConfig`] (the `[bc]` section of a run's TOML), the network's
//! shape in `dpail_model::GaussianConfig` (`[gaussian]`).

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use rand::Rng;
use serde::{Deserialize, Serialize};

use dpail_model::GaussianPolicy;
use dpail_model::checkpoint::{gaussian_from_bytes, module_to_bytes};
use dpail_model::gaussian::{GaussianConfig, GaussianMlp};

/// BC's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    /// Adam's learning rate (3e-4, the value ASAF's Gaussian policy trains with).
    pub lr: f64,
    /// Expert (state, action) pairs per step.
    pub batch_size: usize,
    /// Global gradient-norm clip (0: none).
    pub grad_clip: f64,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            batch_size: 256,
            grad_clip: 10.0,
        }
    }
}

impl BcConfig {
    pub fn validate(&self) -> Result<(), String> {
        crate::check_positive("bc", "lr", self.lr)?;
        if self.batch_size == 0 {
            return Err("[bc] batch_size must be positive".into());
        }
        crate::check_grad_clip("bc", self.grad_clip)
    }
}

/// Expert pairs, normalised as the policy reads them: `states` B × obs, `actions` B × act.
#[derive(Clone, Copy, Debug)]
pub struct Pairs<'a> {
    pub states: &'a [f32],
    pub actions: &'a [f32],
}

impl Pairs<'_> {
    fn count(&self, obs_dim: usize) -> usize {
        self.states.len() / obs_dim
    }
}

/// A BC trainer's state for checkpoints: θ, Adam's moments, steps taken.
#[derive(Clone, Debug, PartialEq)]
pub struct BcState {
    pub theta: Vec<u8>,
    pub optimizer: Vec<u8>,
    pub steps_done: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum BcRestoreError {
    #[error("BC state, θ: {0}")]
    Theta(#[source] dpail_model::WeightsError),
    #[error("BC state, optimiser: {0}")]
    Optimizer(#[source] burn::store::RecordError),
    #[error("BC state, optimiser: a record burn's reader could not take (it panicked)")]
    OptimizerUnreadable,
}

/// θ under training and Adam.
pub struct BcTrainer {
    pub config: BcConfig,
    pub shape: GaussianConfig,
    theta: GaussianMlp,
    optim: burn::optim::ModuleOptimizer,
    device: Device,
    pub steps_done: u64,
}

impl BcTrainer {
    /// Starts from the policy's weights.
    pub fn new(policy: &GaussianPolicy, config: BcConfig, device: &Device) -> Self {
        let theta = policy
            .net
            .clone()
            .to_device(&device.clone().autodiff())
            .train();
        Self {
            config,
            shape: policy.config.clone(),
            theta,
            optim: AdamConfig::new().init(),
            device: device.clone(),
            steps_done: 0,
        }
    }

    /// θ without autodiff, to sample with or save.
    pub fn policy_net(&self) -> GaussianMlp {
        self.theta.valid()
    }

    fn tensors(&self, pairs: Pairs<'_>, device: &Device) -> (Tensor<2>, Tensor<2>) {
        let (o, a) = (self.shape.obs_dim, self.shape.act_dim);
        let b = pairs.count(o);
        assert_eq!(pairs.actions.len(), b * a, "as many actions as states");
        (
            Tensor::<2>::from_data(TensorData::new(pairs.states.to_vec(), [b, o]), device),
            Tensor::<2>::from_data(TensorData::new(pairs.actions.to_vec(), [b, a]), device),
        )
    }

    /// −mean log π_θ(a | s) on `pairs`, without a gradient.
    pub fn loss(&self, pairs: Pairs<'_>) -> f64 {
        let (s, a) = self.tensors(pairs, &self.device);
        let lp = self.policy_net().log_prob(s, a).mean().neg();
        lp.into_data().try_to_vec::<f32>().expect("f32")[0] as f64
    }

    /// One maximum-likelihood step. Returns (loss before the step, gradient norm).
    pub fn step(&mut self, pairs: Pairs<'_>) -> (f64, f64) {
        let ad = self.device.clone().autodiff();
        let (s, a) = self.tensors(pairs, &ad);
        let loss = self.theta.log_prob(s, a).mean().neg();
        self.descend(loss, self.config.lr, self.config.grad_clip)
    }

    /// One Adam step of θ down `loss` (a scalar of θ on the autodiff device) at `lr`, the
    /// gradient's global norm clipped to `clip` (0: none). Returns (loss, gradient norm before the
    /// clip). ASAF's update descends its own loss on the same θ and Adam.
    pub(crate) fn descend(&mut self, loss: Tensor<1>, lr: f64, clip: f64) -> (f64, f64) {
        let value = crate::objective::scalar(loss.clone().inner());
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.theta);
        let norm = grad_norm(&self.theta, &grads);
        if clip > 0.0 && norm > clip {
            scale_grads(&self.theta, &mut grads, clip / (norm + 1e-6));
        }
        let theta = self.theta.clone();
        self.theta = self.optim.step(lr, theta, grads);
        self.steps_done += 1;
        (value, norm)
    }

    /// θ on the autodiff device, for a loss to descend.
    pub(crate) fn theta(&self) -> &GaussianMlp {
        &self.theta
    }

    pub(crate) fn device(&self) -> &Device {
        &self.device
    }

    pub fn state(&self) -> BcState {
        BcState {
            theta: module_to_bytes(&self.policy_net()),
            optimizer: self
                .optim
                .into_bytes()
                .expect("optimiser state serialises")
                .to_vec(),
            steps_done: self.steps_done,
        }
    }

    /// Restores what [`BcTrainer::state`] saved (the shape must match).
    pub fn restore(&mut self, state: &BcState) -> Result<(), BcRestoreError> {
        let theta = gaussian_from_bytes(&self.shape, &state.theta, &self.device)
            .map_err(BcRestoreError::Theta)?;
        self.optim = adam_from_bytes(&state.optimizer).map_err(|e| match e {
            AdamBytesError::Record(e) => BcRestoreError::Optimizer(e),
            AdamBytesError::Unreadable => BcRestoreError::OptimizerUnreadable,
        })?;
        self.theta = theta.to_device(&self.device.clone().autodiff()).train();
        self.steps_done = state.steps_done;
        Ok(())
    }
}

/// A batch of pairs drawn from a larger set, its buffers reused from step to step.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
}

impl Batch {
    pub fn pairs(&self) -> Pairs<'_> {
        Pairs {
            states: &self.states,
            actions: &self.actions,
        }
    }

    /// Replaces the batch with `size` pairs of `from` (rows of `obs_dim` and `act_dim`) drawn
    /// with replacement.
    pub fn draw(
        &mut self,
        from: Pairs<'_>,
        (obs_dim, act_dim): (usize, usize),
        size: usize,
        rng: &mut impl Rng,
    ) {
        let n = from.count(obs_dim);
        assert!(n > 0, "no pairs to draw from");
        self.states.clear();
        self.actions.clear();
        for _ in 0..size {
            let i = rng.random_range(0..n);
            self.states
                .extend_from_slice(&from.states[i * obs_dim..(i + 1) * obs_dim]);
            self.actions
                .extend_from_slice(&from.actions[i * act_dim..(i + 1) * act_dim]);
        }
    }
}

/// The global norm of `net`'s gradients in `grads`.
pub(crate) fn grad_norm<M: burn::module::Module>(net: &M, grads: &GradientsParams) -> f64 {
    let mut norm = crate::objective::GradNorm { grads, sum: 0.0 };
    net.visit(&mut norm);
    norm.sum.sqrt()
}

/// Multiplies `net`'s gradients in `grads` by `factor` (a norm clip).
pub(crate) fn scale_grads<M: burn::module::Module>(
    net: &M,
    grads: &mut GradientsParams,
    factor: f64,
) {
    let mut scale = crate::objective::ScaleGrads { grads, factor };
    net.visit(&mut scale);
}

/// Why Adam's moments were not read back from a checkpoint's bytes.
pub(crate) enum AdamBytesError {
    Record(burn::store::RecordError),
    /// burn 0.22's reader panics on some records it cannot take (a tensor without a parameter
    /// id); a crafted checkpoint must be an error, not a crash.
    Unreadable,
}

/// A fresh Adam with the moments `bytes` hold.
pub(crate) fn adam_from_bytes(
    bytes: &[u8],
) -> Result<burn::optim::ModuleOptimizer, AdamBytesError> {
    let optim: burn::optim::ModuleOptimizer = AdamConfig::new().init();
    let bytes = burn::tensor::Bytes::from_bytes_vec(bytes.to_vec());
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| optim.from_bytes(bytes)))
        .map_err(|_| AdamBytesError::Unreadable)?
        .map_err(AdamBytesError::Record)
}
