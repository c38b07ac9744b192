//! The latent-conditioned extension (the paper's section 4 and appendix F): a categorical code
//! given to the U-Net, the posterior q_φ(z | τ⁰) that labels windows, and its
//! mutual-information term.

use burn::prelude::*;
use dpail_algo::objective::{Windows, mutual_information};
use dpail_algo::{DpailConfig, EpisodeCodes, LatentPosterior, Trainer};
use dpail_model::{DiffusionPolicy, ModelConfig, load_policy, save_policy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

mod support;
use support::{
    FOUR_MODES, bc_on_four_modes, bc_trainer, mode_samples, point_windows, policy, small,
};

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

fn episode_trainer(p: &DiffusionPolicy, per_episode: usize, lr: f64) -> Trainer {
    let dcfg = DpailConfig {
        latent_posterior: LatentPosterior::Episode,
        episode_windows: per_episode,
        generated_old_error: dpail_algo::GeneratedOldError::Raw,
        lr,
        ..DpailConfig::default()
    };
    Trainer::new(p, dcfg, &Device::flex())
}

fn rows(t: Tensor<2>) -> Vec<Vec<f32>> {
    let k = t.dims()[1];
    let v: Vec<f32> = t.into_data().try_to_vec().unwrap();
    v.chunks(k).map(<[f32]>::to_vec).collect()
}

/// The episode posterior is the product of its windows' posteriors, renormalised, and only
/// a latent-conditioned trainer with it asks for demonstrations; a generated window is
/// denoised with the code its actor drew, so a step on generated windows all of code 2
/// moves code 2's embedding and no other.
#[test]
fn the_episode_posterior_pools_a_demonstration_and_generated_windows_keep_their_actors_codes() {
    let cfg = latent(3, 2, 8, 3);
    let p = policy(&cfg, 1);
    let d = cfg.transition_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut windows = |n: usize| -> Vec<f32> {
        (0..n * 8 * d)
            .map(|_| (rng.sample::<f64, _>(StandardNormal) * 0.5).clamp(-1.0, 1.0) as f32)
            .collect()
    };
    let t = episode_trainer(&p, 4, 2e-4);
    assert_eq!(t.episode_windows(), 4);
    let window_mode = Trainer::new(&p, DpailConfig::default(), &Device::flex());
    assert_eq!(window_mode.episode_windows(), 0);
    let plain = policy(
        &ModelConfig {
            latent_codes: 0,
            ..cfg.clone()
        },
        1,
    );
    assert_eq!(episode_trainer(&plain, 4, 2e-4).episode_windows(), 0);
    assert!(
        episode_trainer(&plain, 4, 2e-4)
            .posterior(&[], 0, 4)
            .is_empty()
    );

    // Two demonstrations of 4 windows: each one's posterior is softmax(mean log q(· | w)).
    let ctx = windows(8);
    let pooled = t.posterior(&ctx, 2, 4);
    let alone = t.posterior(&ctx, 8, 1);
    for (g, want) in pooled.chunks(3).enumerate() {
        let mean_log: Vec<f64> = (0..3)
            .map(|z| {
                (0..4)
                    .map(|j| (alone[(g * 4 + j) * 3 + z] as f64).ln())
                    .sum::<f64>()
                    / 4.0
            })
            .collect();
        let norm: f64 = mean_log.iter().map(|l| l.exp()).sum();
        for z in 0..3 {
            let got = mean_log[z].exp() / norm;
            assert!(
                (got - want[z] as f64).abs() < 1e-5,
                "demo {g} code {z}: {got} vs {want:?}"
            );
        }
    }
    // Pooling the same window four times is that window's posterior.
    let one = windows(1);
    let four: Vec<f32> = one.iter().cycle().take(4 * one.len()).copied().collect();
    let (a, b) = (t.posterior(&one, 1, 1), t.posterior(&four, 1, 4));
    assert!(
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6),
        "{a:?} {b:?}"
    );

    // Generated windows only, every one of code 2: only code 2's embedding row moves.
    let mut t = episode_trainer(&p, 4, 2e-4);
    let gen_ = windows(16);
    let before = rows(t.theta_plain().code_embedding().unwrap());
    let codes = [2u32; 16];
    let s = t.dpail_step_coded(
        Windows {
            data: &[],
            count: 0,
        },
        Windows {
            data: &gen_,
            count: 16,
        },
        EpisodeCodes {
            expert_episodes: Some(&[]),
            generated: Some(&codes),
        },
    );
    assert!(s.l_generated.is_finite(), "{s:?}");
    let after = rows(t.theta_plain().code_embedding().unwrap());
    assert_eq!(before[0], after[0], "code 0 moved");
    assert_eq!(before[1], after[1], "code 1 moved");
    assert!(
        dpail_model::max_abs_diff(&before[2], &after[2]) > 0.0,
        "code 2 did not move"
    );
}

/// Diffusion-BC on demonstrations of two kinds that share their first half (the same
/// windows) and part in the second: the episode posterior comes to give each kind its own
/// code, the shared windows included (the mutual information over demonstrations near
/// ln 2), which a posterior over single windows cannot do for the shared half.
#[test]
fn the_episode_posterior_gives_each_kind_of_demonstration_its_code() {
    let h = 4;
    let cfg = latent(1, 2, h, 2);
    let p = policy(&cfg, 3);
    let mut t = episode_trainer(&p, 4, 2e-3);
    let ends = [FOUR_MODES[0], FOUR_MODES[2]];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // A demonstration of kind c: two windows near the origin, then two near mode c.
    let demo = |rng: &mut ChaCha8Rng, c: usize| -> Vec<f32> {
        let mut pts = mode_samples(rng, &[[0.0, 0.0]], 2, 0.05);
        pts.extend(mode_samples(rng, &[ends[c]], 2, 0.05));
        point_windows(&pts, h)
    };
    let mut mi = Vec::new();
    for _ in 0..400 {
        let (mut batch, mut ctx) = (Vec::new(), Vec::new());
        for _ in 0..64 {
            let c = rng.random_range(0..2);
            let windows = demo(&mut rng, c);
            let j = rng.random_range(0..4);
            batch.extend_from_slice(&windows[j * h * 3..(j + 1) * h * 3]);
            ctx.extend(windows);
        }
        t.bc_step_coded(
            Windows {
                data: &batch,
                count: 64,
            },
            1.0,
            Some(&ctx),
        );
        mi.push(t.last_latent().mutual_information);
    }
    let late = mi[mi.len() - 20..].iter().sum::<f64>() / 20.0;
    assert!(
        mi[0] < 0.3,
        "the untrained posterior already splits: {}",
        mi[0]
    );
    assert!(late > 0.9 * 2f64.ln(), "mutual information {late} of ln 2");
    // Fresh demonstrations: one code per kind, the two kinds' codes different.
    let code_of = |rng: &mut ChaCha8Rng, c: usize| {
        let q = t.posterior(&demo(rng, c), 1, 4);
        usize::from(q[1] > q[0])
    };
    let (a, b) = (code_of(&mut rng, 0), code_of(&mut rng, 1));
    assert_ne!(a, b);
    for _ in 0..20 {
        assert_eq!(code_of(&mut rng, 0), a);
        assert_eq!(code_of(&mut rng, 1), b);
    }
    // What `dpail eval` reports: whole demonstrations of 16 transitions (each window of the
    // four read, at transitions 0, 4, 8 and 12, one of the points above), and one too short.
    let mut trained = p.clone();
    trained.net = t.theta_plain();
    let demo_rows = |rng: &mut ChaCha8Rng, c: usize| -> (Vec<f32>, Vec<f32>) {
        let w = demo(rng, c);
        let actions: Vec<f32> = w
            .chunks(h * 3)
            .flat_map(|win| win.chunks(3).flat_map(|r| [r[1], r[2]]).collect::<Vec<_>>())
            .collect();
        (vec![0.0; 16], actions)
    };
    let demos: Vec<(Vec<f32>, Vec<f32>)> = (0..10).map(|i| demo_rows(&mut rng, i % 2)).collect();
    let mut views: Vec<(&[f32], &[f32])> = demos.iter().map(|(o, a)| (&o[..], &a[..])).collect();
    views.push((&[0.0; 3], &[0.0; 6]));
    let codes = dpail_algo::objective::demonstration_codes(&trained, &views, 4, &Device::flex());
    let want: Vec<Option<usize>> = (0..10)
        .map(|i| Some(if i % 2 == 0 { a } else { b }))
        .chain([None])
        .collect();
    assert_eq!(codes, want);
}
