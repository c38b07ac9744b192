use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use dpail_common::Dataset;
use dpail_common::demos::{MazeDemoConfig, generate_maze_demos};

#[derive(Subcommand)]
pub enum DemosCommand {
    /// Generate expert demonstrations with D4RL's waypoint controller (mazes).
    Generate {
        #[arg(long, default_value = "maze2d-medium-v1")]
        env: String,
        /// Episodes in all, balanced over the goals (paper: 15 medium, 30 large).
        #[arg(long)]
        episodes: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Gaussian action-noise std (D4RL --noisy: 0.5).
        #[arg(long, default_value_t = 0.0)]
        action_noise: f64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Summarise a dataset file (JSON).
    Info { file: PathBuf },
}

pub fn run(cmd: DemosCommand) -> anyhow::Result<()> {
    match cmd {
        DemosCommand::Generate {
            env,
            episodes,
            seed,
            action_noise,
            out,
        } => {
            let episodes = episodes.unwrap_or(if env == "maze2d-large-v1" { 30 } else { 15 });
            let cfg = MazeDemoConfig {
                env,
                episodes,
                seed,
                action_noise,
                ..MazeDemoConfig::default()
            };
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
