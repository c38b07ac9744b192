use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Subcommand;
use dpail_data::Dataset;
use dpail_data::demos::{MazeDemoConfig, generate_maze_demos};

#[derive(Subcommand)]
pub enum DemosCommand {
    /// Generate expert demonstrations: D4RL's waypoint controller (mazes), or trained SAC
    /// experts (locomotion, `--expert`).
    Generate {
        /// TOML file whose [demos] section gives the settings; flags override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// maze2d-medium-v1 (default) or maze2d-large-v1.
        #[arg(long)]
        env: Option<String>,
        /// Episodes in all, balanced over the goals (default: paper's 15 medium, 30 large).
        #[arg(long)]
        episodes: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Gaussian action-noise std (D4RL --noisy: 0.5; locomotion default: the authors' 0.01).
        #[arg(long)]
        action_noise: Option<f64>,
        /// Locomotion: an expert (its run folder or policy file); repeat for each mode.
        #[arg(long)]
        expert: Vec<PathBuf>,
        /// Locomotion: the MPPI planner on the simulator acts instead of trained experts
        /// (settings: the [mpc] section of --config, then --set mpc.KEY=VALUE).
        #[arg(long, conflicts_with = "expert")]
        mpc: bool,
        /// Override a planner setting: `--set mpc.horizon=80` (repeatable; with --mpc).
        #[arg(long = "set", value_name = "mpc.KEY=VALUE", requires = "mpc")]
        overrides: Vec<String>,
        /// Locomotion: the modes to record (default: each expert's own). A mode no expert was
        /// trained for is recorded by one whose orbit of the Ant's quarter-turn symmetry
        /// contains it.
        #[arg(long, value_delimiter = ',')]
        modes: Vec<usize>,
        /// With --action-noise: record the controller's own action at each noisy state
        /// (DART-style) instead of the noisy one executed (D4RL).
        #[arg(long)]
        record_expert_action: bool,
        /// Tries per episode: locomotion redoes one that ends early (a fall) from another
        /// reset, keeping the last try (default 1; the dataset counts the redone ones); the
        /// mazes retry one that misses its goal (default: [demos] max_attempts, 20).
        #[arg(long)]
        max_attempts: Option<usize>,
        /// Locomotion: a try whose torso tilts further than this from upright (rad) failed
        /// like a fall (flipped onto its back) and is recorded again, within --max-attempts.
        #[arg(long)]
        max_tilt: Option<f64>,
        /// The dataset written. If it exists, it must be this very recording (a partial
        /// `OUT.partial` likewise): the run goes on from it, redoing in place kept tries that
        /// a larger --max-attempts or a --max-tilt now fails.
        #[arg(long)]
        out: PathBuf,
    },
    /// Summarise a dataset file (JSON).
    Info { file: PathBuf },
    /// One multi-mode dataset from several of one environment (e.g. one per mode).
    Merge {
        files: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Convert published demonstrations, one file per mode (the mode from the `mode<k>_` name
    /// unless --modes gives them): the DPAIL authors' torch.save archives or D4RL-style HDF5
    /// files, told apart by their first bytes.
    Import {
        files: Vec<PathBuf>,
        #[arg(long)]
        env: String,
        #[arg(long, value_delimiter = ',')]
        modes: Vec<usize>,
        #[arg(long)]
        out: PathBuf,
    },
    /// A locomotion dataset's picture: per episode, coloured by mode, the root's travel and
    /// the torso's pitch and height over time (HalfCheetah, Walker2d), or the x–y paths and
    /// the torso height (Ant, AntGoal, with the goals marked). A cheetah on its back shows as
    /// a pitch near ±π.
    Plot {
        file: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Replay each episode's actions from its first state in this project's environment and
    /// report how far the states and returns drift from the recorded ones.
    Replay {
        file: PathBuf,
        /// Episodes replayed (from the start of the file).
        #[arg(long)]
        episodes: Option<usize>,
    },
}

pub fn run(cmd: DemosCommand) -> anyhow::Result<()> {
    match cmd {
        DemosCommand::Generate {
            config,
            env,
            episodes,
            seed,
            action_noise,
            record_expert_action,
            expert,
            mpc,
            overrides,
            modes,
            max_attempts,
            max_tilt,
            out,
        } => {
            let record_cfg = || {
                let mut cfg = dpail_experts::RecordConfig::default();
                cfg.episodes_per_mode = episodes.unwrap_or(cfg.episodes_per_mode);
                cfg.seed = seed.unwrap_or(cfg.seed);
                cfg.action_noise = action_noise.unwrap_or(cfg.action_noise);
                cfg.max_attempts = max_attempts.unwrap_or(cfg.max_attempts);
                cfg.max_tilt = max_tilt;
                cfg
            };
            if max_tilt.is_some() && !mpc && expert.is_empty() {
                anyhow::bail!("--max-tilt is for locomotion recordings (--mpc or --expert)");
            }
            if mpc {
                let env = env.ok_or_else(|| anyhow::anyhow!("--env is needed with --mpc"))?;
                return generate_mpc(
                    &env,
                    config.as_deref(),
                    &overrides,
                    &modes,
                    record_cfg(),
                    &out,
                );
            }
            if !expert.is_empty() {
                let env = env.ok_or_else(|| anyhow::anyhow!("--env is needed with --expert"))?;
                return generate_locomotion(&env, &expert, &modes, record_cfg(), &out);
            }
            let mut cfg = match &config {
                Some(path) => load_section::<MazeDemoConfig>(path, "demos")?,
                None => MazeDemoConfig::default(),
            };
            if let Some(env) = env {
                if config.is_none() && episodes.is_none() && env == "maze2d-large-v1" {
                    cfg.episodes = 30;
                }
                cfg.env = env;
            }
            cfg.episodes = episodes.unwrap_or(cfg.episodes);
            cfg.max_attempts = max_attempts.unwrap_or(cfg.max_attempts);
            cfg.seed = seed.unwrap_or(cfg.seed);
            cfg.action_noise = action_noise.unwrap_or(cfg.action_noise);
            cfg.record_expert_action |= record_expert_action;
            let episodes = cfg.episodes;
            let bar = indicatif::ProgressBar::new(episodes as u64).with_style(
                indicatif::ProgressStyle::with_template(
                    "{msg} [{bar:30}] {pos}/{len} episodes ({elapsed}, eta {eta})",
                )
                .expect("valid template"),
            );
            bar.set_message(format!("demos {}", cfg.env));
            let ds = generate_maze_demos(&cfg, |done, _| bar.set_position(done as u64))?;
            bar.finish_and_clear();
            ds.write(&out)
                .with_context(|| format!("writing {}", out.display()))?;
            outln!("{}", serde_json::to_string(&summary(&ds, &out))?)?;
            Ok(())
        }
        DemosCommand::Info { file } => {
            let ds = Dataset::read(&file)?;
            outln!("{}", serde_json::to_string_pretty(&summary(&ds, &file))?)?;
            Ok(())
        }
        DemosCommand::Merge { files, out } => {
            let parts = files
                .iter()
                .map(|f| Ok((f.display().to_string(), Dataset::read(f)?)))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let ds = Dataset::merge(parts)?;
            ds.write(&out)?;
            outln!("{}", serde_json::to_string(&summary(&ds, &out))?)?;
            Ok(())
        }
        DemosCommand::Import {
            files,
            env,
            modes,
            out,
        } => {
            let modes = (!modes.is_empty()).then_some(modes.as_slice());
            let ds = dpail_data::demos::import_demos(&files, modes, &env)?;
            ds.write(&out)?;
            outln!("{}", serde_json::to_string(&summary(&ds, &out))?)?;
            Ok(())
        }
        DemosCommand::Replay { file, episodes } => replay(&file, episodes),
        DemosCommand::Plot { file, out } => {
            let ds = Dataset::read(&file)?;
            crate::cmd_plot::dataset_picture(&ds, &out)?;
            outln!(
                "{}",
                serde_json::json!({ "pictures": [out.display().to_string()] })
            )?;
            Ok(())
        }
    }
}

fn generate_locomotion(
    env: &str,
    experts: &[PathBuf],
    modes: &[usize],
    cfg: dpail_experts::RecordConfig,
    out: &Path,
) -> anyhow::Result<()> {
    use dpail_experts::ExpertPolicy;
    let mut loaded = Vec::new();
    for path in experts {
        let file = if path.is_dir() {
            path.join(dpail_experts::sac::train::EXPERT_FILE)
        } else {
            path.clone()
        };
        let (policy, meta) = ExpertPolicy::load(&file)?;
        if env == "antgoal-v3" && policy.env == "ant-v3" {
            // The Ant's running expert walks to AntGoal's goals steered (dpail_experts::steer).
            if experts.len() != 1 {
                anyhow::bail!("one ant-v3 expert walks to every goal of {env}: give it alone");
            }
            return generate_steered(env, policy, &file, &meta, modes, cfg, out);
        }
        if policy.env != env {
            anyhow::bail!(
                "{}: an expert for {}, not {env}",
                file.display(),
                policy.env
            );
        }
        loaded.push((file, policy, meta));
    }
    let wanted: Vec<usize> = if modes.is_empty() {
        loaded.iter().map(|(_, p, _)| p.mode).collect()
    } else {
        modes.to_vec()
    };
    let mut policies = Vec::new();
    let mut sources = Vec::new();
    for &m in &wanted {
        // The expert trained for this mode, else the first whose symmetry orbit holds it.
        let chosen = loaded
            .iter()
            .find(|(_, p, _)| p.mode == m)
            .or_else(|| {
                loaded
                    .iter()
                    .find(|(_, p, _)| p.clone().for_mode(m).is_ok())
            })
            .ok_or_else(|| anyhow::anyhow!("no expert given can act for mode {m} of {env}"))?;
        let (file, policy, meta) = chosen;
        let policy = policy.clone().for_mode(m).map_err(anyhow::Error::msg)?;
        sources.push(serde_json::json!({
            "mode": m, "file": file, "trained_mode": meta.get("mode"), "turns": policy.turns,
            "trained_step": meta.get("step"), "trained_eval": meta.get("eval"),
        }));
        policies.push(policy);
    }
    record_to(env, &mut policies, "sac-experts", sources, &cfg, out)
}

/// `demos generate --env antgoal-v3 --expert <an ant-v3 expert>`: the Ant's expert, turned to
/// +x, walks to every requested goal (default: all eight), steered.
fn generate_steered(
    env: &str,
    policy: dpail_experts::ExpertPolicy,
    file: &Path,
    meta: &dpail_io::Metadata,
    modes: &[usize],
    cfg: dpail_experts::RecordConfig,
    out: &Path,
) -> anyhow::Result<()> {
    let spec = dpail_env::spec_of(env)?;
    let modes: Vec<usize> = if modes.is_empty() {
        (0..spec.num_modes).collect()
    } else {
        modes.to_vec()
    };
    let mut seekers = modes
        .iter()
        .map(|&m| dpail_experts::GoalSeeker::new(policy.clone(), m))
        .collect::<Result<Vec<_>, _>>()?;
    let sources = modes
        .iter()
        .map(|&m| {
            serde_json::json!({
                "mode": m, "file": file, "method": "steered", "trained_env": policy.env,
                "trained_mode": meta.get("mode"), "trained_step": meta.get("step"),
                "trained_eval": meta.get("eval"),
            })
        })
        .collect();
    record_to(env, &mut seekers, "sac-expert-steered", sources, &cfg, out)
}

/// `demos generate --mpc`: the MPPI planner records every requested mode (default: all).
fn generate_mpc(
    env: &str,
    config: Option<&Path>,
    overrides: &[String],
    modes: &[usize],
    cfg: dpail_experts::RecordConfig,
    out: &Path,
) -> anyhow::Result<()> {
    use dpail_experts::{Mpc, MpcConfig};
    let spec = dpail_env::spec_of(env)?;
    // The env's measured defaults, then the file's [mpc] section, then --set.
    let mut table = toml::Table::new();
    table.insert(
        "mpc".into(),
        toml::Value::try_from(MpcConfig::for_env(env))?,
    );
    if let Some(path) = config {
        let section: toml::Table = load_section(path, "mpc")?;
        table["mpc"]
            .as_table_mut()
            .expect("a table")
            .extend(section);
    }
    for o in overrides {
        if dpail_config::override_key(o)?.first() != Some(&"mpc") {
            anyhow::bail!("--set {o}: only mpc.KEY=VALUE settings apply here");
        }
        dpail_config::apply_override(&mut table, o)?;
    }
    let mpc_cfg: MpcConfig = table
        .remove("mpc")
        .expect("inserted above")
        .try_into()
        .context("the [mpc] settings")?;
    let modes: Vec<usize> = if modes.is_empty() {
        (0..spec.num_modes).collect()
    } else {
        modes.to_vec()
    };
    let mut planners = modes
        .iter()
        .map(|&m| Mpc::new(env, m, mpc_cfg.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let sources = modes
        .iter()
        .map(|&m| serde_json::json!({ "mode": m, "method": "mppi", "mpc": &mpc_cfg }))
        .collect();
    record_to(env, &mut planners, "mpc", sources, &cfg, out)
}

/// Records with `experts` into `out`, saving every finished episode to `<out>.partial` so
/// that the same command, run again after a stop, goes on from there; the partial file is
/// removed once the dataset is written. Run again on its finished dataset, it redoes the kept
/// tries that new `max_attempts` / `max_tilt` settings fail.
fn record_to<D: dpail_experts::Demonstrator>(
    env: &str,
    experts: &mut [D],
    generator: &str,
    sources: Vec<serde_json::Value>,
    cfg: &dpail_experts::RecordConfig,
    out: &Path,
) -> anyhow::Result<()> {
    let partial = PathBuf::from(format!("{}.partial", out.display()));
    let settings =
        serde_json::json!({ "generator": generator, "record": cfg, "experts": &sources });
    // A run goes on from the partial file or, finished, the dataset itself when they are this
    // recording: the same settings but for the tries and the tilt limit, which may change (the
    // recorder checks every recorded try is within the limit and redoes those that now fail).
    let resumable = serde_json::json!({
        "generator": generator, "episodes_per_mode": cfg.episodes_per_mode,
        "action_noise": cfg.action_noise, "seed": cfg.seed, "experts": &sources,
    });
    let from = [&partial, &out.to_path_buf()]
        .into_iter()
        .find(|p| p.exists())
        .cloned();
    let resume = match from {
        Some(from) => {
            let ds = Dataset::read(&from)?;
            if ds.meta.env != env || recording_of(&ds) != resumable {
                anyhow::bail!(
                    "{} holds a recording with other settings; remove it (or choose another --out) to start over",
                    from.display()
                );
            }
            tracing::info!(
                "going on from {} ({} episodes recorded)",
                from.display(),
                ds.episodes.len()
            );
            ds.episodes
        }
        None => Vec::new(),
    };
    let spec = dpail_env::spec_of(env)?;
    let total = cfg.episodes_per_mode * experts.len();
    let bar = indicatif::ProgressBar::new((total * spec.max_episode_steps) as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} steps, {msg} ({per_sec}, elapsed {elapsed}, eta {eta})",
        )
        .expect("valid template"),
    );
    bar.set_prefix(format!("demos {env}"));
    bar.set_position((resume.len() * spec.max_episode_steps) as u64);
    bar.set_message(format!("{}/{total} episodes", resume.len()));
    // The partial file is a dataset of the episodes so far, with the settings to check.
    let partial_meta = dpail_data::dataset::DatasetMeta {
        env: env.to_string(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        seed: cfg.seed,
        generator: generator.to_string(),
        dpail_version: env!("CARGO_PKG_VERSION").into(),
        params: serde_json::json!({ "recording": settings }),
    };
    let mut last_log = std::time::Instant::now();
    // The log's rate and ETA count this run only: episodes that reach a goal end early, so
    // the ETA goes by finished episodes once there is one.
    let (started, first_done) = (std::time::Instant::now(), resume.len());
    let (mut steps_run, mut done_now) = (0u64, first_done);
    let ds = dpail_experts::record(
        env,
        experts,
        generator,
        sources,
        cfg,
        resume,
        |episodes| {
            let part = Dataset {
                meta: partial_meta.clone(),
                episodes: episodes.to_vec(),
            };
            part.write(&partial)
                .map_err(|e| dpail_experts::RecordError::Save(e.into()))
        },
        |p| match p {
            dpail_experts::record::RecordProgress::Step => {
                bar.inc(1);
                steps_run += 1;
                // Without a terminal (a log file) progress goes out as a line a minute.
                if bar.is_hidden() && last_log.elapsed() > std::time::Duration::from_secs(60) {
                    last_log = std::time::Instant::now();
                    let secs = started.elapsed().as_secs_f64();
                    let rate = steps_run as f64 / secs.max(1e-9);
                    let left = total.saturating_sub(done_now);
                    let eta_s = if done_now > first_done {
                        left as f64 * secs / (done_now - first_done) as f64
                    } else {
                        (left * spec.max_episode_steps) as f64 / rate.max(1e-9)
                    };
                    tracing::info!(
                        "{done_now}/{total} episodes, {steps_run} steps this run ({rate:.1} steps/s, eta {:.0} min)",
                        eta_s / 60.0
                    );
                }
            }
            dpail_experts::record::RecordProgress::Episode { done, ret } => {
                done_now = done;
                // Episodes that end early leave their remaining steps uncounted: skip them.
                bar.set_position((done * spec.max_episode_steps) as u64);
                bar.set_message(format!("{done}/{total} episodes, last return {ret:.0}"));
                if bar.is_hidden() {
                    tracing::info!("episode {done}/{total}: return {ret:.0}");
                }
            }
            dpail_experts::record::RecordProgress::Retry {
                mode,
                attempt,
                steps,
                ret,
                why,
            } => {
                bar.set_position(bar.position().saturating_sub(steps as u64));
                tracing::info!(
                    "mode {mode}: try {} {why} after {steps} steps (return {ret:.0}); recording it again from another reset",
                    attempt + 1
                );
            }
        },
    )?;
    bar.finish_and_clear();
    ds.write(out)
        .with_context(|| format!("writing {}", out.display()))?;
    let _ = std::fs::remove_file(&partial);
    outln!("{}", serde_json::to_string(&summary(&ds, out))?)?;
    Ok(())
}

/// The settings a recording in `ds` was made with, as [`record_to`] compares them: from the
/// `recording` a partial file keeps, or a finished dataset's own metadata.
fn recording_of(ds: &Dataset) -> serde_json::Value {
    let p = &ds.meta.params;
    match p.get("recording") {
        Some(r) => serde_json::json!({
            "generator": r["generator"], "episodes_per_mode": r["record"]["episodes_per_mode"],
            "action_noise": r["record"]["action_noise"], "seed": r["record"]["seed"],
            "experts": r["experts"],
        }),
        None => serde_json::json!({
            "generator": ds.meta.generator, "episodes_per_mode": p["episodes_per_mode"],
            "action_noise": p["action_noise"], "seed": ds.meta.seed, "experts": p["experts"],
        }),
    }
}

/// `demos replay`: each episode's actions from its first recorded state, in this project's
/// environment, against the recorded states and rewards.
fn replay(file: &std::path::Path, episodes: Option<usize>) -> anyhow::Result<()> {
    let ds = Dataset::read(file)?;
    let spec = dpail_env::spec_of(&ds.meta.env)?;
    let (o, a) = (ds.meta.obs_dim, ds.meta.act_dim);
    // Ant's qpos has 15 entries (x, y, z, quaternion, 8 joints); the others 9.
    let nq = match ds.meta.env.as_str() {
        "ant-v3" | "antgoal-v3" => 15,
        _ => 9,
    };
    let checkpoints = [1usize, 10, 100, 1000];
    let mut rows = Vec::new();
    for (k, ep) in ds
        .episodes
        .iter()
        .take(episodes.unwrap_or(usize::MAX))
        .enumerate()
    {
        let mut env = dpail_env::make(&ds.meta.env, Some(ep.mode))?;
        // Largest qpos difference between a replayed observation and recorded next state t
        // (positions only: velocities amplify every difference).
        let qpos_diff = |obs: &[f64], t: usize| {
            obs[..nq]
                .iter()
                .zip(&ep.next_observations[t * o..(t + 1) * o])
                .map(|(x, y)| (x - *y as f64).abs())
                .fold(0.0, f64::max)
        };
        let s0: Vec<f64> = ep.observations[..o].iter().map(|&v| v as f64).collect();
        env.set_qpos_qvel(&s0[..nq], &s0[nq..])?;
        let (mut ret, mut dev) = (0.0, Vec::new());
        let mut steps = 0;
        for t in 0..ep.len() {
            let act: Vec<f64> = ep.actions[t * a..(t + 1) * a]
                .iter()
                .map(|&v| v as f64)
                .collect();
            let step = env.step(&act)?;
            ret += step.reward;
            steps += 1;
            let d = qpos_diff(&step.obs, t);
            if checkpoints.contains(&(t + 1)) {
                dev.push(serde_json::json!({"step": t + 1, "max_abs_qpos_diff": d}));
            }
            if step.done() {
                break;
            }
        }
        let recorded: f64 = ep.rewards.iter().map(|&r| r as f64).sum();
        // One step from every recorded state: whether the dynamics and the reward agree
        // locally, apart from the open loop's divergence.
        let (mut one_qpos, mut one_reward): (f64, f64) = (0.0, 0.0);
        let (mut sum_qpos, mut sum_reward) = (0.0, 0.0);
        for t in 0..ep.len() {
            let s: Vec<f64> = ep.observations[t * o..(t + 1) * o]
                .iter()
                .map(|&v| v as f64)
                .collect();
            env.set_qpos_qvel(&s[..nq], &s[nq..])?;
            let act: Vec<f64> = ep.actions[t * a..(t + 1) * a]
                .iter()
                .map(|&v| v as f64)
                .collect();
            let step = env.step(&act)?;
            let d = qpos_diff(&step.obs, t);
            let dr = (step.reward - ep.rewards[t] as f64).abs();
            one_qpos = one_qpos.max(d);
            one_reward = one_reward.max(dr);
            sum_qpos += d / ep.len() as f64;
            sum_reward += dr / ep.len() as f64;
        }
        let row = serde_json::json!({
            "episode": k, "mode": ep.mode, "recorded_steps": ep.len(), "replayed_steps": steps,
            "recorded_return": recorded, "replayed_return": ret, "qpos_drift": dev,
            "one_step_max_qpos_diff": one_qpos, "one_step_max_reward_diff": one_reward,
            "one_step_mean_qpos_diff": sum_qpos, "one_step_mean_reward_diff": sum_reward,
        });
        outln!("{row}")?;
        rows.push((
            recorded,
            ret,
            steps == ep.len(),
            one_qpos,
            one_reward,
            sum_qpos,
            sum_reward,
        ));
    }
    let n = rows.len().max(1) as f64;
    outln!(
        "{}",
        serde_json::json!({
            "file": file, "env": ds.meta.env, "episodes": rows.len(),
            "mean_recorded_return": rows.iter().map(|r| r.0).sum::<f64>() / n,
            "mean_replayed_return": rows.iter().map(|r| r.1).sum::<f64>() / n,
            "same_length": rows.iter().filter(|r| r.2).count(),
            "one_step_max_qpos_diff": rows.iter().map(|r| r.3).fold(0.0, f64::max),
            "one_step_max_reward_diff": rows.iter().map(|r| r.4).fold(0.0, f64::max),
            "one_step_mean_qpos_diff": rows.iter().map(|r| r.5).sum::<f64>() / n,
            "one_step_mean_reward_diff": rows.iter().map(|r| r.6).sum::<f64>() / n,
            "max_episode_steps": spec.max_episode_steps,
        })
    )?;
    Ok(())
}

fn summary(ds: &Dataset, path: &std::path::Path) -> serde_json::Value {
    let mut per_mode = std::collections::BTreeMap::<usize, usize>::new();
    for e in &ds.episodes {
        *per_mode.entry(e.mode).or_default() += 1;
    }
    let lengths: Vec<usize> = ds.episodes.iter().map(|e| e.len()).collect();
    serde_json::json!({
        "path": path.display().to_string(),
        "env": ds.meta.env,
        "seed": ds.meta.seed,
        "generator": ds.meta.generator,
        "episodes": ds.episodes.len(),
        "transitions": ds.num_transitions(),
        "episodes_per_mode": per_mode,
        "episode_lengths": lengths,
        "expert_return": ds.meta.params.get("expert_return"),
        "expert_progress": ds.meta.params.get("expert_progress"),
        "reached": reached(ds),
        "params": ds.meta.params,
    })
}

/// Where a locomotion dataset's episodes got to, per mode: for a running mode the metres
/// travelled along its direction from the first state to the last (`min`, `mean`), for an
/// AntGoal goal how many episodes end within `ANTGOAL_SUCCESS` of it (`goal_reached`, of
/// `episodes`). Null for the mazes, whose success is in their own evaluation.
fn reached(ds: &Dataset) -> serde_json::Value {
    use dpail_env::{ANTGOAL_SUCCESS, LocomotionKind, antgoal_goals};
    let Some(kind) = LocomotionKind::by_name(&ds.meta.env) else {
        return serde_json::Value::Null;
    };
    let o = ds.meta.obs_dim;
    let ground = |v: &[f32]| kind.ground_position(&v.iter().map(|&x| x as f64).collect::<Vec<_>>());
    let mut per_mode = std::collections::BTreeMap::<usize, Vec<f64>>::new();
    for e in ds.episodes.iter().filter(|e| !e.is_empty()) {
        let start = ground(&e.observations[..o]);
        let end = ground(&e.next_observations[e.next_observations.len() - o..]);
        let value = match kind.mode_direction(e.mode) {
            Some(d) => (end[0] - start[0]) * d[0] + (end[1] - start[1]) * d[1],
            None => match antgoal_goals().get(e.mode) {
                Some(g) => ((end[0] - g[0]).powi(2) + (end[1] - g[1]).powi(2)).sqrt(),
                None => continue,
            },
        };
        per_mode.entry(e.mode).or_default().push(value);
    }
    let rows: std::collections::BTreeMap<String, serde_json::Value> = per_mode
        .into_iter()
        .map(|(mode, v)| {
            let row = if kind == LocomotionKind::AntGoal {
                serde_json::json!({
                    "goal_reached": v.iter().filter(|&&d| d < ANTGOAL_SUCCESS).count(),
                    "episodes": v.len(),
                    "max_end_distance": v.iter().copied().fold(0.0, f64::max),
                })
            } else {
                serde_json::json!({
                    "min_travelled": v.iter().copied().fold(f64::INFINITY, f64::min),
                    "mean_travelled": v.iter().sum::<f64>() / v.len() as f64,
                })
            };
            (mode.to_string(), row)
        })
        .collect();
    serde_json::json!(rows)
}

/// One component's section of a TOML config file.
pub fn load_section<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    section: &str,
) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut table: toml::Table = text
        .parse()
        .with_context(|| format!("{}: not valid TOML", path.display()))?;
    let value = table
        .remove(section)
        .ok_or_else(|| anyhow::anyhow!("{}: no [{section}] section", path.display()))?;
    value
        .try_into()
        .with_context(|| format!("{}: bad [{section}] section", path.display()))
}
