//! Helpers the model and latent tests share.
#![allow(dead_code)] // each test file uses its own subset

use burn::prelude::*;
use dpail_model::{DiffusionPolicy, ModelConfig, Normalizer};

pub fn small(obs: usize, act: usize, horizon: usize) -> ModelConfig {
    ModelConfig {
        obs_dim: obs,
        act_dim: act,
        horizon,
        dim: 16,
        dim_mults: vec![1, 2],
        ..ModelConfig::default()
    }
}

pub fn policy(cfg: &ModelConfig, seed: u64) -> DiffusionPolicy {
    let device = Device::flex();
    device.seed(seed);
    DiffusionPolicy::new(
        cfg.clone(),
        Normalizer::identity(cfg.transition_dim()),
        &device,
    )
}

/// Windows whose every step is (state 0, the same 2-D action point).
pub fn point_windows(points: &[[f32; 2]], h: usize) -> Vec<f32> {
    points
        .iter()
        .flat_map(|p| (0..h).flat_map(move |_| [0.0, p[0], p[1]]))
        .collect()
}
