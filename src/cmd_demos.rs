use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use dpail_common::Dataset;
use dpail_common::demos::{MazeDemoConfig, generate_maze_demos};

#[derive(Subcommand)]
pub enum DemosCommand {
    /// Generate expert demonstrations with D4RL's waypoint controller (mazes).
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
        /// Gaussian action-noise std (D4RL --noisy: 0.5).
        #[arg(long)]
        action_noise: Option<f64>,
        /// With --action-noise: record the controller's own action at each noisy state
        /// (DART-style) instead of the noisy one executed (D4RL).
        #[arg(long)]
        record_expert_action: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Summarise a dataset file (JSON).
    Info { file: PathBuf },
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
            out,
        } => {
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
            println!("{}", serde_json::to_string(&summary(&ds, &out))?);
            Ok(())
        }
        DemosCommand::Info { file } => {
            let ds = Dataset::read(&file)?;
            println!("{}", serde_json::to_string_pretty(&summary(&ds, &file))?);
            Ok(())
        }
    }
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
        "params": ds.meta.params,
    })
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
