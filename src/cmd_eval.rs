//! `dpail eval`: the paper's evaluation (section 5.2) of a run's policy: per seed, episodes
//! from fresh resets with the actors' sampler; score, mode entropy and state–action MMD to the
//! expert demonstrations; `eval.json` in the run folder.

use std::path::{Path, PathBuf};

use anyhow::Context;
use dpail_algo::eval::{self, EpisodeRecord, RolloutSpec};
use dpail_config::RunConfig;
use dpail_data::Dataset;
use dpail_learner::checkpoint::{CHECKPOINT_FORMAT, Checkpoint};
use dpail_model::{Policy, load_any_policy};
use rand::SeedableRng;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// The run folder (its config.toml, policy.safetensors and expert data are used).
    #[arg(long)]
    run: PathBuf,
    /// Override the run's config for this evaluation, e.g. `--set actor.temperature=0.5`
    /// (the sampler: actor.execute, actor.temperature, actor.sample_steps, actor.sample_eta).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// A policy file other than RUN/policy.safetensors, or a training checkpoint
    /// (RUN/checkpoints/iter-*.ckpt: its θ_old, or the moving average of θ where the run kept
    /// one with `dpail.eval_ema`, with the run's normaliser).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Episodes per seed (paper: 50).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Seeds (paper: 5).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// First seed; seed k resets its episodes from 1_000_000·(k+1).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Points per set for the MMD (subsampled without replacement).
    #[arg(long, default_value_t = 1000)]
    mmd_points: usize,
    #[arg(long, default_value = "flex")]
    backend: String,
    /// A policy with latent codes (latent DPAIL's model.latent_codes or InfoGAIL's
    /// gaussian.latent_codes = K): evaluate this one code in every
    /// episode (0 ≤ CODE < K). Without it each episode's code is drawn from the uniform prior.
    #[arg(long, value_name = "CODE")]
    latent: Option<usize>,
    /// Where to write the result (default RUN/eval.json).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also append a summary line to this JSON-lines file (training's RUN/evals.jsonl).
    #[arg(long)]
    append: Option<PathBuf>,
    /// Also report the figures to the learner at this gRPC address (best effort).
    #[arg(long)]
    report: Option<String>,
    /// A file holding the learner's bearer token, for --report (default: the DPAIL_TOKEN
    /// environment variable).
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: dpail_actor::cli::TlsClientFlags,
}

fn rows_of(eps: &[EpisodeRecord], o: usize, a: usize) -> Vec<f32> {
    let mut rows = Vec::new();
    for e in eps {
        for t in 0..e.length {
            rows.extend_from_slice(&e.states[t * o..(t + 1) * o]);
            rows.extend_from_slice(&e.actions[t * a..(t + 1) * a]);
        }
    }
    rows
}

pub fn expert_for(run: &Path, cfg: &RunConfig) -> anyhow::Result<Dataset> {
    let spec = dpail_env::spec_of(cfg.env())?;
    let path = if cfg.learner.dataset.is_empty() {
        run.join("expert.safetensors")
    } else {
        PathBuf::from(&cfg.learner.dataset)
    };
    Dataset::read_for_env(&path, &spec).with_context(|| format!("expert data {}", path.display()))
}

/// A policy file as it is, or the policy of a training checkpoint of this run: the snapshot
/// that version's actors sampled with (θ_old), or DPAIL's moving average of θ where the run
/// kept one (`dpail.eval_ema`), as its policy file holds. The normaliser is the run's (fitted
/// once, stored with every policy file it writes).
fn policy_to_evaluate(
    path: &Path,
    run: &Path,
    cfg: &RunConfig,
    device: &burn::tensor::Device,
) -> anyhow::Result<(Policy, dpail_io::Metadata)> {
    let is_checkpoint = dpail_io::TensorFile::read(path)
        .ok()
        .and_then(|f| f.meta_str("format").ok().map(|s| s == CHECKPOINT_FORMAT))
        .unwrap_or(false);
    if !is_checkpoint {
        return Ok(load_any_policy(path, Some(&cfg.model), device)?);
    }
    let ck = Checkpoint::read(path)?;
    let saved = RunConfig::from_toml(&ck.config, &[], &path.display().to_string())?;
    if saved.model != cfg.model || saved.gaussian_shape() != cfg.gaussian_shape() {
        anyhow::bail!(
            "{} was written with another [model] or [gaussian] than {}",
            path.display(),
            run.join("config.toml").display()
        );
    }
    let run_policy = run.join("policy.safetensors");
    let (mut policy, run_meta) = load_any_policy(&run_policy, Some(&cfg.model), device)
        .with_context(|| format!("the run's normaliser, from {}", run_policy.display()))?;
    if run_meta.get("run_id").and_then(|v| v.as_str()) != Some(ck.run_id.as_str()) {
        anyhow::bail!(
            "{} belongs to run {}, {} to run {}",
            path.display(),
            ck.run_id,
            run_policy.display(),
            run_meta
                .get("run_id")
                .and_then(|v| v.as_str())
                .unwrap_or("?")
        );
    }
    // θ_old of the checkpoint (or the moving average of θ, where the run kept one: what its
    // policy file would hold), in the run's policy of either kind.
    policy
        .load_weights(ck.trainer.evaluated_weights())
        .map_err(|e| anyhow::anyhow!("{}: the policy's weights: {e}", path.display()))?;
    let mut meta = dpail_io::Metadata::new();
    meta.insert("version".into(), ck.version.into());
    meta.insert("iteration".into(), ck.iteration.into());
    meta.insert("run_id".into(), ck.run_id.into());
    Ok((policy, meta))
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let cfg = RunConfig::load(&args.run.join("config.toml"), &args.overrides)?;
    let device = dpail_model::backend::device(&args.backend)?;
    let policy_path = args
        .checkpoint
        .clone()
        .unwrap_or_else(|| args.run.join("policy.safetensors"));
    let (mut policy, meta) = policy_to_evaluate(&policy_path, &args.run, &cfg, &device)?;
    policy.set_sampler(cfg.actor.sampler());
    let codes = policy.latent_codes();
    match args.latent {
        Some(_) if codes == 0 => anyhow::bail!(
            "--latent: {} is not conditioned on latent codes (it has none)",
            policy_path.display()
        ),
        Some(z) if z >= codes => {
            anyhow::bail!(
                "--latent {z}: the policy has codes 0..{codes}, so at most {}",
                codes - 1
            )
        }
        _ => {}
    }
    let expert = expert_for(&args.run, &cfg)?;
    let (o, a) = (cfg.model.obs_dim, cfg.model.act_dim);
    let d = o + a;
    let maze = cfg.env().starts_with("maze2d");
    // Locomotion score (the authors' E.7): an episode's Σ progress in its best mode over that
    // mode's mean in the expert data (the dataset's stored `expert_progress`, computed again
    // for a file without it), the best mode chosen among the modes the expert data holds.
    let spec = dpail_env::spec_of(cfg.env())?;
    let modes_present: Vec<usize> = (0..spec.num_modes)
        .filter(|&m| expert.episodes.iter().any(|e| e.mode == m))
        .collect();
    let normaliser = score_normaliser(&expert, spec.num_modes, spec.dt);
    let mut expert_pts = expert.transition_rows();
    let action_error =
        expert_action_error(&policy, &expert_pts, d, cfg.actor.temperature, args.seed);
    policy.normalizer().normalize(&mut expert_pts, d);
    let rollout = RolloutSpec {
        env: cfg.env().to_string(),
        execute: cfg.actor.execute,
        temperature: cfg.actor.temperature,
        batch: args.episodes.min(64),
        modes: modes_present,
        latent: args.latent,
    };
    let bandwidths = eval::mmd_bandwidths();
    let bar = indicatif::ProgressBar::new(args.episodes as u64 * args.seeds).with_style(
        indicatif::ProgressStyle::with_template(
            "eval [{bar:25}] {pos}/{len} episodes ({elapsed}, eta {eta})",
        )
        .expect("valid template"),
    );
    let mut per_seed = Vec::new();
    let mut trajectories = Vec::new();
    let (mut scores, mut entropies, mut mmds) = (Vec::new(), Vec::new(), Vec::new());
    // Latent-conditioned: per code, its episodes' modes (goals) and successes over all seeds.
    let mut code_modes = vec![vec![0usize; spec.num_modes.max(1)]; codes];
    let mut code_successes = vec![0usize; codes];
    for k in 0..args.seeds {
        let seed = args.seed + k;
        let eps = eval::run_episodes(
            &policy,
            &rollout,
            args.episodes,
            1_000_000 * (seed + 1),
            |n| bar.inc(n as u64),
        )?;
        let labels: Vec<usize> = eps.iter().map(|e| e.mode).collect();
        let score = if maze {
            eps.iter().filter(|e| e.success).count() as f64 / eps.len().max(1) as f64
        } else {
            eps.iter()
                .map(|e| e.mode_progress[e.mode] / normaliser[e.mode].max(1e-9))
                .sum::<f64>()
                / eps.len().max(1) as f64
        };
        let entropy = eval::mode_entropy(&labels);
        let mut pts = rows_of(&eps, o, a);
        policy.normalizer().normalize(&mut pts, d);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let xs = eval::subsample(&expert_pts, d, args.mmd_points, &mut rng);
        let ys = eval::subsample(&pts, d, args.mmd_points, &mut rng);
        let mmd = eval::mmd2(&xs, &ys, d, &bandwidths);
        let mut mode_counts = vec![0usize; spec.num_modes.max(1)];
        let last = mode_counts.len() - 1;
        for &l in &labels {
            mode_counts[l.min(last)] += 1;
        }
        for e in &eps {
            if let Some(z) = e.code {
                code_modes[z][e.mode.min(last)] += 1;
                code_successes[z] += e.success as usize;
            }
        }
        per_seed.push(serde_json::json!({
            "seed": seed, "score": score, "entropy": entropy, "mmd": mmd,
            "episodes": eps.len(), "mode_counts": mode_counts,
            "successes": eps.iter().filter(|e| e.success).count(),
        }));
        if k == 0 {
            trajectories = eps
                .iter()
                .map(|e| {
                    serde_json::json!({"mode": e.mode, "success": e.success, "code": e.code,
                        "xy": e.xy})
                })
                .collect();
        }
        scores.push(score);
        entropies.push(entropy);
        mmds.push(mmd);
    }
    bar.finish_and_clear();
    let ms = |v: &[f64]| {
        let (m, se) = eval::mean_stderr(v);
        serde_json::json!({"mean": m, "stderr": se})
    };
    let result = serde_json::json!({
        "env": cfg.env(),
        "checkpoint": policy_path.display().to_string(),
        "num_params": policy.num_params(),
        "version": meta.get("version"),
        "iteration": meta.get("iteration"),
        "episodes": args.episodes,
        "seeds": args.seeds,
        "first_seed": args.seed,
        "score": ms(&scores),
        "entropy": ms(&entropies),
        "max_entropy": (spec.num_modes.max(1) as f64).ln(),
        "mmd": ms(&mmds),
        "mmd_bandwidths": bandwidths,
        "mmd_points": args.mmd_points,
        "per_seed": per_seed,
        "policy_kind": policy.kind().name(),
        "sampler": sampler_json(&policy, &rollout, cfg.model.steps),
        "action_error": action_error,
        "score_normaliser": if maze { serde_json::Value::Null } else { normaliser.clone().into() },
        "latent": latent_json(codes, args.latent, &code_modes, &code_successes,
            demonstrations_json(&policy, &expert, &cfg, &device)),
    });
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("eval.json"));
    dpail_io::atomic_write(&out, serde_json::to_string_pretty(&result)?.as_bytes())?;
    dpail_io::atomic_write(
        &out.with_file_name("eval_trajectories.json"),
        serde_json::to_string(&trajectories)?.as_bytes(),
    )?;
    let (score_m, _) = eval::mean_stderr(&scores);
    let (entropy_m, _) = eval::mean_stderr(&entropies);
    let (mmd_m, _) = eval::mean_stderr(&mmds);
    if let Some(path) = &args.append {
        let line = serde_json::json!({
            "iteration": meta.get("iteration"), "version": meta.get("version"),
            "score": score_m, "entropy": entropy_m, "mmd": mmd_m,
            "episodes": args.episodes, "seeds": args.seeds,
            "unix_s": std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
        });
        dpail_io::append_json_line(path, &line)?;
    }
    if let Some(addr) = &args.report {
        let report = dpail_proto::Evaluation {
            version: meta.get("version").and_then(|v| v.as_u64()).unwrap_or(0),
            score: score_m,
            entropy: entropy_m,
            mmd: mmd_m,
            episodes: (args.episodes as u64 * args.seeds) as u32,
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let sent = rt.block_on(async {
            let channel =
                dpail_transport::tls::connect(addr, args.tls.client_tls().as_ref()).await?;
            let token = dpail_transport::auth::Token::resolve(args.token_file.as_deref())?;
            let mut c = dpail_transport::auth::learner_client(channel, token.as_ref());
            c.report_evaluation(report).await?;
            anyhow::Ok(())
        });
        if let Err(e) = sent {
            tracing::warn!("could not report the evaluation to {addr}: {e}");
        }
    }
    outln!(
        "{}",
        serde_json::to_string(&serde_json::json!({
            "eval": out.display().to_string(),
            "score": result["score"], "entropy": result["entropy"], "mmd": result["mmd"],
            "version": result["version"],
        }))?
    )?;
    Ok(())
}

/// A latent-conditioned policy's figures per code (null for others): the code evaluated (or
/// null when drawn per episode) and, per code, its episodes' counts of each mode (goal), its
/// successes and the entropy of its modes (0: the code picks one mode); and `demonstrations`,
/// the codes its posterior gives the expert's ([`demonstrations_json`]).
fn latent_json(
    codes: usize,
    fixed: Option<usize>,
    modes: &[Vec<usize>],
    successes: &[usize],
    demonstrations: serde_json::Value,
) -> serde_json::Value {
    if codes == 0 {
        return serde_json::Value::Null;
    }
    let per_code: Vec<serde_json::Value> = (0..codes)
        .map(|z| {
            let labels: Vec<usize> = modes[z]
                .iter()
                .enumerate()
                .flat_map(|(m, &n)| std::iter::repeat_n(m, n))
                .collect();
            serde_json::json!({
                "code": z, "episodes": labels.len(), "mode_counts": modes[z],
                "successes": successes[z], "mode_entropy": eval::mode_entropy(&labels),
            })
        })
        .collect();
    serde_json::json!({"codes": codes, "evaluated": fixed, "per_code": per_code,
        "demonstrations": demonstrations})
}

/// For a latent-conditioned diffusion policy, what its episode posterior makes of the expert's
/// demonstrations (null otherwise): per mode (goal) of the demonstrations, how many it gives
/// each code (the most likely under q_φ(z | demonstration), pooled over the run's
/// `dpail.episode_windows` windows): codes that are goals put each mode's demonstrations on
/// one code.
fn demonstrations_json(
    policy: &Policy,
    expert: &Dataset,
    cfg: &RunConfig,
    device: &burn::tensor::Device,
) -> serde_json::Value {
    let Policy::Diffusion(p) = policy else {
        return serde_json::Value::Null;
    };
    let k = p.config.latent_codes;
    if k == 0 {
        return serde_json::Value::Null;
    }
    let per = cfg.dpail.episode_windows.max(1);
    let demos: Vec<(&[f32], &[f32])> = expert
        .episodes
        .iter()
        .map(|e| (&e.observations[..], &e.actions[..]))
        .collect();
    let codes = dpail_algo::objective::demonstration_codes(p, &demos, per, device);
    let modes = expert
        .episodes
        .iter()
        .map(|e| e.mode + 1)
        .max()
        .unwrap_or(1);
    let mut counts = vec![vec![0usize; k]; modes];
    for (e, z) in expert.episodes.iter().zip(&codes) {
        if let Some(z) = z {
            counts[e.mode][*z] += 1;
        }
    }
    serde_json::json!({
        "posterior": cfg.dpail.latent_posterior,
        "episode_windows": per,
        "code_counts_by_mode": counts,
    })
}

/// How closely the policy reproduces the expert on the expert's own states, apart from any
/// drift of its rollouts: for up to 1024 of the expert's raw transition rows `[state, action]`
/// (`d` wide, drawn with `seed`), the mean
/// squared error between the first action the sampler plans from that state and the expert's
/// action, beside the error of always answering the expert's mean action (the variance of its
/// actions). A policy whose rollouts fail while this is small fails by compounding error; one
/// for which it is near the baseline has not learned the expert's actions.
fn expert_action_error(
    policy: &Policy,
    rows: &[f32],
    d: usize,
    temperature: f64,
    seed: u64,
) -> serde_json::Value {
    let (o, a) = (policy.obs_dim(), policy.act_dim());
    let count = rows.len() / d;
    if count == 0 {
        return serde_json::Value::Null;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xac7e_5eed);
    let picked = rand::seq::index::sample(&mut rng, count, count.min(1024));
    let mut states = Vec::with_capacity(picked.len() * o);
    let mut actions = Vec::with_capacity(picked.len() * a);
    for i in picked.iter() {
        let row = &rows[i * d..(i + 1) * d];
        states.extend_from_slice(&row[..o]);
        actions.extend_from_slice(&row[o..]);
    }
    let h = policy.horizon();
    let mut planned = Vec::with_capacity(actions.len());
    for chunk in states.chunks(256 * o) {
        let acts = policy.sample_actions(chunk, temperature, &mut rng);
        for w in acts.chunks_exact(h * a) {
            planned.extend_from_slice(&w[..a]);
        }
    }
    let n = picked.len() as f64;
    let mean: Vec<f64> = (0..a)
        .map(|k| {
            actions
                .iter()
                .skip(k)
                .step_by(a)
                .map(|&x| x as f64)
                .sum::<f64>()
                / n
        })
        .collect();
    let sq = |x: f64| x * x;
    let mse = planned
        .iter()
        .zip(&actions)
        .map(|(&p, &x)| sq(p as f64 - x as f64))
        .sum::<f64>()
        / (n * a as f64);
    let baseline = actions
        .iter()
        .enumerate()
        .map(|(i, &x)| sq(x as f64 - mean[i % a]))
        .sum::<f64>()
        / (n * a as f64);
    serde_json::json!({"transitions": picked.len(), "mse": mse, "baseline_mse": baseline})
}

/// How the policy was sampled: the diffusion policy's reverse process (all N DDPM steps or a
/// DDIM-style subsequence), or a Gaussian policy's one action per state.
fn sampler_json(policy: &Policy, rollout: &RolloutSpec, steps: usize) -> serde_json::Value {
    let (execute, temperature) = (rollout.execute.min(policy.horizon()), rollout.temperature);
    let mut out = match policy.sampler() {
        Some(s) if s.steps == 0 => serde_json::json!({"execute": execute,
            "temperature": temperature, "kind": "ddpm", "steps": steps, "eta": s.eta}),
        Some(s) => serde_json::json!({"execute": execute, "temperature": temperature,
            "kind": "ddim", "steps": s.steps, "eta": s.eta}),
        None => serde_json::json!({"execute": 1, "temperature": temperature, "kind": "gaussian"}),
    };
    // Only where asked for, so fp32 outputs read as before; `bf16_available` says whether this
    // CPU ran it in bf16.
    if let Some(s) = policy.sampler()
        && s.precision == dpail_model::ops::Precision::Bf16
    {
        out["precision"] = "bf16".into();
        out["bf16_available"] = dpail_model::ops::bf16::available().into();
    }
    out
}

/// Per-mode Σ progress of the expert data, the paper's score normaliser: the dataset's
/// `params.expert_progress` when it holds one number per mode, else computed from its episodes.
fn score_normaliser(expert: &dpail_data::Dataset, num_modes: usize, dt: f64) -> Vec<f64> {
    let stored: Option<Vec<f64>> = expert.meta.params["expert_progress"]
        .as_array()
        .and_then(|v| v.iter().map(|x| x.as_f64()).collect());
    match stored {
        Some(v) if v.len() == num_modes => v,
        _ => dpail_data::demos::expert_scores(expert, num_modes, dt).1,
    }
}
