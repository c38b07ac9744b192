//! The diffusion policy as actors use it: Algorithm 3's inpainted sampling of a batch of
//! windows, one per environment, returning the H actions of each.

use burn::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;

use super::{ModelConfig, Normalizer, Schedule, TemporalUnet};
use crate::ops::bf16::{self, Precision};

/// Draws `n` standard normal f32 values scaled by `scale` (host-side, so a seed fixes the noise
/// whatever the backend).
pub fn normal_vec(rng: &mut impl Rng, n: usize, scale: f64) -> Vec<f32> {
    (0..n)
        .map(|_| (rng.sample::<f64, _>(StandardNormal) * scale) as f32)
        .collect()
}

/// How a window is denoised. The model is always trained as an N-step DDPM (the DPAIL bound is
/// written on that chain); what changes here is only the reverse process used to sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sampler {
    /// Denoising steps K: 0 runs all N DDPM steps; 1 ≤ K ≤ N runs a DDIM-style sampler
    /// (Song et al. 2021) over K of the N steps, evenly spaced from N − 1 down to 0 (at K = N
    /// with η = 1 the DDPM steps again, up to float rounding).
    pub steps: usize,
    /// DDIM's η for K > 0: 1 draws noise of the DDPM posterior's scale at each step (at K = N
    /// this is the DDPM sampler), 0 is deterministic after the start noise.
    pub eta: f64,
    /// The precision of the denoiser's matrix products while sampling (bf16 only where the
    /// CPU has AVX-512 BF16; fp32 elsewhere). Set on each sampling thread, so the forward
    /// passes of every share of a batch use it.
    pub precision: Precision,
}

impl Default for Sampler {
    fn default() -> Self {
        Self {
            steps: 0,
            eta: 1.0,
            precision: Precision::Fp32,
        }
    }
}

/// One reverse step: from the x0 estimate and x at model step `i`,
/// x_prev = cx0·x0 + cx·x + sigma·z (σ per unit temperature; none after the last step).
#[derive(Clone, Copy, Debug)]
struct SubStep {
    i: usize,
    cx0: f64,
    cx: f64,
    sigma: f64,
}

/// The steps of `sampler` on `s`, in sampling order (from step N − 1 down), with each step's
/// coefficients computed in f64. K = 0: the DDPM posterior, μ = c1·x0 + c2·x with the
/// schedule's σ. Otherwise, with ε̂ = (x − √ᾱ·x0) / √(1 − ᾱ),
/// x_prev = √ᾱ_prev·x0 + √(1 − ᾱ_prev − σ²)·ε̂ + σ·z and
/// σ = η·√((1 − ᾱ_prev) / (1 − ᾱ))·√(1 − ᾱ / ᾱ_prev).
fn substeps(s: &Schedule, sampler: Sampler) -> Vec<SubStep> {
    let n = s.len();
    if sampler.steps == 0 {
        return (0..n)
            .rev()
            .map(|i| SubStep {
                i,
                cx0: s.c1[i],
                cx: s.c2[i],
                sigma: s.sigma[i],
            })
            .collect();
    }
    let k = sampler.steps.clamp(1, n);
    let taus: Vec<usize> = if k == 1 {
        vec![n - 1]
    } else {
        (0..k)
            .map(|j| ((j * (n - 1)) as f64 / (k - 1) as f64).round() as usize)
            .collect()
    };
    (0..k)
        .rev()
        .map(|j| {
            let i = taus[j];
            let a = s.alphas_cumprod[i];
            let ap = if j == 0 {
                1.0
            } else {
                s.alphas_cumprod[taus[j - 1]]
            };
            let sigma = sampler.eta * ((1.0 - ap) / (1.0 - a) * (1.0 - a / ap)).max(0.0).sqrt();
            let c = (1.0 - ap - sigma * sigma).max(0.0).sqrt();
            let (sa, s1a) = (a.sqrt(), (1.0 - a).sqrt());
            SubStep {
                i,
                cx0: ap.sqrt() - c * sa / s1a,
                cx: c / s1a,
                sigma,
            }
        })
        .collect()
}

/// One code per state for a policy with `k` latent codes: `codes` (one per state, each below
/// `k`), or, given none, each drawn from the uniform prior with `rng`; None when `k` = 0.
pub(crate) fn codes_or_prior(
    k: usize,
    b: usize,
    codes: Option<&[usize]>,
    rng: &mut impl Rng,
) -> Option<Vec<usize>> {
    match (k, codes) {
        (0, _) => None,
        (_, Some(c)) => {
            assert_eq!(c.len(), b, "one code per state");
            assert!(c.iter().all(|&z| z < k), "codes must be below {k}");
            Some(c.to_vec())
        }
        (_, None) => Some((0..b).map(|_| rng.random_range(0..k)).collect()),
    }
}

/// The observations of the environments `need` (indices into `obs`) as one B × obs_dim batch.
pub(crate) fn states_of(obs: &[Vec<f64>], need: &[usize]) -> Vec<f32> {
    need.iter()
        .flat_map(|&i| obs[i].iter().map(|&x| x as f32))
        .collect()
}

/// Plans from sampled actions (B × `horizon` × `act_dim`): the first `execute` actions (at
/// least 1, at most `horizon`) of each, in order.
pub(crate) fn plans_of(
    actions: &[f32],
    act_dim: usize,
    horizon: usize,
    execute: usize,
) -> Vec<std::collections::VecDeque<Vec<f64>>> {
    actions
        .chunks_exact(horizon * act_dim)
        .map(|w| {
            w.chunks_exact(act_dim)
                .take(execute.clamp(1, horizon))
                .map(|r| r.iter().map(|&x| x as f64).collect())
                .collect()
        })
        .collect()
}

#[derive(Clone, Debug)]
pub struct DiffusionPolicy {
    pub config: ModelConfig,
    pub net: TemporalUnet,
    pub schedule: Schedule,
    pub normalizer: Normalizer,
    /// Threads a batch of windows is sampled on, each denoising its share of the windows
    /// (every window's chain is independent, and all noise is drawn before the split, so the
    /// samples do not depend on it beyond float rounding). 1: one batch.
    pub sample_threads: usize,
    /// The reverse process windows are sampled with (all N DDPM steps unless set).
    pub sampler: Sampler,
}

impl DiffusionPolicy {
    pub fn new(config: ModelConfig, normalizer: Normalizer, device: &Device) -> Self {
        config.validate().expect("valid model config");
        Self {
            net: TemporalUnet::new(&config, device),
            schedule: Schedule::new(config.schedule, config.steps),
            normalizer,
            config,
            sample_threads: 2,
            sampler: Sampler::default(),
        }
    }

    pub fn device(&self) -> Device {
        self.net
            .devices()
            .first()
            .cloned()
            .unwrap_or_else(Device::flex)
    }

    pub fn num_params(&self) -> usize {
        self.net.num_params()
    }

    /// Samples one window per state (`states`: B × obs_dim, raw), conditioned on that state by
    /// overwriting it after every step. `temperature` scales the start noise and each step's
    /// noise (1 = DDPM; the authors use 0.5). Returns raw (unnormalised) windows, B × H × D.
    pub fn sample_windows(&self, states: &[f32], temperature: f64, rng: &mut impl Rng) -> Vec<f32> {
        self.sample_windows_coded(states, None, temperature, rng)
    }

    /// The latent codes K of a latent-conditioned policy (0: unconditioned).
    pub fn latent_codes(&self) -> usize {
        self.config.latent_codes
    }

    /// [`DiffusionPolicy::sample_windows`] with each window's latent code (one per state, each
    /// below K). A latent-conditioned policy given no codes draws each window's from the
    /// uniform prior (before any noise, from `rng`); an unconditioned one ignores them.
    pub fn sample_windows_coded(
        &self,
        states: &[f32],
        codes: Option<&[usize]>,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Vec<f32> {
        let cfg = &self.config;
        let (o, d, h) = (cfg.obs_dim, cfg.transition_dim(), cfg.horizon);
        let b = states.len() / o;
        assert_eq!(b * o, states.len(), "states must be B × obs_dim");
        let codes = codes_or_prior(cfg.latent_codes, b, codes, rng);
        let cond = self.normalizer.normalize_states(states, o);
        // The start noise, then each step's, in the order one batch draws them.
        let s = &self.schedule;
        let plan = substeps(s, self.sampler);
        let start = normal_vec(rng, b * h * d, temperature);
        // The last step adds none; a deterministic sampler (η = 0) draws none.
        let stochastic = self.sampler.steps == 0 || self.sampler.eta > 0.0;
        let steps: Vec<Vec<f32>> = if stochastic {
            plan[..plan.len() - 1]
                .iter()
                .map(|st| normal_vec(rng, b * h * d, temperature * st.sigma))
                .collect()
        } else {
            Vec::new()
        };
        let w = h * d;
        let mut out: Vec<f32> = crate::backend::run_shares(b, self.sample_threads, |r| {
            let part = |v: &[f32]| v[r.start * w..r.end * w].to_vec();
            let codes = codes.as_ref().map(|c| &c[r.clone()]);
            bf16::with_precision(self.sampler.precision, || {
                self.denoise(
                    &cond[r.start * o..r.end * o],
                    codes,
                    part(&start),
                    &plan,
                    |k| steps.get(k).map(|z| part(z)),
                )
            })
        })
        .concat();
        self.normalizer.unnormalize(&mut out, d);
        // The conditioned entries come back exactly as given, not through the normaliser's
        // round trip.
        for i in 0..b {
            out[i * h * d..i * h * d + o].copy_from_slice(&states[i * o..(i + 1) * o]);
        }
        out
    }

    /// Algorithm 3 on one batch: from `start` noise (normalised, n × H × D), conditioned on
    /// `cond` (n × obs_dim, normalised), taking the steps of `plan` and adding `noise(k)`
    /// (when there is one) after the k-th step but the last, each window with its latent code
    /// when the policy has them. Returns the normalised windows.
    fn denoise(
        &self,
        cond: &[f32],
        codes: Option<&[usize]>,
        start: Vec<f32>,
        plan: &[SubStep],
        noise: impl Fn(usize) -> Option<Vec<f32>>,
    ) -> Vec<f32> {
        let cfg = &self.config;
        let (o, d, h) = (cfg.obs_dim, cfg.transition_dim(), cfg.horizon);
        let b = cond.len() / o;
        let device = self.device();
        let net = self.net.valid();
        let cond = Tensor::<3>::from_data(TensorData::new(cond.to_vec(), [b, 1, o]), &device);
        let inpaint = |x: Tensor<3>| x.slice_assign([0..b, 0..1, 0..o], cond.clone());
        let codes = codes.map(|c| crate::unet::one_hot(c, cfg.latent_codes, &device));
        let mut x = inpaint(Tensor::<3>::from_data(
            TensorData::new(start, [b, h, d]),
            &device,
        ));
        let s = &self.schedule;
        let last = plan.len() - 1;
        for (k, &SubStep { i, cx0, cx, .. }) in plan.iter().enumerate() {
            let t = Tensor::<1>::full([b], i as f32, &device);
            let out = net.forward_coded(x.clone(), t, codes.clone());
            let mut x0 = match cfg.prediction {
                crate::Prediction::Epsilon => x.clone() * s.recip[i] - out * s.recipm1[i],
                crate::Prediction::Sample => out,
            };
            if cfg.clip_denoised {
                x0 = x0.clamp(-1.0, 1.0);
            }
            x = x0 * cx0 + x * cx;
            if k < last
                && let Some(z) = noise(k)
            {
                x = x + Tensor::<3>::from_data(TensorData::new(z, [b, h, d]), &device);
            }
            x = inpaint(x);
        }
        x.into_data().try_to_vec::<f32>().expect("f32 data")
    }

    /// The H actions of each sampled window: B × H × act_dim, raw.
    pub fn sample_actions(&self, states: &[f32], temperature: f64, rng: &mut impl Rng) -> Vec<f32> {
        self.sample_actions_coded(states, None, temperature, rng)
    }

    /// [`DiffusionPolicy::sample_actions`] with codes as
    /// [`DiffusionPolicy::sample_windows_coded`] takes them.
    pub fn sample_actions_coded(
        &self,
        states: &[f32],
        codes: Option<&[usize]>,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Vec<f32> {
        let cfg = &self.config;
        let (o, d) = (cfg.obs_dim, cfg.transition_dim());
        self.sample_windows_coded(states, codes, temperature, rng)
            .chunks_exact(d)
            .flat_map(|row| row[o..].to_vec())
            .collect()
    }
}
