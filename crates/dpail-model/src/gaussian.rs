//! The Gaussian MLP policy of the paper's BC baseline (and the policy of its adversarial
//! baselines): a state → (mean, log σ) network over one action, the network of ASAF's
//! `GaussianPolicy` (reference.md D.1): obs → 256 → 256 → 2·act_dim with ReLU, the last layer's
//! weights ×0.1 and its bias zero, log σ clamped to [−20, 2], no squashing.
//!
//! It reads and writes the same normalised space as the diffusion policy (the run's
//! [`Normalizer`] over transitions [state, action]), so one dataset, one normaliser and one
//! evaluation serve both kinds.

use burn::module::Initializer;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::policy::{codes_or_prior, normal_vec};
use crate::{MAX_WIDTH, Normalizer};

/// The shape of a Gaussian policy: what its file must match to be loaded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianConfig {
    /// Filled in from the environment.
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Width of each hidden layer (ASAF: 256).
    pub hidden: usize,
    /// Hidden layers (ASAF: 2).
    pub layers: usize,
    /// log σ is clamped to this range (ASAF: [−20, 2]).
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// K, the categorical latent codes the policy is conditioned on (InfoGAIL: 8; 0: none):
    /// the code's one-hot vector is appended to the normalised state.
    pub latent_codes: usize,
}

impl Default for GaussianConfig {
    fn default() -> Self {
        Self {
            obs_dim: 0,
            act_dim: 0,
            hidden: 256,
            layers: 2,
            log_std_min: -20.0,
            log_std_max: 2.0,
            latent_codes: 0,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GaussianConfigError {
    #[error("[gaussian] obs_dim and act_dim must be positive (got {obs_dim} and {act_dim})")]
    Dims { obs_dim: usize, act_dim: usize },
    #[error("[gaussian] hidden and layers must be positive (got {hidden} and {layers})")]
    Layers { hidden: usize, layers: usize },
    #[error("[gaussian] log_std_min {min} must be below log_std_max {max}, both finite")]
    LogStd { min: f64, max: f64 },
    #[error("[gaussian] latent_codes {0}: 0 (none) or 2 to {max}", max = crate::MAX_LATENT_CODES)]
    LatentCodes(usize),
    /// A shape no file should ask for (a damaged header must not allocate gigabytes).
    #[error(
        "[gaussian] too large: obs_dim, act_dim and hidden at most {MAX_WIDTH}, layers at most {MAX_LAYERS}, at most {MAX_WEIGHTS} weights"
    )]
    TooLarge,
}

/// The largest hidden layer count a policy may have.
pub const MAX_LAYERS: usize = 16;
/// The most weights a policy may have (64 Mi: 256 MiB of f32).
pub const MAX_WEIGHTS: usize = 1 << 26;

impl GaussianConfig {
    /// The network's input width: the state and the code's one-hot vector.
    pub fn input_dim(&self) -> usize {
        self.obs_dim + self.latent_codes
    }

    /// The network's weight count (matrices and biases).
    pub fn weights(&self) -> usize {
        let (o, h, a) = (self.input_dim(), self.hidden, self.act_dim);
        let hidden = (o + 1) * h + self.layers.saturating_sub(1) * (h + 1) * h;
        hidden.saturating_add((h + 1) * 2 * a)
    }

    pub fn validate(&self) -> Result<(), GaussianConfigError> {
        if self.obs_dim == 0 || self.act_dim == 0 {
            return Err(GaussianConfigError::Dims {
                obs_dim: self.obs_dim,
                act_dim: self.act_dim,
            });
        }
        if self.hidden == 0 || self.layers == 0 {
            return Err(GaussianConfigError::Layers {
                hidden: self.hidden,
                layers: self.layers,
            });
        }
        if [self.obs_dim, self.act_dim, self.hidden]
            .iter()
            .any(|&w| w > MAX_WIDTH)
            || self.layers > MAX_LAYERS
            || self.weights() > MAX_WEIGHTS
        {
            return Err(GaussianConfigError::TooLarge);
        }
        let (min, max) = (self.log_std_min, self.log_std_max);
        if !(min.is_finite() && max.is_finite() && min < max) {
            return Err(GaussianConfigError::LogStd { min, max });
        }
        if self.latent_codes == 1 || self.latent_codes > crate::MAX_LATENT_CODES {
            return Err(GaussianConfigError::LatentCodes(self.latent_codes));
        }
        Ok(())
    }
}

/// ½·ln(2π), the Gaussian density's constant per dimension.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// The network: normalised states (B, obs), with the code's one-hot vector appended for a
/// policy with latent codes ([`coded_states`]), → mean and clamped log σ of the normalised
/// action.
#[derive(Module, Debug)]
pub struct GaussianMlp {
    hidden: Vec<Linear>,
    head: Linear,
    log_std_min: f64,
    log_std_max: f64,
}

impl GaussianMlp {
    pub fn new(cfg: &GaussianConfig, device: &Device) -> Self {
        cfg.validate().expect("valid Gaussian policy config");
        let mut hidden = Vec::with_capacity(cfg.layers);
        let mut width = cfg.input_dim();
        for _ in 0..cfg.layers {
            hidden.push(LinearConfig::new(width, cfg.hidden).init(device));
            width = cfg.hidden;
        }
        let mut head = LinearConfig::new(width, 2 * cfg.act_dim).init(device);
        // ASAF's initialisation: a small last layer starts every state near N(0, 1).
        head.weight = head.weight.map(|w| w * 0.1);
        head.bias = Some(Initializer::Zeros.init([2 * cfg.act_dim], device));
        Self {
            hidden,
            head,
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
        }
    }

    /// Mean and log σ, each (B, act).
    pub fn forward(&self, states: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let mut x = states;
        for layer in &self.hidden {
            x = relu(layer.forward(x));
        }
        let out = self.head.forward(x);
        let [b, two_a] = out.dims();
        let a = two_a / 2;
        let mean = out.clone().slice([0..b, 0..a]);
        let log_std = out
            .slice([0..b, a..two_a])
            .clamp(self.log_std_min, self.log_std_max);
        (mean, log_std)
    }

    /// log π(a | s) per row, (B,): the diagonal Gaussian's density summed over the action.
    pub fn log_prob(&self, states: Tensor<2>, actions: Tensor<2>) -> Tensor<1> {
        let (mean, log_std) = self.forward(states);
        let [b, _] = mean.dims();
        log_density(mean, log_std, actions).sum_dim(1).reshape([b])
    }

    /// log π(a | s) per row, (B,), of the action the actors execute: the Gaussian's sample
    /// clipped to the data's range, [−1, 1] normalised ([`GaussianPolicy::sample_actions`]).
    /// That distribution has the density inside the range and the tails' mass at its ends, so an
    /// entry at +1 scores log P(A ≥ 1) = log Q((1 − μ)/σ) and one at −1 log Q((1 + μ)/σ). ASAF
    /// scores generated windows with it: under the plain density a clipped action looks far less
    /// likely to θ_old than it was, and the discriminator's argument runs away once the policy
    /// puts mass outside the range.
    pub fn log_prob_clipped(&self, states: Tensor<2>, actions: Tensor<2>) -> Tensor<1> {
        let (mean, log_std) = self.forward(states);
        let [b, _] = mean.dims();
        let std = log_std.clone().exp();
        let density = log_density(mean.clone(), log_std, actions.clone());
        let upper = log_q((mean.clone().neg() + 1.0) / std.clone());
        let lower = log_q((mean + 1.0) / std);
        let per = density
            .mask_where(actions.clone().greater_equal_elem(1.0 - AT_BOUND), upper)
            .mask_where(actions.lower_equal_elem(-1.0 + AT_BOUND), lower);
        per.sum_dim(1).reshape([b])
    }
}

/// The network's input for normalised `states` (B, obs) and each row's code (B codes below
/// `k`): the states with the codes' one-hot vectors appended; `states` itself when `k` = 0.
pub fn coded_states(states: Tensor<2>, codes: &[usize], k: usize) -> Tensor<2> {
    if k == 0 {
        return states;
    }
    let [b, _] = states.dims();
    assert_eq!(codes.len(), b, "one code per state");
    let device = states.device();
    Tensor::cat(vec![states, crate::unet::one_hot(codes, k, &device)], 1)
}

/// The diagonal Gaussian's log density of each action entry, (B, act).
fn log_density(mean: Tensor<2>, log_std: Tensor<2>, actions: Tensor<2>) -> Tensor<2> {
    let z = (actions - mean) / log_std.clone().exp();
    z.square() * (-0.5) - log_std - HALF_LN_2PI
}

/// How close to ±1 a normalised action counts as clipped there: the actors' clipped actions
/// come back through the normaliser's inverse and forward map, a few ulps off ±1.
const AT_BOUND: f64 = 1e-5;

/// ln Q(x), the standard normal's log upper tail, elementwise and differentiable: Börjesson and
/// Sundberg's Q(x) ≈ φ(x) / (0.661·x + 0.339·√(x² + 5.51)) for x ≥ 0 (relative error under
/// 0.3 %, finite where 1 − Φ(x) underflows), and ln(1 − Q(−x)) below 0.
fn log_q<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let ax = x.clone().abs();
    let denominator = ax.clone() * 0.661 + (ax.clone().square() + 5.51).sqrt() * 0.339;
    let tail = ax.square() * (-0.5) - HALF_LN_2PI - denominator.log();
    let body = tail.clone().exp().neg().log1p();
    tail.mask_where(x.lower_elem(0.0), body)
}

/// A trained Gaussian policy: its network and the run's normaliser.
#[derive(Clone, Debug)]
pub struct GaussianPolicy {
    pub config: GaussianConfig,
    pub net: GaussianMlp,
    pub normalizer: Normalizer,
}

impl GaussianPolicy {
    pub fn new(config: GaussianConfig, normalizer: Normalizer, device: &Device) -> Self {
        Self {
            net: GaussianMlp::new(&config, device),
            config,
            normalizer,
        }
    }

    pub fn device(&self) -> Device {
        self.net
            .devices()
            .first()
            .cloned()
            .unwrap_or_else(Device::flex)
    }

    /// Mean and log σ of the normalised action for each state (B × obs, raw) and its code (B,
    /// for a policy with latent codes; none for one without).
    fn forward_raw(&self, states: &[f32], codes: &[usize]) -> (Tensor<2>, Tensor<2>) {
        let o = self.config.obs_dim;
        let b = states.len() / o;
        assert_eq!(b * o, states.len(), "states must be B × obs_dim");
        let x = Tensor::<2>::from_data(
            TensorData::new(self.normalizer.normalize_states(states, o), [b, o]),
            &self.device(),
        );
        self.net
            .forward(coded_states(x, codes, self.config.latent_codes))
    }

    /// The mean and log σ (normalised action space) for each state, B × act each: what the
    /// policy samples from (a policy with latent codes: under code 0).
    pub fn mean_and_log_std(&self, states: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let b = states.len() / self.config.obs_dim;
        let codes = vec![0; if self.config.latent_codes > 0 { b } else { 0 }];
        let (m, s) = self.forward_raw(states, &codes);
        (
            m.into_data().try_to_vec::<f32>().expect("f32 data"),
            s.into_data().try_to_vec::<f32>().expect("f32 data"),
        )
    }

    /// One action per state (B × act, raw): the mean plus `temperature`·σ·ε (0: the mean; 1:
    /// the policy's own density), clamped to the data's range ([−1, 1] normalised) by the
    /// normaliser's inverse, as the diffusion policy's samples are. A policy with latent codes
    /// draws each state's code from the uniform prior first.
    pub fn sample_actions(&self, states: &[f32], temperature: f64, rng: &mut impl Rng) -> Vec<f32> {
        self.sample_actions_coded(states, None, temperature, rng)
    }

    /// [`Self::sample_actions`] under each state's code (`codes`, one per state, each below K;
    /// None: drawn from the prior); a policy without codes ignores them.
    pub fn sample_actions_coded(
        &self,
        states: &[f32],
        codes: Option<&[usize]>,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Vec<f32> {
        let (o, a) = (self.config.obs_dim, self.config.act_dim);
        let b = states.len() / o;
        let codes = codes_or_prior(self.config.latent_codes, b, codes, rng).unwrap_or_default();
        let (mean, log_std) = self.forward_raw(states, &codes);
        let mean = mean.into_data().try_to_vec::<f32>().expect("f32 data");
        let std: Vec<f32> = log_std
            .exp()
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 data");
        let eps = normal_vec(rng, b * a, temperature);
        let mut rows = vec![0f32; b * (o + a)];
        for i in 0..b {
            for j in 0..a {
                let k = i * a + j;
                rows[i * (o + a) + o + j] = mean[k] + std[k] * eps[k];
            }
        }
        self.normalizer.unnormalize(&mut rows, o + a);
        rows.chunks_exact(o + a)
            .flat_map(|r| r[o..].to_vec())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Q(x) by Simpson's rule over [x, x + 40] in f64: the reference the approximation meets.
    fn q_reference(x: f64) -> f64 {
        let n = 200_000;
        let h = 40.0 / n as f64;
        let phi = |t: f64| (-0.5 * t * t - HALF_LN_2PI).exp();
        let inner: f64 = (1..n)
            .map(|i| phi(x + i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 })
            .sum();
        (phi(x) + inner + phi(x + 40.0)) * h / 3.0
    }

    #[test]
    fn log_q_meets_the_normal_tail_where_one_minus_phi_underflows() {
        let xs = [-6.0, -2.0, -0.5, 0.0, 0.5, 1.5, 3.0, 6.0, 12.0, 30.0];
        let device = Device::flex();
        let got = log_q(Tensor::<1>::from_data(
            TensorData::new(xs.iter().map(|&x| x as f32).collect(), [xs.len()]),
            &device,
        ))
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
        for (&x, &g) in xs.iter().zip(&got) {
            let want = q_reference(x).ln();
            assert!(g.is_finite(), "ln Q({x}) = {g}");
            // 0.3 % relative error in Q is 0.003 in ln Q.
            assert!(
                (g as f64 - want).abs() < 3e-3,
                "ln Q({x}): {g} against {want}"
            );
        }
    }

    /// A policy with latent codes acts on the code: at temperature 0 one state's actions under
    /// different codes differ (its first layer reads the one-hot vector), the same code gives
    /// the same action, and its weights load only into a shape with as many codes.
    #[test]
    fn the_code_changes_the_action_and_the_weights_keep_the_codes() {
        let device = Device::flex();
        device.seed(3);
        let cfg = GaussianConfig {
            obs_dim: 2,
            act_dim: 1,
            hidden: 8,
            latent_codes: 3,
            ..GaussianConfig::default()
        };
        assert_eq!(cfg.input_dim(), 5);
        let mut p = GaussianPolicy::new(cfg.clone(), Normalizer::identity(3), &device);
        // A head large enough that the code's part of the first layer shows in the mean.
        p.net.head.weight = p.net.head.weight.clone().map(|w| w * 50.0);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let states = [0.3f32, -0.2, 0.3, -0.2, 0.3, -0.2];
        let acts = p.sample_actions_coded(&states, Some(&[0, 1, 2]), 0.0, &mut rng);
        assert!(
            (acts[0] - acts[1]).abs() > 1e-3 && (acts[1] - acts[2]).abs() > 1e-3,
            "{acts:?}"
        );
        let again = p.sample_actions_coded(&states, Some(&[1, 1, 1]), 0.0, &mut rng);
        assert!(again.iter().all(|&a| a == acts[1]), "{again:?} vs {acts:?}");
        let bytes = crate::checkpoint::module_to_bytes(&p.net);
        let back = crate::checkpoint::gaussian_from_bytes(&cfg, &bytes, &device).unwrap();
        let q = GaussianPolicy {
            net: back,
            ..p.clone()
        };
        assert_eq!(
            q.sample_actions_coded(&states, Some(&[0, 1, 2]), 0.0, &mut rng),
            acts
        );
        let plain = GaussianConfig {
            latent_codes: 0,
            ..cfg.clone()
        };
        assert!(crate::checkpoint::gaussian_from_bytes(&plain, &bytes, &device).is_err());
        // One code is no choice: refused, as are more than the limit.
        for bad in [1, crate::MAX_LATENT_CODES + 1] {
            let c = GaussianConfig {
                latent_codes: bad,
                ..cfg.clone()
            };
            assert_eq!(c.validate(), Err(GaussianConfigError::LatentCodes(bad)));
        }
    }

    /// The clipped policy is a distribution: its density over (−1, 1) and its masses at ±1 add
    /// to one, and inside the range it is the Gaussian's density.
    #[test]
    fn the_clipped_likelihood_is_a_distribution_over_the_range() {
        let device = Device::flex();
        device.seed(7);
        let cfg = GaussianConfig {
            obs_dim: 2,
            act_dim: 1,
            hidden: 8,
            ..GaussianConfig::default()
        };
        let net = GaussianMlp::new(&cfg, &device);
        // Mean and σ ≈ 0 and 1 from the small head: each tail holds about 0.16.
        let n = 4000;
        let actions: Vec<f32> = (0..=n).map(|i| -1.0 + 2.0 * i as f32 / n as f32).collect();
        let states = Tensor::<2>::from_data(
            TensorData::new([0.3f32, -0.2].repeat(actions.len()), [actions.len(), 2]),
            &device,
        );
        let a = Tensor::<2>::from_data(
            TensorData::new(actions.clone(), [actions.len(), 1]),
            &device,
        );
        let clipped = net
            .log_prob_clipped(states.clone(), a.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let plain = net
            .log_prob(states, a)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for i in 1..n {
            assert!(
                (clipped[i] - plain[i]).abs() < 1e-6,
                "inside the range at {}",
                actions[i]
            );
        }
        let h = 2.0 / n as f64;
        let inside: f64 = (1..n).map(|i| (plain[i] as f64).exp() * h).sum::<f64>()
            + 0.5 * h * ((plain[0] as f64).exp() + (plain[n] as f64).exp());
        let (lower, upper) = ((clipped[0] as f64).exp(), (clipped[n] as f64).exp());
        assert!(lower > 0.05 && upper > 0.05, "tails {lower} {upper}");
        let total = inside + lower + upper;
        assert!((total - 1.0).abs() < 5e-3, "total mass {total}");
    }
}
