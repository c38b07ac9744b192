//! gym v3 MuJoCo locomotion (HalfCheetah, Walker2d, Ant) with the x (and y) position kept in
//! the observation, and the multi-modal rewards of the DPAIL paper: one reward per mode
//! (run +x / −x, for Ant also ±y; AntGoal: reach one of 8 goals at radius 20).
//!
//! Dynamics come from gym's own MJCF files (embedded at build time from the gymnasium wheel);
//! rewards, termination and reset noise follow gym 0.23's v3 classes.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

use super::{Env, EnvError, EnvSpec, Info, RawSim, SimState, Step, check_action, check_len};

const HALF_CHEETAH_XML: &str =
    include_str!(concat!(env!("DPAIL_EMBEDDED_ASSETS"), "/half_cheetah.xml"));
const WALKER2D_XML: &str = include_str!(concat!(env!("DPAIL_EMBEDDED_ASSETS"), "/walker2d.xml"));
const ANT_XML: &str = include_str!(concat!(env!("DPAIL_EMBEDDED_ASSETS"), "/ant.xml"));

/// AntGoal's goal radius and success threshold (DPAIL's MultimodalAntGoal).
pub const ANTGOAL_RADIUS: f64 = 20.0;
pub const ANTGOAL_SUCCESS: f64 = 0.5;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocomotionKind {
    HalfCheetah,
    Walker2d,
    Ant,
    AntGoal,
}

impl LocomotionKind {
    /// The kind of a locomotion environment's name (`"ant-v3"`, …); `None` for any other name.
    pub fn by_name(name: &str) -> Option<Self> {
        [Self::HalfCheetah, Self::Walker2d, Self::Ant, Self::AntGoal]
            .into_iter()
            .find(|k| k.env_name() == name)
    }

    /// Where the body is on the ground in a state whose observation (or qpos) begins with
    /// `obs`: the Ant's x–y; the planar walkers' x, with y 0 (their qpos[1] is the height).
    pub fn ground_position(self, obs: &[f64]) -> [f64; 2] {
        if self.is_ant() {
            [obs[0], obs[1]]
        } else {
            [obs[0], 0.0]
        }
    }

    /// The unit direction a running mode is paid to move in (+x, −x, then for Ant +y, −y);
    /// `None` for AntGoal, whose modes are goals ([`antgoal_goals`]), and for modes out of range.
    pub fn mode_direction(self, mode: usize) -> Option<[f64; 2]> {
        const DIRECTIONS: [[f64; 2]; 4] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];
        match self {
            Self::AntGoal => None,
            _ if mode < self.num_modes() => Some(DIRECTIONS[mode]),
            _ => None,
        }
    }

    pub fn env_name(self) -> &'static str {
        match self {
            Self::HalfCheetah => "halfcheetah-v3",
            Self::Walker2d => "walker2d-v3",
            Self::Ant => "ant-v3",
            Self::AntGoal => "antgoal-v3",
        }
    }
    pub(crate) fn xml(self) -> &'static str {
        match self {
            Self::HalfCheetah => HALF_CHEETAH_XML,
            Self::Walker2d => WALKER2D_XML,
            Self::Ant | Self::AntGoal => ANT_XML,
        }
    }
    fn frame_skip(self) -> usize {
        match self {
            Self::Walker2d => 4,
            _ => 5,
        }
    }
    pub fn num_modes(self) -> usize {
        match self {
            Self::HalfCheetah | Self::Walker2d => 2,
            Self::Ant => 4,
            Self::AntGoal => 8,
        }
    }
    fn ctrl_cost_weight(self) -> f64 {
        match self {
            Self::HalfCheetah => 0.1,
            Self::Walker2d => 1e-3,
            Self::Ant | Self::AntGoal => 0.5,
        }
    }
    fn is_ant(self) -> bool {
        matches!(self, Self::Ant | Self::AntGoal)
    }

    /// The torso's angle from upright (rad) in a state whose qpos begins with `qpos`: the
    /// Ant's free joint holds x, y, z and the orientation quaternion (w, x, y, z), so the angle
    /// between the torso's z axis and the world's is acos(1 − 2(x² + y²)/|q|²); the planar
    /// walkers' root pitch is qpos[2].
    pub fn tilt(self, qpos: &[f64]) -> f64 {
        if self.is_ant() {
            let (w, x, y, z) = (qpos[3], qpos[4], qpos[5], qpos[6]);
            let n2 = (w * w + x * x + y * y + z * z).max(1e-24);
            (1.0 - 2.0 * (x * x + y * y) / n2).clamp(-1.0, 1.0).acos()
        } else {
            qpos[2].abs()
        }
    }
}

/// The 8 AntGoal goals in DPAIL's order: +x, +y, −x, −y, then the diagonals ++, −+, −−, +−.
pub fn antgoal_goals() -> [[f64; 2]; 8] {
    let r = ANTGOAL_RADIUS;
    let d = r / std::f64::consts::SQRT_2;
    [
        [r, 0.0],
        [0.0, r],
        [-r, 0.0],
        [0.0, -r],
        [d, d],
        [-d, d],
        [-d, -d],
        [d, -d],
    ]
}

pub struct Locomotion {
    kind: LocomotionKind,
    mode: usize,
    spec: EnvSpec,
    sim: RawSim,
    torso: usize,
    rng: ChaCha8Rng,
    elapsed: usize,
    done: bool,
    /// Ant contact cost: gym 0.23 + mujoco-py 2.x never fills cfrc_ext, so its contact cost is
    /// 0 (what DPAIL trained with); `true` computes it as gymnasium does.
    pub contact_forces: bool,
}

impl Locomotion {
    pub fn new(kind: LocomotionKind, mode: usize) -> Result<Self, EnvError> {
        if mode >= kind.num_modes() {
            return Err(EnvError::BadMode {
                env: kind.env_name().into(),
                mode,
                num_modes: kind.num_modes(),
            });
        }
        let sim = RawSim::from_xml(kind.xml())?;
        let torso = sim
            .body_id("torso")
            .ok_or_else(|| EnvError::Mujoco("model has no body 'torso'".into()))?;
        let spec = EnvSpec {
            name: kind.env_name().into(),
            obs_dim: sim.nq() + sim.nv(),
            act_dim: sim.nu(),
            act_low: -1.0,
            act_high: 1.0,
            dt: sim.timestep() * kind.frame_skip() as f64,
            max_episode_steps: 1000,
            num_modes: kind.num_modes(),
        };
        let mut env = Self {
            kind,
            mode,
            spec,
            sim,
            torso,
            rng: ChaCha8Rng::seed_from_u64(0),
            elapsed: 0,
            done: false,
            contact_forces: false,
        };
        env.reset(Some(0));
        Ok(env)
    }

    pub fn kind(&self) -> LocomotionKind {
        self.kind
    }

    fn xy(&self) -> [f64; 2] {
        if self.kind.is_ant() {
            let p = self.sim.body_xpos(self.torso);
            [p[0], p[1]]
        } else {
            [self.sim.qpos()[0], 0.0]
        }
    }

    fn healthy(&self) -> bool {
        let q = self.sim.qpos();
        match self.kind {
            LocomotionKind::HalfCheetah => true,
            LocomotionKind::Walker2d => q[1] > 0.8 && q[1] < 2.0 && q[2] > -1.0 && q[2] < 1.0,
            LocomotionKind::Ant | LocomotionKind::AntGoal => {
                let finite = q.iter().chain(self.sim.qvel()).all(|v| v.is_finite());
                finite && (0.2..=1.0).contains(&q[2])
            }
        }
    }

    fn contact_cost(&mut self) -> f64 {
        if !self.contact_forces {
            return 0.0;
        }
        self.sim.rne_post_constraint();
        5e-4 * self
            .sim
            .cfrc_ext()
            .iter()
            .flatten()
            .map(|f| f.clamp(-1.0, 1.0).powi(2))
            .sum::<f64>()
    }
}

impl Env for Locomotion {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let (nq, nv) = (self.sim.nq(), self.sim.nv());
        let init = self.sim.init_qpos().to_vec();
        let (qpos, qvel): (Vec<f64>, Vec<f64>) = match self.kind {
            LocomotionKind::Walker2d => {
                let u = Uniform::new_inclusive(-5e-3, 5e-3).expect("valid range");
                (
                    init.iter().map(|q| q + u.sample(&mut self.rng)).collect(),
                    (0..nv).map(|_| u.sample(&mut self.rng)).collect(),
                )
            }
            _ => {
                let u = Uniform::new_inclusive(-0.1, 0.1).expect("valid range");
                let n = Normal::new(0.0, 1.0).expect("valid std");
                let qpos = init.iter().map(|q| q + u.sample(&mut self.rng)).collect();
                (
                    qpos,
                    (0..nv).map(|_| 0.1 * n.sample(&mut self.rng)).collect(),
                )
            }
        };
        debug_assert_eq!(qpos.len(), nq);
        self.sim.set_qpos_qvel(&qpos, &qvel);
        self.elapsed = 0;
        self.done = false;
        self.observation()
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        check_action(&self.spec, action)?;
        if self.done {
            return Err(EnvError::EpisodeOver);
        }
        let xy_before = self.xy();
        // gym passes the action to MuJoCo unclipped (MuJoCo clamps to ctrlrange) and charges
        // the control cost on the unclipped action.
        self.sim.step(action, self.kind.frame_skip());
        self.elapsed += 1;
        let xy_after = self.xy();
        let dt = self.spec.dt;
        let vel = [
            (xy_after[0] - xy_before[0]) / dt,
            (xy_after[1] - xy_before[1]) / dt,
        ];
        let ctrl_cost = self.kind.ctrl_cost_weight() * action.iter().map(|a| a * a).sum::<f64>();
        let healthy = self.healthy();
        let contact_cost = if self.kind.is_ant() {
            self.contact_cost()
        } else {
            0.0
        };
        // v3: the healthy reward is paid whenever termination on unhealthiness is on, even on
        // the terminating step.
        let healthy_reward = match self.kind {
            LocomotionKind::HalfCheetah => 0.0,
            _ => 1.0,
        };
        let mut goal_distances = Vec::new();
        let mut success = false;
        let mode_progress: Vec<f64> = match self.kind {
            LocomotionKind::HalfCheetah | LocomotionKind::Walker2d => vec![vel[0], -vel[0]],
            LocomotionKind::Ant => vec![vel[0], -vel[0], vel[1], -vel[1]],
            LocomotionKind::AntGoal => {
                let dist = |p: [f64; 2], g: [f64; 2]| {
                    ((p[0] - g[0]).powi(2) + (p[1] - g[1]).powi(2)).sqrt()
                };
                let goals = antgoal_goals();
                goal_distances = goals.iter().map(|&g| dist(xy_after, g)).collect();
                success = goal_distances[self.mode] < ANTGOAL_SUCCESS;
                goals
                    .iter()
                    .map(|&g| 10.0 * (dist(xy_before, g) - dist(xy_after, g)))
                    .collect()
            }
        };
        let mode_rewards: Vec<f64> = mode_progress
            .iter()
            .map(|p| p + healthy_reward - ctrl_cost - contact_cost)
            .collect();
        // AntGoal's episode goes on at its goal, as the authors' MultimodalAntGoal does: their
        // expert buffers walk there and stay for the rest of the 1000 steps, and their
        // evaluation sums the progress over the whole episode (leaving the goal costs it).
        let terminated = !healthy;
        let truncated = !terminated && self.elapsed >= self.spec.max_episode_steps;
        self.done = terminated || truncated;
        Ok(Step {
            obs: self.observation(),
            reward: mode_rewards[self.mode],
            terminated,
            truncated,
            info: Info {
                mode_rewards,
                mode_progress,
                goal_distances,
                success,
                tilt: self.kind.tilt(self.sim.qpos()),
                xy: xy_after,
            },
        })
    }

    fn observation(&self) -> Vec<f64> {
        let mut obs = self.sim.qpos().to_vec();
        match self.kind {
            LocomotionKind::Walker2d => {
                obs.extend(self.sim.qvel().iter().map(|v| v.clamp(-10.0, 10.0)))
            }
            _ => obs.extend_from_slice(self.sim.qvel()),
        }
        obs
    }

    fn state(&self) -> SimState {
        SimState {
            mujoco: self.sim.mujoco_state(),
            elapsed_steps: self.elapsed,
        }
    }

    fn set_state(&mut self, state: &SimState) -> Result<(), EnvError> {
        self.sim.set_mujoco_state(&state.mujoco)?;
        self.elapsed = state.elapsed_steps;
        self.done = false;
        Ok(())
    }

    fn set_qpos_qvel(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), EnvError> {
        check_len(&format!("{} qpos", self.spec.name), self.sim.nq(), qpos)?;
        check_len(&format!("{} qvel", self.spec.name), self.sim.nv(), qvel)?;
        self.sim.set_qpos_qvel(qpos, qvel);
        self.elapsed = 0;
        self.done = false;
        Ok(())
    }

    fn mode(&self) -> usize {
        self.mode
    }
}
