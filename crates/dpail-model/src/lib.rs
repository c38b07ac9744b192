//! The diffusion policy: Diffuser's temporal U-Net as ε_θ, a DDPM over windows of H
//! transitions [state, action], first-state inpainting, its custom kernels ([`ops`]) and its
//! files; beside it the baselines' Gaussian MLP policy ([`gaussian`]) and the [`Policy`] that
//! samples with either ([`kind`]). The objectives that train them are in `dpail-algo`.
//!
//! Model code is backend-free (burn 0.22: the `Device` picks the backend); see [`backend`].

pub mod backend;
pub mod checkpoint;
pub mod diffusion;
pub mod gaussian;
pub mod kind;
pub mod normalizer;
pub mod ops;
pub mod policy;
pub mod unet;

pub use checkpoint::{
    CheckpointError, WeightsError, load_any_policy, load_gaussian_policy, load_policy,
    save_gaussian_policy, save_policy,
};
pub use diffusion::{BetaSchedule, Prediction, Schedule};
pub use gaussian::{GaussianConfig, GaussianPolicy};
pub use kind::{Policy, PolicyKind, PolicyShape};
pub use normalizer::Normalizer;
pub use policy::{DiffusionPolicy, Sampler};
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
    /// K, the latent codes z of the paper's latent-conditioned extension (section 4 and
    /// appendix F). 0, the default, is the paper's unconditioned policy. K > 0 gives the U-Net
    /// a learned embedding of a categorical code, added to the step embedding, and a
    /// variational posterior q_φ(z | τ⁰) over windows ([`unet::LatentCodes`]).
    pub latent_codes: usize,
    /// Width of the posterior's two hidden layers (with `latent_codes` > 0).
    pub latent_hidden: usize,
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
            latent_codes: 0,
            latent_hidden: 256,
        }
    }
}

/// Upper bounds [`ModelConfig::validate`] enforces, far above the shapes this project trains
/// (3 levels, at most 256 channels, horizons of 8 and 16, 20 or 50 steps).
pub const MAX_LEVELS: usize = 8;
pub const MAX_WIDTH: usize = 8192;
pub const MAX_HORIZON: usize = 4096;
pub const MAX_STEPS: usize = 10_000;
pub const MAX_KERNEL: usize = 63;
pub const MAX_LATENT_CODES: usize = 1024;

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
        // Bounds far above any paper shape, so that a config from a file or a learner cannot ask
        // for a network that exhausts memory or overflows the level arithmetic below.
        if self.dim_mults.len() > MAX_LEVELS {
            return e(format!(
                "{} U-Net levels, at most {MAX_LEVELS}",
                self.dim_mults.len()
            ));
        }
        let widest = self
            .dim_mults
            .iter()
            .max()
            .map_or(0, |m| m.saturating_mul(self.dim));
        if widest > MAX_WIDTH || self.horizon > MAX_HORIZON || self.steps > MAX_STEPS {
            return e(format!(
                "too large: widest level {widest} (at most {MAX_WIDTH}), horizon {} (at most \
                 {MAX_HORIZON}), steps {} (at most {MAX_STEPS})",
                self.horizon, self.steps
            ));
        }
        if self.obs_dim > MAX_WIDTH || self.act_dim > MAX_WIDTH {
            return e(format!(
                "obs_dim {} / act_dim {}: at most {MAX_WIDTH} each",
                self.obs_dim, self.act_dim
            ));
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
        if self.kernel.is_multiple_of(2) || self.kernel > MAX_KERNEL {
            return e(format!(
                "kernel {} must be odd and at most {MAX_KERNEL}",
                self.kernel
            ));
        }
        if self.steps == 0 {
            return e("steps must be positive".into());
        }
        if self.latent_codes > MAX_LATENT_CODES {
            return e(format!(
                "latent_codes {}: at most {MAX_LATENT_CODES}",
                self.latent_codes
            ));
        }
        if self.latent_codes > 0 && (self.latent_hidden == 0 || self.latent_hidden > MAX_WIDTH) {
            return e(format!(
                "latent_hidden {} must be in 1..={MAX_WIDTH}",
                self.latent_hidden
            ));
        }
        if self.latent_codes == 1 {
            return e(
                "latent_codes 1 is one code for every window: use 0 (none) or at least 2".into(),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_refuses_shapes_that_cannot_be_built() {
        assert_eq!(ModelConfig::default().validate(), Ok(()));
        let bad = |f: fn(&mut ModelConfig)| {
            let mut c = ModelConfig::default();
            f(&mut c);
            c.validate().expect_err("refused")
        };
        bad(|c| c.horizon = 6); // not a multiple of 4 for 3 levels
        bad(|c| c.groups = 0);
        bad(|c| c.kernel = 4);
        bad(|c| c.steps = 0);
        bad(|c| c.obs_dim = 0);
        // A config that would overflow the level arithmetic or exhaust memory.
        bad(|c| c.dim_mults = vec![1; 70]);
        bad(|c| c.dim = usize::MAX - 1);
        bad(|c| c.dim_mults = vec![1, usize::MAX]);
        bad(|c| c.horizon = 1 << 40);
        bad(|c| c.steps = usize::MAX);
        bad(|c| c.act_dim = 1 << 30);
        bad(|c| c.latent_codes = 1);
        bad(|c| c.latent_codes = 1 << 20);
        bad(|c| {
            c.latent_codes = 3;
            c.latent_hidden = 0
        });
    }
}
