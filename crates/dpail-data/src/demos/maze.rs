//! D4RL's Maze2d expert, reimplemented: a grid plan by hard Q-iteration and a PD controller
//! that follows jittered waypoints (d4rl/pointmaze/waypoint_controller.py, q_iteration.py).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, DatasetMeta, Episode};
use dpail_env::{Env, EnvError, Maze2d, MazeLayout};

/// gridcraft's moves as (Δrow, Δcol), in its action order; ties go to the lowest index.
const MOVES: [(i64, i64); 5] = [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)];
const Q_ITERATIONS: usize = 50;
const DISCOUNT: f64 = 0.99;
const MAX_PLAN_STEPS: usize = 100;

#[derive(Clone, Debug)]
pub struct WaypointController {
    layout: MazeLayout,
    pub p_gain: f64,
    pub d_gain: f64,
    pub solve_thresh: f64,
    pub vel_thresh: f64,
    rng: ChaCha8Rng,
    target: Option<[i64; 2]>,
    waypoints: Vec<[f64; 2]>,
    waypoint_idx: usize,
    prev_loc: [f64; 2],
}

fn gridify(p: [f64; 2]) -> [i64; 2] {
    [p[0].round() as i64, p[1].round() as i64]
}

fn norm(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl WaypointController {
    /// D4RL's defaults: p 10, d −1, thresholds 0.1. `seed` drives the waypoint jitter.
    pub fn new(layout: MazeLayout, seed: u64) -> Self {
        Self {
            layout,
            p_gain: 10.0,
            d_gain: -1.0,
            solve_thresh: 0.1,
            vel_thresh: 0.1,
            rng: ChaCha8Rng::seed_from_u64(seed),
            target: None,
            waypoints: Vec::new(),
            waypoint_idx: 0,
            prev_loc: [0.0; 2],
        }
    }

    pub fn waypoints(&self) -> &[[f64; 2]] {
        &self.waypoints
    }

    fn free(&self, c: [i64; 2]) -> bool {
        c[0] >= 0 && c[1] >= 0 && !self.layout.is_wall(c[0] as usize, c[1] as usize)
    }

    fn next_cell(&self, c: [i64; 2], a: usize) -> [i64; 2] {
        let n = [c[0] + MOVES[a].0, c[1] + MOVES[a].1];
        if self.free(n) { n } else { c }
    }

    /// Q-values of every cell for reaching `target`: Q(s,a) = R(s) + γ·max Q(s',·), R = 1 at
    /// the target, 50 sweeps (so only paths under 50 cells are told apart).
    fn q_values(&self, target: [i64; 2]) -> Vec<[f64; 5]> {
        let (h, w) = (self.layout.height(), self.layout.width());
        let idx = |c: [i64; 2]| c[0] as usize * w + c[1] as usize;
        let mut q = vec![[0.0f64; 5]; h * w];
        for _ in 0..Q_ITERATIONS {
            let v: Vec<f64> = q
                .iter()
                .map(|r| r.iter().cloned().fold(f64::MIN, f64::max))
                .collect();
            let mut next = vec![[0.0f64; 5]; h * w];
            for i in 0..h as i64 {
                for j in 0..w as i64 {
                    let c = [i, j];
                    let r = if c == target { 1.0 } else { 0.0 };
                    for (a, slot) in next[idx(c)].iter_mut().enumerate() {
                        *slot = r + DISCOUNT * v[idx(self.next_cell(c, a))];
                    }
                }
            }
            q = next;
        }
        q
    }

    fn plan(&mut self, loc: [f64; 2], target: [i64; 2]) {
        let w = self.layout.width();
        let q = self.q_values(target);
        let start = gridify(loc);
        let mut s = start;
        self.waypoints.clear();
        for _ in 0..MAX_PLAN_STEPS {
            let row = &q[s[0] as usize * w + s[1] as usize];
            // First index of the maximum, as numpy's argmax.
            let a = (0..5).fold(0, |best, a| if row[a] > row[best] { a } else { best });
            let n = self.next_cell(s, a);
            let mut wp = [n[0] as f64, n[1] as f64];
            if n != target {
                wp[0] -= self.rng.random::<f64>() * 0.2;
                wp[1] -= self.rng.random::<f64>() * 0.2;
            }
            self.waypoints.push(wp);
            s = n;
            if n == target {
                break;
            }
        }
        self.target = Some(target);
        self.waypoint_idx = 0;
        self.prev_loc = [start[0] as f64, start[1] as f64];
    }

    /// The PD action toward the current waypoint, clipped to [-1, 1]; re-plans when the
    /// (gridified) target changes.
    pub fn action(&mut self, loc: [f64; 2], vel: [f64; 2], target: [f64; 2]) -> [f64; 2] {
        let t = gridify(target);
        if self.target != Some(t) {
            self.plan(loc, t);
        }
        let t = [t[0] as f64, t[1] as f64];
        let dist = norm(loc, t);
        let vel_norm = norm(self.prev_loc, loc);
        let not_solved = dist >= self.solve_thresh || vel_norm >= self.vel_thresh;
        let next = if not_solved {
            self.waypoints[self.waypoint_idx.min(self.waypoints.len() - 1)]
        } else {
            t
        };
        let act = [
            self.p_gain * (next[0] - loc[0]) + self.d_gain * vel[0],
            self.p_gain * (next[1] - loc[1]) + self.d_gain * vel[1],
        ];
        if not_solved && norm(loc, next) < self.solve_thresh && vel_norm < self.vel_thresh {
            self.waypoint_idx = (self.waypoint_idx + 1).min(self.waypoints.len() - 1);
        }
        self.prev_loc = loc;
        [act[0].clamp(-1.0, 1.0), act[1].clamp(-1.0, 1.0)]
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MazeDemoConfig {
    pub env: String,
    /// Episodes in all, spread evenly over the goals (episode e goes to goal e mod #goals).
    pub episodes: usize,
    pub seed: u64,
    /// Std of Gaussian noise added to the controller's action (D4RL's `--noisy` uses 0.5).
    pub action_noise: f64,
    /// With `action_noise`: record the controller's own action at each (perturbed) state
    /// instead of the noisy one executed (DART-style noise injection: the demonstrations
    /// then show how the expert recovers from states off its path). D4RL records the noisy
    /// action (false).
    pub record_expert_action: bool,
    /// Attempts per episode before giving up when the controller ends at another goal or times out.
    pub max_attempts: usize,
}

impl Default for MazeDemoConfig {
    fn default() -> Self {
        Self {
            env: "maze2d-medium-v1".into(),
            episodes: 15,
            seed: 0,
            action_noise: 0.0,
            record_expert_action: false,
            max_attempts: 20,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("'{0}' is not a maze (expected maze2d-medium-v1 or maze2d-large-v1)")]
    NotAMaze(String),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(
        "episode {episode} toward goal {goal}: the controller failed {attempts} times in a row"
    )]
    Unreachable {
        episode: usize,
        goal: usize,
        attempts: usize,
    },
}

/// One controller episode from a fresh reset toward goal `goal`, executing the controller's
/// action plus N(0, `action_noise`²) and recording the executed action, or the controller's
/// own with `record_expert_action`. Returns the episode and whether it ended within the
/// success radius of that goal.
pub fn controller_episode(
    env: &mut Maze2d,
    goal: usize,
    seed: u64,
    action_noise: f64,
    record_expert_action: bool,
) -> Result<(Episode, bool), EnvError> {
    let layout = env.layout().clone();
    let target = [layout.goals[goal][0] as f64, layout.goals[goal][1] as f64];
    let mut ctrl = WaypointController::new(layout, seed ^ 0x5eed_c0de);
    let mut noise_rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let noise = Normal::new(0.0, action_noise.max(0.0)).expect("non-negative std");
    let mut obs = env.reset(Some(seed));
    let mut ep = Episode::new(goal, seed);
    loop {
        let expert = ctrl.action([obs[0], obs[1]], [obs[2], obs[3]], target);
        let mut a = expert;
        if action_noise > 0.0 {
            for x in &mut a {
                *x = (*x + noise.sample(&mut noise_rng)).clamp(-1.0, 1.0);
            }
        }
        let step = env.step(&a)?;
        let recorded = if record_expert_action { &expert } else { &a };
        ep.push(&obs, recorded, step.reward, &step.obs);
        obs = step.obs.clone();
        if step.done() {
            ep.terminated = step.terminated;
            ep.truncated = step.truncated;
            let reached =
                step.terminated && step.info.goal_distances[goal] <= dpail_env::maze::GOAL_RADIUS;
            return Ok((ep, reached));
        }
    }
}

/// Expert demonstrations from the start cell to each goal in turn, reproducible from `seed`.
pub fn generate_maze_demos(
    cfg: &MazeDemoConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<Dataset, DemoError> {
    let layout =
        MazeLayout::by_name(&cfg.env).ok_or_else(|| DemoError::NotAMaze(cfg.env.clone()))?;
    let n_goals = layout.goals.len();
    let mut env = Maze2d::new(layout)?;
    let mut episodes = Vec::with_capacity(cfg.episodes);
    for e in 0..cfg.episodes {
        let goal = e % n_goals;
        let mut done = None;
        for attempt in 0..cfg.max_attempts {
            // One seed per (run seed, episode, attempt), so episodes do not depend on each other.
            let seed = cfg
                .seed
                .wrapping_mul(1_000_003)
                .wrapping_add((e as u64) << 16)
                .wrapping_add(attempt as u64);
            let (ep, reached) = controller_episode(
                &mut env,
                goal,
                seed,
                cfg.action_noise,
                cfg.record_expert_action,
            )?;
            if reached {
                done = Some(ep);
                break;
            }
            tracing::warn!(
                episode = e,
                goal,
                attempt,
                "controller missed its goal; retrying with a new seed"
            );
        }
        episodes.push(done.ok_or(DemoError::Unreachable {
            episode: e,
            goal,
            attempts: cfg.max_attempts,
        })?);
        progress(e + 1, cfg.episodes);
    }
    let spec = env.spec().clone();
    Ok(Dataset {
        meta: DatasetMeta {
            env: cfg.env.clone(),
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            seed: cfg.seed,
            generator: "d4rl-waypoint-controller".into(),
            dpail_version: env!("CARGO_PKG_VERSION").into(),
            params: serde_json::to_value(cfg).expect("config serialises"),
        },
        episodes,
    })
}
