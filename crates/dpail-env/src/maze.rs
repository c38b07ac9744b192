//! D4RL's Maze2d point mass in the multi-goal form the paper uses (DPAIL's
//! MultiGoalMaze2dMedium / MultiGoalMaze2dLarge).
//!
//! The MJCF is built at run time from the D4RL layout. Coordinates are D4RL's qpos frame: the
//! particle body sits at world (1.2, 1.2) and wall (i, j) is centred at world (i+1, j+1), so the
//! centre of cell (i, j) is qpos (i−0.2, j−0.2), and qpos (i, j) is 0.2 off-centre inside it.

use std::fmt::Write as _;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

use super::{Env, EnvError, EnvSpec, Info, RawSim, SimState, Step, check_action, check_len};

/// A maze: D4RL's layout string plus DPAIL's start, goals and episode length.
#[derive(Clone, Debug, PartialEq)]
pub struct MazeLayout {
    pub name: &'static str,
    /// Rows of `#` (wall) and `O`/`G` (free), first index = row = x.
    pub rows: Vec<&'static str>,
    pub start: [usize; 2],
    pub goals: Vec<[usize; 2]>,
    pub max_episode_steps: usize,
}

/// Success radius around every goal (DPAIL; D4RL's sparse reward uses 0.5).
pub const GOAL_RADIUS: f64 = 0.25;
/// D4RL clips the particle's velocity to ±5 before each step.
pub const VELOCITY_CLIP: f64 = 5.0;
const RESET_POS_NOISE: f64 = 0.1;
const RESET_VEL_STD: f64 = 0.1;

impl MazeLayout {
    pub fn medium() -> Self {
        Self {
            name: "maze2d-medium-v1",
            rows: vec![
                "########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#", "#OOO#OG#",
                "########",
            ],
            start: [1, 1],
            goals: vec![[1, 6], [6, 5], [6, 1]],
            max_episode_steps: 600,
        }
    }

    pub fn large() -> Self {
        Self {
            name: "maze2d-large-v1",
            rows: vec![
                "############",
                "#OOOO#OOOOO#",
                "#O##O#O#O#O#",
                "#OOOOOO#OOO#",
                "#O####O###O#",
                "#OO#O#OOOOO#",
                "##O#O#O#O###",
                "#OO#OOO#OGO#",
                "############",
            ],
            start: [1, 1],
            goals: vec![[1, 10], [3, 8], [7, 10], [5, 4], [7, 1]],
            max_episode_steps: 800,
        }
    }

    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "maze2d-medium-v1" => Some(Self::medium()),
            "maze2d-large-v1" => Some(Self::large()),
            _ => None,
        }
    }

    pub fn height(&self) -> usize {
        self.rows.len()
    }
    pub fn width(&self) -> usize {
        self.rows[0].len()
    }
    pub fn is_wall(&self, i: usize, j: usize) -> bool {
        self.rows
            .get(i)
            .and_then(|r| r.as_bytes().get(j))
            .is_none_or(|&c| c == b'#')
    }

    /// The MJCF of D4RL's `point_maze()`, minus textures and the visual-only target site.
    pub fn mjcf(&self) -> String {
        let mut walls = String::new();
        for i in 0..self.height() {
            for j in 0..self.width() {
                if self.is_wall(i, j) {
                    let _ = writeln!(
                        walls,
                        r#"    <geom name="wall_{i}_{j}" type="box" pos="{} {} 0" size="0.5 0.5 0.2" conaffinity="1" rgba="0.7 0.5 0.3 1"/>"#,
                        i as f64 + 1.0,
                        j as f64 + 1.0
                    );
                }
            }
        }
        format!(
            r#"<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <geom name="ground" type="plane" size="40 40 0.25" pos="0 0 -0.1" conaffinity="0" contype="1"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" contype="1" rgba="0.9 0.2 0.2 1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
{walls}  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"#
        )
    }
}

pub struct Maze2d {
    layout: MazeLayout,
    spec: EnvSpec,
    sim: RawSim,
    rng: ChaCha8Rng,
    elapsed: usize,
    done: bool,
}

impl Maze2d {
    pub fn new(layout: MazeLayout) -> Result<Self, EnvError> {
        let sim = RawSim::from_xml(&layout.mjcf())?;
        let spec = EnvSpec {
            name: layout.name.to_string(),
            obs_dim: 4,
            act_dim: 2,
            act_low: -1.0,
            act_high: 1.0,
            dt: sim.timestep(),
            max_episode_steps: layout.max_episode_steps,
            num_modes: layout.goals.len(),
        };
        let mut env = Self {
            layout,
            spec,
            sim,
            rng: ChaCha8Rng::seed_from_u64(0),
            elapsed: 0,
            done: false,
        };
        env.reset(Some(0));
        Ok(env)
    }

    pub fn layout(&self) -> &MazeLayout {
        &self.layout
    }

    pub fn goal_distances(&self) -> Vec<f64> {
        let q = self.sim.qpos();
        self.layout
            .goals
            .iter()
            .map(|g| ((q[0] - g[0] as f64).powi(2) + (q[1] - g[1] as f64).powi(2)).sqrt())
            .collect()
    }
}

impl Env for Maze2d {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let pos = Uniform::new_inclusive(-RESET_POS_NOISE, RESET_POS_NOISE).expect("valid range");
        let vel = Normal::new(0.0, RESET_VEL_STD).expect("valid std");
        let qpos = [
            self.layout.start[0] as f64 + pos.sample(&mut self.rng),
            self.layout.start[1] as f64 + pos.sample(&mut self.rng),
        ];
        let qvel = [vel.sample(&mut self.rng), vel.sample(&mut self.rng)];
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
        let ctrl: Vec<f64> = action.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
        for v in self.sim.qvel_mut() {
            *v = v.clamp(-VELOCITY_CLIP, VELOCITY_CLIP);
        }
        self.sim.step(&ctrl, 1);
        self.elapsed += 1;
        let goal_distances = self.goal_distances();
        let success = goal_distances.iter().any(|&d| d <= GOAL_RADIUS);
        let terminated = success;
        let truncated = !terminated && self.elapsed >= self.spec.max_episode_steps;
        self.done = terminated || truncated;
        let q = self.sim.qpos();
        Ok(Step {
            obs: self.observation(),
            reward: if success { 1.0 } else { 0.0 },
            terminated,
            truncated,
            info: Info {
                goal_distances,
                success,
                xy: [q[0], q[1]],
                ..Info::default()
            },
        })
    }

    fn observation(&self) -> Vec<f64> {
        let mut obs = self.sim.qpos().to_vec();
        obs.extend_from_slice(self.sim.qvel());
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
        check_len("maze2d qpos", 2, qpos)?;
        check_len("maze2d qvel", 2, qvel)?;
        self.sim.set_qpos_qvel(qpos, qvel);
        self.elapsed = 0;
        self.done = false;
        Ok(())
    }

    fn mode(&self) -> usize {
        0
    }
}

/// Goal index closest to an x–y point (the mode of a maze episode).
pub fn closest_goal(layout: &MazeLayout, xy: [f64; 2]) -> usize {
    let d = |g: &[usize; 2]| (xy[0] - g[0] as f64).powi(2) + (xy[1] - g[1] as f64).powi(2);
    (0..layout.goals.len())
        .min_by(|&a, &b| d(&layout.goals[a]).total_cmp(&d(&layout.goals[b])))
        .unwrap_or(0)
}
