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

/// A policy of `cfg` initialised from `seed`. The device's random stream is one for the whole
/// process and burn initialises parameters lazily, so tests running side by side would
/// interleave their draws: the seeding and every parameter's first draw (forced here by
/// reading the weights) happen under one lock, so a seed gives the same weights whatever else
/// runs.
pub fn policy(cfg: &ModelConfig, seed: u64) -> DiffusionPolicy {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = INIT.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    device.seed(seed);
    let p = DiffusionPolicy::new(
        cfg.clone(),
        Normalizer::identity(cfg.transition_dim()),
        &device,
    );
    dpail_model::checkpoint::weights_to_bytes(&p.net);
    p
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

/// `steps` Diffusion-BC steps of `t` on batches of 64 windows of horizon `h` drawn from
/// [`FOUR_MODES`] (noise 0.05), calling `after` with the trainer after each step.
pub fn bc_on_four_modes(
    t: &mut Trainer,
    rng: &mut ChaCha8Rng,
    h: usize,
    steps: usize,
    mut after: impl FnMut(&Trainer),
) {
    for _ in 0..steps {
        let batch = point_windows(&mode_samples(rng, &FOUR_MODES, 64, 0.05), h);
        t.bc_step(
            dpail_algo::objective::Windows {
                data: &batch,
                count: 64,
            },
            1.0,
        );
        after(t);
    }
}
