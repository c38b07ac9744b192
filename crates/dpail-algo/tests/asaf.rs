//! ASAF's core: its loss where θ = θ_old is 2 ln 2, a step separates expert from generated
//! windows, repeated steps move the policy towards the expert and away from what it generated,
//! θ_old follows θ at an iteration's end, a restored trainer takes the same steps, and a padded
//! window's padding takes no part in a step.

use burn::prelude::*;
use dpail_algo::asaf::{AsafConfig, AsafTrainer};
use dpail_algo::bc::BcConfig;
use dpail_algo::objective::Windows;
use dpail_algo::{TrainerState, WindowTag};
use dpail_model::{GaussianConfig, GaussianPolicy, Normalizer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const OBS: usize = 2;
const ACT: usize = 1;
const W: usize = 4;

/// Held while a trainer is seeded and built: the device's seed is global, and the tests of
/// this file run side by side.
static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn trainer(seed: u64) -> AsafTrainer {
    let _init = INIT.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex();
    device.seed(seed);
    let shape = GaussianConfig {
        obs_dim: OBS,
        act_dim: ACT,
        hidden: 16,
        ..GaussianConfig::default()
    };
    let policy = GaussianPolicy::new(shape, Normalizer::identity(OBS + ACT), &device);
    let config = AsafConfig {
        lr: 3e-3,
        window: W,
        ..AsafConfig::default()
    };
    AsafTrainer::new(&policy, config, BcConfig::default(), &device)
}

/// `n` windows of W rows [s0, s1, a]: random states, the action `action` plus a little noise.
fn windows(n: usize, action: f32, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * W)
        .flat_map(|_| {
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                action + rng.random_range(-0.05..0.05),
            ]
        })
        .collect()
}

fn batch(data: &[f32]) -> Windows<'_> {
    Windows {
        data,
        count: data.len() / (W * (OBS + ACT)),
    }
}

/// The policy's mean action at the states of `data`'s rows, averaged.
fn mean_action(t: &AsafTrainer, data: &[f32], snapshot: bool) -> f64 {
    let net = if snapshot {
        t.snapshot().clone()
    } else {
        t.policy_net()
    };
    let rows = data.len() / (OBS + ACT);
    let states: Vec<f32> = data
        .chunks_exact(OBS + ACT)
        .flat_map(|r| r[..OBS].to_vec())
        .collect();
    let x = Tensor::<2>::from_data(TensorData::new(states, [rows, OBS]), &Device::flex());
    let (mean, _) = net.forward(x);
    let v = mean.into_data().try_to_vec::<f32>().unwrap();
    v.iter().map(|&m| m as f64).sum::<f64>() / rows as f64
}

#[test]
fn where_theta_is_theta_old_the_loss_is_two_ln_two_and_both_arguments_zero() {
    // D = σ(S_θ − S_old) = 1/2 on every window: each term is ln ½.
    let t = trainer(0);
    let (e, g) = (windows(8, 0.5, 1), windows(8, -0.5, 2));
    let s = t.evaluate(batch(&e), batch(&g));
    assert!(
        (s.loss - 2.0 * std::f64::consts::LN_2).abs() < 1e-5,
        "{s:?}"
    );
    assert!((s.l_expert + std::f64::consts::LN_2).abs() < 1e-5);
    assert!(s.gap_expert.abs() < 1e-5 && s.gap_generated.abs() < 1e-5);
    assert_eq!(s.terms.kappa_generated, 1.0);
    // Without generated windows, the expert term alone.
    let s = t.evaluate(batch(&e), batch(&[]));
    assert!((s.loss - std::f64::consts::LN_2).abs() < 1e-5, "{s:?}");
}

#[test]
fn a_step_separates_expert_from_generated_windows_and_lowers_the_loss() {
    let mut t = trainer(0);
    let (e, g) = (windows(16, 0.5, 1), windows(16, -0.5, 2));
    let before = t.step(batch(&e), batch(&g));
    assert!(before.grad_norm > 0.0);
    let after = t.evaluate(batch(&e), batch(&g));
    assert!(after.loss < before.loss, "{} → {}", before.loss, after.loss);
    // θ finds the expert windows more likely than θ_old does, the generated ones less.
    assert!(
        after.gap_expert > 0.0 && after.gap_generated > 0.0,
        "{after:?}"
    );
    assert_eq!(t.steps_done(), 1);
}

#[test]
fn steps_move_the_policy_towards_the_expert_and_theta_old_follows_at_the_iteration_end() {
    let mut t = trainer(0);
    let (e, g) = (windows(32, 0.5, 1), windows(32, -0.5, 2));
    let start = mean_action(&t, &e, false);
    for _ in 0..200 {
        t.step(batch(&e), batch(&g));
    }
    let moved = mean_action(&t, &e, false);
    // Towards the expert's +0.5, away from the generator's −0.5; θ_old has not moved yet.
    assert!(moved > start + 0.2, "mean action {start} → {moved}");
    assert!((mean_action(&t, &e, true) - start).abs() < 1e-6);
    let s = t.evaluate(batch(&e), batch(&g));
    assert!(s.loss < std::f64::consts::LN_2, "{s:?}");
    t.update_snapshot();
    assert!((mean_action(&t, &e, true) - moved).abs() < 1e-6);
    let s = t.evaluate(batch(&e), batch(&g));
    assert!(
        (s.loss - 2.0 * std::f64::consts::LN_2).abs() < 1e-5,
        "{s:?}"
    );
}

/// θ, θ_old and the steps taken (the optimiser's bytes are not compared: burn writes its record
/// in another order after a round trip; the steps a trainer takes show its moments instead).
fn weights(t: &AsafTrainer) -> (Vec<u8>, Vec<u8>, u64) {
    let s = t.state();
    (s.theta, s.snapshot, s.steps_done)
}

#[test]
fn a_restored_trainer_takes_the_same_steps_and_damaged_state_changes_nothing() {
    let (e, g) = (windows(8, 0.5, 1), windows(8, -0.5, 2));
    let mut a = trainer(0);
    for _ in 0..5 {
        a.step(batch(&e), batch(&g));
    }
    a.update_snapshot();
    a.step(batch(&e), batch(&g));
    let saved = a.state();
    let mut b = trainer(7);
    b.restore(&saved).unwrap();
    assert_eq!(weights(&b), weights(&a));
    for _ in 0..3 {
        assert_eq!(a.step(batch(&e), batch(&g)), b.step(batch(&e), batch(&g)));
    }
    assert_eq!(weights(&a), weights(&b));
    // A damaged θ_old, θ or optimiser is an error and leaves the trainer as it was: its next
    // step is a fresh trainer's.
    for damage in 0..3 {
        let mut c = trainer(7);
        let fresh = weights(&c);
        let mut bad: TrainerState = saved.clone();
        let field = match damage {
            0 => &mut bad.snapshot,
            1 => &mut bad.theta,
            _ => &mut bad.optimizer,
        };
        field.truncate(field.len() / 2);
        assert!(c.restore(&bad).is_err(), "damaged field {damage} restored");
        assert_eq!(
            weights(&c),
            fresh,
            "damaged field {damage} changed the trainer"
        );
        let mut d = trainer(7);
        assert_eq!(c.step(batch(&e), batch(&g)), d.step(batch(&e), batch(&g)));
    }
}

#[test]
fn a_padded_windows_padding_takes_no_part_in_a_step() {
    // Generated windows that fell after 1–3 transitions, their first W − T rows padding.
    let (e, g) = (windows(8, 0.5, 1), windows(8, -0.5, 2));
    let tags: Vec<WindowTag> = (0..8)
        .map(|b| WindowTag {
            terminal: true,
            code: 0,
            pad: 1 + b as u32 % 3,
        })
        .collect();
    let fill = |value: f32| {
        let mut g = g.clone();
        for (b, tag) in tags.iter().enumerate() {
            let start = b * W * (OBS + ACT);
            g[start..start + tag.pad as usize * (OBS + ACT)].fill(value);
        }
        g
    };
    // Every run starts from one state (a trainer's initialisation draws from the device's
    // seed, which tests running beside this one also set).
    let start = trainer(4).state();
    let run = |g: &[f32], tags: &[WindowTag]| {
        let mut t = trainer(4);
        t.restore(&start).unwrap();
        let stats: Vec<String> = (0..3)
            .map(|_| format!("{:?}", t.step_tagged(batch(&e), batch(g), tags)))
            .collect();
        // θ's mean action (its bytes carry fresh parameter ids).
        (stats, mean_action(&t, &e, false).to_bits())
    };
    let (a, b) = (fill(0.3), fill(-7.0));
    assert_eq!(run(&a, &tags), run(&b, &tags));
    assert_ne!(run(&a, &[]), run(&b, &[]), "unmasked, the padding counts");
}
