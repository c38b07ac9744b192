//! `dpail train`: the learner plus N actor processes on this host, with progress, restarts of
//! actors that die, and a clean stop on Ctrl-C or at the end; `dpail status`: the learner's
//! state over gRPC.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use dpail_config::RunConfig;
use dpail_launch::{
    ActorPool, EvalSchedule, PoolEvent, ProcessSpec, Stalls, log_tail, terminate, wait_or_kill,
    wait_until_serving,
};
use dpail_proto as proto;
use dpail_transport::auth::Token;
use dpail_transport::tls::ClientTls;

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// The task's TOML config (default with --resume: the run folder's config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a config field: `--set section.key=value` (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// Actor processes to start.
    #[arg(long, default_value_t = 2)]
    actors: u32,
    /// Where the learner serves gRPC (port 0: any free port).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Allow a non-loopback --listen address.
    #[arg(long)]
    allow_remote: bool,
    /// The run folder (default: runs/<env>-<time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value = "flex")]
    backend: String,
    /// Times one actor slot is restarted before the run gives up on it.
    #[arg(long, default_value_t = 20)]
    max_restarts: u32,
    /// No progress bar (periodic log lines instead).
    #[arg(long)]
    quiet: bool,
    /// A file holding the bearer token the learner requires of every call but health, given
    /// to the learner, the actors and the evaluations (default: DPAIL_TOKEN, which they
    /// inherit). Required with --allow-remote.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Serve TLS with this certificate chain (PEM), with --tls-key; the actors, the
    /// evaluations and this command's own status calls trust --tls-ca (default: this
    /// certificate, as for a self-signed one). Required with --allow-remote.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// The CA certificate the clients trust (default: --tls-cert).
    #[arg(long, requires = "tls_cert")]
    tls_ca: Option<PathBuf>,
    /// The name the clients check in the certificate (default: the listen address's host).
    #[arg(long, requires = "tls_cert")]
    tls_domain: Option<String>,
    /// The learner serves Prometheus metrics (`GET /metrics`) here.
    #[arg(long)]
    metrics_listen: Option<SocketAddr>,
}

#[derive(clap::Args, Debug)]
pub struct StatusArgs {
    /// The learner's gRPC address (as the actor's `--learner`; `--addr` is the older name).
    #[arg(long, visible_alias = "addr", default_value = "127.0.0.1:50051")]
    learner: String,
    /// Print the reply as JSON.
    #[arg(long)]
    json: bool,
    /// A file holding the learner's bearer token (default: the DPAIL_TOKEN environment
    /// variable; neither: no token).
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    tls: dpail_actor::cli::TlsClientFlags,
}

pub async fn fetch_status(
    addr: &str,
    token: Option<&Token>,
    tls: Option<&ClientTls>,
) -> anyhow::Result<proto::StatusReply> {
    let channel = dpail_transport::tls::connect(addr, tls)
        .await
        .map_err(|e| anyhow::anyhow!(dpail_transport::link::error_chain(&e)))?;
    let mut c = dpail_transport::auth::learner_client(channel, token);
    Ok(c.status(proto::StatusRequest {}).await?.into_inner())
}

fn warm_start_line(w: &proto::WarmStart) -> String {
    let eta = (w.steps - w.step.min(w.steps)) as f64 / w.steps_per_s.max(1e-9);
    format!(
        "warm start {}/{}: loss {:.4} ({:.1} steps/s, eta {eta:.0} s)",
        w.step, w.steps, w.loss, w.steps_per_s
    )
}

fn phase_name(p: i32) -> &'static str {
    match proto::Phase::try_from(p).unwrap_or(proto::Phase::Unspecified) {
        proto::Phase::Collecting => "collecting",
        proto::Phase::Updating => "updating",
        proto::Phase::Finished => "finished",
        proto::Phase::WarmStart => "warm start",
        proto::Phase::Unspecified => "starting",
    }
}

pub fn status_json(s: &proto::StatusReply) -> serde_json::Value {
    let st = s.state.unwrap_or_default();
    let u = s.last_update.clone().unwrap_or_default();
    serde_json::json!({
        "run_id": s.run_id,
        "env": s.env,
        "method": s.method,
        "policy_kind": s.policy_kind,
        "seed": s.seed,
        "phase": phase_name(st.phase),
        "iteration": st.iteration,
        "iterations": st.iterations,
        "snapshot_version": s.snapshot_version,
        "transitions_this_iteration": s.transitions_this_iteration,
        "transitions_per_iteration": s.transitions_per_iteration,
        "transitions_total": s.transitions_total,
        "surplus_transitions": s.surplus_transitions,
        "actors": s.actors.iter().map(|a| serde_json::json!({
            "actor_id": a.actor_id, "slot": a.slot, "transport": a.transport, "host": a.host,
            "pid": a.pid, "num_envs": a.num_envs, "transitions": a.transitions,
            "subtrajectories": a.subtrajectories,
            "transitions_this_iteration": a.transitions_this_iteration,
            "last_seen_s": a.last_seen_s,
            "surplus_transitions": a.surplus_transitions, "stale_transitions": a.stale_transitions,
            "quota": a.quota, "live": a.live,
        })).collect::<Vec<_>>(),
        "lockstep_actors": s.lockstep_actors,
        "unauthenticated_calls": s.unauthenticated_calls,
        "rejected": s.rejected.iter().map(|r| (r.reason.clone(), r.count)).collect::<std::collections::BTreeMap<_, _>>(),
        "last_update": {
            "loss": u.loss, "l_expert": u.l_expert, "l_generated": u.l_generated,
            "gap_expert": u.gap_expert, "gap_generated": u.gap_generated, "grad_norm": u.grad_norm,
            "arg_expert": u.arg_expert, "arg_generated": u.arg_generated,
            "saturated_expert": u.saturated_expert, "saturated_generated": u.saturated_generated,
            "grad_norm_expert": u.grad_norm_expert, "grad_norm_generated": u.grad_norm_generated,
            "kappa_generated": u.kappa_generated,
        },
        "transitions_per_s": s.transitions_per_s,
        "updates_per_s": s.updates_per_s,
        "updates_per_iteration": s.updates_per_iteration,
        "last_collect_s": s.last_collect_s,
        "last_update_s": s.last_update_s,
        "uptime_s": s.uptime_s,
        "warm_start": s.warm_start.map(|w| serde_json::json!({
            "step": w.step, "steps": w.steps, "loss": w.loss, "steps_per_s": w.steps_per_s, "done": w.done,
        })),
        "last_evaluation": s.last_evaluation.map(|e| serde_json::json!({
            "version": e.version, "score": e.score, "entropy": e.entropy, "mmd": e.mmd, "episodes": e.episodes,
        })),
    })
}

pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let token = Token::resolve(args.token_file.as_deref())?;
    let tls = args.tls.client_tls();
    let s = rt.block_on(fetch_status(&args.learner, token.as_ref(), tls.as_ref()))?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&status_json(&s))?)?;
        return Ok(());
    }
    let st = s.state.unwrap_or_default();
    let u = s.last_update.clone().unwrap_or_default();
    outln!(
        "run {} ({}, seed {}), up {:.0} s",
        s.run_id,
        s.env,
        s.seed,
        s.uptime_s
    )?;
    outln!(
        "iteration {}/{} {}, snapshot version {}",
        st.iteration,
        st.iterations,
        phase_name(st.phase),
        s.snapshot_version.map_or("none".into(), |v| v.to_string())
    )?;
    if let Some(w) = &s.warm_start {
        outln!(
            "{}{}",
            warm_start_line(w),
            if w.done { " (done)" } else { "" }
        )?;
    }
    outln!(
        "transitions: {}/{} this iteration, {} in total ({} surplus), {:.0}/s while collecting",
        s.transitions_this_iteration,
        s.transitions_per_iteration,
        s.transitions_total,
        s.surplus_transitions,
        s.transitions_per_s
    )?;
    outln!(
        "last iteration: collect {:.2} s, update {:.2} s ({} steps, {:.2}/s); loss {:.4} (expert {:.4}, generated {:.4}, gap {:.4})",
        s.last_collect_s,
        s.last_update_s,
        s.updates_per_iteration,
        s.updates_per_s,
        u.loss,
        u.l_expert,
        u.l_generated,
        u.gap_expert
    )?;
    let q = |v: &[f64]| match v {
        [a, b, c] => format!("{a:.1} / {b:.1} / {c:.1}"),
        _ => "-".into(),
    };
    outln!(
        "terms: κ·gap 10/50/90 % expert {}, generated {} (κ_G {:.1}); saturated {:.0} % / {:.0} %; gradient norm {:.3} / {:.3}",
        q(&u.arg_expert),
        q(&u.arg_generated),
        u.kappa_generated,
        100.0 * u.saturated_expert,
        100.0 * u.saturated_generated,
        u.grad_norm_expert,
        u.grad_norm_generated
    )?;
    if let Some(e) = s.last_evaluation {
        outln!(
            "last evaluation (version {}): score {:.3}, entropy {:.3}, mmd {:.4} over {} episodes",
            e.version,
            e.score,
            e.entropy,
            e.mmd,
            e.episodes
        )?;
    }
    if s.lockstep_actors > 0 {
        outln!(
            "actors (lockstep over slots 0..{}, each owing its quota of every iteration):",
            s.lockstep_actors - 1
        )?;
    } else {
        outln!("actors (first come, first taken):")?;
    }
    for a in &s.actors {
        let quota = if a.quota > 0 {
            format!("/{}", a.quota)
        } else {
            String::new()
        };
        outln!(
            "  #{:<3} slot {:<2} {:<4} {}:{} {} envs: {} transitions ({}{quota} this iteration), {} subtrajectories, seen {:.1} s ago",
            a.actor_id,
            a.slot,
            a.transport,
            a.host,
            a.pid,
            a.num_envs,
            a.transitions,
            a.transitions_this_iteration,
            a.subtrajectories,
            a.last_seen_s
        )?;
    }
    if s.rejected.is_empty() {
        outln!("rejected: none")?;
    } else {
        let r: Vec<String> = s
            .rejected
            .iter()
            .map(|r| format!("{} {}", r.reason, r.count))
            .collect();
        outln!("rejected: {}", r.join(", "))?;
    }
    Ok(())
}

fn policy_mtime(run_dir: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(run_dir.join("policy.safetensors"))
        .and_then(|m| m.modified())
        .ok()
}

/// How long a running actor may hold no slot at the learner before it is killed and restarted.
/// The learner's keepalive has already waited out its own timeout by then.
const STALL_GRACE: Duration = Duration::from_secs(5);

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let run_dir = match (&args.run_dir, args.resume) {
        (Some(d), _) => d.clone(),
        (None, true) => bail!("--resume needs --run-dir"),
        (None, false) => {
            let t = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)?
                .as_secs();
            PathBuf::from("runs").join(format!("train-{t}"))
        }
    };
    let logs = run_dir.join("logs");
    let saved = run_dir.join("config.toml");
    let mut config = match (&args.config, args.resume) {
        (None, true) => RunConfig::load(&saved, &args.overrides)?,
        (Some(c), _) => RunConfig::load(c, &args.overrides)?,
        (None, false) => bail!("--config is required (e.g. configs/maze2d-medium.toml)"),
    };
    dpail_learner::check_method(&config)?;
    if args.actors as usize > dpail_learner::hub::MAX_LIVE_ACTORS {
        bail!(
            "--actors {}: one learner takes at most {} live actors",
            args.actors,
            dpail_learner::hub::MAX_LIVE_ACTORS
        );
    }
    // The launcher knows its actors, so it collects from them in lockstep (a run reproduces
    // from its seed) unless the config says otherwise.
    match config.learner.lockstep_actors {
        None if config.learner.max_version_lag > 0 => {
            // Lagged data means actors keep sending across snapshots: no per-version quota.
            tracing::info!(
                "learner.max_version_lag = {}: collecting first come, not in lockstep",
                config.learner.max_version_lag
            );
            config.learner.lockstep_actors = Some(0);
        }
        None => {
            config.learner.lockstep_actors = Some(args.actors);
            config.validate()?;
        }
        Some(n) if n != 0 && n != args.actors => bail!(
            "learner.lockstep_actors = {n} waits for that many actor slots, but --actors is {}",
            args.actors
        ),
        Some(_) => {}
    }
    // A run stopped during its warm start has no checkpoint yet; the learner starts it over.
    if args.resume && !run_dir.join("checkpoints").is_dir() && config.learner.warm_start_steps == 0
    {
        bail!("{}: no checkpoints to resume from", run_dir.display());
    }
    // Only a config that loaded and validated makes the run's folder.
    std::fs::create_dir_all(&logs)?;
    dpail_io::atomic_write(&saved, config.to_toml().as_bytes())?;
    let exe = std::env::current_exe()?;
    let _ = std::fs::remove_file(run_dir.join("learner.json"));
    let _ = std::fs::remove_file(run_dir.join("summary.json"));
    let record = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>(),
        "env": config.env(),
        "seed": config.learner.seed,
        "actors": args.actors,
        "transport": config.actor.transport.name(),
        "resume": args.resume,
    });
    dpail_io::atomic_write(
        &run_dir.join("launch.json"),
        serde_json::to_string_pretty(&record)?.as_bytes(),
    )?;

    let mut learner_spec = ProcessSpec::new("learner", &exe, logs.join("learner.log"))
        .arg("learner")
        .arg("--config")
        .arg(&saved)
        .arg("--run-dir")
        .arg(&run_dir)
        .args([
            "--listen",
            &args.listen.to_string(),
            "--backend",
            &args.backend,
        ]);
    if args.resume {
        learner_spec = learner_spec.arg("--resume");
    }
    if args.allow_remote {
        learner_spec = learner_spec.arg("--allow-remote");
    }
    // Read here first, so a bad token file fails before any process starts.
    let token = Token::resolve(args.token_file.as_deref())?;
    let token_args: Vec<std::ffi::OsString> = match &args.token_file {
        Some(f) => vec!["--token-file".into(), f.into()],
        None => Vec::new(),
    };
    learner_spec = learner_spec.args(&token_args);
    if let Some(m) = args.metrics_listen {
        learner_spec = learner_spec.args(["--metrics-listen".to_string(), m.to_string()]);
    }
    // TLS: the learner gets the certificate and key, every client the CA (and the name).
    let mut tls_client_args: Vec<std::ffi::OsString> = Vec::new();
    let client_tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => {
            learner_spec = learner_spec
                .arg("--tls-cert")
                .arg(cert)
                .arg("--tls-key")
                .arg(key);
            let ca = args.tls_ca.clone().unwrap_or_else(|| cert.clone());
            tls_client_args.extend(["--tls-ca".into(), ca.clone().into_os_string()]);
            if let Some(d) = &args.tls_domain {
                tls_client_args.extend(["--tls-domain".into(), d.into()]);
            }
            Some(ClientTls {
                ca,
                domain: args.tls_domain.clone(),
            })
        }
        _ => None,
    };
    let mut learner = learner_spec.spawn()?;
    tracing::info!(run_dir = %run_dir.display(), pid = learner.id(), "learner started");

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // The learner writes learner.json once its listener is bound (it holds the real port).
    // It serves from then on, a Diffusion-BC warm start included (actors wait for its
    // snapshot), so only the data set-up comes before: a fixed limit is enough. A learner that
    // is bound but refuses the status call (a certificate the clients do not trust, a token
    // mismatch) is reported every 10 s with the reason, not waited on in silence.
    let mut last_said = Instant::now();
    let addr = wait_until_serving(
        &learner_spec,
        &mut learner,
        Duration::from_secs(600),
        || {
            let text = std::fs::read_to_string(run_dir.join("learner.json")).ok()?;
            let v: serde_json::Value = serde_json::from_str(&text).ok()?;
            let a = v.get("listen")?.as_str()?.to_string();
            match rt.block_on(fetch_status(&a, token.as_ref(), client_tls.as_ref())) {
                Ok(_) => Some(a),
                Err(e) => {
                    if last_said.elapsed() > Duration::from_secs(10) {
                        tracing::warn!("the learner at {a} does not answer status yet: {e:#}");
                        last_said = Instant::now();
                    }
                    None
                }
            }
        },
    )?;
    tracing::info!(%addr, "learner serving");

    let actor_specs = (0..args.actors)
        .map(|slot| {
            ProcessSpec::new(
                format!("actor {slot}"),
                &exe,
                logs.join(format!("actor-{slot}.log")),
            )
            .arg("actor")
            .arg("--config")
            .arg(&saved)
            .args(["--learner", &addr, "--slot", &slot.to_string()])
            .args(["--backend", &args.backend])
            .args(&token_args)
            .args(&tls_client_args)
        })
        .collect();
    let mut actors = ActorPool::start(actor_specs, args.max_restarts)?;
    // Evaluation during training: a separate, lower-priority process on each new policy.
    let eval_spec = ProcessSpec::new("eval", &exe, logs.join("eval.log"))
        .arg("eval")
        .arg("--run")
        .arg(&run_dir)
        .args(["--episodes", &config.eval.episodes.to_string()])
        .args(["--seeds", &config.eval.seeds.to_string()])
        .arg("--out")
        .arg(run_dir.join("eval-latest.json"))
        .arg("--append")
        .arg(run_dir.join("evals.jsonl"))
        .args(["--report", &addr, "--backend", &args.backend])
        .args(&token_args)
        .args(&tls_client_args)
        .nice(10);
    let mut schedule = EvalSchedule::new(config.eval.every);
    let mut evaluating: Option<Child> = None;

    let interrupted = dpail_io::process::stop_on_signal();

    // Without a terminal (a log file, CI) progress goes out as periodic log lines instead.
    let quiet = args.quiet || !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(config.learner.iterations).with_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:25}] {pos}/{len} it ({elapsed}, eta {eta}) {msg}",
            )
            .expect("valid template"),
        )
    };
    bar.set_prefix("train");
    let mut last_log = Instant::now();
    let mut sent_term = false;
    let mut lost_slot = None;
    let mut stalls = Stalls::new(STALL_GRACE);
    let host = dpail_transport::link::hostname();
    let mut iteration = 0u64;
    let learner_status = loop {
        if let Some(st) = learner.try_wait()? {
            break st;
        }
        if interrupted.load(std::sync::atomic::Ordering::SeqCst) && !sent_term {
            bar.println("stopping: the learner checkpoints and exits");
            terminate(&learner);
            actors.stop();
            sent_term = true;
        }
        for event in actors.poll()? {
            match event {
                PoolEvent::Finished { .. } => {}
                PoolEvent::Restarted {
                    slot,
                    status,
                    restarts,
                } => bar.println(format!(
                    "actor {slot} exited ({status}); restarting ({restarts} so far)"
                )),
                PoolEvent::GaveUp { slot, status } if !sent_term => {
                    bar.println(format!(
                        "actor {slot} exited ({status}); restart limit reached"
                    ));
                    // In lockstep every iteration waits for every slot's share: one that can
                    // never send again would hold the run open forever. Stop it instead, with
                    // the learner's checkpoint kept for --resume.
                    if config.learner.lockstep() > 0 {
                        bar.println("stopping: a lockstep slot cannot send any more");
                        terminate(&learner);
                        actors.stop();
                        sent_term = true;
                        lost_slot = Some((slot, status));
                    }
                }
                PoolEvent::GaveUp { .. } => {}
            }
        }
        if let Some(c) = evaluating.as_mut()
            && !matches!(c.try_wait(), Ok(None))
        {
            evaluating = None;
        }
        if !sent_term && schedule.take(iteration, policy_mtime(&run_dir), evaluating.is_some()) {
            evaluating = Some(eval_spec.spawn()?);
        }
        if let Ok(s) = rt.block_on(async {
            tokio::time::timeout(
                Duration::from_secs(2),
                fetch_status(&addr, token.as_ref(), client_tls.as_ref()),
            )
            .await
        }) && let Ok(s) = s
        {
            // An actor process of this pool that the learner lists (by this host and its pid)
            // with no entry holding a slot (frozen, or stuck past the learner's keepalive) is
            // killed, and its slot restarts.
            let running: Vec<u32> = (0..actors.len()).filter_map(|k| actors.pid(k)).collect();
            let lost = running.iter().copied().filter(|&pid| {
                let mut mine = s
                    .actors
                    .iter()
                    .filter(|a| a.pid == pid && a.host == host)
                    .peekable();
                mine.peek().is_some() && mine.all(|a| !a.live)
            });
            for pid in stalls.update(lost, Instant::now()) {
                if let Some(slot) = actors.kill(pid) {
                    bar.println(format!(
                        "actor {slot} (pid {pid}) runs but lost the learner for over {} s: \
                         killed, to be restarted",
                        STALL_GRACE.as_secs()
                    ));
                }
            }
            let st = s.state.unwrap_or_default();
            let u = s.last_update.clone().unwrap_or_default();
            iteration = st.iteration;
            bar.set_position(st.iteration);
            let eval = s
                .last_evaluation
                .map(|e| {
                    format!(
                        ", eval v{} score {:.2} H {:.2}",
                        e.version, e.score, e.entropy
                    )
                })
                .unwrap_or_default();
            let msg = match s.warm_start {
                Some(w) if st.phase == proto::Phase::WarmStart as i32 => warm_start_line(&w),
                _ => format!(
                    "{} v{} {}/{} trans ({:.0}/s), loss {:.4}{eval}",
                    phase_name(st.phase),
                    s.snapshot_version.unwrap_or(0),
                    s.transitions_this_iteration,
                    s.transitions_per_iteration,
                    s.transitions_per_s,
                    u.loss
                ),
            };
            if quiet && last_log.elapsed() > Duration::from_secs(10) {
                last_log = Instant::now();
                tracing::info!("iteration {}/{}: {msg}", st.iteration, st.iterations);
            }
            bar.set_message(msg);
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    bar.finish_and_clear();
    actors.stop();
    if let Some(c) = evaluating.as_mut() {
        // Let a running evaluation finish (its line goes to evals.jsonl).
        wait_or_kill(c, Duration::from_secs(300));
    }
    // The final snapshot is always evaluated once when evaluation is on.
    if learner_status.success() && !sent_term && schedule.final_due(policy_mtime(&run_dir)) {
        let mut c = eval_spec.spawn()?;
        wait_or_kill(&mut c, Duration::from_secs(600));
    }
    // Actors leave by themselves once they see the run finished; stragglers are stopped.
    actors.shutdown(Duration::from_secs(5));
    if !learner_status.success() {
        bail!(
            "the learner failed ({learner_status}); {}:\n{}",
            learner_spec.log.display(),
            log_tail(&learner_spec.log, 20)
        );
    }
    if let Some((slot, status)) = lost_slot {
        bail!(
            "actor slot {slot} exited ({status}) after {} restarts, and in lockstep \
             (learner.lockstep_actors = {}) no iteration can end without it; the run stopped at \
             iteration {iteration} with its checkpoint kept: see {} and continue with \
             `dpail train --resume --run-dir {}`",
            args.max_restarts,
            config.learner.lockstep(),
            logs.join(format!("actor-{slot}.log")).display(),
            run_dir.display()
        );
    }
    let summary = std::fs::read_to_string(run_dir.join("summary.json"))
        .context("the learner left no summary.json")?;
    let mut v: serde_json::Value = serde_json::from_str(&summary)?;
    v["run_dir"] = run_dir.display().to_string().into();
    v["actor_restarts"] = actors.restarts().into();
    outln!("{}", serde_json::to_string(&v)?)?;
    Ok(())
}
