//! `dpail experts …`: one mode's SAC expert trained into a run folder (resumable, with a
//! progress bar and a learning-curve picture), and evaluated.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use clap::Subcommand;
use dpail_experts::ExpertPolicy;
use dpail_experts::sac::train::{self, EXPERT_FILE, ExpertRun, ExpertRunConfig, METRICS_FILE};
use plotters::prelude::*;

#[derive(Subcommand)]
pub enum ExpertsCommand {
    /// Train one mode's expert with SAC (`--resume` continues the run in RUN_DIR exactly).
    Train(TrainArgs),
    /// Evaluate an expert (RUN_DIR/expert.safetensors or a policy file) over fresh episodes.
    Eval(EvalArgs),
    /// Redraw RUN_DIR/learning_curve.png.
    Plot { run_dir: PathBuf },
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Environment (halfcheetah-v3, walker2d-v3, ant-v3, antgoal-v3); with --resume, the run's.
    #[arg(long)]
    env: Option<String>,
    /// The mode whose reward the expert maximises.
    #[arg(long)]
    mode: Option<usize>,
    #[arg(long)]
    run_dir: PathBuf,
    /// Environment steps in all (sets expert.steps).
    #[arg(long)]
    steps: Option<u64>,
    /// Continue the run in RUN_DIR from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// A TOML file with [expert] and [sac] sections (defaults: the authors' SAC settings).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a field: `--set sac.lr=1e-3`, `--set expert.seed=1` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// A run folder (its expert.safetensors) or an expert policy file.
    expert: PathBuf,
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Evaluate in another task with the same observation and action spaces than the one the
    /// expert was trained for (e.g. the Ant's +x expert on AntGoal's goal 0); default: its own.
    #[arg(long, requires = "mode")]
    env: Option<String>,
    /// The mode (direction or goal) to evaluate in, with --env.
    #[arg(long, requires = "env")]
    mode: Option<usize>,
}

pub fn run(cmd: ExpertsCommand) -> anyhow::Result<()> {
    match cmd {
        ExpertsCommand::Train(a) => train_expert(a),
        ExpertsCommand::Eval(a) => eval_expert(a),
        ExpertsCommand::Plot { run_dir } => {
            let out = learning_curve(&run_dir)?;
            outln!("{}", out.display())?;
            Ok(())
        }
    }
}

fn train_expert(a: TrainArgs) -> anyhow::Result<()> {
    let mut overrides = Vec::new();
    if let Some(e) = &a.env {
        overrides.push(format!("expert.env={e:?}"));
    }
    if let Some(m) = a.mode {
        overrides.push(format!("expert.mode={m}"));
    }
    if let Some(s) = a.steps {
        overrides.push(format!("expert.steps={s}"));
    }
    overrides.extend(a.overrides.iter().cloned());
    let mut run = if a.resume {
        if a.env.is_some() || a.mode.is_some() || a.config.is_some() {
            anyhow::bail!("--resume takes the run's own env, mode and config; leave them out");
        }
        ExpertRun::resume(&a.run_dir, &overrides)?
    } else {
        let text = match &a.config {
            Some(p) => {
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
            }
            None => String::new(),
        };
        let config = ExpertRunConfig::from_toml(&text, &overrides)?;
        ExpertRun::create(config, &a.run_dir)?
    };
    let e = run.config.expert.clone();
    if run.config.sac.threads > 1 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(run.config.sac.threads)
            .start_handler(|_| dpail_model::backend::init_cpu_threads())
            .build_global()
            .ok();
    }
    tracing::info!(
        env = %e.env, mode = e.mode, seed = e.seed, steps = e.steps, from = run.step,
        demo_transitions = run.demo_transitions(), run_dir = %a.run_dir.display(),
        "training a SAC expert"
    );
    let bar = indicatif::ProgressBar::new(e.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} steps  {msg}  ETA {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} mode {}", e.env, e.mode));
    bar.set_position(run.step);
    bar.enable_steady_tick(Duration::from_secs(1));
    let stop = dpail_io::process::stop_on_signal();
    let mut last_plot = run.step;
    let mut last_log = run.step;
    // Without a terminal the bar is hidden; a log line every 10 000 steps says the same.
    let logged = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let dir = a.run_dir.clone();
    run.train(&stop, &mut |p| {
        bar.set_position(p.step);
        let fmt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0}"));
        let msg = format!(
            "return {}  eval {}  {:.0} steps/s",
            fmt(p.last_return),
            fmt(p.last_eval),
            p.steps_per_s
        );
        if logged && p.step >= last_log + 10_000 {
            last_log = p.step;
            // No rate yet (the random steps run in a blink before the first measured stretch).
            let eta = if p.steps_per_s > 0.0 {
                format!(
                    "{:.0} min",
                    (p.total - p.step) as f64 / p.steps_per_s / 60.0
                )
            } else {
                "-".into()
            };
            tracing::info!("step {}/{}  {msg}  ETA {eta}", p.step, p.total);
        }
        bar.set_message(msg);
        if p.step >= last_plot + 20_000 {
            last_plot = p.step;
            if let Err(e) = learning_curve(&dir) {
                tracing::warn!("learning curve not drawn: {e:#}");
            }
        }
    })?;
    bar.finish_and_clear();
    let png = learning_curve(&a.run_dir)?;
    outln!(
        "{}",
        serde_json::json!({
            "run_dir": a.run_dir, "env": e.env, "mode": e.mode, "seed": e.seed,
            "step": run.step, "episode": run.episode, "stopped": run.step < e.steps,
            "learning_curve": png,
        })
    )?;
    Ok(())
}

fn eval_expert(a: EvalArgs) -> anyhow::Result<()> {
    let path = if a.expert.is_dir() {
        a.expert.join(EXPERT_FILE)
    } else {
        a.expert.clone()
    };
    let (mut policy, meta) = ExpertPolicy::load(&path)?;
    let trained_for = policy.env.clone();
    if let (Some(env), Some(mode)) = (&a.env, a.mode) {
        let spec = dpail_env::spec_of(env)?;
        if spec.obs_dim != policy.input.obs_dim || spec.act_dim != policy.act_dim() {
            anyhow::bail!(
                "{}: an expert for {} (observations {}, actions {}), not for {env} ({}, {})",
                path.display(),
                policy.env,
                policy.input.obs_dim,
                policy.act_dim(),
                spec.obs_dim,
                spec.act_dim
            );
        }
        // An out-of-range mode is refused by `dpail_env::make` below (EnvError::BadMode).
        policy.env = env.clone();
        policy.mode = mode;
    }
    let mut env = dpail_env::make(&policy.env, Some(policy.mode))?;
    let r = train::evaluate(&mut policy, env.as_mut(), a.episodes)?;
    outln!(
        "{}",
        serde_json::json!({
            "expert": path, "env": policy.env, "mode": policy.mode, "trained_for": trained_for,
            "trained_step": meta.get("step"), "episodes": a.episodes,
            "return_mean": r.return_mean, "returns": r.returns,
            "progress_mean": r.progress_mean, "displacement_mean": r.displacement_mean,
            "terminated": r.terminated, "successes": r.successes,
        })
    )?;
    Ok(())
}

/// RUN_DIR/learning_curve.png: training episode returns and evaluations against steps, and
/// the temperature and policy entropy.
pub fn learning_curve(run: &Path) -> anyhow::Result<PathBuf> {
    use crate::cmd_plot::{MODE_COLORS, err, panel, read_jsonl, register_font, series};
    register_font();
    let rows = read_jsonl(&run.join(METRICS_FILE));
    let of = |kind: &str| -> Vec<serde_json::Value> {
        rows.iter()
            .filter(|r| r.get("kind").and_then(|k| k.as_str()) == Some(kind))
            .cloned()
            .collect()
    };
    let (episodes, evals, updates) = (of("episode"), of("eval"), of("update"));
    let out = run.join("learning_curve.png");
    let title = std::fs::read_to_string(run.join(train::CONFIG_FILE))
        .ok()
        .and_then(|t| ExpertRunConfig::from_toml(&t, &[]).ok())
        .map(|c| {
            format!(
                "{} mode {} seed {}",
                c.expert.env, c.expert.mode, c.expert.seed
            )
        })
        .unwrap_or_default();
    {
        let root = BitMapBackend::new(&out, (1200, 450)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (left, right) = root.split_horizontally(600);
        panel(
            &left,
            &format!("return: {title}"),
            "environment steps",
            &[
                (
                    "training episode",
                    series(&episodes, "step", "return"),
                    MODE_COLORS[0],
                ),
                (
                    "evaluation (deterministic)",
                    series(&evals, "step", "return_mean"),
                    MODE_COLORS[3],
                ),
            ],
        )
        .map_err(err)?;
        panel(
            &right,
            "temperature α and policy entropy",
            "environment steps",
            &[
                ("α", series(&updates, "step", "alpha"), MODE_COLORS[1]),
                (
                    "entropy",
                    series(&updates, "step", "entropy"),
                    MODE_COLORS[2],
                ),
            ],
        )
        .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(out)
}
