//! Diffusion-BC (paper Eq. 3): the denoising loss on expert windows alone, with DPAIL's
//! model. It is both the paper's "Diffusion" baseline ([`run`], `dpail bc`) and DPAIL's
//! optional warm start ([`steps`], `learner.warm_start_steps`).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use dpail_algo::objective::Windows;
use dpail_algo::{SnapshotUpdate, Trainer};
use dpail_config::{LearnerConfig, RunConfig};
use dpail_io::Metadata;
use dpail_model::save_policy;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{self, Checkpoint, RngState};
use crate::windows::WindowBank;
use crate::{LearnerError, Setup};

/// Steps between updates of the BC average, and the steps before which it is a plain copy
/// (Diffuser's `update_ema_every` and `step_start_ema`).
const EMA_EVERY: u64 = 10;
const EMA_START: u64 = 2000;

/// Takes the BC steps `range` (step numbers, for the callback), calling `progress(step,
/// loss)` about every 10 s and after the last one, on batches of `cfg.batch_size`. With
/// `cfg.bc_ema` > 0 the trainer's snapshot holds the moving average of θ, else it is left
/// alone.
/// `stop` is asked before every step. Returns the mean loss and the step reached (the
/// range's end unless stopped).
pub fn steps(
    trainer: &mut Trainer,
    expert: &WindowBank,
    batch_rng: &mut ChaCha8Rng,
    cfg: &LearnerConfig,
    range: std::ops::Range<u64>,
    mut progress: impl FnMut(u64, f64),
    stop: impl Fn() -> bool,
) -> (f64, u64) {
    let (batch_size, ema) = (cfg.batch_size, cfg.bc_ema);
    let width = trainer.model.horizon * trainer.model.transition_dim();
    let (mut buf, mut last_log, mut sum, mut n) = (Vec::new(), Instant::now(), 0.0, 0u64);
    let mut episodes = Vec::new();
    let last = range.end.saturating_sub(1);
    let mut end = range.start;
    for k in range {
        if stop() {
            break;
        }
        let per_episode = trainer.episode_windows();
        if per_episode > 0 {
            expert.sample_with_pieces(batch_size, per_episode, batch_rng, &mut buf, &mut episodes);
        } else {
            expert.sample(batch_size, batch_rng, &mut buf);
        }
        let (loss, _) = trainer.bc_step_coded(
            Windows {
                data: &buf,
                count: buf.len() / width,
            },
            cfg.bc_action_weight as f32,
            (per_episode > 0).then_some(&episodes[..]),
        );
        sum += loss;
        n += 1;
        if ema > 0.0 {
            if k < EMA_START {
                // A copy at the end of a short run too, so the average is never the start.
                if (k + 1) % EMA_EVERY == 0 || k == last {
                    trainer.snapshot = trainer.theta_plain();
                }
            } else if (k + 1) % EMA_EVERY == 0 {
                trainer.average_into_snapshot(ema);
            }
        }
        if last_log.elapsed().as_secs_f64() > 10.0 || k == last {
            last_log = Instant::now();
            progress(k, loss);
            if trainer.model.latent_codes > 0 {
                let l = trainer.last_latent();
                tracing::info!(
                    "posterior q(z | {}): mutual information {:.3} (at most ln K = {:.3}), \
                     code entropy {:.3}",
                    if per_episode > 0 {
                        "demonstration"
                    } else {
                        "window"
                    },
                    l.mutual_information,
                    (trainer.model.latent_codes as f64).ln(),
                    l.code_entropy
                );
            }
        }
        end = k + 1;
    }
    (sum / n.max(1) as f64, end)
}

/// One saved stage of a `dpail bc` run (either method): where it stands.
pub(crate) struct Stage<'a> {
    pub done: u64,
    pub loss: f64,
    pub steps_per_s: f64,
    pub wall_s: f64,
    pub run_id: &'a str,
    pub method: dpail_config::Method,
}

impl Stage<'_> {
    /// Writes the stage: the checkpoint (a resume takes the same steps from it; older ones
    /// pruned), the policy file through `save` with the run's header entries, and the
    /// metrics line. A checkpoint's `iteration` counts BC steps.
    pub fn save(
        &self,
        opts: &BcOptions,
        trainer: dpail_algo::TrainerState,
        batch_rng: &ChaCha8Rng,
        save: impl FnOnce(&std::path::Path, Metadata) -> Result<(), dpail_model::CheckpointError>,
    ) -> Result<(), LearnerError> {
        let cfg = &opts.config;
        let dir = opts.run_dir.join("checkpoints");
        let ck = Checkpoint {
            iteration: self.done,
            version: 0,
            trainer,
            batch_rng: RngState::of(batch_rng),
            transitions_total: 0,
            run_id: self.run_id.to_string(),
            config: cfg.to_toml(),
            elapsed_s: self.wall_s,
        };
        ck.write(&checkpoint::path_for(&dir, self.done))?;
        checkpoint::prune(&dir, cfg.learner.keep_checkpoints)?;
        let mut meta = Metadata::new();
        meta.insert("version".into(), 0.into());
        meta.insert("iteration".into(), 0.into());
        meta.insert("bc_steps".into(), self.done.into());
        meta.insert("run_id".into(), self.run_id.into());
        meta.insert("seed".into(), cfg.learner.seed.into());
        meta.insert("method".into(), self.method.name().into());
        save(&opts.run_dir.join("policy.safetensors"), meta)?;
        let line = serde_json::json!({
            "step": self.done, "loss": self.loss, "steps_per_s": self.steps_per_s,
            "wall_s": self.wall_s,
        });
        dpail_io::append_json_line(&opts.run_dir.join("metrics.jsonl"), &line)?;
        Ok(())
    }
}

/// What `dpail bc` is told to do.
#[derive(Clone, Debug)]
pub struct BcOptions {
    pub config: RunConfig,
    pub run_dir: PathBuf,
    pub backend: String,
    /// Gradient steps in all.
    pub steps: u64,
    /// Steps between checkpoints (and policy files, metrics lines).
    pub save_every: u64,
    pub resume: bool,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct BcSummary {
    pub run_id: String,
    pub steps: u64,
    pub loss: f64,
    pub wall_s: f64,
    pub completed: bool,
}

/// Trains the Diffusion-BC baseline into a run folder laid out as a DPAIL run's (config.toml,
/// expert data, `policy.safetensors`, `metrics.jsonl` with one line per `save_every` steps,
/// resumable checkpoints), so `dpail eval` and `dpail plot` read it the same way. A checkpoint's
/// `iteration` counts BC steps here. `stop` ends it after the current step, saved.
/// With `learner.method = "bc"` the run is the Gaussian-policy BC baseline instead
/// ([`crate::gaussian_bc`]).
pub fn run(opts: &BcOptions, stop: &AtomicBool) -> Result<BcSummary, LearnerError> {
    let cfg = &opts.config;
    if cfg.learner.method == dpail_config::Method::Bc {
        return crate::gaussian_bc::run(opts, stop);
    }
    let Setup {
        mut policy,
        mut trainer,
        expert,
        mut batch_rng,
        ..
    } = crate::setup(cfg, &opts.run_dir, &opts.backend)?;
    // The policy is θ itself, or with `bc_ema` its moving average, kept in the snapshot slot.
    trainer.config.snapshot_update = SnapshotUpdate::Copy;
    if cfg.learner.bc_lr > 0.0 {
        trainer.config.lr = cfg.learner.bc_lr;
    }
    dpail_io::atomic_write(&opts.run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    let dir = opts.run_dir.join("checkpoints");
    let (mut done, mut elapsed_before, mut run_id) = (0, 0.0, crate::new_run_id(cfg.learner.seed));
    if opts.resume {
        if let Some((path, ck)) = Checkpoint::newest(&dir)? {
            crate::restore(&path, &ck, cfg, &mut trainer, &mut batch_rng)?;
            (done, elapsed_before, run_id) = (ck.iteration, ck.elapsed_s, ck.run_id);
            crate::truncate_metrics_by(&opts.run_dir, "step", done)?;
            tracing::info!(path = %path.display(), steps = done, "resuming Diffusion-BC");
        }
    } else {
        // A fresh run must not append to an older run's curve.
        let _ = std::fs::remove_file(opts.run_dir.join("metrics.jsonl"));
    }
    let started = Instant::now();
    let wall = |before: f64| before + started.elapsed().as_secs_f64();
    let mut loss = f64::NAN;
    let total = opts.steps;
    while done < total && !stop.load(Ordering::SeqCst) {
        let end = (done + opts.save_every.max(1)).min(total);
        let t = Instant::now();
        let first = done;
        let reached;
        (loss, reached) = steps(
            &mut trainer,
            &expert,
            &mut batch_rng,
            &cfg.learner,
            done..end,
            |k, l| {
                let rate = (k + 1 - first) as f64 / t.elapsed().as_secs_f64();
                tracing::info!(
                    "Diffusion-BC {}/{total}: loss {l:.4} ({rate:.1} steps/s, eta {:.0} s)",
                    k + 1,
                    (total - k - 1) as f64 / rate
                );
            },
            || stop.load(Ordering::SeqCst),
        );
        if reached == done {
            break;
        }
        let rate = (reached - done) as f64 / t.elapsed().as_secs_f64();
        // Stopped mid-way: saved where it stopped, so that resuming takes the same steps.
        done = reached;
        if cfg.learner.bc_ema <= 0.0 {
            trainer.update_snapshot();
        }
        policy.net = trainer.snapshot.clone();
        let stage = Stage {
            done,
            loss,
            steps_per_s: rate,
            wall_s: wall(elapsed_before),
            run_id: &run_id,
            method: dpail_config::Method::DiffusionBc,
        };
        stage.save(opts, trainer.state(), &batch_rng, |path, meta| {
            save_policy(path, &policy, meta)
        })?;
    }
    Ok(BcSummary {
        run_id,
        steps: done,
        loss,
        wall_s: wall(elapsed_before),
        completed: done >= total,
    })
}
