use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Subcommand;
use dpail_env::{self as env, ENV_NAMES};

#[derive(Subcommand)]
pub enum EnvCommand {
    /// List the environments with their specs (one JSON object per line).
    List,
    /// Replay a start state and an action sequence; print what the environment returns.
    Rollout {
        #[arg(long)]
        env: String,
        /// Reward mode (locomotion); mazes accept only 0.
        #[arg(long)]
        mode: Option<usize>,
        /// Start qpos, comma-separated (with --qvel); without it the env resets with --seed.
        #[arg(
            long,
            value_delimiter = ',',
            allow_hyphen_values = true,
            requires = "qvel"
        )]
        qpos: Option<Vec<f64>>,
        #[arg(
            long,
            value_delimiter = ',',
            allow_hyphen_values = true,
            requires = "qpos"
        )]
        qvel: Option<Vec<f64>>,
        /// JSON file holding [[a0...], [a1...], ...].
        #[arg(long)]
        actions: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also print the info records (per-mode rewards, goal distances).
        #[arg(long)]
        info: bool,
    },
}

pub fn run(cmd: EnvCommand) -> anyhow::Result<()> {
    match cmd {
        EnvCommand::List => {
            for name in ENV_NAMES {
                outln!("{}", serde_json::to_string(&env::spec_of(name)?)?)?;
            }
            Ok(())
        }
        EnvCommand::Rollout {
            env: name,
            mode,
            qpos,
            qvel,
            actions,
            seed,
            info,
        } => {
            let text = std::fs::read_to_string(&actions)
                .with_context(|| format!("reading actions from {}", actions.display()))?;
            let actions: Vec<Vec<f64>> = serde_json::from_str(&text).with_context(|| {
                format!(
                    "{}: expected a JSON list of action lists",
                    actions.display()
                )
            })?;
            let mut e = env::make(&name, mode)?;
            match (qpos, qvel) {
                (Some(q), Some(v)) => e.set_qpos_qvel(&q, &v)?,
                _ => {
                    e.reset(Some(seed));
                }
            }
            let mut out =
                serde_json::json!({"obs": [], "reward": [], "terminated": [], "truncated": []});
            let mut infos = Vec::new();
            for (t, a) in actions.iter().enumerate() {
                let s = e.step(a).with_context(|| format!("step {t}"))?;
                for (k, v) in [
                    ("obs", serde_json::json!(s.obs)),
                    ("reward", s.reward.into()),
                    ("terminated", s.terminated.into()),
                    ("truncated", s.truncated.into()),
                ] {
                    out[k].as_array_mut().expect("array").push(v);
                }
                infos.push(s.info.clone());
                if s.done() {
                    if t + 1 < actions.len() {
                        tracing::warn!(
                            "episode ended at step {t}; {} actions not used",
                            actions.len() - t - 1
                        );
                    }
                    break;
                }
            }
            if info {
                out["info"] = serde_json::to_value(infos)?;
            }
            if out["obs"].as_array().is_some_and(|a| a.is_empty()) && !actions.is_empty() {
                bail!("no step was taken");
            }
            outln!("{out}")?;
            Ok(())
        }
    }
}
