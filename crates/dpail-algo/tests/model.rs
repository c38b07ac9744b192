//! The diffusion policy and the DPAIL objective on the CPU backend (flex).

use burn::prelude::*;
use dpail_algo::objective::Windows;
use dpail_algo::{DpailConfig, ErrorSpace, GeneratedOldError, Trainer};
use dpail_model::{
    DiffusionPolicy, ModelConfig, Normalizer, Prediction, Sampler, load_policy, save_policy,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

mod support;
use support::{
    FOUR_MODES, bc_on_four_modes, bc_trainer, mode_samples, point_windows, policy, small,
};

fn random_windows(n: usize, len: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * len)
        .map(|_| (rng.sample::<f64, _>(StandardNormal) * 0.5).clamp(-1.0, 1.0) as f32)
        .collect()
}

#[test]
fn peer_configuration_has_the_peers_parameter_count() {
    // The PyTorch peer's U-Net: dim 32, dim_mults (1,4,8), maze2d shape, ≈ 3.68 M parameters.
    let cfg = ModelConfig::default();
    let n = policy(&cfg, 0).num_params();
    assert!((3_600_000..3_760_000).contains(&n), "{n} parameters");
    assert!(
        ModelConfig {
            horizon: 6,
            ..cfg.clone()
        }
        .validate()
        .is_err()
    );
    assert!(ModelConfig { horizon: 4, ..cfg }.validate().is_ok());
}

#[test]
fn surrogate_is_two_log_sigmoid_zero_when_theta_is_the_snapshot() {
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 1);
    let d = cfg.transition_dim();
    let (ex, gen_) = (random_windows(16, 8 * d, 2), random_windows(16, 8 * d, 3));
    let dcfg = DpailConfig {
        generated_old_error: GeneratedOldError::Raw,
        ..DpailConfig::default()
    };
    let mut t = Trainer::new(&p, dcfg, &Device::flex());
    let s = t.evaluate(
        Windows {
            data: &ex,
            count: 16,
        },
        Windows {
            data: &gen_,
            count: 16,
        },
        9,
    );
    let want = 2.0 * (0.5f64).ln();
    assert!((s.l_expert + s.l_generated - want).abs() < 1e-6, "{s:?}");
    assert!((s.loss + want).abs() < 1e-6);
    let step = t.dpail_step(
        Windows {
            data: &ex,
            count: 16,
        },
        Windows {
            data: &gen_,
            count: 16,
        },
    );
    assert!(
        step.grad_norm.is_finite() && step.grad_norm > 0.0,
        "{step:?}"
    );
}

/// log σ(x), computed stably.
fn log_sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        -(-x).exp().ln_1p()
    } else {
        x - x.exp().ln_1p()
    }
}

/// A small policy (obs 3, act 2, H 8) and 16 expert and 16 generated random windows for it.
fn sixteen_and_sixteen() -> (DiffusionPolicy, Vec<f32>, Vec<f32>) {
    let cfg = small(3, 2, 8);
    let d = cfg.transition_dim();
    let (ex, gen_) = (random_windows(16, 8 * d, 2), random_windows(16, 8 * d, 3));
    (policy(&cfg, 1), ex, gen_)
}

/// A batch of 16 windows.
fn w(v: &[f32]) -> Windows<'_> {
    Windows { data: v, count: 16 }
}

#[test]
fn adaptive_generated_kappa_sets_the_median_argument_at_each_iterations_end() {
    // κ_G ← target / mean over the iteration's steps of the median gap e_θ − ê_old; it holds
    // within an iteration, survives a checkpoint, and stays put without the setting.
    let (p, ex, gen_) = sixteen_and_sixteen();
    let target = 2.0;
    let dcfg = DpailConfig {
        generated_old_error: GeneratedOldError::Zero,
        generated_median_arg: target,
        ..DpailConfig::default()
    };
    let mut t = Trainer::new(&p, dcfg.clone(), &Device::flex());
    assert_eq!(t.generated_kappa(), 100.0);
    let mut gaps = Vec::new();
    for _ in 0..3 {
        let s = t.dpail_step(w(&ex), w(&gen_));
        assert_eq!(
            s.terms.kappa_generated, 100.0,
            "κ_G holds within an iteration"
        );
        gaps.push(s.terms.arg_generated[1] / 100.0);
    }
    let gap = gaps.iter().sum::<f64>() / 3.0;
    assert!(
        gap > 0.0,
        "with ê_old = 0 the gaps are θ's errors: {gaps:?}"
    );
    t.update_snapshot();
    let raw = target / gap;
    let want = raw.clamp(1.0, 10_000.0);
    assert!(
        (t.generated_kappa() - want).abs() < 1e-9 * want,
        "{} vs {want}",
        t.generated_kappa()
    );
    assert_ne!(t.generated_kappa(), 100.0);
    let s = t.dpail_step(w(&ex), w(&gen_));
    assert_eq!(s.terms.kappa_generated, t.generated_kappa());
    // A resumed trainer carries the adapted κ_G.
    let state = t.state();
    let mut resumed = Trainer::new(&p, dcfg.clone(), &Device::flex());
    resumed.restore(&state).unwrap();
    assert_eq!(resumed.generated_kappa(), t.generated_kappa());
    // Without the setting κ_G is the config's at every iteration.
    let mut fixed = Trainer::new(
        &p,
        DpailConfig {
            generated_median_arg: 0.0,
            generated_kappa: Some(50.0),
            ..dcfg.clone()
        },
        &Device::flex(),
    );
    fixed.dpail_step(w(&ex), w(&gen_));
    fixed.update_snapshot();
    assert_eq!(fixed.generated_kappa(), 50.0);
    // The range bounds the move: a factor of 1 keeps κ_G at κ; the rule's own value needs a
    // range of at least its distance from κ.
    let far = (100.0 / raw).max(raw / 100.0);
    for (range, expect) in [(1.0, 100.0), (far * 2.0, raw)] {
        let mut t = Trainer::new(
            &p,
            DpailConfig {
                generated_kappa_range: range,
                ..dcfg.clone()
            },
            &Device::flex(),
        );
        for _ in 0..3 {
            t.dpail_step(w(&ex), w(&gen_));
        }
        t.update_snapshot();
        assert!(
            (t.generated_kappa() - expect).abs() < 1e-9 * expect,
            "range {range}: {} vs {expect}",
            t.generated_kappa()
        );
    }
}

#[test]
fn every_generated_term_variant_matches_its_formula_at_theta_old() {
    // θ = θ_old with one ε for both: the expert term is log σ(0) in every variant, and the
    // generated term is log σ(κ_G·(e − ê)) with ê the variant's stand-in for θ_old's error.
    let (p, ex, gen_) = sixteen_and_sixteen();
    let base = Trainer::new(&p, DpailConfig::default(), &Device::flex());
    let e = base.window_errors(w(&ex), w(&gen_), 9);
    for (a, b) in e.generated_theta.iter().zip(&e.generated_old) {
        assert!((a - b).abs() < 1e-5, "θ = θ_old: {a} vs {b}");
    }
    let mut sorted = e.generated_old.clone();
    sorted.sort_by(f64::total_cmp);
    // A clip level inside the errors' range, so it binds on some windows and not on others.
    let max = sorted[8];
    assert!(sorted[0] < max && max < sorted[15], "{sorted:?}");
    let kappa = 1.0;
    for old_error in [
        GeneratedOldError::Clip { max },
        GeneratedOldError::Zero,
        GeneratedOldError::Raw,
    ] {
        for generated_kappa in [None, Some(0.25)] {
            let dcfg = DpailConfig {
                kappa,
                generated_kappa,
                generated_old_error: old_error,
                ..DpailConfig::default()
            };
            let t = Trainer::new(&p, dcfg, &Device::flex());
            let s = t.evaluate(w(&ex), w(&gen_), 9);
            let kg = generated_kappa.unwrap_or(kappa);
            let args: Vec<f64> = e
                .generated_theta
                .iter()
                .zip(&e.generated_old)
                .map(|(&eth, &eold)| {
                    let e_hat = match old_error {
                        GeneratedOldError::Clip { max } => eold.min(max),
                        GeneratedOldError::Zero => 0.0,
                        GeneratedOldError::Raw => eold,
                    };
                    kg * (eth - e_hat)
                })
                .collect();
            let want = args.iter().map(|&x| log_sigmoid(x)).sum::<f64>() / 16.0;
            assert!(
                (s.l_generated - want).abs() < 1e-4,
                "{old_error:?}, κ_G {kg}: {} vs {want}",
                s.l_generated
            );
            assert!((s.l_expert - 0.5f64.ln()).abs() < 1e-6, "{s:?}");
            let mut sorted = args.clone();
            sorted.sort_by(f64::total_cmp);
            let median = (sorted[7] + sorted[8]) / 2.0;
            assert!(
                (s.terms.arg_generated[1] - median).abs() < 1e-4 * (1.0 + median.abs()),
                "{old_error:?}: median argument {} vs {median}",
                s.terms.arg_generated[1]
            );
            assert!(s.terms.arg_expert.iter().all(|a| a.abs() < 1e-4));
        }
    }
    // The term left out: nothing from the generated windows.
    let off = Trainer::new(
        &p,
        DpailConfig {
            generated_term: false,
            ..DpailConfig::default()
        },
        &Device::flex(),
    );
    let s = off.evaluate(w(&ex), w(&gen_), 9);
    assert_eq!((s.l_generated, s.gap_generated), (0.0, 0.0));
    assert!((s.loss + 0.5f64.ln()).abs() < 1e-6, "{s:?}");
}

#[test]
fn without_the_generated_term_the_generated_windows_change_nothing() {
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 5);
    let d = cfg.transition_dim();
    let ex = random_windows(8, 8 * d, 1);
    let (gen_a, gen_b) = (random_windows(8, 8 * d, 2), random_windows(8, 8 * d, 3));
    let run = |generated_term: bool, generated: &[f32]| {
        let mut t = Trainer::new(
            &p,
            DpailConfig {
                generated_term,
                generated_old_error: GeneratedOldError::Raw,
                ..DpailConfig::default()
            },
            &Device::flex(),
        );
        let mut last = None;
        for _ in 0..2 {
            let s = t.dpail_step(
                Windows {
                    data: &ex,
                    count: 8,
                },
                Windows {
                    data: generated,
                    count: 8,
                },
            );
            t.update_snapshot();
            last = Some(s);
        }
        (last.unwrap(), flat_params(&t.theta_plain()))
    };
    let (sa, pa) = run(false, &gen_a);
    let (_, pb) = run(false, &gen_b);
    assert_eq!(pa, pb, "the generated windows moved θ with their term off");
    assert_eq!(sa.terms.grad_norm_generated, 0.0);
    assert!(
        (sa.grad_norm - sa.terms.grad_norm_expert).abs() <= 1e-5 * sa.grad_norm,
        "{sa:?}"
    );
    // The control: with the term on, other generated windows give another θ.
    let (so, po) = run(true, &gen_a);
    assert_ne!(po, run(true, &gen_b).1);
    let t = &so.terms;
    assert!(
        t.grad_norm_expert > 0.0 && t.grad_norm_generated > 0.0,
        "{so:?}"
    );
    assert!(
        so.grad_norm <= (t.grad_norm_expert + t.grad_norm_generated) * (1.0 + 1e-5),
        "the whole gradient is the two terms' sum: {so:?}"
    );
}

#[test]
fn a_step_raises_the_surrogate_on_a_fixed_batch() {
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 4);
    let d = cfg.transition_dim();
    let (ex, gen_) = (random_windows(32, 8 * d, 5), random_windows(32, 8 * d, 6));
    let mut t = Trainer::new(&p, DpailConfig::default(), &Device::flex());
    let w = || {
        (
            Windows {
                data: &ex,
                count: 32,
            },
            Windows {
                data: &gen_,
                count: 32,
            },
        )
    };
    let before = {
        let (a, b) = w();
        t.evaluate(a, b, 11)
    };
    // The same noise for the step and the evaluation: the batch is fixed, noise included.
    t.reseed(11);
    let (a, b) = w();
    t.dpail_step(a, b);
    let (a, b) = w();
    let after = t.evaluate(a, b, 11);
    let obj = |s: &dpail_algo::StepStats| s.l_expert + s.l_generated;
    assert!(
        obj(&after) > obj(&before),
        "surrogate {} → {}",
        obj(&before),
        obj(&after)
    );
    assert!(
        after.gap_expert > before.gap_expert,
        "θ should denoise expert windows better than θ_old"
    );
}

#[test]
fn sampling_overwrites_the_first_state_and_stays_finite() {
    let cfg = ModelConfig {
        steps: 50,
        ..small(4, 2, 16)
    };
    let mut p = policy(&cfg, 7);
    p.normalizer = Normalizer {
        mins: vec![0.0, 0.0, -5.0, -5.0, -1.0, -1.0],
        maxs: vec![7.0, 11.0, 5.0, 5.0, 1.0, 1.0],
    };
    let states: Vec<f32> = vec![
        1.03, 1.2, 0.1, -0.2, 5.5, 9.0, -3.0, 4.0, 3.3, 3.3, 0.0, 0.0,
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let w = p.sample_windows(&states, 1.0, &mut rng);
    assert_eq!(w.len(), 3 * 16 * 6);
    assert!(w.iter().all(|v| v.is_finite()));
    for b in 0..3 {
        assert_eq!(
            &w[b * 96..b * 96 + 4],
            &states[b * 4..b * 4 + 4],
            "window {b}"
        );
    }
    let a = p.sample_actions(&states, 0.5, &mut ChaCha8Rng::seed_from_u64(1));
    assert_eq!(a.len(), 3 * 16 * 2);
    assert!(a.iter().all(|v| v.abs() <= 1.0 + 1e-6));
    // Same seed, same samples.
    assert_eq!(
        w,
        p.sample_windows(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(1))
    );
}

/// The few-step sampler: at K = N with η = 1 the DDIM update is the DDPM posterior step, and
/// with the same seed it draws the same noise, so it gives the DDPM sampler's windows up to
/// float rounding; at every K the first state is the given one; η = 0 is deterministic.
#[test]
fn few_step_sampler_is_ddpm_at_every_step_and_inpaints_at_every_k() {
    for prediction in [Prediction::Epsilon, Prediction::Sample] {
        let cfg = ModelConfig {
            steps: 20,
            prediction,
            ..small(4, 2, 16)
        };
        let mut p = policy(&cfg, 11);
        p.normalizer = Normalizer {
            mins: vec![0.0, 0.0, -5.0, -5.0, -1.0, -1.0],
            maxs: vec![7.0, 11.0, 5.0, 5.0, 1.0, 1.0],
        };
        let states: Vec<f32> = vec![1.03, 1.2, 0.1, -0.2, 5.5, 9.0, -3.0, 4.0];
        let sample = |p: &DiffusionPolicy, seed| {
            p.sample_windows(&states, 0.7, &mut ChaCha8Rng::seed_from_u64(seed))
        };
        let ddpm = sample(&p, 4);
        p.sampler = Sampler {
            steps: 20,
            eta: 1.0,
            ..Sampler::default()
        };
        let full = sample(&p, 4);
        let worst = ddpm
            .iter()
            .zip(&full)
            .map(|(a, b)| (a - b).abs() / (1.0 + a.abs()))
            .fold(0f32, f32::max);
        assert!(
            worst < 1e-4,
            "{prediction:?}: K = N differs from DDPM by {worst}"
        );
        for k in [1, 2, 5, 10] {
            for eta in [0.0, 1.0] {
                p.sampler = Sampler {
                    steps: k,
                    eta,
                    ..Sampler::default()
                };
                let w = sample(&p, 4);
                assert!(w.iter().all(|v| v.is_finite()));
                for b in 0..2 {
                    assert_eq!(&w[b * 96..b * 96 + 4], &states[b * 4..b * 4 + 4], "K {k}");
                }
                if k < 20 {
                    assert_ne!(w, ddpm, "K = {k} samples like the 20-step chain");
                }
                if eta == 0.0 {
                    // Only the start noise is drawn, so the same seed gives the same windows
                    // and another seed other ones.
                    assert_eq!(w, sample(&p, 4));
                    assert_ne!(w, sample(&p, 5));
                }
            }
        }
    }
}

#[test]
fn save_then_load_gives_identical_outputs_and_refuses_other_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    let cfg = small(4, 2, 8);
    let mut p = policy(&cfg, 8);
    p.normalizer = Normalizer::fit(&random_windows(20, 6, 1), 6, 4, false);
    save_policy(&path, &p, Default::default()).unwrap();
    let device = Device::flex();
    let (q, _) = load_policy(&path, Some(&cfg), &device).unwrap();
    assert_eq!(q.normalizer, p.normalizer);
    let states = vec![0.1, 0.2, 0.3, 0.4];
    let a = p.sample_windows(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(3));
    let b = q.sample_windows(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(3));
    assert!(
        a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
        "outputs differ after load"
    );
    let other = ModelConfig { dim: 32, ..cfg };
    let err = load_policy(&path, Some(&other), &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("another shape"), "{err}");
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 1;
    std::fs::write(&path, &bytes).unwrap();
    assert!(
        load_policy(&path, None, &device)
            .unwrap_err()
            .to_string()
            .contains("corrupt")
    );
}

fn modes_of(actions: &[f32], h: usize, modes: &[[f32; 2]]) -> Vec<usize> {
    let mut counts = vec![0; modes.len()];
    for w in actions.chunks_exact(h * 2) {
        let (x, y) = (w[0], w[1]);
        let k = (0..modes.len())
            .min_by(|&a, &b| {
                let da = (x - modes[a][0]).powi(2) + (y - modes[a][1]).powi(2);
                let db = (x - modes[b][0]).powi(2) + (y - modes[b][1]).powi(2);
                da.total_cmp(&db)
            })
            .unwrap();
        counts[k] += 1;
    }
    counts
}

#[test]
fn diffusion_bc_covers_four_separated_modes() {
    bc_covers_four_separated_modes(Prediction::Epsilon);
}

#[test]
fn diffusion_bc_predicting_the_sample_covers_four_separated_modes() {
    bc_covers_four_separated_modes(Prediction::Sample);
}

fn bc_covers_four_separated_modes(prediction: Prediction) {
    let h = 4;
    let cfg = ModelConfig {
        steps: 50,
        prediction,
        ..small(1, 2, h)
    };
    let p = policy(&cfg, 12);
    let modes = FOUR_MODES;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut t = bc_trainer(&p);
    bc_on_four_modes(&mut t, &mut rng, h, 2500, |_| {});
    let mut trained = p.clone();
    trained.net = t.theta_plain();
    let actions = trained.sample_actions(&vec![0.0; 1000], 1.0, &mut ChaCha8Rng::seed_from_u64(5));
    let first: Vec<[f32; 2]> = actions.chunks_exact(h * 2).map(|w| [w[0], w[1]]).collect();
    let counts = near_mode_counts(&first, &modes, 0.25);
    assert!(
        counts.iter().all(|&c| c >= 150),
        "samples within 0.25 of each mode, of 1000: {counts:?}"
    );
    // A Gaussian fitted to the same data (mean 0, per-axis std ≈ 0.6) puts its mass between
    // the modes: under 15 % near each.
    let data = mode_samples(&mut rng, &modes, 5000, 0.05);
    let mean = |k: usize| data.iter().map(|p| p[k] as f64).sum::<f64>() / data.len() as f64;
    let std = |k: usize, m: f64| {
        (data.iter().map(|p| (p[k] as f64 - m).powi(2)).sum::<f64>() / data.len() as f64).sqrt()
    };
    let (mx, my) = (mean(0), mean(1));
    let (sx, sy) = (std(0, mx), std(1, my));
    let gauss: Vec<[f32; 2]> = (0..1000)
        .map(|_| {
            let (a, b): (f64, f64) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
            [(mx + sx * a) as f32, (my + sy * b) as f32]
        })
        .collect();
    let g = near_mode_counts(&gauss, &modes, 0.25);
    assert!(
        g.iter().all(|&c| c < 150),
        "the Gaussian baseline unexpectedly covers the modes: {g:?}"
    );
}

fn near_mode_counts(points: &[[f32; 2]], modes: &[[f32; 2]], r: f32) -> Vec<usize> {
    modes
        .iter()
        .map(|m| {
            points
                .iter()
                .filter(|p| (p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2) < r * r)
                .count()
        })
        .collect()
}

#[test]
fn dpail_iterations_move_samples_toward_two_expert_modes() {
    dpail_moves_samples_toward_two_modes(Prediction::Epsilon);
}

#[test]
fn dpail_predicting_the_sample_moves_samples_toward_two_expert_modes() {
    // The same task with a network that predicts x0: the surrogate's noise errors come from
    // the ε its x0 implies.
    dpail_moves_samples_toward_two_modes(Prediction::Sample);
}

fn dpail_moves_samples_toward_two_modes(prediction: Prediction) {
    // A one-step task: the "environment" returns the sampled action, so generated windows are
    // the policy's own samples.
    let h = 4;
    let cfg = ModelConfig {
        steps: 20,
        prediction,
        ..small(1, 2, h)
    };
    let p = policy(&cfg, 21);
    let modes = [[0.5, 0.5], [-0.5, -0.5]];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let dcfg = DpailConfig {
        lr: 1e-3,
        ..DpailConfig::default()
    };
    let mut t = Trainer::new(&p, dcfg, &Device::flex());
    let mut current = p.clone();
    let dist = |a: &[f32]| -> f64 {
        a.chunks_exact(h * 2)
            .map(|w| {
                modes
                    .iter()
                    .map(|m| (((w[0] - m[0]).powi(2) + (w[1] - m[1]).powi(2)) as f64).sqrt())
                    .fold(f64::MAX, f64::min)
            })
            .sum::<f64>()
            / (a.len() / (h * 2)) as f64
    };
    let states = vec![0.0f32; 200];
    let first = current.sample_actions(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(2));
    let d0 = dist(&first);
    for iteration in 0..14 {
        let gen_actions = current.sample_actions(
            &vec![0.0; 128],
            1.0,
            &mut ChaCha8Rng::seed_from_u64(100 + iteration),
        );
        let generated: Vec<[f32; 2]> = gen_actions
            .chunks_exact(h * 2)
            .map(|w| [w[0], w[1]])
            .collect();
        let generated = point_windows(&generated, h);
        for _ in 0..100 {
            let expert = point_windows(&mode_samples(&mut rng, &modes, 64, 0.05), h);
            let k = rng.random_range(0..64);
            let g = &generated[k * h * 3..(k + 64) * h * 3];
            t.dpail_step(
                Windows {
                    data: &expert,
                    count: 64,
                },
                Windows { data: g, count: 64 },
            );
        }
        t.update_snapshot();
        current.net = t.snapshot.clone();
    }
    let last = current.sample_actions(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(2));
    let d1 = dist(&last);
    let counts = modes_of(&last, h, &modes);
    assert!(
        d1 < 0.5 * d0,
        "mean distance to the nearest mode {d0:.3} → {d1:.3}"
    );
    assert!(
        counts.iter().all(|&c| c >= 40),
        "both modes kept: {counts:?}"
    );
}

#[test]
fn restored_trainer_continues_exactly_like_the_original() {
    // What `--resume` relies on: θ, θ_old, Adam's moments and the noise stream all come back.
    let cfg = small(3, 2, 8);
    let d = cfg.transition_dim() * cfg.horizon;
    let device = Device::flex();
    let mut a = Trainer::new(&policy(&cfg, 1), DpailConfig::default(), &device);
    let (x, g) = (random_windows(8, d, 2), random_windows(8, d, 3));
    fn batch(v: &[f32]) -> Windows<'_> {
        Windows {
            data: v,
            count: v.len() / (5 * 8),
        }
    }
    assert_eq!(d, 5 * 8);
    for _ in 0..3 {
        a.dpail_step(batch(&x), batch(&g));
    }
    a.update_snapshot();
    a.dpail_step(batch(&x), batch(&g));
    let saved = a.state();
    // Another init, another seed: everything must come from the saved state.
    let mut b = Trainer::new(
        &policy(&cfg, 7),
        DpailConfig {
            seed: 99,
            ..DpailConfig::default()
        },
        &device,
    );
    b.restore(&saved).unwrap();
    // Adam's record lists parameters in hash order, so compare what it does, not its bytes.
    let again = b.state();
    assert!(again.theta == saved.theta && again.snapshot == saved.snapshot);
    assert_eq!(
        (again.rng_word_pos, again.steps_done),
        (saved.rng_word_pos, saved.steps_done)
    );
    for _ in 0..2 {
        let (sa, sb) = (
            a.dpail_step(batch(&x), batch(&g)),
            b.dpail_step(batch(&x), batch(&g)),
        );
        assert_eq!(sa, sb);
    }
    let (sa, sb) = (a.state(), b.state());
    assert!(
        sa.theta == sb.theta && sa.snapshot == sb.snapshot,
        "weights diverged"
    );
    // A fresh optimiser instead of the saved one gives a different step (the test can fail).
    let mut c = Trainer::new(&policy(&cfg, 1), DpailConfig::default(), &device);
    let mut no_adam = saved.clone();
    no_adam.optimizer = Trainer::new(&policy(&cfg, 1), DpailConfig::default(), &device)
        .state()
        .optimizer;
    c.restore(&no_adam).unwrap();
    c.dpail_step(batch(&x), batch(&g));
    c.dpail_step(batch(&x), batch(&g));
    assert!(c.state().theta != a.state().theta);
}

/// Every float parameter of a net, flattened in visiting order.
fn flat_params(net: &dpail_model::TemporalUnet) -> Vec<f32> {
    struct Flat(Vec<f32>);
    impl burn::module::ModuleVisitor for Flat {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            self.0
                .extend(param.val().into_data().try_to_vec::<f32>().expect("f32"));
        }
    }
    let mut flat = Flat(Vec::new());
    net.visit(&mut flat);
    flat.0
}

#[test]
fn moving_average_blends_snapshot_and_theta_and_hands_back_to_theta() {
    let cfg = small(3, 2, 8);
    let mut t = Trainer::new(&policy(&cfg, 4), DpailConfig::default(), &Device::flex());
    let batch = random_windows(16, 8 * 5, 9);
    for _ in 0..3 {
        t.bc_step(
            Windows {
                data: &batch,
                count: 16,
            },
            1.0,
        );
    }
    let (old, theta) = (flat_params(&t.snapshot), flat_params(&t.theta_plain()));
    assert_ne!(
        old, theta,
        "three BC steps must move θ away from the snapshot"
    );
    t.average_into_snapshot(0.75);
    let avg = flat_params(&t.snapshot);
    for ((a, o), th) in avg.iter().zip(&old).zip(&theta) {
        assert!((a - (0.75 * o + 0.25 * th)).abs() <= 1e-6 * (1.0 + o.abs() + th.abs()));
    }
    assert_eq!(
        flat_params(&t.theta_plain()),
        theta,
        "θ itself is untouched"
    );
    t.theta_from_snapshot();
    assert_eq!(flat_params(&t.theta_plain()), avg);
    // Adam keeps working on the handed-back weights.
    t.bc_step(
        Windows {
            data: &batch,
            count: 16,
        },
        1.0,
    );
    assert_ne!(flat_params(&t.theta_plain()), avg);
}

#[test]
fn dpail_ema_averages_theta_over_updates_and_is_what_a_run_evaluates() {
    // `dpail.eval_ema`: the evaluated policy is keep·average + (1 − keep)·θ after each update,
    // started at θ; θ_old (what the actors sample) is left to `snapshot_update`; a checkpoint
    // carries the average and names it as the weights to evaluate. Without it: θ_old.
    let (p, ex, gen_) = sixteen_and_sixteen();
    let device = Device::flex();
    let config = DpailConfig {
        eval_ema: 0.75,
        ..DpailConfig::default()
    };
    let mut t = Trainer::new(&p, config.clone(), &device);
    let start = flat_params(&t.snapshot);
    assert_eq!(flat_params(t.evaluated()), start, "before an update: θ_old");
    assert!(t.state().extra.is_empty());
    t.dpail_step(w(&ex), w(&gen_));
    let theta1 = flat_params(&t.theta_plain());
    assert_eq!(
        flat_params(t.evaluated()),
        theta1,
        "the first update starts it at θ"
    );
    t.dpail_step(w(&ex), w(&gen_));
    let theta2 = flat_params(&t.theta_plain());
    assert_ne!(theta1, theta2);
    let avg = flat_params(t.evaluated());
    for ((a, t1), t2) in avg.iter().zip(&theta1).zip(&theta2) {
        assert!((a - (0.75 * t1 + 0.25 * t2)).abs() <= 1e-6 * (1.0 + t1.abs() + t2.abs()));
    }
    assert_eq!(
        flat_params(&t.snapshot),
        start,
        "θ_old only moves at an iteration's end"
    );
    // The checkpoint: the average comes back and is the state's evaluated weights.
    let saved = t.state();
    assert_ne!(saved.evaluated_weights(), saved.snapshot.as_slice());
    let mut back = Trainer::new(&policy(&small(3, 2, 8), 5), config, &device);
    back.restore(&saved).unwrap();
    assert_eq!(flat_params(back.evaluated()), avg);
    t.dpail_step(w(&ex), w(&gen_));
    back.dpail_step(w(&ex), w(&gen_));
    assert_eq!(flat_params(back.evaluated()), flat_params(t.evaluated()));
    // A state without one restores to none: the evaluated policy is θ_old again.
    let mut plain = saved.clone();
    plain.extra.clear();
    back.restore(&plain).unwrap();
    assert_eq!(flat_params(back.evaluated()), flat_params(&back.snapshot));
    assert_eq!(plain.evaluated_weights(), plain.snapshot.as_slice());
    // A corrupt average is refused and changes nothing.
    let mut bad = saved.clone();
    bad.extra[0].1.truncate(10);
    let before = back.state();
    assert!(back.restore(&bad).is_err());
    assert!(back.state().theta == before.theta && back.state().extra.is_empty());
    // Without `eval_ema`, updates keep no average.
    let mut off = Trainer::new(&p, DpailConfig::default(), &device);
    off.dpail_step(w(&ex), w(&gen_));
    assert_eq!(flat_params(off.evaluated()), flat_params(&off.snapshot));
    assert!(off.state().extra.is_empty());
}

#[test]
fn an_update_split_over_threads_matches_one_graph() {
    // Two shares of uneven size (7 = 3 + 4 rows): the split must weight them by the batch.
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 21);
    let w = 8 * 5;
    let (expert, generated) = (random_windows(4, w, 1), random_windows(3, w, 2));
    let run = |threads: usize| {
        let mut t = Trainer::new(
            &p,
            DpailConfig {
                threads,
                ..DpailConfig::default()
            },
            &Device::flex(),
        );
        // A first step so θ ≠ θ_old and both terms have gradients.
        let mut stats = Vec::new();
        for _ in 0..2 {
            stats.push(t.dpail_step(
                Windows {
                    data: &expert,
                    count: 4,
                },
                Windows {
                    data: &generated,
                    count: 3,
                },
            ));
            t.update_snapshot();
        }
        let (bc, _) = t.bc_step(
            Windows {
                data: &generated,
                count: 3,
            },
            1.0,
        );
        (stats, bc, flat_params(&t.theta_plain()))
    };
    let (s1, bc1, p1) = run(1);
    let (s2, bc2, p2) = run(2);
    for (a, b) in s1.iter().zip(&s2) {
        for (x, y) in [
            (a.loss, b.loss),
            (a.l_expert, b.l_expert),
            (a.l_generated, b.l_generated),
            (a.gap_expert, b.gap_expert),
            (a.grad_norm, b.grad_norm),
            (a.terms.grad_norm_expert, b.terms.grad_norm_expert),
            (a.terms.grad_norm_generated, b.terms.grad_norm_generated),
        ] {
            assert!((x - y).abs() <= 1e-4 * (1.0 + x.abs()), "{a:?} vs {b:?}");
        }
    }
    assert!(
        (bc1 - bc2).abs() <= 1e-5 * (1.0 + bc1.abs()),
        "{bc1} vs {bc2}"
    );
    let max_diff = dpail_model::max_abs_diff(&p1, &p2);
    assert!(
        max_diff < 1e-4,
        "θ after the same steps differs by {max_diff}"
    );
    assert_ne!(p1, flat_params(&p.net), "the steps moved θ");
}

#[test]
fn sampling_split_over_threads_matches_one_batch() {
    let cfg = small(3, 2, 8);
    let mut p = policy(&cfg, 8);
    let states: Vec<f32> = random_windows(5, 3, 4);
    let one = {
        p.sample_threads = 1;
        p.sample_windows(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(6))
    };
    p.sample_threads = 2;
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let two = p.sample_windows(&states, 1.0, &mut rng);
    assert_eq!(one.len(), two.len());
    let diff = dpail_model::max_abs_diff(&one, &two);
    assert!(diff < 1e-4, "windows differ by {diff}");
    // Both consumed the same noise: the streams continue alike.
    let mut again = ChaCha8Rng::seed_from_u64(6);
    p.sample_threads = 1;
    p.sample_windows(&states, 1.0, &mut again);
    assert_eq!(rng.random::<u64>(), again.random::<u64>());
}

#[test]
fn bc_action_weight_scales_only_the_first_action_entries() {
    // The BC loss is (Σ other entries + w · Σ first-action entries) / (B·H·D) at the same θ
    // and noise, so it is affine in w: L(3) − L(1) = 2 (L(2) − L(1)), with a positive slope.
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 33);
    let batch = random_windows(5, 8 * 5, 4);
    let loss = |w: f32| {
        let mut t = Trainer::new(&p, DpailConfig::default(), &Device::flex());
        t.bc_step(
            Windows {
                data: &batch,
                count: 5,
            },
            w,
        )
        .0
    };
    let (l1, l2, l3) = (loss(1.0), loss(2.0), loss(3.0));
    let slope = l2 - l1;
    assert!(slope > 1e-6, "the first actions carry error: {l1} {l2}");
    assert!(
        ((l3 - l1) - 2.0 * slope).abs() <= 1e-4 * (1.0 + l1.abs()),
        "{l1} {l2} {l3}"
    );
}

/// Every window's error under `t` (expert θ, expert θ_old, generated θ, generated θ_old, in
/// that order) with the noise of `seed`.
fn every_window_error(t: &Trainer, ex: &[f32], gen_: &[f32], seed: u64) -> Vec<f64> {
    let width = t.model.horizon * t.model.transition_dim();
    let windows = |v| Windows {
        data: v,
        count: v.len() / width,
    };
    let e = t.window_errors(windows(ex), windows(gen_), seed);
    [
        e.expert_theta,
        e.expert_old,
        e.generated_theta,
        e.generated_old,
    ]
    .concat()
}

#[test]
fn surrogate_action_weight_scales_only_the_first_action_entries_of_both_terms() {
    // e(τ) = Σ other entries + w · Σ first-action entries at the same θ and noise, so every
    // window's error, expert and generated, θ's and θ_old's, is affine in w with a positive
    // slope; w = 1 is the paper's error.
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 34);
    let (ex, gen_) = (random_windows(4, 8 * 5, 5), random_windows(3, 8 * 5, 6));
    let errors = |w: f64| {
        let dcfg = DpailConfig {
            action_weight: w,
            ..DpailConfig::default()
        };
        every_window_error(&Trainer::new(&p, dcfg, &Device::flex()), &ex, &gen_, 11)
    };
    let (e1, e2, e3) = (errors(1.0), errors(2.0), errors(3.0));
    assert_eq!(e1.len(), 14);
    for k in 0..e1.len() {
        let slope = e2[k] - e1[k];
        assert!(
            slope > 1e-6,
            "window {k}: the first action carries error: {e1:?} {e2:?}"
        );
        assert!(
            ((e3[k] - e1[k]) - 2.0 * slope).abs() <= 1e-4 * (1.0 + e1[k].abs()),
            "window {k}: {} {} {}",
            e1[k],
            e2[k],
            e3[k]
        );
    }
}

#[test]
fn prediction_error_space_is_the_noise_error_without_its_signal_to_noise_weight() {
    // For an x0-predicting network the implied noise error is √ᾱ/√(1−ᾱ)·(x0 − x̂0) on every
    // denoised entry, so each window's noise-space error is its prediction-space error times
    // the SNR ᾱ/(1−ᾱ) of its step; for an ε-predicting network the two spaces are one.
    let (ex, gen_) = (random_windows(5, 8 * 5, 7), random_windows(4, 8 * 5, 8));
    let errors = |cfg: &ModelConfig, space: ErrorSpace| {
        let p = policy(cfg, 35);
        let dcfg = DpailConfig {
            error_space: space,
            ..DpailConfig::default()
        };
        let t = Trainer::new(&p, dcfg, &Device::flex());
        let snr: Vec<f64> = (0..t.schedule.len())
            .map(|i| (t.schedule.sqrt_acp[i] / t.schedule.sqrt_1m_acp[i]).powi(2))
            .collect();
        (every_window_error(&t, &ex, &gen_, 12), snr)
    };
    let sample = ModelConfig {
        prediction: Prediction::Sample,
        ..small(3, 2, 8)
    };
    let (noise, snr) = errors(&sample, ErrorSpace::Noise);
    let (pred, _) = errors(&sample, ErrorSpace::Prediction);
    assert_eq!(noise.len(), 18);
    let mut ratios = Vec::new();
    for (k, (n, p)) in noise.iter().zip(&pred).enumerate() {
        assert!(*p > 1e-6, "window {k}: x0 error {p}");
        let r = n / p;
        assert!(
            snr.iter().any(|s| (r - s).abs() <= 2e-3 * s),
            "window {k}: ratio {r} is no step's SNR {snr:?}"
        );
        ratios.push(r);
    }
    assert!(
        ratios
            .iter()
            .any(|r| (r - ratios[0]).abs() > 1e-3 * ratios[0]),
        "the windows' steps differ, so their weights do: {ratios:?}"
    );
    let eps = ModelConfig {
        prediction: Prediction::Epsilon,
        ..small(3, 2, 8)
    };
    assert_eq!(
        errors(&eps, ErrorSpace::Noise).0,
        errors(&eps, ErrorSpace::Prediction).0
    );
}

#[test]
fn a_bf16_update_tracks_the_fp32_one() {
    if !dpail_model::ops::bf16::available() {
        eprintln!("skipped: no AVX-512 BF16 here (the test checks nothing)");
        return;
    }
    // Products of 128 rows and 16–32 columns: large enough for the bf16 kernel.
    let cfg = small(3, 2, 8);
    let p = policy(&cfg, 23);
    let w = 8 * 5;
    let (expert, generated) = (random_windows(16, w, 1), random_windows(16, w, 2));
    let run = |precision| {
        let mut t = Trainer::new(
            &p,
            DpailConfig {
                precision,
                ..DpailConfig::default()
            },
            &Device::flex(),
        );
        let (bc, _) = t.bc_step(
            Windows {
                data: &expert,
                count: 16,
            },
            1.0,
        );
        let mut losses = vec![bc];
        for _ in 0..2 {
            let s = t.dpail_step(
                Windows {
                    data: &expert,
                    count: 16,
                },
                Windows {
                    data: &generated,
                    count: 16,
                },
            );
            losses.push(s.loss);
            t.update_snapshot();
        }
        (losses, flat_params(&t.theta_plain()))
    };
    use dpail_model::ops::Precision;
    let (l32, p32) = run(Precision::Fp32);
    let (l16, p16) = run(Precision::Bf16);
    // Diffusion-BC's loss is a mean squared error: bf16's rounding moves it in the third digit.
    assert!(
        (l32[0] - l16[0]).abs() <= 2e-3 * l32[0],
        "BC losses {l32:?} vs {l16:?}"
    );
    // DPAIL's terms are log σ(κ·gap) with κ = 100, which multiplies the rounding of the gaps:
    // they agree only to about a tenth.
    for (a, b) in l32.iter().zip(&l16).skip(1) {
        assert!((a - b).abs() <= 0.15, "DPAIL losses {l32:?} vs {l16:?}");
    }
    let d = dpail_model::max_abs_diff(&p32, &p16);
    // Three Adam steps of 2e-4 move each weight by at most ~6e-4; bf16 may change how far.
    assert!(
        d > 0.0 && d < 1e-3,
        "weights after three steps differ by {d}"
    );
}

/// `actor.precision = "bf16"`: the sampler's forward passes run their products in bf16 on
/// every sampling thread, so the windows move by bf16's rounding (neither equal to fp32's nor
/// far from them), the first state is still the given one, and the thread's own setting is
/// back to fp32 afterwards.
#[test]
fn a_bf16_sampler_tracks_the_fp32_one_and_inpaints() {
    use dpail_model::ops::{Precision, bf16};
    if !bf16::available() {
        eprintln!("skipped: no AVX-512 BF16 here (the test checks nothing)");
        return;
    }
    let cfg = ModelConfig {
        steps: 10,
        ..small(4, 2, 16)
    };
    let mut p = policy(&cfg, 31);
    p.sample_threads = 2;
    // 64 windows: the denoiser's products have 16 × 32 rows per share, above the kernel's
    // smallest.
    let states: Vec<f32> = (0..64 * 4).map(|i| ((i % 13) as f32 - 6.0) / 6.0).collect();
    let sample =
        |p: &DiffusionPolicy| p.sample_windows(&states, 0.5, &mut ChaCha8Rng::seed_from_u64(3));
    let w32 = sample(&p);
    p.sampler = Sampler {
        precision: Precision::Bf16,
        ..Sampler::default()
    };
    let w16 = sample(&p);
    assert!(!bf16::active(), "the caller's thread is left in fp32");
    let d = w32
        .iter()
        .zip(&w16)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(d > 0.0, "bf16 sampling gave fp32's windows bit for bit");
    let mean = w32
        .iter()
        .zip(&w16)
        .map(|(a, b)| (a - b).abs() as f64)
        .sum::<f64>()
        / w32.len() as f64;
    // The same noise through 10 steps of a denoiser whose products carry bf16's 8-bit
    // mantissa: the windows agree to about a hundredth on average.
    assert!(mean < 0.02, "mean |fp32 − bf16| = {mean} (max {d})");
    let dims = 16 * 6;
    for b in 0..64 {
        assert_eq!(
            &w16[b * dims..b * dims + 4],
            &states[b * 4..b * 4 + 4],
            "window {b}'s first state"
        );
    }
}
