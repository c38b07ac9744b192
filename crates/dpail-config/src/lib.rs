//! A run's configuration: one serde struct per component, read from a TOML file (one per paper
//! task in `configs/`) with `section.key=value` overrides from the command line.

use std::path::Path;

use serde::{Deserialize, Serialize};

use dpail_algo::DpailConfig;
pub use dpail_algo::asaf::AsafConfig;
pub use dpail_algo::bc::BcConfig;
pub use dpail_algo::discriminator::{DiffusionDiscriminatorConfig, DiscriminatorKind};
pub use dpail_algo::gail::{GailConfig, GailReward};
use dpail_data::demos::MazeDemoConfig;
pub use dpail_model::GaussianConfig;
use dpail_model::ModelConfig;
pub use dpail_transport::TransportKind;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("override '{0}': expected section.key=value")]
    BadOverride(String),
    #[error("override '{key}': {message}")]
    Override { key: String, message: String },
    #[error("config: {0}")]
    Invalid(String),
}

/// How an actor reaches the learner for subtrajectories and snapshots (registration and status
/// always use gRPC).
/// What a run trains: the paper's method or one of its baselines (`learner.method`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// DPAIL (`dpail train`), with Diffusion-BC as its warm start; `dpail bc` trains
    /// Diffusion-BC for it.
    #[default]
    Dpail,
    /// Diffusion-BC (paper Eq. 3), the "Diffusion" baseline: `dpail bc`.
    DiffusionBc,
    /// BC, a Gaussian MLP policy by maximum likelihood (`[gaussian]`, `[bc]`): `dpail bc`.
    Bc,
    /// ASAF, the Gaussian MLP policy as its own structured discriminator on expert and
    /// generated windows (`[gaussian]`, `[asaf]`): `dpail train`, through the actors.
    Asaf,
    /// GAIL with PPO: the Gaussian MLP policy trained on a discriminator's reward (`[gaussian]`,
    /// `[gail]`): `dpail train`, through the actors.
    Gail,
    /// InfoGAIL: GAIL with a policy conditioned on a categorical latent code drawn per
    /// episode (`gaussian.latent_codes`) and a posterior whose log-likelihood of the code is
    /// paid as a mutual-information reward (`gail.info_weight`): `dpail train`, through the
    /// actors.
    Infogail,
    /// DRAIL: GAIL's loop with a conditional diffusion model as the discriminator
    /// (`[gail]`, `[diffusion_discriminator]`): `dpail train`, through the actors.
    Drail,
    /// DiffAIL: GAIL's loop with an unconditional diffusion model as the discriminator
    /// (`[gail]`, `[diffusion_discriminator]`): `dpail train`, through the actors.
    Diffail,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Dpail => "dpail",
            Method::DiffusionBc => "diffusion-bc",
            Method::Bc => "bc",
            Method::Asaf => "asaf",
            Method::Gail => "gail",
            Method::Infogail => "infogail",
            Method::Drail => "drail",
            Method::Diffail => "diffail",
        }
    }

    /// Whether the learner service trains it (through actors' rollouts); the others learn
    /// from the demonstrations alone (`dpail bc`).
    pub fn is_online(self) -> bool {
        matches!(self, Method::Dpail | Method::Asaf) || self.is_gail_like()
    }

    /// Whether it is GAIL's PPO loop on a discriminator's reward (GAIL, InfoGAIL, DRAIL,
    /// DiffAIL).
    pub fn is_gail_like(self) -> bool {
        matches!(
            self,
            Method::Gail | Method::Infogail | Method::Drail | Method::Diffail
        )
    }

    /// Whether its policy is the Gaussian MLP (`[gaussian]`) rather than the diffusion model.
    pub fn is_gaussian(self) -> bool {
        matches!(self, Method::Bc | Method::Asaf) || self.is_gail_like()
    }
}

/// Algorithm 1's loop: iterations, rollout budget, update steps, checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// The method trained ([`Method`]: "dpail", "diffusion-bc", "bc", "asaf", "gail",
    /// "infogail", "drail", "diffail").
    pub method: Method,
    /// Expert dataset; empty: generate one from `[demos]` into the run folder.
    pub dataset: String,
    /// K, iterations (paper Table 2: 200).
    pub iterations: u64,
    /// m, transitions collected with each snapshot (paper Table 2: 5000 mazes, 10000 MuJoCo).
    pub transitions_per_iteration: u64,
    /// DPAIL update steps per iteration (authors' code: 1000).
    pub updates_per_iteration: u64,
    /// Expert windows per update step, and as many generated windows (authors' code: 1000).
    pub batch_size: usize,
    /// Diffusion-BC steps on the expert data before the first snapshot (0: start from random
    /// weights as the paper does).
    #[serde(alias = "bc_warmup_steps")] // its name in runs made before 2026-12-16
    pub warm_start_steps: u64,
    /// Learning rate of Diffusion-BC, the warm start and `dpail bc` alike (0: `dpail.lr`);
    /// BC tolerates a larger one than the DPAIL surrogate.
    pub bc_lr: f64,
    /// Diffusion-BC keeps an exponential moving average of θ with this decay, updated every
    /// 10 steps and a plain copy for the first 2000 (Diffuser's EMA: 0.995); `dpail bc`
    /// saves the average as its policy and the warm start hands it to DPAIL. 0: no average,
    /// the last θ is the policy.
    pub bc_ema: f64,
    /// Diffusion-BC's weight on the first transition's action in the noise error (Diffuser's
    /// `action_weight`: 10 for locomotion, 1 for the mazes). The first action is the one the
    /// sampler executes from the given state; expert actions that alternate from step to step
    /// (SAC's HalfCheetah) are learned late when it weighs as little as any other entry.
    /// DPAIL's surrogate is unweighted, as in the paper and the authors' code.
    pub bc_action_weight: f64,
    /// Start θ = θ_old from this policy file (e.g. a `dpail bc` run's policy.safetensors,
    /// with the same [model]) instead of random weights; its normaliser is kept. Empty: the
    /// paper's random initialisation (then `warm_start_steps` may warm-start it).
    pub init_policy: String,
    /// Write a checkpoint every this many iterations (and at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk (oldest removed first).
    pub keep_checkpoints: usize,
    /// Accept subtrajectories this many versions behind the current snapshot (0: only the
    /// current one, as Algorithm 1 has it); lagged ones are counted.
    pub max_version_lag: u64,
    /// Collect each iteration in lockstep from this many actor slots (0..N-1): every slot
    /// owes an equal share of `transitions_per_iteration` and stops once it has sent it, and
    /// the learner orders the iteration's data by slot. The data then no longer depends on
    /// which actor happens to be faster, so a run reproduces from its seed. 0: first come,
    /// first taken, from any number of actors (a deployment whose actors come and go).
    /// Unset (absent from the file and from `--set`): `dpail train --actors N` makes it N
    /// (0 where `max_version_lag` is above 0, which needs first come), and a learner started
    /// by itself takes 0. Read it with [`LearnerConfig::lockstep`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lockstep_actors: Option<u32>,
    /// The longest subtrajectory one message may carry, in transitions.
    pub max_subtrajectory_len: usize,
    /// Snapshot chunk size over gRPC, bytes.
    pub snapshot_chunk_bytes: usize,
    /// Serve the shared-memory transport for actors on this host.
    pub shm: bool,
    /// Seed of the run: initial weights, batch sampling, diffusion noise, actors' seeds.
    pub seed: u64,
}

impl LearnerConfig {
    /// The actor slots collected from in lockstep (0: first come, also where unset).
    pub fn lockstep(&self) -> u32 {
        self.lockstep_actors.unwrap_or(0)
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            method: Method::Dpail,
            dataset: String::new(),
            iterations: 200,
            transitions_per_iteration: 5000,
            updates_per_iteration: 1000,
            batch_size: 128,
            warm_start_steps: 0,
            bc_lr: 0.0,
            bc_ema: 0.0,
            bc_action_weight: 1.0,
            init_policy: String::new(),
            checkpoint_every: 5,
            keep_checkpoints: 3,
            max_version_lag: 0,
            lockstep_actors: None,
            max_subtrajectory_len: 4096,
            snapshot_chunk_bytes: 1 << 20,
            shm: true,
            seed: 0,
        }
    }
}

/// Algorithm 2's rollouts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    pub transport: TransportKind,
    /// Environments stepped together by one actor (one batch of windows per plan).
    pub num_envs: usize,
    /// Actions executed from each sampled window before re-planning (paper: all H; authors'
    /// code: 4 of 8).
    pub execute: usize,
    /// Scale of the sampling noise (authors' code: 0.5).
    pub temperature: f64,
    /// Denoising steps per window: 0 runs all of the model's N DDPM steps (the paper's
    /// sampler); 1 ≤ K ≤ N a DDIM-style sampler over K of them (few-step sampling; the model is
    /// trained the same way). Read by the actors and `dpail eval`.
    pub sample_steps: usize,
    /// DDIM's η when `sample_steps` > 0: 1 stochastic at the DDPM posterior's noise scale, 0
    /// deterministic after the start noise.
    pub sample_eta: f64,
    /// The precision of the denoiser's products while sampling (`dpail.precision`'s values:
    /// "fp32", or "bf16" on CPUs with AVX-512 BF16, fp32 with a warning elsewhere). Read by the
    /// actors and `dpail eval`.
    pub precision: dpail_model::ops::Precision,
    /// Transitions per environment in one subtrajectory message.
    pub subtrajectory_len: usize,
    /// Reconnect backoff, first and longest wait (seconds).
    pub backoff_initial_s: f64,
    pub backoff_max_s: f64,
}

impl ActorConfig {
    /// The reverse process these settings sample with.
    pub fn sampler(&self) -> dpail_model::Sampler {
        dpail_model::Sampler {
            steps: self.sample_steps,
            eta: self.sample_eta,
            precision: self.precision,
        }
    }
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            transport: TransportKind::Shm,
            num_envs: 8,
            execute: 16,
            temperature: 1.0,
            sample_steps: 0,
            sample_eta: 1.0,
            precision: dpail_model::ops::Precision::Fp32,
            subtrajectory_len: 64,
            backoff_initial_s: 0.2,
            backoff_max_s: 5.0,
        }
    }
}

/// Evaluation during training: a separate `dpail eval` process on the newest checkpoint's
/// policy, never blocking the learner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate after at least this many iterations since the last evaluation (0: never
    /// during training); it runs when a checkpoint's policy file appears.
    pub every: u64,
    pub episodes: usize,
    pub seeds: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every: 10,
            episodes: 20,
            seeds: 1,
        }
    }
}

/// The whole run: what `configs/*.toml` hold.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub demos: MazeDemoConfig,
    pub model: ModelConfig,
    pub dpail: DpailConfig,
    pub learner: LearnerConfig,
    pub actor: ActorConfig,
    pub eval: EvalConfig,
    /// The Gaussian MLP policy of the BC baseline (its obs_dim and act_dim: 0, from [model]).
    pub gaussian: GaussianConfig,
    /// BC's hyperparameters (also those of ASAF's warm start).
    pub bc: BcConfig,
    /// ASAF's hyperparameters.
    pub asaf: AsafConfig,
    /// GAIL's hyperparameters (also DRAIL's and DiffAIL's PPO and discriminator steps).
    pub gail: GailConfig,
    /// The diffusion discriminators of DRAIL and DiffAIL.
    pub diffusion_discriminator: DiffusionDiscriminatorConfig,
}

impl RunConfig {
    /// The Gaussian policy's shape, its dimensions the environment's (from [model]); only
    /// InfoGAIL's policy takes `latent_codes`, the other methods' take none.
    pub fn gaussian_shape(&self) -> GaussianConfig {
        GaussianConfig {
            obs_dim: self.model.obs_dim,
            act_dim: self.model.act_dim,
            latent_codes: if self.learner.method == Method::Infogail {
                self.gaussian.latent_codes
            } else {
                0
            },
            ..self.gaussian.clone()
        }
    }

    /// The latent codes K of the run's policy (0: none): latent DPAIL's `model.latent_codes`,
    /// InfoGAIL's `gaussian.latent_codes`.
    pub fn latent_codes(&self) -> usize {
        if self.learner.method.is_gaussian() {
            self.gaussian_shape().latent_codes
        } else {
            self.model.latent_codes
        }
    }

    /// The shared-memory sizes for this run's subtrajectories (the learner and its actors
    /// compute the same).
    pub fn shm_limits(&self) -> dpail_transport::shm::ShmLimits {
        dpail_transport::shm::ShmLimits::new(
            self.model.obs_dim + self.model.act_dim,
            self.actor.subtrajectory_len,
        )
    }

    /// The discriminator a GAIL-like method fits (None for the others).
    pub fn discriminator(&self) -> Option<DiscriminatorKind> {
        let d = &self.diffusion_discriminator;
        match self.learner.method {
            Method::Gail | Method::Infogail => Some(DiscriminatorKind::Mlp {
                hidden: self.gail.discriminator_hidden,
            }),
            Method::Drail => Some(DiscriminatorKind::Conditional(d.clone())),
            Method::Diffail => Some(DiscriminatorKind::Unconditional(d.clone())),
            _ => None,
        }
    }

    /// The environment the run trains on.
    pub fn env(&self) -> &str {
        &self.demos.env
    }

    /// Reads a TOML file and applies `section.key=value` overrides (values parsed as TOML,
    /// otherwise taken as strings).
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, overrides, &path.display().to_string())
    }

    pub fn from_toml(text: &str, overrides: &[String], origin: &str) -> Result<Self, ConfigError> {
        let mut table: toml::Table =
            text.parse()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    path: origin.into(),
                    message: e.to_string(),
                })?;
        for o in overrides {
            apply_override(&mut table, o)?;
        }
        let cfg: Self = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                path: origin.into(),
                message: e.to_string(),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        self.model
            .validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        let spec =
            dpail_env::spec_of(self.env()).map_err(|e| ConfigError::Invalid(e.to_string()))?;
        if (self.model.obs_dim, self.model.act_dim) != (spec.obs_dim, spec.act_dim) {
            return bad(format!(
                "[model] obs_dim/act_dim {}/{} do not match {} ({}/{})",
                self.model.obs_dim, self.model.act_dim, spec.name, spec.obs_dim, spec.act_dim
            ));
        }
        let g = &self.gaussian;
        if (g.obs_dim, g.act_dim) != (0, 0)
            && (g.obs_dim, g.act_dim) != (self.model.obs_dim, self.model.act_dim)
        {
            return bad(format!(
                "[gaussian] obs_dim/act_dim {}/{} do not match [model]'s {}/{} (leave them 0)",
                g.obs_dim, g.act_dim, self.model.obs_dim, self.model.act_dim
            ));
        }
        self.gaussian_shape()
            .validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        self.bc.validate().map_err(ConfigError::Invalid)?;
        self.asaf.validate().map_err(ConfigError::Invalid)?;
        self.gail.validate().map_err(ConfigError::Invalid)?;
        self.diffusion_discriminator
            .validate()
            .map_err(ConfigError::Invalid)?;
        let l = &self.learner;
        if l.method == Method::Asaf && self.actor.subtrajectory_len < self.asaf.window {
            // An ASAF window lies inside one message's piece of an episode.
            return bad(format!(
                "[actor] subtrajectory_len {} is shorter than [asaf] window {}: no generated window would form",
                self.actor.subtrajectory_len, self.asaf.window
            ));
        }
        if l.method == Method::Infogail {
            if self.gaussian.latent_codes < 2 {
                return bad(format!(
                    "[gaussian] latent_codes {}: InfoGAIL needs at least 2 codes (the paper: 8)",
                    self.gaussian.latent_codes
                ));
            }
            if l.warm_start_steps > 0 {
                // BC's pairs carry no code, so maximum likelihood cannot say which code an
                // expert action was taken under; the paper's InfoGAIL starts from scratch.
                return bad(
                    "[learner] warm_start_steps must be 0 for InfoGAIL: the expert's pairs carry no latent code"
                        .into(),
                );
            }
        }
        if l.method.is_gail_like() && self.actor.subtrajectory_len < self.gail.window {
            return bad(format!(
                "[actor] subtrajectory_len {} is shorter than [gail] window {}: no generated window would form",
                self.actor.subtrajectory_len, self.gail.window
            ));
        }
        if self.dpail.latent_posterior == dpail_algo::LatentPosterior::Episode
            && self.dpail.episode_windows == 0
        {
            return bad(
                "[dpail] episode_windows must be at least 1 with latent_posterior = \"episode\""
                    .into(),
            );
        }
        if l.transitions_per_iteration == 0 || l.batch_size == 0 || l.checkpoint_every == 0 {
            return bad("[learner] transitions_per_iteration, batch_size and checkpoint_every must be positive".into());
        }
        if !(l.bc_action_weight.is_finite() && l.bc_action_weight > 0.0) {
            return bad(format!(
                "[learner] bc_action_weight {} must be a positive number (1: unweighted)",
                l.bc_action_weight
            ));
        }
        if !(0.0..1.0).contains(&l.bc_ema) {
            return bad(format!(
                "[learner] bc_ema {} must be within [0, 1) (0: no average)",
                l.bc_ema
            ));
        }
        if l.lockstep() > 0 && l.max_version_lag > 0 {
            return bad(format!(
                "[learner] lockstep_actors {} and max_version_lag {}: actors in lockstep only send for the current snapshot (set one of them to 0)",
                l.lockstep(),
                l.max_version_lag
            ));
        }
        // Shared-memory services are sized when the learner creates them; a lockstep slot past
        // that count could never send, and the iteration would wait for it forever.
        if self.actor.transport == TransportKind::Shm
            && l.lockstep() as usize > dpail_transport::shm::MAX_ACTORS
        {
            return bad(format!(
                "[learner] lockstep_actors {} exceeds the {} actors one learner's shared memory \
                 holds; use actor.transport = \"grpc\" for more",
                l.lockstep(),
                dpail_transport::shm::MAX_ACTORS
            ));
        }
        if u64::from(l.lockstep()) > l.transitions_per_iteration {
            return bad(format!(
                "[learner] lockstep_actors {} exceeds transitions_per_iteration {}",
                l.lockstep(),
                l.transitions_per_iteration
            ));
        }
        if self.dpail.threads == 0 {
            return bad("[dpail] threads must be at least 1".into());
        }
        let d = &self.dpail;
        for (key, k) in [
            ("kappa", Some(d.kappa)),
            ("generated_kappa", d.generated_kappa),
        ] {
            if let Some(k) = k
                && !(k.is_finite() && k > 0.0)
            {
                return bad(format!("[dpail] {key} {k} must be positive"));
            }
        }
        if !(d.action_weight.is_finite() && d.action_weight > 0.0) {
            return bad(format!(
                "[dpail] action_weight {} must be a positive number (1: unweighted)",
                d.action_weight
            ));
        }
        if !(d.generated_median_arg.is_finite() && d.generated_median_arg >= 0.0) {
            return bad(format!(
                "[dpail] generated_median_arg {} must be 0 (κ_G fixed) or positive",
                d.generated_median_arg
            ));
        }
        if !(0.0..1.0).contains(&d.eval_ema) {
            return bad(format!(
                "[dpail] eval_ema {} must be within [0, 1) (0: the saved policy is θ_old)",
                d.eval_ema
            ));
        }
        if !(d.generated_kappa_range.is_finite() && d.generated_kappa_range >= 1.0) {
            return bad(format!(
                "[dpail] generated_kappa_range {} must be a factor of at least 1",
                d.generated_kappa_range
            ));
        }
        if l.max_subtrajectory_len < self.model.horizon {
            return bad(format!(
                "[learner] max_subtrajectory_len {} is shorter than the horizon {}",
                l.max_subtrajectory_len, self.model.horizon
            ));
        }
        let a = &self.actor;
        if a.sample_steps > self.model.steps || !(0.0..=1.0).contains(&a.sample_eta) {
            return bad(format!(
                "[actor] sample_steps {} must be within 0..={} (the model's steps; 0: all of \
                 them) and sample_eta {} within [0, 1]",
                a.sample_steps, self.model.steps, a.sample_eta
            ));
        }
        if a.num_envs == 0 || a.execute == 0 || a.execute > self.model.horizon {
            return bad(format!(
                "[actor] num_envs must be positive and execute within 1..={} (the horizon)",
                self.model.horizon
            ));
        }
        if a.subtrajectory_len < self.model.horizon || a.subtrajectory_len > l.max_subtrajectory_len
        {
            return bad(format!(
                "[actor] subtrajectory_len {} must be within the horizon {} and [learner] max_subtrajectory_len {}",
                a.subtrajectory_len, self.model.horizon, l.max_subtrajectory_len
            ));
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

/// The dotted key an override sets (`learner.iterations` of `learner.iterations = 10`), as
/// [`apply_override`] reads it.
pub fn override_key(o: &str) -> Result<Vec<&str>, ConfigError> {
    let (key, _) = o
        .split_once('=')
        .ok_or_else(|| ConfigError::BadOverride(o.into()))?;
    let parts: Vec<&str> = key.trim().split('.').map(str::trim).collect();
    if parts.len() < 2 || parts.iter().any(|p| p.is_empty()) {
        return Err(ConfigError::BadOverride(o.into()));
    }
    Ok(parts)
}

/// Applies one `section.key=value` override to a parsed TOML table (the value parsed as TOML,
/// otherwise taken as a string): the `--set` of every command.
pub fn apply_override(table: &mut toml::Table, o: &str) -> Result<(), ConfigError> {
    let parts = override_key(o)?;
    let key = parts.join(".");
    let value = o.split_once('=').map_or("", |(_, v)| v);
    let value = value.trim();
    // A bare word that is not TOML (e.g. grpc) is meant as a string.
    let parsed = format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.into()));
    let mut node = table;
    for p in &parts[..parts.len() - 1] {
        node = node
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .ok_or_else(|| ConfigError::Override {
                key: key.clone(),
                message: format!("'{p}' is not a section"),
            })?;
    }
    node.insert(parts[parts.len() - 1].to_string(), parsed);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_warm_start_reads_its_old_name_from_earlier_runs() {
        let old = RunConfig::from_toml("[learner]\nbc_warmup_steps = 5\n", &[], "t").unwrap();
        assert_eq!(old.learner.warm_start_steps, 5);
        assert!(old.to_toml().contains("warm_start_steps = 5"));
    }

    #[test]
    fn lockstep_is_unset_unless_the_file_or_a_set_gives_it() {
        let unset = RunConfig::from_toml("[learner]\niterations = 3\n", &[], "t").unwrap();
        assert_eq!(unset.learner.lockstep_actors, None);
        assert_eq!(unset.learner.lockstep(), 0);
        assert!(!unset.to_toml().contains("lockstep_actors"));
        let set = RunConfig::from_toml("", &["learner.lockstep_actors=0".into()], "t").unwrap();
        assert_eq!(set.learner.lockstep_actors, Some(0));
        let file = RunConfig::from_toml("[learner]\nlockstep_actors = 2\n", &[], "t").unwrap();
        assert_eq!(file.learner.lockstep_actors, Some(2));
        // What a launcher saved comes back as it was set.
        let again = RunConfig::from_toml(&file.to_toml(), &[], "t").unwrap();
        assert_eq!(again.learner.lockstep_actors, Some(2));
    }

    #[test]
    fn lockstep_beyond_what_shared_memory_holds_is_refused() {
        let n = dpail_transport::shm::MAX_ACTORS;
        let set = |k: usize, t: &str| {
            RunConfig::from_toml(
                "[learner]\ntransitions_per_iteration = 4000\n",
                &[
                    format!("learner.lockstep_actors={k}"),
                    format!("actor.transport={t}"),
                ],
                "t",
            )
        };
        assert!(set(n, "shm").is_ok());
        let err = set(n + 8, "shm").unwrap_err().to_string();
        assert!(
            err.contains("grpc") && err.contains(&n.to_string()),
            "{err}"
        );
        assert!(set(n + 8, "grpc").is_ok());
    }

    #[test]
    fn overrides_reach_every_section_and_bad_ones_fail() {
        let cfg = RunConfig::from_toml(
            "[learner]\niterations = 3\n",
            &[
                "learner.iterations=7".into(),
                "actor.transport=grpc".into(),
                "dpail.generated_old_error={ kind = \"zero\" }".into(),
                "model.dim_mults=[1,2]".into(),
            ],
            "t",
        )
        .unwrap();
        assert_eq!(cfg.learner.iterations, 7);
        assert_eq!(cfg.actor.transport, TransportKind::Grpc);
        assert_eq!(
            cfg.dpail.generated_old_error,
            dpail_algo::GeneratedOldError::Zero
        );
        assert_eq!(cfg.model.dim_mults, vec![1, 2]);
        assert!(RunConfig::from_toml("", &["learner.nope=1".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["iterations=1".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["actor.execute=99".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["actor.sample_steps=10".into()], "t").is_ok());
        assert!(RunConfig::from_toml("", &["actor.sample_steps=999".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["actor.sample_eta=1.5".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["learner.bc_ema=1.0".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["learner.bc_action_weight=0".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["learner.bc_action_weight=10".into()], "t").is_ok());
        assert!(RunConfig::from_toml("", &["dpail.threads=0".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["dpail.action_weight=0".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["dpail.action_weight=-1".into()], "t").is_err());
        let weighted = RunConfig::from_toml("", &["dpail.action_weight=10".into()], "t");
        assert_eq!(weighted.unwrap().dpail.action_weight, 10.0);
        let space = RunConfig::from_toml("", &["dpail.error_space=\"prediction\"".into()], "t");
        assert_eq!(
            space.unwrap().dpail.error_space,
            dpail_algo::ErrorSpace::Prediction
        );
        assert!(RunConfig::from_toml("", &["dpail.error_space=\"x0\"".into()], "t").is_err());
        assert!(RunConfig::from_toml("", &["dpail.generated_median_arg=-1".into()], "t").is_err());
        let adaptive = RunConfig::from_toml("", &["dpail.generated_median_arg=2".into()], "t");
        assert_eq!(adaptive.unwrap().dpail.generated_median_arg, 2.0);
        for bad in ["1.0", "-0.1", "nan"] {
            let set = format!("dpail.eval_ema={bad}");
            assert!(RunConfig::from_toml("", &[set], "t").is_err(), "{bad}");
        }
        for bad in ["0.5", "-1", "nan"] {
            let set = format!("dpail.generated_kappa_range={bad}");
            assert!(RunConfig::from_toml("", &[set], "t").is_err(), "{bad}");
        }
        for bad in ["hidden=0", "layers=0", "steps=1", "reward_draws=0"] {
            let set = format!("diffusion_discriminator.{bad}");
            assert!(RunConfig::from_toml("", &[set], "t").is_err(), "{bad}");
        }
        // InfoGAIL: codes needed, no warm start (the expert's pairs have no code), λ ≥ 0.
        let info = |extra: &[&str]| {
            let mut set = vec![
                "learner.method=\"infogail\"".to_string(),
                "actor.subtrajectory_len=256".to_string(),
                "learner.warm_start_steps=0".to_string(),
                "gaussian.latent_codes=8".to_string(),
            ];
            set.extend(extra.iter().map(|s| s.to_string()));
            RunConfig::from_toml("", &set, "t")
        };
        assert_eq!(info(&[]).unwrap().gaussian_shape().latent_codes, 8);
        for bad in [
            "gaussian.latent_codes=0",
            "gaussian.latent_codes=1",
            "learner.warm_start_steps=10",
            "gail.info_weight=-0.1",
            "gail.posterior_hidden=0",
        ] {
            assert!(info(&[bad]).is_err(), "{bad}");
        }
        let round = RunConfig::from_toml(&cfg.to_toml(), &[], "t").unwrap();
        assert_eq!(round, cfg);
    }

    /// Every task config in `configs/` loads and validates, as it is and with each online
    /// Gaussian method selected (their sections hold the paper's settings: GAIL's reward is
    /// the penalty on the mazes and the survival bonus on MuJoCo).
    #[test]
    fn every_task_config_loads_with_each_method() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let name = path.display().to_string();
            let cfg =
                RunConfig::from_toml(&text, &[], &name).unwrap_or_else(|e| panic!("{name}: {e}"));
            let maze = cfg.env().starts_with("maze2d");
            let want = if maze {
                GailReward::Penalty
            } else {
                GailReward::Survival
            };
            assert_eq!(cfg.gail.reward, want, "{name}");
            for method in ["asaf", "gail", "infogail", "drail", "diffail"] {
                let set = [
                    format!("learner.method=\"{method}\""),
                    "actor.subtrajectory_len=256".to_string(),
                    "learner.warm_start_steps=0".to_string(),
                ];
                let cfg = RunConfig::from_toml(&text, &set, &name)
                    .unwrap_or_else(|e| panic!("{name} with {method}: {e}"));
                assert_eq!(cfg.learner.method.is_gail_like(), method != "asaf");
                // Only InfoGAIL's policy takes the configs' 8 codes.
                let codes = if method == "infogail" { 8 } else { 0 };
                assert_eq!(cfg.gaussian_shape().latent_codes, codes, "{name} {method}");
            }
            seen += 1;
        }
        assert!(seen >= 8, "{seen} configs in {}", dir.display());
    }
}
