//! SAC on a small continuous task (a point steered to a goal), and exact resumption.

use std::sync::atomic::AtomicBool;

use dpail_env::{Env, EnvError, EnvSpec, Info, SimState, Step};
use dpail_experts::sac::train::{self, ExpertRun, ExpertRunConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A point in the plane moved by 0.1 · action per step towards a goal drawn at reset;
/// observation [position, goal], reward −distance, 40 steps. A test helper, not a feature.
struct Point {
    spec: EnvSpec,
    rng: ChaCha8Rng,
    p: [f64; 2],
    g: [f64; 2],
    t: usize,
}

impl Point {
    fn new() -> Self {
        Self {
            spec: EnvSpec {
                name: "point".into(),
                obs_dim: 4,
                act_dim: 2,
                act_low: -1.0,
                act_high: 1.0,
                dt: 1.0,
                max_episode_steps: 40,
                num_modes: 1,
            },
            rng: ChaCha8Rng::seed_from_u64(0),
            p: [0.0; 2],
            g: [0.0; 2],
            t: 0,
        }
    }
}

impl Env for Point {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.p = [
            self.rng.random_range(-1.0..1.0),
            self.rng.random_range(-1.0..1.0),
        ];
        self.g = [
            self.rng.random_range(-1.0..1.0),
            self.rng.random_range(-1.0..1.0),
        ];
        self.t = 0;
        self.observation()
    }
    fn step(&mut self, a: &[f64]) -> Result<Step, EnvError> {
        for (p, a) in self.p.iter_mut().zip(a) {
            *p += 0.1 * a.clamp(-1.0, 1.0);
        }
        self.t += 1;
        let d = ((self.p[0] - self.g[0]).powi(2) + (self.p[1] - self.g[1]).powi(2)).sqrt();
        Ok(Step {
            obs: self.observation(),
            reward: -d,
            terminated: false,
            truncated: self.t >= 40,
            info: Info {
                mode_progress: vec![-d],
                ..Info::default()
            },
        })
    }
    fn observation(&self) -> Vec<f64> {
        vec![self.p[0], self.p[1], self.g[0], self.g[1]]
    }
    fn state(&self) -> SimState {
        SimState {
            mujoco: vec![self.p[0], self.p[1], self.g[0], self.g[1]],
            elapsed_steps: self.t,
        }
    }
    fn set_state(&mut self, s: &SimState) -> Result<(), EnvError> {
        self.p = [s.mujoco[0], s.mujoco[1]];
        self.g = [s.mujoco[2], s.mujoco[3]];
        self.t = s.elapsed_steps;
        Ok(())
    }
    fn set_qpos_qvel(&mut self, _: &[f64], _: &[f64]) -> Result<(), EnvError> {
        Ok(())
    }
    fn mode(&self) -> usize {
        0
    }
}

fn config(steps: u64) -> ExpertRunConfig {
    ExpertRunConfig::from_toml(
        &format!(
            "[expert]\nenv = \"halfcheetah-v3\"\nsteps = {steps}\nrandom_steps = 400\nsave_every = 400\n\
             eval_every = 1000\neval_episodes = 10\nreplay_capacity = 100000\n\
             [sac]\nhidden = [64, 64]\nbatch_size = 64\nlr = 1e-3\n"
        ),
        &[],
    )
    .unwrap()
}

fn point_run(cfg: ExpertRunConfig, dir: &std::path::Path) -> ExpertRun {
    ExpertRun::with_envs(cfg, dir, Box::new(Point::new()), Box::new(Point::new())).unwrap()
}

/// The deterministic actor of a trained run steers to the goal: its mean return over held-out
/// resets beats a fresh (untrained) actor's by a wide margin.
#[test]
fn sac_learns_to_reach_a_point() {
    let dir = tempfile::tempdir().unwrap();
    let mut run = point_run(config(4000), dir.path());
    let mut before = run.policy();
    let base = train::evaluate(&mut before, &mut Point::new(), 20).unwrap();
    run.train(&AtomicBool::new(false), &mut |_| {}).unwrap();
    let mut after = run.policy();
    let trained = train::evaluate(&mut after, &mut Point::new(), 20).unwrap();
    println!(
        "untrained {:.2}, trained {:.2}",
        base.return_mean, trained.return_mean
    );
    // Staying put averages about −0.77 a step here (−31 per episode); reaching the goal in a
    // few steps and holding it gives about −5.
    assert!(
        trained.return_mean > -12.0 && trained.return_mean > base.return_mean + 10.0,
        "untrained {:.2}, trained {:.2}",
        base.return_mean,
        trained.return_mean
    );
    // The run left its files: a checkpoint, metrics with every kind of line, the expert.
    let metrics = std::fs::read_to_string(dir.path().join(train::METRICS_FILE)).unwrap();
    for kind in ["episode", "update", "eval"] {
        assert!(
            metrics.contains(&format!("\"kind\":\"{kind}\"")),
            "no {kind} line"
        );
    }
    assert!(dir.path().join(train::CHECKPOINT_FILE).exists());
    let (loaded, _) =
        dpail_experts::ExpertPolicy::load(&dir.path().join(train::EXPERT_FILE)).unwrap();
    assert_eq!(loaded.actor.sizes(), &[4, 64, 64, 4]);
}

/// A run stopped at 1200 steps and resumed to 2000 ends with the same networks, temperature,
/// replay and counters as one run straight to 2000.
#[test]
fn resumed_run_takes_the_same_next_steps() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let stop = AtomicBool::new(false);
    let mut straight = point_run(config(2000), a.path());
    straight.train(&stop, &mut |_| {}).unwrap();

    let mut first = point_run(config(1200), b.path());
    first.train(&stop, &mut |_| {}).unwrap();
    assert_eq!(first.step, 1200);
    drop(first);
    // Creating over an existing run is refused; resuming may lengthen it.
    assert!(matches!(
        ExpertRun::with_envs(
            config(2000),
            b.path(),
            Box::new(Point::new()),
            Box::new(Point::new())
        ),
        Err(train::ExpertError::Exists(_))
    ));
    let mut resumed = ExpertRun::resume_with_envs(
        config(2000),
        b.path(),
        Box::new(Point::new()),
        Box::new(Point::new()),
    )
    .unwrap();
    assert_eq!((resumed.step, resumed.episode), (1200, 30));
    resumed.train(&stop, &mut |_| {}).unwrap();
    assert_eq!(resumed.step, 2000);
    assert_eq!(resumed.sac.actor.params, straight.sac.actor.params);
    for k in 0..2 {
        assert_eq!(
            resumed.sac.critics[k].net.params,
            straight.sac.critics[k].net.params
        );
        assert_eq!(
            resumed.sac.critics[k].target.params,
            straight.sac.critics[k].target.params
        );
    }
    assert_eq!(resumed.sac.log_alpha, straight.sac.log_alpha);
}

/// A damaged checkpoint is refused with a message naming the file, and leaves it as it was.
#[test]
fn corrupt_checkpoint_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut run = point_run(config(480), dir.path());
    run.train(&AtomicBool::new(false), &mut |_| {}).unwrap();
    drop(run);
    let path = dir.path().join(train::CHECKPOINT_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 10] ^= 0xff;
    std::fs::write(&path, &bytes).unwrap();
    let err = ExpertRun::resume_with_envs(
        config(1000),
        dir.path(),
        Box::new(Point::new()),
        Box::new(Point::new()),
    )
    .err()
    .expect("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("checkpoint.safetensors") && msg.contains("corrupt"),
        "{msg}"
    );
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
}
