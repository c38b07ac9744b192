//! The BC baseline's core: the Gaussian policy's likelihood at a known point, a step that
//! lowers it, a fit that recovers the expert's map, an exact resume, and its policy file.

use burn::prelude::*;
use dpail_algo::bc::{Batch, BcConfig, BcTrainer, Pairs};
use dpail_model::{
    GaussianConfig, GaussianPolicy, Normalizer, Policy, load_any_policy, load_gaussian_policy,
    load_policy, save_gaussian_policy,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn shape() -> GaussianConfig {
    GaussianConfig {
        obs_dim: 3,
        act_dim: 2,
        hidden: 32,
        ..GaussianConfig::default()
    }
}

fn policy(seed: u64) -> GaussianPolicy {
    let device = Device::flex();
    device.seed(seed);
    GaussianPolicy::new(shape(), Normalizer::identity(5), &device)
}

/// Expert pairs whose action is a fixed linear map of the state: a = (s0 − s1, 0.5·s2).
fn linear_expert(n: usize) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let states: Vec<f32> = (0..n * 3)
        .map(|_| rand::Rng::random_range(&mut rng, -1.0..1.0))
        .collect();
    let actions = states
        .chunks_exact(3)
        .flat_map(|s| [s[0] - s[1], 0.5 * s[2]])
        .collect();
    (states, actions)
}

#[test]
fn a_fresh_policy_is_near_a_standard_normal_and_its_loss_is_that_density() {
    // ASAF's initialisation (last layer ×0.1, zero bias): mean ≈ 0 and log σ ≈ 0, so the loss
    // on a = 0 is close to the standard normal's −log density, act_dim · ½ ln 2π.
    let p = policy(1);
    let (m, ls) = p.mean_and_log_std(&[0.3, -0.2, 0.9]);
    assert!(m.iter().chain(&ls).all(|v| v.abs() < 0.2), "{m:?} {ls:?}");
    let t = BcTrainer::new(&p, BcConfig::default(), &Device::flex());
    let loss = t.loss(Pairs {
        states: &[0.3, -0.2, 0.9],
        actions: &[0.0, 0.0],
    });
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    assert!((loss - 2.0 * half_ln_2pi).abs() < 0.3, "loss {loss}");
}

#[test]
fn steps_lower_the_loss_and_recover_the_experts_map() {
    let (s, a) = linear_expert(512);
    let mut t = BcTrainer::new(
        &policy(2),
        BcConfig {
            lr: 1e-3,
            ..BcConfig::default()
        },
        &Device::flex(),
    );
    let all = Pairs {
        states: &s,
        actions: &a,
    };
    let before = t.loss(all);
    t.step(all);
    let after_one = t.loss(all);
    assert!(after_one < before, "{before} → {after_one}");
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut batch = Batch::default();
    for _ in 0..1500 {
        batch.draw(all, (3, 2), 128, &mut rng);
        t.step(batch.pairs());
    }
    let mut fitted = policy(2);
    fitted.net = t.policy_net();
    let (m, ls) = fitted.mean_and_log_std(&[0.5, -0.25, 0.8]);
    assert!(
        (m[0] - 0.75).abs() < 0.1 && (m[1] - 0.4).abs() < 0.1,
        "{m:?}"
    );
    // A deterministic expert: the fitted σ shrinks well below 1.
    assert!(ls.iter().all(|&v| v < -1.0), "log σ {ls:?}");
    // Temperature 0 samples the mean.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mean_action = fitted.sample_actions(&[0.5, -0.25, 0.8], 0.0, &mut rng);
    assert!((mean_action[0] - m[0]).abs() < 1e-6 && (mean_action[1] - m[1]).abs() < 1e-6);
}

#[test]
fn a_restored_trainer_takes_the_same_steps() {
    let (s, a) = linear_expert(64);
    let pairs = Pairs {
        states: &s,
        actions: &a,
    };
    let mut first = BcTrainer::new(&policy(6), BcConfig::default(), &Device::flex());
    for _ in 0..5 {
        first.step(pairs);
    }
    let state = first.state();
    // A trainer from other weights, restored, continues exactly as the first one does.
    let mut second = BcTrainer::new(&policy(7), BcConfig::default(), &Device::flex());
    second.restore(&state).unwrap();
    assert_eq!(second.steps_done, 5);
    for _ in 0..3 {
        let (l1, _) = first.step(pairs);
        let (l2, _) = second.step(pairs);
        assert_eq!(l1, l2);
    }
    // The same weights (the records differ in their parameter ids, not in their values).
    let (mut p1, mut p2) = (policy(0), policy(0));
    (p1.net, p2.net) = (first.policy_net(), second.policy_net());
    let state_in = [0.2f32, -0.7, 0.4];
    assert_eq!(
        p1.mean_and_log_std(&state_in),
        p2.mean_and_log_std(&state_in)
    );
    // Damaged bytes are an error, not a crash.
    let mut bad = state.clone();
    bad.theta.truncate(10);
    assert!(second.restore(&bad).is_err());
    let mut bad = state;
    bad.optimizer = vec![1, 2, 3];
    assert!(second.restore(&bad).is_err());
}

#[test]
fn a_gaussian_policy_file_reads_back_as_itself_and_is_refused_as_a_diffusion_one() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    let p = policy(8);
    save_gaussian_policy(&path, &p, Default::default()).unwrap();
    let device = Device::flex();
    let (back, meta) = load_gaussian_policy(&path, &device).unwrap();
    assert_eq!(meta["policy_kind"], "gaussian");
    let state = [0.1f32, 0.2, -0.3];
    assert_eq!(back.mean_and_log_std(&state), p.mean_and_log_std(&state));
    let (any, _) = load_any_policy(&path, None, &device).unwrap();
    assert!(matches!(any, Policy::Gaussian(_)));
    assert_eq!((any.obs_dim(), any.act_dim(), any.horizon()), (3, 2, 1));
    let err = load_policy(&path, None, &device).unwrap_err().to_string();
    assert!(
        err.contains("gaussian policy, not a diffusion one"),
        "{err}"
    );
}

#[test]
fn the_shape_counts_its_weights_and_refuses_what_no_file_should_ask_for() {
    let p = policy(9);
    assert_eq!(
        shape().weights(),
        burn::module::Module::num_params(&p.net),
        "weights() counts what the network holds"
    );
    let huge = GaussianConfig {
        hidden: 8192,
        layers: 16,
        ..shape()
    };
    assert!(huge.validate().is_err());
    let flat = GaussianConfig {
        log_std_min: 2.0,
        log_std_max: 2.0,
        ..shape()
    };
    assert!(flat.validate().is_err());
    assert!(shape().validate().is_ok());
}
