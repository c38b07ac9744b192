//! Several environments stepped together, with automatic reset, as the actor drives them.

use super::{Env, EnvError, EnvSpec, Step, make};

/// One step of every environment. Where an episode ended, `steps[i]` holds its last transition
/// (terminal observation included) and `obs[i]` the first observation of the next episode.
#[derive(Clone, Debug)]
pub struct VecStep {
    pub obs: Vec<Vec<f64>>,
    pub steps: Vec<Step>,
}

pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    obs: Vec<Vec<f64>>,
    spec: EnvSpec,
}

impl VecEnv {
    /// `n` copies of a named environment with the same reward mode.
    pub fn new(name: &str, mode: Option<usize>, n: usize) -> Result<Self, EnvError> {
        let envs = (0..n)
            .map(|_| make(name, mode))
            .collect::<Result<Vec<_>, _>>()?;
        Self::from_envs(envs)
    }

    pub fn from_envs(envs: Vec<Box<dyn Env>>) -> Result<Self, EnvError> {
        let spec = envs.first().map(|e| e.spec().clone()).ok_or_else(|| {
            EnvError::Mujoco("a vector of environments needs at least one".into())
        })?;
        if let Some(e) = envs.iter().find(|e| e.spec() != &spec) {
            return Err(EnvError::UnknownEnv(format!(
                "{} mixed with {} in one vector",
                e.spec().name,
                spec.name
            )));
        }
        let obs = envs.iter().map(|e| e.observation()).collect();
        Ok(Self { envs, obs, spec })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    pub fn envs(&self) -> &[Box<dyn Env>] {
        &self.envs
    }
    pub fn envs_mut(&mut self) -> &mut [Box<dyn Env>] {
        &mut self.envs
    }
    /// The current observation of each environment.
    pub fn obs(&self) -> &[Vec<f64>] {
        &self.obs
    }

    /// Resets environment `i` with seed `seed + i` (so a vector is reproducible from one seed).
    pub fn reset(&mut self, seed: u64) -> Vec<Vec<f64>> {
        for (i, env) in self.envs.iter_mut().enumerate() {
            self.obs[i] = env.reset(Some(seed.wrapping_add(i as u64)));
        }
        self.obs.clone()
    }

    /// Steps every environment with its action; finished episodes reset with their env's own
    /// noise stream, so the whole vector stays a function of the first seed.
    pub fn step(&mut self, actions: &[Vec<f64>]) -> Result<VecStep, EnvError> {
        if actions.len() != self.envs.len() {
            return Err(EnvError::WrongSize {
                what: "vector of actions".into(),
                expected: self.envs.len(),
                got: actions.len(),
            });
        }
        let mut steps = Vec::with_capacity(self.envs.len());
        for ((env, action), obs) in self.envs.iter_mut().zip(actions).zip(self.obs.iter_mut()) {
            let step = env.step(action)?;
            *obs = if step.done() {
                env.reset(None)
            } else {
                step.obs.clone()
            };
            steps.push(step);
        }
        Ok(VecStep {
            obs: self.obs.clone(),
            steps,
        })
    }
}
