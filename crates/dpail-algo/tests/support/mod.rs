//! Helpers the model and latent tests share.
#![allow(dead_code)] // each test file uses its own subset

use burn::prelude::*;
use dpail_algo::{DpailConfig, Trainer};
use dpail_model::{DiffusionPolicy, ModelConfig, Normalizer};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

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

/// Four well-separated 2-D action modes, one per quadrant.
pub const FOUR_MODES: [[f32; 2]; 4] = [[0.6, 0.6], [-0.6, 0.6], [-0.6, -0.6], [0.6, -0.6]];

/// `n` points, each one of `modes` (drawn uniformly) plus Gaussian noise of `std` per axis.
pub fn mode_samples(rng: &mut ChaCha8Rng, modes: &[[f32; 2]], n: usize, std: f64) -> Vec<[f32; 2]> {
    (0..n)
        .map(|_| {
            let m = modes[rng.random_range(0..modes.len())];
            let nx: f64 = rng.sample(StandardNormal);
            let ny: f64 = rng.sample(StandardNormal);
            [m[0] + (nx * std) as f32, m[1] + (ny * std) as f32]
        })
        .collect()
}

/// A trainer for the mode tests' Diffusion-BC: the default objective at lr 2e-3.
pub fn bc_trainer(p: &DiffusionPolicy) -> Trainer {
    Trainer::new(
        p,
        DpailConfig {
            lr: 2e-3,
            ..DpailConfig::default()
        },
        &Device::flex(),
    )
}
