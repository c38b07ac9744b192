//! `dpail bench transport`: subtrajectories/s and MB/s from 1, 2 and 4 actor processes into a
//! learner hub over shared memory and over gRPC, and the time from publishing a snapshot to
//! every actor holding it. The learner side is the real service ([`dpail_learner::serve`])
//! without training; the actors are real `dpail bench transport-peer` processes.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use dpail_config::{RunConfig, TransportKind};
use dpail_learner::{Hub, RunFacts};
use dpail_transport::link::ActorInfo;
use dpail_transport::shm::prefix_for_run;
use dpail_transport::{LearnerState, Phase, Snapshot, Subtrajectory, connect};

#[derive(clap::Args, Debug)]
pub struct TransportArgs {
    /// Seconds each actor sends for.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    actors: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_value = "shm,grpc")]
    transports: Vec<String>,
    /// Transitions per subtrajectory (maze2d shape: 4 + 2 floats each).
    #[arg(long, default_value_t = 64)]
    len: usize,
    /// Snapshot size in bytes (default: the peer-sized maze2d U-Net, 3.68 M f32 parameters).
    #[arg(long, default_value_t = 14_728_472)]
    snapshot_bytes: usize,
    /// Snapshots published for the latency figure.
    #[arg(long, default_value_t = 5)]
    snapshots: u64,
}

#[derive(clap::Args, Debug)]
pub struct PeerArgs {
    #[arg(long)]
    addr: String,
    #[arg(long)]
    transport: String,
    #[arg(long)]
    seconds: f64,
    #[arg(long)]
    len: usize,
    #[arg(long)]
    snapshots: u64,
    #[arg(long)]
    slot: u32,
}

fn now_ns() -> u128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos()
}

fn config(transport: &str) -> anyhow::Result<RunConfig> {
    RunConfig::from_toml(
        "",
        &[
            format!("actor.transport={transport}"),
            "actor.subtrajectory_len=64".into(),
        ],
        "bench",
    )
    .map_err(Into::into)
}

/// One actor process: send for a while, then report when each new snapshot arrives.
pub fn peer(a: PeerArgs) -> anyhow::Result<()> {
    let cfg = config(&a.transport)?;
    let info = ActorInfo {
        env: cfg.env().into(),
        obs_dim: 4,
        act_dim: 2,
        transport: cfg.actor.transport,
        num_envs: 1,
        slot: Some(a.slot),
        shm_limits: cfg.shm_limits(),
        token: None,
        tls: None,
    };
    let mut link = connect(&a.addr, &info)?;
    let id = link.registration().actor_id;
    let sub = Subtrajectory {
        actor_id: id,
        version: 0,
        seed: 0,
        obs_dim: 4,
        act_dim: 2,
        states: (0..4 * a.len).map(|i| (i % 7) as f32 * 0.1).collect(),
        actions: vec![0.25; 2 * a.len],
        episode_starts: vec![],
        terminal_ends: vec![],
        episode_codes: vec![],
    };
    // Wait for the go (the hub collecting version 0), so every peer starts together.
    while link.state()?.is_none_or(|s| s.phase != Phase::Collecting) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let start = Instant::now();
    let mut sent = 0u64;
    while start.elapsed().as_secs_f64() < a.seconds {
        link.send(&sub)?;
        sent += 1;
    }
    outln!(
        "{}",
        serde_json::json!({ "sent": sent, "secs": start.elapsed().as_secs_f64() })
    )?;
    let mut have = 0;
    while have < a.snapshots {
        if let Some(s) = link.newest_snapshot()? {
            if s.version > 0 {
                outln!(
                    "{}",
                    serde_json::json!({ "version": s.version, "held_ns": now_ns().to_string(), "bytes": s.bytes.len() })
                )?;
                have = s.version;
            }
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    link.close();
    Ok(())
}

pub fn run(a: TransportArgs) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    for transport in &a.transports {
        for &n in &a.actors {
            let cfg = config(transport)?;
            let run_id = format!("bench{}t{n}{transport}", std::process::id());
            let facts = RunFacts {
                run_id: run_id.clone(),
                env: cfg.env().into(),
                obs_dim: 4,
                act_dim: 2,
                seed: 0,
                model_json: serde_json::to_string(&cfg.model)?,
                method: "dpail".into(),
                policy_kind: "diffusion".into(),
                gaussian_json: String::new(),
                normalizer_json: serde_json::to_string(&dpail_model::Normalizer::identity(6))?,
                max_subtrajectory_len: 4096,
                shm_prefix: prefix_for_run(&run_id),
                transitions_per_iteration: u64::MAX,
                updates_per_iteration: 0,
                max_version_lag: 0,
                lockstep_actors: 0,
                latent_codes: 0,
            };
            let hub = Hub::new(
                facts,
                LearnerState {
                    phase: Phase::Updating,
                    version: 0,
                    iteration: 0,
                    iterations: 1,
                },
                0,
            );
            hub.publish(Snapshot {
                version: 0,
                bytes: vec![0; 16],
            });
            let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
            let addr = listener.local_addr()?.to_string();
            let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
            let shm = (cfg.actor.transport == TransportKind::Shm).then(|| cfg.shm_limits());
            let server = rt.spawn(dpail_learner::serve(
                listener,
                None,
                hub.clone(),
                shm,
                1 << 20,
                dpail_transport::auth::RequireToken::new(None),
                None,
                async {
                    let _ = stop_rx.await;
                },
            ));
            // Accepted data is dropped as it comes: the bench measures the wire, not memory.
            let drain_hub = hub.clone();
            let draining = Arc::new(std::sync::atomic::AtomicBool::new(true));
            let d2 = draining.clone();
            let drain = std::thread::spawn(move || {
                while d2.load(std::sync::atomic::Ordering::SeqCst) {
                    drain_hub.discard_accepted();
                    std::thread::sleep(Duration::from_millis(20));
                }
            });
            let mut peers: Vec<_> = (0..n)
                .map(|i| {
                    Command::new(&exe)
                        .args([
                            "bench",
                            "transport-peer",
                            "--addr",
                            &addr,
                            "--transport",
                            transport,
                        ])
                        .args([
                            "--seconds",
                            &a.seconds.to_string(),
                            "--len",
                            &a.len.to_string(),
                        ])
                        .args([
                            "--snapshots",
                            &a.snapshots.to_string(),
                            "--slot",
                            &i.to_string(),
                        ])
                        .stdout(Stdio::piped())
                        .stderr(Stdio::inherit())
                        .spawn()
                        .context("starting a bench peer")
                })
                .collect::<anyhow::Result<_>>()?;
            // Everyone registered, then go.
            while hub.actor_count() < n {
                std::thread::sleep(Duration::from_millis(5));
            }
            std::thread::sleep(Duration::from_millis(200));
            let before = hub.transitions_total();
            hub.begin_collection(0, 1);
            let mut readers: Vec<_> = peers
                .iter_mut()
                .map(|p| BufReader::new(p.stdout.take().unwrap()).lines())
                .collect();
            let mut secs: f64 = 0.0;
            let mut sent = 0u64;
            for r in readers.iter_mut() {
                let line = r.next().context("peer ended early")??;
                let v: serde_json::Value = serde_json::from_str(&line)?;
                sent += v["sent"].as_u64().unwrap_or(0);
                secs = secs.max(v["secs"].as_f64().unwrap_or(0.0));
            }
            // The last samples still in flight are counted once they land.
            std::thread::sleep(Duration::from_millis(300));
            let got_transitions = hub.transitions_total() - before;
            let subs = got_transitions as f64 / a.len as f64;
            let bytes_per_sub = (a.len * 6 * 4 + 40) as f64;
            let rate = subs / secs;
            outln!(
                "{}",
                serde_json::json!({
                    "bench": "transport_throughput", "transport": transport, "actors": n,
                    "subtrajectory_len": a.len, "value": rate, "unit": "subtrajectories/s",
                    "mb_per_s": rate * bytes_per_sub / 1e6, "sent": sent, "received": subs,
                })
            )?;
            // Snapshot fan-out: publish, then wait for every peer to say it holds it.
            let mut lat = Vec::new();
            for v in 1..=a.snapshots {
                let bytes: Vec<u8> = (0..a.snapshot_bytes)
                    .map(|i| (i as u64 * 31 + v) as u8)
                    .collect();
                let t0 = now_ns();
                hub.publish(Snapshot { version: v, bytes });
                let mut worst: u128 = 0;
                for r in readers.iter_mut() {
                    let line = r.next().context("peer ended early")??;
                    let j: serde_json::Value = serde_json::from_str(&line)?;
                    anyhow::ensure!(
                        j["version"].as_u64() == Some(v),
                        "peer skipped version {v}: {j}"
                    );
                    let held: u128 = j["held_ns"].as_str().unwrap_or("0").parse()?;
                    worst = worst.max(held.saturating_sub(t0));
                }
                lat.push(worst as f64 / 1e6);
            }
            lat.sort_by(f64::total_cmp);
            outln!(
                "{}",
                serde_json::json!({
                    "bench": "snapshot_to_all_actors", "transport": transport, "actors": n,
                    "snapshot_bytes": a.snapshot_bytes, "value": lat[lat.len() / 2], "unit": "ms",
                    "max_ms": lat.last(), "runs": lat.len(),
                })
            )?;
            for mut p in peers {
                let _ = p.wait();
            }
            draining.store(false, std::sync::atomic::Ordering::SeqCst);
            let _ = drain.join();
            let _ = stop_tx.send(());
            let _ = rt.block_on(server);
        }
    }
    Ok(())
}
