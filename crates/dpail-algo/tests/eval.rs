//! Evaluation rollouts on a real MuJoCo task: the paper's locomotion score sums each mode's
//! progress, and an episode is labelled with its best mode among those the expert data holds.

use burn::prelude::*;
use dpail_algo::eval::{RolloutSpec, run_episodes};
use dpail_model::{DiffusionPolicy, ModelConfig, Normalizer, Policy};

/// An untrained policy for ant-v3 (29 + 8): its actions are noise, which is enough to move the
/// body and so to give each mode a different progress.
fn ant_policy() -> Policy {
    let cfg = ModelConfig {
        obs_dim: 29,
        act_dim: 8,
        horizon: 8,
        dim: 8,
        dim_mults: vec![1, 2],
        steps: 3,
        ..ModelConfig::default()
    };
    let device = Device::flex();
    device.seed(0);
    Policy::Diffusion(DiffusionPolicy::new(cfg, Normalizer::identity(37), &device))
}

fn spec(modes: Vec<usize>) -> RolloutSpec {
    RolloutSpec {
        env: "ant-v3".into(),
        execute: 8,
        temperature: 1.0,
        batch: 2,
        modes,
        latent: None,
    }
}

#[test]
fn locomotion_episodes_sum_each_modes_progress_and_take_the_best_allowed_mode() {
    let policy = ant_policy();
    let dt = dpail_env::spec_of("ant-v3").unwrap().dt;
    let all = run_episodes(&policy, &spec(vec![]), 2, 7, |_| {}).unwrap();
    for e in &all {
        // Noise for actions ends an Ant episode early (its torso leaves the healthy heights),
        // but not before it has moved: 35 and 15 steps with these seeds.
        assert!(e.length >= 10, "{} steps", e.length);
        let p = &e.mode_progress;
        assert_eq!(p.len(), 4);
        // ±x and ±y are the same velocity with opposite signs.
        assert!(
            (p[0] + p[1]).abs() < 1e-9 && (p[2] + p[3]).abs() < 1e-9,
            "{p:?}"
        );
        // Σ velocity · dt is the distance moved along x (the path is stored in float32).
        let x0 = e.states[0] as f64;
        let x_end = e.xy.last().unwrap()[0] as f64;
        assert!(
            (p[0] * dt - (x_end - x0)).abs() < 1e-3,
            "{} vs {}",
            p[0] * dt,
            x_end - x0
        );
        let best = (0..4).max_by(|&a, &b| p[a].total_cmp(&p[b])).unwrap();
        assert_eq!(e.mode, best);
        assert!(p[e.mode] > 0.0, "the best of ±x, ±y moved forward: {p:?}");
    }
    // The same rollouts (same seed), labelled among +y and −y only.
    let y_only = run_episodes(&policy, &spec(vec![2, 3]), 2, 7, |_| {}).unwrap();
    for (a, b) in all.iter().zip(&y_only) {
        assert_eq!(a.mode_progress, b.mode_progress);
        let p = &b.mode_progress;
        assert_eq!(b.mode, if p[2] >= p[3] { 2 } else { 3 });
    }
}
