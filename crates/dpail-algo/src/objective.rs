//! The DPAIL surrogate (paper Eq. 9 on expert windows, Eq. 10 on generated ones), the
//! Diffusion-BC loss (Eq. 3), and the trainer that owns θ, θ_old (the snapshot) and Adam.
//!
//! Per window, the error is the squared noise error averaged over a transition's dimensions
//! and summed over the horizon: e(τ) = Σ_h mean_d (ε − ε_θ(τ^i, i))². The surrogate, maximised:
//!
//!   L = mean_E log σ(κ·(e_old − e_θ)) + mean_G log σ(κ·(e_θ − ê_old)),
//!
//! with κ = N·C_i held constant (the authors' coef·N = 100) and ê_old the snapshot's error on
//! generated windows as configured ([`GeneratedOldError`]).

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::log_sigmoid;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use dpail_model::policy::normal_vec;
use dpail_model::{DiffusionPolicy, ModelConfig, Schedule, TemporalUnet};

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
    pub generated_old_error: GeneratedOldError,
    pub snapshot_update: SnapshotUpdate,
    /// One ε for θ and θ_old (the paper's Eq. 9/10) or one each (the authors' code).
    pub shared_noise: bool,
    /// Leave the conditioned first state out of the error (it is given, not denoised); the
    /// authors' code keeps it in.
    pub mask_condition: bool,
    /// Global gradient-norm clip (authors: 0.5); 0 turns it off.
    pub grad_clip: f64,
    pub lr: f64,
    pub seed: u64,
    /// Threads one update step's batch is split over, each computing the loss and gradients
    /// of its share on its own core (the small tensors of a Maze2d update stay below the CPU
    /// backend's own threading threshold). The sums equal the single graph's up to float
    /// rounding, so a run reproduces bit for bit only with the same value; 1: one graph.
    pub threads: usize,
}

impl Default for DpailConfig {
    fn default() -> Self {
        Self {
            kappa: 100.0,
            generated_old_error: GeneratedOldError::Clip { max: 0.2 },
            snapshot_update: SnapshotUpdate::Copy,
            shared_noise: true,
            mask_condition: true,
            grad_clip: 0.5,
            lr: 2e-4,
            seed: 0,
            threads: 2,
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
}

/// A batch of windows, normalised, row-major B × H × D.
pub struct Windows<'a> {
    pub data: &'a [f32],
    pub count: usize,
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
}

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

    fn condition_mask(&self, b: usize) -> Option<Tensor<3>> {
        let (h, d, o) = (
            self.model.horizon,
            self.model.transition_dim(),
            self.model.obs_dim,
        );
        self.config.mask_condition.then(|| {
            let mut m = vec![1f32; h * d];
            m[..o].iter_mut().for_each(|v| *v = 0.0);
            Tensor::<3>::from_data(TensorData::new(m, [1, h, d]), &self.device).repeat_dim(0, b)
        })
    }

    /// Draws the diffusion steps and noise for a batch of expert then generated windows:
    /// everything random about one surrogate evaluation, drawn before any shard runs so the
    /// stream does not depend on `threads`.
    fn draw(&self, expert: &Windows<'_>, generated: &Windows<'_>, rng: &mut ChaCha8Rng) -> Draw {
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
        Draw {
            be,
            bg,
            steps,
            xt,
            eps,
            old,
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
    ) -> (Tensor<1>, StepStats) {
        let (h, d) = (self.model.horizon, self.model.transition_dim());
        let w = h * d;
        let (be, bg) = (draw.be, draw.bg);
        let b = rows.len();
        let ne = rows.end.min(be).saturating_sub(rows.start);
        let ng = b - ne;
        let ad = self.device.clone().autodiff();
        let plain = &self.device;
        let shape = [b, h, d];
        let part = |v: &[f32]| v[rows.start * w..rows.end * w].to_vec();
        let tens =
            |v: Vec<f32>, dev: &Device| Tensor::<3>::from_data(TensorData::new(v, shape), dev);
        let t_f: Vec<f32> = draw.steps[rows.clone()].iter().map(|&s| s as f32).collect();
        let t_ad = Tensor::<1>::from_data(TensorData::new(t_f.clone(), [b]), &ad);
        let t_plain = Tensor::<1>::from_data(TensorData::new(t_f, [b]), plain);
        let mask = self.condition_mask(b);
        let (xt_old, eps_old) = match &draw.old {
            Some((x, e)) => (part(x), part(e)),
            None => (part(&draw.xt), part(&draw.eps)),
        };
        let e_theta = window_error(
            tens(part(&draw.eps), &ad),
            theta.forward(tens(part(&draw.xt), &ad), t_ad),
            mask.clone().map(|m| m.to_device(&ad)),
        );
        let e_old = window_error(
            tens(eps_old, plain),
            self.snapshot.forward(tens(xt_old, plain), t_plain),
            mask,
        );
        let kappa = self.config.kappa;
        let mut stats = StepStats::default();
        let mut objective: Option<Tensor<1>> = None;
        if ne > 0 {
            let gap =
                e_old.clone().narrow(0, 0, ne).to_device(&ad) - e_theta.clone().narrow(0, 0, ne);
            let l = log_sigmoid(gap.clone() * kappa).sum() / be as f64;
            stats.l_expert = scalar(l.clone().inner());
            stats.gap_expert = scalar(gap.inner().sum()) / be as f64;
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
            let l = log_sigmoid(gap.clone() * kappa).sum() / bg as f64;
            stats.l_generated = scalar(l.clone().inner());
            stats.gap_generated = scalar(gap.inner().sum()) / bg as f64;
            objective = Some(match objective {
                Some(o) => o + l,
                None => l,
            });
        }
        let loss = -objective.expect("a share holds at least one window");
        stats.loss = scalar(loss.clone().inner());
        (loss, stats)
    }

    /// The loss and gradients of a batch of `rows` windows, split into `config.threads`
    /// shares that run on their own threads (each on a fresh autodiff copy of θ, so no graph
    /// is shared); `share(θ, rows)` builds one share's loss, scaled so the shares add up.
    /// Returns the summed gradients and the shares' statistics in order.
    fn sharded_grads<S: Send>(
        &self,
        rows: usize,
        share: impl Fn(&TemporalUnet, std::ops::Range<usize>) -> (Tensor<1>, S) + Sync,
    ) -> (GradientsParams, Vec<S>) {
        let fresh_copies = self.config.threads.min(rows) > 1;
        let mut results = dpail_model::backend::run_shares(rows, self.config.threads, |r| {
            let theta = if fresh_copies {
                self.theta
                    .valid()
                    .to_device(&self.device.clone().autodiff())
                    .train()
            } else {
                self.theta.clone()
            };
            let (loss, stats) = share(&theta, r);
            (GradientsParams::from_grads(loss.backward(), &theta), stats)
        });
        let (mut grads, first) = results.remove(0);
        let mut stats = vec![first];
        for (g, st) in results {
            let mut add = AddGrads {
                into: &mut grads,
                from: g,
            };
            self.theta.visit(&mut add);
            stats.push(st);
        }
        (grads, stats)
    }

    /// The whole surrogate on a drawn batch: loss graph gradients and summed statistics.
    fn surrogate(&self, draw: &Draw) -> (GradientsParams, StepStats) {
        let (grads, shares) = self.sharded_grads(draw.be + draw.bg, |theta, rows| {
            self.surrogate_share(theta, draw, rows)
        });
        (grads, sum_stats(&shares))
    }

    /// One DPAIL update on a batch of expert and generated windows (normalised). With no
    /// generated windows only the expert term is used.
    pub fn dpail_step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        let mut rng = self.rng.clone();
        let draw = self.draw(&expert, &generated, &mut rng);
        self.rng = rng;
        let (grads, stats) = self.surrogate(&draw);
        let grad_norm = self.apply(grads);
        self.steps_done += 1;
        StepStats { grad_norm, ..stats }
    }

    /// The surrogate on a batch without updating anything, with the noise of `seed` (so two
    /// evaluations of different weights see the same noise).
    pub fn evaluate(&self, expert: Windows<'_>, generated: Windows<'_>, seed: u64) -> StepStats {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let draw = self.draw(&expert, &generated, &mut rng);
        self.surrogate_share(&self.theta, &draw, 0..draw.be + draw.bg)
            .1
    }

    /// One Diffusion-BC step (Eq. 3, mean squared noise error on expert windows). Returns
    /// (loss, gradient norm).
    pub fn bc_step(&mut self, expert: Windows<'_>) -> (f64, f64) {
        let (h, d) = (self.model.horizon, self.model.transition_dim());
        let w = h * d;
        let b = expert.count;
        let n = self.schedule.len();
        let mut rng = self.rng.clone();
        let steps: Vec<usize> = (0..b).map(|_| rng.random_range(0..n)).collect();
        let (xt, eps) = self.noised(expert.data, b, &steps, &mut rng);
        self.rng = rng;
        let ad = self.device.clone().autodiff();
        let (grads, shares) = self.sharded_grads(b, |theta, rows| {
            let n = rows.len();
            let t: Vec<f32> = steps[rows.clone()].iter().map(|&s| s as f32).collect();
            let slice = |v: &[f32]| v[rows.start * w..rows.end * w].to_vec();
            let pred = theta.forward(
                Tensor::<3>::from_data(TensorData::new(slice(&xt), [n, h, d]), &ad),
                Tensor::<1>::from_data(TensorData::new(t, [n]), &ad),
            );
            let mask = self.condition_mask(n).map(|m| m.to_device(&ad));
            let loss = window_error(
                Tensor::<3>::from_data(TensorData::new(slice(&eps), [n, h, d]), &ad),
                pred,
                mask,
            )
            .sum()
                / (b * h) as f64;
            let value = scalar(loss.clone().inner());
            (loss, value)
        });
        let g = self.apply(grads);
        self.steps_done += 1;
        (shares.iter().sum(), g)
    }

    /// Global-norm clip, Adam step. Returns the norm before clipping.
    fn apply(&mut self, mut grads: GradientsParams) -> f64 {
        let mut norm = GradNorm {
            grads: &grads,
            sum: 0.0,
        };
        self.theta.visit(&mut norm);
        let total = norm.sum.sqrt();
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
        }
    }

    /// Restores what [`Trainer::state`] saved (the model shape must match).
    pub fn restore(&mut self, state: &TrainerState) -> Result<(), RestoreError> {
        use dpail_model::checkpoint::net_from_bytes;
        let theta =
            net_from_bytes(&self.model, &state.theta, &self.device).map_err(RestoreError::Theta)?;
        self.snapshot = net_from_bytes(&self.model, &state.snapshot, &self.device)
            .map_err(RestoreError::Snapshot)?
            .valid();
        self.theta = theta.to_device(&self.device.clone().autodiff()).train();
        let optim: burn::optim::ModuleOptimizer = AdamConfig::new().init();
        self.optim = optim
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(state.optimizer.clone()))
            .map_err(RestoreError::Optimizer)?;
        let mut rng = ChaCha8Rng::from_seed(state.rng_seed);
        rng.set_stream(state.rng_stream);
        rng.set_word_pos(state.rng_word_pos);
        self.rng = rng;
        self.steps_done = state.steps_done;
        Ok(())
    }

    /// Ends an iteration: θ_old follows θ as configured.
    pub fn update_snapshot(&mut self) {
        match self.config.snapshot_update {
            SnapshotUpdate::Copy => self.snapshot = self.theta.valid(),
            SnapshotUpdate::Average { keep } => self.average_into_snapshot(keep),
        }
    }

    /// θ_old ← keep·θ_old + (1 − keep)·θ. Diffusion-BC uses the snapshot slot for its
    /// exponential moving average (Diffuser's EMA), which no DPAIL term reads during BC.
    pub fn average_into_snapshot(&mut self, keep: f64) {
        let mut collect = Collect { values: Vec::new() };
        self.theta.valid().visit(&mut collect);
        let mut avg = Average {
            values: collect.values.into_iter(),
            keep,
        };
        self.snapshot = self.snapshot.clone().map(&mut avg);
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

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")[0] as f64
}

/// The random part of one surrogate evaluation (see [`Trainer::draw`]).
struct Draw {
    be: usize,
    bg: usize,
    steps: Vec<usize>,
    xt: Vec<f32>,
    eps: Vec<f32>,
    /// θ_old's own (x_t, ε) when the noise is not shared.
    old: Option<(Vec<f32>, Vec<f32>)>,
}

fn sum_stats(shares: &[StepStats]) -> StepStats {
    shares.iter().fold(StepStats::default(), |a, s| StepStats {
        loss: a.loss + s.loss,
        l_expert: a.l_expert + s.l_expert,
        l_generated: a.l_generated + s.l_generated,
        gap_expert: a.gap_expert + s.gap_expert,
        gap_generated: a.gap_generated + s.gap_generated,
        grad_norm: 0.0,
    })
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

struct GradNorm<'a> {
    grads: &'a GradientsParams,
    sum: f64,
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

struct ScaleGrads<'a> {
    grads: &'a mut GradientsParams,
    factor: f64,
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
    Theta(#[source] burn::store::RecordError),
    #[error("trainer state, θ_old: {0}")]
    Snapshot(#[source] burn::store::RecordError),
    #[error("trainer state, optimiser: {0}")]
    Optimizer(#[source] burn::store::RecordError),
}
