//! `dpail bc` with `learner.method = "bc"`: the paper's BC baseline, a Gaussian MLP policy
//! fitted to the expert's (state, action) pairs ([`dpail_algo::bc`]), trained into a run folder
//! laid out as Diffusion-BC's (config.toml, `policy.safetensors`, `metrics.jsonl`, resumable
//! checkpoints), so `dpail eval` and `dpail plot` read it the same way.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use dpail_algo::TrainerState;
use dpail_algo::bc::{Batch, BcTrainer, Pairs};
use dpail_config::{Method, RunConfig};
use dpail_model::{GaussianPolicy, Normalizer, save_gaussian_policy};

use crate::LearnerError;
use crate::bc::{BcOptions, BcSummary, Stage};
use crate::checkpoint::Checkpoint;

/// The expert's pairs, normalised as the policy reads them.
struct ExpertPairs {
    states: Vec<f32>,
    actions: Vec<f32>,
}

fn expert_pairs(rows: &[f32], o: usize, a: usize, normalizer: &Normalizer) -> ExpertPairs {
    let mut rows = rows.to_vec();
    normalizer.normalize(&mut rows, o + a);
    let (states, actions) = crate::windows::split_pairs(&rows, o, a);
    ExpertPairs { states, actions }
}

/// A BC trainer's state in the learner's checkpoint: θ and Adam, no θ_old and no noise stream
/// (maximum likelihood draws none; the batch stream is the checkpoint's own).
fn as_trainer_state(t: &BcTrainer) -> TrainerState {
    let s = t.state();
    TrainerState {
        theta: s.theta,
        snapshot: Vec::new(),
        optimizer: s.optimizer,
        rng_seed: [0; 32],
        rng_stream: 0,
        rng_word_pos: 0,
        steps_done: s.steps_done,
        kappa_generated: None,
        extra: Vec::new(),
    }
}

pub fn run(opts: &BcOptions, stop: &AtomicBool) -> Result<BcSummary, LearnerError> {
    let cfg = &opts.config;
    let (device, dataset) = crate::open_run(cfg, &opts.run_dir, &opts.backend)?;
    let (o, a) = (cfg.model.obs_dim, cfg.model.act_dim);
    let rows = dataset.transition_rows();
    if rows.is_empty() {
        return Err(LearnerError::EpisodesTooShort { horizon: 1 });
    }
    let normalizer = crate::fitted_normalizer(cfg, &rows);
    let expert = expert_pairs(&rows, o, a, &normalizer);
    let mut policy = GaussianPolicy::new(cfg.gaussian_shape(), normalizer, &device);
    let mut trainer = BcTrainer::new(&policy, cfg.bc.clone(), &device);
    let mut batch_rng = crate::batch_rng_of(cfg);
    dpail_io::atomic_write(&opts.run_dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    let dir = opts.run_dir.join("checkpoints");
    let (mut done, mut elapsed_before, mut run_id) = (0, 0.0, crate::new_run_id(cfg.learner.seed));
    if opts.resume {
        if let Some((path, ck)) = Checkpoint::newest(&dir)? {
            let saved = RunConfig::from_toml(&ck.config, &[], &path.display().to_string())?;
            if saved.learner.method != Method::Bc || saved.gaussian_shape() != cfg.gaussian_shape()
            {
                return Err(LearnerError::Resume(format!(
                    "{} was not written by BC with the [gaussian] given now",
                    path.display()
                )));
            }
            trainer
                .restore(&dpail_algo::bc::BcState {
                    theta: ck.trainer.theta.clone(),
                    optimizer: ck.trainer.optimizer.clone(),
                    steps_done: ck.trainer.steps_done,
                })
                .map_err(|e| LearnerError::Resume(format!("{}: {e}", path.display())))?;
            batch_rng = ck.batch_rng.rng();
            (done, elapsed_before, run_id) = (ck.iteration, ck.elapsed_s, ck.run_id);
            crate::truncate_metrics_by(&opts.run_dir, "step", done)?;
            tracing::info!(path = %path.display(), steps = done, "resuming BC");
        }
    } else {
        let _ = std::fs::remove_file(opts.run_dir.join("metrics.jsonl"));
    }
    let started = Instant::now();
    let wall = |before: f64| before + started.elapsed().as_secs_f64();
    let mut batch = Batch::default();
    let all = Pairs {
        states: &expert.states,
        actions: &expert.actions,
    };
    let (mut loss, total) = (f64::NAN, opts.steps);
    let mut last_log = Instant::now();
    while done < total && !stop.load(Ordering::SeqCst) {
        let end = (done + opts.save_every.max(1)).min(total);
        let (t, first, mut sum, mut n) = (Instant::now(), done, 0.0, 0u64);
        while done < end && !stop.load(Ordering::SeqCst) {
            batch.draw(all, (o, a), cfg.bc.batch_size, &mut batch_rng);
            let (l, _) = trainer.step(batch.pairs());
            (sum, n, done) = (sum + l, n + 1, done + 1);
            if last_log.elapsed().as_secs_f64() > 10.0 || done == total {
                last_log = Instant::now();
                let rate = (done - first) as f64 / t.elapsed().as_secs_f64();
                tracing::info!(
                    "BC {done}/{total}: loss {l:.4} ({rate:.0} steps/s, eta {:.0} s)",
                    (total - done) as f64 / rate
                );
            }
        }
        if n == 0 {
            break;
        }
        loss = sum / n as f64;
        let rate = n as f64 / t.elapsed().as_secs_f64();
        policy.net = trainer.policy_net();
        let stage = Stage {
            done,
            loss,
            steps_per_s: rate,
            wall_s: wall(elapsed_before),
            run_id: &run_id,
            method: Method::Bc,
        };
        stage.save(
            opts,
            as_trainer_state(&trainer),
            &batch_rng,
            |path, meta| save_gaussian_policy(path, &policy, meta),
        )?;
    }
    Ok(BcSummary {
        run_id,
        steps: done,
        loss,
        wall_s: wall(elapsed_before),
        completed: done >= total,
    })
}
