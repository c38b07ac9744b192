//! The discriminators of the adversarial baselines that share GAIL's PPO loop
//! ([`crate::gail`]), each a D(s, a) ∈ (0, 1) fitted by binary cross-entropy (expert pairs 1,
//! generated 0) whose output the policy is paid for by GAIL's reward ([`crate::gail::GailReward`];
//! the paper pays all of them the same way, its appendix D):
//!
//! - GAIL ([`Discriminator::Mlp`]): D = σ(f_ψ(s, a)), an MLP of two tanh layers.
//! - DRAIL (Lai et al. 2024; `../shared/spec/reference.md` D.2, the paper's Eq. 11–12):
//!   [`DiscriminatorKind::Conditional`], a conditional DDPM ε_φ(x_t, t | c) over x = (s, a) with a
//!   label c (1: expert, 0: agent), and D = σ(L(x, c⁻) − L(x, c⁺)), L(x, c) = mean over x's
//!   dimensions of ‖ε − ε_φ(x_t, t | c)‖² at one draw of (t, ε) shared by both labels: the
//!   label whose denoiser fits x better is the class.
//! - DiffAIL (Wang et al. 2024; reference D.3): [`DiscriminatorKind::Unconditional`], an
//!   unconditional DDPM ε_φ(x_t, t) and D = exp(−L(x)): pairs the denoiser fits well are the
//!   expert's.
//!
//! Both diffusion discriminators use DRAIL's denoiser ([`Denoiser`]: Linear + ReLU layers with
//! a learned per-layer embedding of the step added before each ReLU), the paper's N = 50 steps
//! on the cosine schedule, and draw the step antithetically (half of the rows i, the other half
//! N − 1 − i). What the policy is paid averages the statistic over `reward_draws` draws
//! (DiffAIL averages over the steps; one draw is what the fit sees). Left out: DiffAIL's
//! gradient penalty (0.1), which would need a second derivative.

use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::{log_sigmoid, relu, tanh};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use dpail_model::checkpoint::{module_from_bytes, module_to_bytes};
use dpail_model::policy::normal_vec;
use dpail_model::{BetaSchedule, Schedule};

use crate::bc::{AdamBytesError, adam_from_bytes, grad_norm, scale_grads};
use crate::objective::values;

/// The diffusion discriminators' shape and sampling (the `[diffusion_discriminator]` section;
/// DRAIL's and DiffAIL's learning rate and step cadence are `[gail]`'s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiffusionDiscriminatorConfig {
    /// Width of the denoiser's hidden layers (DRAIL's Ant config: 1024; 256 fits 2 cores).
    pub hidden: usize,
    /// Its Linear + ReLU layers (DRAIL's Ant config: 4).
    pub layers: usize,
    /// Diffusion steps N (the paper's appendix D: 50).
    pub steps: usize,
    /// β schedule (DRAIL's: cosine).
    pub schedule: BetaSchedule,
    /// Draws of (step, noise) the policy's reward averages over (1: one, as the fit sees;
    /// DiffAIL averages over all N, which costs N forward passes per reward).
    pub reward_draws: usize,
}

impl Default for DiffusionDiscriminatorConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            layers: 4,
            steps: 50,
            schedule: BetaSchedule::Cosine,
            reward_draws: 1,
        }
    }
}

impl DiffusionDiscriminatorConfig {
    pub fn validate(&self) -> Result<(), String> {
        let s = "[diffusion_discriminator]";
        if self.hidden == 0 || self.hidden > dpail_model::MAX_WIDTH {
            return Err(format!(
                "{s} hidden {} must be within 1..={}",
                self.hidden,
                dpail_model::MAX_WIDTH
            ));
        }
        if !(1..=16).contains(&self.layers) {
            return Err(format!("{s} layers {} must be within 1..=16", self.layers));
        }
        if !(2..=1000).contains(&self.steps) {
            return Err(format!("{s} steps {} must be within 2..=1000", self.steps));
        }
        if !(1..=64).contains(&self.reward_draws) {
            return Err(format!(
                "{s} reward_draws {} must be within 1..=64",
                self.reward_draws
            ));
        }
        Ok(())
    }
}

/// Two tanh layers and a linear head: a scalar function of its input (GAIL's discriminator
/// logit of (s, a), the critic's V(s)) or, with K outputs, InfoGAIL's posterior logits of the
/// code given (s, a).
#[derive(Module, Debug)]
pub struct Mlp {
    hidden: Vec<Linear>,
    head: Linear,
}

impl Mlp {
    /// A scalar function of `input` columns.
    pub fn new(input: usize, width: usize, device: &Device) -> Self {
        Self::with_outputs(input, width, 1, device)
    }

    pub fn with_outputs(input: usize, width: usize, outputs: usize, device: &Device) -> Self {
        Self {
            hidden: vec![
                LinearConfig::new(input, width).init(device),
                LinearConfig::new(width, width).init(device),
            ],
            head: LinearConfig::new(width, outputs).init(device),
        }
    }

    /// (B, input) → (B, outputs).
    pub fn forward_all(&self, x: Tensor<2>) -> Tensor<2> {
        let mut x = x;
        for layer in &self.hidden {
            x = tanh(layer.forward(x));
        }
        self.head.forward(x)
    }

    /// (B, input) → (B,), the first output.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<1> {
        let [b, _] = x.dims();
        self.forward_all(x).slice([0..b, 0..1]).reshape([b])
    }
}

/// DRAIL's `MLPConditionDiffusion`: ε̂ = head(h_L), h_k = ReLU(W_k h_{k−1} + b_k + E_k[t]),
/// h_0 = the noised row (with the label appended when conditional).
#[derive(Module, Debug)]
pub struct Denoiser {
    layers: Vec<Linear>,
    times: Vec<Embedding>,
    head: Linear,
}

impl Denoiser {
    /// `input` columns in (the row, and the label when conditional), `output` out (the row's).
    pub fn new(
        input: usize,
        output: usize,
        c: &DiffusionDiscriminatorConfig,
        device: &Device,
    ) -> Self {
        Self {
            layers: (0..c.layers)
                .map(|k| {
                    LinearConfig::new(if k == 0 { input } else { c.hidden }, c.hidden).init(device)
                })
                .collect(),
            times: (0..c.layers)
                .map(|_| EmbeddingConfig::new(c.steps, c.hidden).init(device))
                .collect(),
            head: LinearConfig::new(c.hidden, output).init(device),
        }
    }

    /// (B, input) rows at steps `t` (B) → ε̂ (B, output).
    pub fn forward(&self, x: Tensor<2>, t: Tensor<1, Int>) -> Tensor<2> {
        let mut h = x;
        for (layer, time) in self.layers.iter().zip(&self.times) {
            h = relu(layer.forward(h) + time.weight.val().select(0, t.clone()));
        }
        self.head.forward(h)
    }
}

/// A network under training with its own Adam.
pub(crate) struct Fitted<M> {
    pub(crate) net: M,
    optim: burn::optim::ModuleOptimizer,
}

/// What restoring a fitted network can fail on (the caller names the part).
#[derive(Debug)]
pub(crate) enum FittedError {
    Network(dpail_model::WeightsError),
    Optimizer(burn::store::RecordError),
    OptimizerUnreadable,
}

impl<M: burn::module::Module> Fitted<M> {
    /// `net` on an autodiff device, in training mode.
    pub(crate) fn new(net: M) -> Self {
        Self {
            net: net.train(),
            optim: AdamConfig::new().init(),
        }
    }

    /// One Adam step down `loss`; the gradient norm before the clip.
    pub(crate) fn descend(&mut self, loss: Tensor<1>, lr: f64, clip: f64) -> f64 {
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.net);
        let norm = grad_norm(&self.net, &grads);
        if clip > 0.0 && norm > clip {
            scale_grads(&self.net, &mut grads, clip / (norm + 1e-6));
        }
        let net = self.net.clone();
        self.net = self.optim.step(lr, net, grads);
        norm
    }

    pub(crate) fn bytes(&self) -> (Vec<u8>, Vec<u8>) {
        (
            module_to_bytes(&self.net.valid()),
            self.optim
                .into_bytes()
                .expect("optimiser state serialises")
                .to_vec(),
        )
    }

    /// `blank` (of the saved shape, on the plain device) loaded from [`Fitted::bytes`], moved
    /// to `autodiff`.
    pub(crate) fn restored(
        blank: M,
        (net, optim): (&[u8], &[u8]),
        autodiff: &Device,
    ) -> Result<Self, FittedError> {
        let net = module_from_bytes(blank, net).map_err(FittedError::Network)?;
        let optim = adam_from_bytes(optim).map_err(|e| match e {
            AdamBytesError::Record(source) => FittedError::Optimizer(source),
            AdamBytesError::Unreadable => FittedError::OptimizerUnreadable,
        })?;
        Ok(Self {
            net: net.to_device(autodiff).train(),
            optim,
        })
    }
}

/// Which discriminator a [`crate::gail::GailTrainer`] fits.
#[derive(Clone, Debug, PartialEq)]
pub enum DiscriminatorKind {
    /// GAIL's MLP of this hidden width.
    Mlp { hidden: usize },
    /// DRAIL's conditional diffusion model.
    Conditional(DiffusionDiscriminatorConfig),
    /// DiffAIL's unconditional diffusion model.
    Unconditional(DiffusionDiscriminatorConfig),
}

/// A diffusion discriminator's denoiser under training and its schedule.
pub(crate) struct Diffusion {
    fitted: Fitted<Denoiser>,
    /// DRAIL's (the label is an input) rather than DiffAIL's.
    conditional: bool,
    config: DiffusionDiscriminatorConfig,
    schedule: Schedule,
}

/// A saved network's bytes and its optimiser's ([`Fitted::bytes`]).
type Saved<'a> = (&'a [u8], &'a [u8]);

/// A discriminator of `dim`-wide (s, a) rows, one per [`DiscriminatorKind`].
// One per trainer, built once and never moved on a hot path: its size does not matter.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Discriminator {
    Mlp(Fitted<Mlp>),
    /// DRAIL's or DiffAIL's, as [`Diffusion::conditional`] says.
    Diffusion(Diffusion),
}

/// One draw of the forward process for `n` rows of `x0`: the noised rows, their noise and
/// their steps (antithetic: row r's step is N − 1 − that of row r − n/2 in the second half).
fn noise_rows(
    x0: &[f32],
    dim: usize,
    schedule: &Schedule,
    rng: &mut ChaCha8Rng,
) -> (Vec<f32>, Vec<f32>, Vec<i64>) {
    let n = x0.len() / dim;
    let steps = schedule.len();
    let half = n.div_ceil(2);
    let first: Vec<usize> = (0..half).map(|_| rng.random_range(0..steps)).collect();
    let t: Vec<usize> = (0..n)
        .map(|r| {
            if r < half {
                first[r]
            } else {
                steps - 1 - first[r - half]
            }
        })
        .collect();
    let eps = normal_vec(rng, n * dim, 1.0);
    let xt = (0..n * dim)
        .map(|k| {
            let i = t[k / dim];
            (schedule.sqrt_acp[i] * x0[k] as f64 + schedule.sqrt_1m_acp[i] * eps[k] as f64) as f32
        })
        .collect();
    (xt, eps, t.into_iter().map(|i| i as i64).collect())
}

impl Diffusion {
    /// A fresh denoiser on `device`, or `saved`'s network and optimiser moved to `autodiff`.
    fn new(
        config: &DiffusionDiscriminatorConfig,
        dim: usize,
        conditional: bool,
        device: &Device,
        saved: Option<(Saved<'_>, &Device)>,
    ) -> Result<Self, FittedError> {
        let blank = Denoiser::new(dim + usize::from(conditional), dim, config, device);
        Ok(Self {
            fitted: match saved {
                None => Fitted::new(blank),
                Some((saved, autodiff)) => Fitted::restored(blank, saved, autodiff)?,
            },
            conditional,
            schedule: Schedule::new(config.schedule, config.steps),
            config: config.clone(),
        })
    }

    /// L(x, c) per row at one draw: mean over the row of (ε − ε̂)², with `label` appended to
    /// the input when `Some`. (B,).
    fn errors(
        net: &Denoiser,
        xt: &Tensor<2>,
        eps: &Tensor<2>,
        t: &Tensor<1, Int>,
        label: Option<f32>,
    ) -> Tensor<1> {
        let [b, dim] = xt.dims();
        let input = match label {
            Some(c) => Tensor::cat(
                vec![xt.clone(), Tensor::<2>::full([b, 1], c, &xt.device())],
                1,
            ),
            None => xt.clone(),
        };
        (net.forward(input, t.clone()) - eps.clone())
            .square()
            .sum_dim(1)
            .reshape([b])
            / dim as f64
    }

    /// The statistic D is made of, per row, at one draw: DRAIL's L(x, c⁻) − L(x, c⁺) (D's
    /// logit) when conditional, else DiffAIL's L(x) (D = exp(−L)).
    fn statistic(
        &self,
        net: &Denoiser,
        x0: &[f32],
        dim: usize,
        device: &Device,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1> {
        let n = x0.len() / dim;
        let (xt, eps, t) = noise_rows(x0, dim, &self.schedule, rng);
        let xt = Tensor::<2>::from_data(TensorData::new(xt, [n, dim]), device);
        let eps = Tensor::<2>::from_data(TensorData::new(eps, [n, dim]), device);
        let t = Tensor::<1, Int>::from_data(TensorData::new(t, [n]), device);
        if self.conditional {
            Self::errors(net, &xt, &eps, &t, Some(0.0))
                - Self::errors(net, &xt, &eps, &t, Some(1.0))
        } else {
            Self::errors(net, &xt, &eps, &t, None)
        }
    }
}

/// log(1 − e^{−L}) for L ≥ 0, kept finite where L → 0 (there D → 1).
fn log_one_minus_exp_neg(l: Tensor<1>) -> Tensor<1> {
    (l.neg().exp().neg() + 1.0).clamp_min(1e-6).log()
}

impl Discriminator {
    pub(crate) fn new(kind: &DiscriminatorKind, dim: usize, device: &Device) -> Self {
        let ad = device.clone().autodiff();
        match kind {
            DiscriminatorKind::Mlp { hidden } => {
                Discriminator::Mlp(Fitted::new(Mlp::new(dim, *hidden, &ad)))
            }
            DiscriminatorKind::Conditional(c) | DiscriminatorKind::Unconditional(c) => {
                let conditional = matches!(kind, DiscriminatorKind::Conditional(_));
                let fresh = Diffusion::new(c, dim, conditional, &ad, None);
                Discriminator::Diffusion(fresh.expect("a fresh denoiser needs no reading"))
            }
        }
    }

    /// (log D, log(1 − D)) per row of `rows` (B × dim, normalised), on `device`'s autodiff
    /// graph when it has one.
    fn log_d(
        &self,
        rows: &[f32],
        dim: usize,
        device: &Device,
        rng: &mut ChaCha8Rng,
    ) -> (Tensor<1>, Tensor<1>) {
        match self {
            Discriminator::Mlp(f) => {
                let n = rows.len() / dim;
                let x = Tensor::<2>::from_data(TensorData::new(rows.to_vec(), [n, dim]), device);
                let logit = f.net.forward(x);
                (log_sigmoid(logit.clone()), log_sigmoid(logit.neg()))
            }
            Discriminator::Diffusion(d) if d.conditional => {
                let logit = d.statistic(&d.fitted.net, rows, dim, device, rng);
                (log_sigmoid(logit.clone()), log_sigmoid(logit.neg()))
            }
            Discriminator::Diffusion(d) => {
                let l = d.statistic(&d.fitted.net, rows, dim, device, rng);
                (l.clone().neg(), log_one_minus_exp_neg(l))
            }
        }
    }

    /// One Adam step of −(mean log D(expert) + mean log(1 − D(generated))).
    pub(crate) fn fit(
        &mut self,
        expert: &[f32],
        generated: &[f32],
        dim: usize,
        device: &Device,
        (lr, clip): (f64, f64),
        rng: &mut ChaCha8Rng,
    ) {
        let ad = device.clone().autodiff();
        let (log_d, _) = self.log_d(expert, dim, &ad, rng);
        let (_, log_1m_d) = self.log_d(generated, dim, &ad, rng);
        let loss = -(log_d.mean() + log_1m_d.mean());
        match self {
            Discriminator::Mlp(f) => f.descend(loss, lr, clip),
            Discriminator::Diffusion(d) => d.fitted.descend(loss, lr, clip),
        };
    }

    /// D's logit log D − log(1 − D) of every row (no gradient), what GAIL's reward reads; the
    /// diffusion discriminators' averaged over `reward_draws` draws of their statistic, or
    /// over one when not `for_reward` (the statistics of expert pairs).
    pub(crate) fn logits(
        &self,
        rows: &[f32],
        dim: usize,
        device: &Device,
        rng: &mut ChaCha8Rng,
        for_reward: bool,
    ) -> Vec<f64> {
        let mut mean_statistic = |d: &Diffusion| -> Vec<f64> {
            let net = d.fitted.net.valid();
            let draws = if for_reward { d.config.reward_draws } else { 1 };
            let mut sum = vec![0.0; rows.len() / dim];
            for _ in 0..draws {
                let s = values(d.statistic(&net, rows, dim, device, rng));
                sum.iter_mut()
                    .zip(s)
                    .for_each(|(a, b)| *a += b / draws as f64);
            }
            sum
        };
        match self {
            Discriminator::Mlp(f) => {
                let n = rows.len() / dim;
                let x = Tensor::<2>::from_data(TensorData::new(rows.to_vec(), [n, dim]), device);
                values(f.net.valid().forward(x))
            }
            Discriminator::Diffusion(d) if d.conditional => mean_statistic(d),
            Discriminator::Diffusion(d) => mean_statistic(d)
                .into_iter()
                // D = e^{−L}: logit = −L − log(1 − e^{−L}).
                .map(|l| {
                    let l = l.max(1e-12);
                    -l - (-(-l).exp_m1()).ln()
                })
                .collect(),
        }
    }

    pub(crate) fn bytes(&self) -> (Vec<u8>, Vec<u8>) {
        match self {
            Discriminator::Mlp(f) => f.bytes(),
            Discriminator::Diffusion(d) => d.fitted.bytes(),
        }
    }

    /// A discriminator of `kind` with the saved network and optimiser.
    pub(crate) fn restored(
        kind: &DiscriminatorKind,
        saved: Saved<'_>,
        dim: usize,
        device: &Device,
    ) -> Result<Self, FittedError> {
        let ad = device.clone().autodiff();
        Ok(match kind {
            DiscriminatorKind::Mlp { hidden } => Discriminator::Mlp(Fitted::restored(
                Mlp::new(dim, *hidden, device),
                saved,
                &ad,
            )?),
            DiscriminatorKind::Conditional(c) | DiscriminatorKind::Unconditional(c) => {
                let conditional = matches!(kind, DiscriminatorKind::Conditional(_));
                Discriminator::Diffusion(Diffusion::new(
                    c,
                    dim,
                    conditional,
                    device,
                    Some((saved, &ad)),
                )?)
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use rand::SeedableRng;

    const DIM: usize = 3;

    fn small() -> DiffusionDiscriminatorConfig {
        DiffusionDiscriminatorConfig {
            hidden: 32,
            layers: 2,
            steps: 10,
            reward_draws: 4,
            ..DiffusionDiscriminatorConfig::default()
        }
    }

    /// 64 rows: states spread over [−0.5, 0.5]², action `act`.
    fn rows(act: f32) -> Vec<f32> {
        (0..64)
            .flat_map(|i| [(i % 7) as f32 / 7.0 - 0.5, (i % 5) as f32 / 5.0 - 0.5, act])
            .collect()
    }

    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }

    #[test]
    fn the_steps_are_drawn_antithetically() {
        let s = Schedule::new(BetaSchedule::Cosine, 10);
        let x0 = rows(0.5);
        let (xt, eps, t) = noise_rows(&x0, DIM, &s, &mut ChaCha8Rng::seed_from_u64(1));
        assert!(t[..32].iter().zip(&t[32..]).all(|(a, b)| a + b == 9));
        assert!(t.iter().any(|&i| i != t[0]), "the steps vary: {t:?}");
        // x_t = √ᾱ x0 + √(1 − ᾱ) ε.
        let (k, i) = (40, t[40 / DIM] as usize);
        let want = s.sqrt_acp[i] * x0[k] as f64 + s.sqrt_1m_acp[i] * eps[k] as f64;
        assert!((xt[k] as f64 - want).abs() < 1e-6);
    }

    #[test]
    fn drail_is_even_where_the_label_is_ignored_and_diffail_pays_its_error() {
        let device = Device::flex();
        device.seed(3);
        let x0 = rows(0.5);
        // DRAIL with the label's input weights zeroed: both labels denoise alike, logit 0.
        let Discriminator::Diffusion(mut d) =
            Discriminator::new(&DiscriminatorKind::Conditional(small()), DIM, &device)
        else {
            unreachable!()
        };
        let first = &mut d.fitted.net.layers[0];
        let w = first.weight.val().valid();
        let [input, hidden] = w.dims();
        let w = w.slice_assign([DIM..input, 0..hidden], Tensor::zeros([1, hidden], &device));
        first.weight = Param::from_tensor(w);
        let disc = Discriminator::Diffusion(d);
        let f = disc.logits(&x0, DIM, &device, &mut ChaCha8Rng::seed_from_u64(2), true);
        assert!(f.iter().all(|v| v.abs() < 1e-5), "{f:?}");
        // DiffAIL with the head zeroed predicts ε̂ = 0, so L is the mean of ε² over the row
        // and D = e^{−L}: its logit is −L − log(1 − e^{−L}), the draws averaged.
        let Discriminator::Diffusion(mut d) =
            Discriminator::new(&DiscriminatorKind::Unconditional(small()), DIM, &device)
        else {
            unreachable!()
        };
        let head = &mut d.fitted.net.head;
        head.weight = Param::from_tensor(head.weight.val().valid().zeros_like());
        head.bias = head
            .bias
            .take()
            .map(|b| Param::from_tensor(b.val().valid().zeros_like()));
        let draws = d.config.reward_draws;
        let schedule = d.schedule.clone();
        let disc = Discriminator::Diffusion(d);
        let f = disc.logits(&x0, DIM, &device, &mut ChaCha8Rng::seed_from_u64(2), true);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut l = vec![0.0; 64];
        for _ in 0..draws {
            let (_, eps, _) = noise_rows(&x0, DIM, &schedule, &mut rng);
            for (r, row) in eps.chunks(DIM).enumerate() {
                l[r] += row.iter().map(|e| (*e as f64).powi(2)).sum::<f64>()
                    / DIM as f64
                    / draws as f64;
            }
        }
        for (got, l) in f.iter().zip(&l) {
            let want = -l - (1.0 - (-l).exp()).ln();
            assert!(
                (got - want).abs() < 1e-3 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }

    #[test]
    fn fitting_tells_expert_from_generated_pairs() {
        for kind in [
            DiscriminatorKind::Mlp { hidden: 32 },
            DiscriminatorKind::Conditional(small()),
            DiscriminatorKind::Unconditional(small()),
        ] {
            let device = Device::flex();
            device.seed(4);
            let mut disc = Discriminator::new(&kind, DIM, &device);
            let (expert, generated) = (rows(0.5), rows(-0.5));
            let gap = |disc: &Discriminator| {
                let mut rng = ChaCha8Rng::seed_from_u64(9);
                mean(&disc.logits(&expert, DIM, &device, &mut rng, true))
                    - mean(&disc.logits(&generated, DIM, &device, &mut rng, true))
            };
            let before = gap(&disc);
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            for _ in 0..200 {
                disc.fit(&expert, &generated, DIM, &device, (1e-3, 0.0), &mut rng);
            }
            let after = gap(&disc);
            assert!(
                after > before + 0.5,
                "{kind:?}: logit gap {before} → {after}"
            );
        }
    }
}
