//! The latent-conditioned extension (the paper's section 4 and appendix F): a categorical code
//! given to the U-Net, the posterior q_φ(z | τ⁰) that labels windows, and its
//! mutual-information term.

use burn::prelude::*;
use dpail_algo::objective::{Windows, mutual_information};
use dpail_algo::{DpailConfig, Trainer};
use dpail_model::{DiffusionPolicy, ModelConfig, load_policy, save_policy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

mod support;
use support::{FOUR_MODES, bc_on_four_modes, bc_trainer, policy, small};

fn latent(obs: usize, act: usize, horizon: usize, codes: usize) -> ModelConfig {
    ModelConfig {
        latent_codes: codes,
        latent_hidden: 64,
        ..small(obs, act, horizon)
    }
}

fn logits(rows: &[[f32; 3]]) -> Tensor<2> {
    let v: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(v, [rows.len(), 3]), &Device::flex())
}

fn value(t: Tensor<1>) -> f64 {
    t.into_data().try_to_vec::<f32>().unwrap()[0] as f64
}

#[test]
fn mutual_information_at_known_points() {
    // Confident and evenly used: MI = H(z) = ln 3.
    let (mi, h) = mutual_information(logits(&[
        [30.0, 0.0, 0.0],
        [0.0, 30.0, 0.0],
        [0.0, 0.0, 30.0],
    ]));
    assert!((value(mi) - 3f64.ln()).abs() < 1e-4);
    assert!((value(h) - 3f64.ln()).abs() < 1e-4);
    // One code for every window: no information, whatever the confidence.
    let (mi, h) = mutual_information(logits(&[[30.0, 0.0, 0.0], [30.0, 0.0, 0.0]]));
    assert!(value(mi).abs() < 1e-4 && value(h).abs() < 1e-4);
    // A uniform posterior: the codes are used evenly but say nothing about the window.
    let (mi, h) = mutual_information(logits(&[[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]));
    assert!(value(mi).abs() < 1e-5);
    assert!((value(h) - 3f64.ln()).abs() < 1e-5);
    // Two confident windows on two codes of three: ln 2.
    let (mi, _) = mutual_information(logits(&[[30.0, 0.0, 0.0], [0.0, 30.0, 0.0]]));
    assert!((value(mi) - 2f64.ln()).abs() < 1e-4);
}

#[test]
fn a_code_changes_the_output_and_policy_files_carry_it() {
    let cfg = latent(4, 2, 8, 3);
    let p = policy(&cfg, 1);
    assert_eq!(p.net.latent_codes(), 3);
    let states = vec![0.1, 0.2, 0.3, 0.4];
    let sample = |p: &DiffusionPolicy, z: usize| {
        p.sample_windows_coded(&states, Some(&[z]), 1.0, &mut ChaCha8Rng::seed_from_u64(3))
    };
    let (a, b) = (sample(&p, 0), sample(&p, 1));
    assert!(
        dpail_model::max_abs_diff(&a, &b) > 1e-3,
        "codes 0 and 1 gave the same window"
    );
    // The first state is the observed one whatever the code.
    for w in [&a, &b] {
        assert_eq!(&w[..4], &states[..]);
    }
    // The unconditioned net of the same shape has fewer parameters: the embedding and the
    // posterior are in the module.
    let plain = policy(
        &ModelConfig {
            latent_codes: 0,
            ..cfg.clone()
        },
        1,
    );
    let extra = 3 * 16 + (8 * 6 * 64 + 64) + (64 * 64 + 64) + (64 * 3 + 3);
    assert_eq!(p.num_params(), plain.num_params() + extra);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    save_policy(&path, &p, Default::default()).unwrap();
    let device = Device::flex();
    let (q, _) = load_policy(&path, Some(&cfg), &device).unwrap();
    assert_eq!(q.config.latent_codes, 3);
    for z in 0..3 {
        let (x, y) = (sample(&p, z), sample(&q, z));
        assert!(
            x.iter().zip(&y).all(|(u, v)| u.to_bits() == v.to_bits()),
            "code {z}"
        );
    }
    let x = Tensor::<3>::from_data(TensorData::new(vec![0.25f32; 48], [1, 8, 6]), &device);
    let lp: Vec<f32> = p
        .net
        .posterior_logits(x.clone())
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let lq: Vec<f32> = q
        .net
        .posterior_logits(x)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert_eq!(lp, lq, "the posterior survives the file");
    // Another number of codes, or none, is another shape.
    for k in [0, 4] {
        let other = ModelConfig {
            latent_codes: k,
            ..cfg.clone()
        };
        let err = load_policy(&path, Some(&other), &device)
            .unwrap_err()
            .to_string();
        assert!(err.contains("another shape"), "{err}");
    }
    // No codes given: each window's drawn from the prior, the same for the same seed.
    let many = vec![0.1f32; 4 * 16];
    let draw = |seed| p.sample_windows(&many, 1.0, &mut ChaCha8Rng::seed_from_u64(seed));
    assert_eq!(draw(7), draw(7));
}

/// Diffusion-BC on four separated modes with four codes: the posterior comes to split the
/// windows by mode (the mutual information near ln 4), and the policy sampled with one code
/// lands mostly in one mode, a different one per code.
#[test]
fn each_code_comes_to_pick_one_of_four_modes() {
    let h = 4;
    let cfg = latent(1, 2, h, 4);
    let p = policy(&cfg, 12);
    let modes = FOUR_MODES;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut t = bc_trainer(&p);
    let mut mi = Vec::new();
    bc_on_four_modes(&mut t, &mut rng, h, 2500, |t| {
        mi.push(t.last_latent().mutual_information)
    });
    let late = mi[mi.len() - 100..].iter().sum::<f64>() / 100.0;
    assert!(
        mi[0] < 0.5,
        "the untrained posterior already splits: {}",
        mi[0]
    );
    assert!(late > 0.9 * 4f64.ln(), "mutual information {late} of ln 4");
    let mut trained = p.clone();
    trained.net = t.theta_plain();
    let mut picked = Vec::new();
    for z in 0..4 {
        let codes = vec![z; 200];
        let actions = trained.sample_actions_coded(
            &[0.0; 200],
            Some(&codes),
            1.0,
            &mut ChaCha8Rng::seed_from_u64(5),
        );
        let mut counts = [0usize; 4];
        for w in actions.chunks_exact(h * 2) {
            let nearest = (0..4)
                .min_by(|&a, &b| {
                    let d = |m: usize| (w[0] - modes[m][0]).powi(2) + (w[1] - modes[m][1]).powi(2);
                    d(a).total_cmp(&d(b))
                })
                .unwrap();
            counts[nearest] += 1;
        }
        let (best, &n) = counts.iter().enumerate().max_by_key(|(_, n)| **n).unwrap();
        assert!(
            n >= 160,
            "code {z}: modes {counts:?} (≥ 80 % in one wanted)"
        );
        picked.push(best);
    }
    picked.sort();
    assert_eq!(picked, vec![0, 1, 2, 3], "every mode has its code");
}

/// θ and θ_old see the same code for a window (drawn once from the posterior), so at θ = θ_old
/// both terms sit at log σ(0); a step then trains θ and the posterior, and a restored trainer
/// continues exactly, posterior included.
#[test]
fn the_bound_at_theta_old_is_log_sigmoid_zero_with_codes_and_a_restore_continues_exactly() {
    let cfg = latent(3, 2, 8, 3);
    let p = policy(&cfg, 1);
    let d = cfg.transition_dim();
    let windows = |seed| -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..16 * 8 * d)
            .map(|_| (rng.sample::<f64, _>(StandardNormal) * 0.5).clamp(-1.0, 1.0) as f32)
            .collect()
    };
    let (ex, gen_) = (windows(2), windows(3));
    fn w(v: &[f32]) -> Windows<'_> {
        Windows { data: v, count: 16 }
    }
    let dcfg = DpailConfig {
        generated_old_error: dpail_algo::GeneratedOldError::Raw,
        ..DpailConfig::default()
    };
    let mut t = Trainer::new(&p, dcfg, &Device::flex());
    let s = t.evaluate(w(&ex), w(&gen_), 9);
    let want = 2.0 * 0.5f64.ln();
    assert!((s.l_expert + s.l_generated - want).abs() < 1e-6, "{s:?}");
    let first = t.dpail_step(w(&ex), w(&gen_));
    assert!(first.latent.code_entropy > 0.0, "{first:?}");
    let saved = t.state();
    let mut u = Trainer::new(&p, t.config.clone(), &Device::flex());
    u.restore(&saved).unwrap();
    for _ in 0..2 {
        let (a, b) = (
            t.dpail_step(w(&ex), w(&gen_)),
            u.dpail_step(w(&ex), w(&gen_)),
        );
        assert_eq!(a, b);
    }
}
