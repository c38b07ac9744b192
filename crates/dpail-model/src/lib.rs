//! The diffusion policy: Diffuser's temporal U-Net as ε_θ, a DDPM over windows of H
//! transitions [state, action], first-state inpainting, its custom kernels ([`ops`]) and its
//! files. The objectives that train it are in `dpail-algo`.
//!
//! Model code is backend-free (burn 0.22: the `Device` picks the backend); see [`backend`].

pub mod backend;
pub mod checkpoint;
pub mod diffusion;
pub mod normalizer;
pub mod ops;
pub mod policy;
pub mod unet;

pub use checkpoint::{CheckpointError, load_policy, save_policy};
pub use diffusion::{BetaSchedule, Prediction, Schedule};
pub use normalizer::Normalizer;
pub use policy::DiffusionPolicy;
pub use unet::TemporalUnet;

/// The largest element-wise difference of two equally long vectors: how agreeing outputs
/// (threads vs one batch, flex vs wgpu, a custom op vs burn's) are compared.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "compared vectors differ in length");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

use serde::{Deserialize, Serialize};

/// The shape of the policy: what a checkpoint must match to be loaded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Filled in from the environment.
    pub obs_dim: usize,
    pub act_dim: usize,
    /// H, transitions per window (paper: 16 mazes, 4 locomotion; authors' code: 8).
    pub horizon: usize,
    /// U-Net base width and per-level multipliers (Diffuser: 32 and (1, 4, 8) for short horizons).
    pub dim: usize,
    pub dim_mults: Vec<usize>,
    pub kernel: usize,
    /// GroupNorm groups.
    pub groups: usize,
    /// Diffuser's linear attention after each level (its halfcheetah config turns it on).
    pub attention: bool,
    /// N, diffusion steps.
    pub steps: usize,
    pub schedule: BetaSchedule,
    /// What the network predicts: the noise (`epsilon`, default) or the clean window
    /// (`sample`).
    pub prediction: Prediction,
    /// Clamp the x0 estimate to [-1, 1] while sampling (data are normalised to that range).
    pub clip_denoised: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            obs_dim: 4,
            act_dim: 2,
            horizon: 16,
            dim: 32,
            dim_mults: vec![1, 4, 8],
            kernel: 5,
            groups: 8,
            attention: false,
            steps: 50,
            schedule: BetaSchedule::Cosine,
            prediction: Prediction::Epsilon,
            clip_denoised: true,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("model config: {0}")]
pub struct ConfigError(pub String);

impl ModelConfig {
    pub fn transition_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let e = |m: String| Err(ConfigError(m));
        if self.obs_dim == 0 || self.act_dim == 0 {
            return e("obs_dim and act_dim must be set".into());
        }
        if self.dim_mults.is_empty() {
            return e("dim_mults is empty".into());
        }
        let need = 1usize << (self.dim_mults.len() - 1);
        if self.horizon == 0 || !self.horizon.is_multiple_of(need) {
            return e(format!(
                "horizon {} must be a positive multiple of {need} for {} U-Net levels",
                self.horizon,
                self.dim_mults.len()
            ));
        }
        if self.dim < 4 || !self.dim.is_multiple_of(2) {
            return e(format!("dim {} must be even and at least 4", self.dim));
        }
        if let Some(m) = self
            .dim_mults
            .iter()
            .find(|&&m| m == 0 || !(self.dim * m).is_multiple_of(self.groups))
        {
            return e(format!(
                "dim × {m} is not divisible into {} groups",
                self.groups
            ));
        }
        if self.kernel.is_multiple_of(2) {
            return e(format!("kernel {} must be odd", self.kernel));
        }
        if self.steps == 0 {
            return e("steps must be positive".into());
        }
        Ok(())
    }
}
