//! `dpail bench …`: throughput figures as JSON lines, one record per line on stdout, in the
//! PyTorch peer's schema (`bench`, `env`, `batch`, `horizon`, `value`, `unit`, …).

use std::time::Instant;

use clap::Subcommand;
use dpail_env::{self as env, ENV_NAMES};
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
    /// The diffusion policy: forward latency, full N-step sampling (actions/s) and DPAIL update
    /// steps/s for the Maze2d and HalfCheetah shapes.
    Model {
        /// burn backend: flex (default CPU), ndarray or wgpu where built in.
        #[arg(long, default_value = "flex")]
        backend: String,
        /// Timed runs per figure (median reported); each run lasts at least 0.4 s.
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Which shapes: maze2d, halfcheetah.
        #[arg(long, value_delimiter = ',', default_value = "maze2d,halfcheetah")]
        envs: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "1,64")]
        sample_batches: Vec<usize>,
        /// Denoising steps K of the sampling lines: 0 = all N DDPM steps (the peer's sampler),
        /// 1 ≤ K ≤ N the few-step DDIM sampler (`actor.sample_steps`, η = 1).
        #[arg(long, value_delimiter = ',', default_value = "0")]
        sample_steps: Vec<usize>,
        #[arg(long, value_delimiter = ',', default_value = "256,512")]
        train_batches: Vec<usize>,
        /// Model configurations: `peer` (dim 32, dim_mults 1,4,8, no attention) and/or
        /// `default` (the project's default policy config).
        #[arg(long, value_delimiter = ',', default_value = "peer")]
        models: Vec<String>,
        /// Precisions of the products (`dpail.precision` for the update lines,
        /// `actor.precision` for the forward and sampling lines): fp32 and/or bf16 (bf16 lines
        /// carry `"precision": "bf16"`; where the CPU has no AVX-512 BF16 they run fp32 and
        /// say so with `"bf16_available": false`).
        #[arg(long, value_delimiter = ',', default_value = "fp32")]
        precisions: Vec<String>,
    },
    /// One SAC update (twin Q + targets, tanh-Gaussian actor, learned temperature, 256-256
    /// MLPs, batch 256) on random replay rows of HalfCheetah, Walker2d and Ant sizes, as the
    /// peer's sac_bench.py measures it.
    Sac {
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long, default_value_t = 3)]
        runs: usize,
        /// Threads per update (1 or 2: the twin critics side by side).
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        threads: Vec<usize>,
        #[arg(long, default_value_t = 256)]
        batch: usize,
    },
    /// Actor → learner transport: subtrajectories/s and MB/s from 1, 2, 4 actor processes over
    /// shared memory and gRPC, and snapshot publish → every actor holding it.
    Transport(crate::bench_transport::TransportArgs),
    /// Hostile subtrajectories to a running learner over gRPC or shared memory, each one the
    /// learner must refuse and count by reason (docs/results.md#floods).
    Flood(crate::bench_flood::FloodArgs),
    /// One actor process of `bench transport` (started by it).
    #[command(hide = true)]
    TransportPeer(crate::bench_transport::PeerArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Env { seconds, runs } => bench_env(seconds, runs),
        BenchCommand::Sac {
            seconds,
            runs,
            threads,
            batch,
        } => bench_sac(seconds, runs, &threads, batch),
        BenchCommand::Transport(a) => crate::bench_transport::run(a),
        BenchCommand::TransportPeer(a) => crate::bench_transport::peer(a),
        BenchCommand::Flood(a) => crate::bench_flood::run(a),
        BenchCommand::Model {
            backend,
            runs,
            envs,
            sample_batches,
            sample_steps,
            train_batches,
            models,
            precisions,
        } => bench_model(
            &backend,
            runs,
            &envs,
            (&sample_batches, &sample_steps),
            (&train_batches, &precisions),
            &models,
        ),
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
) -> anyhow::Result<()> {
    let mut rec = serde_json::json!({
        "bench": bench, "env": env, "batch": 1, "horizon": null,
        "value": value, "min": min, "max": max, "unit": unit,
        "impl": "dpail-rust", "threads": 1, "mujoco_version": "3.17.0",
    });
    if let (Some(r), Some(e)) = (rec.as_object_mut(), extra.as_object()) {
        r.extend(e.clone());
    }
    outln!("{rec}")
}

fn bench_sac(seconds: f64, runs: usize, threads: &[usize], batch: usize) -> anyhow::Result<()> {
    use dpail_experts::sac::replay::{Replay, Sampled};
    use dpail_experts::{Sac, SacConfig};
    // The peer's sizes (its observations keep the x position the experts drop).
    for (env, od, ad) in [("halfcheetah", 18, 6), ("walker2d", 18, 6), ("ant", 29, 8)] {
        for &t in threads {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .start_handler(|_| dpail_model::backend::init_cpu_threads())
                .build()?;
            let rates = pool.install(|| {
                let mut rng = ChaCha8Rng::seed_from_u64(0);
                let config = SacConfig {
                    batch_size: batch,
                    threads: t,
                    ..SacConfig::default()
                };
                let mut sac = Sac::new(config, od, ad, &mut rng);
                let n = 100_000;
                let mut replay = Replay::new(n, od, ad);
                for _ in 0..n {
                    let o: Vec<f32> = (0..od).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let a: Vec<f32> = (0..ad).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let o2: Vec<f32> = (0..od).map(|_| rng.random_range(-1.0..1.0)).collect();
                    replay.push(&o, &a, rng.random_range(-1.0..1.0), &o2, false);
                }
                let mut rows = Sampled::default();
                let mut update = || {
                    replay.sample(batch, &mut rng, &mut rows);
                    sac.update(&rows.batch(), &mut rng);
                    1
                };
                for _ in 0..20 {
                    update();
                }
                windows(seconds, runs, update)
            });
            emit(
                "sac_update",
                env,
                median(rates),
                "updates/s",
                serde_json::json!({
                    "batch": batch, "obs_dim": od, "act_dim": ad, "hidden": [256, 256],
                    "threads": t, "runs": runs,
                    "blas": if dpail_model::ops::blas::openblas() { "openblas" } else { "gemm" },
                    // The products' kernels differ in speed and rounding (OpenBLAS's choice).
                    "blas_core": dpail_model::ops::blas::openblas_core(),
                }),
            )?;
        }
    }
    Ok(())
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
        )?;
    }
    // Raw mj_step on each distinct model, no environment logic around it.
    for name in [
        "maze2d-medium-v1",
        "halfcheetah-v3",
        "walker2d-v3",
        "ant-v3",
    ] {
        let mut sim = env::raw_sim_of(name)?;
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
        )?;
    }
    Ok(())
}

/// Median seconds per call of `f` over `runs` timed runs, each repeating `f` for ≥ `min_s`.
fn timed(runs: usize, min_s: f64, mut f: impl FnMut()) -> (f64, serde_json::Value) {
    let t0 = Instant::now();
    f();
    let one = t0.elapsed().as_secs_f64();
    let inner = ((min_s / one.max(1e-6)).ceil() as usize).max(1);
    let mut per: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..inner {
                f();
            }
            t.elapsed().as_secs_f64() / inner as f64
        })
        .collect();
    per.sort_by(f64::total_cmp);
    let stats =
        serde_json::json!({"runs": runs, "inner": inner, "min": per[0], "max": per[per.len() - 1]});
    (per[per.len() / 2], stats)
}

fn bench_model(
    backend: &str,
    runs: usize,
    envs: &[String],
    (sample_batches, sample_steps): (&[usize], &[usize]),
    (train_batches, precisions): (&[usize], &[String]),
    models: &[String],
) -> anyhow::Result<()> {
    use dpail_algo::objective::Windows;
    use dpail_model::ops::{Precision, bf16};
    let precisions = precisions
        .iter()
        .map(|p| {
            serde_json::from_value::<Precision>(serde_json::Value::String(p.clone()))
                .map_err(|_| anyhow::anyhow!("--precisions: unknown '{p}' (fp32, bf16)"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    use dpail_algo::{DpailConfig, Trainer};
    use dpail_model::{DiffusionPolicy, ModelConfig, Normalizer, backend as be};
    anyhow::ensure!(
        train_batches.iter().all(|&b| b >= 2),
        "--train-batches: each batch needs at least 2 windows (half expert, half generated)"
    );
    let device = be::device(backend)?;
    device.seed(0);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    for model in models {
        for env in envs {
            let (obs, act, horizon) = match env.as_str() {
                "maze2d" => (4, 2, 16),
                "halfcheetah" => (18, 6, 4),
                other => anyhow::bail!("unknown bench shape '{other}' (maze2d, halfcheetah)"),
            };
            let base = ModelConfig {
                obs_dim: obs,
                act_dim: act,
                horizon,
                ..ModelConfig::default()
            };
            let cfg = match model.as_str() {
                "peer" => ModelConfig {
                    dim: 32,
                    dim_mults: vec![1, 4, 8],
                    attention: false,
                    ..base
                },
                "default" => base,
                other => anyhow::bail!("unknown model '{other}' (peer, default)"),
            };
            let d = cfg.transition_dim();
            let mut policy = DiffusionPolicy::new(cfg.clone(), Normalizer::identity(d), &device);
            let meta = serde_json::json!({
                "impl": "dpail-rust", "backend": backend, "model": model, "threads": threads,
                "transition_dim": d, "dim": cfg.dim, "dim_mults": cfg.dim_mults,
                "attention": cfg.attention, "params": policy.num_params(),
                "n_diffusion_steps": cfg.steps,
                "blas_core": dpail_model::ops::blas::openblas_core(),
            });
            let emit_rec =
                |bench: &str, batch: usize, value: f64, unit: &str, stats: serde_json::Value| {
                    let mut rec = serde_json::json!({"bench": bench, "env": env, "batch": batch,
                    "horizon": horizon, "value": value, "unit": unit});
                    for extra in [&meta, &stats] {
                        if let (Some(r), Some(e)) = (rec.as_object_mut(), extra.as_object()) {
                            r.extend(e.clone());
                        }
                    }
                    outln!("{rec}")
                };
            // The fp32 lines carry no extra field, as before.
            let mark = |st: &mut serde_json::Value, precision| {
                if precision == Precision::Bf16 {
                    st["precision"] = "bf16".into();
                    st["bf16_available"] = bf16::available().into();
                }
            };
            let net = burn::module::Module::valid(&policy.net);
            for (b, &precision) in [1usize, 64, 256]
                .into_iter()
                .flat_map(|b| precisions.iter().map(move |p| (b, p)))
            {
                use burn::prelude::*;
                let x = Tensor::<3>::zeros([b, horizon, d], &device);
                let t = Tensor::<1>::full([b], 7.0, &device);
                let (sec, mut st) = bf16::with_precision(precision, || {
                    timed(runs, 0.25, || {
                        let _ = net.forward(x.clone(), t.clone()).into_data();
                    })
                });
                mark(&mut st, precision);
                emit_rec("forward", b, sec * 1e3, "ms/forward", st)?;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            for (&k, &precision) in sample_steps
                .iter()
                .flat_map(|k| precisions.iter().map(move |p| (k, p)))
            {
                anyhow::ensure!(
                    k <= cfg.steps,
                    "--sample-steps {k}: the model has {} steps",
                    cfg.steps
                );
                policy.sampler = dpail_model::Sampler {
                    steps: k,
                    eta: 1.0,
                    precision,
                };
                for &b in sample_batches {
                    let states = vec![0.1f32; b * obs];
                    let (sec, mut st) = timed(runs, 0.4, || {
                        policy.sample_actions(&states, 1.0, &mut rng);
                    });
                    // The default line (all N steps) carries no extra field, as before.
                    if k > 0 {
                        st["sample_steps"] = k.into();
                    }
                    mark(&mut st, precision);
                    emit_rec("sample_loop", b, sec, "s/loop", st.clone())?;
                    emit_rec(
                        "sample_actions",
                        b,
                        (b * horizon) as f64 / sec,
                        "actions/s",
                        st,
                    )?;
                }
            }
            for (&b, &precision) in train_batches
                .iter()
                .flat_map(|b| precisions.iter().map(move |p| (b, p)))
            {
                // As the peer: no gradient clipping, one noise for θ and θ_old.
                let dcfg = DpailConfig {
                    grad_clip: 0.0,
                    precision,
                    ..DpailConfig::default()
                };
                let mut trainer = Trainer::new(&policy, dcfg, &device);
                let half = b / 2;
                let data: Vec<f32> = (0..b * horizon * d)
                    .map(|i| ((i % 97) as f32 / 48.5) - 1.0)
                    .collect();
                let (ex, gen_) = data.split_at(half * horizon * d);
                let mut update = || {
                    trainer.dpail_step(
                        Windows {
                            data: ex,
                            count: half,
                        },
                        Windows {
                            data: gen_,
                            count: b - half,
                        },
                    );
                };
                let (sec, mut st) = timed(runs, 0.4, &mut update);
                mark(&mut st, precision);
                // The products' operations of one more update (forward and backward, θ and
                // θ_old), for the achieved GFLOP/s; none counted: burn ran them (no OpenBLAS).
                let ((), flops) = dpail_model::ops::blas::count_flops(update);
                if flops > 0 {
                    st["flops_per_update"] = flops.into();
                    st["gflops"] = (flops as f64 / sec / 1e9).into();
                }
                emit_rec("dpail_update", b, 1.0 / sec, "updates/s", st)?;
            }
        }
    }
    Ok(())
}
