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

fn demos_path(name: &str) -> String {
    format!("{}/../../data/demos/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn walker_demo_config(steps: u64, demos: &str) -> ExpertRunConfig {
    ExpertRunConfig::from_toml(
        &format!(
            "[expert]\nenv = \"walker2d-v3\"\nmode = 1\nsteps = {steps}\nrandom_steps = 200\n\
             save_every = 200\neval_every = 100000\nreplay_capacity = 10000\n\
             demos = {demos:?}\ndemo_fraction = 0.5\n\
             [sac]\nhidden = [32, 32]\nbatch_size = 32\nlayer_norm = true\n"
        ),
        &[],
    )
    .unwrap()
}

fn walker_run(
    cfg: ExpertRunConfig,
    dir: &std::path::Path,
) -> Result<ExpertRun, train::ExpertError> {
    let make = || dpail_env::make("walker2d-v3", Some(1)).unwrap();
    ExpertRun::with_envs(cfg, dir, make(), make())
}

/// With `expert.demos`, the recorded episodes of the run's mode fill a second memory that half
/// of every batch comes from: the run learns differently from one without them, and a resumed
/// run (which reads the demonstrations again) takes the same steps as one never stopped, its
/// LayerNorm critics included.
#[test]
fn demonstrations_feed_half_of_every_batch_and_resume_exactly() {
    let path = demos_path("walker2d-v3.safetensors");
    let data = dpail_data::Dataset::read(std::path::Path::new(&path)).unwrap();
    let mode1: usize = data
        .episodes
        .iter()
        .filter(|e| e.mode == 1)
        .map(|e| e.len())
        .sum();
    assert!(mode1 > 0);
    let stop = AtomicBool::new(false);
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let mut straight = walker_run(walker_demo_config(600, &path), a.path()).unwrap();
    assert_eq!(straight.demo_transitions(), mode1);
    straight.train(&stop, &mut |_| {}).unwrap();

    let mut without = walker_run(walker_demo_config(600, ""), c.path()).unwrap();
    assert_eq!(without.demo_transitions(), 0);
    without.train(&stop, &mut |_| {}).unwrap();
    assert_ne!(without.sac.actor.params, straight.sac.actor.params);

    // Stopped as Ctrl-C stops it: at the first episode end after step 400.
    let mut first = walker_run(walker_demo_config(600, &path), b.path()).unwrap();
    let interrupt = AtomicBool::new(false);
    first
        .train(&interrupt, &mut |p| {
            if p.step >= 400 {
                interrupt.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .unwrap();
    assert!((400..600).contains(&first.step), "{}", first.step);
    drop(first);
    let make = || dpail_env::make("walker2d-v3", Some(1)).unwrap();
    let mut resumed =
        ExpertRun::resume_with_envs(walker_demo_config(600, &path), b.path(), make(), make())
            .unwrap();
    assert_eq!(resumed.demo_transitions(), mode1);
    resumed.train(&stop, &mut |_| {}).unwrap();
    assert_eq!(resumed.step, 600);
    assert!(resumed.sac.actor.params == straight.sac.actor.params);
    assert_eq!(resumed.sac.log_alpha, straight.sac.log_alpha);
}

/// Demonstrations of another environment, or a fraction that leaves no room for the run's own
/// transitions, are refused before the run folder is made.
#[test]
fn unfit_demonstrations_are_refused_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let other = demos_path("halfcheetah-v3.safetensors");
    let err = walker_run(walker_demo_config(600, &other), &run_dir)
        .err()
        .expect("refused");
    assert!(matches!(err, train::ExpertError::Demos(_)), "{err}");
    assert!(err.to_string().contains("halfcheetah"), "{err}");
    assert!(!run_dir.exists());
    let missing = dir.path().join("none.safetensors");
    let err = walker_run(walker_demo_config(600, missing.to_str().unwrap()), &run_dir)
        .err()
        .expect("refused");
    assert!(err.to_string().contains("none.safetensors"), "{err}");
    assert!(!run_dir.exists());
    let text = walker_demo_config(600, "").to_toml();
    let err = ExpertRunConfig::from_toml(&text, &["expert.demo_fraction=1.0".into()])
        .expect_err("refused");
    assert!(err.to_string().contains("demo_fraction"), "{err}");
}

/// `expert.fall_penalty` is taken off the learned reward of exactly the steps that end an
/// episode by falling; the episodes themselves (and their logged returns) are unchanged.
#[test]
fn a_fall_penalty_changes_only_the_falling_steps_learned_reward() {
    let cfg = |penalty: f64| {
        ExpertRunConfig::from_toml(
            &format!(
                "[expert]\nenv = \"walker2d-v3\"\nsteps = 400\nrandom_steps = 400\n\
                 save_every = 400\neval_every = 100000\nreplay_capacity = 1000\n\
                 fall_penalty = {penalty:?}\n[sac]\nhidden = [16, 16]\nbatch_size = 16\n"
            ),
            &[],
        )
        .unwrap()
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let make = || dpail_env::make("walker2d-v3", Some(0)).unwrap();
    let stop = AtomicBool::new(false);
    let mut plain = ExpertRun::with_envs(cfg(0.0), a.path(), make(), make()).unwrap();
    plain.train(&stop, &mut |_| {}).unwrap();
    let mut penalised = ExpertRun::with_envs(cfg(101.0), b.path(), make(), make()).unwrap();
    penalised.train(&stop, &mut |_| {}).unwrap();
    let (p, q) = (plain.replay(), penalised.replay());
    assert_eq!(p.obs, q.obs);
    assert_eq!(p.done, q.done);
    let falls = p.done.iter().filter(|&&d| d == 1.0).count();
    assert!(
        falls >= 3,
        "random actions should fall a few times in 400 steps: {falls}"
    );
    for ((&r, &s), &d) in p.rew.iter().zip(&q.rew).zip(&p.done) {
        let want = if d == 1.0 { r - 101.0 } else { r };
        assert!((s - want).abs() < 1e-3, "{r} {s} {d}");
    }
    let metrics = |dir: &std::path::Path| {
        std::fs::read_to_string(dir.join(train::METRICS_FILE))
            .unwrap()
            .lines()
            .filter(|l| l.contains("\"kind\":\"episode\""))
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["return"].as_f64().unwrap()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(metrics(a.path()), metrics(b.path()));
    assert!(
        ExpertRunConfig::from_toml(&cfg(0.0).to_toml(), &["expert.fall_penalty=-1.0".into()])
            .is_err()
    );
}
