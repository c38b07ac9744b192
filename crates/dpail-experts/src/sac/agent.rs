//! One SAC learner (Haarnoja et al. 2018, with the learned entropy temperature of the 2018
//! follow-up), as CleanRL and the PyTorch peer `shared/bench/peer/sac_bench.py` write it:
//! twin Q networks with Polyak-averaged targets, a tanh-squashed Gaussian actor, and per update
//! a critic step, an actor step against the freshly updated critics, and a temperature step.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::sac::adam::Adam;
use crate::sac::mlp::{Mlp, Tape};

/// SAC's hyperparameters: the authors' and CleanRL's values by default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden layer widths of the actor and both critics.
    pub hidden: Vec<usize>,
    /// Adam's learning rate for the actor, the critics and the temperature.
    pub lr: f32,
    pub batch_size: usize,
    pub gamma: f32,
    /// Polyak rate of the target critics, applied after every update.
    pub tau: f32,
    /// α at the start (log α is what Adam moves).
    pub initial_alpha: f32,
    /// The entropy target; `None`: −act_dim.
    pub target_entropy: Option<f32>,
    /// The actor's log σ is clamped to this range.
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// Threads of one update: 2 runs the twin critics side by side; 1 (the default) leaves the
    /// other core to a second expert trained beside this one.
    pub threads: usize,
    /// LayerNorm in the critics' hidden layers (RLPD's critics; with `expert.demos` it keeps
    /// the values of actions the demonstrations never show from running away).
    pub layer_norm: bool,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            initial_alpha: 1.0,
            target_entropy: None,
            log_std_min: -5.0,
            log_std_max: 2.0,
            threads: 1,
            layer_norm: false,
        }
    }
}

impl SacConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(format!(
                "hidden {:?}: need at least one positive width",
                self.hidden
            ));
        }
        if self.batch_size == 0 || self.threads == 0 {
            return Err("batch_size and threads must be positive".into());
        }
        if !(self.lr > 0.0 && (0.0..=1.0).contains(&self.gamma) && (0.0..=1.0).contains(&self.tau))
        {
            return Err("lr must be positive, gamma and tau within [0, 1]".into());
        }
        if !(self.initial_alpha > 0.0 && self.log_std_min < self.log_std_max) {
            return Err("initial_alpha must be positive and log_std_min < log_std_max".into());
        }
        Ok(())
    }

    fn sizes(&self, input: usize, output: usize) -> Vec<usize> {
        let mut s = vec![input];
        s.extend(&self.hidden);
        s.push(output);
        s
    }
}

/// Replay rows for one update: `n` transitions, row-major.
pub struct Batch<'a> {
    pub n: usize,
    pub obs: &'a [f32],
    pub act: &'a [f32],
    pub rew: &'a [f32],
    pub next_obs: &'a [f32],
    /// 1 where the episode terminated (no bootstrap), 0 otherwise (a time limit bootstraps).
    pub done: &'a [f32],
}

/// Means over one update's batch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub q_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    /// −mean log π(a|s) of the actor's fresh actions.
    pub entropy: f64,
    pub q_mean: f64,
}

/// Actions from the actor's output rows [μ | raw log σ]: a = tanh(μ + σ·ε) and log π(a|s).
#[derive(Clone, Default)]
struct Squashed {
    action: Vec<f32>,
    std: Vec<f32>,
    /// Whether raw log σ was inside its clamp (the clamp passes the gradient there).
    inside: Vec<bool>,
    logp: Vec<f32>,
}

fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

impl Squashed {
    fn compute(&mut self, out: &[f32], act_dim: usize, eps: &[f32], bounds: (f32, f32)) {
        let n = eps.len() / act_dim;
        let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        let ln2 = std::f32::consts::LN_2;
        self.action.resize(n * act_dim, 0.0);
        self.std.resize(n * act_dim, 0.0);
        self.inside.resize(n * act_dim, false);
        self.logp.resize(n, 0.0);
        for i in 0..n {
            let row = &out[i * 2 * act_dim..(i + 1) * 2 * act_dim];
            let mut lp = 0.0f32;
            for j in 0..act_dim {
                let k = i * act_dim + j;
                let raw = row[act_dim + j];
                let log_std = raw.clamp(bounds.0, bounds.1);
                let std = log_std.exp();
                let e = eps[k];
                let u = row[j] + std * e;
                self.action[k] = u.tanh();
                self.std[k] = std;
                self.inside[k] = (bounds.0..=bounds.1).contains(&raw);
                // Gaussian log-density, then the tanh's log-Jacobian log(1 − tanh²u) in the
                // overflow-free form 2(log 2 − u − softplus(−2u)).
                lp += -0.5 * e * e - log_std - half_log_2pi;
                lp -= 2.0 * (ln2 - u - softplus(-2.0 * u));
            }
            self.logp[i] = lp;
        }
    }
}

/// One critic with its target, optimiser and buffers.
#[derive(Clone)]
pub struct Critic {
    pub net: Mlp,
    pub target: Mlp,
    pub opt: Adam,
    tape: Tape,
    target_tape: Tape,
    grads: Vec<f32>,
    g_in: Vec<f32>,
}

impl Critic {
    fn new(net: Mlp, lr: f32) -> Self {
        let n = net.params.len();
        Self {
            target: net.clone(),
            opt: Adam::new(n, lr),
            net,
            tape: Tape::default(),
            target_tape: Tape::default(),
            grads: vec![0.0; n],
            g_in: Vec::new(),
        }
    }

    /// Target values Q'(s', a') for the rows of `x`.
    fn target_values(&mut self, x: &[f32], n: usize) -> &[f32] {
        fill(self.target_tape.input_mut(), x);
        self.target.forward(&mut self.target_tape, n);
        self.target_tape.output()
    }

    /// One Adam step on mean (Q(s, a) − y)²; returns that loss.
    fn fit(&mut self, x: &[f32], y: &[f32], n: usize) -> f64 {
        fill(self.tape.input_mut(), x);
        self.net.forward(&mut self.tape, n);
        let q = self.tape.output();
        let loss = q
            .iter()
            .zip(y)
            .map(|(q, y)| ((q - y) as f64).powi(2))
            .sum::<f64>()
            / n as f64;
        let g: Vec<f32> = q
            .iter()
            .zip(y)
            .map(|(q, y)| 2.0 * (q - y) / n as f32)
            .collect();
        self.grads.iter_mut().for_each(|g| *g = 0.0);
        self.net
            .backward(&mut self.tape, &g, Some(&mut self.grads), None);
        self.opt.step(&mut self.net.params, &self.grads);
        loss
    }

    /// Q(s, a) for the rows of `x`, kept on the tape for [`Self::input_grad`].
    fn values(&mut self, x: &[f32], n: usize) -> &[f32] {
        fill(self.tape.input_mut(), x);
        self.net.forward(&mut self.tape, n);
        self.tape.output()
    }

    /// ∂(Σ g·Q)/∂x for the last [`Self::values`] call, parameters untouched.
    fn input_grad(&mut self, g: &[f32]) -> &[f32] {
        self.net
            .backward(&mut self.tape, g, None, Some(&mut self.g_in));
        &self.g_in
    }

    fn soft_update(&mut self, tau: f32) {
        for (t, p) in self.target.params.iter_mut().zip(&self.net.params) {
            *t += tau * (p - *t);
        }
    }
}

fn fill(dst: &mut Vec<f32>, src: &[f32]) {
    dst.clear();
    dst.extend_from_slice(src);
}

/// Rows [obs | act] of the critics' input.
fn concat(obs: &[f32], act: &[f32], od: usize, ad: usize, out: &mut Vec<f32>) {
    out.clear();
    for (o, a) in obs.chunks_exact(od).zip(act.chunks_exact(ad)) {
        out.extend_from_slice(o);
        out.extend_from_slice(a);
    }
}

/// Runs `f` on both critics, side by side when `parallel`.
fn both<T: Send>(
    critics: &mut [Critic; 2],
    parallel: bool,
    f: impl Fn(usize, &mut Critic) -> T + Sync,
) -> [T; 2] {
    let [a, b] = critics;
    if parallel {
        let (x, y) = rayon::join(|| f(0, a), || f(1, b));
        [x, y]
    } else {
        [f(0, a), f(1, b)]
    }
}

/// The SAC agent: actor, twin critics, temperature and their optimisers.
#[derive(Clone)]
pub struct Sac {
    pub config: SacConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub actor: Mlp,
    pub actor_opt: Adam,
    pub critics: [Critic; 2],
    pub log_alpha: f32,
    pub alpha_opt: Adam,
    actor_tape: Tape,
    actor_grads: Vec<f32>,
    squashed: Squashed,
    x: Vec<f32>,
    eps: Vec<f32>,
    // The actor's pass at the next states (the critics' targets), kept apart from the one at
    // the replayed states so that the two can run side by side.
    next_tape: Tape,
    next_squashed: Squashed,
    next_eps: Vec<f32>,
}

impl Sac {
    pub fn new(config: SacConfig, obs_dim: usize, act_dim: usize, rng: &mut impl Rng) -> Self {
        let actor = Mlp::new(&config.sizes(obs_dim, 2 * act_dim), rng);
        let q1 = Mlp::with_norm(&config.sizes(obs_dim + act_dim, 1), config.layer_norm, rng);
        let q2 = Mlp::with_norm(&config.sizes(obs_dim + act_dim, 1), config.layer_norm, rng);
        let lr = config.lr;
        Self {
            actor_opt: Adam::new(actor.params.len(), lr),
            actor_grads: vec![0.0; actor.params.len()],
            actor,
            critics: [Critic::new(q1, lr), Critic::new(q2, lr)],
            log_alpha: config.initial_alpha.ln(),
            alpha_opt: Adam::new(1, lr),
            config,
            obs_dim,
            act_dim,
            actor_tape: Tape::default(),
            squashed: Squashed::default(),
            x: Vec::new(),
            eps: Vec::new(),
            next_tape: Tape::default(),
            next_squashed: Squashed::default(),
            next_eps: Vec::new(),
        }
    }

    pub fn target_entropy(&self) -> f32 {
        self.config.target_entropy.unwrap_or(-(self.act_dim as f32))
    }

    fn bounds(&self) -> (f32, f32) {
        (self.config.log_std_min, self.config.log_std_max)
    }

    /// Samples the actor at `obs` (n rows) into `self.squashed`, drawing ε from `rng`.
    fn sample(&mut self, obs: &[f32], rng: &mut impl Rng) {
        draw_eps(&mut self.eps, obs.len() / self.obs_dim * self.act_dim, rng);
        let bounds = self.bounds();
        sample_actor(
            &self.actor,
            &mut self.actor_tape,
            &mut self.squashed,
            obs,
            &self.eps,
            bounds,
        );
    }

    /// Actions for `obs` (n rows): sampled, or tanh(μ) when `deterministic` (draws nothing).
    pub fn act(&mut self, obs: &[f32], deterministic: bool, rng: &mut impl Rng) -> Vec<f32> {
        if deterministic {
            return deterministic_action(&self.actor, obs, self.act_dim, &mut self.actor_tape);
        }
        self.sample(obs, rng);
        self.squashed.action.clone()
    }

    /// One SAC update on `batch`; the actor's noise comes from `rng`.
    pub fn update(&mut self, b: &Batch<'_>, rng: &mut impl Rng) -> UpdateStats {
        let (n, od, ad) = (b.n, self.obs_dim, self.act_dim);
        let parallel = self.config.threads > 1;
        let alpha = self.log_alpha.exp();
        let gamma = self.config.gamma;

        // The actor at s' (for the critics' targets) and at s (for its own step, through the
        // critics once updated) does not depend on the critics: both passes at once, their ε
        // drawn in that order.
        draw_eps(&mut self.next_eps, n * ad, rng);
        draw_eps(&mut self.eps, n * ad, rng);
        let (actor, bounds) = (&self.actor, self.bounds());
        let mut at_next = || {
            sample_actor(
                actor,
                &mut self.next_tape,
                &mut self.next_squashed,
                b.next_obs,
                &self.next_eps,
                bounds,
            )
        };
        let mut at_obs = || {
            sample_actor(
                actor,
                &mut self.actor_tape,
                &mut self.squashed,
                b.obs,
                &self.eps,
                bounds,
            )
        };
        if parallel {
            rayon::join(at_next, at_obs);
        } else {
            at_next();
            at_obs();
        }

        // Critic targets: y = r + γ(1 − d)(min Q'(s', a') − α log π(a'|s')), a' ~ π(·|s').
        concat(b.next_obs, &self.next_squashed.action, od, ad, &mut self.x);
        let x = std::mem::take(&mut self.x);
        let [t1, t2] = both(&mut self.critics, parallel, |_, c| {
            c.target_values(&x, n).to_vec()
        });
        let y: Vec<f32> = (0..n)
            .map(|i| {
                let soft = t1[i].min(t2[i]) - alpha * self.next_squashed.logp[i];
                b.rew[i] + gamma * (1.0 - b.done[i]) * soft
            })
            .collect();

        // Critic step on the replayed (s, a).
        let mut x = x;
        concat(b.obs, b.act, od, ad, &mut x);
        let [l1, l2] = both(&mut self.critics, parallel, |_, c| c.fit(&x, &y, n));

        // Actor step: mean(α log π(a|s) − min Q(s, a)), a ~ π(·|s) reparameterised, through
        // the critics just updated.
        concat(b.obs, &self.squashed.action, od, ad, &mut x);
        let [q1, q2] = both(&mut self.critics, parallel, |_, c| c.values(&x, n).to_vec());
        let first_min: Vec<bool> = q1.iter().zip(&q2).map(|(a, b)| a <= b).collect();
        let inv_n = 1.0 / n as f32;
        // Each row's gradient flows into the critic that gave the minimum.
        let picks = |k: usize| first_min.iter().map(move |&f| f == (k == 0));
        let g_in = both(&mut self.critics, parallel, |k, c| {
            let g: Vec<f32> = picks(k).map(|p| if p { -inv_n } else { 0.0 }).collect();
            c.input_grad(&g).to_vec()
        });
        let mut da = vec![0f32; n * ad];
        for (k, g_in) in g_in.iter().enumerate() {
            for (i, p) in picks(k).enumerate() {
                if p {
                    da[i * ad..(i + 1) * ad]
                        .copy_from_slice(&g_in[i * (od + ad) + od..(i + 1) * (od + ad)]);
                }
            }
        }
        let s = &self.squashed;
        let mut g_out = vec![0f32; n * 2 * ad];
        for i in 0..n {
            for j in 0..ad {
                let k = i * ad + j;
                let a = s.action[k];
                // ∂/∂u of the loss: through tanh, plus α/n · ∂log π/∂u = α/n · 2 tanh u.
                let du = (1.0 - a * a) * da[k] + 2.0 * alpha * inv_n * a;
                g_out[i * 2 * ad + j] = du;
                g_out[i * 2 * ad + ad + j] = if s.inside[k] {
                    du * s.std[k] * self.eps[k] - alpha * inv_n
                } else {
                    0.0
                };
            }
        }
        self.actor_grads.iter_mut().for_each(|g| *g = 0.0);
        self.actor.backward_with(
            &mut self.actor_tape,
            &g_out,
            Some(&mut self.actor_grads),
            None,
            parallel,
        );
        self.actor_opt
            .step(&mut self.actor.params, &self.actor_grads);
        let mean_logp = s.logp.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let q_min_mean = q1
            .iter()
            .zip(&q2)
            .map(|(a, b)| a.min(*b) as f64)
            .sum::<f64>()
            / n as f64;

        // Temperature step on −log α · (log π + target entropy).
        let g_alpha = -(mean_logp as f32 + self.target_entropy());
        let mut la = [self.log_alpha];
        self.alpha_opt.step(&mut la, &[g_alpha]);
        self.log_alpha = la[0];

        let tau = self.config.tau;
        both(&mut self.critics, parallel, |_, c| c.soft_update(tau));
        self.x = x;
        UpdateStats {
            q_loss: l1 + l2,
            actor_loss: alpha as f64 * mean_logp - q_min_mean,
            alpha: alpha as f64,
            entropy: -mean_logp,
            q_mean: q_min_mean,
        }
    }
}

/// `len` standard normal draws from `rng` into `eps`.
fn draw_eps(eps: &mut Vec<f32>, len: usize, rng: &mut impl Rng) {
    eps.clear();
    eps.extend((0..len).map(|_| rng.sample::<f32, _>(StandardNormal)));
}

/// The actor's squashed sample at `obs` with noise `eps` into `out`, its pass kept on `tape`.
fn sample_actor(
    actor: &Mlp,
    tape: &mut Tape,
    out: &mut Squashed,
    obs: &[f32],
    eps: &[f32],
    bounds: (f32, f32),
) {
    let act_dim = actor.output_dim() / 2;
    fill(tape.input_mut(), obs);
    actor.forward(tape, obs.len() / actor.input_dim());
    out.compute(tape.output(), act_dim, eps, bounds);
}

/// tanh(μ(obs)) for `obs` (n rows): the expert's action when recording demonstrations.
pub fn deterministic_action(actor: &Mlp, obs: &[f32], act_dim: usize, tape: &mut Tape) -> Vec<f32> {
    let n = obs.len() / actor.input_dim();
    fill(tape.input_mut(), obs);
    actor.forward(tape, n);
    tape.output()
        .chunks_exact(2 * act_dim)
        .flat_map(|row| row[..act_dim].iter().map(|m| m.tanh()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Two threads run the same products as one, side by side: every parameter after a few
    /// updates is bit-identical, and the updates did move them.
    #[test]
    fn two_threads_update_exactly_as_one() {
        let (od, ad, n) = (5, 2, 32);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut row =
            |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let (obs, act, rew, next_obs) = (row(n * od), row(n * ad), row(n), row(n * od));
        let done: Vec<f32> = (0..n).map(|i| (i % 7 == 0) as u8 as f32).collect();
        let batch = Batch {
            n,
            obs: &obs,
            act: &act,
            rew: &rew,
            next_obs: &next_obs,
            done: &done,
        };
        let agent = |threads: usize| {
            let cfg = SacConfig {
                hidden: vec![16, 16],
                threads,
                ..SacConfig::default()
            };
            Sac::new(cfg, od, ad, &mut rand_chacha::ChaCha8Rng::seed_from_u64(2))
        };
        let (mut one, mut two) = (agent(1), agent(2));
        let start = one.actor.params.clone();
        let (mut r1, mut r2) = (
            rand_chacha::ChaCha8Rng::seed_from_u64(3),
            rand_chacha::ChaCha8Rng::seed_from_u64(3),
        );
        for _ in 0..3 {
            assert_eq!(one.update(&batch, &mut r1), two.update(&batch, &mut r2));
        }
        assert_ne!(one.actor.params, start);
        assert_eq!(one.actor.params, two.actor.params);
        assert_eq!(one.log_alpha, two.log_alpha);
        for (a, b) in one.critics.iter().zip(&two.critics) {
            assert_eq!(a.net.params, b.net.params);
            assert_eq!(a.target.params, b.target.params);
        }
    }
}
