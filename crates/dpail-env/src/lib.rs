//! The environment suite: D4RL Maze2d in the paper's multi-goal form and gym v3 MuJoCo
//! locomotion with one reward per mode, behind a Gymnasium-like [`Env`] trait.
//!
//! Every environment is simulated by MuJoCo through mujoco-rs. Observations and actions are
//! `f64` here, as MuJoCo computes them; the model side converts to `f32`.

mod locomotion;
pub mod maze;
mod sim;
mod vec;

pub use locomotion::{ANTGOAL_SUCCESS, Locomotion, LocomotionKind, antgoal_goals};
pub use maze::{Maze2d, MazeLayout};
pub use sim::{RawSim, SimState};
pub use vec::{VecEnv, VecStep};

use serde::{Deserialize, Serialize};

/// Names accepted by [`make`], in the order `dpail env list` prints them.
pub const ENV_NAMES: &[&str] = &[
    "maze2d-medium-v1",
    "maze2d-large-v1",
    "halfcheetah-v3",
    "walker2d-v3",
    "ant-v3",
    "antgoal-v3",
];

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment '{0}' (known: {known})", known = ENV_NAMES.join(", "))]
    UnknownEnv(String),
    #[error("{env}: mode {mode} out of range (the environment has {num_modes} modes)")]
    BadMode {
        env: String,
        mode: usize,
        num_modes: usize,
    },
    #[error("{what}: expected {expected} values, got {got}")]
    WrongSize {
        what: String,
        expected: usize,
        got: usize,
    },
    #[error("{what} holds a non-finite value")]
    NonFinite { what: String },
    #[error("step() called on a finished episode; call reset() first")]
    EpisodeOver,
    #[error("MuJoCo: {0}")]
    Mujoco(String),
}

/// What an environment looks like from outside.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub name: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Action bounds per dimension (all these environments use [-1, 1]).
    pub act_low: f64,
    pub act_high: f64,
    /// Simulated seconds per environment step (timestep × frame skip).
    pub dt: f64,
    pub max_episode_steps: usize,
    /// Locomotion: reward modes (directions or goals); mazes: number of goals.
    pub num_modes: usize,
}

/// Per-step extras: what evaluation needs to tell modes apart.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Info {
    /// Locomotion: the reward this step would have under each mode.
    pub mode_rewards: Vec<f64>,
    /// Locomotion: the progress term of each mode's reward (signed velocity along the mode's
    /// direction, or 10·Δdistance for goals): the quantity the authors' expert scores sum.
    pub mode_progress: Vec<f64>,
    /// Mazes and AntGoal: distance from the agent's x–y position to every goal.
    pub goal_distances: Vec<f64>,
    /// A goal was reached (mazes: within 0.25 of any goal; AntGoal: within 0.5 of the goal).
    pub success: bool,
    /// Locomotion: the torso's angle from upright after the step (rad): for the Ant, the angle
    /// between its z axis and the world's; for the planar walkers, the root's |pitch|. 0 for
    /// the mazes.
    pub tilt: f64,
    /// The agent's x–y position after the step (torso for Ant, root for planar walkers with y = 0).
    pub xy: [f64; 2],
}

/// The result of one [`Env::step`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A Gymnasium-like environment. Deterministic: the same seed gives the same reset, and the
/// same state and actions give the same steps.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;
    /// Starts an episode. `Some(seed)` reseeds the reset noise; `None` continues its stream.
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64>;
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError>;
    /// The current observation, without stepping.
    fn observation(&self) -> Vec<f64>;
    /// The full simulator state, enough to replay exactly from here.
    fn state(&self) -> SimState;
    fn set_state(&mut self, state: &SimState) -> Result<(), EnvError>;
    /// Puts the simulator at (qpos, qvel) with a fresh episode clock, for replays and checks.
    fn set_qpos_qvel(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), EnvError>;
    /// The mode that selects the reward (0 for mazes).
    fn mode(&self) -> usize;
}

/// Builds an environment by name. `mode` selects the reward of multi-modal locomotion tasks
/// (default 0); mazes have one reward for all goals and accept only mode 0 or none.
pub fn make(name: &str, mode: Option<usize>) -> Result<Box<dyn Env>, EnvError> {
    let env: Box<dyn Env> = match name {
        "maze2d-medium-v1" => Box::new(Maze2d::new(MazeLayout::medium())?),
        "maze2d-large-v1" => Box::new(Maze2d::new(MazeLayout::large())?),
        "halfcheetah-v3" => Box::new(Locomotion::new(
            LocomotionKind::HalfCheetah,
            mode.unwrap_or(0),
        )?),
        "walker2d-v3" => Box::new(Locomotion::new(
            LocomotionKind::Walker2d,
            mode.unwrap_or(0),
        )?),
        "ant-v3" => Box::new(Locomotion::new(LocomotionKind::Ant, mode.unwrap_or(0))?),
        "antgoal-v3" => Box::new(Locomotion::new(LocomotionKind::AntGoal, mode.unwrap_or(0))?),
        other => return Err(EnvError::UnknownEnv(other.to_string())),
    };
    if name.starts_with("maze2d") && mode.unwrap_or(0) != 0 {
        return Err(EnvError::BadMode {
            env: name.to_string(),
            mode: mode.unwrap_or(0),
            num_modes: 1,
        });
    }
    Ok(env)
}

/// The spec of a named environment, without keeping the simulator.
pub fn spec_of(name: &str) -> Result<EnvSpec, EnvError> {
    make(name, None).map(|e| e.spec().clone())
}

pub(crate) fn check_action(spec: &EnvSpec, action: &[f64]) -> Result<(), EnvError> {
    if action.len() != spec.act_dim {
        return Err(EnvError::WrongSize {
            what: format!("{} action", spec.name),
            expected: spec.act_dim,
            got: action.len(),
        });
    }
    if action.iter().any(|a| !a.is_finite()) {
        return Err(EnvError::NonFinite {
            what: format!("{} action", spec.name),
        });
    }
    Ok(())
}

pub(crate) fn check_len(what: &str, expected: usize, values: &[f64]) -> Result<(), EnvError> {
    if values.len() != expected {
        return Err(EnvError::WrongSize {
            what: what.to_string(),
            expected,
            got: values.len(),
        });
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(EnvError::NonFinite {
            what: what.to_string(),
        });
    }
    Ok(())
}

/// A bare simulator of a named environment's MuJoCo model (for benchmarks and checks).
pub fn raw_sim_of(name: &str) -> Result<RawSim, EnvError> {
    if let Some(layout) = MazeLayout::by_name(name) {
        return RawSim::from_xml(&layout.mjcf());
    }
    let kind =
        LocomotionKind::by_name(name).ok_or_else(|| EnvError::UnknownEnv(name.to_string()))?;
    RawSim::from_xml(kind.xml())
}

/// Sends MuJoCo's own messages to `tracing` (target `mujoco`) instead of straight to stderr.
/// Deprecation notices (gym's half_cheetah.xml triggers one on every load) go to debug; other
/// warnings (unstable simulation, …) stay warnings.
///
/// Call once at start-up, before any thread loads a model or steps a simulation; `dpail`'s
/// `main` does.
pub fn route_mujoco_logs() {
    use mujoco_rs::prelude::{MjLogMessage, MjtLogLevel, set_log_handler};
    fn handler(m: &MjLogMessage) {
        let text = m.subject().trim().to_string();
        match m.level() {
            MjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{text}"),
            MjtLogLevel::mjLOG_WARNING if text.contains("deprecated") => {
                tracing::debug!(target: "mujoco", "{text}")
            }
            MjtLogLevel::mjLOG_WARNING => tracing::warn!(target: "mujoco", "{text}"),
            _ => tracing::debug!(target: "mujoco", "{text}"),
        }
    }
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: called at start-up, before any other thread uses MuJoCo (the documented
    // contract above); the handler only formats and logs, and never calls MuJoCo's error path.
    ONCE.call_once(|| unsafe { set_log_handler(handler) });
}
