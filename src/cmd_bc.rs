//! `dpail bc`: the Diffusion-BC baseline (paper Eq. 3), or with `--set learner.method=bc` the
//! Gaussian-policy BC baseline, trained into a run folder that `dpail eval` and `dpail plot`
//! read like a DPAIL run.

use std::path::PathBuf;

use dpail_config::RunConfig;
use dpail_learner::bc::{self, BcOptions};

#[derive(clap::Args, Debug)]
pub struct BcArgs {
    /// The task's TOML config (its [demos], [model], [learner] seed and batch size are used).
    #[arg(long)]
    config: PathBuf,
    /// Override a config field: `--set section.key=value` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    #[arg(long)]
    run_dir: PathBuf,
    /// Gradient steps (default: the DPAIL run's budget, warm_start_steps +
    /// iterations × updates_per_iteration).
    #[arg(long)]
    steps: Option<u64>,
    /// Steps between checkpoints, policy files and metrics lines.
    #[arg(long, default_value_t = 500)]
    save_every: u64,
    /// Continue from the newest checkpoint in RUN_DIR/checkpoints.
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value = "flex")]
    backend: String,
}

pub fn run(args: BcArgs) -> anyhow::Result<()> {
    let config = RunConfig::load(&args.config, &args.overrides)?;
    let l = &config.learner;
    if l.method.is_online() && l.method != dpail_config::Method::Dpail {
        // ASAF and GAIL learn from their own rollouts: they have no offline form to train here.
        anyhow::bail!(
            "learner.method = \"{}\" trains through actors: use `dpail train` (`dpail bc` trains Diffusion-BC and BC)",
            l.method.name()
        );
    }
    let steps = args
        .steps
        .unwrap_or(l.warm_start_steps + l.iterations * l.updates_per_iteration);
    tracing::info!(
        env = config.env(),
        steps,
        seed = l.seed,
        run_dir = %args.run_dir.display(),
        method = if l.method == dpail_config::Method::Bc { "bc" } else { "diffusion-bc" },
        "training a behaviour-cloning baseline"
    );
    let opts = BcOptions {
        config,
        run_dir: args.run_dir,
        backend: args.backend,
        steps,
        save_every: args.save_every,
        resume: args.resume,
    };
    let stop = dpail_io::process::stop_on_signal();
    let summary = bc::run(&opts, &stop)?;
    outln!("{}", serde_json::to_string(&summary)?)?;
    Ok(())
}
