//! Algorithm 1: collect m transitions with θ_old, take the configured steps of the method
//! ([`crate::method`]: DPAIL, ASAF) on expert and generated windows, republish θ_old, repeat
//! for K iterations; checkpoint on the way.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use dpail_algo::StepStats;
use dpail_algo::objective::Windows;
use dpail_config::RunConfig;
use dpail_io::Metadata;
use dpail_model::Normalizer;
use dpail_transport::{Phase, Snapshot, Subtrajectory};
use rand_chacha::ChaCha8Rng;

use crate::LearnerError;
use crate::checkpoint::{self, Checkpoint, RngState};
use crate::hub::{Hub, WarmStart};
use crate::method::Method;
use crate::windows::WindowBank;
use dpail_algo::WindowTag;

pub struct Training {
    pub hub: Arc<Hub>,
    /// What is trained: θ, θ_old and its update ([`crate::method`]).
    pub method: Box<dyn Method>,
    /// Expert windows of the method's window length.
    pub expert: WindowBank,
    pub config: RunConfig,
    pub run_dir: PathBuf,
    pub iteration: u64,
    pub version: u64,
    pub batch_rng: ChaCha8Rng,
    pub elapsed_before_s: f64,
    /// Warm-start steps (the method's maximum likelihood on expert data) to take before the
    /// first snapshot (0 when resuming).
    pub warm_start_steps: u64,
}

/// What a finished (or stopped) run reached.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    pub run_id: String,
    pub iteration: u64,
    pub version: u64,
    pub transitions_total: u64,
    pub completed: bool,
    pub wall_s: f64,
}

impl Training {
    fn ckpt_dir(&self) -> PathBuf {
        self.run_dir.join("checkpoints")
    }

    fn snapshot(&self) -> Snapshot {
        Snapshot {
            version: self.version,
            bytes: self.method.snapshot_bytes(),
        }
    }

    fn save(&mut self, started: Instant) -> Result<(), LearnerError> {
        let t = Instant::now();
        let ck = Checkpoint {
            iteration: self.iteration,
            version: self.version,
            trainer: self.method.state(),
            batch_rng: RngState::of(&self.batch_rng),
            transitions_total: self.hub.transitions_total(),
            run_id: self.hub.facts.run_id.clone(),
            config: self.config.to_toml(),
            elapsed_s: self.elapsed_before_s + started.elapsed().as_secs_f64(),
        };
        let dir = self.ckpt_dir();
        ck.write(&checkpoint::path_for(&dir, self.iteration))?;
        checkpoint::prune(&dir, self.config.learner.keep_checkpoints)?;
        // θ_old as a stand-alone policy file, for evaluation while training goes on.
        let mut meta = Metadata::new();
        meta.insert("version".into(), self.version.into());
        meta.insert("iteration".into(), self.iteration.into());
        meta.insert("run_id".into(), self.hub.facts.run_id.clone().into());
        meta.insert("seed".into(), self.config.learner.seed.into());
        self.method
            .save_policy(&self.run_dir.join("policy.safetensors"), meta)?;
        tracing::info!(
            iteration = self.iteration,
            version = self.version,
            secs = format!("{:.2}", t.elapsed().as_secs_f64()),
            "checkpoint written"
        );
        Ok(())
    }

    fn append_metrics(&self, line: serde_json::Value) -> Result<(), LearnerError> {
        dpail_io::append_json_line(&self.run_dir.join("metrics.jsonl"), &line)?;
        Ok(())
    }

    /// The method's warm start on the expert data (DPAIL: Diffusion-BC), then θ = θ_old = its
    /// result. Runs while the
    /// learner already serves, so `dpail status` and the launcher see its progress and
    /// actors wait for the snapshot it ends with. `false` when asked to stop first.
    fn warm_start(&mut self, started: Instant) -> Result<bool, LearnerError> {
        // Chunks keep the progress fresh; bc::steps over consecutive ranges takes the same
        // steps as over one.
        const CHUNK: u64 = 50;
        let steps = self.warm_start_steps;
        let t = Instant::now();
        let mut last_log = Instant::now();
        let mut progress = WarmStart {
            steps,
            ..WarmStart::default()
        };
        self.hub.warm_start_progress(progress);
        let hub = self.hub.clone();
        let mut stopped = false;
        while progress.step < steps {
            let end = (progress.step + CHUNK).min(steps);
            let reached;
            (progress.loss, reached) = self.method.warm_start(
                &self.expert,
                &mut self.batch_rng,
                progress.step..end,
                &|| hub.stopping(),
            );
            // Not resumable mid-way (no checkpoint before iteration 0): a resume starts the
            // warm start over.
            stopped = reached < end;
            if stopped {
                break;
            }
            progress.step = end;
            progress.steps_per_s = end as f64 / t.elapsed().as_secs_f64();
            self.hub.warm_start_progress(progress);
            if last_log.elapsed().as_secs_f64() > 10.0 || end == steps {
                last_log = Instant::now();
                tracing::info!(
                    "{} warm start {end}/{steps}: loss {:.4} ({:.1} steps/s, eta {:.0} s)",
                    self.method.warm_start_name(),
                    progress.loss,
                    progress.steps_per_s,
                    (steps - end) as f64 / progress.steps_per_s
                );
            }
        }
        if stopped {
            return Ok(false);
        }
        self.method.end_warm_start();
        self.warm_start_steps = 0;
        // A crash in the first iterations must not cost the warm start: iteration 0 is saved.
        self.save(started)?;
        progress.done = true;
        self.hub.warm_start_progress(progress);
        Ok(true)
    }

    pub fn run(mut self) -> Result<Summary, LearnerError> {
        let started = Instant::now();
        if self.warm_start_steps > 0 && !self.warm_start(started)? {
            self.hub.finish();
            return Ok(Summary {
                run_id: self.hub.facts.run_id.clone(),
                iteration: 0,
                version: 0,
                transitions_total: 0,
                completed: false,
                wall_s: self.elapsed_before_s + started.elapsed().as_secs_f64(),
            });
        }
        let cfg = self.config.learner.clone();
        let (obs, act, h) = (
            self.config.model.obs_dim,
            self.config.model.act_dim,
            self.method.window(),
        );
        let width = h * (obs + act);
        self.hub.publish(self.snapshot());
        tracing::info!(version = self.version, "snapshot published");
        let mut saved_at = self.iteration;
        let (mut xbuf, mut gbuf, mut gends) = (Vec::new(), Vec::new(), Vec::new());
        let mut episode_buf = Vec::new();
        let mut generated = WindowBank::new(h, obs, act);
        if self.method.reads_padded_windows() {
            generated = generated.with_short_terminal_windows();
        }
        let mut stopped = false;
        while self.iteration < cfg.iterations {
            self.hub.begin_collection(self.iteration, cfg.iterations);
            let t_collect = Instant::now();
            let Some(subs) = self.hub.wait_full() else {
                stopped = true;
                break;
            };
            let collect_s = t_collect.elapsed().as_secs_f64();
            generated.clear();
            let mut terminated_episodes = 0;
            for sub in &subs {
                add_subtrajectory(&mut generated, sub, self.method.normalizer());
                terminated_episodes += sub.terminal_ends.len();
            }
            if generated.num_windows() == 0 && generated.num_transitions() > 0 {
                tracing::warn!(
                    iteration = self.iteration,
                    transitions = generated.num_transitions(),
                    window = h,
                    "no generated window: every episode piece was shorter than the method's window"
                );
            }
            let t_update = Instant::now();
            let mut stats = Vec::with_capacity(cfg.updates_per_iteration as usize);
            let mut last_log = Instant::now();
            for u in 0..cfg.updates_per_iteration {
                if self.hub.stopping() {
                    break;
                }
                let per_episode = self.method.episode_windows();
                if per_episode > 0 {
                    self.expert.sample_with_pieces(
                        cfg.batch_size,
                        per_episode,
                        &mut self.batch_rng,
                        &mut xbuf,
                        &mut episode_buf,
                    );
                } else {
                    self.expert
                        .sample(cfg.batch_size, &mut self.batch_rng, &mut xbuf);
                }
                generated.sample_tagged(cfg.batch_size, &mut self.batch_rng, &mut gbuf, &mut gends);
                let s = self.method.step(
                    Windows {
                        data: &xbuf,
                        count: xbuf.len() / width,
                    },
                    (per_episode > 0).then_some(&episode_buf[..]),
                    Windows {
                        data: &gbuf,
                        count: gbuf.len() / width,
                    },
                    &gends,
                );
                stats.push(s);
                if last_log.elapsed().as_secs_f64() > 10.0 {
                    last_log = Instant::now();
                    let rate = (u + 1) as f64 / t_update.elapsed().as_secs_f64();
                    tracing::info!(
                        iteration = self.iteration + 1,
                        "update {}/{} ({rate:.2} steps/s, eta {:.0} s)",
                        u + 1,
                        cfg.updates_per_iteration,
                        (cfg.updates_per_iteration - u - 1) as f64 / rate
                    );
                }
            }
            if self.hub.stopping() {
                // Mid-update: the state is between iterations; the last checkpoint stands.
                stopped = true;
                break;
            }
            let update_s = t_update.elapsed().as_secs_f64();
            self.method.update_snapshot();
            self.iteration += 1;
            self.version += 1;
            let t_publish = Instant::now();
            self.hub.publish(self.snapshot());
            let publish_s = t_publish.elapsed().as_secs_f64();
            let mean = StepStats::mean(&stats);
            let line = {
                let s = self
                    .hub
                    .record_update(self.iteration, mean.clone(), stats.len(), update_s);
                serde_json::json!({
                    "iteration": self.iteration,
                    "version": self.version,
                    "wall_s": self.elapsed_before_s + started.elapsed().as_secs_f64(),
                    "transitions": s.transitions,
                    "transitions_total": s.transitions_total,
                    "generated_windows": generated.num_windows(),
                    // Episodes of this iteration's rollouts that ended by termination (a fall,
                    // a goal reached), not the time limit.
                    "terminated_episodes": terminated_episodes,
                    "surplus_transitions": s.surplus_transitions,
                    "rejected": s.rejected,
                    "collect_s": collect_s,
                    "update_s": update_s,
                    "publish_s": publish_s,
                    "transitions_per_s": s.transitions_per_s,
                    "updates_per_s": s.updates_per_s,
                    "loss": mean.loss,
                    "l_expert": mean.l_expert,
                    "l_generated": mean.l_generated,
                    "gap_expert": mean.gap_expert,
                    "gap_generated": mean.gap_generated,
                    "grad_norm": mean.grad_norm,
                    "grad_norm_expert": mean.terms.grad_norm_expert,
                    "grad_norm_generated": mean.terms.grad_norm_generated,
                    "arg_expert": mean.terms.arg_expert,
                    "arg_generated": mean.terms.arg_generated,
                    "saturated_expert": mean.terms.saturated_expert,
                    "saturated_generated": mean.terms.saturated_generated,
                    "kappa_generated": mean.terms.kappa_generated,
                    // A latent-conditioned model's posterior (0 for others).
                    "mutual_information": mean.latent.mutual_information,
                    "code_entropy": mean.latent.code_entropy,
                    "eval_version": s.last_evaluation.as_ref().map(|e| e.version),
                    "eval_score": s.last_evaluation.as_ref().map(|e| e.score),
                    "eval_entropy": s.last_evaluation.as_ref().map(|e| e.entropy),
                    "eval_mmd": s.last_evaluation.as_ref().map(|e| e.mmd),
                })
            };
            tracing::info!(
                iteration = self.iteration,
                version = self.version,
                loss = format!("{:.4}", mean.loss),
                collect_s = format!("{collect_s:.2}"),
                update_s = format!("{update_s:.2}"),
                "iteration done"
            );
            self.append_metrics(line)?;
            if self.iteration.is_multiple_of(cfg.checkpoint_every)
                || self.iteration == cfg.iterations
            {
                self.save(started)?;
                saved_at = self.iteration;
            }
        }
        // Stopped while collecting: nothing changed since the last iteration ended, so this
        // state is exactly resumable (the partial iteration's data is dropped). Stopped in
        // the middle of updates: θ is between iterations and the last checkpoint stands.
        let mid_update = self.hub.state().phase == Phase::Updating;
        if saved_at < self.iteration && !(stopped && mid_update) {
            self.save(started)?;
        }
        self.hub.finish();
        let transitions_total = self.hub.transitions_total();
        Ok(Summary {
            run_id: self.hub.facts.run_id.clone(),
            iteration: self.iteration,
            version: self.version,
            transitions_total,
            completed: self.iteration >= cfg.iterations,
            wall_s: self.elapsed_before_s + started.elapsed().as_secs_f64(),
        })
    }
}

/// Adds a subtrajectory's episode pieces to a window bank.
pub fn add_subtrajectory(bank: &mut WindowBank, sub: &Subtrajectory, normalizer: &Normalizer) {
    let (o, a) = (sub.obs_dim, sub.act_dim);
    for (i, (s, e, terminal)) in sub.pieces().into_iter().enumerate() {
        bank.add_piece(
            &sub.states[s * o..e * o],
            &sub.actions[s * a..e * a],
            WindowTag {
                terminal,
                code: sub.piece_code(i),
                pad: 0,
            },
            normalizer,
        );
    }
}
