//! `dpail bench …`: throughput figures as JSON lines, one record per line on stdout, in the
//! PyTorch peer's schema (`bench`, `env`, `batch`, `horizon`, `value`, `unit`, …).

use std::time::Instant;

use clap::Subcommand;
use dpail_common::env::{self, ENV_NAMES, RawSim};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env steps/s (single env, random actions, resets inside the timed loop) and raw mj_step/s.
    Env {
        /// Seconds per timed window.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        /// Timed windows per figure (the median is reported).
        #[arg(long, default_value_t = 3)]
        runs: usize,
    },
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Env { seconds, runs } => bench_env(seconds, runs),
    }
}

fn median(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0], v[v.len() - 1])
}

/// Runs `body(n)` in windows of about `seconds`, returning units per second for each window.
fn windows(seconds: f64, runs: usize, mut body: impl FnMut() -> usize) -> Vec<f64> {
    (0..runs)
        .map(|_| {
            let t0 = Instant::now();
            let mut n = 0;
            while t0.elapsed().as_secs_f64() < seconds {
                n += body();
            }
            n as f64 / t0.elapsed().as_secs_f64()
        })
        .collect()
}

fn emit(
    bench: &str,
    env: &str,
    (value, min, max): (f64, f64, f64),
    unit: &str,
    extra: serde_json::Value,
) {
    let mut rec = serde_json::json!({
        "bench": bench, "env": env, "batch": 1, "horizon": null,
        "value": value, "min": min, "max": max, "unit": unit,
        "impl": "dpail-rust", "threads": 1, "mujoco_version": "3.17.0",
    });
    if let (Some(r), Some(e)) = (rec.as_object_mut(), extra.as_object()) {
        r.extend(e.clone());
    }
    println!("{rec}");
}

fn bench_env(seconds: f64, runs: usize) -> anyhow::Result<()> {
    for name in ENV_NAMES {
        let mut e = env::make(name, None)?;
        let act_dim = e.spec().act_dim;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let actions: Vec<Vec<f64>> = (0..65536)
            .map(|_| (0..act_dim).map(|_| rng.random_range(-1.0..=1.0)).collect())
            .collect();
        e.reset(Some(0));
        let mut k = 0usize;
        let mut episodes = 0usize;
        let mut steps = 0usize;
        let mut chunk = || {
            for _ in 0..500 {
                let s = e.step(&actions[k]).expect("valid action");
                k = (k + 1) % actions.len();
                if s.done() {
                    e.reset(None);
                    episodes += 1;
                }
            }
            steps += 500;
            500
        };
        for _ in 0..4 {
            chunk();
        }
        let rates = windows(seconds, runs, &mut chunk);
        emit(
            "env_step",
            name,
            median(rates),
            "steps/s",
            serde_json::json!({"window_s": seconds, "runs": runs,
                "episodes_per_1k_steps": 1000.0 * episodes as f64 / steps.max(1) as f64}),
        );
    }
    // Raw mj_step on each distinct model, no environment logic around it.
    for name in [
        "maze2d-medium-v1",
        "halfcheetah-v3",
        "walker2d-v3",
        "ant-v3",
    ] {
        let mut sim = raw_sim(name)?;
        let nu = sim.nu();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let ctrls: Vec<Vec<f64>> = (0..4096)
            .map(|_| (0..nu).map(|_| rng.random_range(-1.0..=1.0)).collect())
            .collect();
        let mut k = 0;
        let rates = windows(seconds, runs, || {
            for _ in 0..200 {
                sim.step(&ctrls[k & 4095], 5);
                k += 1;
            }
            1000
        });
        emit(
            "mj_step",
            name,
            median(rates),
            "mj_step/s",
            serde_json::json!({"window_s": seconds, "runs": runs, "timestep": sim.timestep(),
                "note": "ctrl re-drawn every 5 steps; state is never reset"}),
        );
    }
    Ok(())
}

fn raw_sim(name: &str) -> anyhow::Result<RawSim> {
    Ok(env::raw_sim_of(name)?)
}
