//! GAIL, Generative Adversarial Imitation Learning (Ho and Ermon 2016; the paper's section 3,
//! Eq. 5), with PPO (Schulman et al. 2017) as its RL step, as the paper runs it (appendix D,
//! Table 3): a discriminator D(s, a) = σ(f_ψ(s, a)) fitted by binary cross-entropy (expert
//! pairs 1, generated 0), its output turned into a reward, and the Gaussian MLP policy improved
//! on that reward by PPO's clipped surrogate with GAE(λ) advantages from a learned critic V_φ.
//!
//! On the learner's loop (the same actors, lockstep, checkpoints and status as DPAIL and ASAF):
//! each iteration the actors roll out θ_old, and every step of the iteration takes a batch of
//! expert and generated windows of `window` consecutive transitions;
//! - every `discriminator_every`-th step, one Adam step of the discriminator on their pairs;
//! - the rewards of the generated pairs under the discriminator: r = log D ("penalty", the
//!   paper's choice on the mazes) or r = −log(1 − D) ("survival", its choice on MuJoCo);
//! - GAE(γ, λ) along each window with V_φ, bootstrapped with V_φ at the window's last state
//!   (so the window's last transition only bootstraps), or, where the window's last transition
//!   ended its episode by termination (a fall), with nothing after it (so that transition
//!   counts too, and falling forfeits the survival reward's future); advantages normalised
//!   over the batch. An episode that fell before it filled a window comes as one padded
//!   window ([`WindowTag::pad`]): GAE runs along its transitions alone, and its padding rows
//!   take no part in the discriminator, the posterior, PPO or the critic;
//! - one Adam step of PPO's clipped surrogate for θ against θ_old (the policy that generated
//!   the windows, π_old = the published snapshot) and one of V_φ's squared error to the
//!   GAE returns.
//!
//! The steps of an iteration are PPO's epochs × minibatches (`learner.updates_per_iteration`,
//! `learner.batch_size` windows per step). What this leaves out: the advantages are computed
//! per window, not over whole rollouts (λγ over a 64-step window is 0.1 of the first step's
//! weight, so little is cut), and a window ending at the time limit bootstraps as one cut by
//! the window does (as PPO's time-limit handling does).
//!
//! **InfoGAIL** (Li, Song and Ermon 2017; the paper's appendix D) is this loop with a policy
//! conditioned on a categorical latent code c (`gaussian.latent_codes` = K, the paper's 8):
//! the actors draw c from the uniform prior per episode and append its one-hot vector to the
//! state, and each generated window carries its episode's code ([`WindowTag::code`]). A
//! posterior Q_ψ(c | s, a) (an MLP of two tanh layers, `posterior_hidden`, K logits) is fitted
//! by cross-entropy on the generated pairs at the discriminator's steps, and the policy is paid
//! r + λ·(log Q_ψ(c | s, a) + ln K) per step (`info_weight` = λ, the paper's "coef MI"): the
//! variational lower bound L_I(π, Q) = E log Q(c | τ) + H(c) of the mutual information between
//! the code and the behaviour, so that each code comes to mean one way of acting. The critic
//! reads the code too. The paper's discriminator and posterior share their two hidden layers;
//! here each has its own (the same shape), so the posterior's fit does not move D.
//!
//! The hyperparameters are in [`GailConfig`] (the `[gail]` section), the policy's shape in
//! `dpail_model::GaussianConfig` (`[gaussian]`; the paper: 64, 64).

use std::borrow::Cow;

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use burn::tensor::activation::log_softmax;

use dpail_model::GaussianPolicy;
use dpail_model::checkpoint::{module_from_bytes, module_to_bytes};
use dpail_model::gaussian::{GaussianMlp, coded_states};
use dpail_model::unet::one_hot;

use crate::bc::{BcConfig, BcRestoreError, BcState, BcTrainer, Pairs};
use crate::discriminator::{Discriminator, DiscriminatorKind, Fitted, FittedError, Mlp};
use crate::objective::{LatentStats, WindowTag, Windows, mutual_information, scalar, values};
use crate::{StepStats, TrainerState};

/// What the discriminator's output pays the policy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GailReward {
    /// r = log D(s, a) ≤ 0: a cost per step, so reaching the goal (the episode's end) sooner
    /// pays (the paper's appendix D, for the mazes).
    #[default]
    Penalty,
    /// r = −log(1 − D(s, a)) ≥ 0: a bonus per step survived (the paper's, for MuJoCo).
    Survival,
}

/// GAIL's hyperparameters (the paper's Tables 2 and 3 where they say).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GailConfig {
    /// Adam's learning rate for the policy (Table 2: 3e-4).
    pub policy_lr: f64,
    /// For the critic V_φ (the authors' code: 3e-4).
    pub critic_lr: f64,
    /// For the discriminator (Table 2: 3e-4).
    pub discriminator_lr: f64,
    /// Hidden width of the critic's two tanh layers (the authors' code: 64).
    pub critic_hidden: usize,
    /// Hidden width of the discriminator's two tanh layers (appendix D: 100).
    pub discriminator_hidden: usize,
    /// Discount γ (Table 3: 0.995 on the mazes, 0.99 on MuJoCo).
    pub gamma: f64,
    /// GAE's λ (Table 3: 0.97).
    pub lambda: f64,
    /// PPO's clipping range ε (Table 3: 0.2).
    pub clip: f64,
    /// What the discriminator pays ([`GailReward`]).
    pub reward: GailReward,
    /// Transitions per window: the span of each GAE (`actor.subtrajectory_len` must be at
    /// least this).
    pub window: usize,
    /// A discriminator step every this many policy steps (the authors' code: 10 discriminator
    /// epochs against 50 of PPO, so 5).
    pub discriminator_every: usize,
    /// Global gradient-norm clip of each network's step (0: none; the authors' PPO: 0.5).
    pub grad_clip: f64,
    /// InfoGAIL's λ, the weight of the mutual-information reward (Table 2's "coef MI": 0.3 on
    /// the mazes, 0.1 on Ant and AntGoal, 0.2 on HalfCheetah and Walker2d); read only when
    /// the policy has latent codes.
    pub info_weight: f64,
    /// Hidden width of InfoGAIL's posterior's two tanh layers (appendix D: 100).
    pub posterior_hidden: usize,
}

impl Default for GailConfig {
    fn default() -> Self {
        Self {
            policy_lr: 3e-4,
            critic_lr: 3e-4,
            discriminator_lr: 3e-4,
            critic_hidden: 64,
            discriminator_hidden: 100,
            gamma: 0.995,
            lambda: 0.97,
            clip: 0.2,
            reward: GailReward::Penalty,
            window: 64,
            discriminator_every: 5,
            grad_clip: 0.5,
            info_weight: 0.3,
            posterior_hidden: 100,
        }
    }
}

impl GailConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (name, lr) in [
            ("policy_lr", self.policy_lr),
            ("critic_lr", self.critic_lr),
            ("discriminator_lr", self.discriminator_lr),
        ] {
            crate::check_positive("gail", name, lr)?;
        }
        let widths = [
            self.critic_hidden,
            self.discriminator_hidden,
            self.posterior_hidden,
        ];
        if widths.iter().any(|&w| w == 0 || w > dpail_model::MAX_WIDTH) {
            return Err(format!(
                "[gail] critic_hidden, discriminator_hidden and posterior_hidden must be within 1..={}",
                dpail_model::MAX_WIDTH
            ));
        }
        if !(self.info_weight.is_finite() && self.info_weight >= 0.0) {
            return Err(format!(
                "[gail] info_weight {} must be 0 or positive",
                self.info_weight
            ));
        }
        for (name, v) in [("gamma", self.gamma), ("lambda", self.lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("[gail] {name} {v} must be within [0, 1]"));
            }
        }
        if !(self.clip.is_finite() && self.clip > 0.0 && self.clip < 1.0) {
            return Err(format!("[gail] clip {} must be within (0, 1)", self.clip));
        }
        if self.window < 2 {
            return Err(format!(
                "[gail] window {} must be at least 2 (its last transition only bootstraps)",
                self.window
            ));
        }
        if self.discriminator_every == 0 {
            return Err("[gail] discriminator_every must be positive".into());
        }
        crate::check_grad_clip("gail", self.grad_clip)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum GailRestoreError {
    /// θ or its Adam's moments.
    #[error(transparent)]
    Policy(#[from] BcRestoreError),
    #[error("GAIL state, θ_old: {0}")]
    Snapshot(#[source] dpail_model::WeightsError),
    #[error("GAIL state: no '{0}' in the checkpoint")]
    Missing(&'static str),
    #[error("GAIL state, {what}: {source}")]
    Network {
        what: &'static str,
        #[source]
        source: dpail_model::WeightsError,
    },
    #[error("GAIL state, {what}'s optimiser: {source}")]
    Optimizer {
        what: &'static str,
        #[source]
        source: burn::store::RecordError,
    },
    #[error("GAIL state, {0}'s optimiser: a record burn's reader could not take (it panicked)")]
    OptimizerUnreadable(&'static str),
}

/// Names of GAIL's own networks in a checkpoint's extra entries (InfoGAIL's posterior last).
const EXTRA: [&str; 6] = [
    "critic",
    "critic_optimizer",
    "discriminator",
    "discriminator_optimizer",
    "posterior",
    "posterior_optimizer",
];

/// θ (with Adam), θ_old (the generator of this iteration's windows), the critic, the
/// discriminator and, for a policy with latent codes (InfoGAIL), the code's posterior.
pub struct GailTrainer {
    pub config: GailConfig,
    theta: BcTrainer,
    snapshot: GaussianMlp,
    critic: Fitted<Mlp>,
    kind: DiscriminatorKind,
    discriminator: Discriminator,
    /// Q_ψ(c | s, a) when the policy has latent codes.
    posterior: Option<Fitted<Mlp>>,
    /// The discriminator's random stream (the diffusion discriminators' steps and noise):
    /// step k draws from stream k of this seed, so a restored trainer draws the same.
    seed: [u8; 32],
    steps: u64,
}

/// GAE(γ, λ) along one window: `rewards` and `values` per transition (T of each). Unless
/// `terminal`, the last transition's value only bootstraps: returns (advantages, returns), T − 1
/// of each; `terminal` (the last transition ended its episode by termination): the value after
/// it is 0, and all T transitions get theirs.
pub fn gae(
    rewards: &[f64],
    values: &[f64],
    terminal: bool,
    gamma: f64,
    lambda: f64,
) -> (Vec<f64>, Vec<f64>) {
    let t = rewards.len();
    assert_eq!(t, values.len());
    let n = if terminal { t } else { t.saturating_sub(1) };
    let (mut adv, mut ret) = (vec![0.0; n], vec![0.0; n]);
    let mut running = 0.0;
    for i in (0..n).rev() {
        let next = if i + 1 < t { values[i + 1] } else { 0.0 };
        let delta = rewards[i] + gamma * next - values[i];
        running = delta + gamma * lambda * running;
        adv[i] = running;
        ret[i] = running + values[i];
    }
    (adv, ret)
}

impl GailTrainer {
    /// θ = θ_old = the policy's weights, fresh critic and discriminator; `bc` configures the
    /// warm start's maximum-likelihood steps.
    pub fn new(policy: &GaussianPolicy, config: GailConfig, bc: BcConfig, device: &Device) -> Self {
        let kind = DiscriminatorKind::Mlp {
            hidden: config.discriminator_hidden,
        };
        Self::with_discriminator(policy, config, kind, 0, bc, device)
    }

    /// As [`GailTrainer::new`] with another discriminator (DRAIL's, DiffAIL's) whose random
    /// draws follow `seed`; `config.discriminator_hidden` is GAIL's MLP's alone. A policy with
    /// latent codes gets InfoGAIL's posterior.
    pub fn with_discriminator(
        policy: &GaussianPolicy,
        config: GailConfig,
        kind: DiscriminatorKind,
        seed: u64,
        bc: BcConfig,
        device: &Device,
    ) -> Self {
        let (o, a) = (policy.config.obs_dim, policy.config.act_dim);
        let k = policy.config.latent_codes;
        let ad = device.clone().autodiff();
        Self {
            critic: Fitted::new(Mlp::new(o + k, config.critic_hidden, &ad)),
            discriminator: Discriminator::new(&kind, o + a, device),
            posterior: (k > 0)
                .then(|| Fitted::new(Mlp::with_outputs(o + a, config.posterior_hidden, k, &ad))),
            kind,
            seed: ChaCha8Rng::seed_from_u64(seed).get_seed(),
            theta: BcTrainer::new(policy, bc, device),
            snapshot: policy.net.clone(),
            config,
            steps: 0,
        }
    }

    /// The method this trainer is, by its discriminator and whether the policy has latent
    /// codes: "gail", "infogail", "drail" or "diffail".
    pub fn method_name(&self) -> &'static str {
        match self.kind {
            DiscriminatorKind::Mlp { .. } if self.posterior.is_some() => "infogail",
            DiscriminatorKind::Mlp { .. } => "gail",
            DiscriminatorKind::Conditional(_) => "drail",
            DiscriminatorKind::Unconditional(_) => "diffail",
        }
    }

    /// This step's random stream.
    fn rng(&self) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.steps);
        rng
    }

    /// θ_old, the generator of the windows the next step calls generated.
    pub fn snapshot(&self) -> &GaussianMlp {
        &self.snapshot
    }

    /// θ without autodiff.
    pub fn policy_net(&self) -> GaussianMlp {
        self.theta.policy_net()
    }

    /// One maximum-likelihood step on expert pairs (a warm start; the paper's GAIL starts from
    /// a random policy). Returns (loss before the step, gradient norm).
    pub fn bc_step(&mut self, pairs: Pairs<'_>) -> (f64, f64) {
        self.theta.step(pairs)
    }

    /// Ends an iteration: θ_old ← θ.
    pub fn update_snapshot(&mut self) {
        self.snapshot = self.theta.policy_net();
    }

    /// One step as the module's documentation describes. Statistics: `loss` PPO's clipped
    /// surrogate (minimised), `l_expert` / `l_generated` the discriminator's mean log D on
    /// expert pairs and log(1 − D) on generated ones, `gap_expert` / `gap_generated` their mean
    /// logits, `grad_norm` the policy's.
    pub fn step(&mut self, expert: Windows<'_>, generated: Windows<'_>) -> StepStats {
        self.step_tagged(expert, generated, &[])
    }

    /// [`Self::step`] with what is known of each generated window (empty: no window ended by
    /// termination, every code 0): `tags[b].terminal`, window b's last transition ended its
    /// episode by termination; `tags[b].code`, its episode's latent code (InfoGAIL, which needs
    /// one tag per window).
    pub fn step_tagged(
        &mut self,
        expert: Windows<'_>,
        generated: Windows<'_>,
        tags: &[WindowTag],
    ) -> StepStats {
        let (o, a) = (self.theta.shape.obs_dim, self.theta.shape.act_dim);
        let k = self.theta.shape.latent_codes;
        let d = o + a;
        let inner = self.theta.device().clone();
        let ad = inner.clone().autodiff();
        let rows = |data: &[f32], device: &Device| {
            let n = data.len() / d;
            Tensor::<2>::from_data(TensorData::new(data.to_vec(), [n, d]), device)
        };
        let mut rng = self.rng();
        let mut stats = StepStats::default();
        if generated.count == 0 {
            return stats;
        }
        let n = generated.data.len() / d;
        let w = n / generated.count;
        assert_eq!(
            w * generated.count * d,
            generated.data.len(),
            "windows must be B × w × (obs + act)"
        );
        assert!(
            tags.is_empty() || tags.len() == generated.count,
            "one tag per generated window, or none"
        );
        // The generated rows that are transitions: all but padded windows' padding
        // (WindowTag::pad), which the discriminator, the posterior and the statistics leave out.
        let window_rows = |b: usize| tags.get(b).map_or(0..w, |t| t.rows(w));
        let real: Vec<usize> = (0..generated.count)
            .flat_map(|b| window_rows(b).map(move |i| b * w + i))
            .collect();
        let real_data: Cow<'_, [f32]> = if real.len() == n {
            Cow::Borrowed(generated.data)
        } else {
            Cow::Owned(
                real.iter()
                    .flat_map(|&i| &generated.data[i * d..(i + 1) * d])
                    .copied()
                    .collect(),
            )
        };
        // The discriminator: −(mean log D(expert) + mean log(1 − D(generated))).
        let fits = self
            .steps
            .is_multiple_of(self.config.discriminator_every as u64);
        if expert.count > 0 && fits {
            self.discriminator.fit(
                expert.data,
                &real_data,
                d,
                &inner,
                (self.config.discriminator_lr, self.config.grad_clip),
                &mut rng,
            );
        }
        let gen_rows = rows(generated.data, &inner);
        // Each generated row's code (none for a policy without codes).
        let codes: Vec<usize> = if k > 0 {
            assert_eq!(tags.len(), generated.count, "one tag per generated window");
            (0..n).map(|i| tags[i / w].code as usize).collect()
        } else {
            Vec::new()
        };
        // (The posterior exists exactly when the policy has codes; GAIL builds no rows for it.)
        let info = if k > 0 {
            let real_codes: Vec<usize> = real.iter().map(|&i| codes[i]).collect();
            self.posterior_step(rows(&real_data, &ad), &real_codes, fits)
        } else {
            None
        };
        let fg = self
            .discriminator
            .logits(generated.data, d, &inner, &mut rng, true);
        if expert.count > 0 {
            let fe = self
                .discriminator
                .logits(expert.data, d, &inner, &mut rng, false);
            stats.gap_expert = fe.iter().sum::<f64>() / fe.len() as f64;
            stats.l_expert = fe.iter().map(|&f| log_sigmoid_f64(f)).sum::<f64>() / fe.len() as f64;
        }
        let transitions = real.len() as f64;
        stats.gap_generated = real.iter().map(|&i| fg[i]).sum::<f64>() / transitions;
        stats.l_generated =
            real.iter().map(|&i| log_sigmoid_f64(-fg[i])).sum::<f64>() / transitions;
        let mut rewards: Vec<f64> = fg
            .iter()
            .map(|&f| match self.config.reward {
                GailReward::Penalty => log_sigmoid_f64(f),
                GailReward::Survival => -log_sigmoid_f64(-f),
            })
            .collect();
        if let Some((log_q, latent)) = info {
            // InfoGAIL: λ·(log Q(c | s, a) + H(c)), H(c) = ln K under the uniform prior.
            let ln_k = (k as f64).ln();
            for (&i, lq) in real.iter().zip(log_q) {
                rewards[i] += self.config.info_weight * (lq + ln_k);
            }
            stats.latent = latent;
        }
        // Values of every state (with its code), GAE along each window.
        let states = coded_states(gen_rows.clone().slice([0..n, 0..o]), &codes, k);
        let v = values(self.critic.net.valid().forward(states));
        let (mut adv, mut ret) = (Vec::new(), Vec::new());
        let mut keep = Vec::with_capacity(n);
        for b in 0..generated.count {
            let own = window_rows(b);
            let r = b * w + own.start..b * w + own.end;
            let ends = tags.get(b).is_some_and(|t| t.terminal);
            let (ab, rb) = gae(
                &rewards[r.clone()],
                &v[r.clone()],
                ends,
                self.config.gamma,
                self.config.lambda,
            );
            keep.extend((r.start..r.start + ab.len()).map(|i| i as i64));
            adv.extend(ab);
            ret.extend(rb);
        }
        let m = adv.len();
        let mean = adv.iter().sum::<f64>() / m as f64;
        let sd = (adv.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / m as f64).sqrt();
        let adv: Vec<f32> = adv
            .iter()
            .map(|x| ((x - mean) / (sd + 1e-8)) as f32)
            .collect();
        let ret: Vec<f32> = ret.iter().map(|&x| x as f32).collect();
        // The transitions that carry an advantage (every window's but its last).
        let kept_codes: Vec<usize> = if k > 0 {
            keep.iter().map(|&i| codes[i as usize]).collect()
        } else {
            Vec::new()
        };
        let index = Tensor::<1, Int>::from_data(TensorData::new(keep, [m]), &inner);
        let used = gen_rows.select(0, index);
        let (s_in, a_in) = (
            coded_states(used.clone().slice([0..m, 0..o]), &kept_codes, k),
            used.clone().slice([0..m, o..d]),
        );
        let old = self
            .snapshot
            .log_prob_clipped(s_in.clone(), a_in.clone())
            .into_data();
        let used = Tensor::<2>::from_data(used.into_data(), &ad);
        let (s, act) = (
            coded_states(used.clone().slice([0..m, 0..o]), &kept_codes, k),
            used.slice([0..m, o..d]),
        );
        let old = Tensor::<1>::from_data(old, &ad);
        let advantage = Tensor::<1>::from_data(TensorData::new(adv, [m]), &ad);
        let ratio = (self.theta.theta().log_prob_clipped(s.clone(), act) - old).exp();
        let eps = self.config.clip;
        let surrogate = (ratio.clone() * advantage.clone())
            .min_pair(ratio.clamp(1.0 - eps, 1.0 + eps) * advantage);
        let loss = surrogate.mean().neg();
        stats.loss = scalar(loss.clone().inner());
        let (_, norm) = self
            .theta
            .descend(loss, self.config.policy_lr, self.config.grad_clip);
        stats.grad_norm = norm;
        // The critic: mean (V(s) − GAE return)².
        let target = Tensor::<1>::from_data(TensorData::new(ret, [m]), &ad);
        let loss = (self.critic.net.forward(s) - target).square().mean();
        self.critic
            .descend(loss, self.config.critic_lr, self.config.grad_clip);
        self.steps += 1;
        stats
    }

    /// InfoGAIL's posterior on the generated rows `x` (n × (obs + act), on the autodiff
    /// device) and their `codes`: at a discriminator step (`fits`), one Adam step of
    /// −mean log Q_ψ(c | s, a); then each row's log Q_ψ(c | s, a) and the batch's
    /// [`LatentStats`] (the bound's estimate of the mutual information, ln K + mean log Q, and
    /// the entropy of the mean posterior). None without codes.
    fn posterior_step(
        &mut self,
        x: Tensor<2>,
        codes: &[usize],
        fits: bool,
    ) -> Option<(Vec<f64>, LatentStats)> {
        let k = self.theta.shape.latent_codes;
        let q = self.posterior.as_mut()?;
        let n = codes.len();
        let target = one_hot(codes, k, &x.device());
        if fits {
            let log_q = (log_softmax(q.net.forward_all(x.clone()), 1) * target.clone()).sum_dim(1);
            let loss = log_q.mean().neg().reshape([1]);
            q.descend(loss, self.config.discriminator_lr, self.config.grad_clip);
        }
        let logits = q.net.valid().forward_all(x.inner());
        let log_q = values(
            (log_softmax(logits.clone(), 1) * target.inner())
                .sum_dim(1)
                .reshape([n]),
        );
        let (_, code_entropy) = mutual_information(logits);
        let latent = LatentStats {
            mutual_information: (k as f64).ln() + log_q.iter().sum::<f64>() / n as f64,
            code_entropy: scalar(code_entropy),
        };
        Some((log_q, latent))
    }

    /// θ, θ_old and θ's Adam in the checkpoint's fields; the critic, the discriminator, their
    /// Adams and the step count (which picks the discriminator's steps) beside them.
    pub fn state(&self) -> TrainerState {
        let BcState {
            theta,
            optimizer,
            steps_done,
        } = self.theta.state();
        let (critic, critic_optimizer) = self.critic.bytes();
        let (discriminator, discriminator_optimizer) = self.discriminator.bytes();
        let posterior = self.posterior.as_ref().map(Fitted::bytes);
        TrainerState {
            theta,
            snapshot: module_to_bytes(&self.snapshot),
            optimizer,
            rng_seed: self.seed,
            rng_stream: 0,
            rng_word_pos: self.steps as u128,
            steps_done,
            kappa_generated: None,
            extra: EXTRA
                .iter()
                .map(|s| s.to_string())
                .zip(
                    [
                        critic,
                        critic_optimizer,
                        discriminator,
                        discriminator_optimizer,
                    ]
                    .into_iter()
                    .chain(posterior.into_iter().flat_map(|(n, o)| [n, o])),
                )
                .collect(),
        }
    }

    /// Restores what [`GailTrainer::state`] saved (the shapes must match); on an error nothing
    /// changes.
    pub fn restore(&mut self, state: &TrainerState) -> Result<(), GailRestoreError> {
        let get = |name: &'static str| {
            state
                .extra_named(name)
                .ok_or(GailRestoreError::Missing(name))
        };
        let device = self.theta.device().clone();
        let snapshot = module_from_bytes(
            GaussianMlp::new(&self.theta.shape, &device),
            &state.snapshot,
        )
        .map_err(GailRestoreError::Snapshot)?;
        // Every part is read into copies first, so a bad one changes nothing.
        let (o, a) = (self.theta.shape.obs_dim, self.theta.shape.act_dim);
        let ad = device.clone().autodiff();
        let named = |what: &'static str| {
            move |e: FittedError| match e {
                FittedError::Network(source) => GailRestoreError::Network { what, source },
                FittedError::Optimizer(source) => GailRestoreError::Optimizer { what, source },
                FittedError::OptimizerUnreadable => GailRestoreError::OptimizerUnreadable(what),
            }
        };
        let k = self.theta.shape.latent_codes;
        let critic = Fitted::restored(
            Mlp::new(o + k, self.config.critic_hidden, &device),
            (get(EXTRA[0])?, get(EXTRA[1])?),
            &ad,
        )
        .map_err(named("critic"))?;
        let disc =
            Discriminator::restored(&self.kind, (get(EXTRA[2])?, get(EXTRA[3])?), o + a, &device)
                .map_err(named("discriminator"))?;
        let posterior = match self.posterior {
            None => None,
            Some(_) => Some(
                Fitted::restored(
                    Mlp::with_outputs(o + a, self.config.posterior_hidden, k, &device),
                    (get(EXTRA[4])?, get(EXTRA[5])?),
                    &ad,
                )
                .map_err(named("posterior"))?,
            ),
        };
        self.theta.restore(&BcState {
            theta: state.theta.clone(),
            optimizer: state.optimizer.clone(),
            steps_done: state.steps_done,
        })?;
        self.snapshot = snapshot;
        self.critic = critic;
        self.discriminator = disc;
        self.posterior = posterior;
        self.seed = state.rng_seed;
        self.steps = state.rng_word_pos as u64;
        Ok(())
    }
}

/// log σ(x) in f64, stable for large |x|.
fn log_sigmoid_f64(x: f64) -> f64 {
    if x >= 0.0 {
        -(-x).exp().ln_1p()
    } else {
        x - x.exp().ln_1p()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dpail_model::gaussian::GaussianConfig;
    use dpail_model::{GaussianPolicy, Normalizer};

    #[test]
    fn gae_at_a_known_point() {
        // γ = 1, λ = 1: the advantage is the sum of the rewards to the window's end plus the
        // bootstrap, less the value.
        let (adv, ret) = gae(&[1.0, 2.0, 3.0], &[0.5, 1.0, 4.0], false, 1.0, 1.0);
        assert_eq!(ret, vec![1.0 + 2.0 + 4.0, 2.0 + 4.0]);
        assert_eq!(adv, vec![7.0 - 0.5, 6.0 - 1.0]);
        // λ = 0: one-step TD errors.
        let (adv, _) = gae(&[1.0, 2.0, 3.0], &[0.5, 1.0, 4.0], false, 0.9, 0.0);
        let want = [1.0 + 0.9 * 1.0 - 0.5, 2.0 + 0.9 * 4.0 - 1.0];
        assert!(adv.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12));
        // Ended by termination: nothing after the last transition, which gets its own.
        let (adv, ret) = gae(&[1.0, 2.0, 3.0], &[0.5, 1.0, 4.0], true, 1.0, 1.0);
        assert_eq!(ret, vec![6.0, 5.0, 3.0]);
        assert_eq!(adv, vec![6.0 - 0.5, 5.0 - 1.0, 3.0 - 4.0]);
    }

    fn setup() -> (GailTrainer, Vec<f32>, Vec<f32>) {
        setup_with(DiscriminatorKind::Mlp { hidden: 100 }, 7)
    }

    /// GAIL's loop with each discriminator: GAIL's MLP, DRAIL's and DiffAIL's diffusion models.
    fn kinds() -> [DiscriminatorKind; 3] {
        let c = crate::discriminator::DiffusionDiscriminatorConfig {
            hidden: 32,
            layers: 2,
            steps: 10,
            ..Default::default()
        };
        [
            DiscriminatorKind::Mlp { hidden: 100 },
            DiscriminatorKind::Conditional(c.clone()),
            DiscriminatorKind::Unconditional(c),
        ]
    }

    /// A trainer of a (2 → 1) policy with `latent_codes`, paying `info_weight`, fitting `kind`
    /// at every step.
    fn trainer(
        kind: DiscriminatorKind,
        seed: u64,
        latent_codes: usize,
        info_weight: f64,
    ) -> GailTrainer {
        let cfg = GaussianConfig {
            obs_dim: 2,
            act_dim: 1,
            hidden: 16,
            layers: 2,
            latent_codes,
            ..GaussianConfig::default()
        };
        let device = Device::flex();
        device.seed(5);
        let policy = GaussianPolicy::new(cfg, Normalizer::identity(3), &device);
        GailTrainer::with_discriminator(
            &policy,
            GailConfig {
                window: 8,
                discriminator_every: 1,
                // DRAIL's (its Ant config): the diffusion models need it in 150 steps.
                discriminator_lr: 1e-3,
                info_weight,
                ..GailConfig::default()
            },
            kind,
            seed,
            BcConfig::default(),
            &device,
        )
    }

    /// 16 windows of 8 transitions (s ∈ [−0.5, 0.5)², one action), window b acting `act(b)`.
    fn windows(act: &dyn Fn(usize) -> f32) -> Vec<f32> {
        (0..16 * 8)
            .flat_map(|i| {
                [
                    (i % 7) as f32 / 7.0 - 0.5,
                    (i % 5) as f32 / 5.0 - 0.5,
                    act(i / 8),
                ]
            })
            .collect()
    }

    fn setup_with(kind: DiscriminatorKind, seed: u64) -> (GailTrainer, Vec<f32>, Vec<f32>) {
        let t = trainer(kind, seed, 0, 0.0);
        // Expert windows act +0.5 everywhere; half of the generated windows do too, the other
        // half act −0.5.
        let mixed = |b: usize| if b.is_multiple_of(2) { 0.5 } else { -0.5 };
        (t, windows(&|_| 0.5), windows(&mixed))
    }

    fn w(data: &[f32]) -> Windows<'_> {
        Windows {
            data,
            count: data.len() / (8 * 3),
        }
    }

    #[test]
    fn steps_separate_the_data_and_move_the_policy_towards_the_expert() {
        for kind in kinds() {
            separates_and_moves(kind);
        }
    }

    fn separates_and_moves(kind: DiscriminatorKind) {
        let name = format!("{kind:?}");
        let (mut t, expert, generated) = setup_with(kind, 7);
        let first = t.step(w(&expert), w(&generated));
        let mut last = first.clone();
        for _ in 0..300 {
            last = t.step(w(&expert), w(&generated));
        }
        // The discriminator tells them apart: expert logits rise above generated ones.
        assert!(
            last.gap_expert - last.gap_generated > first.gap_expert - first.gap_generated + 0.1,
            "{name}: {first:?} → {last:?}"
        );
        // The generated windows that act as the expert does earn more (log D is higher), so
        // their actions get positive advantages and the policy's mean action rises from θ_old's
        // towards the expert's +0.5.
        let states: Vec<f32> = expert.chunks(3).flat_map(|r| [r[0], r[1]]).collect();
        let s = Tensor::<2>::from_data(
            TensorData::new(states.clone(), [states.len() / 2, 2]),
            &Device::flex(),
        );
        let (mean0, _) = t.snapshot().forward(s.clone());
        let (mean1, _) = t.policy_net().forward(s);
        let avg = |m: Tensor<2>| scalar(m.mean().reshape([1]));
        let (m0, m1) = (avg(mean0), avg(mean1));
        assert!(
            m1 > m0 + 0.1,
            "{name}: the policy's mean action {m0} → {m1}"
        );
    }

    /// Windows that fell early, padded (WindowTag::pad = 3 + b % 4): what fills their padding
    /// rows changes nothing, with any discriminator, while the same rows left unmasked do.
    #[test]
    fn a_padded_windows_padding_takes_no_part_in_a_step() {
        for kind in kinds() {
            let name = format!("{kind:?}");
            let (_, expert, generated) = setup_with(kind.clone(), 3);
            let tags: Vec<WindowTag> = (0..16)
                .map(|b| WindowTag {
                    terminal: true,
                    code: 0,
                    pad: 3 + b as u32 % 4,
                })
                .collect();
            let fill = |value: f32| {
                let mut g = generated.clone();
                for (b, tag) in tags.iter().enumerate() {
                    for i in 0..tag.pad as usize {
                        let r = (b * 8 + i) * 3;
                        g[r..r + 3].fill(value);
                    }
                }
                g
            };
            // Every run starts from one state (a trainer's initialisation draws from the
            // device's seed, which tests running beside this one also set).
            let start = trainer(kind.clone(), 3, 0, 0.0).state();
            let run = |g: &[f32], tags: &[WindowTag]| {
                let mut t = trainer(kind.clone(), 3, 0, 0.0);
                t.restore(&start).unwrap();
                t.config.reward = GailReward::Survival;
                let stats: Vec<String> = (0..3)
                    .map(|_| format!("{:?}", t.step_tagged(w(&expert), w(g), tags)))
                    .collect();
                // θ's outputs (its bytes carry fresh parameter ids).
                let states: Vec<f32> = expert.chunks(3).flat_map(|r| [r[0], r[1]]).collect();
                let s = Tensor::<2>::from_data(
                    TensorData::new(states.clone(), [states.len() / 2, 2]),
                    &Device::flex(),
                );
                let (mean, log_std) = t.policy_net().forward(s);
                (
                    stats,
                    values(mean.flatten(0, 1)),
                    values(log_std.flatten(0, 1)),
                )
            };
            let (a, b) = (fill(0.25), fill(-9.0));
            assert_eq!(run(&a, &tags), run(&b, &tags), "{name}");
            assert_ne!(
                run(&a, &[]),
                run(&b, &[]),
                "{name}: unmasked, the padding counts"
            );
        }
    }

    /// The policy's mean action on `states` after 150 steps on windows of which the +0.5 half
    /// is marked as ending in a fall when `falls`, the other half acting −0.5; expert windows
    /// are the same mixture, so the discriminator pays both halves alike and only the episode
    /// ends differ. Returns (θ_old's mean before, θ's after).
    fn mean_action_after_falls(falls: bool) -> (f64, f64) {
        let (mut t, _, generated) = setup();
        t.config.reward = GailReward::Survival;
        let ends: Vec<WindowTag> = (0..16)
            .map(|b| WindowTag {
                terminal: falls && b % 2 == 0,
                code: 0,
                pad: 0,
            })
            .collect();
        for _ in 0..150 {
            t.step_tagged(w(&generated), w(&generated), &ends);
        }
        let states: Vec<f32> = generated.chunks(3).flat_map(|r| [r[0], r[1]]).collect();
        let s = Tensor::<2>::from_data(
            TensorData::new(states.clone(), [states.len() / 2, 2]),
            &Device::flex(),
        );
        let avg = |m: Tensor<2>| scalar(m.mean().reshape([1]));
        let (m0, _) = t.snapshot().forward(s.clone());
        let (m1, _) = t.policy_net().forward(s);
        (avg(m0), avg(m1))
    }

    #[test]
    fn an_episode_that_ends_in_a_fall_loses_its_survival_reward() {
        // With the survival reward a fall forfeits the reward to come, so the action of the
        // windows that end in one loses ground: the mean action moves from +0.5 towards −0.5.
        let (m0, m1) = mean_action_after_falls(true);
        assert!(m1 < m0 - 0.05, "the mean action {m0} → {m1}");
        // Unmarked, the two halves earn alike and the mean moves less.
        let (n0, n1) = mean_action_after_falls(false);
        assert!(
            (n1 - n0).abs() < (m1 - m0).abs() / 2.0,
            "{n0} → {n1} vs {m0} → {m1}"
        );
    }

    /// InfoGAIL with K = 2 codes on generated windows where code 1 acts +0.5 three times in
    /// four and code 0 acts −0.5 three times in four (expert windows: half each, so D pays
    /// both actions alike): returns the trainer, the windows, their tags and the states.
    fn setup_info(seed: u64) -> (GailTrainer, Vec<f32>, Vec<f32>, Vec<WindowTag>) {
        let t = trainer(DiscriminatorKind::Mlp { hidden: 100 }, seed, 2, 1.0);
        let code = |b: usize| (b % 2) as u32;
        let own = |b: usize| if code(b) == 1 { 0.5 } else { -0.5 };
        let generated = windows(&|b| if (b / 2) % 4 == 0 { -own(b) } else { own(b) });
        let expert = windows(&|b| if b.is_multiple_of(2) { 0.5 } else { -0.5 });
        let tags = (0..16)
            .map(|b| WindowTag {
                terminal: false,
                code: code(b),
                pad: 0,
            })
            .collect();
        (t, expert, generated, tags)
    }

    /// The policy's mean action under code 1 less that under code 0, on `states`: θ_old's, θ's.
    fn code_split(t: &GailTrainer, states: &[f32]) -> (f64, f64) {
        let n = states.len() / 2;
        let device = Device::flex();
        let s = Tensor::<2>::from_data(TensorData::new(states.to_vec(), [n, 2]), &device);
        let mean = |net: &GaussianMlp, code: usize| {
            let (m, _) = net.forward(coded_states(s.clone(), &vec![code; n], 2));
            scalar(m.mean().reshape([1]))
        };
        let split = |net: &GaussianMlp| mean(net, 1) - mean(net, 0);
        (split(t.snapshot()), split(&t.policy_net()))
    }

    #[test]
    fn infogails_posterior_learns_the_codes_and_its_reward_parts_the_codes_actions() {
        let (mut t, expert, generated, tags) = setup_info(7);
        assert_eq!(t.method_name(), "infogail");
        let first = t.step_tagged(w(&expert), w(&generated), &tags);
        // A fresh posterior is near uniform: no information yet, the mean posterior's entropy
        // near ln 2.
        assert!(first.latent.mutual_information.abs() < 0.05, "{first:?}");
        assert!(
            (first.latent.code_entropy - 2f64.ln()).abs() < 0.05,
            "{first:?}"
        );
        let mut last = first.clone();
        for _ in 0..300 {
            last = t.step_tagged(w(&expert), w(&generated), &tags);
        }
        // Q(c | s, a) learns that +0.5 mostly means code 1: the bound rises towards its
        // ceiling here, ln 2 − H(0.75) = 0.13.
        assert!(
            last.latent.mutual_information > 0.07,
            "{first:?} → {last:?}"
        );
        // Paid log Q(c | s, a), each code's windows that act as its majority earn more, so the
        // policy's mean action under code 1 rises above that under code 0.
        let states: Vec<f32> = generated.chunks(3).flat_map(|r| [r[0], r[1]]).collect();
        let (before, after) = code_split(&t, &states);
        assert!(after > before + 0.1, "code 1 − code 0: {before} → {after}");
        // Without the information reward only D pays, and D pays each state's action that the
        // expert takes there more often than the generated windows do (here the codes'
        // minority), so the split falls instead: the information term is what parts the codes.
        let (mut u, _, _, _) = setup_info(7);
        u.config.info_weight = 0.0;
        for _ in 0..301 {
            u.step_tagged(w(&expert), w(&generated), &tags);
        }
        let (b0, a0) = code_split(&u, &states);
        assert_eq!(b0, before);
        assert!(
            after > a0 + 0.3,
            "λ = 0: {b0} → {a0}; λ = 1: {before} → {after}"
        );
    }

    #[test]
    fn a_restored_infogail_trainer_takes_the_same_next_step() {
        let (mut t, expert, generated, tags) = setup_info(7);
        for _ in 0..3 {
            t.step_tagged(w(&expert), w(&generated), &tags);
        }
        let state = t.state();
        assert_eq!(state.extra.len(), 6);
        let (mut u, _, _, _) = setup_info(8);
        u.restore(&state).unwrap();
        let a = t.step_tagged(w(&expert), w(&generated), &tags);
        let b = u.step_tagged(w(&expert), w(&generated), &tags);
        assert_eq!(a, b);
        // Without its posterior the state is refused and changes nothing.
        let (mut v, _, _, _) = setup_info(8);
        let before = v.state();
        let mut missing = state;
        missing.extra.truncate(4);
        assert!(matches!(
            v.restore(&missing),
            Err(GailRestoreError::Missing("posterior"))
        ));
        assert_eq!(v.state(), before);
    }

    #[test]
    fn a_restored_trainer_takes_the_same_next_step() {
        for kind in kinds() {
            // The copy starts from another seed: the discriminator's stream comes back too.
            let (mut t, expert, generated) = setup_with(kind.clone(), 7);
            for _ in 0..3 {
                t.step(w(&expert), w(&generated));
            }
            let (mut u, _, _) = setup_with(kind.clone(), 8);
            u.restore(&t.state()).unwrap();
            let a = t.step(w(&expert), w(&generated));
            let b = u.step(w(&expert), w(&generated));
            assert_eq!(a, b, "{kind:?}");
        }
        let (mut t, expert, generated) = setup();
        for _ in 0..3 {
            t.step(w(&expert), w(&generated));
        }
        let state = t.state();
        let (mut u, _, _) = setup();
        // A damaged part is refused and changes nothing.
        let mut bad = state.clone();
        bad.extra[2].1.truncate(10);
        let before = u.state();
        assert!(u.restore(&bad).is_err());
        assert_eq!(u.state(), before);
        let mut missing = state;
        missing.extra.clear();
        assert!(matches!(
            u.restore(&missing),
            Err(GailRestoreError::Missing("critic"))
        ));
    }
}
