//! A policy of either kind the project trains, behind one sampling interface: the diffusion
//! policy (DPAIL, Diffusion-BC) plans windows of H actions, the Gaussian MLP policy (BC and the
//! adversarial baselines) one action per state. Evaluation, and whatever else only samples,
//! takes a [`Policy`] and does not ask which.

use std::collections::VecDeque;

use rand::Rng;

use burn::prelude::Device;

use crate::checkpoint::{WeightsError, gaussian_from_bytes, net_from_bytes};
use crate::gaussian::{GaussianConfig, GaussianPolicy};
use crate::{DiffusionPolicy, ModelConfig, Normalizer, Sampler};

/// Which network a policy file holds (its `policy_kind` header entry).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyKind {
    Diffusion,
    Gaussian,
}

impl PolicyKind {
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Diffusion => "diffusion",
            PolicyKind::Gaussian => "gaussian",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "diffusion" => Some(PolicyKind::Diffusion),
            "gaussian" => Some(PolicyKind::Gaussian),
            _ => None,
        }
    }
}

/// What a policy is built from before its weights arrive: its kind and that kind's shape (an
/// actor gets it from the learner at registration, then loads each snapshot's weights into it).
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyShape {
    Diffusion(ModelConfig),
    Gaussian(GaussianConfig),
}

impl PolicyShape {
    pub fn kind(&self) -> PolicyKind {
        match self {
            PolicyShape::Diffusion(_) => PolicyKind::Diffusion,
            PolicyShape::Gaussian(_) => PolicyKind::Gaussian,
        }
    }

    /// (obs_dim, act_dim).
    pub fn dims(&self) -> (usize, usize) {
        match self {
            PolicyShape::Diffusion(m) => (m.obs_dim, m.act_dim),
            PolicyShape::Gaussian(g) => (g.obs_dim, g.act_dim),
        }
    }

    /// The latent codes K the policy is conditioned on (0: none).
    pub fn latent_codes(&self) -> usize {
        match self {
            PolicyShape::Diffusion(m) => m.latent_codes,
            PolicyShape::Gaussian(g) => g.latent_codes,
        }
    }

    /// Whether a network can be built with this shape (one that cannot would panic inside the
    /// model).
    pub fn validate(&self) -> Result<(), String> {
        match self {
            PolicyShape::Diffusion(m) => m.validate().map_err(|e| e.to_string()),
            PolicyShape::Gaussian(g) => g.validate().map_err(|e| e.to_string()),
        }
    }
}

// One policy per evaluation or actor, built once and borrowed: the size of the diffusion
// variant costs nothing, and boxing it would only add an indirection to every use.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum Policy {
    Diffusion(DiffusionPolicy),
    Gaussian(GaussianPolicy),
}

impl Policy {
    /// A policy of `shape` with freshly initialised weights (a valid shape: see
    /// [`PolicyShape::validate`]).
    pub fn new(shape: &PolicyShape, normalizer: Normalizer, device: &Device) -> Self {
        match shape {
            PolicyShape::Diffusion(m) => {
                Policy::Diffusion(DiffusionPolicy::new(m.clone(), normalizer, device))
            }
            PolicyShape::Gaussian(g) => {
                Policy::Gaussian(GaussianPolicy::new(g.clone(), normalizer, device))
            }
        }
    }

    /// Replaces the network's weights with `bytes` (a snapshot's), refused as
    /// [`net_from_bytes`] refuses; on an error the policy is unchanged.
    pub fn load_weights(&mut self, bytes: &[u8]) -> Result<(), WeightsError> {
        match self {
            Policy::Diffusion(p) => p.net = net_from_bytes(&p.config, bytes, &p.device())?,
            Policy::Gaussian(p) => p.net = gaussian_from_bytes(&p.config, bytes, &p.device())?,
        }
        Ok(())
    }

    pub fn kind(&self) -> PolicyKind {
        match self {
            Policy::Diffusion(_) => PolicyKind::Diffusion,
            Policy::Gaussian(_) => PolicyKind::Gaussian,
        }
    }

    pub fn obs_dim(&self) -> usize {
        match self {
            Policy::Diffusion(p) => p.config.obs_dim,
            Policy::Gaussian(p) => p.config.obs_dim,
        }
    }

    pub fn act_dim(&self) -> usize {
        match self {
            Policy::Diffusion(p) => p.config.act_dim,
            Policy::Gaussian(p) => p.config.act_dim,
        }
    }

    /// Actions one plan holds at most: the window's H, or 1 for a per-state policy.
    pub fn horizon(&self) -> usize {
        match self {
            Policy::Diffusion(p) => p.config.horizon,
            Policy::Gaussian(_) => 1,
        }
    }

    pub fn normalizer(&self) -> &Normalizer {
        match self {
            Policy::Diffusion(p) => &p.normalizer,
            Policy::Gaussian(p) => &p.normalizer,
        }
    }

    pub fn num_params(&self) -> usize {
        match self {
            Policy::Diffusion(p) => p.num_params(),
            Policy::Gaussian(p) => burn::module::Module::num_params(&p.net),
        }
    }

    /// The diffusion policy's reverse process; a Gaussian policy has none and ignores it.
    pub fn set_sampler(&mut self, sampler: Sampler) {
        if let Policy::Diffusion(p) = self {
            if sampler.precision == crate::ops::Precision::Bf16 && !crate::ops::bf16::available() {
                tracing::warn!(
                    "actor.precision = \"bf16\", but this CPU has no AVX-512 BF16 (or \
                     DPAIL_BF16=off): sampling in fp32"
                );
            }
            p.sampler = sampler;
        }
    }

    /// The sampler windows are drawn with (None for a Gaussian policy).
    pub fn sampler(&self) -> Option<Sampler> {
        match self {
            Policy::Diffusion(p) => Some(p.sampler),
            Policy::Gaussian(_) => None,
        }
    }

    /// The latent codes K a policy is conditioned on (0: none).
    pub fn latent_codes(&self) -> usize {
        match self {
            Policy::Diffusion(p) => p.latent_codes(),
            Policy::Gaussian(p) => p.config.latent_codes,
        }
    }

    /// Plans for the environments `need` (indices into `obs`): each gets up to `execute`
    /// actions (a Gaussian policy: one, sampled again at the next state). `codes`, one per
    /// environment of `obs`, are the latent codes of a latent-conditioned policy's episodes
    /// (None: each window's drawn from the prior); other policies ignore them.
    pub fn plan(
        &self,
        obs: &[Vec<f64>],
        need: &[usize],
        codes: Option<&[usize]>,
        execute: usize,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Vec<VecDeque<Vec<f64>>> {
        let states = crate::policy::states_of(obs, need);
        let codes: Option<Vec<usize>> = codes.map(|c| need.iter().map(|&i| c[i]).collect());
        let actions = self.sample_actions_coded(&states, codes.as_deref(), temperature, rng);
        crate::policy::plans_of(&actions, self.act_dim(), self.horizon(), execute)
    }

    /// B × horizon × act_dim actions (raw) for B states; a policy with latent codes draws each
    /// state's from the prior.
    pub fn sample_actions(&self, states: &[f32], temperature: f64, rng: &mut impl Rng) -> Vec<f32> {
        self.sample_actions_coded(states, None, temperature, rng)
    }

    /// [`Self::sample_actions`] under each state's code (one per state, each below K; None:
    /// drawn from the prior); a policy without codes ignores them and draws nothing for them.
    pub fn sample_actions_coded(
        &self,
        states: &[f32],
        codes: Option<&[usize]>,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Vec<f32> {
        match self {
            Policy::Diffusion(p) => p.sample_actions_coded(states, codes, temperature, rng),
            Policy::Gaussian(p) => p.sample_actions_coded(states, codes, temperature, rng),
        }
    }
}
