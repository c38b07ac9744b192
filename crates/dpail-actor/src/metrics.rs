//! The actor's Prometheus metrics: `GET /metrics` on `--metrics-listen`, read at each scrape
//! from the view of [`ActorSummary`] the rollout loop publishes (every 100 ms and at each
//! connection), so the page and the summary printed at exit are the same figures.

use std::fmt;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use dpail_metrics::{counter, gauge};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::DescriptorEncoder;
use prometheus_client::registry::Registry;

use crate::ActorSummary;

/// What the rollout loop publishes and a scrape reads.
pub type View = Arc<Mutex<ActorSummary>>;

/// Puts `summary` where a scrape reads it (nothing without a metrics port).
pub fn publish(view: Option<&View>, summary: &ActorSummary) {
    if let Some(v) = view {
        *v.lock().unwrap_or_else(|e| e.into_inner()) = summary.clone();
    }
}

struct ActorCollector {
    view: View,
    started: Instant,
}

impl fmt::Debug for ActorCollector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ActorCollector").finish_non_exhaustive()
    }
}

impl Collector for ActorCollector {
    fn encode(&self, mut enc: DescriptorEncoder) -> fmt::Result {
        let s = self.view.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let up = self.started.elapsed().as_secs_f64().max(1e-9);
        let e = &mut enc;
        counter(
            e,
            "dpail_actor_env_steps",
            "Environment steps, all environments",
            s.env_steps,
        )?;
        counter(
            e,
            "dpail_actor_windows_sampled",
            "Windows sampled from the snapshot",
            s.windows_sampled,
        )?;
        counter(
            e,
            "dpail_actor_transitions_sent",
            "Transitions sent to the learner",
            s.transitions_sent,
        )?;
        counter(
            e,
            "dpail_actor_subtrajectories_sent",
            "Subtrajectories sent to the learner",
            s.subtrajectories_sent,
        )?;
        counter(e, "dpail_actor_snapshots", "Snapshots loaded", s.snapshots)?;
        counter(
            e,
            "dpail_actor_connections",
            "Connections to the learner",
            s.connections,
        )?;
        gauge(
            e,
            "dpail_actor_snapshot_version",
            "Version of the snapshot rolled out (-1: none yet)",
            s.last_version.map_or(-1, |v| v as i64),
        )?;
        gauge(
            e,
            "dpail_actor_env_steps_per_second",
            "Environment steps per second since the actor started",
            s.env_steps as f64 / up,
        )?;
        gauge(
            e,
            "dpail_actor_windows_per_sampling_second",
            "Windows sampled per second of sampling",
            s.windows_sampled as f64 / s.sample_s.max(1e-9),
        )?;
        for (name, help, v) in [
            (
                "dpail_actor_sample_seconds",
                "Seconds spent sampling windows",
                s.sample_s,
            ),
            (
                "dpail_actor_env_seconds",
                "Seconds spent stepping environments",
                s.env_s,
            ),
            (
                "dpail_actor_send_seconds",
                "Seconds spent sending (with back-pressure)",
                s.send_s,
            ),
            (
                "dpail_actor_wait_seconds",
                "Seconds spent waiting for the learner",
                s.wait_s,
            ),
        ] {
            gauge(e, name, help, v)?;
        }
        gauge(
            e,
            "dpail_actor_finished",
            "1 once the learner said the run is over",
            s.finished as i64,
        )
    }
}

/// Binds `addr` and serves the view there from a thread of its own; returns the bound address
/// (port 0: any free one).
pub fn start(addr: std::net::SocketAddr, view: View) -> std::io::Result<std::net::SocketAddr> {
    let listener = std::net::TcpListener::bind(addr)?;
    listener.set_nonblocking(true)?;
    let bound = listener.local_addr()?;
    let mut registry = Registry::default();
    registry.register_collector(Box::new(ActorCollector {
        view,
        started: Instant::now(),
    }));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("dpail-metrics".into())
        .spawn(move || {
            rt.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => {
                        if let Err(e) = dpail_metrics::serve(l, registry).await {
                            tracing::warn!("metrics port: {e}");
                        }
                    }
                    Err(e) => tracing::warn!("metrics port: {e}"),
                }
            })
        })?;
    Ok(bound)
}
