//! The DPAIL surrogate (paper Eq. 9 on expert windows, Eq. 10 on generated ones), the
//! Diffusion-BC loss (Eq. 3), and the trainer that owns θ, θ_old (the snapshot) and Adam.
//!
//! Per window, the error is the squared noise error averaged over a transition's dimensions
//! and summed over the horizon: e(τ) = Σ_h mean_d (ε − ε_θ(τ^i, i))². The surrogate, maximised:
//!
//!   L = mean_E log σ(κ·(e_old − e_θ)) + mean_G log σ(κ_G·(e_θ − ê_old)),
//!
//! with κ = N·C_i held constant (the authors' coef·N = 100), κ_G = κ unless
//! `generated_kappa` says otherwise (or `generated_median_arg` adapts it during the run), and
//! ê_old the snapshot's error on generated windows as configured ([`GeneratedOldError`]).
//! `generated_term = false` leaves the second term out; `error_space = "prediction"` measures
//! e(τ) as the x0 error when the network predicts the sample ([`ErrorSpace`]).
//!
//! Each step also reports where the two terms sit on their sigmoids ([`TermDiagnostics`]): a
//! term whose argument is far right of 0 is saturated, log σ ≈ 0 with no gradient, and an
//! update then learns from the other term alone.

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::log_sigmoid;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use dpail_model::ops::Precision;
use dpail_model::policy::normal_vec;
use dpail_model::{DiffusionPolicy, ModelConfig, Prediction, Schedule, TemporalUnet};

/// What stands for θ_old's error on generated windows.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum GeneratedOldError {
    /// The paper: θ_old's error, clipped so it is never above `max` (paper: 0.2).
    Clip { max: f64 },
    /// The authors' code: replaced by 0.
    Zero,
    /// θ_old's error as it is.
    Raw,
}

/// In what terms a window's error e(τ) is measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorSpace {
    /// The paper's Eq. 9/10: the noise error ε − ε_θ, implied from the x0 estimate when the
    /// network predicts the sample. For an x0-predicting network that is the x0 error
    /// weighted by the step's signal-to-noise ratio ᾱ/(1 − ᾱ), which spans about three
    /// orders of magnitude over a cosine schedule, so the surrogate learns almost only from
    /// the least-noised steps.
    #[default]
    Noise,
    /// The error of the network's own output: the noise error for an ε-predicting network
    /// (the same as `noise`), the x0 error for an x0-predicting one, every step weighted
    /// alike, as Diffusion-BC trains it. The constant κ already drops the bound's per-step
    /// weights (as Diffusion-DPO does); this drops them in the network's parameterisation.
    Prediction,
}

/// What a latent-conditioned model's posterior q_φ(z | τ⁰) reads to give a window its code.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentPosterior {
    /// Each window alone, expert and generated, and the mutual-information term over the
    /// batch's windows: the codes come to split windows by where they are, so a code held
    /// for a whole episode follows its region and stops where the region ends.
    #[default]
    Window,
    /// An expert window's whole demonstration: the posterior's logits averaged over
    /// `episode_windows` windows spread evenly over it (the product of their posteriors,
    /// renormalised), so every window of one demonstration shares one code distribution and
    /// the mutual-information term is over demonstrations. A generated window takes the code
    /// its actor drew for the episode: (τ̄⁰, z) is then a draw from p_θold(τ⁰, z) itself, the
    /// exact posterior sample that q_φ(z | τ̄⁰) would approximate.
    Episode,
}

/// How θ_old follows θ after each iteration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum SnapshotUpdate {
    /// The paper: θ_old ← θ.
    Copy,
    /// The authors' code: θ_old ← keep·θ_old + (1 − keep)·θ (keep = 0.1).
    Average { keep: f64 },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DpailConfig {
    /// κ, the constant standing for N·C_i (authors: coef 2 × N 50 = 100).
    pub kappa: f64,
    /// κ of the generated-window term; unset: `kappa`. With e summed over the horizon, the
    /// term's argument κ·(e_θ − ê_old) is of order κ·H·(per-step error) for the clipped or
    /// zero ê_old, far into the sigmoid's flat part; a smaller κ_G brings it back.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub generated_kappa: Option<f64>,
    /// When set, κ_G adapts during the run: at the end of each iteration it becomes this value
    /// over the iteration's mean median gap e_θ − ê_old on generated windows, so that the
    /// term's median argument sits near this value, on the sigmoid's slope rather than its
    /// flat part (it starts at `generated_kappa`, or `kappa`). The rule the fixed `kappa-g`
    /// ablation applied by hand from a clip run's medians (docs/results-generated-term.md).
    /// 0: κ_G stays fixed (the paper and the authors' code).
    pub generated_median_arg: f64,
    /// How far the adaptive κ_G may move from κ, a factor either way (at least 1). The mazes'
    /// ε-predicting models need κ/100 at most; an x0-predicting model's implied noise errors
    /// are larger at the low-noise steps, so its median gap is 50–100 and κ_G must reach
    /// κ/10⁴ for the term's argument to come back to the slope.
    pub generated_kappa_range: f64,
    /// The generated-window term (Eq. 10) in the objective; false: the expert term alone (an
    /// ablation: the rollouts then change nothing but θ_old's schedule).
    pub generated_term: bool,
    pub generated_old_error: GeneratedOldError,
    pub snapshot_update: SnapshotUpdate,
    /// Keep per update of a moving average of θ over DPAIL's updates (Diffuser's EMA, as
    /// `learner.bc_ema` is for the Diffusion-BC start), started from θ at the first update;
    /// the average is then the policy a run saves (`policy.safetensors`) and evaluates (a
    /// checkpoint's evaluated weights), while the actors still sample with θ_old as the bound
    /// asks: an Adam iterate carries its own step noise, which an evaluated policy need not.
    /// On Walker2d it measured no gain, the score's drift being the objective's
    /// (docs/results-locomotion.md). 0: the saved policy is θ_old (the paper).
    pub eval_ema: f64,
    /// One ε for θ and θ_old (the paper's Eq. 9/10) or one each (the authors' code).
    pub shared_noise: bool,
    /// Leave the conditioned first state out of the error (it is given, not denoised); the
    /// authors' code keeps it in.
    pub mask_condition: bool,
    /// Weight of the first transition's action entries in both terms' errors (Diffuser's
    /// locomotion `action_weight`, as `learner.bc_action_weight` is for Diffusion-BC): the
    /// first action is the one an actor executes first, and with weight 1 it is 6 of ~190
    /// entries of a HalfCheetah window, so the surrogate barely watches it. 1: the paper's error.
    pub action_weight: f64,
    /// In what terms e(τ) is measured ([`ErrorSpace`]; the paper's: `noise`).
    pub error_space: ErrorSpace,
    /// Global gradient-norm clip (authors: 0.5); 0 turns it off.
    pub grad_clip: f64,
    pub lr: f64,
    pub seed: u64,
    /// Threads one update step's batch is split over, each computing the loss and gradients
    /// of its share on its own core (the small tensors of a Maze2d update stay below the CPU
    /// backend's own threading threshold). The sums equal the single graph's up to float
    /// rounding, so a run reproduces bit for bit only with the same value; 1: one graph.
    pub threads: usize,
    /// The matrix products of an update: `fp32`, or `bf16` (operands rounded to bfloat16, sums
    /// in fp32) where the CPU has AVX-512 BF16; elsewhere `bf16` runs fp32
    /// (`dpail_model::ops::bf16`).
    pub precision: Precision,
    /// Weight of the mutual-information term MI(τ⁰, z) of appendix F that trains a
    /// latent-conditioned model's posterior q_φ(z | τ⁰) beside the bound (in DPAIL and in
    /// Diffusion-BC); unused with `model.latent_codes = 0`.
    pub mi_weight: f64,
    /// What the posterior reads: each window (`window`) or the window's episode (`episode`);
    /// unused with `model.latent_codes = 0`.
    pub latent_posterior: LatentPosterior,
    /// With `latent_posterior = "episode"`: how many windows of a demonstration, spread from
    /// its first to its last, the posterior's logits are averaged over (1: the last alone).
    pub episode_windows: usize,
}

impl Default for DpailConfig {
    fn default() -> Self {
        Self {
            kappa: 100.0,
            generated_kappa: None,
            generated_median_arg: 0.0,
            generated_kappa_range: ADAPTIVE_KAPPA_RANGE,
            generated_term: true,
            generated_old_error: GeneratedOldError::Clip { max: 0.2 },
            snapshot_update: SnapshotUpdate::Copy,
            eval_ema: 0.0,
            shared_noise: true,
            mask_condition: true,
            action_weight: 1.0,
            error_space: ErrorSpace::Noise,
            grad_clip: 0.5,
            lr: 2e-4,
            seed: 0,
            threads: 2,
            precision: Precision::Fp32,
            mi_weight: 1.0,
            latent_posterior: LatentPosterior::Window,
            episode_windows: 8,
        }
    }
}

/// What one update step reports (all as the surrogate is maximised: higher is better).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepStats {
    /// −(l_expert + l_generated), what the optimiser minimises.
    pub loss: f64,
    /// mean log σ(κ(e_old − e_θ)) over expert windows (Eq. 9).
    pub l_expert: f64,
    /// mean log σ(κ(e_θ − ê_old)) over generated windows (Eq. 10); 0 without generated windows.
    pub l_generated: f64,
    /// mean (e_old − e_θ) over expert windows: how much better θ denoises expert data.
    pub gap_expert: f64,
    /// mean (e_θ − ê_old) over generated windows.
    pub gap_generated: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Where each term sits on its sigmoid and what it adds to the gradient.
    #[serde(flatten)]
    pub terms: TermDiagnostics,
    /// A latent-conditioned model's posterior on the step's windows (zeros otherwise).
    #[serde(flatten)]
    pub latent: LatentStats,
}

/// How a latent-conditioned model's posterior q_φ(z | τ⁰) splits a batch of windows: the
/// batch estimate of MI(τ⁰, z) = H(z) − H(z | τ⁰) that trains it, and its first part.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LatentStats {
    /// H(p̄) − mean H(q_φ(· | τ⁰)) over the batch (nats; at most ln K).
    #[serde(default)]
    pub mutual_information: f64,
    /// H(p̄), the entropy of the batch's mean posterior: ln K when the codes are used evenly.
    #[serde(default)]
    pub code_entropy: f64,
}

/// A term is saturated on a window when its sigmoid's argument is above this: log σ is then
/// within 5·10⁻⁵ of 0 and so is its slope, so the window adds (almost) no gradient.
pub const SATURATED_ARG: f64 = 10.0;

/// Where the two terms of a step sit on their sigmoids, over the step's batch, and each
/// term's gradient norm (both before the clip). An iteration's figures are the means of its
/// steps' ([`StepStats::mean`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TermDiagnostics {
    /// 10, 50 and 90 % quantiles of κ·(e_old − e_θ) over the expert windows.
    pub arg_expert: [f64; 3],
    /// 10, 50 and 90 % quantiles of κ_G·(e_θ − ê_old) over the generated windows.
    pub arg_generated: [f64; 3],
    /// Fraction of the expert windows whose argument is above [`SATURATED_ARG`].
    pub saturated_expert: f64,
    /// Fraction of the generated windows whose argument is above [`SATURATED_ARG`].
    pub saturated_generated: f64,
    /// Norm of the expert term's gradient (0 where no step computed one, e.g. `evaluate`).
    pub grad_norm_expert: f64,
    /// Norm of the generated term's gradient.
    pub grad_norm_generated: f64,
    /// κ_G, the generated term's κ, the step used (it moves with `generated_median_arg`).
    pub kappa_generated: f64,
}

impl TermDiagnostics {
    /// Quantiles and saturated fractions of per-window arguments (norms left at 0).
    fn of_args(expert: &[f64], generated: &[f64]) -> Self {
        Self {
            arg_expert: quantiles(expert),
            arg_generated: quantiles(generated),
            saturated_expert: saturated(expert),
            saturated_generated: saturated(generated),
            grad_norm_expert: 0.0,
            grad_norm_generated: 0.0,
            kappa_generated: 0.0,
        }
    }
}

/// The 10, 50 and 90 % quantiles (linear between order statistics); zeros when empty.
pub(crate) fn quantiles(values: &[f64]) -> [f64; 3] {
    if values.is_empty() {
        return [0.0; 3];
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    [0.1, 0.5, 0.9].map(|q| {
        let x = q * (v.len() - 1) as f64;
        let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (x - lo as f64)
    })
}

pub(crate) fn saturated(args: &[f64]) -> f64 {
    if args.is_empty() {
        return 0.0;
    }
    args.iter().filter(|&&a| a > SATURATED_ARG).count() as f64 / args.len() as f64
}

impl StepStats {
    /// The mean of several steps' statistics, field by field (an iteration's line).
    pub fn mean(steps: &[StepStats]) -> StepStats {
        let n = steps.len().max(1) as f64;
        let mut m = StepStats::default();
        for s in steps {
            m.loss += s.loss / n;
            m.l_expert += s.l_expert / n;
            m.l_generated += s.l_generated / n;
            m.gap_expert += s.gap_expert / n;
            m.gap_generated += s.gap_generated / n;
            m.grad_norm += s.grad_norm / n;
            let (t, u) = (&mut m.terms, &s.terms);
            for k in 0..3 {
                t.arg_expert[k] += u.arg_expert[k] / n;
                t.arg_generated[k] += u.arg_generated[k] / n;
            }
            t.saturated_expert += u.saturated_expert / n;
            t.saturated_generated += u.saturated_generated / n;
            t.grad_norm_expert += u.grad_norm_expert / n;
            t.grad_norm_generated += u.grad_norm_generated / n;
            t.kappa_generated += u.kappa_generated / n;
            m.latent.mutual_information += s.latent.mutual_information / n;
            m.latent.code_entropy += s.latent.code_entropy / n;
        }
        m
    }
}

/// Per-window errors of θ and θ_old on a batch ([`Trainer::window_errors`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WindowErrors {
    pub expert_theta: Vec<f64>,
    pub expert_old: Vec<f64>,
    pub generated_theta: Vec<f64>,
    pub generated_old: Vec<f64>,
}

/// A batch of windows, normalised, row-major B × H × D.
pub struct Windows<'a> {
    pub data: &'a [f32],
    pub count: usize,
}

/// Beside a batch, what an episode-level posterior reads ([`LatentPosterior::Episode`]);
/// the default (nothing) gives every window its code from the window alone.
#[derive(Clone, Copy, Debug, Default)]
pub struct EpisodeCodes<'a> {
    /// Per expert window, [`DpailConfig::episode_windows`] windows of its demonstration,
    /// normalised, B × M × H × D: its code is drawn from the posterior over them.
    pub expert_episodes: Option<&'a [f32]>,
    /// Per generated window, the code its actor drew for the episode (each < K).
    pub generated: Option<&'a [u32]>,
}

/// What the learner knows of a generated window beside its rows (every window lies inside
/// one episode piece).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WindowTag {
    /// Its last transition ended the episode by termination (a fall, a goal): nothing follows
    /// it, so a method that bootstraps values stops there.
    pub terminal: bool,
    /// The latent code the actor's policy was conditioned on for the episode (InfoGAIL; 0 for
    /// a policy without codes).
    pub code: u32,
    /// Leading rows that are not transitions: a piece whose episode ended by termination
    /// before it filled a window still gives one window (when its bank is asked to), its
    /// transitions at the window's end after `pad` copies of its first row. A method reading
    /// such windows leaves those rows out; 0 for every other window.
    pub pad: u32,
}

impl WindowTag {
    /// The window's rows that are transitions: `pad..window`.
    pub fn rows(&self, window: usize) -> std::ops::Range<usize> {
        (self.pad as usize).min(window)..window
    }
}

/// A trainer's full state as bytes and words, for checkpoints.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainerState {
    pub theta: Vec<u8>,
    pub snapshot: Vec<u8>,
    pub optimizer: Vec<u8>,
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    pub rng_word_pos: u128,
    pub steps_done: u64,
    /// κ_G as adapted so far (`generated_median_arg`); None: the config's (checkpoints
    /// written before κ_G could adapt).
    pub kappa_generated: Option<f64>,
    /// A method's own networks and optimisers beside θ, θ_old and θ's Adam, by name (GAIL's
    /// critic and discriminator); empty for DPAIL and ASAF.
    pub extra: Vec<(String, Vec<u8>)>,
}

/// θ under training, θ_old (the snapshot), Adam, and the noise stream.
pub struct Trainer {
    pub config: DpailConfig,
    pub model: ModelConfig,
    pub schedule: Schedule,
    /// θ, on the autodiff device.
    pub theta: TemporalUnet,
    /// θ_old, without autodiff.
    pub snapshot: TemporalUnet,
    optim: burn::optim::ModuleOptimizer,
    rng: ChaCha8Rng,
    device: Device,
    pub steps_done: u64,
    /// κ_G now: the config's, moved at each iteration's end when `generated_median_arg` is set.
    kappa_generated: f64,
    /// The median gap e_θ − ê_old on generated windows of each step since the last iteration
    /// ended (what the adaptive κ_G is set from).
    median_gaps: Vec<f64>,
    /// The posterior's figures of the last Diffusion-BC step.
    last_latent: LatentStats,
    /// With `eval_ema` > 0: the moving average of θ over DPAIL's updates (None before the first).
    average: Option<TemporalUnet>,
}

/// The name of the moving average of θ (`eval_ema`) among a [`TrainerState`]'s extra networks.
pub const EVAL_EMA_EXTRA: &str = "eval_ema";

impl TrainerState {
    /// The bytes of the extra network `name`, if the state carries one.
    pub fn extra_named(&self, name: &str) -> Option<&[u8]> {
        self.extra
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, bytes)| bytes.as_slice())
    }

    /// The weights a run evaluates from this state: the moving average of θ where the run
    /// kept one (`eval_ema`), else θ_old.
    pub fn evaluated_weights(&self) -> &[u8] {
        self.extra_named(EVAL_EMA_EXTRA).unwrap_or(&self.snapshot)
    }
}

/// How far the adaptive κ_G may move from κ unless configured (`generated_kappa_range`; a
/// factor either way): one odd iteration cannot switch the term off or blow it up.
pub const ADAPTIVE_KAPPA_RANGE: f64 = 100.0;

/// Per-window error e = Σ_h mean_d (ε − ε̂)² (with the conditioned entries masked out when
/// `mask` is given), shape (B,).
fn window_error(eps: Tensor<3>, pred: Tensor<3>, mask: Option<Tensor<3>>) -> Tensor<1> {
    let [b, _, d] = eps.dims();
    let mut sq = (eps - pred).square();
    if let Some(m) = mask {
        sq = sq * m;
    }
    sq.sum_dim(2).sum_dim(1).reshape([b]) / d as f64
}

impl Trainer {
    /// Starts from a policy's weights: θ = θ_old = the policy's net.
    pub fn new(policy: &DiffusionPolicy, config: DpailConfig, device: &Device) -> Self {
        if config.precision == Precision::Bf16 && !dpail_model::ops::bf16::available() {
            tracing::warn!(
                "dpail.precision = \"bf16\", but this CPU has no AVX-512 BF16 (or DPAIL_BF16=off): \
                 the update's products run in fp32"
            );
        }
        let plain = policy.net.clone().to_device(device).valid();
        let theta = plain.clone().to_device(&device.clone().autodiff()).train();
        Self {
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            optim: AdamConfig::new().init(),
            model: policy.config.clone(),
            schedule: policy.schedule.clone(),
            snapshot: plain,
            theta,
            device: device.clone(),
            kappa_generated: config.generated_kappa.unwrap_or(config.kappa),
            median_gaps: Vec::new(),
            last_latent: LatentStats::default(),
            average: None,
            config,
            steps_done: 0,
        }
    }

    /// Restarts the noise stream (diffusion steps and ε) from `seed`.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// θ as a plain (no-autodiff) module, e.g. to publish it.
    pub fn theta_plain(&self) -> TemporalUnet {
        self.theta.valid()
    }

    /// Noises `x0` (B × H × D, normalised) at per-window steps, re-imposing the clean first
    /// state as sampling does. Returns (x_t, ε, t as floats).
    fn noised(
        &self,
        x0: &[f32],
        b: usize,
        steps: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> (Vec<f32>, Vec<f32>) {
        let (h, d, o) = (
            self.model.horizon,
            self.model.transition_dim(),
            self.model.obs_dim,
        );
        let eps = normal_vec(rng, b * h * d, 1.0);
        let mut xt = vec![0f32; b * h * d];
        for (w, &step) in steps.iter().enumerate().take(b) {
            let (a, s) = (
                self.schedule.sqrt_acp[step] as f32,
                self.schedule.sqrt_1m_acp[step] as f32,
            );
            let r = w * h * d..(w + 1) * h * d;
            for k in r.clone() {
                xt[k] = a * x0[k] + s * eps[k];
            }
            xt[r.start..r.start + o].copy_from_slice(&x0[r.start..r.start + o]);
        }
        (xt, eps)
    }

    /// The error's per-entry weights, B × H × D: the given first state left out when
    /// `mask_condition` is set, the first transition's actions weighted by
    /// `first_action_weight` (Diffusion-BC's `bc_action_weight`, the surrogate's `action_weight`).
    /// `None` when every weight would be 1.
    fn entry_weights(&self, b: usize, first_action_weight: f32) -> Option<Tensor<3>> {
        if !self.config.mask_condition && first_action_weight == 1.0 {
            return None;
        }
        let (h, d, o) = (
            self.model.horizon,
            self.model.transition_dim(),
            self.model.obs_dim,
        );
        let mut m = vec![1f32; h * d];
        if self.config.mask_condition {
            m[..o].iter_mut().for_each(|v| *v = 0.0);
        }
        m[o..d].iter_mut().for_each(|v| *v = first_action_weight);
        Some(Tensor::<3>::from_data(TensorData::new(m, [1, h, d]), &self.device).repeat_dim(0, b))
    }

    /// Draws the diffusion steps and noise for a batch of expert then generated windows:
    /// everything random about one surrogate evaluation, drawn before any shard runs so the
    /// stream does not depend on `threads`.
    fn draw(
        &self,
        expert: &Windows<'_>,
        generated: &Windows<'_>,
        episodes: EpisodeCodes<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Draw {
        let (h, d) = (self.model.horizon, self.model.transition_dim());
        let (be, bg) = (expert.count, generated.count);
        let b = be + bg;
        assert_eq!(
            expert.data.len(),
            be * h * d,
            "expert windows must be B × H × D"
        );
        assert_eq!(
            generated.data.len(),
            bg * h * d,
            "generated windows must be B × H × D"
        );
        let x0: Vec<f32> = expert.data.iter().chain(generated.data).copied().collect();
        let n = self.schedule.len();
        let steps: Vec<usize> = (0..b).map(|_| rng.random_range(0..n)).collect();
        let (xt, eps) = self.noised(&x0, b, &steps, rng);
        let old = (!self.config.shared_noise).then(|| self.noised(&x0, b, &steps, rng));
        let codes = self.batch_codes(&x0, (be, bg), episodes, rng);
        Draw {
            be,
            bg,
            x0,
            steps,
            xt,
            eps,
            old,
            codes,
        }
    }

    /// A latent-conditioned model's code for each of the `be + bg` clean windows `x0`
    /// (normalised, expert rows then generated), drawn after everything else so that an
    /// unconditioned model's stream is unchanged; None for an unconditioned model. An expert
    /// window's code is drawn from θ's posterior over its demonstration where `episodes`
    /// holds it, else over the window; a generated window's is its actor's where `episodes`
    /// holds them, else drawn from the posterior over the window. The bound's terms take the
    /// codes as given: the dependence of their expectation over z on φ is not
    /// differentiated, and the mutual-information term alone trains φ.
    fn batch_codes(
        &self,
        x0: &[f32],
        (be, bg): (usize, usize),
        episodes: EpisodeCodes<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Option<Vec<usize>> {
        let k = self.model.latent_codes;
        if k == 0 || be + bg == 0 {
            return None;
        }
        let w = self.model.horizon * self.model.transition_dim();
        let mut codes = match episodes.expert_episodes {
            Some(ctx) => drawn_codes(
                &self.posterior(ctx, be, self.config.episode_windows),
                k,
                rng,
            ),
            None if episodes.generated.is_none() => {
                // Every window alone, in one pass (the window posterior's stream).
                return Some(drawn_codes(&self.posterior(x0, be + bg, 1), k, rng));
            }
            None => drawn_codes(&self.posterior(&x0[..be * w], be, 1), k, rng),
        };
        match episodes.generated {
            Some(given) => {
                assert_eq!(given.len(), bg, "one code per generated window");
                codes.extend(given.iter().map(|&c| {
                    assert!((c as usize) < k, "code {c} of a policy with {k} codes");
                    c as usize
                }));
            }
            None => codes.extend(drawn_codes(&self.posterior(&x0[be * w..], bg, 1), k, rng)),
        }
        Some(codes)
    }

    /// θ's posterior q_φ(z | ·), rows × K, over `rows` groups of `pool` clean windows
    /// (normalised, rows·pool × H × D): each group's logits averaged over its windows (the
    /// episode posterior with `pool` = `episode_windows`); empty for an unconditioned model.
    pub fn posterior(&self, windows: &[f32], rows: usize, pool: usize) -> Vec<f32> {
        if self.model.latent_codes == 0 {
            return Vec::new();
        }
        pooled_posterior(
            &self.theta.valid(),
            windows,
            rows,
            pool,
            &self.model,
            &self.device,
        )
    }

    /// The mutual-information term on `rows` groups of `pool` clean windows (normalised; one
    /// group per window with `pool` = 1, per demonstration with the episode posterior): −w·MI
    /// and its gradient (which reaches only the posterior's parameters), with the batch's
    /// [`LatentStats`]. MI(τ⁰, z) = H(p̄) − mean_τ H(q_φ(· | τ)), p̄ the batch's mean
    /// posterior: the estimate of appendix F's E_{q_φ(τ⁰, z)} log q_φ(τ⁰, z) / (q(τ⁰) q_φ(z))
    /// over the batch. None for an unconditioned model.
    fn mutual_information_grads(
        &self,
        windows: &[f32],
        rows: usize,
        pool: usize,
    ) -> Option<(GradientsParams, LatentStats)> {
        if self.model.latent_codes == 0 || rows == 0 {
            return None;
        }
        let (h, d) = (self.model.horizon, self.model.transition_dim());
        let ad = self.device.clone().autodiff();
        let x = Tensor::<3>::from_data(TensorData::new(windows.to_vec(), [rows * pool, h, d]), &ad);
        let logits = pooled_logits(self.theta.posterior_logits(x)?, rows, pool);
        let (mi, code_entropy) = mutual_information(logits);
        let stats = LatentStats {
            mutual_information: scalar(mi.clone().inner()),
            code_entropy: scalar(code_entropy.inner()),
        };
        let loss = -mi * self.config.mi_weight;
        Some((
            GradientsParams::from_grads(loss.backward(), &self.theta),
            stats,
        ))
    }

    /// The mutual-information term of a step on the clean windows `x0`, `be` expert rows then
    /// `bg` generated: over the expert windows' demonstrations where `episodes` holds them,
    /// else over every window.
    fn batch_mutual_information(
        &self,
        x0: &[f32],
        (be, bg): (usize, usize),
        episodes: EpisodeCodes<'_>,
    ) -> Option<(GradientsParams, LatentStats)> {
        match episodes.expert_episodes {
            Some(ctx) => self.mutual_information_grads(ctx, be, self.config.episode_windows),
            None => self.mutual_information_grads(x0, be + bg, 1),
        }
    }

    /// How many windows of each expert window's demonstration the learner passes beside a
    /// batch ([`EpisodeCodes::expert_episodes`]): `episode_windows` for a latent-conditioned
    /// model with the episode posterior, else 0 (none read).
    pub fn episode_windows(&self) -> usize {
        if self.model.latent_codes > 0 && self.config.latent_posterior == LatentPosterior::Episode {
            self.config.episode_windows
        } else {
            0
        }
    }

    /// θ's (autodiff) and θ_old's errors on windows `rows` of a drawn batch, shape (rows,).
    fn share_errors(
        &self,
        theta: &TemporalUnet,
        draw: &Draw,
        rows: std::ops::Range<usize>,
    ) -> (Tensor<1>, Tensor<1>) {
        let (h, d) = (self.model.horizon, self.model.transition_dim());
        let w = h * d;
        let b = rows.len();
        let ad = self.device.clone().autodiff();
        let plain = &self.device;
        let shape = [b, h, d];
        let part = |v: &[f32]| v[rows.start * w..rows.end * w].to_vec();
        let tens =
            |v: Vec<f32>, dev: &Device| Tensor::<3>::from_data(TensorData::new(v, shape), dev);
        let t_f: Vec<f32> = draw.steps[rows.clone()].iter().map(|&s| s as f32).collect();
        let t_ad = Tensor::<1>::from_data(TensorData::new(t_f.clone(), [b]), &ad);
        let t_plain = Tensor::<1>::from_data(TensorData::new(t_f, [b]), plain);
        let mask = self.entry_weights(b, self.config.action_weight as f32);
        let (xt_old, eps_old) = match &draw.old {
            Some((x, e)) => (x, e),
            None => (&draw.xt, &draw.eps),
        };
        let steps = &draw.steps[rows.clone()];
        let xt = tens(part(&draw.xt), &ad);
        let xt_old = tens(part(xt_old), plain);
        let k = self.model.latent_codes;
        let codes = |dev: &Device| {
            draw.codes
                .as_ref()
                .map(|c| dpail_model::unet::one_hot(&c[rows.clone()], k, dev))
        };
        let out_theta = theta.forward_coded(xt.clone(), t_ad, codes(&ad));
        let out_old = self
            .snapshot
            .forward_coded(xt_old.clone(), t_plain, codes(plain));
        // What each output is measured against: the clean window in x0 terms, else the noise.
        let ((target, estimate), (target_old, estimate_old)) = if self.config.error_space
            == ErrorSpace::Prediction
            && self.model.prediction == Prediction::Sample
        {
            let x0 = part(&draw.x0);
            (
                (tens(x0.clone(), &ad), out_theta),
                (tens(x0, plain), out_old),
            )
        } else {
            (
                (
                    tens(part(&draw.eps), &ad),
                    self.implied_noise(out_theta, xt, steps),
                ),
                (
                    tens(part(eps_old), plain),
                    self.implied_noise(out_old, xt_old, steps),
                ),
            )
        };
        let e_theta = window_error(target, estimate, mask.clone().map(|m| m.to_device(&ad)));
        let e_old = window_error(target_old, estimate_old, mask);
        (e_theta, e_old)
    }

    /// The noise the network's output `out` on `xt` implies (its output itself when it
    /// predicts ε; from its x0 estimate when it predicts the sample), per window's step.
    fn implied_noise(&self, out: Tensor<3>, xt: Tensor<3>, steps: &[usize]) -> Tensor<3> {
        if self.model.prediction == Prediction::Epsilon {
            return out;
        }
        let dev = out.device();
        let coef = |f: &dyn Fn(usize) -> f64| {
            let v: Vec<f32> = steps.iter().map(|&s| f(s) as f32).collect();
            Tensor::<3>::from_data(TensorData::new(v, [steps.len(), 1, 1]), &dev)
        };
        let s = &self.schedule;
        let a = coef(&|i| s.sqrt_acp[i]);
        let inv = coef(&|i| 1.0 / s.sqrt_1m_acp[i]);
        (xt - out * a) * inv
    }

    /// κ_G, the generated-window term's κ, as it stands now.
    pub fn generated_kappa(&self) -> f64 {
        self.kappa_generated
    }

    /// With `generated_median_arg` above 0: κ_G ← target / (the mean of the iteration's median
    /// generated gaps), within [κ / r, κ · r], r = `generated_kappa_range`. A mean
    /// gap at or below 0 leaves κ_G as it is: the term is on its slope already.
    fn adapt_generated_kappa(&mut self) {
        let gaps = std::mem::take(&mut self.median_gaps);
        let target = self.config.generated_median_arg;
        if target <= 0.0 || gaps.is_empty() {
            return;
        }
        let gap = gaps.iter().sum::<f64>() / gaps.len() as f64;
        if gap > 0.0 && gap.is_finite() {
            let (k, range) = (self.config.kappa, self.config.generated_kappa_range);
            self.kappa_generated = (target / gap).clamp(k / range, k * range);
        }
    }

    /// The surrogate's share from windows `rows` of a drawn batch, with θ = `theta` (an
    /// autodiff copy of this trainer's θ). Sums over the share are divided by the whole
    /// batch's counts, so the shares' losses and statistics add up to the batch's.
    fn surrogate_share(
        &self,
        theta: &TemporalUnet,
        draw: &Draw,
        rows: std::ops::Range<usize>,
    ) -> (Tensor<1>, Share) {
        let (be, bg) = (draw.be, draw.bg);
        let b = rows.len();
        let ne = rows.end.min(be).saturating_sub(rows.start);
        let ng = b - ne;
        let ad = self.device.clone().autodiff();
        let (e_theta, e_old) = self.share_errors(theta, draw, rows);
        let kappa = self.config.kappa;
        let mut share = Share::default();
        let mut objective: Option<Tensor<1>> = None;
        if ne > 0 {
            let gap =
                e_old.clone().narrow(0, 0, ne).to_device(&ad) - e_theta.clone().narrow(0, 0, ne);
            let arg = gap.clone() * kappa;
            let l = log_sigmoid(arg.clone()).sum() / be as f64;
            share.stats.l_expert = scalar(l.clone().inner());
            share.stats.gap_expert = scalar(gap.inner().sum()) / be as f64;
            share.args_expert = values(arg.inner());
            objective = Some(l);
        }
        if ng > 0 {
            let e_old_g = e_old.narrow(0, ne, ng);
            let e_hat = match self.config.generated_old_error {
                GeneratedOldError::Clip { max } => e_old_g.clamp_max(max),
                GeneratedOldError::Zero => e_old_g.zeros_like(),
                GeneratedOldError::Raw => e_old_g,
            };
            let gap = e_theta.narrow(0, ne, ng) - e_hat.to_device(&ad);
            let arg = gap.clone() * self.generated_kappa();
            let l = log_sigmoid(arg.clone()).sum() / bg as f64;
            share.stats.l_generated = scalar(l.clone().inner());
            share.stats.gap_generated = scalar(gap.inner().sum()) / bg as f64;
            share.args_generated = values(arg.inner());
            objective = Some(match objective {
                Some(o) => o + l,
                None => l,
            });
        }
        let loss = -objective.expect("a share holds at least one window");
        share.stats.loss = scalar(loss.clone().inner());
        (loss, share)
    }

    /// Runs `share(θ, rows)` on each of `ranges` (concurrently when `config.threads` > 1,
    /// each on a fresh autodiff copy of θ, so no graph is shared) and returns each range's
    /// gradients and statistics, in order; `share` scales its loss so the ranges add up.
    fn range_grads<S: Send>(
        &self,
        ranges: &[std::ops::Range<usize>],
        share: impl Fn(&TemporalUnet, std::ops::Range<usize>) -> (Tensor<1>, S) + Sync,
    ) -> Vec<(GradientsParams, S)> {
        let fresh_copies = ranges.len() > 1;
        let concurrent = self.config.threads > 1;
        dpail_model::backend::run_ranges(ranges, concurrent, |r| {
            let theta = if fresh_copies {
                self.theta
                    .valid()
                    .to_device(&self.device.clone().autodiff())
                    .train()
            } else {
                self.theta.clone()
            };
            // The forward and the backward run on this thread, so its setting covers both.
            dpail_model::ops::with_precision(self.config.precision, || {
                let (loss, stats) = share(&theta, r);
                (GradientsParams::from_grads(loss.backward(), &theta), stats)
            })
        })
    }

    /// Adds gradients `from` into `into`, parameter by parameter.
    fn add_grads(&self, into: &mut GradientsParams, from: GradientsParams) {
        let mut add = AddGrads { into, from };
        self.theta.visit(&mut add);
    }

    /// Sums a list of gradients (None when empty).
    fn sum_grads(&self, grads: Vec<GradientsParams>) -> Option<GradientsParams> {
        let mut it = grads.into_iter();
        let mut total = it.next()?;
        for g in it {
            self.add_grads(&mut total, g);
        }
        Some(total)
    }

    /// The global norm of gradients over θ's parameters.
    fn grad_norm(&self, grads: &GradientsParams) -> f64 {
        let mut norm = GradNorm { grads, sum: 0.0 };
        self.theta.visit(&mut norm);
        norm.sum.sqrt()
    }

    /// The loss and gradients of a batch of `rows` windows over `config.threads` shares;
    /// returns the summed gradients and the shares' statistics in order.
    fn sharded_grads<S: Send>(
        &self,
        rows: usize,
        share: impl Fn(&TemporalUnet, std::ops::Range<usize>) -> (Tensor<1>, S) + Sync,
    ) -> (GradientsParams, Vec<S>) {
        let ranges = dpail_model::backend::split_range(0..rows, self.config.threads);
        let (grads, stats): (Vec<_>, Vec<_>) = self.range_grads(&ranges, share).into_iter().unzip();
        (self.sum_grads(grads).expect("at least one share"), stats)
    }

    /// The whole surrogate on a drawn batch: its gradients and statistics. The shares never
    /// mix the two kinds of window (expert rows, then generated rows, split over the threads
    /// in proportion), so each term's own gradient, and its norm, comes for free.
    fn surrogate(&self, draw: &Draw) -> (GradientsParams, StepStats) {
        let ranges = term_ranges(draw.be, draw.bg, self.config.threads);
        let results = self.range_grads(&ranges, |theta, rows| {
            self.surrogate_share(theta, draw, rows)
        });
        let (mut expert, mut generated, mut shares) = (Vec::new(), Vec::new(), Vec::new());
        for (range, (g, share)) in ranges.iter().zip(results) {
            if range.start < draw.be {
                expert.push(g);
            } else {
                generated.push(g);
            }
            shares.push(share);
        }
        let mut stats = Share::sum(&shares, self.kappa_generated);
        let expert = self.sum_grads(expert);
        let generated = self.sum_grads(generated);
        stats.terms.grad_norm_expert = expert.as_ref().map_or(0.0, |g| self.grad_norm(g));
        stats.terms.grad_norm_generated = generated.as_ref().map_or(0.0, |g| self.grad_norm(g));
        let grads = self
            .sum_grads(expert.into_iter().chain(generated).collect())
            .expect("a batch holds at least one window");
        (grads, stats)
    }

    /// The generated windows the objective counts: none with `generated_term` off.
    fn counted<'a>(&self, generated: Windows<'a>) -> Windows<'a> {
        if self.config.generated_term {
            generated
        } else {
            Windows {
                data: &[],
                count: 0,
            }
        }
    }

    /// One DPAIL update on a batch of expert and generated windows (normalised). With no
    /// generated windows, or `generated_term` off, only the expert term is used.
    pub fn dpail_step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        self.dpail_step_coded(expert, generated, EpisodeCodes::default())
    }

    /// [`Trainer::dpail_step`] with what an episode-level posterior reads (a
    /// latent-conditioned model's codes: [`LatentPosterior::Episode`]). With the expert
    /// windows' demonstrations given, the mutual-information term is over those (the
    /// generated windows, whose codes are known, do not train the posterior); without, over
    /// every window of the batch.
    pub fn dpail_step_coded(
        &mut self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        episodes: EpisodeCodes<'_>,
    ) -> StepStats {
        let generated = self.counted(generated);
        // Codes of generated windows the objective does not count are not read.
        let episodes = EpisodeCodes {
            generated: episodes.generated.filter(|_| generated.count > 0),
            ..episodes
        };
        let mut rng = self.rng.clone();
        let draw = self.draw(&expert, &generated, episodes, &mut rng);
        self.rng = rng;
        let (mut grads, mut stats) = self.surrogate(&draw);
        let mi = self.batch_mutual_information(&draw.x0, (draw.be, draw.bg), episodes);
        if let Some((g, latent)) = mi {
            self.add_grads(&mut grads, g);
            stats.latent = latent;
        }
        let grad_norm = self.apply(grads);
        self.steps_done += 1;
        self.follow_average();
        if draw.bg > 0 {
            // The arguments' quantiles are the gaps' scaled by κ_G.
            self.median_gaps
                .push(stats.terms.arg_generated[1] / self.kappa_generated);
        }
        StepStats { grad_norm, ..stats }
    }

    /// The surrogate on a batch without updating anything, with the noise of `seed` (so two
    /// evaluations of different weights see the same noise). The generated windows count as
    /// configured (`generated_term`); the gradient norms stay 0.
    pub fn evaluate(&self, expert: Windows<'_>, generated: Windows<'_>, seed: u64) -> StepStats {
        let generated = self.counted(generated);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let draw = self.draw(&expert, &generated, EpisodeCodes::default(), &mut rng);
        let (_, share) = self.surrogate_share(&self.theta, &draw, 0..draw.be + draw.bg);
        Share::sum(&[share], self.kappa_generated)
    }

    /// θ's and θ_old's error on every window of a batch, with the noise of `seed` (as
    /// [`Trainer::evaluate`] draws it), whatever the objective's settings.
    pub fn window_errors(
        &self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        seed: u64,
    ) -> WindowErrors {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let draw = self.draw(&expert, &generated, EpisodeCodes::default(), &mut rng);
        let (e_theta, e_old) = self.share_errors(&self.theta, &draw, 0..draw.be + draw.bg);
        let (theta, old) = (values(e_theta.inner()), values(e_old));
        WindowErrors {
            expert_theta: theta[..draw.be].to_vec(),
            expert_old: old[..draw.be].to_vec(),
            generated_theta: theta[draw.be..].to_vec(),
            generated_old: old[draw.be..].to_vec(),
        }
    }

    /// One Diffusion-BC step (Eq. 3, mean squared noise error on expert windows), the first
    /// transition's action entries weighted by `action_weight` (Diffuser's; 1: Eq. 3 as
    /// written). Returns (loss, gradient norm).
    pub fn bc_step(&mut self, expert: Windows<'_>, action_weight: f32) -> (f64, f64) {
        self.bc_step_coded(expert, action_weight, None)
    }

    /// [`Trainer::bc_step`] with each expert window's demonstration
    /// ([`EpisodeCodes::expert_episodes`]) for a latent-conditioned model's episode
    /// posterior: codes drawn from it and the mutual-information term over the
    /// demonstrations.
    pub fn bc_step_coded(
        &mut self,
        expert: Windows<'_>,
        action_weight: f32,
        expert_episodes: Option<&[f32]>,
    ) -> (f64, f64) {
        let (h, d) = (self.model.horizon, self.model.transition_dim());
        let w = h * d;
        let b = expert.count;
        let n = self.schedule.len();
        let mut rng = self.rng.clone();
        let steps: Vec<usize> = (0..b).map(|_| rng.random_range(0..n)).collect();
        let (xt, eps) = self.noised(expert.data, b, &steps, &mut rng);
        let episodes = EpisodeCodes {
            expert_episodes,
            generated: None,
        };
        let codes = self.batch_codes(expert.data, (b, 0), episodes, &mut rng);
        self.rng = rng;
        let ad = self.device.clone().autodiff();
        let k = self.model.latent_codes;
        let (mut grads, shares) = self.sharded_grads(b, |theta, rows| {
            let n = rows.len();
            let t: Vec<f32> = steps[rows.clone()].iter().map(|&s| s as f32).collect();
            let slice = |v: &[f32]| v[rows.start * w..rows.end * w].to_vec();
            // Eq. 3 in the network's own terms: the noise error, or the x0 error when it
            // predicts the sample (Diffuser's loss for its locomotion configs).
            let target = match self.model.prediction {
                Prediction::Epsilon => slice(&eps),
                Prediction::Sample => slice(expert.data),
            };
            let pred = theta.forward_coded(
                Tensor::<3>::from_data(TensorData::new(slice(&xt), [n, h, d]), &ad),
                Tensor::<1>::from_data(TensorData::new(t, [n]), &ad),
                codes
                    .as_ref()
                    .map(|c| dpail_model::unet::one_hot(&c[rows.clone()], k, &ad)),
            );
            let mask = self
                .entry_weights(n, action_weight)
                .map(|m| m.to_device(&ad));
            let loss = window_error(
                Tensor::<3>::from_data(TensorData::new(target, [n, h, d]), &ad),
                pred,
                mask,
            )
            .sum()
                / (b * h) as f64;
            let value = scalar(loss.clone().inner());
            (loss, value)
        });
        if let Some((g, latent)) = self.batch_mutual_information(expert.data, (b, 0), episodes) {
            self.add_grads(&mut grads, g);
            self.last_latent = latent;
        }
        let g = self.apply(grads);
        self.steps_done += 1;
        (shares.iter().sum(), g)
    }

    /// The posterior's figures of the last Diffusion-BC step (zeros for an unconditioned
    /// model).
    pub fn last_latent(&self) -> &LatentStats {
        &self.last_latent
    }

    /// Global-norm clip, Adam step. Returns the norm before clipping.
    fn apply(&mut self, mut grads: GradientsParams) -> f64 {
        let total = self.grad_norm(&grads);
        let clip = self.config.grad_clip;
        if clip > 0.0 && total > clip {
            let mut scale = ScaleGrads {
                grads: &mut grads,
                factor: clip / (total + 1e-6),
            };
            self.theta.visit(&mut scale);
        }
        let theta = std::mem::replace(&mut self.theta, self.snapshot.clone());
        self.theta = self.optim.step(self.config.lr, theta, grads);
        total
    }

    /// Everything a resumed run needs to continue exactly: θ, θ_old, Adam's moments and the
    /// noise stream's position.
    pub fn state(&self) -> TrainerState {
        TrainerState {
            theta: dpail_model::checkpoint::weights_to_bytes(&self.theta.valid()),
            snapshot: dpail_model::checkpoint::weights_to_bytes(&self.snapshot),
            optimizer: self
                .optim
                .into_bytes()
                .expect("optimiser state serialises")
                .to_vec(),
            rng_seed: self.rng.get_seed(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos(),
            steps_done: self.steps_done,
            kappa_generated: Some(self.kappa_generated),
            extra: self
                .average
                .iter()
                .map(|a| {
                    let bytes = dpail_model::checkpoint::weights_to_bytes(a);
                    (EVAL_EMA_EXTRA.to_string(), bytes)
                })
                .collect(),
        }
    }

    /// Restores what [`Trainer::state`] saved (the model shape must match); on an error
    /// nothing changes (every part is read before any is replaced).
    pub fn restore(&mut self, state: &TrainerState) -> Result<(), RestoreError> {
        use dpail_model::checkpoint::net_from_bytes;
        let theta =
            net_from_bytes(&self.model, &state.theta, &self.device).map_err(RestoreError::Theta)?;
        let snapshot = net_from_bytes(&self.model, &state.snapshot, &self.device)
            .map_err(RestoreError::Snapshot)?
            .valid();
        let average = match state.extra_named(EVAL_EMA_EXTRA) {
            Some(bytes) => Some(
                net_from_bytes(&self.model, bytes, &self.device)
                    .map_err(RestoreError::Average)?
                    .valid(),
            ),
            None => None,
        };
        let optim = crate::bc::adam_from_bytes(&state.optimizer).map_err(|e| match e {
            crate::bc::AdamBytesError::Record(e) => RestoreError::Optimizer(e),
            crate::bc::AdamBytesError::Unreadable => RestoreError::OptimizerUnreadable,
        })?;
        self.snapshot = snapshot;
        self.average = average;
        self.theta = theta.to_device(&self.device.clone().autodiff()).train();
        self.optim = optim;
        let mut rng = ChaCha8Rng::from_seed(state.rng_seed);
        rng.set_stream(state.rng_stream);
        rng.set_word_pos(state.rng_word_pos);
        self.rng = rng;
        self.steps_done = state.steps_done;
        if let Some(k) = state.kappa_generated {
            self.kappa_generated = k;
        }
        self.median_gaps.clear();
        Ok(())
    }

    /// Ends an iteration: θ_old follows θ as configured, and an adaptive κ_G moves.
    pub fn update_snapshot(&mut self) {
        match self.config.snapshot_update {
            SnapshotUpdate::Copy => self.snapshot = self.theta.valid(),
            SnapshotUpdate::Average { keep } => self.average_into_snapshot(keep),
        }
        self.adapt_generated_kappa();
    }

    /// θ_old ← keep·θ_old + (1 − keep)·θ. Diffusion-BC uses the snapshot slot for its
    /// exponential moving average (Diffuser's EMA), which no DPAIL term reads during BC.
    pub fn average_into_snapshot(&mut self, keep: f64) {
        self.snapshot = averaged(self.snapshot.clone(), &self.theta.valid(), keep);
    }

    /// The moving average of θ (`eval_ema`) follows one update; the first update starts it at θ.
    fn follow_average(&mut self) {
        let keep = self.config.eval_ema;
        if keep <= 0.0 {
            return;
        }
        let theta = self.theta.valid();
        self.average = Some(match self.average.take() {
            None => theta,
            Some(average) => averaged(average, &theta, keep),
        });
    }

    /// The policy a run saves and evaluates: the moving average of θ where `eval_ema` keeps one
    /// (once DPAIL has updated θ), else θ_old.
    pub fn evaluated(&self) -> &TemporalUnet {
        self.average.as_ref().unwrap_or(&self.snapshot)
    }

    /// θ ← θ_old, keeping Adam's moments: a BC warm start hands its EMA weights to DPAIL.
    pub fn theta_from_snapshot(&mut self) {
        self.theta = self
            .snapshot
            .clone()
            .to_device(&self.device.clone().autodiff())
            .train();
    }
}

/// A latent-conditioned `net`'s posterior, rows × K, over `rows` groups of `pool` clean windows
/// (normalised, rows·pool × H × D, the shape of `model`): each group's logits averaged over its
/// windows; empty for no rows.
fn pooled_posterior(
    net: &TemporalUnet,
    windows: &[f32],
    rows: usize,
    pool: usize,
    model: &ModelConfig,
    device: &Device,
) -> Vec<f32> {
    if rows == 0 {
        return Vec::new();
    }
    let (h, d) = (model.horizon, model.transition_dim());
    assert_eq!(windows.len(), rows * pool * h * d, "rows × pool × H × D");
    let x = Tensor::<3>::from_data(
        TensorData::new(windows.to_vec(), [rows * pool, h, d]),
        device,
    );
    let logits = net
        .posterior_logits(x)
        .expect("a latent-conditioned net has a posterior");
    burn::tensor::activation::softmax(pooled_logits(logits, rows, pool), 1)
        .into_data()
        .try_to_vec()
        .expect("f32 data")
}

/// The `j`-th of `m` window offsets spread evenly over a demonstration's `count` windows, from
/// its first to its last (rounded to the nearest; `m` = 1: the last): the windows the episode
/// posterior reads.
pub fn spread_offset(j: usize, m: usize, count: usize) -> usize {
    if m <= 1 {
        return count - 1;
    }
    (j * (count - 1) + (m - 1) / 2) / (m - 1)
}

/// The code the episode posterior of a latent-conditioned `policy` finds most likely for each
/// demonstration (raw observations T × obs and actions T × act), its logits pooled over
/// `per_episode` windows spread as the learner spreads them ([`spread_offset`]); None for a
/// demonstration shorter than H, and for every one of an unconditioned policy.
pub fn demonstration_codes(
    policy: &DiffusionPolicy,
    demos: &[(&[f32], &[f32])],
    per_episode: usize,
    device: &Device,
) -> Vec<Option<usize>> {
    let cfg = &policy.config;
    let (h, o, a) = (cfg.horizon, cfg.obs_dim, cfg.act_dim);
    let (d, m, k) = (o + a, per_episode.max(1), cfg.latent_codes);
    let mut codes = vec![None; demos.len()];
    if k == 0 {
        return codes;
    }
    let (mut windows, mut which) = (Vec::new(), Vec::new());
    for (i, (obs, act)) in demos.iter().enumerate() {
        let t = obs.len() / o;
        if t < h {
            continue;
        }
        let mut rows = Vec::with_capacity(t * d);
        for s in 0..t {
            rows.extend_from_slice(&obs[s * o..(s + 1) * o]);
            rows.extend_from_slice(&act[s * a..(s + 1) * a]);
        }
        policy.normalizer.normalize(&mut rows, d);
        for j in 0..m {
            let start = spread_offset(j, m, t - h + 1);
            windows.extend_from_slice(&rows[start * d..(start + h) * d]);
        }
        which.push(i);
    }
    // In chunks, so a large dataset's windows are not one tensor.
    for (chunk, idx) in windows.chunks(256 * m * h * d).zip(which.chunks(256)) {
        let probs = pooled_posterior(&policy.net, chunk, idx.len(), m, cfg, device);
        for (p, &i) in probs.chunks_exact(k).zip(idx) {
            codes[i] = p
                .iter()
                .enumerate()
                .max_by(|x, y| x.1.total_cmp(y.1))
                .map(|(z, _)| z);
        }
    }
    codes
}

/// One code per row of `probs` (rows × `k`), each drawn with one uniform from `rng`.
fn drawn_codes(probs: &[f32], k: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    probs
        .chunks_exact(k)
        .map(|p| {
            let u: f32 = rng.random();
            let mut acc = 0.0;
            p.iter()
                .position(|&q| {
                    acc += q;
                    u < acc
                })
                .unwrap_or(k - 1)
        })
        .collect()
}

/// Posterior logits of `rows` groups of `pool` windows ((rows·pool, K), group by group)
/// averaged within each group, (rows, K): the group's posterior is the product of its
/// windows', renormalised.
fn pooled_logits(logits: Tensor<2>, rows: usize, pool: usize) -> Tensor<2> {
    if pool == 1 {
        return logits;
    }
    let k = logits.dims()[1];
    logits
        .reshape([rows, pool, k])
        .mean_dim(1)
        .reshape([rows, k])
}

/// MI(τ⁰, z) = H(p̄) − mean H(p) of a batch's posterior logits (B, K), and H(p̄), each (1,).
pub fn mutual_information(logits: Tensor<2>) -> (Tensor<1>, Tensor<1>) {
    let [b, k] = logits.dims();
    let logp = burn::tensor::activation::log_softmax(logits, 1);
    let p = logp.clone().exp();
    let conditional = -(p.clone() * logp).sum() / b as f64;
    let mean = p.sum_dim(0).reshape([k]) / b as f64;
    // Clamped inside the log only: p̄ = 0 contributes 0 · log 0 = 0.
    let code_entropy = -(mean.clone() * mean.clamp_min(1e-12).log()).sum();
    (code_entropy.clone() - conditional, code_entropy)
}

pub(crate) fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")[0] as f64
}

/// The random part of one surrogate evaluation (see [`Trainer::draw`]).
struct Draw {
    be: usize,
    bg: usize,
    /// The clean windows, expert then generated.
    x0: Vec<f32>,
    steps: Vec<usize>,
    xt: Vec<f32>,
    eps: Vec<f32>,
    /// θ_old's own (x_t, ε) when the noise is not shared.
    old: Option<(Vec<f32>, Vec<f32>)>,
    /// A latent-conditioned model's code for each window, drawn from q_φ(z | τ⁰).
    codes: Option<Vec<usize>>,
}

/// One share's statistics (sums divided by the whole batch's counts) and its windows'
/// sigmoid arguments.
#[derive(Default)]
struct Share {
    stats: StepStats,
    args_expert: Vec<f64>,
    args_generated: Vec<f64>,
}

impl Share {
    /// The batch's statistics from its shares, computed with κ_G = `kappa_generated` (the
    /// gradient norms left at 0).
    fn sum(shares: &[Share], kappa_generated: f64) -> StepStats {
        let mut s = StepStats::default();
        let (mut expert, mut generated) = (Vec::new(), Vec::new());
        for sh in shares {
            s.loss += sh.stats.loss;
            s.l_expert += sh.stats.l_expert;
            s.l_generated += sh.stats.l_generated;
            s.gap_expert += sh.stats.gap_expert;
            s.gap_generated += sh.stats.gap_generated;
            expert.extend_from_slice(&sh.args_expert);
            generated.extend_from_slice(&sh.args_generated);
        }
        s.terms = TermDiagnostics::of_args(&expert, &generated);
        s.terms.kappa_generated = kappa_generated;
        s
    }
}

/// Row ranges for a batch of `be` expert then `bg` generated windows over `threads`: expert
/// ranges, then generated ones, never one that holds both (each kind gets at least one range,
/// the threads shared in proportion to the counts).
fn term_ranges(be: usize, bg: usize, threads: usize) -> Vec<std::ops::Range<usize>> {
    use dpail_model::backend::split_range;
    let b = be + bg;
    if be == 0 || bg == 0 {
        return split_range(0..b, threads);
    }
    let t = threads.max(2);
    let te = ((t * be + b / 2) / b).clamp(1, t - 1);
    let mut ranges = split_range(0..be, te);
    ranges.extend(split_range(be..b, t - te));
    ranges
}

pub(crate) fn values(t: Tensor<1>) -> Vec<f64> {
    t.into_data()
        .try_to_vec::<f32>()
        .expect("f32 tensor")
        .into_iter()
        .map(f64::from)
        .collect()
}

/// Adds another share's gradients into `into`, parameter by parameter.
struct AddGrads<'a> {
    into: &'a mut GradientsParams,
    from: GradientsParams,
}

impl ModuleVisitor for AddGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.from.remove::<D>(param.id) {
            let sum = match self.into.remove::<D>(param.id) {
                Some(acc) => acc + g,
                None => g,
            };
            self.into.register(param.id, sum);
        }
    }
}

pub(crate) struct GradNorm<'a> {
    pub(crate) grads: &'a GradientsParams,
    pub(crate) sum: f64,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s = g
                .square()
                .sum()
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32")[0];
            self.sum += s as f64;
        }
    }
}

pub(crate) struct ScaleGrads<'a> {
    pub(crate) grads: &'a mut GradientsParams,
    pub(crate) factor: f64,
}

impl ModuleVisitor for ScaleGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g * self.factor);
        }
    }
}

struct Collect {
    values: Vec<Tensor<1>>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param.val();
        let n = v.shape().num_elements();
        self.values.push(v.reshape([n]));
    }
}

/// keep·`old` + (1 − keep)·`theta`, parameter by parameter.
fn averaged(old: TemporalUnet, theta: &TemporalUnet, keep: f64) -> TemporalUnet {
    let mut collect = Collect { values: Vec::new() };
    theta.visit(&mut collect);
    let mut avg = Average {
        values: collect.values.into_iter(),
        keep,
    };
    old.map(&mut avg)
}

struct Average<I> {
    values: I,
    keep: f64,
}

impl<I: Iterator<Item = Tensor<1>>> ModuleMapper for Average<I> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let theta = self
            .values
            .next()
            .expect("θ and θ_old have the same parameters");
        let keep = self.keep;
        param.map(|old| {
            let shape = old.shape();
            old * keep + theta.reshape(shape) * (1.0 - keep)
        })
    }
}

/// Why a [`TrainerState`] could not be restored: which part, and burn's reason.
#[derive(Debug, thiserror::Error)]
pub enum RestoreError {
    #[error("trainer state, θ: {0}")]
    Theta(#[source] dpail_model::WeightsError),
    #[error("trainer state, θ_old: {0}")]
    Snapshot(#[source] dpail_model::WeightsError),
    #[error("trainer state, the moving average of θ: {0}")]
    Average(#[source] dpail_model::WeightsError),
    #[error("trainer state, optimiser: {0}")]
    Optimizer(#[source] burn::store::RecordError),
    #[error("trainer state, optimiser: a record burn's reader could not take (it panicked)")]
    OptimizerUnreadable,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        let v: Vec<f64> = (1..=11).rev().map(f64::from).collect();
        assert_eq!(quantiles(&v), [2.0, 6.0, 10.0]);
        assert_eq!(quantiles(&[0.0, 1.0]), [0.1, 0.5, 0.9]);
        assert_eq!(quantiles(&[]), [0.0; 3]);
        assert_eq!(saturated(&[9.0, 10.0, 10.5, 30.0]), 0.5);
    }

    #[test]
    fn term_ranges_never_mix_expert_and_generated_rows() {
        assert_eq!(term_ranges(4, 3, 1), vec![0..4, 4..7]);
        assert_eq!(term_ranges(4, 3, 2), vec![0..4, 4..7]);
        assert_eq!(
            term_ranges(100, 100, 4),
            vec![0..50, 50..100, 100..150, 150..200]
        );
        assert_eq!(term_ranges(1, 9, 4), vec![0..1, 1..4, 4..7, 7..10]);
        assert_eq!(term_ranges(7, 0, 2), vec![0..3, 3..7]);
        assert_eq!(term_ranges(0, 5, 1), vec![0..5]);
    }
}
